"""The plan of a campaign: jobs for every cell not finished, each sized to one GPU lease.

The plan is recomputed from the grid and the run directories found, so finished cells are never
planned again and an unfinished run directory is resumed by the same command. With pack_tasks
(the default) one job may hold that run of several tasks of one env, sharing one compiled
program (`--config=<task>,<task> --workdir=.../{task}/<column>/s...`), each writing its own
run directory. Only the campaign's own cells are planned (grid.own_cells): a cell another
campaign holds (reuse) is planned there, a column without a dataset once per env. Time
estimates: startup_s + updates x (seconds per update of a program of all the job's learners, at
its preset's speed in the bench table) / efficiency, plus dataset_s per task whose dataset is not
on the machine (its first job builds it).
"""
from __future__ import annotations

import math
import os
from typing import Optional

from adaptive_q import config as config_lib
from experiments.campaign.grid import (Job, RunDir, campaign_dir, cell_states, cells, count_text,
                                       damage_text, damaged_runs, dataset_builds, own_cells,
                                       run_name, scan)
from experiments.campaign.spec import Campaign, CampaignError
from experiments.campaign.timing import TimeModel


def _env(task: str) -> str:
  return config_lib.TASKS[task][0]


def plan(campaign: Campaign, root: str, budget_s: float, model: TimeModel) -> list[Job]:
  """Jobs for every cell not finished: unfinished run directories first (resumed), then the
  pending seeds of each (task, column), packed as many per job as fit `budget_s`, and with
  `pack_tasks` the tasks of one env with the same pending seeds as many per job as fit (one
  program; the time model counts all their learners). A task whose single learner does not fit
  becomes one job of as many pending seeds as reach their first checkpoint within `budget_s`,
  continued across leases; CampaignError when one seed does not."""
  claimed = cells(campaign, scan(campaign, root))
  unfinished = {id(r): r for r in claimed.values() if not (r.done or r.damaged)}.values()
  groups = {}  # unfinished runs that can resume together: one env, column, seeds and checkpoint
  for r in unfinished:
    key = (_env(r.task) if campaign.pack_tasks else r.task, r.column, os.path.basename(r.path),
           r.seeds, r.updates_done)
    groups.setdefault(key, []).append(r)
  make = lambda runs: _job(campaign, root, model, budget_s, [r.task for r in runs],
                           runs[0].column, runs[0].seeds[0], len(runs[0].seeds), runs)
  jobs = [make(part) for runs in groups.values() for part in _task_packs(runs, make)]
  own = own_cells(campaign)
  pending = {(t, a): _contiguous([s for s in campaign.seeds
                                  if (t, a, s) in own and (t, a, s) not in claimed])
             for t in campaign.tasks for a in campaign.columns}
  packs = {}  # (task, column, seed group) -> the tasks of its job, decided at its first task
  for task in campaign.tasks:
    for column in campaign.columns:
      for group in map(tuple, pending[(task, column)]):
        if (task, column, group) not in packs:
          bucket = [t for t in campaign.tasks if (t, column, group) not in packs
                    and group in map(tuple, pending[(t, column)])
                    and (t == task or campaign.pack_tasks and _env(t) == _env(task))]
          for pack in _seed_group_packs(campaign, root, model, budget_s, bucket, column, group):
            packs.update({(t, column, group): pack for t in pack})
        pack = packs[(task, column, group)]
        if pack[0] == task:  # a job at its first task's place: the plan without packing
          jobs += _pending_jobs(campaign, root, model, budget_s, pack, column, list(group))
  return jobs


def _task_packs(items: list, make) -> list[list]:
  """`items` (tasks, or run directories of one seed range) in as few near-equal packs as the
  largest one `make(pack)` fits a lease with (not split); one per pack when even two do not."""
  size = next((m for m in range(len(items), 1, -1) if _fits(lambda: make(items[:m]))), 1)
  k = math.ceil(len(items) / size)
  sizes = [len(items) // k + (i < len(items) % k) for i in range(k)]
  return [items[sum(sizes[:i]):sum(sizes[:i + 1])] for i in range(k)]


def _fits(job) -> bool:
  """Whether the job `job()` builds fits one budget (False when it cannot even reach its first
  checkpoint)."""
  try:
    return not job().split
  except CampaignError:
    return False


def _seed_group_packs(campaign, root, model, budget_s, tasks, column, group) -> list[list[str]]:
  """`tasks` (one env, the same pending seeds `group`) in near-equal packs of as many as one
  job of all their seeds fits; one per pack when one task's seeds alone do not fit."""
  whole = lambda ts: _job(campaign, root, model, budget_s, ts, column, group[0], len(group))
  if len(tasks) == 1 or not _fits(lambda: whole(tasks[:1])):
    return [[t] for t in tasks]
  return _task_packs(tasks, whole)


def _pending_jobs(campaign, root, model, budget_s, tasks, column, group) -> list[Job]:
  """The jobs of the pending seeds `group` (contiguous) of `tasks`: one job of them all when
  several tasks are packed; for one task, its seeds as many per job as fit (or as reach their
  first checkpoint)."""
  make = lambda ts, seed, n: _job(campaign, root, model, budget_s, ts, column, seed, n)
  if len(tasks) > 1:
    return [make(tasks, group[0], len(group))]
  splits = []  # for 1, 2, ... seeds while a process reaches its first checkpoint in time
  for n in range(1, len(group) + 1):
    try:
      splits.append(make(tasks, group[0], n).split)
    except CampaignError:
      if n == 1:
        raise
      break
  size = max((n for n, split in enumerate(splits, 1) if not split), default=len(splits))
  k = math.ceil(len(group) / size)
  sizes = [len(group) // k + (i < len(group) % k) for i in range(k)]
  return [make(tasks, group[sum(sizes[:i])], n) for i, n in enumerate(sizes)]


def _job(campaign, root, model, budget_s, tasks, column, seed, n,
         runs: Optional[list[RunDir]] = None) -> Job:
  """The job of `tasks` x seeds seed..seed+n-1 of a column (`runs`: their unfinished run
  directories, one per task), timed for all its learners at its preset's measured speed;
  dataset_s for each dataset it builds (dataset_builds: none the campaign names, none for a
  column that reads none)."""
  config = campaign.config(tasks[0], column, seed, n)
  s, dtype = config.schedule, config.agent.compute_dtype
  algo = rate_algo(campaign, model, tasks[0], column)
  learners = len(tasks) * n
  builds = model.dataset_s * len(dataset_builds(campaign, tasks, column))
  updates = s.t_initial + s.online_steps // s.t_online * s.t_offline
  done = runs[0].updates_done if runs else 0
  first = s.t_offline if done else max(s.t_initial, s.t_offline)
  estimate = model.seconds(algo, dtype, learners, updates - done)
  segment = model.seconds(algo, dtype, learners, first)
  if segment + builds > budget_s:
    raise CampaignError(
        f"budget_min={budget_s / 60:g} is too small for {'+'.join(tasks)} {column} x{learners}: a "
        f"process needs {(segment + builds) / 60:.1f} min to reach its first checkpoint "
        f"(startup, dataset and {first} updates); raise --budget_min or lower t_initial / "
        "t_offline")
  split = estimate + builds > budget_s
  usable = budget_s - model.startup_s - builds
  leases = math.ceil((estimate - model.startup_s) / usable) if split else 1
  name = os.path.basename(runs[0].path) if runs else run_name(seed, n)
  workdir = (runs[0].path if runs and len(runs) == 1 else
             os.path.join(campaign_dir(campaign, root), tasks[0] if len(tasks) == 1 else "{task}",
                          column, name))
  return Job(tuple(tasks), column, seed, n, workdir, runs is not None, updates, updates - done,
             estimate, segment, split, leases, model.step_s(algo, dtype, learners)[1]
             + ("" if algo == campaign.algo_of(column) else f" (as {algo})"))


def rate_algo(campaign: Campaign, model: TimeModel, task: str, column: str) -> str:
  """The method whose measured speed a column's update runs at: its preset when the table has
  it; else the slowest measured preset of the same learner with as many critics or more and the
  same hidden layers (an update of no less work: the ablations run GCQL's update with other
  constants); else its preset (the model's fallback)."""
  algo, agent = campaign.algo_of(column), campaign.config(task, column).agent
  measured = model.measured()
  if algo in measured:
    return algo
  alike = [m for m in measured if m in config_lib.ALGOS
           and (lambda b: (b.learner, b.hidden_dims) == (agent.learner, agent.hidden_dims)
                and b.num_critics >= agent.num_critics)(campaign.config(task, m).agent)]
  return max(alike, key=lambda m: model.step_s(m, agent.compute_dtype, 1)[0], default=algo)


def _contiguous(seeds: list[int]) -> list[list[int]]:
  groups = []
  for s in seeds:
    if groups and groups[-1][-1] == s - 1:
      groups[-1].append(s)
    else:
      groups.append([s])
  return groups



def describe(campaign: Campaign, root: str, jobs: list[Job], model: TimeModel,
             budget_s: float) -> str:
  """The plan as a table, a note per job that needs several leases, and the commands."""
  states = list(cell_states(campaign, root).values())
  lines = [f"campaign {campaign.name}: {len(campaign.tasks)} tasks x {len(campaign.columns)} "
           f"{'algos' if not campaign.variants else 'columns'} x "
           f"{len(campaign.seeds)} seeds, profile {campaign.profile}, at most {budget_s / 60:g} "
           f"min per job; cells: " + count_text(states),
           f"{'#':>3}  {'job':<40}{'learners':>9}{'updates left':>14}{'est min':>9}  throughput"]
  for i, j in enumerate(jobs, 1):
    name = os.path.relpath(j.workdir, campaign_dir(campaign, root)).replace("{task}",
                                                                            "+".join(j.tasks))
    lines.append(f"{i:>3}  {name + (' (resume)' if j.resume else ''):<40}{j.learners:>9}"
                 f"{j.updates_left:>14}{j.estimate_s / 60:>9.1f}  {j.source}"
                 + (f"; ~{j.leases} leases" if j.split else ""))
  for i, j in enumerate(jobs, 1):
    if j.split:
      lines.append(f"note: job {i} ({'+'.join(j.tasks)} {j.column} x{j.learners}) needs "
                   f"{j.estimate_s / 60:.1f} "
                   f"min, more than one {budget_s / 60:g}-min job: it runs across ~{j.leases} "
                   "leases, each stopping at an iteration boundary with a checkpoint "
                   "(experiments.run --max_minutes) and resumed by the next; that checkpoint must "
                   "come back from each lease (pack takes it up to --max_checkpoint_mib)")
  total = sum(j.estimate_s for j in jobs) / 60
  builds = list(dict.fromkeys(t for j in jobs
                              for t in dataset_builds(campaign, j.tasks, j.column)))
  datasets = (f"plus {model.dataset_s / 60:.1f} min for each of {len(builds)} datasets a machine "
              f"lacks ({', '.join(builds)})" if builds else "no dataset to build")
  lines.append(f"{len(jobs)} jobs, ~{total:.0f} GPU-min, {datasets}: about "
               f"{leases_needed(campaign, jobs, budget_s, model)} leases of {budget_s / 60:g} min, "
               "run in order")
  damage = damage_text(damaged_runs(campaign, root))
  lines += [damage] if damage else []
  lines += [" ".join(j.argv(campaign)) for j in jobs]
  return "\n".join(lines)


def leases_needed(campaign: Campaign, jobs: list[Job], budget_s: float, model: TimeModel) -> int:
  """Leases `campaign run` takes for `jobs` in order, each a fresh machine (no datasets yet)."""
  n, left, tasks = 0, 0.0, set()
  for j in jobs:
    if j.split:
      n, left = n + j.leases, 0.0
      continue
    need = lambda: j.estimate_s + model.dataset_s * len(
        set(dataset_builds(campaign, j.tasks, j.column)) - tasks)
    if need() > left:
      n, left, tasks = n + 1, budget_s, set()
    left -= need()
    tasks.update(j.tasks)
  return n
