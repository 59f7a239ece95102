"""A campaign file: experiments/campaigns/<name>.py (or a path to such a file), read and checked.

get_config() returns {tasks, algos, seeds, profile, overrides} (optionally variants, reuse,
datasets, pack_tasks, pack_variants); overrides are experiments.run flags for every job. Its
columns are its algos (--algo presets) and its variants ({name: {algo, overrides}}: a preset with
overrides of its own over the campaign's); `reuse` names campaigns whose cells this one reads
(checked to run the same config and dataset). Every mistake is one CampaignError line naming the
file.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import re
import typing
from typing import Optional

from adaptive_q import config as config_lib

CAMPAIGN_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                            "campaigns")
# experiments.run flags a campaign may override besides the config fields
RUN_FLAGS = ("env_backend", "dataset_mode", "precision", "checkpoint_every")
_FIELDS = config_lib.CONFIG_FLAGS  # a campaign's config overrides, by experiments.run's flag names
KEYS = ("tasks", "algos", "variants", "seeds", "profile", "overrides", "reuse", "datasets",
        "pack_tasks", "pack_variants")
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
  # a job may pack columns whose runs differ only in p, the W rule and cql_alpha (config.
  # LEARNER_VALUES) into one program; pending the lease's measurement (BUILD.md "Packing runs")
  pack_variants: bool = True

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
  except SystemExit as e:  # the file's own sys.exit: not the tool's exit status
    raise CampaignError(f"{path}: importing it called sys.exit({e.code!r}); a campaign file "
                        "only defines get_config()") from None
  except Exception as e:  # the file's own code: any error it raises is the file's mistake
    raise CampaignError(f"{path}: importing it raised {type(e).__name__}: {e}") from None
  if not callable(getattr(module, "get_config", None)):
    raise CampaignError(f"{path}: defines no get_config() (it must return a dict of tasks, algos, "
                        "seeds, profile, overrides)")
  try:
    raw = module.get_config()
  except SystemExit as e:
    raise CampaignError(f"{path}: get_config() called sys.exit({e.code!r}); it must return a "
                        "dict") from None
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
    twice = sorted({x for x in raw.get(key, ()) if list(raw[key]).count(x) > 1}, key=str)
    if twice:
      raise CampaignError(f"{path}: {key} lists {', '.join(map(repr, twice))} more than once; "
                          "give each once")
  seeds = raw.get("seeds", 1)
  if isinstance(seeds, bool) or not isinstance(seeds, (int, list, tuple)):
    raise CampaignError(f"{path}: seeds={seeds!r} must be a count >= 1 or a list of distinct "
                        "integers >= 0")
  for task, file in dict(raw.get("datasets", {})).items():
    if not isinstance(file, str):
      raise CampaignError(f"{path}: datasets: {task!r}: {file!r} must be the path of a D4RL "
                          "HDF5 file or Minari folder (a string)")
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
               raw.get("pack_tasks", True), variants, pack_variants=raw.get("pack_variants", True))
  checks = [(c.tasks, f"tasks: give at least one of {', '.join(config_lib.TASKS)}"),
            (c.columns, f"algos: give at least one of {', '.join(config_lib.ALGOS)} (or a "
                        "variant)"),
            (c.seeds and all(isinstance(s, int) and s >= 0 for s in c.seeds)
             and len(set(c.seeds)) == len(c.seeds), f"seeds={seeds!r} must be a count >= 1 or "
             "distinct integers >= 0"),
            (isinstance(c.pack_tasks, bool), f"pack_tasks={c.pack_tasks!r} must be True or False"),
            (isinstance(c.pack_variants, bool),
             f"pack_variants={c.pack_variants!r} must be True or False")]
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
      error = _knob_error(c, column)
      if error:
        raise CampaignError(f"{path}: {error}")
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


def _knob_error(c: Campaign, column: str) -> Optional[str]:
  """experiments.run's refusal of another learner's knob (--td3bc_alpha with --algo=gcql) for
  the column's overrides, naming the flag; None when every knob is its learner's."""
  overrides = c.overrides_of(column)
  if c.algo_of(column) not in config_lib.ALGOS:
    return None  # make_config names it
  learner = overrides.get("learner") or config_lib.preset_learner(c.algo_of(column))
  for name in overrides:
    flag = _FIELDS.get(name)
    if flag is not None and flag.learner is not None and flag.learner != learner:
      where = "overrides" if name in c.overrides else f"variants: {column}: overrides"
      users = [a for a in config_lib.ALGOS if config_lib.preset_learner(a) == flag.learner]
      return (f"{where}: {name} is a knob of learner {flag.learner} (algo {'|'.join(users)}), "
              f"but column {column} runs learner {learner}; drop it or change the algo")
  return None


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
        differ = config_differences(config_lib.to_dict(theirs), ours) or ["datasets"]
        raise CampaignError(f"{path}: reuse: {source.name} runs {task} x {column} with another "
                            f"config ({', '.join(differ)} differ); rename the column or make "
                            "them equal")
  return source


def _flat(tree: dict, prefix: str = "") -> dict:
  out = {}
  for k, v in tree.items():
    out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) and v else {f"{prefix}{k}": v})
  return out


def _flag_name(path: str, learner) -> str:
  """A config entry's flag name: replay.online_prob -> online_prob, agent.rule.alpha of learner
  td3bc -> td3bc_alpha; seed, task, algo as they are."""
  *parents, field = path.split(".")
  if parents == ["agent", "rule"] and isinstance(learner, str):
    return config_lib.rule_flag(learner, field)
  return field if len(parents) == 1 else path


def config_differences(saved: dict, planned) -> list[str]:
  """The flag names of the entries where a run's config (`saved`: config.json's `config`, or
  config_lib.to_dict of a Config) differs from the Config `planned`, in config order; only the
  entries `saved` records are compared (an older run's config.json: config_lib.upgrade_layout
  maps it first). How `reuse` compares two campaigns' cells and grid a run with its cell."""
  ours = _flat(json.loads(json.dumps(config_lib.to_dict(planned))))
  theirs = _flat(json.loads(json.dumps(config_lib.upgrade_layout(saved))))
  learner = theirs.get("agent.learner")
  missing = object()
  return list(dict.fromkeys(_flag_name(k, learner) for k, v in theirs.items()
                            if ours.get(k, missing) != v))
