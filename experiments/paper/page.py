"""The page: every table and figure of the paper from the committed runs, in the paper's layout,
with the paper's numbers beside ours where it gives them and each cell's seeds done out of
planned; then the queue of what is pending and what it costs. Markdown (README.md), one PNG per
figure (with matplotlib) and paper.json, the same numbers for programs.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile

from experiments import plotting
from experiments.campaign import grid
from experiments.campaign import spec as campaign_spec
from experiments.campaign import timing
from experiments.paper import cells as cells_lib
from experiments.paper import numbers, queue
from experiments.paper.layout import Experiment

EMPTY = "no runs"
MARKS = {"below": "↓", "above": "↑"}  # a Table 1 cell outside the paper's mean ± std


def score_text(values: list) -> str:
  """'53.2 ± 10.1' (mean ± std over seeds, summary.json's std), '' for no seeds."""
  stat = cells_lib.mean_std(values)
  return "" if stat is None else f"{stat[0]:.1f} ± {stat[1]:.1f}"


def cell_text(cell: cells_lib.Cell, final: bool = False) -> str:
  """A table cell: the max (and with `final` the last evaluation's) score over the seeds done,
  and 'done/planned' (', k running' for seeds of unfinished runs, ', k damaged' for seeds of
  runs that cannot be read, left out); 'no runs' without one."""
  seeds = f"{len(cell.done)}/{len(cell.planned)}"
  seeds += f", {len(cell.partial)} running" if cell.partial else ""
  seeds += f", {len(cell.damaged)} damaged" if cell.damaged else ""
  if not cell.done:
    return f"{EMPTY} ({seeds})"
  text = score_text(cell.max_scores)
  if final:
    text = f"max {text}, final {score_text(cell.final_scores)}"
  return f"{text} ({seeds})"


def task_name(task: str) -> str:
  """The paper's name of a task: walker2d_medium_replay -> walker2d-medium-replay."""
  return task.replace("_", "-")


def table1_markdown(exp: Experiment, campaign: campaign_spec.Campaign, cells: dict) -> str:
  """Table 1: a row per task in the paper's order, ours beside the paper's for each method."""
  head, rule = ["Environment"], ["---"]
  for column in campaign.columns:
    name = exp.label(column)
    if column == "awac":
      head += [f"{name} (ours, 90K steps)", f"{name} (Nair et al., 500K steps)"]
    else:
      head += [f"{name} (ours)", f"{name} (paper)"]
    rule += ["---", "---"]
  lines = ["| " + " | ".join(head) + " |", "|" + "|".join(rule) + "|"]
  far = []
  for task in campaign.tasks:
    row = [task_name(task)]
    for column in campaign.columns:
      cell, side = cells[(task, column)], ""
      if cell.done:
        side = numbers.outside(task, column, cells_lib.mean_std(cell.max_scores)[0])
      if side:
        far.append(f"{task_name(task)} {exp.label(column)} ({side})")
      row += [cell_text(cell) + (f" {MARKS[side]}" if side else ""),
              numbers.table1_text(task, column) or "-"]
    lines.append("| " + " | ".join(row) + " |")
  lines += ["", f"{MARKS['below']} / {MARKS['above']}: our mean is below / above the paper's mean "
            "± std. " + (f"Outside it so far: {', '.join(far)}; each wants a cause looked for in "
                         "our datasets (`experiments/results/datasets.md`), protocol and "
                         "evaluation before it counts as a finding." if far else
                         "No cell done so far lies outside it.")]
  return "\n".join(lines) + "\n"


def figure_markdown(exp: Experiment, campaign: campaign_spec.Campaign, cells: dict) -> str:
  """A figure's numbers: a row per panel, a column per line (max and final score, seeds)."""
  lines = ["| panel | " + " | ".join(exp.label(c) for c in campaign.columns) + " |",
           "|---|" + "---|" * len(campaign.columns)]
  for task in campaign.tasks:
    lines.append(f"| {task_name(task)} | " + " | ".join(
        cell_text(cells[(task, c)], final=True) for c in campaign.columns) + " |")
  return "\n".join(lines) + "\n"


def plot(exp: Experiment, campaign: campaign_spec.Campaign, cells: dict, path: str) -> bool:
  """The figure's panels (a task each): per column the mean normalized score over its done
  seeds against online steps with a one-std band; a panel without runs says so. False (and a
  note on stderr) without matplotlib."""
  plt = plotting.pyplot(path)
  if plt is None:
    return False
  rows, cols = exp.panels or (1, len(campaign.tasks))
  fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), squeeze=False)
  for i, ax in enumerate(axes.T.flat if exp.by_column else axes.flat):
    if i >= len(campaign.tasks):
      ax.axis("off")
      continue
    task = campaign.tasks[i]
    drawn = False
    for column in campaign.columns:
      cell = cells[(task, column)]
      if not cell.done:
        continue
      curve = cell.curve_array()
      mean, std = curve.mean(1), curve.std(1)
      x = cell.steps / 1000
      ax.plot(x, mean, label=f"{exp.label(column)} ({len(cell.done)}/{len(cell.planned)})")
      ax.fill_between(x, mean - std, mean + std, alpha=0.2)
      drawn = True
    if drawn:
      ax.legend(fontsize=7)
    else:
      ax.text(0.5, 0.5, f"{EMPTY} yet", ha="center", va="center", transform=ax.transAxes,
              color="gray")
    ax.set_xlim(0, campaign.config(task, campaign.columns[0]).schedule.online_steps / 1000)
    ax.set_title(task_name(task), fontsize=9)
    ax.set_xlabel("online steps (K)", fontsize=8)
    ax.set_ylabel("normalized score", fontsize=8)
  fig.suptitle(exp.title)
  fig.tight_layout()
  fig.savefig(path, dpi=90)
  plt.close(fig)
  return True


def experiment_section(exp: Experiment, campaign: campaign_spec.Campaign, cells: dict, out: str,
                       entry) -> str:
  """One table or figure: the paper's caption, where its cells come from, how far it is, the
  PNG and the numbers."""
  seeds = [c for cell in cells.values() for c in cell.done]
  planned = sum(len(cell.planned) for cell in cells.values())
  sources = sorted({h.split("/")[0] for cell in cells.values() for h in cell.homes}
                   - {campaign.name})
  text = [f"## {exp.title}", "", f"> {exp.caption}", "",
          f"Campaign `{campaign.name}`: tasks {len(campaign.tasks)} x methods "
          f"{len(campaign.columns)} x seeds {len(campaign.seeds)}, {len(seeds)}/{planned} seeds "
          "done"
          + (f"; cells from {', '.join(sources)} are read from there" if sources else "")
          + f". Pending here: {entry.count('pending') + entry.count('partial')} seeds in "
            f"{len(entry.jobs)} jobs, {entry.hours:.1f} GPU-h.", ""]
  png = f"{exp.key}.png"
  if plot(exp, campaign, cells, os.path.join(out, png)):
    text += [f"![{exp.title}]({png})", ""]
  if exp.table1:
    text += ["Max normalized score over training, mean ± std over the seeds done (done/planned);"
             " the paper's value beside it.", "", table1_markdown(exp, campaign, cells)]
  text += ["Per panel and method: max and final normalized score, mean ± std over the seeds "
           "done (done/planned).", "", figure_markdown(exp, campaign, cells)]
  return "\n".join(text)


def queue_markdown(entries: list, budget_min: float, model: timing.TimeModel, bench: str) -> str:
  """The queue: a row per campaign in run order, then each one's pending jobs (their cells)."""
  total = sum(e.hours for e in entries)
  lines = ["## The queue: what is pending and what it costs", "",
           f"Campaigns in the order leases run them (value per GPU-minute first). Hours are the "
           f"campaign planner's estimates (`python -m experiments.campaign plan`): "
           f"{budget_min:g}-minute jobs, the bench table {bench or '(none)'} at efficiency "
           f"{model.efficiency:g}, {model.startup_s:g} s startup per job (a method the table "
           f"lacks: a measured preset's speed when it runs that preset's update with other "
           f"constants, else twice the slowest), datasets not counted. {total:.1f} GPU-h in "
           "all.", "",
           "| # | campaign | own seeds done / running / pending | seeds reused | jobs | GPU-h | "
           "cumulative GPU-h |", "|---|---|---|---|---|---|---|"]
  cumulative = 0.0
  for i, e in enumerate(entries, 1):
    cumulative += e.hours
    lines.append(f"| {i} | {e.campaign.name} | {e.count('done')} / {e.count('partial')} / "
                 f"{e.count('pending')} | {e.reused} | {len(e.jobs)} | {e.hours:.1f} | "
                 f"{cumulative:.1f} |")
  first = queue.next_job(entries)
  lines += ["", "Next job: " + ("none, every cell is done." if first is None else
                                f"`{queue.run_command(first[0], budget_min)}` (its first job: "
                                f"{job_text(first[0], first[1])})."), ""]
  for e in entries:
    if not e.jobs:
      continue
    lines += [f"### {e.campaign.name}: {len(e.jobs)} jobs, {e.hours:.1f} GPU-h", ""]
    split = [j for j in e.jobs if j.split]
    if split:
      guess = any(j.source == "fallback" for j in split)
      lines += [f"{len(split)} of these jobs do not fit one {budget_min:g}-minute lease by the "
                "estimate: each runs across leases, resumed from a checkpoint that has to come "
                "back and be carried out again (BUILD.md \"Campaigns\")."
                + (" The bench table does not measure the method (throughput: fallback, a "
                   "guess); a bench of it on a lease replaces the guess." if guess else ""), ""]
    longer = [j for j in e.jobs if j.too_long]
    if longer:
      lines += [f"{len(longer)} of these jobs do not fit one {budget_min:g}-minute lease by the "
                "estimate and their checkpoint is too big to come back from one (over "
                "--max_checkpoint_mib): each needs one lease that long (`campaign run "
                "--minutes`) or a smaller protocol.", ""]
    lines += ["| # | cells (task / method / seeds) | learners | est. min | throughput |",
              "|---|---|---|---|---|"]
    lines += [f"| {k} | {job_text(e, j)} | {j.learners} | {j.estimate_s / 60:.1f}"
              + (f" (~{j.leases} leases)" if j.split else " (one longer lease)" if j.too_long
                 else "") + f" | {j.source} |"
              for k, j in enumerate(e.jobs, 1)]
    lines.append("")
  return "\n".join(lines)


def job_text(e, job) -> str:
  """'walker2d_medium+walker2d_expert / gcql / s0-1' (resumed jobs say so)."""
  last = job.seed + job.num_seeds - 1
  seeds = f"s{job.seed}" if last == job.seed else f"s{job.seed}-{last}"
  return f"{'+'.join(job.tasks)} / {job.column} / {seeds}" + (" (resume)" if job.resume else "")


def summary_json(experiments: list, all_cells: dict, entries: list) -> dict:
  """paper.json: every cell's numbers and every campaign's pending jobs."""
  cell = lambda c: {"task": c.task, "column": c.column, "planned": list(c.planned),
                    "done": c.done, "partial": c.partial, "damaged": c.damaged,
                    "homes": list(c.homes),
                    "max": cells_lib.mean_std(c.max_scores),
                    "final": cells_lib.mean_std(c.final_scores)}
  return {
      "experiments": {e.key: {"title": e.title, "campaign": e.campaign,
                              "cells": [cell(c) for c in all_cells[e.key].values()]}
                      for e in experiments},
      "queue": [{"campaign": q.campaign.name, "hours": q.hours,
                 "states": {k: q.count(k) for k in ("done", "partial", "pending")},
                 "reused": q.reused,
                 "jobs": [{"tasks": list(j.tasks), "column": j.column, "seed": j.seed,
                           "num_seeds": j.num_seeds, "estimate_s": j.estimate_s}
                          for j in q.jobs]} for q in entries]}


def overview_markdown(experiments: list, all_cells: dict) -> str:
  """Where the reproduction stands: per table and figure, its seeds and cells done."""
  lines = ["## Where the reproduction stands", "",
           "| table / figure | campaign | seeds done / planned | cells with every seed done |",
           "|---|---|---|---|"]
  for exp in experiments:
    cells = all_cells[exp.key].values()
    done = sum(len(c.done) for c in cells)
    planned = sum(len(c.planned) for c in cells)
    full = sum(len(c.done) == len(c.planned) for c in cells)
    lines.append(f"| [{exp.title}](#{anchor(exp.title)}) | {exp.campaign} | {done} / {planned} | "
                 f"{full} / {len(cells)} |")
  return "\n".join(lines) + "\n"


def anchor(title: str) -> str:
  """GitHub's anchor of a heading: 'Table 1 and Figure 4' -> 'table-1-and-figure-4'."""
  return "".join(ch for ch in title.lower().replace(" ", "-") if ch.isalnum() or ch == "-")


def check_out(out: str) -> None:
  """CampaignError unless the page's folder `out` is a folder that can be written (made when
  missing)."""
  try:
    os.makedirs(out, exist_ok=True)
    with tempfile.TemporaryFile(dir=out):
      pass
  except OSError as e:
    raise campaign_spec.CampaignError(f"--out={out} cannot hold the page ({e.strerror or e}); "
                                      "pass a folder that can be written") from None


def damage_notes(all_cells: dict) -> list[str]:
  """A line per run left out of its cell (cells.Cell.notes), each once."""
  return list(dict.fromkeys(n for cells in all_cells.values() for c in cells.values()
                            for n in c.notes))


def render(experiments: list, entries: list, root: str, out: str, budget_min: float,
           model: timing.TimeModel, bench: str = timing.DEFAULT_BENCH) -> str:
  """Writes out/README.md, out/<figure>.png and out/paper.json; returns the markdown. A run
  that cannot be read is left out of its cell, a line on stderr naming it; so are the stale
  runs (counted nowhere), a line per campaign."""
  check_out(out)
  by_name = {e.campaign.name: e for e in entries}
  all_cells, sections, stale = {}, [], []
  for exp in experiments:
    campaign = campaign_spec.load_campaign(exp.campaign)
    all_cells[exp.key] = cells_lib.campaign_cells(campaign, root)
    stale.append(grid.stale_text(grid.stale_runs(campaign, root)))
    entry = by_name.get(campaign.name) or queue.entry(campaign, root, budget_min * 60, model)
    sections.append(experiment_section(exp, campaign, all_cells[exp.key], out, entry))
  text = ["# The paper from the committed runs", "",
          "Every table and figure of *Adaptive Q-learning for interaction-limited reinforcement "
          "learning* drawn from the runs committed under `experiments/results/<campaign>/`, "
          "with the paper's numbers beside ours where it gives them and each cell's seeds done "
          "out of planned; a cell without runs says so. Rendered by `python -m "
          "experiments.paper --out=experiments/results/paper`: rerun it after `campaign "
          "collect` and commit this folder.", "", overview_markdown(experiments, all_cells),
          queue_markdown(entries, budget_min, model, bench)] + sections
  page = "\n".join(text)
  for note in damage_notes(all_cells) + list(dict.fromkeys(n for n in stale if n)):
    print(note, file=sys.stderr)
  try:
    with open(os.path.join(out, "README.md"), "w") as f:
      f.write(page)
    with open(os.path.join(out, "paper.json"), "w") as f:
      json.dump(summary_json(experiments, all_cells, entries), f, indent=1)
      f.write("\n")
  except OSError as e:
    raise campaign_spec.CampaignError(f"--out={out}: cannot write {e.filename} "
                                      f"({e.strerror or e}); pass a folder that can be "
                                      "written") from None
  return page
