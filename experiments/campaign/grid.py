"""A campaign's grid and the data types the planner, the executors and the archive share.

A campaign is experiments/campaigns/<name>.py (or a path to such a file): get_config() returns
{tasks, algos, seeds, profile, overrides} (optionally variants, reuse, datasets, pack_tasks);
overrides are experiments.run flags for every job. Its columns are its algos (--algo presets) and
its variants ({name: {algo, overrides}}: a preset with overrides of its own over the campaign's).
Cell (task, column, seed) lives in <results_root>/<name>/<task>/<column>/s<first>[-<last>]/, the
standard run directory of the run that packs seeds first..last (`--seed=first --num_seeds=n`;
cell seed first+k is learner k of that run), unless another folder holds it (`homes`): a column
that reads no dataset runs once per env (at the env's first task), and a cell of a campaign named
in `reuse` with the same task, column and seed (checked to run the same config) is read from
that campaign's folder and planned there. Here: the campaign file (Campaign, load_campaign),
where each cell lives (homes), the run directories found and the cells they hold (scan, cells,
locate, cell_states, status_text), a planned job (Job), the time model (TimeModel) and
CampaignError.
"""
from __future__ import annotations

import dataclasses
import glob
import importlib.util
import json
import math
import os
import re
import typing
from typing import Optional

from adaptive_q import config as config_lib

CAMPAIGN_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                            "campaigns")
DEFAULT_BENCH = "experiments/results/bench_updates_h200_2026-12-13.json"  # TimeModel's table
FALLBACK_UPDATES_PER_S = 500.0  # all seeds together, when the table knows nothing at all
# experiments.run flags a campaign may override besides the config fields
RUN_FLAGS = ("env_backend", "dataset_mode", "precision", "checkpoint_every")
_FIELDS = config_lib.CONFIG_FLAGS  # a campaign's config overrides, by experiments.run's flag names
KEYS = ("tasks", "algos", "variants", "seeds", "profile", "overrides", "reuse", "datasets",
        "pack_tasks")
COLUMN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")  # a variant's name is a folder name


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
  variants: dict = dataclasses.field(default_factory=dict)  # column -> (algo, its overrides)
  sources: tuple = ()      # the campaigns of `reuse`, loaded

  @property
  def columns(self) -> tuple:
    """The grid's columns: the algos, then the variants."""
    return self.algos + tuple(self.variants)

  def algo_of(self, column: str) -> str:
    """The --algo preset a column runs."""
    return self.variants[column][0] if column in self.variants else column

  def overrides_of(self, column: str) -> dict:
    """experiments.run flags of a column's jobs: the campaign's, then the variant's own."""
    return {**self.overrides, **(self.variants[column][1] if column in self.variants else {})}

  def config(self, task: str, column: str, seed: int = 0, num_seeds: int = 1):
    values = {name: tuple(value) if isinstance(value, list) else value
              for name, value in self.overrides_of(column).items() if name in _FIELDS}
    return config_lib.make_config(task, self.algo_of(column), self.profile, seed, num_seeds,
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
  if not isinstance(raw.get("variants", {}), dict):
    raise CampaignError(f"{path}: variants={raw['variants']!r} must be a dict {{name: dict(algo="
                        "<preset>, overrides={flag: value})}")
  for key in ("tasks", "algos"):
    if not isinstance(raw.get(key, ()), (list, tuple)):
      raise CampaignError(f"{path}: {key}={raw[key]!r} must be a list")
  if not isinstance(raw.get("reuse", ()), (list, tuple)):
    raise CampaignError(f"{path}: reuse={raw['reuse']!r} must be a list of campaign names")
  return raw


def _override_error(name: str, value) -> Optional[str]:
  """Why `value` cannot be override `name` (a config field's type, or a run flag's), or None;
  'name=value must be ...'."""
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
  return None if ok(value) else f"{name}={value!r} must be {what}"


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
  env = config_lib.TASKS[task][0]
  spec = envs.ENV_SPECS[env]
  widths = tuple(shape[-1] for shape in shapes)
  if widths != (spec.obs_dim, spec.act_dim):
    return (f"{path} holds observations of {widths[0]} and actions of {widths[1]} numbers, "
            f"{env}'s are {spec.obs_dim} and {spec.act_dim} (the dataset of another env?)")
  return None


def load_campaign(spec: str, _loading: tuple = ()) -> Campaign:
  """The campaign named `spec` (or in file `spec`), checked: every (task, column) builds a
  config, and every campaign it reuses runs the cells they share with the same config."""
  path = spec if spec.endswith(".py") else os.path.join(CAMPAIGN_DIR, f"{spec}.py")
  if not os.path.isfile(path):
    known = sorted(f[:-3] for f in os.listdir(CAMPAIGN_DIR) if f.endswith(".py"))
    raise CampaignError(f"no campaign {spec!r} ({path} does not exist); known: {', '.join(known)}")
  raw = _read_campaign_file(path)
  unknown = set(raw) - set(KEYS)
  if unknown:
    raise CampaignError(f"{path}: unknown keys {sorted(unknown)}; use {', '.join(KEYS)}")
  seeds = raw.get("seeds", 1)
  seeds = tuple(range(seeds)) if isinstance(seeds, int) else tuple(seeds)
  name = os.path.basename(path)[:-3]
  variants = _variants(path, raw.get("variants", {}), tuple(raw.get("algos", ())))
  c = Campaign(name, tuple(raw.get("tasks", ())),
               tuple(raw.get("algos", ())), seeds, raw.get("profile", "paper"),
               dict(raw.get("overrides", {})),
               {t: os.path.abspath(p) for t, p in dict(raw.get("datasets", {})).items()},
               raw.get("pack_tasks", True), variants)
  checks = [(c.tasks, f"tasks: give at least one of {', '.join(config_lib.TASKS)}"),
            (c.columns, f"algos: give at least one of {', '.join(config_lib.ALGOS)} (or a "
                        "variant)"),
            (c.seeds and all(isinstance(s, int) and s >= 0 for s in c.seeds)
             and len(set(c.seeds)) == len(c.seeds), f"seeds={seeds!r} must be a count >= 1 or "
             "distinct integers >= 0"),
            (isinstance(c.pack_tasks, bool), f"pack_tasks={c.pack_tasks!r} must be True or False")]
  for task, file in c.datasets.items():
    checks.append((task in c.tasks, f"datasets: {task!r} is not one of the campaign's tasks"))
    checks.append((os.path.exists(file), f"datasets: {task}: {file} does not exist"))
  for where, overrides in [("overrides", c.overrides)] + [
      (f"variants: {v}: overrides", o) for v, (_, o) in c.variants.items()]:
    for flag, value in overrides.items():
      error = (_override_error(flag, value) if flag in _FIELDS or flag in RUN_FLAGS else
               f"{flag!r} is not a config field nor one of {', '.join(RUN_FLAGS)}")
      checks.append((error is None, f"{where}: {error}"))
  for ok, msg in checks:
    if not ok:
      raise CampaignError(f"{path}: {msg}")
  for task, file in c.datasets.items():
    error = _dataset_error(task, file)
    if error:
      raise CampaignError(f"{path}: datasets: {task}: {error}")
  for task in c.tasks:
    for column in c.columns:
      try:
        c.config(task, column)
      except (ValueError, TypeError) as e:
        raise CampaignError(f"{path}: {task} x {column}: {e}") from None
  for column in c.columns:
    _check_run_args(path, c, column)
  sources = tuple(_reused(path, c, r, _loading + (name,)) for r in raw.get("reuse", ()))
  return dataclasses.replace(c, sources=sources)


def _variants(path: str, raw: dict, algos: tuple) -> dict:
  """{name: (algo, overrides)} of a campaign file's `variants` (a dict: _read_campaign_file),
  each entry checked to be dict(algo=<preset>, overrides={flag: value}) under a folder name."""
  out = {}
  for name, v in raw.items():
    bad = ("is not a folder name (letters, digits, _ . -)" if not isinstance(name, str)
           or not COLUMN_NAME.fullmatch(name) else "is also one of algos" if name in algos else
           "must be dict(algo=<preset>, overrides={flag: value})" if not isinstance(v, dict)
           or set(v) - {"algo", "overrides"} or not isinstance(v.get("overrides", {}), dict) else
           f"algo {v.get('algo')!r} is not one of {', '.join(config_lib.ALGOS)}"
           if v.get("algo") not in config_lib.ALGOS else None)
    if bad:
      raise CampaignError(f"{path}: variants: {name!r} {bad}")
    out[name] = (v["algo"], dict(v.get("overrides", {})))
  return out


def _check_run_args(path: str, c: Campaign, column: str) -> None:
  """experiments.run's check of a column's run flags (env_backend, ...), when it sets any."""
  run_args = {k: v for k, v in c.overrides_of(column).items() if k in RUN_FLAGS}
  if not run_args:
    return
  from adaptive_q import runner  # experiments.run's check of these flags
  args = {"env_backend": "auto", "dataset_mode": "d4rl", "precision": "default",
          "checkpoint_every": 1, **run_args}
  try:
    runner.check_run_args(c.config(c.tasks[0], column), **args)
  except (ValueError, TypeError) as e:
    where = "overrides" if column not in c.variants else f"variants: {column}: overrides"
    raise CampaignError(f"{path}: {where}: {e}") from None


def _reused(path: str, c: Campaign, spec, loading: tuple) -> Campaign:
  """The campaign `spec` of c's `reuse`, checked to run every cell both hold with c's config and
  dataset file."""
  if not isinstance(spec, str) or os.path.basename(spec).removesuffix(".py") in loading:
    raise CampaignError(f"{path}: reuse: {spec!r} must name another campaign, not one that "
                        f"reuses this one ({' -> '.join(loading)})")
  try:
    source = load_campaign(spec, loading)
  except CampaignError as e:
    raise CampaignError(f"{path}: reuse: {e}") from None
  for task in set(c.tasks) & set(source.tasks):
    for column in set(c.columns) & set(source.columns):
      ours, theirs = c.config(task, column), source.config(task, column)
      if ours != theirs or c.datasets.get(task) != source.datasets.get(task):
        mine, other = config_lib.flag_values(ours), config_lib.flag_values(theirs)
        differ = ([k for k in ("algo",) if ours.algo != theirs.algo]
                  + [k for k in mine if mine[k] != other.get(k)] or ["datasets"])
        raise CampaignError(f"{path}: reuse: {source.name} runs {task} x {column} with another "
                            f"config ({', '.join(differ)} differ); rename the column or make "
                            "them equal")
  return source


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

  def measured(self) -> list[str]:
    """The methods the table (or --updates_per_s) has numbers for."""
    return sorted({algo for algo, _ in self.points})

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
  column: str
  seeds: tuple
  done: bool
  evaluations: int
  total_evaluations: int
  updates_done: int    # in its newest checkpoint
  damaged: str = ""    # why its config.json cannot be read (its seeds: from its name)


def campaign_dir(campaign: Campaign, root: str) -> str:
  return os.path.join(root, campaign.name)


def run_name(seed: int, num_seeds: int) -> str:
  return f"s{seed}" if num_seeds == 1 else f"s{seed}-{seed + num_seeds - 1}"


def scan(campaign: Campaign, root: str) -> list[RunDir]:
  """Run directories (those with a config.json) of the campaign's (task, column) pairs in its
  own folder."""
  out = []
  for task in campaign.tasks:
    for column in campaign.columns:
      base = os.path.join(campaign_dir(campaign, root), task, column)
      for name in sorted(os.listdir(base)) if os.path.isdir(base) else ():
        path = os.path.join(base, name)
        if os.path.isfile(os.path.join(path, "config.json")):
          out.append(_run_dir(path, task, column))
  return out


def _run_dir(path: str, task: str, column: str) -> RunDir:
  """The run directory `path` as found; a config.json that cannot be read (torn, not the
  runner's) makes it damaged, holding the seeds its name s<a>[-<b>] says."""
  try:
    with open(os.path.join(path, "config.json")) as f:
      config = json.load(f)["config"]
    s, seed = config["schedule"], int(config["seed"])
    seeds = tuple(range(seed, seed + int(config["num_seeds"])))
    total = s["online_steps"] // s["t_online"] + 1
  except (OSError, ValueError, KeyError, TypeError) as e:  # ValueError: also not JSON
    named = re.fullmatch(r"s(\d+)(?:-(\d+))?", os.path.basename(path))
    seeds = tuple(range(int(named[1]), int(named[2] or named[1]) + 1)) if named else ()
    return RunDir(path, task, column, seeds, False, 0, 0, 0, f"{type(e).__name__}: {e}")
  return RunDir(path, task, column, seeds, os.path.isfile(os.path.join(path, "summary.json")),
                len(_records(os.path.join(path, "metrics.jsonl"))), total,
                _checkpoint_updates(path))


def damage_text(runs: list[RunDir]) -> str:
  """One line naming each damaged run directory's config.json and the fix, or ''."""
  damaged = [r for r in runs if r.damaged]
  if not damaged:
    return ""
  return ("damaged: " + "; ".join(f"{os.path.join(r.path, 'config.json')} cannot be read "
                                  f"({r.damaged})" for r in damaged)
          + ". Its cells are not planned: copy the run directory again, or move it away to rerun "
          "them")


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
  """{(task, column, seed): the RunDir holding it}; finished runs claim their cells first, then
  damaged ones the cells left, then an unfinished one that overlaps no claimed cell."""
  claimed = {}
  for run in sorted(runs, key=lambda r: (not r.done, not r.damaged)):
    keys = [(run.task, run.column, s) for s in run.seeds if s in campaign.seeds]
    if keys and (run.done or run.damaged or not any(k in claimed for k in keys)):
      for k in keys:
        claimed.setdefault(k, run)
  return claimed


@dataclasses.dataclass(frozen=True)
class Home:
  """Where a cell's run lives: the folder <root>/<campaign>/<task>/<column>/."""
  campaign: str
  task: str
  column: str

  def __str__(self) -> str:
    return f"{self.campaign}/{self.task}/{self.column}"


def homes(campaign: Campaign) -> dict:
  """{(task, column, seed): Home} of every cell. A column whose config reads no dataset
  (use_dataset False) runs once per env, at the env's first task of the campaign; a cell that a
  reused campaign holds (same task, column and seed; the first such in `reuse`) lives where that
  campaign keeps it."""
  theirs = [(source, homes(source)) for source in campaign.sources]
  out = {}
  for column in campaign.columns:
    for task in campaign.tasks:
      at = task
      if not campaign.config(task, column).replay.use_dataset:
        at = next(t for t in campaign.tasks if _env(t) == _env(task))
      for seed in campaign.seeds:
        found = next((h[(at, column, seed)] for source, h in theirs
                      if (at, column, seed) in h), None)
        out[(task, column, seed)] = found or Home(campaign.name, at, column)
  return out


def own_cells(campaign: Campaign) -> set:
  """The cells whose run this campaign plans: those living in its folder at their own task."""
  return {k for k, h in homes(campaign).items() if h == Home(campaign.name, k[0], k[1])}


def _env(task: str) -> str:
  return config_lib.TASKS[task][0]


def _family(campaign: Campaign) -> dict:
  """{name: Campaign} of the campaign and every campaign it reuses, directly or not."""
  out = {campaign.name: campaign}
  for source in campaign.sources:
    out.update(_family(source))
  return out


@dataclasses.dataclass
class Located:
  """A cell's home and the run directory there that holds it (None: none yet)."""
  home: Home
  run: "RunDir | None"


def locate(campaign: Campaign, root: str) -> dict:
  """{(task, column, seed): Located} of every cell, its run found in its home's folder."""
  claimed = {name: cells(c, scan(c, root)) for name, c in _family(campaign).items()}
  return {k: Located(h, claimed[h.campaign].get((h.task, h.column, k[2])))
          for k, h in homes(campaign).items()}


def damaged_runs(campaign: Campaign, root: str) -> list[RunDir]:
  """The damaged run directories of the campaign's folder, then those of another campaign's
  folder (reuse) that hold one of its cells."""
  own = [r for r in scan(campaign, root) if r.damaged]
  elsewhere = {c.run.path: c.run for c in locate(campaign, root).values()
               if c.home.campaign != campaign.name and c.run is not None and c.run.damaged}
  return own + list(elsewhere.values())


@dataclasses.dataclass
class Job:
  tasks: tuple         # one task, or several of one env whose runs share one program
  column: str          # an --algo preset, or a variant of one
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
            f"--algo={campaign.algo_of(self.column)}", f"--profile={campaign.profile}",
            f"--num_seeds={self.num_seeds}", f"--seed={self.seed}", f"--workdir={self.workdir}",
            "--noprogress"]
    if any(t in campaign.datasets for t in self.tasks):  # '': that task's own dataset
      args += [f"--dataset_path={campaign.datasets.get(t, '')}" for t in self.tasks]
    for name, value in sorted(campaign.overrides_of(self.column).items()):
      args.append(f"--{'' if value else 'no'}{name}" if isinstance(value, bool)
                  else f"--{name}={_flag_text(value)}")
    return args


def _flag_text(value) -> str:
  return ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)




def dataset_builds(campaign: Campaign, tasks, column: str) -> list[str]:
  """The tasks among `tasks` whose dataset a job of `column` builds on a machine that lacks it:
  those whose config (the column's preset and overrides) trains on one the campaign does not
  name."""
  return [t for t in tasks if t not in campaign.datasets
          and campaign.config(t, column).replay.use_dataset]


STATES = ("done", "partial", "pending", "damaged")


def cell_states(campaign: Campaign, root: str) -> dict:
  """{(task, column, seed): one of STATES}, each cell's state in its home."""
  return {k: "pending" if c.run is None else "damaged" if c.run.damaged else
          "done" if c.run.done else "partial" for k, c in locate(campaign, root).items()}


def count_text(states: list[str]) -> str:
  """'3 done, 1 partial, 2 pending' (and 'k damaged' when there are any)."""
  return ", ".join(f"{states.count(k)} {k}" for k in STATES
                   if k != "damaged" or k in states)


def status_text(campaign: Campaign, root: str) -> str:
  """One table: a row per (task, column), a column per seed: done, evaluations k/N, pending or
  damaged; a cell living in another folder (reuse, a column without a dataset) is marked ^;
  then the damaged run directories, if any."""
  located = locate(campaign, root)
  states = list(cell_states(campaign, root).values())
  head = "algo" if not campaign.variants else "column"
  lines = [f"campaign {campaign.name} ({campaign_dir(campaign, root)}): {len(states)} cells, "
           + count_text(states),
           f"{'task':<28}{head:<12}" + "".join(f"{'s' + str(s):>9}" for s in campaign.seeds)]
  elsewhere = {}  # campaign -> marked; this campaign's own: a column without a dataset
  for t in campaign.tasks:
    for a in campaign.columns:
      row = []
      for s in campaign.seeds:
        at = located[(t, a, s)]
        r = at.run
        mark = "" if at.home == Home(campaign.name, t, a) else "^"
        if mark:
          elsewhere[at.home.campaign] = True
        row.append(("pending" if r is None else "damaged" if r.damaged else "done" if r.done
                    else f"{r.evaluations}/{r.total_evaluations}") + mark)
      lines.append(f"{t:<28}{a:<12}" + "".join(f"{c:>9}" for c in row))
  others = [name for name in elsewhere if name != campaign.name]
  if elsewhere:
    lines.append("^ " + "; ".join(
        (["read from " + ", ".join(others) + " (reuse)"] if others else [])
        + (["the run of its env's first task (a column without a dataset)"]
           if campaign.name in elsewhere else [])))
  damage = damage_text(damaged_runs(campaign, root))
  return "\n".join(lines + ([damage] if damage else []))
