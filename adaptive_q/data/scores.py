"""D4RL reference scores and the normalized score.

The constants (each env's row in adaptive_q.envs.tasks) are D4RL's REF_MIN_SCORE (random policy)
and REF_MAX_SCORE (expert policy) from `d4rl/infos.py`; every dataset of an env (random ... expert, v0-v2) shares them. They were measured
in the mujoco-py v2 envs, so normalizing Gymnasium v5 returns with them is approximate (the v5
Hopper/Walker2d give no healthy bonus on the terminal step, and Walker2d-v5 has 1.9 friction on
both feet).
"""
from __future__ import annotations

import numpy as np

from adaptive_q.envs.tasks import ENVS


def reference_scores(env: str) -> tuple[float, float]:
  """Returns (ref_min_score, ref_max_score) of `env` ('hopper' | 'walker2d' | 'halfcheetah')."""
  if env not in ENVS:
    raise ValueError(f"No D4RL reference scores for env {env!r}; valid envs are "
                     f"{sorted(ENVS)}.")
  return ENVS[env].ref_min_score, ENVS[env].ref_max_score


def normalized_score(env: str, returns):
  """D4RL-normalized score 100 * (R - min) / (max - min) of undiscounted episode returns.

  `returns` may be a scalar or any array; the result has the same shape (float64).
  """
  lo, hi = reference_scores(env)
  return 100.0 * (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo)
