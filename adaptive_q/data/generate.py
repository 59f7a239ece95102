"""Behaviour datasets from Gymnasium v5 MuJoCo envs, in D4RL's conventions.

Follows D4RL `scripts/generation/mujoco/collect_data.py`: episodes of at most 1000 steps;
`timeouts` is true on the 1000th step (checked first), `terminals` on an earlier fall;
`infos/qpos`/`infos/qvel` hold the MuJoCo state before the step; only complete episodes are
appended until `num_transitions` rows exist, then the file is cut there (so it ends inside an
episode). Several envs run in lockstep so a policy acts on a batch of observations; each env's
episodes are stored whole, in the order they finish.
"""
from __future__ import annotations

from typing import Callable, Mapping

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from adaptive_q.data.d4rl import DatasetError, REQUIRED_KEYS, MAX_EPISODE_STEPS
from adaptive_q.envs.tasks import ENVS

STITCH_KEYS = ("observations", "next_observations", "actions", "rewards", "terminals", "timeouts",
               "infos/action_log_probs", "infos/qpos", "infos/qvel")

# act_fn(observations [n, obs_dim] float32, rng) -> (actions [n, act_dim], log_probs [n])
ActFn = Callable[[np.ndarray, np.random.Generator], tuple[np.ndarray, np.ndarray]]


def make_env(env_name: str) -> gym.Env:
  """The bare Gymnasium v5 MuJoCo env (no wrappers; the caller enforces the time limit)."""
  if env_name not in ENVS:
    raise ValueError(f"Unknown env {env_name!r}; valid envs are {sorted(ENVS)}.")
  return gym.make(ENVS[env_name].gym_id).unwrapped


def uniform_policy(action_space: gym.spaces.Box) -> ActFn:
  """Uniform random actions in the box with the constant log-prob log(1/prod(high-low))."""
  low = action_space.low.astype(np.float64)
  width = action_space.high.astype(np.float64) - low
  log_prob = np.float32(np.log(1.0 / np.prod(width)))

  def act(obs: np.ndarray, rng: np.random.Generator):
    # low + width * U[0, 1) is what Generator.uniform computes, without its per-call overhead.
    actions = (low + width * rng.random((len(obs),) + low.shape)).astype(np.float32)
    return actions, np.full(len(obs), log_prob, dtype=np.float32)

  return act


class _Episodes:
  """Output arrays filled with whole episodes until `capacity` rows exist."""

  def __init__(self, capacity: int, obs_dim: int, act_dim: int, nq: int, nv: int, progress: bool):
    shapes = {"observations": (obs_dim,), "actions": (act_dim,), "rewards": (),
              "next_observations": (obs_dim,), "infos/qpos": (nq,), "infos/qvel": (nv,),
              "infos/action_log_probs": ()}
    self.arrays = {k: np.zeros((capacity,) + s, np.float32) for k, s in shapes.items()}
    self.arrays["terminals"] = np.zeros(capacity, bool)
    self.arrays["timeouts"] = np.zeros(capacity, bool)
    self.size, self.capacity = 0, capacity
    self.bar = tqdm(total=capacity, unit="step", disable=not progress)

  def add(self, episode: Mapping[str, np.ndarray], length: int) -> None:
    """Appends the first `length` rows of a finished episode's buffer (cut at capacity) and flags
    its last row: a timeout at the 1000th step, else a terminal."""
    n = min(length, self.capacity - self.size)
    rows = slice(self.size, self.size + n)
    for k, v in episode.items():
      self.arrays[k][rows] = v[:n]
    if n == length:
      self.arrays["timeouts" if length == MAX_EPISODE_STEPS else "terminals"][rows.stop - 1] = True
    self.size += n
    self.bar.update(n)

  @property
  def full(self) -> bool:
    return self.size >= self.capacity


def _step(env: gym.Env, buf: Mapping[str, np.ndarray], t: int, obs: np.ndarray,
          action: np.ndarray, log_prob: float) -> tuple[np.ndarray, bool]:
  """Steps the env and records row t of its episode buffer (state before the step, action,
  outcome). Returns (next observation, whether the episode ended: a fall or the 1000th step)."""
  buf["observations"][t] = obs
  buf["actions"][t] = action
  buf["infos/action_log_probs"][t] = log_prob
  buf["infos/qpos"][t] = env.data.qpos
  buf["infos/qvel"][t] = env.data.qvel
  next_obs, reward, terminated, _, _ = env.step(action)
  buf["rewards"][t] = reward
  buf["next_observations"][t] = next_obs
  return next_obs, terminated or t + 1 == MAX_EPISODE_STEPS


def generate_policy_dataset(env_name: str, act_fn: ActFn, num_transitions: int, seed: int,
                            num_envs: int = 16, progress: bool = False) -> dict[str, np.ndarray]:
  """Rolls out a stochastic behaviour policy in `num_envs` lockstep envs; returns D4RL arrays.

  Keys: observations, actions, rewards, next_observations, terminals, timeouts, infos/qpos,
  infos/qvel, infos/action_log_probs; exactly `num_transitions` rows, float32 (flags bool).
  Actions are stored as `act_fn` returns them (MuJoCo clamps ctrl to [-1, 1]; the ctrl cost
  sees the raw action). Episodes still running when the file is full are dropped.
  """
  if num_transitions < 1:
    raise ValueError(f"num_transitions must be >= 1, got {num_transitions}.")
  envs = [make_env(env_name) for _ in range(num_envs)]
  act_seq, env_seq = np.random.SeedSequence(seed).spawn(2)
  rng = np.random.default_rng(act_seq)
  obs = np.stack([e.reset(seed=int(s))[0] for e, s in zip(envs, env_seq.generate_state(num_envs))])
  obs_dim, act_dim = obs.shape[1], envs[0].action_space.shape[0]
  nq, nv = envs[0].model.nq, envs[0].model.nv
  out = _Episodes(num_transitions, obs_dim, act_dim, nq, nv, progress)
  buffers = [{k: np.zeros((MAX_EPISODE_STEPS,) + v.shape[1:], np.float32)
              for k, v in out.arrays.items() if k not in ("terminals", "timeouts")}
             for _ in envs]
  steps = np.zeros(num_envs, int)
  while not out.full:
    actions, log_probs = act_fn(obs.astype(np.float32), rng)
    for k, env in enumerate(envs):
      next_obs, done = _step(env, buffers[k], steps[k], obs[k], actions[k], log_probs[k])
      steps[k] += 1
      if done:
        if not out.full:
          out.add(buffers[k], steps[k])
        next_obs, _ = env.reset()
        steps[k] = 0
      obs[k] = next_obs
  out.bar.close()
  for env in envs:
    env.close()
  return out.arrays


def generate_random(env_name: str, num_transitions: int, seed: int, num_envs: int = 1,
                    progress: bool = False) -> dict[str, np.ndarray]:
  """D4RL-style random dataset: uniform actions in the action box (D4RL's
  `env.action_space.sample()`), with the constant `infos/action_log_probs`. One env by default,
  as in D4RL (lockstep envs only help batched policies)."""
  act_fn = uniform_policy(make_env(env_name).action_space)
  return generate_policy_dataset(env_name, act_fn, num_transitions, seed, num_envs, progress)


def stitch_medium_expert(medium: Mapping[str, np.ndarray], expert: Mapping[str, np.ndarray],
                         maxlen: int = 2_000_000) -> dict[str, np.ndarray]:
  """D4RL's `stitch_dataset.py`: medium up to its last terminal-or-timeout row, then expert,
  capped at `maxlen` rows. Keeps the D4RL per-step keys present in both inputs."""
  for name, d in (("medium", medium), ("expert", expert)):
    missing = [k for k in REQUIRED_KEYS + ("timeouts",) if k not in d]
    if missing:
      raise DatasetError(f"stitch_medium_expert: the {name} dataset lacks {missing}.")
  ends = np.flatnonzero((medium["terminals"] != 0) | (medium["timeouts"] != 0))
  if len(ends) == 0:
    raise DatasetError("stitch_medium_expert: the medium dataset has no terminal or timeout, so "
                       "it holds no complete episode to keep.")
  n = ends[-1] + 1
  keys = [k for k in STITCH_KEYS if k in medium and k in expert]
  return {k: np.concatenate([medium[k][:n], expert[k]])[:maxlen] for k in keys}
