"""Where a campaign's cells live and how far they got: the data types the planner, the
executors and the archive share.

Cell (task, column, seed) lives in <results_root>/<name>/<task>/<column>/s<first>[-<last>]/, the
standard run directory of the run that packs seeds first..last (`--seed=first --num_seeds=n`;
cell seed first+k is learner k of that run), unless another folder holds it (`homes`): a column
that reads no dataset runs once per env (at the env's first task), and a cell of a campaign named
in `reuse` with the same task, column and seed is read from that campaign's folder and planned
there. Here: where each cell lives (homes), the run directories found and the cells they hold
(scan, cells, locate, cell_states, status_text) and a planned job (Job). The campaign file is
spec.py (Campaign, load_campaign, CampaignError), the time model timing.py (TimeModel).
"""
from __future__ import annotations

import dataclasses
import glob
import json
import os
import re

from adaptive_q import config as config_lib
from experiments.campaign.spec import RUN_FLAGS, Campaign, CampaignError, config_differences

# The biggest checkpoint that travels (--max_checkpoint_mib): `campaign pack` takes an unfinished
# run's newest checkpoint into the archive up to this size (one $OUT file holds at most 16 MiB,
# the archive at most archive.MAX_ARCHIVE_BYTES), and the planner lets a job span leases only when
# its runs' checkpoints are estimated at most this at their end.
MAX_CHECKPOINT_MIB = 14.0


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
  damaged: str = ""    # why `damaged_file` cannot be read (config.json: its seeds from its name)
  damaged_file: str = "config.json"
  stale: tuple = ()    # the flags where its config differs from what the campaign plans


def campaign_dir(campaign: Campaign, root: str) -> str:
  return os.path.join(root, campaign.name)


def check_results_root(root: str) -> None:
  """CampaignError when --results_root names something that is not a folder (a file)."""
  if os.path.exists(root) and not os.path.isdir(root):
    raise CampaignError(f"--results_root={root} is a file, not a folder; pass the folder the "
                        "campaign folders go in")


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
          out.append(_run_dir(path, task, column, campaign))
  return out


def _read_json(path: str) -> dict:
  """The JSON object in file `path`; ValueError when it is not one (torn, empty, a list)."""
  with open(path) as f:
    value = json.load(f)
  if not isinstance(value, dict):
    raise ValueError(f"it holds a {type(value).__name__}, not a JSON object")
  return value


def run_damage(path: str) -> tuple[str, str]:
  """(file, why) of the first file of run directory `path` that cannot be read as experiments.run
  writes it, ('', '') when none: config.json (a JSON object with the run's config), summary.json
  when there is one (a JSON object, per-seed scores for each seed), and a finished run's
  metrics.jsonl (every line a record; an unfinished run's torn last line is a kill's, dropped)."""
  file = "config.json"
  try:
    config = _read_json(os.path.join(path, file))["config"]
    s, num_seeds = config["schedule"], int(config["num_seeds"])
    int(config["seed"]) + int(s["online_steps"]) // int(s["t_online"])  # numbers, t_online > 0
    if not os.path.isfile(os.path.join(path, "summary.json")):
      return "", ""
    file = "summary.json"
    summary = _read_json(os.path.join(path, file))
    for key in ("max_normalized_score", "final_normalized_score"):
      if key in summary and len(summary[key]["per_seed"]) != num_seeds:
        raise ValueError(f"{key}.per_seed holds {len(summary[key]['per_seed'])} scores for "
                         f"{num_seeds} seeds")
    file = "metrics.jsonl"
    if os.path.isfile(os.path.join(path, file)):
      with open(os.path.join(path, file)) as f:
        for i, line in enumerate(f, 1):
          if line.strip() and not isinstance(json.loads(line), dict):
            raise ValueError(f"line {i} is not a record")
  except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError) as e:
    return file, f"{type(e).__name__}: {e}"  # ValueError: also not JSON or UTF-8
  return "", ""


def _run_dir(path: str, task: str, column: str, campaign: Campaign) -> RunDir:
  """The run directory `path` as found; a file that cannot be read (run_damage) makes it
  damaged (a torn config.json: holding the seeds its name s<a>[-<b>] says), a config other than
  the one the campaign plans for its cells makes it stale."""
  file, why = run_damage(path)
  if file == "config.json":
    named = re.fullmatch(r"s(\d+)(?:-(\d+))?", os.path.basename(path))
    seeds = tuple(range(int(named[1]), int(named[2] or named[1]) + 1)) if named else ()
    return RunDir(path, task, column, seeds, False, 0, 0, 0, why)
  with open(os.path.join(path, "config.json")) as f:
    info = json.load(f)
  config = info["config"]
  s, seed = config["schedule"], int(config["seed"])
  seeds = tuple(range(seed, seed + int(config["num_seeds"])))
  run = RunDir(path, task, column, seeds, not file and os.path.isfile(
      os.path.join(path, "summary.json")), len(_records(os.path.join(path, "metrics.jsonl"))),
               s["online_steps"] // s["t_online"] + 1, _checkpoint_updates(path), why,
               file or "config.json")
  if not file:
    run.stale = tuple(_stale(campaign, task, column, info, seeds))
  return run


def _stale(campaign: Campaign, task: str, column: str, info: dict, seeds: tuple) -> list[str]:
  """The flags where a run's config.json (`info`) differs from the config the campaign plans
  for (task, column) at the run's seeds (spec.config_differences of its `config`; its `profile`,
  which also sizes the dataset); ['seed'] when it plans none."""
  profile = ["profile"] if info.get("profile", campaign.profile) != campaign.profile else []
  try:
    planned = campaign.config(task, column, seeds[0], len(seeds))
  except (ValueError, TypeError, IndexError):
    return ["seed"]
  return profile + config_differences(info["config"], planned)


def _runs_line(kind: str, items: list[str], fix: str) -> str:
  """'<kind>: <item>; <item>. <fix>', or '' without items."""
  return f"{kind}: {'; '.join(items)}. {fix}" if items else ""


def damage_text(runs: list[RunDir]) -> str:
  """One line naming each damaged run directory's file and the fix, or ''."""
  return _runs_line("damaged", [f"{os.path.join(r.path, r.damaged_file)} cannot be read "
                                f"({r.damaged})" for r in runs if r.damaged],
                    "Its cells are not planned: copy the run directory again, or move it away "
                    "to rerun them")


def stale_text(runs: list[RunDir]) -> str:
  """One line naming each stale run directory, the flags where its config differs, and the
  fix, or ''."""
  return _runs_line("stale", [f"{r.path} ran another config than the campaign plans "
                              f"({', '.join(r.stale)} differ)" for r in runs if r.stale],
                    "Its cells are not counted and are planned again into that folder: move it "
                    "away (or restore the campaign's config)")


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
  damaged ones the cells left, then an unfinished one that overlaps no claimed cell; a stale
  run claims none."""
  claimed = {}
  for run in sorted((r for r in runs if not r.stale), key=lambda r: (not r.done, not r.damaged)):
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


def stale_runs(campaign: Campaign, root: str) -> list[RunDir]:
  """The stale run directories of the campaign's folder, then those of another campaign's
  folder (reuse) at the folder of one of its cells."""
  family, folders = _family(campaign), {(h.campaign, h.task, h.column)
                                        for h in homes(campaign).values()}
  out = [r for r in scan(campaign, root) if r.stale]
  for name, other in family.items():
    if name != campaign.name:
      out += [r for r in scan(other, root) if r.stale and (name, r.task, r.column) in folders
              and r.path not in {o.path for o in out}]
  return out


@dataclasses.dataclass
class Job:
  tasks: tuple         # one task, or several of one env whose runs share one program
  columns: tuple       # --algo presets or variants of them; several share one program (their
                       # configs differ only in config.LEARNER_VALUES)
  seed: int
  num_seeds: int       # per task and column
  workdir: str         # the run directory; a template holding {task} with several tasks,
                       # {variant} (the column) with several columns
  resume: bool         # continues unfinished run directories from their checkpoint (one without
                       # any starts over in its directory: not a resume)
  updates: int         # per learner, whole run
  updates_left: int
  estimate_s: float    # one process from here to the end (without building a dataset)
  segment_s: float     # one process up to its next checkpoint (the least a lease must hold)
  split: bool          # does not fit one budget: continued by resume across leases
  leases: int
  source: str          # where the throughput came from
  too_long: bool = False     # does not fit one budget, and its checkpoint is too big to travel
                             # (over --max_checkpoint_mib): it needs one lease that long
  checkpoint_bytes: int = 0  # the biggest of its runs' checkpoints at their end (estimated)

  @property
  def column(self) -> str:
    """The column, or a pack's columns as one name (gcql_wo+gcql_wg)."""
    return "+".join(self.columns)

  @property
  def runs(self) -> list[tuple[str, str]]:
    """(task, column) of each run, in the order of the program's learners."""
    return [(t, c) for t in self.tasks for c in self.columns]

  @property
  def workdirs(self) -> list[str]:
    """Each run's directory (`runs` order)."""
    return [self.workdir.replace("{task}", t).replace("{variant}", c) for t, c in self.runs]

  @property
  def learners(self) -> int:
    return len(self.tasks) * len(self.columns) * self.num_seeds

  def argv(self, campaign: Campaign, python: str = "python") -> list[str]:
    """The experiments.run command: --algo and the column's flags, or for several columns one
    --variant=<column>:<algo>[:<flag>=<value>...] each (its own config flags) beside the
    campaign's flags and the run flags they share."""
    if len(self.columns) == 1:
      method, flag_values = [f"--algo={campaign.algo_of(self.column)}"], campaign.overrides_of(
          self.column)
    else:
      method = [f"--variant={_variant_text(campaign, c)}" for c in self.columns]
      shared = {k: v for k, v in campaign.overrides_of(self.columns[0]).items()
                if k in RUN_FLAGS}
      flag_values = {**campaign.overrides, **shared}
    args = [python, "-m", "experiments.run", f"--config={','.join(self.tasks)}", *method,
            f"--profile={campaign.profile}", f"--num_seeds={self.num_seeds}",
            f"--seed={self.seed}", f"--workdir={self.workdir}", "--noprogress"]
    if any(t in campaign.datasets for t in self.tasks):  # '': that task's own dataset
      args += [f"--dataset_path={campaign.datasets.get(t, '')}" for t in self.tasks]
    for name, value in sorted(flag_values.items()):
      args.append(f"--{'' if value else 'no'}{name}" if isinstance(value, bool)
                  else f"--{name}={_flag_text(value)}")
    return args


def _variant_text(campaign: Campaign, column: str) -> str:
  """experiments.run's --variant of a column: <column>:<algo>[:<flag>=<value>...], its own
  config flags (a variant's overrides but the run flags)."""
  own = campaign.variants[column][1] if column in campaign.variants else {}
  return ":".join([column, campaign.algo_of(column)] + [
      f"{k}={_flag_text(v)}" for k, v in sorted(own.items()) if k not in RUN_FLAGS])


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
  """One table: a row per (task, column), a column per seed: done, evaluations k/N, pending,
  damaged, or stale (pending: a run of another config is there); a cell living in another
  folder (reuse, a column without a dataset) is marked ^; then the damaged and the stale run
  directories, if any."""
  located = locate(campaign, root)
  stale = stale_runs(campaign, root)
  held = {(r.path.split(os.sep)[-4], r.task, r.column, s) for r in stale for s in r.seeds}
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
        pending = "stale" if (at.home.campaign, at.home.task, a, s) in held else "pending"
        row.append((pending if r is None else "damaged" if r.damaged else "done" if r.done
                    else f"{r.evaluations}/{r.total_evaluations}") + mark)
      lines.append(f"{t:<28}{a:<12}" + "".join(f"{c:>9}" for c in row))
  others = [name for name in elsewhere if name != campaign.name]
  if elsewhere:
    lines.append("^ " + "; ".join(
        (["read from " + ", ".join(others) + " (reuse)"] if others else [])
        + (["the run of its env's first task (a column without a dataset)"]
           if campaign.name in elsewhere else [])))
  notes = [damage_text(damaged_runs(campaign, root)), stale_text(stale)]
  return "\n".join(lines + [n for n in notes if n])
