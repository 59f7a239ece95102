"""experiments.report: the table is computed from the run's records, the paper's value beside it."""
import json
import sys

import numpy as np
import pytest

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


def test_runs_of_one_method_are_told_apart(tmp_path):
  for name, algo in (("gcql_a", "gcql"), ("gcql_b", "gcql"), ("cql", "cql")):
    write_run(tmp_path / name, "hopper_random", algo, [[1.0], [2.0]])
  runs = [report.load_run(str(tmp_path / n)) for n in ("gcql_a", "gcql_b", "cql")]
  assert report.labels(runs) == ["gcql (gcql_a)", "gcql (gcql_b)", "cql"]
  rows = report.table(runs).splitlines()[2:]
  assert [r.split(" | ")[1] for r in rows] == ["gcql (gcql_a)", "gcql (gcql_b)", "cql"]
  plt = pytest.importorskip("matplotlib.pyplot")
  assert report.plot(runs, str(tmp_path / "curves.png"))
  legend = plt.gcf().axes[0].get_legend()
  assert [t.get_text() for t in legend.get_texts()] == ["gcql (gcql_a)", "gcql (gcql_b)", "cql"]
  plt.close("all")


def test_report_without_matplotlib_says_so(tmp_path, monkeypatch, capsys):
  write_run(tmp_path / "a", "hopper_random", "gcql", [[1.0], [2.0]])
  monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
  out = tmp_path / "out"
  text = report.write_report([report.load_run(str(tmp_path / "a"))], str(out))
  assert capsys.readouterr().err == (f"note: {out}/curves.png not written: matplotlib is not "
                                     "installed (pip install -e \".[plot]\")\n")
  assert (out / "report.md").read_text() == text and "curves.png" not in text
  assert not (out / "curves.png").exists()


def test_campaign_columns_of_one_preset_are_rows_of_their_own(tmp_path):
  """A campaign's variants (folders gcql and gcql_p0.3, both --algo=gcql) stay apart: one row
  each with its own seeds, the paper's Table 1 value only beside the preset's own column."""
  for column, scores in (("gcql", [[1.0, 3.0], [5.0, 2.0]]), ("gcql_p0.3", [[7.0], [4.0]])):
    (tmp_path / "hopper_random" / column).mkdir(parents=True)
    run = tmp_path / "hopper_random" / column / "s0"
    write_run(run, "hopper_random", "gcql", scores)
    (run / "summary.json").write_text("{}")
  runs, unfinished = report.campaign_runs(str(tmp_path))
  rows = report.table(runs).splitlines()[2:]
  assert not unfinished and len(rows) == 2
  assert rows[0].startswith("| hopper_random | gcql | 2 | 2 | 4.0 ± 1.0 |")
  assert rows[0].endswith("| 84±40 |")
  assert rows[1].startswith("| hopper_random | gcql_p0.3 | 1 | 2 | 7.0 ± 0.0 |")
  assert rows[1].endswith("|  |")
