"""What experiments.run's --help and --helpfull say about the config flags.

Each flag's text comes from its field's `knob` (adaptive_q.knobs: what it means, which values it
allows) and from the presets (its value in each profile, the --algo presets that set it). The
flags are grouped by config section: --help lists each in one line under its section's heading
(`knob_table`); --helpfull gives each its presets, under the same headings (`group`).
"""
from __future__ import annotations

import textwrap
import typing

from adaptive_q import config as config_lib
from adaptive_q.knobs import field_help

SECTION_TITLES = {"schedule": "schedule (Algorithm 1)", "replay": "replay (OORB and batches)",
                  "agent": "agent (networks, losses, optimisers)"}


def _show(value) -> str:
  return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def _preset(layer: dict, path: tuple, default):
  """The value at `path` (e.g. ("agent", "rule", "alpha")) of a preset layer, or `default`."""
  for key in path:
    if not isinstance(layer, dict) or key not in layer:
      return default
    layer = layer[key]
  return layer


def _users(learner: str) -> str:
  return "|".join(a for a in config_lib.ALGOS if config_lib.preset_learner(a) == learner)


def by_profile(path: tuple, default) -> dict[str, typing.Any]:
  """The value at `path` in each profile."""
  return {p: _preset(o, path, default) for p, o in config_lib.PROFILES.items()}


def preset_help(path: tuple, default, learner: typing.Optional[str] = None) -> str:
  """'agent.hidden_dims (paper profile: 256,256; quick: 64,64; set by --algo=...)'; a learner's
  own knob: 'agent.rule.alpha of learner td3bc (--algo=td3bc|td3bc_gc; paper profile: 2.5)'."""
  values = by_profile(path, default)
  text = ".".join(path)
  text += f" of learner {learner} (--algo={_users(learner)}; " if learner is not None else " ("
  text += f"paper profile: {_show(values['paper'])}"
  text += "".join(f"; {p}: {_show(v)}" for p, v in values.items() if v != values["paper"])
  missing = object()
  algos = [a for a, o in config_lib.ALGOS.items() if _preset(o, path, missing) is not missing]
  return text + (f"; set by --algo={'|'.join(algos)}" if algos else "") + ")"


def group(flag: config_lib.ConfigFlag) -> str:
  """The heading a config flag is listed under (its absl module name in --helpfull)."""
  if flag.learner is not None:
    return f"config: learner {flag.learner}'s own knobs (--algo={_users(flag.learner)})"
  return f"config: {SECTION_TITLES[flag.path[0]]}"


def flag_help(flag: config_lib.ConfigFlag) -> str:
  """--helpfull's text: 'meaning (allowed values). path (presets)'."""
  meaning = field_help(flag.field)
  presets = preset_help(flag.path, flag.field.default, flag.learner)
  return f"{meaning}. {presets}" if meaning else presets


def knob_table(width: int = 100) -> str:
  """--help's list: each config flag in one entry, 'meaning (allowed) [paper value; quick ...]',
  under its group's heading, the sections in SECTION_TITLES order, then the learners'."""
  groups: dict[str, list[str]] = {}
  order = {name: k for k, name in enumerate(SECTION_TITLES)}
  flags = sorted(config_lib.CONFIG_FLAGS.items(),
                 key=lambda item: (item[1].learner or "", order.get(item[1].path[0], 0)))
  missing = object()
  for name, flag in flags:
    values = by_profile(flag.path, flag.field.default)
    by_algo = any(_preset(o, flag.path, missing) is not missing for o in config_lib.ALGOS.values())
    shown = f"[paper: {_show(values['paper'])}" + "".join(
        f", {p}: {_show(v)}" for p, v in values.items() if v != values["paper"]) + (
        "; varies by --algo]" if by_algo else "]")
    entry = textwrap.fill(f"--{name}: {field_help(flag.field)} {shown}", width,
                          initial_indent="  ", subsequent_indent="      ")
    groups.setdefault(group(flag), []).append(entry)
  return "\n\n".join(f"{heading}:\n" + "\n".join(entries) for heading, entries in groups.items())
