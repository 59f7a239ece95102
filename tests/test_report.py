"""experiments.report: the table is computed from the run's records, the paper's value beside it."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest


REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def report():
  """experiments.report, imported in the test: its --out and --campaign, registered at import,
  then leave FLAGS after it (tests/conftest.py), as bench's and paper's --out need."""
  from experiments import report as module
  return module


def write_run(path, task, algo, scores):
  path.mkdir()
  (path / "config.json").write_text(json.dumps({"config": {"task": task, "algo": algo}}))
  with open(path / "metrics.jsonl", "w") as f:
    for i, s in enumerate(scores):
      f.write(json.dumps({"env_steps": 1000 * i, "normalized_score": s}) + "\n")


def test_table_max_and_final(report, tmp_path):
  scores = [[1.0, 3.0], [10.0, 2.0], [4.0, 6.0]]
  write_run(tmp_path / "a", "hopper_random", "gcql", scores)
  run = report.load_run(str(tmp_path / "a"))
  row = report.table([run]).splitlines()[2]
  best, final = np.array([10.0, 6.0]), np.array([4.0, 6.0])
  assert f"{best.mean():.1f} ± {best.std():.1f}" in row and f"{final.mean():.1f} ± {final.std():.1f}" in row
  assert row.endswith("| 84±40 |") and "| 2 | 3 |" in row


def test_runs_of_one_method_are_told_apart(report, tmp_path):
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


def test_report_without_matplotlib_says_so(report, tmp_path, monkeypatch, capsys):
  write_run(tmp_path / "a", "hopper_random", "gcql", [[1.0], [2.0]])
  monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
  out = tmp_path / "out"
  text = report.write_report([report.load_run(str(tmp_path / "a"))], str(out))
  assert capsys.readouterr().err == (f"note: {out}/curves.png not written: matplotlib is not "
                                     "installed (pip install -e \".[plot]\")\n")
  assert (out / "report.md").read_text() == text and "curves.png" not in text
  assert not (out / "curves.png").exists()


def test_campaign_columns_of_one_preset_are_rows_of_their_own(report, tmp_path):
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


def report_cli(*args):
  return subprocess.run([sys.executable, "-m", "experiments.report", *args], cwd=REPO,
                        capture_output=True, text=True, timeout=120)


def test_runs_given_as_a_list_or_repeated_report_every_run(tmp_path):
  """--runs=A,B and --runs=A --runs=B report both runs (absl list flags would keep only B)."""
  write_run(tmp_path / "a", "hopper_random", "gcql", [[1.0], [2.0]])
  write_run(tmp_path / "b", "hopper_random", "cql", [[5.0], [3.0]])
  a, b = tmp_path / "a", tmp_path / "b"
  texts = []
  for name, args in (("listed", [f"--runs={a},{b}"]), ("repeated", [f"--runs={a}", f"--runs={b}"])):
    out = report_cli(*args, f"--out={tmp_path / name}")
    assert out.returncode == 0, out.stderr
    texts.append((tmp_path / name / "report.md").read_text())
  assert texts[0] == texts[1]
  rows = [line.split(" | ")[1:3] for line in texts[0].splitlines() if line.startswith("| hopper")]
  assert rows == [["gcql", "1"], ["cql", "1"]]
  assert f"Runs: {a}, {b}\n" in texts[0]


@pytest.mark.parametrize("case", ["missing run", "no config", "no records", "no out",
                                  "missing campaign", "empty campaign"])
def test_bad_report_inputs_get_one_line_naming_the_path(tmp_path, case):
  run = tmp_path / "run"
  if case in ("no records", "no out"):
    write_run(run, "hopper_random", "gcql", [] if case == "no records" else [[1.0]])
  if case in ("no config", "empty campaign"):
    run.mkdir()
  args, line = {
      "missing run": ([f"--runs={run}", f"--out={tmp_path / 'o'}"],
                      f"run folder {run} does not exist; pass an experiments.run --workdir"),
      "no config": ([f"--runs={run}", f"--out={tmp_path / 'o'}"],
                    f"{run} has no config.json: not an experiments.run workdir (or its run was "
                    "refused before it started)"),
      "no records": ([f"--runs={run}", f"--out={tmp_path / 'o'}"],
                     f"{run} has no records yet (metrics.jsonl is empty or missing): let its run "
                     "reach its first evaluation, or leave it out"),
      "no out": ([f"--runs={run}"],
                 "--out is required with --runs: the folder report.md is written to"),
      "missing campaign": ([f"--campaign={tmp_path / 'c'}"],
                           f"campaign folder {tmp_path / 'c'} does not exist; pass <results_root>/"
                           "<campaign name> (e.g. experiments/results/table1_random)"),
      "empty campaign": ([f"--campaign={run}"], f"{run} holds no finished run yet"),
  }[case]
  out = report_cli(*args)
  assert (out.returncode, out.stderr, out.stdout) == (1, line + "\n", ""), out.stderr[-2000:]
  assert not (tmp_path / "o").exists()


def test_a_campaign_report_leaves_out_a_run_it_cannot_read(report, tmp_path, capsys):
  """A finished run with a torn metrics.jsonl line, or a config.json that is no JSON, is left
  out with a note naming it; the others are reported."""
  root = tmp_path / "campaign"
  for name, algo in (("good", "gcql"), ("torn", "cql"), ("badconfig", "redq")):
    (root / "hopper_random" / algo).mkdir(parents=True)
    run = root / "hopper_random" / algo / "s0"
    write_run(run, "hopper_random", algo, [[1.0], [3.0]])
    (run / "summary.json").write_text("{}")
  with open(root / "hopper_random" / "cql" / "s0" / "metrics.jsonl", "a") as f:
    f.write('{"env_steps": 2000, "normalized_')
  (root / "hopper_random" / "redq" / "s0" / "config.json").write_text('{"config": ')
  runs, unfinished = report.campaign_runs(str(root))
  assert [(r["task"], r["algo"]) for r in runs] == [("hopper_random", "gcql")] and not unfinished
  np.testing.assert_array_equal(runs[0]["scores"], [[1.0], [3.0]])
  err = capsys.readouterr().err
  for algo in ("cql", "redq"):
    assert f"note: {root}/hopper_random/{algo}/s0 left out of the report: " in err, err
