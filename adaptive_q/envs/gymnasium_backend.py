"""The host backend: Gymnasium's own v5 MuJoCo envs, stepped in lockstep on the CPU.

This is the CPU default and the reference the MJX backend is checked against. Per env step it
makes one batched `policy.act_numpy` call for all envs (collection: one env per seed;
evaluation: S*E envs). Episode ends auto-reset the env; the stored next_observation is the true
final observation. Everything is deterministic given the seeds.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any

import gymnasium
import jax
import mujoco
import numpy as np
from gymnasium.wrappers import TimeLimit

from adaptive_q.envs.base import EnvSpec, Policy
from adaptive_q.envs.mjx_env import ASSET_DIR
from adaptive_q.envs.tasks import env_task


class D4RLv2(gymnasium.Wrapper):
  """gym v2 semantics on a v5 env: actions clipped to [-1, 1] (D4RL's NormalizedBoxEnv), and
  the alive bonus paid on the terminal step too (v5 pays it only while healthy)."""

  def __init__(self, env: gymnasium.Env, healthy_reward: float):
    super().__init__(env)
    self.healthy_reward = healthy_reward

  def step(self, action):
    obs, reward, terminated, truncated, info = self.env.step(np.clip(action, -1.0, 1.0))
    if terminated:
      reward += self.healthy_reward
      info["reward_survive"] = self.healthy_reward
    return obs, reward, terminated, truncated, info


def make_gym_env(name: str, d4rl_v2: bool = False,
                 reset_noise_scale: float | None = None) -> gymnasium.Env:
  """gymnasium.make of the v5 task (with its TimeLimit), optionally in D4RL v2 flavour."""
  cfg = env_task(name)
  kwargs = {} if reset_noise_scale is None else {"reset_noise_scale": reset_noise_scale}
  if d4rl_v2 and cfg.xml_v2 != cfg.xml:
    kwargs["xml_file"] = os.path.join(ASSET_DIR, cfg.xml_v2)
  env = gymnasium.make(cfg.gym_id, **kwargs)
  return D4RLv2(env, cfg.healthy_reward) if d4rl_v2 else env


@dataclasses.dataclass
class HostCollectors:
  """Mutable collector state: one live env per seed (episodes continue across calls)."""
  envs: list[gymnasium.Env]
  obs: np.ndarray  # [S, obs_dim] float64, the current observation of each env
  episode_return: np.ndarray  # [S], return so far of each env's current episode
  rng: np.random.Generator  # the policy's sampling noise


def env_seeds(seed: int, n: int) -> list[int]:
  """`n` independent reset seeds derived from `seed`."""
  return [int(s) for s in np.random.SeedSequence(seed).generate_state(n)]


_PHYSICS = mujoco.mjtState.mjSTATE_INTEGRATION  # time, qpos, qvel, act, warm start, ctrl, ...


def _time_limit(env) -> TimeLimit:
  while not isinstance(env, TimeLimit):
    env = env.env
  return env


def _physics(env) -> np.ndarray:
  u = env.unwrapped
  state = np.empty(mujoco.mj_stateSize(u.model, _PHYSICS))
  mujoco.mj_getState(u.model, u.data, state, _PHYSICS)
  return state


class GymnasiumBackend:
  """EnvBackend over `gymnasium.make('<Task>-v5')` envs."""
  kind = "gymnasium"

  def __init__(self, name: str, d4rl_v2: bool = False, reset_noise_scale: float | None = None):
    self._make = lambda: make_gym_env(name, d4rl_v2, reset_noise_scale)
    probe = self._make()
    self.spec = EnvSpec(name, obs_dim=probe.observation_space.shape[0],
                        act_dim=probe.action_space.shape[0],
                        max_episode_steps=probe.spec.max_episode_steps)
    self._eval_envs: list[gymnasium.Env] = [probe]

  def init_collectors(self, num_seeds: int, seed: int) -> HostCollectors:
    """One env per seed, reset with seeds derived from `seed`."""
    seeds = env_seeds(seed, num_seeds + 1)
    envs = [self._make() for _ in range(num_seeds)]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, seeds)])
    return HostCollectors(envs, obs, np.zeros(num_seeds), np.random.default_rng(seeds[-1]))

  def save_collectors(self, c: HostCollectors) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Each env's last obs, episode return and full MuJoCo integration state (mj_getState), and
    the RNG states and TimeLimit counters (JSON-able meta)."""
    arrays = {"collectors/obs": c.obs.copy(), "collectors/episode_return": c.episode_return.copy(),
              "collectors/physics": np.stack([_physics(env) for env in c.envs])}
    meta = {"policy_rng": c.rng.bit_generator.state,
            "env_rngs": [env.unwrapped.np_random.bit_generator.state for env in c.envs],
            "elapsed_steps": [_time_limit(env)._elapsed_steps for env in c.envs]}
    return arrays, meta

  def restore_collectors(self, c: HostCollectors, arrays, meta, source: str) -> HostCollectors:
    """Fresh collectors `c` set to `save_collectors`' state; ValueError when the physics state
    does not fit this env's model."""
    for env, state, rng, steps in zip(c.envs, arrays["collectors/physics"], meta["env_rngs"],
                                      meta["elapsed_steps"]):
      u = env.unwrapped
      size = mujoco.mj_stateSize(u.model, _PHYSICS)
      if state.shape != (size,):
        raise ValueError(f"collector physics state has {state.shape[0]} values, this env's model "
                         f"has {size} (another MuJoCo version or env XML?)")
      mujoco.mj_setState(u.model, u.data, state, _PHYSICS)
      u.np_random.bit_generator.state = rng
      _time_limit(env)._elapsed_steps = steps
    c.obs[:] = arrays["collectors/obs"]
    c.episode_return[:] = arrays["collectors/episode_return"]
    c.rng.bit_generator.state = meta["policy_rng"]
    return c

  def collect(self, policy: Policy, params: Any, collectors: HostCollectors, num_steps: int
              ) -> tuple[dict[str, np.ndarray], HostCollectors, dict[str, Any]]:
    """Steps every seed's env `num_steps` times with stochastic actions (see base.py)."""
    c = collectors
    num_seeds = len(c.envs)
    out = {k: np.zeros((num_seeds, num_steps, self.spec.obs_dim), np.float32)
           for k in ("observations", "next_observations")}
    out["actions"] = np.zeros((num_seeds, num_steps, self.spec.act_dim), np.float32)
    for k in ("rewards", "terminals", "timeouts"):
      out[k] = np.zeros((num_seeds, num_steps), np.float32)
    episode_returns: list[list[float]] = [[] for _ in range(num_seeds)]
    for t in range(num_steps):
      actions = policy.act_numpy(params, c.obs[:, None].astype(np.float32), c.rng, False)[:, 0]
      out["observations"][:, t] = c.obs
      out["actions"][:, t] = actions
      for s, env in enumerate(c.envs):
        obs, reward, terminated, truncated, _ = env.step(actions[s])
        out["rewards"][s, t] = reward
        out["next_observations"][s, t] = obs
        out["terminals"][s, t] = terminated
        out["timeouts"][s, t] = truncated and not terminated
        c.episode_return[s] += reward
        if terminated or truncated:
          episode_returns[s].append(float(c.episode_return[s]))
          c.episode_return[s] = 0.0
          obs, _ = env.reset()
        c.obs[s] = obs
    return out, c, {"episode_returns": episode_returns}

  def evaluate(self, policy: Policy, params: Any, num_episodes: int, seed: int) -> np.ndarray:
    """`num_episodes` deterministic episodes per seed, all S*E envs in lockstep -> [S, E]."""
    num_seeds = _leading_dim(params)
    n = num_seeds * num_episodes
    while len(self._eval_envs) < n:
      self._eval_envs.append(self._make())
    envs = self._eval_envs[:n]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, env_seeds(seed, n))])
    returns, running = np.zeros(n), np.ones(n, bool)
    rng = np.random.default_rng(seed)
    while running.any():
      batch = obs.reshape(num_seeds, num_episodes, -1).astype(np.float32)
      actions = policy.act_numpy(params, batch, rng, True).reshape(n, -1)
      for i in np.flatnonzero(running):
        obs[i], reward, terminated, truncated, _ = envs[i].step(actions[i])
        returns[i] += reward
        running[i] = not (terminated or truncated)
    return returns.reshape(num_seeds, num_episodes)


def _leading_dim(params: Any) -> int:
  """The seed axis S of a params pytree."""
  return int(np.shape(jax.tree.leaves(params)[0])[0])
