"""The plan of a campaign: jobs for every cell not finished, each sized to one GPU lease.

The plan is recomputed from the grid and the run directories found, so finished cells are never
planned again and an unfinished run directory is resumed by the same command. With pack_tasks
(the default) one job may hold that run of several tasks of one env, sharing one compiled
program (`--config=<task>,<task> --workdir=.../{task}/<column>/s...`), each writing its own
run directory; with pack_variants (the default) so may several columns whose configs differ only
in p, the W rule and cql_alpha (`--variant=<column>:<algo> ... --workdir=.../{variant}/s...`).
Only the campaign's own cells are planned (grid.own_cells): a cell another campaign holds
(reuse) is planned there, a column without a dataset once per env. Time estimates: startup_s +
updates x (seconds per update of a program of all the job's learners, at its preset's speed in
the bench table, the slowest of a pack's columns) / efficiency, plus dataset_s per task whose
dataset is not on the machine (its first job builds it).

A job longer than one budget may span leases (split: each lease stops it at an iteration
boundary with a checkpoint, the next resumes it) only when that checkpoint can travel: each of its
runs' checkpoints, estimated at the run's end (checkpoint_size.checkpoint_bytes: learner state,
every online row, collectors), at most --max_checkpoint_mib, the most `campaign pack` brings back.
Otherwise it takes as many seeds as fit one budget; when not even one seed does, each seed is a
job of its own marked too_long: it needs one lease that long (`campaign run --minutes`) or a
smaller protocol, and `campaign run` skips it while fewer minutes are left.
"""
from __future__ import annotations

import math
import os
from typing import Optional

from adaptive_q import config as config_lib
from experiments.campaign.checkpoint_size import checkpoint_bytes
from experiments.campaign.grid import (MAX_CHECKPOINT_MIB, Job, RunDir, campaign_dir, cell_states,
                                       cells, count_text, damage_text, damaged_runs,
                                       dataset_builds, own_cells, run_name, scan, stale_runs,
                                       stale_text)
from experiments.campaign.spec import RUN_FLAGS, Campaign, CampaignError
from experiments.campaign.timing import TimeModel


def _env(task: str) -> str:
  return config_lib.TASKS[task][0]


def plan(campaign: Campaign, root: str, budget_s: float, model: TimeModel,
         max_checkpoint_mib: float = MAX_CHECKPOINT_MIB) -> list[Job]:
  """Jobs for every cell not finished: unfinished run directories first (resumed), then the
  pending seeds of each (task, column), packed as many per job as fit `budget_s`, and with
  `pack_tasks` the tasks of one env with the same pending seeds as many per job as fit (one
  program; the time model counts all their learners). A task whose single learner does not fit
  becomes one job of as many pending seeds as reach their first checkpoint within `budget_s`
  and whose checkpoint travels (checkpoint_bytes at most `max_checkpoint_mib`), continued across
  leases (split; CampaignError when one seed reaches no checkpoint); when even one seed's
  checkpoint does not travel, one job per seed, each too_long (one lease must hold it whole).
  With `pack_variants`, the columns of one program (`column_groups`) of one env are planned that
  way too as if one column of their runs together, and packed where that takes fewer
  GPU-seconds by the time model."""
  budget = (budget_s, max_checkpoint_mib * 2 ** 20)  # what one lease holds, what travels
  claimed = cells(campaign, scan(campaign, root))
  own = own_cells(campaign)
  pending = {(t, a): _contiguous([s for s in campaign.seeds
                                  if (t, a, s) in own and (t, a, s) not in claimed])
             for t in campaign.tasks for a in campaign.columns}
  plan_of = lambda tasks, groups: _pending_plan(campaign, root, model, budget, pending, tasks,
                                                groups)
  alone = plan_of(campaign.tasks, [(c,) for c in campaign.columns])
  chosen = []
  for env in dict.fromkeys(map(_env, campaign.tasks)):
    tasks = [t for t in campaign.tasks if _env(t) == env]
    for group in column_groups(campaign, tasks[0]):
      jobs = [j for j in alone if _env(j.tasks[0]) == env and j.columns[0] in group]
      if len(group) > 1:
        packed = plan_of(tasks, [group])
        if sum(j.estimate_s for j in packed) < sum(j.estimate_s for j in jobs):
          jobs = packed
      chosen += jobs
  where = {t: i for i, t in enumerate(campaign.tasks)}
  column = {c: i for i, c in enumerate(campaign.columns)}  # the order of the plan without packing
  return _resume_jobs(campaign, root, model, budget, claimed) + sorted(
      chosen, key=lambda j: (where[j.tasks[0]], column[j.columns[0]], j.seed))


def _pending_plan(campaign, root, model, budget, pending, tasks, groups) -> list[Job]:
  """The jobs of the pending seeds of `tasks` x the columns of `groups` (tuples): each task's
  columns of a group that have the same pending seeds are one unit, run together; with
  pack_tasks, units of one env with the same columns and seeds as many per job as fit."""
  units = {}  # (task, group) -> {seed group: its columns pending those seeds}
  for task in tasks:
    for group in groups:
      by_seeds = units.setdefault((task, group), {})
      for column in group:
        for seeds in map(tuple, pending[(task, column)]):
          by_seeds.setdefault(seeds, []).append(column)
  packs, jobs = {}, []  # (task, columns, seed group) -> the tasks of its job, set at its first
  for (task, group_of), by_seeds in units.items():
    for seeds, columns in by_seeds.items():
      columns = tuple(columns)
      if (task, columns, seeds) not in packs:
        bucket = [t for t in tasks if (t, columns, seeds) not in packs
                  and tuple(units[(t, group_of)].get(seeds, ())) == columns
                  and (t == task or campaign.pack_tasks and _env(t) == _env(task))]
        for pack in _seed_group_packs(campaign, root, model, budget, bucket, columns, seeds):
          packs.update({(t, columns, seeds): pack for t in pack})
      pack = packs[(task, columns, seeds)]
      if pack[0] == task:  # a job at its first task's place
        jobs += _pending_jobs(campaign, root, model, budget, pack, columns, list(seeds))
  return jobs


def column_groups(campaign: Campaign, task: str) -> list[tuple]:
  """The campaign's columns in groups whose runs of `task` can share one program (configs that
  differ only in config.LEARNER_VALUES, the same run flags), in column order; each column alone
  unless pack_variants."""
  if not campaign.pack_variants:
    return [(c,) for c in campaign.columns]
  groups = []
  for column in campaign.columns:
    fits = lambda g: _packable(campaign, task, g[0], column)
    group = next((g for g in groups if fits(g)), None)
    if group is None:
      groups.append([column])
    else:
      group.append(column)
  return [tuple(g) for g in groups]


def _packable(campaign: Campaign, task: str, a: str, b: str) -> bool:
  """Whether columns a and b of `task` can share one program."""
  run_flags = lambda c: {k: v for k, v in campaign.overrides_of(c).items() if k in RUN_FLAGS}
  try:
    config_lib.check_packable([campaign.config(task, a), campaign.config(task, b)])
  except ValueError:
    return False
  return run_flags(a) == run_flags(b)


def _resume_jobs(campaign, root, model, budget, claimed) -> list[Job]:
  """Jobs that resume the unfinished run directories: those of one env (one task without
  pack_tasks), seeds and checkpoint together, as tasks x columns blocks: the columns of one
  program (`column_groups`) a task holds together where one task's fits a budget, else each
  column alone."""
  unfinished = {id(r): r for r in claimed.values() if not (r.done or r.damaged)}.values()
  lead = {(t, c): g[0] for t in campaign.tasks for g in column_groups(campaign, t) for c in g}
  groups = {}  # unfinished runs that can resume together: one program, seeds and checkpoint
  for r in unfinished:
    key = (_env(r.task) if campaign.pack_tasks else r.task, lead[(r.task, r.column)],
           os.path.basename(r.path), r.seeds, r.updates_done)
    groups.setdefault(key, []).append(r)
  make = lambda part: _job(campaign, root, model, budget, [rs[0].task for rs in part],
                           [r.column for r in part[0]], part[0][0].seeds[0],
                           len(part[0][0].seeds), [r for rs in part for r in rs])
  jobs = []
  for runs in groups.values():
    by_task = {}  # task -> its runs (columns in campaign order)
    for r in runs:
      by_task.setdefault(r.task, []).append(r)
    if any(len(rs) > 1 and not _fits(lambda: make([rs])) for rs in by_task.values()):
      by_task = {(r.task, r.column): [r] for rs in by_task.values() for r in rs}
    blocks = {}  # the same columns: tasks x columns
    for rs in by_task.values():
      blocks.setdefault(tuple(r.column for r in rs), []).append(rs)
    jobs += [make(part) for of_tasks in blocks.values() for part in _task_packs(of_tasks, make)]
  return jobs


def _near_equal(items: list, size: int) -> list[list]:
  """`items` in as few near-equal consecutive parts as hold at most `size` each."""
  k = math.ceil(len(items) / size)
  sizes = [len(items) // k + (i < len(items) % k) for i in range(k)]
  return [items[sum(sizes[:i]):sum(sizes[:i + 1])] for i in range(k)]


def _task_packs(items: list, make) -> list[list]:
  """`items` (tasks, or run directories of one seed range) in as few near-equal packs as the
  largest one `make(pack)` fits a lease with (not split); one per pack when even two do not."""
  size = next((m for m in range(len(items), 1, -1) if _fits(lambda: make(items[:m]))), 1)
  return _near_equal(items, size)


def _fits(job) -> bool:
  """Whether the job `job()` builds fits one budget (False when it cannot even reach its first
  checkpoint)."""
  try:
    built = job()
  except CampaignError:
    return False
  return not (built.split or built.too_long)


def _seed_group_packs(campaign, root, model, budget, tasks, columns, group) -> list[list[str]]:
  """`tasks` (one env, the same pending columns and seeds `group`) in near-equal packs of as
  many as one job of all their columns and seeds fits; one per pack when one task's alone do
  not fit."""
  whole = lambda ts: _job(campaign, root, model, budget, ts, columns, group[0], len(group))
  if len(tasks) == 1 or not _fits(lambda: whole(tasks[:1])):
    return [[t] for t in tasks]
  return _task_packs(tasks, whole)


def _pending_jobs(campaign, root, model, budget, tasks, columns, group) -> list[Job]:
  """The jobs of the pending seeds `group` (contiguous) of `tasks` x `columns`: one job of them
  all when several tasks are packed. For one task, each column's seeds as many per job as fit
  (or, when one learner does not, as reach their first checkpoint with one that travels; when
  even one seed's does not travel, one seed per job, too_long), unless blocks of several columns
  x seeds that each fit one budget take fewer GPU-seconds by the time model (a pack never spans
  leases: its checkpoint would have to travel)."""
  make = lambda cols, seed, n: _job(campaign, root, model, budget, tasks, cols, seed, n)
  if len(tasks) > 1:
    return [make(columns, group[0], len(group))]
  jobs = []
  for column in columns:
    size = _most(lambda n: make((column,), group[0], n), len(group))
    if size == 0:
      make((column,), group[0], 1)  # raises when one seed reaches no checkpoint; else too_long
      size = 1
    jobs += [make((column,), part[0], len(part)) for part in _near_equal(group, size)]
  cost = lambda js: sum(j.estimate_s for j in js)
  for k in range(2, len(columns) + 1):
    for n in range(1, len(group) + 1):
      shape = [(tuple(c), p) for c in _near_equal(list(columns), k) for p in _near_equal(group, n)]
      if all(_fits(lambda: make(c, p[0], len(p))) for c, p in shape):
        blocks = [make(c, p[0], len(p)) for c, p in shape]
        jobs = blocks if cost(blocks) < cost(jobs) else jobs
  return jobs


def _most(make, count: int) -> int:
  """The most items (of `count`) one job `make(m)` takes: the largest m whose job fits one
  budget, else the largest whose job may span leases (split: its process reaches its first
  checkpoint and that checkpoint travels); 0: neither, not even for one."""
  fits = spans = 0
  for m in range(1, count + 1):
    try:
      job = make(m)
    except CampaignError:  # its first checkpoint is out of reach: more items reach none either
      break
    if not (job.split or job.too_long):
      fits = m
    elif job.split:
      spans = m
  return fits or spans


def _job(campaign, root, model, budget, tasks, columns, seed, n,
         runs: Optional[list[RunDir]] = None) -> Job:
  """The job of `tasks` x `columns` x seeds seed..seed+n-1 (`runs`: their unfinished run
  directories, one per task and column), timed for all its learners at the slowest of its
  columns' measured speeds; dataset_s for each dataset it builds (dataset_builds: none the
  campaign names, none for a column that reads none). `budget`: (seconds one job may take, bytes
  of the biggest checkpoint that travels). Longer than a budget, it is split when its runs'
  checkpoints travel (CampaignError when its process reaches no checkpoint within the budget),
  else too_long."""
  budget_s, max_bytes = budget
  columns = tuple(columns)
  config = campaign.config(tasks[0], columns[0], seed, n)
  s, dtype = config.schedule, config.agent.compute_dtype
  learners = len(tasks) * len(columns) * n
  algo = max((rate_algo(campaign, model, tasks[0], c) for c in columns),
             key=lambda a: model.step_s(a, dtype, learners)[0])
  builds = model.dataset_s * len(dataset_builds(campaign, tasks, columns[0]))
  updates = s.t_initial + s.online_steps // s.t_online * s.t_offline
  done = runs[0].updates_done if runs else 0
  first = s.t_offline if done else max(s.t_initial, s.t_offline)
  estimate = model.seconds(algo, dtype, learners, updates - done)
  segment = model.seconds(algo, dtype, learners, first)
  what = f"{'+'.join(tasks)} {'+'.join(columns)} x{learners}"
  ckpt = max(checkpoint_bytes(campaign.config(t, c, seed, n)) for t in tasks for c in columns)
  too_long = estimate + builds > budget_s and ckpt > max_bytes
  if segment + builds > budget_s and not too_long:
    raise CampaignError(
        f"budget_min={budget_s / 60:g} is too small for {what}: a "
        f"process needs {(segment + builds) / 60:.1f} min to reach its first checkpoint "
        f"(startup, dataset and {first} updates); raise --budget_min or lower t_initial / "
        "t_offline")
  split = estimate + builds > budget_s and not too_long
  usable = budget_s - model.startup_s - builds
  leases = math.ceil((estimate - model.startup_s) / usable) if split else 1
  name = os.path.basename(runs[0].path) if runs else run_name(seed, n)
  workdir = (runs[0].path if runs and len(runs) == 1 else
             os.path.join(campaign_dir(campaign, root), tasks[0] if len(tasks) == 1 else "{task}",
                          columns[0] if len(columns) == 1 else "{variant}", name))
  own_rate = len(columns) == 1 and algo == campaign.algo_of(columns[0])
  source = model.step_s(algo, dtype, learners)[1] + ("" if own_rate else f" (as {algo})")
  return Job(tuple(tasks), columns, seed, n, workdir, bool(runs) and done > 0, updates,
             updates - done, estimate, segment, split, leases, source, too_long, ckpt)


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
             budget_s: float, max_checkpoint_mib: float = MAX_CHECKPOINT_MIB) -> str:
  """The plan as a table, a note per job that needs several leases or one longer lease
  (too_long), and the commands."""
  states = list(cell_states(campaign, root).values())
  names = [os.path.relpath(j.workdir, campaign_dir(campaign, root)).replace(
      "{task}", "+".join(j.tasks)).replace("{variant}", j.column)
      + (" (resume)" if j.resume else "") for j in jobs]
  width = max([40] + [len(n) + 2 for n in names])  # a packed job's name can be long
  lines = [f"campaign {campaign.name}: {len(campaign.tasks)} tasks x {len(campaign.columns)} "
           f"{'algos' if not campaign.variants else 'columns'} x "
           f"{len(campaign.seeds)} seeds, profile {campaign.profile}, at most {budget_s / 60:g} "
           f"min per job; cells: " + count_text(states),
           f"{'#':>3}  {'job':<{width}}{'learners':>9}{'updates left':>14}{'est min':>9}  throughput"]
  for i, (j, name) in enumerate(zip(jobs, names), 1):
    lines.append(f"{i:>3}  {name:<{width}}{j.learners:>9}"
                 f"{j.updates_left:>14}{j.estimate_s / 60:>9.1f}  {j.source}"
                 + (f"; ~{j.leases} leases" if j.split else "; one longer lease" if j.too_long
                    else ""))
  for i, j in enumerate(jobs, 1):
    what = (f"job {i} ({'+'.join(j.tasks)} {j.column} x{j.learners}) needs "
            f"{j.estimate_s / 60:.1f} min")
    mib = j.checkpoint_bytes / 2 ** 20
    if j.split:
      lines.append(f"note: {what}, more than one {budget_s / 60:g}-min job: it runs across "
                   f"~{j.leases} leases, each stopping at an iteration boundary with a checkpoint "
                   "(experiments.run --max_minutes) and resumed by the next; that checkpoint "
                   f"(~{mib:.1f} MiB by the run's end) must come back from each lease (pack takes "
                   f"it up to --max_checkpoint_mib={max_checkpoint_mib:g})")
    elif j.too_long:
      lines.append(f"note: {what}, more than one {budget_s / 60:g}-min job, and its checkpoint "
                   f"(~{mib:.1f} MiB by the run's end) is over --max_checkpoint_mib="
                   f"{max_checkpoint_mib:g}, so it cannot continue on another lease: it needs a "
                   f"lease that long (`campaign run --minutes`, which skips it while fewer "
                   "minutes are left) or a smaller protocol")
  total = sum(j.estimate_s for j in jobs) / 60
  builds = list(dict.fromkeys(t for j in jobs
                              for t in dataset_builds(campaign, j.tasks, j.columns[0])))
  datasets = (f"plus {model.dataset_s / 60:.1f} min for each of {len(builds)} datasets a machine "
              f"lacks ({', '.join(builds)})" if builds else "no dataset to build")
  longer = sum(j.too_long for j in jobs)
  lines.append(f"{len(jobs)} jobs, ~{total:.0f} GPU-min, {datasets}: about "
               f"{leases_needed(campaign, jobs, budget_s, model)} leases of {budget_s / 60:g} min, "
               "run in order" + (f" ({longer} of them longer: one per too long job)" if longer
                                 else ""))
  notes = [damage_text(damaged_runs(campaign, root)), stale_text(stale_runs(campaign, root))]
  lines += [n for n in notes if n]
  lines += [" ".join(j.argv(campaign)) for j in jobs]
  return "\n".join(lines)


def blocked(campaign: Campaign, root: str, jobs: list[Job]) -> list[RunDir]:
  """The stale run directories a job of `jobs` would write into (experiments.run refuses a
  workdir holding another config's run)."""
  into = {os.path.abspath(w) for j in jobs for w in j.workdirs}
  return [r for r in stale_runs(campaign, root) if os.path.abspath(r.path) in into]


def leases_needed(campaign: Campaign, jobs: list[Job], budget_s: float, model: TimeModel) -> int:
  """Leases `campaign run` takes for `jobs` in order, each a fresh machine (no datasets yet); a
  too_long job takes one of its own (a longer one)."""
  n, left, tasks = 0, 0.0, set()
  for j in jobs:
    if j.split:
      n, left = n + j.leases, 0.0
      continue
    need = lambda: j.estimate_s + model.dataset_s * len(
        set(dataset_builds(campaign, j.tasks, j.columns[0])) - tasks)
    if need() > left:
      n, left, tasks = n + 1, budget_s, set()
    left -= need()
    tasks.update(j.tasks)
  return n
