r"""Turns run directories into learning curves and a table next to the paper's Table 1.

  python -m experiments.report --runs=DIR[,DIR...] --out=experiments/results/NAME
  python -m experiments.report --runs=DIR --runs=DIR ... --out=...         (the same runs)
  python -m experiments.report --campaign=experiments/results/table1_random   [--out=...]

Each DIR is an `experiments.run` workdir (config.json + metrics.jsonl, all seeds of one run).
Writes NAME/report.md (max-over-training and final normalized score, mean +- std over seeds, with
the paper's Table 1 value beside ours) and, when matplotlib is installed (the `plot` extra:
pip install -e ".[plot]"), NAME/curves.png (one panel per task: mean and a one-std band over
seeds against online steps, like the paper's Figure 4). Runs of the same task and method are told
apart by their directory names.
With --campaign, the runs are the finished run directories of an experiments.campaign folder,
the seeds of one task and column (a method, or a named variant of one: its folder) merged into
one row and one curve (output: that folder).
"""
from __future__ import annotations

import collections
import glob
import json
import os
import sys
from typing import Sequence

import numpy as np
from absl import app, flags

from experiments import plotting
from experiments.paper import numbers

FLAGS = flags.FLAGS
flags.DEFINE_multi_string("runs", None, "Run directories, comma-separated, or the flag repeated "
                          "(--runs=A,B and --runs=A --runs=B report the same two runs).")
flags.DEFINE_string("out", None, "Output directory (default with --campaign: its folder).")
flags.DEFINE_string("campaign", None, "A campaign folder (<results_root>/<name>) instead of --runs.")

# The methods whose Table 1 entries (experiments/paper/numbers.py) ran under our protocol: AWAC's
# are from its own paper at 500K online steps.
SAME_PROTOCOL = ("gcql", "cql", "redq")


class ReportError(ValueError):
  """An input the report cannot read: one line naming the path and what to do."""


def run_dirs(values: Sequence[str]) -> list[str]:
  """The run directories of --runs: each value comma-separated, the flag repeatable."""
  return [path for value in values for path in value.split(",") if path]


def _read_json(path: str, what: str):
  try:
    with open(path) as f:
      return json.load(f)
  except json.JSONDecodeError as e:
    raise ReportError(f"{path} is not valid JSON ({e}): {what}") from None


def load_run(path: str) -> dict:
  """(task, algo, online steps [E], normalized scores [E, S]) of one run directory; ReportError
  naming the path when it is missing, not a run directory, or holds no record yet."""
  if not os.path.isdir(path):
    raise ReportError(f"run folder {path} does not exist; pass an experiments.run --workdir")
  config_path, metrics_path = (os.path.join(path, n) for n in ("config.json", "metrics.jsonl"))
  if not os.path.isfile(config_path):
    raise ReportError(f"{path} has no config.json: not an experiments.run workdir (or its run "
                      "was refused before it started)")
  config = _read_json(config_path, "the run's config is damaged")["config"]
  lines = open(metrics_path).read().splitlines() if os.path.isfile(metrics_path) else []
  records = [json.loads(line) for line in lines if line.strip()]
  if not records:
    raise ReportError(f"{path} has no records yet (metrics.jsonl is empty or missing): let its "
                      "run reach its first evaluation, or leave it out")
  return {"task": config["task"], "algo": config["algo"], "path": path,
          "steps": np.array([r["env_steps"] for r in records]),
          "scores": np.array([r["normalized_score"] for r in records])}


def merge_runs(runs: list[dict]) -> list[dict]:
  """One entry per (task, algo): the seeds of its runs side by side (their steps must agree)."""
  groups = collections.defaultdict(list)
  for r in runs:
    groups[(r["task"], r["algo"])].append(r)
  out = []
  for (task, algo), group in groups.items():
    for r in group[1:]:
      if not np.array_equal(r["steps"], group[0]["steps"]):
        raise ValueError(f"{r['path']} and {group[0]['path']} evaluate at different online steps")
    out.append({"task": task, "algo": algo, "path": ", ".join(r["path"] for r in group),
                "steps": group[0]["steps"], "scores": np.hstack([r["scores"] for r in group])})
  return out


def campaign_runs(root: str) -> tuple[list[dict], list[str]]:
  """(merged finished runs of a campaign folder, its unfinished run directories); a finished
  run whose files cannot be read (a torn line, a damaged config.json) is left out with a note
  on stderr, so one bad copy does not stop the campaign's report."""
  dirs = sorted(os.path.dirname(p)
                for p in glob.glob(os.path.join(root, "*", "*", "*", "config.json")))
  finished = [d for d in dirs if os.path.isfile(os.path.join(d, "summary.json"))]
  runs = []
  for d in finished:
    try:
      run = load_run(d)
    except (ReportError, ValueError, KeyError, TypeError) as e:  # ValueError: a torn JSON line
      print(f"note: {d} left out of the report: {type(e).__name__}: {e} (copy the run again, "
            "or move it away)", file=sys.stderr)
      continue
    run["algo"] = os.path.basename(os.path.dirname(d))  # a column: a preset, or a variant of one
    runs.append(run)
  return merge_runs(runs), [d for d in dirs if d not in finished]


def labels(runs: list[dict]) -> list[str]:
  """Each run's method, with its directory name where several runs share task and method."""
  count = collections.Counter((r["task"], r["algo"]) for r in runs)
  return [f"{r['algo']} ({os.path.basename(os.path.normpath(r['path']))})"
          if count[r["task"], r["algo"]] > 1 else r["algo"] for r in runs]


def table(runs: list[dict]) -> str:
  lines = ["| task | method | seeds | evaluations | max normalized (ours) | final normalized (ours) "
           "| paper Table 1 (max) |", "|---|---|---|---|---|---|---|"]
  for r, label in zip(runs, labels(runs)):
    best, final = r["scores"].max(0), r["scores"][-1]
    paper = numbers.table1_text(r["task"], r["algo"]) if r["algo"] in SAME_PROTOCOL else ""
    lines.append(f"| {r['task']} | {label} | {best.size} | {len(r['steps'])} | "
                 f"{best.mean():.1f} ± {best.std():.1f} | {final.mean():.1f} ± {final.std():.1f} | {paper} |")
  return "\n".join(lines) + "\n"


def plot(runs: list[dict], path: str) -> bool:
  """Writes the curves to `path`; False (and a note on stderr) without matplotlib."""
  plt = plotting.pyplot(path)
  if plt is None:
    return False
  by_task = collections.defaultdict(list)
  for r, label in zip(runs, labels(runs)):
    by_task[r["task"]].append((r, label))
  fig, axes = plt.subplots(1, len(by_task), figsize=(5 * len(by_task), 3.6), squeeze=False)
  for ax, (task, group) in zip(axes[0], sorted(by_task.items())):
    for r, label in group:
      mean, std = r["scores"].mean(1), r["scores"].std(1)
      ax.plot(r["steps"] / 1000, mean, label=label)
      ax.fill_between(r["steps"] / 1000, mean - std, mean + std, alpha=0.25)
    ax.set(title=task, xlabel="online steps (K)", ylabel="normalized score")
    ax.legend()
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  return True


def write_report(runs: list[dict], out: str, unfinished: Sequence[str] = ()) -> str:
  """Writes out/report.md (and out/curves.png, see plot); returns report.md's text."""
  os.makedirs(out, exist_ok=True)
  text = "# Results\n\n" + table(runs) + "\nRuns: " + ", ".join(r["path"] for r in runs) + "\n"
  if unfinished:
    text += "\nNot finished (left out): " + ", ".join(unfinished) + "\n"
  if plot(runs, os.path.join(out, "curves.png")):
    text += "\n![learning curves](curves.png)\n"
  with open(os.path.join(out, "report.md"), "w") as f:
    f.write(text)
  return text


def reported_runs(runs: Sequence[str], campaign: str, out: str) -> tuple[list, list, str]:
  """(runs, unfinished run directories, output folder) of the command line; ReportError (one
  line naming the path) for a folder that is missing or holds nothing to report."""
  if bool(runs) == bool(campaign):
    raise ReportError("give --runs=DIR[,DIR...] or --campaign=DIR")
  if campaign:
    if not os.path.isdir(campaign):
      raise ReportError(f"campaign folder {campaign} does not exist; pass "
                        "<results_root>/<campaign name> (e.g. experiments/results/table1_random)")
    found, unfinished = campaign_runs(campaign)
    if not found:
      raise ReportError(f"{campaign} holds no finished run yet"
                        + (f" ({len(unfinished)} unfinished)" if unfinished else ""))
    return found, unfinished, out or campaign
  if not out:
    raise ReportError("--out is required with --runs: the folder report.md is written to")
  return [load_run(path) for path in run_dirs(runs)], [], out


def main(argv):
  del argv
  try:
    runs, unfinished, out = reported_runs(FLAGS.runs, FLAGS.campaign, FLAGS.out)
    text = write_report(runs, out, unfinished)
  except ReportError as e:
    print(e, file=sys.stderr)
    sys.exit(1)
  except OSError as e:  # --out not writable
    print(f"cannot write the report to {FLAGS.out or FLAGS.campaign}: {e.strerror or e}; pass a "
          "writable --out", file=sys.stderr)
    sys.exit(1)
  print(text)


if __name__ == "__main__":
  app.run(main)
