"""A campaign's grid and the data types the planner, the executors and the archive share.

A campaign is experiments/campaigns/<name>.py (or a path to such a file): get_config() returns
{tasks, algos, seeds, profile, overrides} (optionally datasets, pack_tasks); overrides are
experiments.run flags for every job. Cell (task, algo, seed) lives in
<results_root>/<name>/<task>/<algo>/s<first>[-<last>]/, the standard run directory of the run
that packs seeds first..last (`--seed=first --num_seeds=n`; cell seed first+k is learner k of
that run). Here: the campaign file (Campaign, load_campaign), the run directories found and the
cells they hold (scan, cells, cell_states, status_text), a planned job (Job), the time model
(TimeModel) and CampaignError.
"""
from __future__ import annotations

import dataclasses
import glob
import importlib.util
import json
import math
import os

from adaptive_q import config as config_lib

CAMPAIGN_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                            "campaigns")
DEFAULT_BENCH = "experiments/results/bench_updates_h200_2026-12-13.json"  # TimeModel's table
FALLBACK_UPDATES_PER_S = 500.0  # all seeds together, when the table knows nothing at all
# experiments.run flags a campaign may override besides the config fields
RUN_FLAGS = ("env_backend", "dataset_mode", "precision", "checkpoint_every")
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


def load_campaign(spec: str) -> Campaign:
  """The campaign named `spec` (or in file `spec`), checked: every (task, algo) builds a config."""
  path = spec if spec.endswith(".py") else os.path.join(CAMPAIGN_DIR, f"{spec}.py")
  if not os.path.isfile(path):
    known = sorted(f[:-3] for f in os.listdir(CAMPAIGN_DIR) if f.endswith(".py"))
    raise CampaignError(f"no campaign {spec!r} ({path} does not exist); known: {', '.join(known)}")
  module_spec = importlib.util.spec_from_file_location(f"_campaign_{os.getpid()}", path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  raw = dict(module.get_config())
  unknown = set(raw) - {"tasks", "algos", "seeds", "profile", "overrides", "datasets",
                        "pack_tasks"}
  if unknown:
    raise CampaignError(f"{path}: unknown keys {sorted(unknown)}; use tasks, algos, seeds, "
                        "profile, overrides, datasets, pack_tasks")
  seeds = raw.get("seeds", 1)
  seeds = tuple(range(seeds)) if isinstance(seeds, int) else tuple(seeds)
  c = Campaign(os.path.basename(path)[:-3], tuple(raw.get("tasks", ())),
               tuple(raw.get("algos", ())), seeds, raw.get("profile", "paper"),
               dict(raw.get("overrides", {})),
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
  for name in c.overrides:
    checks.append((name in _FIELDS or name in RUN_FLAGS, f"overrides: {name!r} is not a config "
                   f"field nor one of {', '.join(RUN_FLAGS)}"))
  for ok, msg in checks:
    if not ok:
      raise CampaignError(f"{path}: {msg}")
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


class TimeModel:
  """How long a job takes: startup plus updates at the measured speed of an S-seed program
  ((algo, dtype, S) points of a bench table), plus building a missing dataset."""

  def __init__(self, points: dict, efficiency: float, startup_s: float, dataset_s: float):
    self.points = points  # {(algo, dtype): {S: updates/s of all S seeds}}
    self.efficiency, self.startup_s, self.dataset_s = efficiency, startup_s, dataset_s

  @classmethod
  def from_flags(cls, path: str, overrides: list[str], efficiency: float, startup_s: float,
                 dataset_s: float):
    points = {}
    if path:
      with open(path) as f:
        bench = json.load(f)
      for run in bench["runs"]:
        for r in run["fused"]:
          key = (r["algo"], r["compute_dtype"])
          rate = min(r["updates_per_s_total"], points.get(key, {}).get(r["num_seeds"], math.inf))
          points.setdefault(key, {})[r["num_seeds"]] = rate
    for spec in overrides:
      try:
        head, rate = spec.split("=")
        algo, s = head.split(":")
        points.setdefault((algo, "float32"), {})[int(s)] = float(rate)
      except ValueError:
        raise CampaignError(f"--updates_per_s={spec!r} must look like ALGO:S=RATE, "
                            "e.g. gcql:5=2967")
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
