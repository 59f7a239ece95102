"""The environment interface every backend implements.

A backend owns `num_seeds` persistent collector envs (one per seed, episodes continue across
calls, as in Algorithm 1 where each iteration explores T_on more steps) and runs evaluation
episodes for all seeds at once. Arrays that cross this interface have a leading seed axis S.

Transitions returned by `collect` (all float32, shape [S, T, ...]):
  observations, actions, rewards, next_observations,
  terminals  1.0 where the env terminated (fell over): the bootstrap is cut;
  timeouts   1.0 where the episode hit its time limit without terminating; next_observations
             still holds the true final observation, so the transition is a normal one.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import numpy as np

TRANSITION_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


class EnvWorkerError(RuntimeError):
  """A process that steps a backend's envs died or failed; the backend cannot continue."""


@dataclasses.dataclass(frozen=True)
class EnvSpec:
  name: str  # 'hopper' | 'walker2d' | 'halfcheetah'
  obs_dim: int
  act_dim: int
  max_episode_steps: int = 1000


class Policy(Protocol):
  """What a backend needs from the agent. `params` carries a leading seed axis S."""

  def act_numpy(self, params: Any, obs: np.ndarray, rng: np.random.Generator,
                deterministic: bool) -> np.ndarray:
    """obs [S, n, obs_dim] -> actions [S, n, act_dim] in [-1, 1], in NumPy on the host."""

  def act_jax(self, params: Any, obs, key, deterministic: bool):
    """The same map as a jittable JAX function (used by device backends under lax.scan)."""


class EnvBackend(Protocol):
  spec: EnvSpec
  kind: str  # the backend's name in checkpoints: 'gymnasium' | 'mjx'

  def init_collectors(self, num_seeds: int, seed: int) -> Any:
    """Resets one persistent env per seed; returns the collector state."""

  def collect(self, policy: Policy, params: Any, collectors: Any, num_steps: int
              ) -> tuple[dict[str, np.ndarray], Any, dict[str, Any]]:
    """Steps every seed's env `num_steps` times with stochastic actions, auto-resetting at
    episode ends. Returns (transitions [S, num_steps, ...], new collector state, info) where
    info['episode_returns'] is a list (per seed) of returns of episodes finished in the call."""

  def evaluate(self, policy: Policy, params: Any, num_episodes: int, seed: int) -> np.ndarray:
    """Runs `num_episodes` deterministic episodes per seed; returns undiscounted returns [S, E]."""

  def save_collectors(self, collectors: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The collector state as (named arrays, JSON-able meta), for checkpoints."""

  def restore_collectors(self, collectors: Any, arrays: dict[str, np.ndarray],
                         meta: dict[str, Any], source: str) -> Any:
    """Freshly initialised `collectors` set to `save_collectors`' state; ValueError (or
    adaptive_q.checkpoint.CheckpointError) when it does not fit this env."""
