r"""Lease-sized campaigns: a grid of experiments.run jobs, each sized to finish inside one GPU lease.

  python -m experiments.campaign plan    --campaign=table1_random --budget_min=20
  python -m experiments.campaign run     --campaign=table1_random --budget_min=20 [--minutes=20]
  python -m experiments.campaign status  --campaign=table1_random
  python -m experiments.campaign submit  --campaign=table1_random --executor=slurm
  python -m experiments.campaign pack    --campaign=table1_random --out=$OUT/table1_random.tgz
  python -m experiments.campaign collect --archive=DIR/table1_random.tgz

A campaign is experiments/campaigns/<name>.py (or a path to such a file): get_config() returns
{tasks, algos, seeds, profile, overrides} (optionally datasets, pack_tasks); overrides are
experiments.run flags for every job. Cell (task, algo, seed) lives in
<results_root>/<name>/<task>/<algo>/s<first>[-<last>]/, the standard run directory of the run
that packs seeds first..last (`--seed=first --num_seeds=n`; cell seed first+k is learner k of
that run). With pack_tasks (the default) one job may hold that run of several tasks of one env,
sharing one compiled program (`--config=<task>,<task> --workdir=.../{task}/<algo>/s...`), each
writing its own run directory. The plan is recomputed from the grid and the run directories
found, so finished cells are never planned again and an unfinished run directory is resumed by
the same command. Time estimates: startup_s + updates x (seconds per update of a program of all
the job's learners, from the bench table) / efficiency, plus dataset_s per task whose dataset is
not on the machine (its first job builds it). experiments/campaign_jobs.py runs the jobs,
experiments/campaign_archive.py packs and collects them (BUILD.md "Campaigns").
"""
from __future__ import annotations

import dataclasses
import glob
import importlib.util
import json
import math
import os
import sys
import typing
from typing import Optional

from absl import app, flags

from adaptive_q import config as config_lib

FLAGS = flags.FLAGS
DEFAULT_BENCH = "experiments/results/bench_updates_h200_2026-12-13.json"


def _define_flags():
  """The command line's flags (defined only when run as a program: experiments.report has
  --campaign and --out too)."""
  flags.DEFINE_string("campaign", None, "A name in experiments/campaigns/ or a path to a .py file.")
  flags.DEFINE_string("results_root", "experiments/results", "Campaign folders go here.")
  flags.DEFINE_float("budget_min", 20.0, "GPU-minutes one job may take (a lease's usable time).")
  flags.DEFINE_float("minutes", None, "run: stop before a job that would not fit this many minutes "
                     "(default --budget_min).")
  flags.DEFINE_string("bench", DEFAULT_BENCH, "Throughput table (experiments.bench output); '' "
                      "for none.")
  flags.DEFINE_multi_string("updates_per_s", [], "ALGO:S=RATE: updates/s of all S seeds together "
                            "(float32), overriding the table (repeatable).")
  flags.DEFINE_float("efficiency", 0.75, "Run throughput / bench throughput (0.77 measured: the "
                     "short protocol's 455 vs 593 steps/s; env steps and evaluation).")
  flags.DEFINE_float("startup_s", 90.0, "Seconds per process before training: imports, dataset "
                     "load, compilation (about 65 measured for the short protocol).")
  flags.DEFINE_float("dataset_s", 150.0, "Seconds to build a missing 1M-row dataset (README).")
  flags.DEFINE_enum("executor", "local", ("local", "slurm"), "submit: submitit executor.")
  flags.DEFINE_string("slurm_partition", None, "submit --executor=slurm: the partition.")
  flags.DEFINE_string("out", None, "pack: the archive to write.")
  flags.DEFINE_string("logs", None, "pack: a folder of job logs to include (device.sh's /tmp/aq).")
  flags.DEFINE_float("max_checkpoint_mib", 8.0, "pack: include an unfinished run's newest "
                     "checkpoint only when it is at most this big.")
  flags.DEFINE_string("archive", None, "collect: an archive written by pack.")


CAMPAIGN_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "campaigns")
PAUSED = 75  # exit status: stopped with jobs left (experiments.run --max_minutes uses it too)
FALLBACK_UPDATES_PER_S = 500.0  # all seeds together, when the table knows nothing at all
RUN_FLAGS = ("env_backend", "dataset_mode", "precision", "checkpoint_every")  # besides config fields
_FIELDS = config_lib.CONFIG_FLAGS  # a campaign's config overrides, by experiments.run's flag names


class CampaignError(ValueError):
  """A campaign that cannot be planned or run; the message names the fix."""


@dataclasses.dataclass(frozen=True)
class Campaign:
  name: str
  tasks: tuple
  algos: tuple
  seeds: tuple
  profile: str
  overrides: dict
  datasets: dict = dataclasses.field(default_factory=dict)  # task -> D4RL HDF5 / Minari path
  pack_tasks: bool = True  # a job may pack several tasks of one env (their runs share a program)

  def config(self, task: str, algo: str, seed: int = 0, num_seeds: int = 1):
    values = {name: tuple(value) if isinstance(value, list) else value
              for name, value in self.overrides.items() if name in _FIELDS}
    return config_lib.make_config(task, algo, self.profile, seed, num_seeds,
                                  config_lib.flag_overrides(values))


def _read_campaign_file(path: str) -> dict:
  """get_config() of the campaign file `path`; CampaignError naming the file when it does not
  import, defines no get_config, or get_config() raises or returns no dict."""
  module_spec = importlib.util.spec_from_file_location(f"_campaign_{os.getpid()}", path)
  module = importlib.util.module_from_spec(module_spec)
  try:
    module_spec.loader.exec_module(module)
  except SyntaxError as e:
    raise CampaignError(f"{path}: SyntaxError at line {e.lineno}: {e.msg}") from None
  except Exception as e:  # the file's own code: any error it raises is the file's mistake
    raise CampaignError(f"{path}: importing it raised {type(e).__name__}: {e}") from None
  if not callable(getattr(module, "get_config", None)):
    raise CampaignError(f"{path}: defines no get_config() (it must return a dict of tasks, algos, "
                        "seeds, profile, overrides)")
  try:
    raw = module.get_config()
  except Exception as e:
    raise CampaignError(f"{path}: get_config() raised {type(e).__name__}: {e}") from None
  if not isinstance(raw, dict):
    raise CampaignError(f"{path}: get_config() returned {type(raw).__name__}, not a dict of tasks, "
                        "algos, seeds, profile, overrides")
  for key in ("overrides", "datasets"):
    if not isinstance(raw.get(key, {}), dict):
      raise CampaignError(f"{path}: {key}={raw[key]!r} must be a dict")
  for key in ("tasks", "algos"):
    if not isinstance(raw.get(key, ()), (list, tuple)):
      raise CampaignError(f"{path}: {key}={raw[key]!r} must be a list")
  return raw


def _override_error(name: str, value) -> Optional[str]:
  """Why `value` cannot be override `name` (a config field's type, or a run flag's), or None."""
  if name in _FIELDS:
    flag = _FIELDS[name]
    kind = typing.get_type_hints(flag.section)[flag.field.name]
  else:
    kind = int if name == "checkpoint_every" else str
  number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
  checks = {bool: (lambda v: isinstance(v, bool), "True or False"),
            int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
            float: (number, "a number"),
            Optional[float]: (lambda v: v is None or number(v), "a number or None"),
            str: (lambda v: isinstance(v, str), "a string")}
  ok, what = checks.get(kind, (lambda v: isinstance(v, (list, tuple)) and all(
      isinstance(x, int) and not isinstance(x, bool) for x in v), "a list of integers"))
  return None if ok(value) else f"overrides: {name}={value!r} must be {what}"


def _dataset_error(task: str, path: str) -> Optional[str]:
  """Why the D4RL file or Minari folder `path` cannot be `task`'s dataset (its observation and
  action widths are another env's, or it cannot be read), or None; reads shapes only."""
  from adaptive_q import envs
  from adaptive_q.data import d4rl, minari
  try:
    if os.path.isdir(path):
      with d4rl.open_hdf5(minari._data_dir(path, None) / minari.MAIN_FILE) as f:
        shapes = f["episode_0/observations"].shape, f["episode_0/actions"].shape
    else:
      with d4rl.open_hdf5(path) as f:
        shapes = f["observations"].shape, f["actions"].shape
  except (d4rl.DatasetError, KeyError) as e:
    return f"{path} cannot be read as a dataset ({e})"
  env = _env(task)
  spec = envs.ENV_SPECS[env]
  widths = tuple(shape[-1] for shape in shapes)
  if widths != (spec.obs_dim, spec.act_dim):
    return (f"{path} holds observations of {widths[0]} and actions of {widths[1]} numbers, "
            f"{env}'s are {spec.obs_dim} and {spec.act_dim} (the dataset of another env?)")
  return None


def load_campaign(spec: str) -> Campaign:
  """The campaign named `spec` (or in file `spec`), checked: every (task, algo) builds a config."""
  path = spec if spec.endswith(".py") else os.path.join(CAMPAIGN_DIR, f"{spec}.py")
  if not os.path.isfile(path):
    known = sorted(f[:-3] for f in os.listdir(CAMPAIGN_DIR) if f.endswith(".py"))
    raise CampaignError(f"no campaign {spec!r} ({path} does not exist); known: {', '.join(known)}")
  raw = _read_campaign_file(path)
  unknown = set(raw) - {"tasks", "algos", "seeds", "profile", "overrides", "datasets",
                        "pack_tasks"}
  if unknown:
    raise CampaignError(f"{path}: unknown keys {sorted(unknown)}; use tasks, algos, seeds, "
                        "profile, overrides, datasets, pack_tasks")
  seeds = raw.get("seeds", 1)
  seeds = tuple(range(seeds)) if isinstance(seeds, int) else tuple(seeds)
  c = Campaign(os.path.basename(path)[:-3], tuple(raw.get("tasks", ())), tuple(raw.get("algos", ())),
               seeds, raw.get("profile", "paper"), dict(raw.get("overrides", {})),
               {t: os.path.abspath(p) for t, p in dict(raw.get("datasets", {})).items()},
               raw.get("pack_tasks", True))
  checks = [(c.tasks, f"tasks: give at least one of {', '.join(config_lib.TASKS)}"),
            (c.algos, f"algos: give at least one of {', '.join(config_lib.ALGOS)}"),
            (c.seeds and all(isinstance(s, int) and s >= 0 for s in c.seeds)
             and len(set(c.seeds)) == len(c.seeds), f"seeds={seeds!r} must be a count >= 1 or "
             "distinct integers >= 0"),
            (isinstance(c.pack_tasks, bool), f"pack_tasks={c.pack_tasks!r} must be True or False")]
  for task, file in c.datasets.items():
    checks.append((task in c.tasks, f"datasets: {task!r} is not one of the campaign's tasks"))
    checks.append((os.path.exists(file), f"datasets: {task}: {file} does not exist"))
  for name, value in c.overrides.items():
    if name in _FIELDS or name in RUN_FLAGS:
      error = _override_error(name, value)
      checks.append((error is None, error))
    else:
      checks.append((False, f"overrides: {name!r} is not a config field nor one of "
                            f"{', '.join(RUN_FLAGS)}"))
  for ok, msg in checks:
    if not ok:
      raise CampaignError(f"{path}: {msg}")
  for task, file in c.datasets.items():
    error = _dataset_error(task, file)
    if error:
      raise CampaignError(f"{path}: datasets: {task}: {error}")
  for task in c.tasks:
    for algo in c.algos:
      try:
        c.config(task, algo)
      except (ValueError, TypeError) as e:
        raise CampaignError(f"{path}: {task} x {algo}: {e}") from None
  run_args = {k: c.overrides[k] for k in RUN_FLAGS if k in c.overrides}
  if run_args:
    from adaptive_q import runner  # experiments.run's check of these flags
    args = {"env_backend": "auto", "dataset_mode": "d4rl", "precision": "default",
            "checkpoint_every": 1, **run_args}
    try:
      runner.check_run_args(c.config(c.tasks[0], c.algos[0]), **args)
    except (ValueError, TypeError) as e:
      raise CampaignError(f"{path}: overrides: {e}") from None
  return c


def _read_bench(path: str) -> dict:
  """{(algo, dtype): {S: updates/s of all S seeds}} of a bench table (the slower of duplicate
  entries); CampaignError naming the file when it cannot be read or is not such a table."""
  points = {}
  try:
    with open(path) as f:
      bench = json.load(f)
    for run in bench["runs"]:
      for r in run["fused"]:
        key, seeds = (str(r["algo"]), str(r["compute_dtype"])), int(r["num_seeds"])
        rate = float(r["updates_per_s_total"])
        if not (seeds >= 1 and rate > 0):
          raise ValueError(f"num_seeds={seeds}, updates_per_s_total={rate} must be >= 1 and > 0")
        points.setdefault(key, {})[seeds] = min(rate, points.get(key, {}).get(seeds, math.inf))
  except (OSError, ValueError, KeyError, TypeError) as e:  # ValueError: also not JSON or UTF-8
    raise CampaignError(f"cannot read the throughput table --bench={path} ({type(e).__name__}: "
                        f"{e}); pass an experiments.bench output, or --bench='' for the "
                        "fallback") from None
  return points


class TimeModel:
  """How long a job takes: startup plus updates at the measured speed of an S-seed program
  ((algo, dtype, S) points of a bench table), plus building a missing dataset."""

  def __init__(self, points: dict, efficiency: float, startup_s: float, dataset_s: float):
    self.points = points  # {(algo, dtype): {S: updates/s of all S seeds}}
    self.efficiency, self.startup_s, self.dataset_s = efficiency, startup_s, dataset_s

  @classmethod
  def from_flags(cls, path: str, overrides: list[str], efficiency: float, startup_s: float,
                 dataset_s: float):
    points = _read_bench(path) if path else {}
    for spec in overrides:
      try:
        head, rate = spec.split("=")
        algo, s = head.split(":")
        points.setdefault((algo, "float32"), {})[int(s)] = float(rate)
      except ValueError:
        raise CampaignError(f"--updates_per_s={spec!r} must look like ALGO:S=RATE, e.g. gcql:5=2967")
    if not 0 < efficiency <= 1 or min(startup_s, dataset_s) < 0:
      raise CampaignError(f"--efficiency={efficiency} must be in (0, 1], --startup_s={startup_s} "
                          f"and --dataset_s={dataset_s} >= 0")
    return cls(points, efficiency, startup_s, dataset_s)

  def step_s(self, algo: str, dtype: str, seeds: int) -> tuple[float, str]:
    """(seconds per update of all `seeds` seeds, where the number came from)."""
    for key, source in (((algo, dtype), "table"), ((algo, "float32"), "table (float32)")):
      if key in self.points:
        return _interpolate(self.points[key], seeds), source
    if self.points:  # an unmeasured method: twice the slowest measured one
      return 2 * max(_interpolate(p, seeds) for p in self.points.values()), "fallback"
    return seeds / FALLBACK_UPDATES_PER_S, "fallback"

  def seconds(self, algo: str, dtype: str, seeds: int, updates: int) -> float:
    return self.startup_s + updates * self.step_s(algo, dtype, seeds)[0] / self.efficiency


def _interpolate(rates: dict, s: int) -> float:
  """Seconds per step at `s` seeds: linear in s between measured points and beyond the last two
  (beyond a single point: linear from 0); below the first point, the first point's."""
  xs = sorted(rates)
  ts = [x / rates[x] for x in xs]
  if s <= xs[0]:
    return ts[0]
  if len(xs) == 1:
    return ts[0] * s / xs[0]
  i = next((k for k in range(1, len(xs)) if s <= xs[k]), len(xs) - 1)
  return ts[i - 1] + (ts[i] - ts[i - 1]) * (s - xs[i - 1]) / (xs[i] - xs[i - 1])


@dataclasses.dataclass
class RunDir:
  """One run directory of the campaign and how far it got."""
  path: str
  task: str
  algo: str
  seeds: tuple
  done: bool
  evaluations: int
  total_evaluations: int
  updates_done: int    # in its newest checkpoint


def campaign_dir(campaign: Campaign, root: str) -> str:
  return os.path.join(root, campaign.name)


def run_name(seed: int, num_seeds: int) -> str:
  return f"s{seed}" if num_seeds == 1 else f"s{seed}-{seed + num_seeds - 1}"


def scan(campaign: Campaign, root: str) -> list[RunDir]:
  """Run directories (those with a config.json) of the campaign's (task, algo) pairs."""
  out = []
  for task in campaign.tasks:
    for algo in campaign.algos:
      base = os.path.join(campaign_dir(campaign, root), task, algo)
      for name in sorted(os.listdir(base)) if os.path.isdir(base) else ():
        path = os.path.join(base, name)
        if not os.path.isfile(os.path.join(path, "config.json")):
          continue
        with open(os.path.join(path, "config.json")) as f:
          config = json.load(f)["config"]
        s = config["schedule"]
        out.append(RunDir(path, task, algo,
                          tuple(range(config["seed"], config["seed"] + config["num_seeds"])),
                          os.path.isfile(os.path.join(path, "summary.json")),
                          len(_records(os.path.join(path, "metrics.jsonl"))),
                          s["online_steps"] // s["t_online"] + 1, _checkpoint_updates(path)))
  return out


def _checkpoint_updates(run: str) -> int:
  """Updates per learner in the newest complete checkpoint (0 without one: a resume starts over)."""
  metas = sorted(glob.glob(os.path.join(run, "checkpoints", "iter_*", "meta.json")))
  for meta in reversed(metas):
    try:
      with open(meta) as f:
        return int(json.load(f)["updates"])
    except (OSError, ValueError, KeyError):
      continue
  return 0


def _records(path: str) -> list[dict]:
  """metrics.jsonl's records (a torn last line from a kill is dropped)."""
  out = []
  if os.path.isfile(path):
    with open(path) as f:
      for line in f:
        try:
          out.append(json.loads(line))
        except json.JSONDecodeError:
          break
  return out


def cells(campaign: Campaign, runs: list[RunDir]) -> dict:
  """{(task, algo, seed): the RunDir holding it}; finished runs claim their cells first, then an
  unfinished one that overlaps no claimed cell."""
  claimed = {}
  for run in sorted(runs, key=lambda r: not r.done):
    keys = [(run.task, run.algo, s) for s in run.seeds if s in campaign.seeds]
    if keys and (run.done or not any(k in claimed for k in keys)):
      for k in keys:
        claimed.setdefault(k, run)
  return claimed


@dataclasses.dataclass
class Job:
  tasks: tuple         # one task, or several of one env whose runs share one program
  algo: str
  seed: int
  num_seeds: int       # per task
  workdir: str         # the run directory; with several tasks a template holding {task}
  resume: bool         # continues unfinished run directories
  updates: int         # per learner, whole run
  updates_left: int
  estimate_s: float    # one process from here to the end (without building a dataset)
  segment_s: float     # one process up to its next checkpoint (the least a lease must hold)
  split: bool          # does not fit one budget: continued by resume across leases
  leases: int
  source: str          # where the throughput came from

  @property
  def workdirs(self) -> list[str]:
    """Each task's run directory."""
    return [self.workdir.replace("{task}", t) for t in self.tasks]

  @property
  def learners(self) -> int:
    return len(self.tasks) * self.num_seeds

  def argv(self, campaign: Campaign, python: str = "python") -> list[str]:
    args = [python, "-m", "experiments.run", f"--config={','.join(self.tasks)}",
            f"--algo={self.algo}", f"--profile={campaign.profile}",
            f"--num_seeds={self.num_seeds}", f"--seed={self.seed}", f"--workdir={self.workdir}",
            "--noprogress"]
    if any(t in campaign.datasets for t in self.tasks):  # '': that task's own dataset
      args += [f"--dataset_path={campaign.datasets.get(t, '')}" for t in self.tasks]
    for name, value in sorted(campaign.overrides.items()):
      args.append(f"--{'' if value else 'no'}{name}" if isinstance(value, bool)
                  else f"--{name}={_flag_text(value)}")
    return args


def _flag_text(value) -> str:
  return ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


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


def cell_states(campaign: Campaign, root: str) -> dict:
  """{(task, algo, seed): 'done' | 'partial' | 'pending'}."""
  claimed = cells(campaign, scan(campaign, root))
  return {(t, a, s): "pending" if (t, a, s) not in claimed else
          "done" if claimed[(t, a, s)].done else "partial"
          for t in campaign.tasks for a in campaign.algos for s in campaign.seeds}


def status_text(campaign: Campaign, root: str) -> str:
  """One table: a row per (task, algo), a column per seed: done, evaluations k/N, or pending."""
  claimed = cells(campaign, scan(campaign, root))
  states = list(cell_states(campaign, root).values())
  lines = [f"campaign {campaign.name} ({campaign_dir(campaign, root)}): {len(states)} cells, "
           + ", ".join(f"{states.count(k)} {k}" for k in ("done", "partial", "pending")),
           f"{'task':<28}{'algo':<12}" + "".join(f"{'s' + str(s):>9}" for s in campaign.seeds)]
  for t in campaign.tasks:
    for a in campaign.algos:
      row = []
      for s in campaign.seeds:
        r = claimed.get((t, a, s))
        row.append("pending" if r is None else "done" if r.done else
                   f"{r.evaluations}/{r.total_evaluations}")
      lines.append(f"{t:<28}{a:<12}" + "".join(f"{c:>9}" for c in row))
  return "\n".join(lines)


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


COMMANDS = ("plan", "run", "status", "submit", "pack", "collect")


def main(argv):
  if len(argv) != 2 or argv[1] not in COMMANDS:
    raise app.UsageError(f"give one command: {', '.join(COMMANDS)}")
  command = argv[1]
  from experiments import campaign_archive, campaign_jobs
  try:
    if command == "collect":
      if not FLAGS.archive:
        raise CampaignError("collect needs --archive=PATH (written by `campaign pack`)")
      sys.exit(campaign_archive.collect_main(FLAGS.archive, FLAGS.results_root))
    if not FLAGS.campaign:
      raise CampaignError("--campaign is required: a name in experiments/campaigns/ or a .py file")
    campaign = load_campaign(FLAGS.campaign)
    if command == "status":
      print(status_text(campaign, FLAGS.results_root))
      return
    if command == "pack":
      if not FLAGS.out:
        raise CampaignError("pack needs --out=PATH.tgz")
      campaign_archive.pack(campaign_dir(campaign, FLAGS.results_root), FLAGS.out, FLAGS.logs,
                            FLAGS.max_checkpoint_mib)
      return
    if FLAGS.budget_min <= 0:
      raise CampaignError(f"--budget_min={FLAGS.budget_min:g} must be > 0")
    model = TimeModel.from_flags(FLAGS.bench, FLAGS.updates_per_s, FLAGS.efficiency,
                                 FLAGS.startup_s, FLAGS.dataset_s)
    jobs = plan(campaign, FLAGS.results_root, FLAGS.budget_min * 60, model)
    if command == "plan":
      print(describe(campaign, FLAGS.results_root, jobs, model, FLAGS.budget_min * 60))
    elif command == "run":
      minutes = FLAGS.budget_min if FLAGS.minutes is None else FLAGS.minutes
      sys.exit(campaign_jobs.execute(campaign, FLAGS.results_root, jobs, model, minutes))
    else:
      sys.exit(campaign_jobs.submit(campaign, FLAGS.results_root, jobs, FLAGS.executor,
                                    FLAGS.budget_min, FLAGS.slurm_partition))
  except CampaignError as e:
    print(f"CampaignError: {e}", file=sys.stderr)
    sys.exit(1)


if __name__ == "__main__":
  from experiments import campaign  # the instance campaign_jobs imports: one CampaignError
  campaign._define_flags()
  app.run(campaign.main)
