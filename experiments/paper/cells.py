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
  damaged: list = dataclasses.field(default_factory=list)  # seeds of a run that cannot be read
  notes: list = dataclasses.field(default_factory=list)    # why: a line per damaged run

  def curve_array(self) -> np.ndarray:
    """[E, done seeds]; the seeds' records must be at the same online steps."""
    return np.stack(self.curves, axis=1)


def _read_run(path: str, seeds: int, evaluations: int) -> tuple:
  """(max scores [S], final scores [S] (summary.json), online steps [E], normalized scores
  [E, S] (metrics.jsonl)) of a finished run directory of `seeds` seeds and `evaluations`
  records; ValueError naming the file that lacks them (a key, a short per_seed, a torn line,
  a record: grid.run_damage's and more)."""
  file = "summary.json"
  try:
    with open(os.path.join(path, file)) as f:
      summary = json.load(f)
    best, final = (np.array(summary[k]["per_seed"], dtype=float)
                   for k in ("max_normalized_score", "final_normalized_score"))
    if best.shape != (seeds,) or final.shape != (seeds,):
      raise ValueError(f"per_seed holds {best.size} and {final.size} scores for {seeds} seeds")
    file = "metrics.jsonl"
    with open(os.path.join(path, file)) as f:
      records = [json.loads(line) for line in f if line.strip()]
    steps = np.array([r["env_steps"] for r in records])
    scores = np.array([r["normalized_score"] for r in records], dtype=float)
    if scores.shape != (evaluations, seeds):
      raise ValueError(f"it holds {len(records)} records of scores {scores.shape[1:]} where "
                       f"the run's config plans {evaluations} of {seeds} seeds")
  except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
    raise ValueError(f"{os.path.join(path, file)} cannot be read ({type(e).__name__}: {e})")
  return best, final, steps, scores


def _left_out(cell: "Cell", why: str, seed: int) -> None:
  """Seed `seed` of `run` does not count: noted on its cell (a line per run)."""
  cell.damaged.append(seed)
  note = f"damaged: {why}; left out of {cell.task} {cell.column}"
  if note not in cell.notes:
    cell.notes.append(note)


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
        if run.damaged:
          _left_out(cell, f"{os.path.join(run.path, run.damaged_file)} cannot be read "
                               f"({run.damaged})", key[2])
          continue
        if not run.done:
          cell.partial.append(key[2])
          continue
        if run.path not in cache:
          try:
            cache[run.path] = _read_run(run.path, len(run.seeds), run.total_evaluations)
          except ValueError as e:
            cache[run.path] = str(e)
        if isinstance(cache[run.path], str):
          _left_out(cell, cache[run.path], key[2])
          continue
        best, final, steps, scores = cache[run.path]
        k = key[2] - run.seeds[0]
        if cell.steps is not None and not np.array_equal(cell.steps, steps):
          _left_out(cell, f"{run.path} evaluates at other online steps than the other runs of "
                          "its cell (their curves cannot be averaged)", key[2])
          continue
        cell.steps = steps
        cell.done.append(key[2])
        cell.max_scores.append(float(best[k]))
        cell.final_scores.append(float(final[k]))
        cell.curves.append(scores[:, k])
  return out


def mean_std(values: list) -> Optional[tuple]:
  """(mean, std over seeds) as summary.json computes them (numpy's std, ddof 0), None if empty."""
  if not values:
    return None
  a = np.asarray(values, dtype=float)
  return float(a.mean()), float(a.std())
