"""The plan of a campaign: jobs for every cell not finished, each sized to one GPU lease.

The plan is recomputed from the grid and the run directories found, so finished cells are never
planned again and an unfinished run directory is resumed by the same command. With pack_tasks
(the default) one job may hold that run of several tasks of one env, sharing one compiled
program (`--config=<task>,<task> --workdir=.../{task}/<algo>/s...`), each writing its own run
directory. Time estimates: startup_s + updates x (seconds per update of a program of all the
job's learners, from the bench table) / efficiency, plus dataset_s per task whose dataset is not
on the machine (its first job builds it).
"""
from __future__ import annotations

import math
import os
from typing import Optional

from adaptive_q import config as config_lib
from experiments.campaign.grid import (Campaign, CampaignError, Job, RunDir, TimeModel,
                                       campaign_dir, cell_states, cells, run_name, scan)


def _env(task: str) -> str:
  return config_lib.TASKS[task][0]


def plan(campaign: Campaign, root: str, budget_s: float, model: TimeModel) -> list[Job]:
  """Jobs for every cell not finished: unfinished run directories first (resumed), then the
  pending seeds of each (task, algo), packed as many per job as fit `budget_s`, and with
  `pack_tasks` the tasks of one env with the same pending seeds as many per job as fit (one
  program; the time model counts all their learners). A task whose single learner does not fit
  becomes one job of as many pending seeds as reach their first checkpoint within `budget_s`,
  continued across leases; CampaignError when one seed does not."""
  claimed = cells(campaign, scan(campaign, root))
  unfinished = {id(r): r for r in claimed.values() if not r.done}.values()
  groups = {}  # unfinished runs that can resume together: one env, algo, seeds and checkpoint
  for r in unfinished:
    key = (_env(r.task) if campaign.pack_tasks else r.task, r.algo, os.path.basename(r.path),
           r.seeds, r.updates_done)
    groups.setdefault(key, []).append(r)
  make = lambda runs: _job(campaign, root, model, budget_s, [r.task for r in runs], runs[0].algo,
                           runs[0].seeds[0], len(runs[0].seeds), runs)
  jobs = [make(part) for runs in groups.values() for part in _task_packs(runs, make)]
  pending = {(t, a): _contiguous([s for s in campaign.seeds if (t, a, s) not in claimed])
             for t in campaign.tasks for a in campaign.algos}
  packs = {}  # (task, algo, seed group) -> the tasks of its job, decided at the group's first task
  for task in campaign.tasks:
    for algo in campaign.algos:
      for group in map(tuple, pending[(task, algo)]):
        if (task, algo, group) not in packs:
          bucket = [t for t in campaign.tasks if (t, algo, group) not in packs
                    and group in map(tuple, pending[(t, algo)])
                    and (t == task or campaign.pack_tasks and _env(t) == _env(task))]
          for pack in _seed_group_packs(campaign, root, model, budget_s, bucket, algo, group):
            packs.update({(t, algo, group): pack for t in pack})
        pack = packs[(task, algo, group)]
        if pack[0] == task:  # a job at its first task's place: the plan without packing
          jobs += _pending_jobs(campaign, root, model, budget_s, pack, algo, list(group))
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


def _seed_group_packs(campaign, root, model, budget_s, tasks, algo, group) -> list[list[str]]:
  """`tasks` (one env, the same pending seeds `group`) in near-equal packs of as many as one
  job of all their seeds fits; one per pack when one task's seeds alone do not fit."""
  whole = lambda ts: _job(campaign, root, model, budget_s, ts, algo, group[0], len(group))
  if len(tasks) == 1 or not _fits(lambda: whole(tasks[:1])):
    return [[t] for t in tasks]
  return _task_packs(tasks, whole)


def _pending_jobs(campaign, root, model, budget_s, tasks, algo, group) -> list[Job]:
  """The jobs of the pending seeds `group` (contiguous) of `tasks`: one job of them all when
  several tasks are packed; for one task, its seeds as many per job as fit (or as reach their
  first checkpoint)."""
  make = lambda ts, seed, n: _job(campaign, root, model, budget_s, ts, algo, seed, n)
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


def _job(campaign, root, model, budget_s, tasks, algo, seed, n,
         runs: Optional[list[RunDir]] = None) -> Job:
  """The job of `tasks` x seeds seed..seed+n-1 (`runs`: their unfinished run directories, one
  per task), timed for all its learners; datasets count dataset_s each unless the campaign
  names their files."""
  s = campaign.config(tasks[0], algo, seed, n).schedule
  dtype = campaign.config(tasks[0], algo).agent.compute_dtype
  learners = len(tasks) * n
  builds = model.dataset_s * sum(t not in campaign.datasets for t in tasks)
  updates = s.t_initial + s.online_steps // s.t_online * s.t_offline
  done = runs[0].updates_done if runs else 0
  first = s.t_offline if done else max(s.t_initial, s.t_offline)
  estimate = model.seconds(algo, dtype, learners, updates - done)
  segment = model.seconds(algo, dtype, learners, first)
  if segment + builds > budget_s:
    raise CampaignError(
        f"budget_min={budget_s / 60:g} is too small for {'+'.join(tasks)} {algo} x{learners}: a "
        f"process needs {(segment + builds) / 60:.1f} min to reach its first checkpoint "
        f"(startup, dataset and {first} updates); raise --budget_min or lower t_initial / "
        "t_offline")
  split = estimate + builds > budget_s
  usable = budget_s - model.startup_s - builds
  leases = math.ceil((estimate - model.startup_s) / usable) if split else 1
  name = os.path.basename(runs[0].path) if runs else run_name(seed, n)
  workdir = (runs[0].path if runs and len(runs) == 1 else
             os.path.join(campaign_dir(campaign, root), tasks[0] if len(tasks) == 1 else "{task}",
                          algo, name))
  return Job(tuple(tasks), algo, seed, n, workdir, runs is not None, updates, updates - done,
             estimate, segment, split, leases, model.step_s(algo, dtype, learners)[1])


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
  lines = [f"campaign {campaign.name}: {len(campaign.tasks)} tasks x {len(campaign.algos)} algos x "
           f"{len(campaign.seeds)} seeds, profile {campaign.profile}, at most {budget_s / 60:g} "
           f"min per job; cells: " + ", ".join(f"{states.count(k)} {k}" for k in
                                             ("done", "partial", "pending")),
           f"{'#':>3}  {'job':<40}{'learners':>9}{'updates left':>14}{'est min':>9}  throughput"]
  for i, j in enumerate(jobs, 1):
    name = os.path.relpath(j.workdir, campaign_dir(campaign, root)).replace("{task}",
                                                                            "+".join(j.tasks))
    lines.append(f"{i:>3}  {name + (' (resume)' if j.resume else ''):<40}{j.learners:>9}"
                 f"{j.updates_left:>14}{j.estimate_s / 60:>9.1f}  {j.source}"
                 + (f"; ~{j.leases} leases" if j.split else ""))
  for i, j in enumerate(jobs, 1):
    if j.split:
      lines.append(f"note: job {i} ({'+'.join(j.tasks)} {j.algo} x{j.learners}) needs "
                   f"{j.estimate_s / 60:.1f} "
                   f"min, more than one {budget_s / 60:g}-min job: it runs across ~{j.leases} "
                   "leases, each stopping at an iteration boundary with a checkpoint "
                   "(experiments.run --max_minutes) and resumed by the next; that checkpoint must "
                   "come back from each lease (pack takes it up to --max_checkpoint_mib)")
  total = sum(j.estimate_s for j in jobs) / 60
  lines.append(f"{len(jobs)} jobs, ~{total:.0f} GPU-min, plus {model.dataset_s / 60:.1f} min for "
               f"each task's dataset on a machine that lacks it: about "
               f"{leases_needed(jobs, budget_s, model)} leases of {budget_s / 60:g} min, run in "
               "order")
  lines += [" ".join(j.argv(campaign)) for j in jobs]
  return "\n".join(lines)


def leases_needed(jobs: list[Job], budget_s: float, model: TimeModel) -> int:
  """Leases `campaign run` takes for `jobs` in order, each a fresh machine (no datasets yet)."""
  n, left, tasks = 0, 0.0, set()
  for j in jobs:
    if j.split:
      n, left = n + j.leases, 0.0
      continue
    need = lambda: j.estimate_s + model.dataset_s * len(set(j.tasks) - tasks)
    if need() > left:
      n, left, tasks = n + 1, budget_s, set()
    left -= need()
    tasks.update(j.tasks)
  return n
