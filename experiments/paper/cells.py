"""What the committed runs hold for each cell of a campaign: seeds done out of planned, each done
seed's max and final normalized score (summary.json) and its curve (metrics.jsonl).

A cell here is (task, column) with all its seeds; a seed is learner `seed - first` of the run
directory that holds it (a run packs seeds first..last), in this campaign's folder or in the one
it reuses (grid.locate).
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Optional

import numpy as np

from experiments.campaign import grid
from experiments.campaign import spec as campaign_spec


@dataclasses.dataclass
class Cell:
  task: str
  column: str
  planned: tuple               # the seeds the campaign plans for it
  homes: tuple                 # "campaign/task/column" of each run folder its seeds live in
  done: list = dataclasses.field(default_factory=list)     # seeds with a finished run
  partial: list = dataclasses.field(default_factory=list)  # seeds of an unfinished run
  max_scores: list = dataclasses.field(default_factory=list)    # per done seed (summary.json)
  final_scores: list = dataclasses.field(default_factory=list)  # per done seed (summary.json)
  steps: Optional[np.ndarray] = None                        # online steps of the records [E]
  curves: list = dataclasses.field(default_factory=list)   # per done seed: normalized scores [E]

  def curve_array(self) -> np.ndarray:
    """[E, done seeds]; the seeds' records must be at the same online steps."""
    return np.stack(self.curves, axis=1)


def _read_run(path: str) -> tuple:
  """(summary.json, online steps [E], normalized scores [E, S]) of a finished run directory."""
  with open(os.path.join(path, "summary.json")) as f:
    summary = json.load(f)
  with open(os.path.join(path, "metrics.jsonl")) as f:
    records = [json.loads(line) for line in f if line.strip()]
  return (summary, np.array([r["env_steps"] for r in records]),
          np.array([r["normalized_score"] for r in records], dtype=float).reshape(len(records), -1))


def campaign_cells(campaign: campaign_spec.Campaign, root: str) -> dict:
  """{(task, column): Cell} for every cell of the campaign, from the runs under `root`."""
  located = grid.locate(campaign, root)
  out, cache = {}, {}
  for task in campaign.tasks:
    for column in campaign.columns:
      keys = [(task, column, s) for s in campaign.seeds]
      homes = tuple(dict.fromkeys(str(located[k].home) for k in keys))
      cell = out[(task, column)] = Cell(task, column, campaign.seeds, homes)
      for key in keys:
        run = located[key].run
        if run is None:
          continue
        if not run.done:
          cell.partial.append(key[2])
          continue
        if run.path not in cache:
          cache[run.path] = _read_run(run.path)
        summary, steps, scores = cache[run.path]
        k = key[2] - run.seeds[0]
        if cell.steps is not None and not np.array_equal(cell.steps, steps):
          raise campaign_spec.CampaignError(f"{run.path} evaluates at other online steps than the other "
                                   f"runs of {task} {column}; their curves cannot be averaged")
        cell.steps = steps
        cell.done.append(key[2])
        cell.max_scores.append(summary["max_normalized_score"]["per_seed"][k])
        cell.final_scores.append(summary["final_normalized_score"]["per_seed"][k])
        cell.curves.append(scores[:, k])
  return out


def mean_std(values: list) -> Optional[tuple]:
  """(mean, std over seeds) as summary.json computes them (numpy's std, ddof 0), None if empty."""
  if not values:
    return None
  a = np.asarray(values, dtype=float)
  return float(a.mean()), float(a.std())
