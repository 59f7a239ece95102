"""Environments: Gymnasium v5 Hopper / Walker2d / HalfCheetah on the host or in MJX.

  env = make('hopper')                     # GymnasiumBackend (CPU default, the reference)
  env = make('hopper', backend='mjx')      # MJXBackend (jitted lax.scan on any JAX device)
  env = make('hopper', num_workers=4)      # GymnasiumBackend stepping its envs in 4 processes
  collectors = env.init_collectors(num_seeds, seed)
  transitions, collectors, info = env.collect(policy, params, collectors, num_steps)
  returns = env.evaluate(policy, params, num_episodes, seed)   # [S, E]

Each env's facts are its row in `tasks.ENVS`. The backends (and their simulators) are imported
on first use, so the table and the interface load without them.
"""
from __future__ import annotations

import importlib

from adaptive_q.envs.base import TRANSITION_KEYS, EnvBackend, EnvSpec, EnvWorkerError, Policy
from adaptive_q.envs.tasks import ENVS, env_task

ENV_SPECS = {name: row.spec for name, row in ENVS.items()}
BACKENDS = {"gymnasium": "GymnasiumBackend", "mjx": "MJXBackend"}
_LAZY = {"GymnasiumBackend": "gymnasium_backend", "MJXBackend": "mjx_backend",
         "rollout": "mjx_backend", "EnvState": "mjx_env", "MJXEnv": "mjx_env"}


def __getattr__(name: str):
  if name in _LAZY:
    return getattr(importlib.import_module(f"adaptive_q.envs.{_LAZY[name]}"), name)
  raise AttributeError(f"module 'adaptive_q.envs' has no attribute {name!r}")


def make(name: str, backend: str = "gymnasium", **kwargs) -> EnvBackend:
  """The backend `backend` for env `name`; kwargs go to the backend's constructor
  (both take d4rl_v2 and reset_noise_scale; gymnasium also num_workers and worker_timeout_s,
  mjx iterations and ls_iterations)."""
  env_task(name)
  if backend not in BACKENDS:
    raise ValueError(f"unknown env backend {backend!r}; valid backends: {sorted(BACKENDS)}")
  return __getattr__(BACKENDS[backend])(name, **kwargs)


__all__ = ["ENV_SPECS", "BACKENDS", "TRANSITION_KEYS", "EnvBackend", "EnvSpec", "EnvState",
           "EnvWorkerError",
           "GymnasiumBackend", "MJXBackend", "MJXEnv", "Policy", "make", "rollout"]
