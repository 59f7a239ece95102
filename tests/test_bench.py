"""experiments.bench: the reference step timed beside the current one, on the CPU at toy size."""
import json
import os
import subprocess

import pytest
from absl import app

from tests import in_process

REPO = in_process.REPO
TOY = ["--profile=quick", "--updates=2", "--repeats=1", "--dataset_size=500", "--naive_updates=0",
       "--capacity_variants=default"]


def test_base_rows_beside_current_rows_and_the_ref_in_the_json(tmp_path):
  """baseline.sh writes HEAD's adaptive_q as adaptive_q_base with its hash in REF; bench times
  every gcql case on it (code=base) just before the current step (code=current), one process."""
  base_dir = tmp_path / "baseline"
  subprocess.run(["bash", "experiments/baseline.sh", "HEAD", str(base_dir)], cwd=REPO, check=True,
                 capture_output=True)
  head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                        check=True).stdout.strip()
  path = tmp_path / "bench.json"
  assert in_process.main("bench", "--algos=gcql,redq", "--base_algos=gcql", "--seeds=1",
                         f"--baseline_dir={base_dir}", f"--out={path}", *TOY) == 0
  out = json.load(open(path))
  assert out["base"]["ref"] == head and out["base"]["algos"] == ["gcql"]
  cases = [(r["code"], r["algo"], r["num_seeds"]) for r in out["fused"]]
  assert cases == [("base", "gcql", 1), ("current", "gcql", 1), ("current", "redq", 1)]
  assert all("error" not in r and r["updates_per_s_total"] > 0 for r in out["fused"])
  import adaptive_q_base  # the base rows ran the copy, not this checkout's package
  assert os.path.dirname(adaptive_q_base.__file__) == str(base_dir / "adaptive_q_base")


def test_base_algos_without_a_baseline_names_the_fix(tmp_path):
  with pytest.raises(app.UsageError, match="baseline.sh d9295fe"):
    in_process.main("bench", "--algos=gcql", "--base_algos=gcql",
                    f"--baseline_dir={tmp_path}", *TOY)
  with pytest.raises(app.UsageError, match="must be among --algos=gcql"):
    in_process.main("bench", "--algos=gcql", "--base_algos=redq", *TOY)


def test_the_planner_reads_only_the_current_steps_rows(tmp_path):
  """A reference step's row (code=base) and a failed case are no throughput of today's code."""
  from experiments.campaign import timing
  row = lambda rate, **kw: {"algo": "gcql", "compute_dtype": "float32", "num_seeds": 5,
                            "updates_per_s_total": rate, **kw}
  bench = tmp_path / "bench.json"
  bench.write_text(json.dumps({"runs": [{"fused": [
      row(1000.0, code="base"), row(3000.0, code="current"), row(4000.0),  # no code: current
      {"algo": "gcql", "compute_dtype": "float32", "num_seeds": 5, "code": "current",
       "error": "XlaRuntimeError: out of memory"}]}]}))
  model = timing.TimeModel.from_flags(str(bench), [], 1.0, 0.0, 0.0)
  assert model.step_s("gcql", "float32", 5) == (pytest.approx(5 / 3000), "table")
