"""Environments: Gymnasium v5 Hopper / Walker2d / HalfCheetah on the host or in MJX.

  env = make('hopper')                     # GymnasiumBackend (CPU default, the reference)
  env = make('hopper', backend='mjx')      # MJXBackend (jitted lax.scan on any JAX device)
  collectors = env.init_collectors(num_seeds, seed)
  transitions, collectors, info = env.collect(policy, params, collectors, num_steps)
  returns = env.evaluate(policy, params, num_episodes, seed)   # [S, E]
"""
from __future__ import annotations

from adaptive_q.envs.base import TRANSITION_KEYS, EnvBackend, EnvSpec, Policy
from adaptive_q.envs.gymnasium_backend import GymnasiumBackend
from adaptive_q.envs.mjx_backend import MJXBackend, rollout
from adaptive_q.envs.mjx_env import EnvState, MJXEnv

ENV_SPECS = {
    "hopper": EnvSpec("hopper", obs_dim=11, act_dim=3),
    "walker2d": EnvSpec("walker2d", obs_dim=17, act_dim=6),
    "halfcheetah": EnvSpec("halfcheetah", obs_dim=17, act_dim=6),
}
BACKENDS = {"gymnasium": GymnasiumBackend, "mjx": MJXBackend}


def make(name: str, backend: str = "gymnasium", **kwargs) -> EnvBackend:
  """The backend `backend` for env `name`; kwargs go to the backend's constructor
  (both take d4rl_v2 and reset_noise_scale; mjx also iterations and ls_iterations)."""
  if name not in ENV_SPECS:
    raise ValueError(f"unknown env {name!r}; valid names: {sorted(ENV_SPECS)}")
  if backend not in BACKENDS:
    raise ValueError(f"unknown env backend {backend!r}; valid backends: {sorted(BACKENDS)}")
  return BACKENDS[backend](name, **kwargs)


__all__ = ["ENV_SPECS", "BACKENDS", "TRANSITION_KEYS", "EnvBackend", "EnvSpec", "EnvState",
           "GymnasiumBackend", "MJXBackend", "MJXEnv", "Policy", "make", "rollout"]
