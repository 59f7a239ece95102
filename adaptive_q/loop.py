"""Algorithm 1 for S seeds at once: pre-train, then {collect T_on, update T_off} until the budget.

The data path runs one way:
  dataset --> OORB (host, NumPy; one per seed) --mirror--> DeviceReplay
  per iteration: env.collect(actor) -> transitions -> OORB.add + DeviceReplay.add
                 train_chunk(state, DeviceReplay) : T_off updates in compiled scans, batches
                                                    sampled on the device
                 env.evaluate(actor) -> returns -> records
The evaluation of iteration i runs on the host while the device trains iteration i + 1.
"""
from __future__ import annotations

import time
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from adaptive_q.config import Config, ReplayConfig
from adaptive_q.learner import make_learner
from adaptive_q.replay import (DeviceReplay, OnlineOfflineReplay, dataset_to_rows,
                               sample_device, transitions_to_rows)


class TrainingDiverged(RuntimeError):
  """A loss or parameter became NaN/Inf."""


def make_train_chunk(learner: Learner, replay_config: ReplayConfig, num_updates: int):
  """jit(state, replay, key) -> (state, per-seed means of the metrics over `num_updates`).

  The whole chunk is one compiled `lax.scan`: sample (on the device) then update, per step.
  A learner with its own sampling rule (e.g. prioritised replay) defines
  `sample(state, replay, key, replay_config, batch_size)`; the default is OORB's rule.
  """
  batch_size = learner.config.batch_size
  sample = getattr(learner, "sample", None) or (
      lambda state, replay, key, cfg, b: sample_device(replay, key, cfg, b))

  def chunk(state, replay: DeviceReplay, key):
    def body(state, key):
      k_sample, k_update = jax.random.split(key)
      batch, weights, from_online = sample(state, replay, k_sample, replay_config, batch_size)
      state, metrics = learner.step(state, batch, weights, k_update)
      metrics["online_fraction"] = from_online.astype(jnp.float32)
      return state, metrics
    state, metrics = jax.lax.scan(body, state, jax.random.split(key, num_updates))
    means = {k: v.mean(0) for k, v in metrics.items()}
    means["finite"] = jnp.all(jnp.stack([jnp.isfinite(v).all(0) for v in metrics.values()]), 0)
    return state, means

  return jax.jit(chunk, donate_argnums=0)


def params_finite(tree) -> bool:
  return all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(tree))


class Trainer:
  """Holds everything Algorithm 1 needs; `run` drives it and reports each iteration."""

  def __init__(self, config: Config, env, dataset: dict, normalize: Callable[[np.ndarray], np.ndarray]):
    self.config, self.env, self.normalize = config, env, normalize
    spec, s = env.spec, config.schedule
    self.learner = make_learner(config.agent, spec.obs_dim, spec.act_dim, config.num_seeds)
    rows = dataset_to_rows(dataset)
    self.host_replay = [OnlineOfflineReplay(rows, config.replay) for _ in range(config.num_seeds)]
    self.device_replay = DeviceReplay.create(rows, config.num_seeds, s.online_steps)
    self.key = jax.random.PRNGKey(config.seed)
    self.key, init_key = jax.random.split(self.key)
    self.state = self.learner.init(init_key)
    self.collectors = env.init_collectors(config.num_seeds, config.seed)
    self._chunk = make_train_chunk(self.learner, config.replay, s.updates_per_call)
    self.updates, self.env_steps, self.iteration = 0, 0, 0

  @property
  def num_iterations(self) -> int:
    return self.config.schedule.online_steps // self.config.schedule.t_online

  def train(self, num_updates: int):
    """Dispatches `num_updates` updates (asynchronously); returns device metrics."""
    chunks = []
    for _ in range(num_updates // self.config.schedule.updates_per_call):
      self.key, k = jax.random.split(self.key)
      self.state, metrics = self._chunk(self.state, self.device_replay, k)
      chunks.append(metrics)
    self.updates += num_updates
    return chunks

  def collect(self, actor_host):
    transitions, self.collectors, info = self.env.collect(
        self.learner.actor, actor_host, self.collectors, self.config.schedule.t_online)
    rows = transitions_to_rows(transitions)
    for s, replay in enumerate(self.host_replay):
      replay.add({k: v[s] for k, v in rows.items()})
    self.device_replay = self.device_replay.add(rows)
    self.env_steps += self.config.schedule.t_online
    return info

  def evaluate(self, actor_host, iteration: int) -> np.ndarray:
    seed = self.config.seed * 100_003 + iteration
    return self.env.evaluate(self.learner.actor, actor_host, self.config.schedule.eval_episodes, seed)

  def run(self, report: Callable[[dict], None], start_time: Optional[float] = None):
    """Algorithm 1. `report(record)` gets one record per evaluation (iteration 0 = after
    pre-training)."""
    start = time.time() if start_time is None else start_time
    pending = (0, self.train(self.config.schedule.t_initial), {}, self.updates, self.env_steps)
    for i in range(1, self.num_iterations + 2):
      actor_host = jax.device_get(self.state.actor)  # waits for the previous chunk
      if i <= self.num_iterations:
        info = self.collect(actor_host)
        upcoming = (i, self.train(self.config.schedule.t_offline), info, self.updates, self.env_steps)
      returns = self.evaluate(actor_host, pending[0])  # overlaps with the device's training
      report(self._record(pending, returns, time.time() - start))
      if i <= self.num_iterations:
        pending = upcoming
    return self.state

  def _record(self, pending, returns, wall_time) -> dict[str, Any]:
    iteration, chunks, info, updates, env_steps = pending
    record = {"iteration": iteration, "updates": updates, "env_steps": env_steps,
              "wall_time": round(wall_time, 3),
              "eval_return": returns.mean(1).tolist(),
              "normalized_score": self.normalize(returns).mean(1).tolist()}
    if chunks:
      metrics = jax.device_get(chunks)
      names = [k for k in metrics[0] if k != "finite"]
      if not all(bool(np.all(m["finite"])) for m in metrics):
        bad = [k for k in names if not all(np.isfinite(m[k]).all() for m in metrics)]
        raise TrainingDiverged(
            f"non-finite {', '.join(bad) or 'metrics'} during iteration {iteration} "
            f"(updates up to {updates}); lower the learning rates or cql_alpha, or resume "
            "from the last checkpoint with a different seed")
      for k in names:
        record[k] = np.mean([m[k] for m in metrics], axis=0).tolist()
    if info.get("episode_returns") is not None:
      record["train_episode_returns"] = [list(map(float, r)) for r in info["episode_returns"]]
    return record
