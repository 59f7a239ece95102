"""Algorithm 1 for S seeds at once: pre-train, then {collect T_on, update T_off} until the budget.

The data path runs one way:
  dataset --> DeviceReplay (on the device once, shared by the seeds)
  per iteration: env.collect(actor) -> transitions -> DeviceReplay.add
                 (uniform actions instead while env_steps < random_steps; an iteration trains
                 only once more than random_steps online steps are stored: REDQ's warm-up)
                 train_chunk(state, DeviceReplay) : T_off updates in compiled scans, batches
                                                    sampled on the device
                 env.evaluate(actor) -> returns -> records
The evaluation of iteration i runs on the host while the device trains iteration i + 1.

Between the two sits an iteration boundary: iteration i is trained, its record not yet written
(its training metrics are summarised into `pending`, its evaluation is still to run). This is the
point `snapshot` captures and `restore` continues from (adaptive_q/checkpoint.py): resuming
there re-runs iteration i's evaluation and then exactly what an uninterrupted run does.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from adaptive_q.config import Config, ReplayConfig
from adaptive_q.agents import Learner, make_learner, seed_keys
from adaptive_q.replay import FIELDS, DeviceReplay, dataset_to_rows, transitions_to_rows
from adaptive_q.sharding import AXIS, SeedLayout


class TrainingDiverged(RuntimeError):
  """A loss or parameter became NaN/Inf."""


def make_train_chunk(learner: Learner, replay_config: ReplayConfig, num_updates: int,
                     layout: Optional[SeedLayout] = None):
  """jit(state, replay, key) -> (state, per-seed means of the metrics over `num_updates`).

  The whole chunk is one compiled `lax.scan`: `learner.sampler` draws the batches of
  `replay_config.batch_size` rows on the device (OORB's rule, or e.g. Off2On's prioritised one),
  then `learner.step` updates, per step.

  With a sharded `layout` (adaptive_q/sharding.py), `learner` holds ONE device's seeds (S / D)
  and the chunk runs under shard_map: device d updates global seeds [d S/D, (d+1) S/D) with
  their own keys (seed_keys from d S/D), so each seed draws what it draws unsharded (its floats
  agree up to rounding: tests/test_sharding.py).
  """
  sample = learner.sampler

  sharded = layout is not None and layout.sharded

  def chunk(state, replay: DeviceReplay, key):
    first = jax.lax.axis_index(AXIS) * learner.num_seeds if sharded else 0

    def body(state, key):
      k_sample, k_update = (seed_keys(k, learner.num_seeds, first) for k in jax.random.split(key))
      batch, weights, from_online = sample(state, replay, k_sample, replay_config)
      state, metrics = learner.step(state, batch, weights, k_update)
      metrics["online_fraction"] = from_online.astype(jnp.float32)
      return state, metrics
    state, metrics = jax.lax.scan(body, state, jax.random.split(key, num_updates))
    means = {k: v.mean(0) for k, v in metrics.items()}
    means["finite"] = jnp.all(jnp.stack([jnp.isfinite(v).all(0) for v in metrics.values()]), 0)
    return state, means

  return jax.jit(layout.shard_chunk(chunk) if sharded else chunk, donate_argnums=0)


@dataclasses.dataclass(frozen=True)
class UniformPolicy:
  """The Policy (adaptive_q.envs.base) of REDQ's start_steps warm-up: uniform actions in
  [-1, 1]^act_dim whatever the params, as env.action_space.sample() on these envs' boxes."""
  act_dim: int

  def act_numpy(self, params, obs: np.ndarray, rng: np.random.Generator,
                deterministic: bool) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, np.shape(obs)[:-1] + (self.act_dim,)).astype(np.float32)

  def act_jax(self, params, obs, key, deterministic: bool):
    return jax.random.uniform(key, obs.shape[:-1] + (self.act_dim,), minval=-1.0, maxval=1.0)


def non_finite_leaves(tree) -> list[str]:
  """Key paths of the floating-point leaves of a host pytree that hold NaN/Inf."""
  leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
  return [jax.tree_util.keystr(path) for path, x in leaves
          if np.issubdtype(np.asarray(x).dtype, np.inexact) and not np.isfinite(x).all()]


class Trainer:
  """Holds everything Algorithm 1 needs; `run` drives it and reports each iteration."""

  def __init__(self, config: Config, env, dataset: dict, normalize: Callable[[np.ndarray], np.ndarray],
               layout: Optional[SeedLayout] = None):
    """`layout` (adaptive_q/sharding.py): how the seeds spread over devices and processes;
    default one device. The host side (collectors, evaluation) holds this process's seeds."""
    self.config, self.env, self.normalize = config, env, normalize
    self.layout = layout = layout or SeedLayout(config.num_seeds)
    if layout.num_seeds != config.num_seeds:
      raise ValueError(f"layout of {layout.num_seeds} seeds for num_seeds={config.num_seeds}")
    spec, s = env.spec, config.schedule
    self.learner = make_learner(config.agent, spec.obs_dim, spec.act_dim, config.num_seeds)
    self.device_replay = layout.device_replay(dataset_to_rows(dataset), s.online_steps)
    self.key = jax.random.PRNGKey(config.seed)
    self.key, init_key = jax.random.split(self.key)
    self.state = layout.init(self.learner, init_key)
    self.collectors = env.init_collectors(layout.local_seeds, layout.host_seed(config.seed))
    device_learner = (make_learner(config.agent, spec.obs_dim, spec.act_dim, layout.seeds_per_device)
                      if layout.sharded else self.learner)
    self._chunk = make_train_chunk(device_learner, config.replay, s.updates_per_call, layout)
    self.updates, self.env_steps = 0, 0
    self.iteration = 0  # the iteration whose training was dispatched last
    self.pending = None  # its (chunks, info) as dispatched, then its training record

  @property
  def num_iterations(self) -> int:
    return self.config.schedule.online_steps // self.config.schedule.t_online

  @property
  def training_record(self) -> dict[str, Any]:
    """At an iteration boundary: the iteration trained last, its counters, mean training
    metrics ([S] each) and training episodes (`train_episode_returns`, per seed)."""
    if not isinstance(self.pending, dict):
      raise RuntimeError("training_record is read at an iteration boundary (Trainer.run's "
                         "`boundary` hook), once the iteration's training has settled")
    return self.pending

  def train(self, num_updates: int, dispatched: Optional[Callable] = None):
    """Dispatches `num_updates` updates (asynchronously); returns device metrics.
    `dispatched(metrics, updates)` follows each chunk (updates: the count once it is done)."""
    chunks, per_call = [], self.config.schedule.updates_per_call
    for _ in range(num_updates // per_call):
      self.key, k = jax.random.split(self.key)
      self.state, metrics = self._chunk(self.state, self.device_replay, self.layout.replicate(k))
      chunks.append(metrics)
      if dispatched is not None:
        dispatched(metrics, self.updates + len(chunks) * per_call)
    self.updates += num_updates
    return chunks

  def collect(self, actor_host):
    warm_up = self.env_steps < self.config.schedule.random_steps
    policy = UniformPolicy(self.env.spec.act_dim) if warm_up else self.learner.actor
    transitions, self.collectors, info = self.env.collect(
        policy, actor_host, self.collectors, self.config.schedule.t_online)
    self.device_replay = self.layout.add_rows(self.device_replay, transitions_to_rows(transitions))
    self.env_steps += self.config.schedule.t_online
    return info

  def evaluate(self, actor_host, iteration: int) -> np.ndarray:
    seed = self.layout.host_seed(self.config.seed * 100_003 + iteration)
    return self.env.evaluate(self.learner.actor, actor_host, self.config.schedule.eval_episodes, seed)

  def run(self, report: Optional[Callable[[dict], None]], boundary: Optional[Callable] = None,
          start_time: Optional[float] = None, dispatched: Optional[Callable] = None):
    """Algorithm 1, from the start or from a restored boundary. `report(record)` gets one record
    per evaluation (iteration 0 = after pre-training); None: no evaluation per iteration (the
    `boundary` hook evaluates when it wants, as experiments/train_behavior's snapshot rule).
    `boundary(trainer, host_state, elapsed)` runs at every iteration boundary (see the module
    doc), e.g. to checkpoint; it may stop the run by raising. `dispatched`: see `train` (e.g. a
    progress bar)."""
    start = time.time() if start_time is None else start_time
    if self.pending is None:
      self.pending = (self.train(self.config.schedule.t_initial, dispatched), {})
    while True:
      host_state = self._settle()
      actor_host = self.learner.policy_params(host_state)
      if boundary is not None:
        boundary(self, host_state, time.time() - start)
      done = self.pending
      if self.iteration < self.num_iterations:
        info = self.collect(actor_host)
        self.iteration += 1
        s = self.config.schedule
        self.pending = (self.train(s.t_offline if self.env_steps > s.random_steps else 0, dispatched),
                        info)
      if report is not None:
        returns = self.evaluate(actor_host, done["iteration"])  # overlaps with the training
        report(self._record(done, returns, time.time() - start))
      if done["iteration"] == self.num_iterations:
        return self.state

  def _settle(self):
    """Waits for the dispatched training, turns `pending` into its training record and checks
    that losses and parameters are finite. Returns the state on the host."""
    host_state = self.layout.fetch(self.state)
    if isinstance(self.pending, tuple):
      self.pending = self._train_record(*self.pending)
    bad = non_finite_leaves(host_state)
    if bad:
      raise TrainingDiverged(
          f"non-finite parameters ({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''}) after "
          f"iteration {self.iteration} (updates up to {self.updates}); {_DIVERGED_FIX}")
    return host_state

  def _train_record(self, chunks, info) -> dict[str, Any]:
    """Iteration `self.iteration`'s counters, mean training metrics and training episodes."""
    record = {"iteration": self.iteration, "updates": self.updates, "env_steps": self.env_steps}
    if chunks:
      metrics = self.layout.fetch(chunks)
      names = [k for k in metrics[0] if k != "finite"]
      if not all(bool(np.all(m["finite"])) for m in metrics):
        bad = [k for k in names if not all(np.isfinite(m[k]).all() for m in metrics)]
        raise TrainingDiverged(
            f"non-finite {', '.join(bad) or 'metrics'} during iteration {self.iteration} "
            f"(updates up to {self.updates}); {_DIVERGED_FIX}")
      for k in names:
        record[k] = np.mean([m[k] for m in metrics], axis=0).tolist()
    if info.get("episode_returns") is not None:
      record["train_episode_returns"] = [list(map(float, r)) for r in info["episode_returns"]]
    return record

  def _record(self, train_record, returns, wall_time) -> dict[str, Any]:
    head = {k: train_record[k] for k in ("iteration", "updates", "env_steps")}
    return {**head, "wall_time": round(wall_time, 3), "eval_return": returns.mean(1).tolist(),
            "normalized_score": self.normalize(returns).mean(1).tolist(), **train_record}

  # ---- checkpoints (adaptive_q/checkpoint.py) -------------------------------------------------
  def snapshot(self, host_state) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, JSON-able meta) holding everything needed to continue from this boundary, except
    the offline dataset (config.json has its sha256)."""
    from adaptive_q import checkpoint  # needs the env packages, which training alone does not
    n = int(np.asarray(self.layout.fetch(self.device_replay.num_online))[0])  # rows per seed
    online = self.layout.fetch({k: v[:, :n] for k, v in self.device_replay.online.items()})
    arrays, collectors = checkpoint.collector_arrays(self.env, self.collectors)
    arrays.update(checkpoint.tree_to_arrays("state", host_state))
    arrays.update({f"online/{k}": v for k, v in online.items()})
    arrays["key"] = np.asarray(self.key)
    meta = {"updates": self.updates, "env_steps": self.env_steps, "pending": self.pending,
            "collectors": collectors}
    return arrays, meta

  def restore(self, ckpt) -> None:
    """Continues from `ckpt` (a checkpoint.Checkpoint of `snapshot`'s arrays and meta) instead
    of the freshly built state."""
    from adaptive_q import checkpoint
    arrays, meta = ckpt.arrays, ckpt.meta
    local = lambda x: jax.ShapeDtypeStruct((self.layout.local_seeds,) + x.shape[1:], x.dtype)
    state = checkpoint.tree_from_arrays("state", jax.tree.map(local, self.state), arrays, ckpt.path)
    self.state = self.layout.put_seeds(state)  # copies: the train chunk donates its input
    self.key = jnp.array(arrays["key"])
    online = {k: arrays[f"online/{k}"] for k in FIELDS}
    if online["rewards"].shape[1]:
      self.device_replay = self.layout.add_rows(self.device_replay, online)
    self.collectors = checkpoint.restore_collectors(self.env, self.collectors, arrays,
                                                    meta["collectors"],
                                                    ckpt.path)
    self.iteration, self.updates = ckpt.iteration, meta["updates"]
    self.env_steps = meta["env_steps"]
    self.pending = meta["pending"]


_DIVERGED_FIX = ("lower the learning rates or cql_alpha and start a fresh run (resuming repeats "
                 "the same updates exactly)")
