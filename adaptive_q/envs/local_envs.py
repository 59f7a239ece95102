"""The host env group: Gymnasium's v5 MuJoCo envs made (`make_gym_env`) and stepped one after
another in this process (`LocalEnvs`), with their full state read and restored.

The sequential backend (adaptive_q/envs/gymnasium_backend.py) runs `LocalEnvs` in-process and
each worker of adaptive_q/envs/pool.py runs it on its shard, so both step the same code.
"""
from __future__ import annotations

import os
from typing import Callable

import gymnasium
import mujoco
import numpy as np
from gymnasium.wrappers import TimeLimit

from adaptive_q.envs.tasks import env_task

PHYSICS = mujoco.mjtState.mjSTATE_INTEGRATION  # time, qpos, qvel, act, warm start, ctrl, ...
ASSET_DIR = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets")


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


def _time_limit(env) -> TimeLimit:
  while not isinstance(env, TimeLimit):
    env = env.env
  return env


def _physics(env) -> np.ndarray:
  u = env.unwrapped
  state = np.empty(mujoco.mj_stateSize(u.model, PHYSICS))
  mujoco.mj_getState(u.model, u.data, state, PHYSICS)
  return state


class LocalEnvs:
  """A group of envs stepped one after another in this process: the sequential backend's
  collectors (auto_reset) and evaluation envs, and each pool worker's shard of them. Envs are
  made on demand and kept; a reset with n seeds makes the group its first n envs (a reset with a
  seed fixes an env's whole state, so a reused env behaves as a fresh one)."""

  def __init__(self, make: Callable[[], gymnasium.Env], auto_reset: bool, envs=()):
    self.make, self.auto_reset, self.envs, self.size = make, auto_reset, list(envs), 0

  def reset(self, seeds) -> np.ndarray:
    """Resets env i with seeds[i]; returns the observations [n, obs_dim] (float64)."""
    while len(self.envs) < len(seeds):
      self.envs.append(self.make())
    self.size = len(seeds)
    return np.stack([env.reset(seed=int(s))[0] for env, s in zip(self.envs, seeds)])

  def step(self, actions: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, ...]:
    """Steps each active env (mask [n]) with its row of `actions` [k, act_dim] (one per active
    env, in order) -> (next_obs [k, obs_dim], rewards [k], terminated [k], truncated [k],
    obs [k, obs_dim]): next_obs is the step's own observation, obs the one to act on next (the
    reset observation after an episode end when auto_reset, else next_obs)."""
    next_obs, rewards, terminated, truncated, obs = [], [], [], [], []
    for i, action in zip(np.flatnonzero(active), actions):
      env = self.envs[i]
      o, reward, term, trunc, _ = env.step(action)
      for out, value in zip((next_obs, rewards, terminated, truncated), (o, reward, term, trunc)):
        out.append(value)
      if self.auto_reset and (term or trunc):
        o, _ = env.reset()
      obs.append(o)
    return (np.stack(next_obs), np.array(rewards, np.float64), np.array(terminated, bool),
            np.array(truncated, bool), np.stack(obs))

  def states(self) -> tuple[np.ndarray, list, list]:
    """Each env's full MuJoCo integration state (mj_getState) [n, k], its RNG state and its
    TimeLimit counter."""
    envs = self.envs[:self.size]
    return (np.stack([_physics(env) for env in envs]),
            [env.unwrapped.np_random.bit_generator.state for env in envs],
            [_time_limit(env)._elapsed_steps for env in envs])

  def set_states(self, physics: np.ndarray, rngs: list, elapsed: list) -> None:
    """The inverse of `states`."""
    for env, state, rng, steps in zip(self.envs[:self.size], physics, rngs, elapsed):
      u = env.unwrapped
      mujoco.mj_setState(u.model, u.data, np.ascontiguousarray(state, np.float64), PHYSICS)
      u.np_random.bit_generator.state = rng
      _time_limit(env)._elapsed_steps = int(steps)

