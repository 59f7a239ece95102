"""The host backend: Gymnasium's own v5 MuJoCo envs, stepped in lockstep on the CPU.

This is the CPU default and the reference the MJX backend is checked against. Per env step it
makes one batched `policy.act_numpy` call for all envs (collection: one env per seed;
evaluation: S*E envs). Episode ends auto-reset the env; the stored next_observation is the true
final observation. Everything is deterministic given the seeds.

The envs themselves live in env groups with one interface: `LocalEnvs`
(adaptive_q/envs/local_envs.py) steps them one after another in this process (the default,
num_workers=0); `adaptive_q.envs.pool.PooledEnvs` (num_workers=W) has W worker processes step
a fixed contiguous shard each, every worker running `LocalEnvs` on its shard. The policy, its RNG and every array the backend returns stay
in this process, so the pooled backend returns exactly what the sequential one does.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import mujoco
import numpy as np

from adaptive_q.envs.base import EnvSpec, Policy
from adaptive_q.envs.local_envs import PHYSICS, LocalEnvs, make_gym_env
from adaptive_q.envs.pool import REPLY_TIMEOUT_S, EnvPool


def env_seeds(seed: int, n: int) -> list[int]:
  """`n` independent reset seeds derived from `seed`."""
  return [int(s) for s in np.random.SeedSequence(seed).generate_state(n)]


@dataclasses.dataclass
class HostCollectors:
  """Mutable collector state: one live env per seed (episodes continue across calls)."""
  envs: Any  # the group of collector envs: LocalEnvs, or a pool's PooledEnvs
  obs: np.ndarray  # [S, obs_dim] float64, the current observation of each env
  episode_return: np.ndarray  # [S], return so far of each env's current episode
  rng: np.random.Generator  # the policy's sampling noise


class GymnasiumBackend:
  """EnvBackend over `gymnasium.make('<Task>-v5')` envs; `num_workers` > 0 steps them in that
  many worker processes (adaptive_q/envs/pool.py) with the same results: the evaluation envs,
  and the collectors too unless `pool_collection` is False (then they step in this process, and
  init_collectors may be called once per run of a pack). A worker that sends no reply within
  `worker_timeout_s` (stopped or hung) is an EnvWorkerError. close() (or garbage collection, or
  interpreter exit) stops the workers."""
  kind = "gymnasium"

  def __init__(self, name: str, d4rl_v2: bool = False, reset_noise_scale: float | None = None,
               num_workers: int = 0, worker_timeout_s: float | None = None,
               pool_collection: bool = True):
    if num_workers < 0:
      raise ValueError(f"num_workers={num_workers} must be >= 0 (0: step the envs in this process)")
    if worker_timeout_s is not None and not worker_timeout_s > 0:
      raise ValueError(f"worker_timeout_s={worker_timeout_s} must be > 0 (seconds)")
    env_args = (name, d4rl_v2, reset_noise_scale)
    self._make = functools.partial(make_gym_env, *env_args)
    probe = self._make()
    self.spec = EnvSpec(name, obs_dim=probe.observation_space.shape[0],
                        act_dim=probe.action_space.shape[0],
                        max_episode_steps=probe.spec.max_episode_steps)
    self._state_size = mujoco.mj_stateSize(probe.unwrapped.model, PHYSICS)
    self.num_workers, self.pool_collection = num_workers, pool_collection
    self._pool = None
    if num_workers:
      timeout = REPLY_TIMEOUT_S if worker_timeout_s is None else worker_timeout_s
      self._pool = EnvPool(env_args, num_workers, timeout)
    self._eval_envs = (self._pool.group("eval") if self._pool
                       else LocalEnvs(self._make, False, [probe]))

  def close(self) -> None:
    """Stops the worker processes (if any); the backend cannot step envs afterwards."""
    if self._pool is not None:
      self._pool.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()

  def init_collectors(self, num_seeds: int, seed: int) -> HostCollectors:
    """One env per seed, reset with seeds derived from `seed`. A backend that pools its
    collection holds one set of collectors: a second call replaces the first."""
    seeds = env_seeds(seed, num_seeds + 1)
    pooled = self._pool is not None and self.pool_collection
    envs = self._pool.group("collect") if pooled else LocalEnvs(self._make, True)
    obs = envs.reset(seeds[:num_seeds])
    return HostCollectors(envs, obs, np.zeros(num_seeds), np.random.default_rng(seeds[-1]))

  def save_collectors(self, c: HostCollectors) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Each env's last obs, episode return and full MuJoCo integration state (mj_getState), and
    the RNG states and TimeLimit counters (JSON-able meta)."""
    physics, env_rngs, elapsed = c.envs.states()
    arrays = {"collectors/obs": c.obs.copy(), "collectors/episode_return": c.episode_return.copy(),
              "collectors/physics": physics}
    meta = {"policy_rng": c.rng.bit_generator.state, "env_rngs": env_rngs,
            "elapsed_steps": elapsed}
    return arrays, meta

  def restore_collectors(self, c: HostCollectors, arrays, meta, source: str) -> HostCollectors:
    """Fresh collectors `c` set to `save_collectors`' state; ValueError when the physics state
    does not fit this env's model."""
    physics = np.asarray(arrays["collectors/physics"])
    if physics.shape[1:] != (self._state_size,):
      raise ValueError(f"collector physics state has {physics.shape[-1]} values, this env's "
                       f"model has {self._state_size} (another MuJoCo version or env XML?)")
    c.envs.set_states(physics, meta["env_rngs"], meta["elapsed_steps"])
    c.obs[:] = arrays["collectors/obs"]
    c.episode_return[:] = arrays["collectors/episode_return"]
    c.rng.bit_generator.state = meta["policy_rng"]
    return c

  def collect(self, policy: Policy, params: Any, collectors: HostCollectors, num_steps: int
              ) -> tuple[dict[str, np.ndarray], HostCollectors, dict[str, Any]]:
    """Steps every seed's env `num_steps` times with stochastic actions (see base.py)."""
    c = collectors
    num_seeds = len(c.obs)
    out = {k: np.zeros((num_seeds, num_steps, self.spec.obs_dim), np.float32)
           for k in ("observations", "next_observations")}
    out["actions"] = np.zeros((num_seeds, num_steps, self.spec.act_dim), np.float32)
    for k in ("rewards", "terminals", "timeouts"):
      out[k] = np.zeros((num_seeds, num_steps), np.float32)
    episode_returns: list[list[float]] = [[] for _ in range(num_seeds)]
    everyone = np.ones(num_seeds, bool)
    for t in range(num_steps):
      actions = policy.act_numpy(params, c.obs[:, None].astype(np.float32), c.rng, False)[:, 0]
      out["observations"][:, t] = c.obs
      out["actions"][:, t] = actions
      next_obs, rewards, terminated, truncated, obs = c.envs.step(actions, everyone)
      out["rewards"][:, t] = rewards
      out["next_observations"][:, t] = next_obs
      out["terminals"][:, t] = terminated
      out["timeouts"][:, t] = truncated & ~terminated
      c.episode_return += rewards
      for s in np.flatnonzero(terminated | truncated):
        episode_returns[s].append(float(c.episode_return[s]))
        c.episode_return[s] = 0.0
      c.obs[:] = obs
    return out, c, {"episode_returns": episode_returns}

  def evaluate(self, policy: Policy, params: Any, num_episodes: int, seed: int) -> np.ndarray:
    """`num_episodes` deterministic episodes per seed, all S*E envs in lockstep -> [S, E]."""
    num_seeds = _leading_dim(params)
    n = num_seeds * num_episodes
    obs = self._eval_envs.reset(env_seeds(seed, n))
    returns, running = np.zeros(n), np.ones(n, bool)
    rng = np.random.default_rng(seed)
    while running.any():
      batch = obs.reshape(num_seeds, num_episodes, -1).astype(np.float32)
      actions = policy.act_numpy(params, batch, rng, True).reshape(n, -1)
      live = np.flatnonzero(running)
      next_obs, rewards, terminated, truncated, _ = self._eval_envs.step(actions[live], running)
      obs[live] = next_obs
      returns[live] += rewards
      running[live] = ~(terminated | truncated)
    return returns.reshape(num_seeds, num_episodes)


def _leading_dim(params: Any) -> int:
  """The seed axis S of a params pytree."""
  return int(np.shape(jax.tree.leaves(params)[0])[0])
