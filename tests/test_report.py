"""experiments.report: the table is computed from the run's records, the paper's value beside it."""
import json

import numpy as np

from experiments import report


def write_run(path, task, algo, scores):
  path.mkdir()
  (path / "config.json").write_text(json.dumps({"config": {"task": task, "algo": algo}}))
  with open(path / "metrics.jsonl", "w") as f:
    for i, s in enumerate(scores):
      f.write(json.dumps({"env_steps": 1000 * i, "normalized_score": s}) + "\n")


def test_table_max_and_final(tmp_path):
  scores = [[1.0, 3.0], [10.0, 2.0], [4.0, 6.0]]
  write_run(tmp_path / "a", "hopper_random", "gcql", scores)
  run = report.load_run(str(tmp_path / "a"))
  row = report.table([run]).splitlines()[2]
  best, final = np.array([10.0, 6.0]), np.array([4.0, 6.0])
  assert f"{best.mean():.1f} ± {best.std():.1f}" in row and f"{final.mean():.1f} ± {final.std():.1f}" in row
  assert row.endswith("| 84±40 |") and "| 2 | 3 |" in row
