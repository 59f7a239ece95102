"""What a run leaves in its workdir: config.json, metrics.jsonl (one line per evaluation) and
summary.json. Finished results are never overwritten unless asked to."""
from __future__ import annotations

import json
import os
from typing import Any, Iterable

import numpy as np


class ResultsExist(FileExistsError):
  pass


def _atomic_write(path: str, text: str) -> None:
  tmp = f"{path}.tmp.{os.getpid()}"
  with open(tmp, "w") as f:
    f.write(text)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


class RunRecords:
  def __init__(self, workdir: str, overwrite: bool = False):
    self.workdir = workdir
    os.makedirs(workdir, exist_ok=True)
    if not os.access(workdir, os.W_OK):
      raise PermissionError(f"workdir {workdir} is not writable; pass a writable --workdir")
    self.metrics_path = os.path.join(workdir, "metrics.jsonl")
    self.summary_path = os.path.join(workdir, "summary.json")
    if os.path.exists(self.summary_path) and not overwrite:
      raise ResultsExist(f"{self.summary_path} holds a finished run; pass --overwrite to replace "
                         "it or choose another --workdir")

  def write_config(self, config: dict[str, Any]) -> None:
    _atomic_write(os.path.join(self.workdir, "config.json"), json.dumps(config, indent=2) + "\n")

  def start_metrics(self, keep: int = 0) -> None:
    """Truncates metrics.jsonl to its first `keep` records (0: a fresh file)."""
    lines = self.read_metrics()[:keep]
    _atomic_write(self.metrics_path, "".join(json.dumps(r) + "\n" for r in lines))

  def append(self, record: dict[str, Any]) -> None:
    with open(self.metrics_path, "a") as f:
      f.write(json.dumps(record) + "\n")
      f.flush()
      os.fsync(f.fileno())

  def read_metrics(self) -> list[dict[str, Any]]:
    if not os.path.exists(self.metrics_path):
      return []
    with open(self.metrics_path) as f:
      return [json.loads(line) for line in f if line.strip()]

  def write_summary(self, summary: dict[str, Any]) -> None:
    _atomic_write(self.summary_path, json.dumps(summary, indent=2) + "\n")


def summarize(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
  """Max over training (as the paper's Table 1) and final normalized score, per seed and
  mean/std over seeds."""
  records = list(records)
  scores = np.array([r["normalized_score"] for r in records])  # [evals, S]
  best, final = scores.max(0), scores[-1]
  stat = lambda x: {"mean": float(x.mean()), "std": float(x.std()), "per_seed": x.tolist()}
  return {"max_normalized_score": stat(best), "final_normalized_score": stat(final),
          "final_return": stat(np.array(records[-1]["eval_return"])),
          "evaluations": len(records), "updates": records[-1]["updates"],
          "env_steps": records[-1]["env_steps"], "wall_time": records[-1]["wall_time"]}
