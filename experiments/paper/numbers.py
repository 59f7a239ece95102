"""The paper's own numbers, transcribed: Table 1 (section 5.2).

Each entry is the max over training of the D4RL-normalized test score, mean and std over five
seeds, D4RL v0 datasets, 90K online steps (GCQL, CQL, REDQ). AWAC's numbers are not the paper's
runs: they are copied from AWAC's own paper (Nair et al., 2020) at 500K online steps, one number
each, and the paper gives none for the medium-replay datasets (None). tests/test_paper.py checks
every number against the table's text in the paper.
"""
from __future__ import annotations

from typing import Optional, Union

TABLE1_METHODS = ("gcql", "cql", "redq", "awac")

# Rows in the paper's order; (mean, std), or AWAC's single number.
TABLE1 = {
    "walker2d_random": {"gcql": (53, 27), "cql": (16, 9), "redq": (19, 3), "awac": 12},
    "hopper_random": {"gcql": (84, 40), "cql": (11, 1), "redq": (12, 17), "awac": 63},
    "halfcheetah_random": {"gcql": (100, 2), "cql": (46, 4), "redq": (34, 1), "awac": 53},
    "walker2d_medium": {"gcql": (94, 6), "cql": (83, 1), "redq": (5, 3), "awac": 80},
    "hopper_medium": {"gcql": (105, 1), "cql": (100, 1), "redq": (3, 1), "awac": 91},
    "halfcheetah_medium": {"gcql": (66, 3), "cql": (42, 0), "redq": (46, 1), "awac": 41},
    "walker2d_expert": {"gcql": (117, 2), "cql": (113, 1), "redq": (6, 1), "awac": 103},
    "hopper_expert": {"gcql": (114, 1), "cql": (113, 1), "redq": (12, 6), "awac": 112},
    "halfcheetah_expert": {"gcql": (110, 0), "cql": (108, 1), "redq": (1, 0), "awac": 106},
    "walker2d_medium_expert": {"gcql": (117, 4), "cql": (113, 1), "redq": (12, 3), "awac": 78},
    "hopper_medium_expert": {"gcql": (115, 1), "cql": (114, 0), "redq": (40, 15), "awac": 112},
    "halfcheetah_medium_expert": {"gcql": (107, 1), "cql": (95, 2), "redq": (9, 3), "awac": 41},
    "walker2d_medium_replay": {"gcql": (114, 6), "cql": (64, 5), "redq": (53, 11), "awac": None},
    "hopper_medium_replay": {"gcql": (96, 9), "cql": (39, 4), "redq": (38, 9), "awac": None},
    "halfcheetah_medium_replay": {"gcql": (59, 2), "cql": (50, 0), "redq": (50, 1),
                                  "awac": None},
}

Number = Union[tuple, int, None]


def table1_text(task: str, method: str) -> str:
  """The paper's Table 1 entry as it prints it ('53±27', AWAC's '12'), '' where it gives none."""
  value: Optional[Number] = TABLE1.get(task, {}).get(method)
  if value is None:
    return ""
  return f"{value[0]}±{value[1]}" if isinstance(value, tuple) else str(value)


def outside(task: str, method: str, mean: float) -> str:
  """'below' or 'above' when `mean` (ours, the max normalized score's mean over the seeds done)
  lies outside the paper's mean ± std for that cell, '' inside it or where the paper gives no
  std (AWAC's single numbers, the medium-replay rows it leaves out)."""
  value = TABLE1.get(task, {}).get(method)
  if not isinstance(value, tuple):
    return ""
  low, high = value[0] - value[1], value[0] + value[1]
  return "below" if mean < low else "above" if mean > high else ""
