r"""Runs one method on one task for --num_seeds seeds: `python -m experiments.run --config=hopper_random`.

Several tasks of one env (`--config=hopper_random,hopper_medium`) pack their runs into one
compiled program: each task's --num_seeds seeds train on its own dataset and write its own run
directory (`--workdir` with `{task}`, e.g. --workdir=runs/{task}_gcql_s0), exactly the directory
the task's run writes alone (BUILD.md "Packing runs"). So do methods of one update rule that differ
only in p, the W rule and cql_alpha, each a --variant=NAME:ALGO[:FLAG=VALUE...] instead of --algo
(`--variant=gcql:gcql --variant=gcql_wo:gcql_wo --variant=p0.3:gcql:online_prob=0.3
--workdir=runs/{task}_{variant}_s0`).

Every field of the agent, replay and schedule configs is also a flag (e.g. --online_prob=0.3,
--t_initial=200000, --cql_alpha=5), and so is every knob of each learner's own section, named
<learner>_<field> (--td3bc_alpha=3 sets agent.rule.alpha of learner td3bc; it needs an --algo
that runs that learner); absl sweeps work; unset flags keep the preset of --algo and --profile.
Below, each with its meaning, allowed values and preset ([paper profile, quick profile]), by
config section; --helpfull gives every flag with the --algo presets that set it
(adaptive_q/config.py says where each default comes from).

Start with --config, --algo, --profile, --num_seeds and --workdir; of the knobs, the schedule's
(T_initial, T_on, T_off, online_steps) set a run's length, and on a GPU --compute_dtype and
--cql_kernel its speed.
"""
from __future__ import annotations

import logging
import math
import os
import re
import sys
import time
import typing

from absl import app, flags

from adaptive_q import config as config_lib
from experiments import flag_help

_START = time.time()  # --max_minutes counts from here
FLAGS = flags.FLAGS
flags.DEFINE_list("config", None, "Task: <env>_<dataset>; several tasks of one env, "
                  "comma-separated, pack their runs into one program (one run directory each).")
flags.DEFINE_enum("algo", "gcql", tuple(config_lib.ALGOS), "Method (a preset of the same learner).")
flags.DEFINE_multi_string("variant", None, "NAME:ALGO[:FLAG=VALUE...]: a run per --config task of "
                          "method ALGO with these config flags over the others, named NAME in "
                          "--workdir's {variant}; several pack into one program (config."
                          "check_packable: they may differ in p, the W rule and cql_alpha). "
                          "Instead of --algo.")
flags.DEFINE_enum("profile", "paper", tuple(config_lib.PROFILES), "paper: section 5.1; quick: CPU smoke.")
flags.DEFINE_integer("seed", 0, "Base seed; seed s of --num_seeds derives from it.")
flags.DEFINE_integer("num_seeds", 1, "Seeds run together (vmapped), sharded over --num_devices; "
                     "a multiple of the device count.")
flags.DEFINE_integer("num_devices", None, "Devices to shard the seeds over (default: every visible "
                     "device, of every process under jax.distributed).", lower_bound=1)
flags.DEFINE_string("workdir", None, "Output directory (default "
                    "runs/{task}_<algo>_<profile>_s<seed>); '{task}' is replaced by the task "
                    "(needed when --config names several).")
flags.DEFINE_bool("overwrite", False, "Replace a finished or unfinished run in --workdir.")
flags.DEFINE_bool("resume", True, "Continue the unfinished run in --workdir from its newest good "
                  "checkpoint (refused when the configuration or dataset differ).")
flags.DEFINE_integer("checkpoint_every", 1, "Checkpoint every this many iterations (and at the "
                     "end, and on SIGTERM / SIGINT).", lower_bound=1)
flags.DEFINE_enum("env_backend", "auto", ("auto", "gymnasium", "mjx"),
                  "auto: the measured-faster backend (gymnasium for now, see BUILD.md).")
flags.DEFINE_integer("env_workers", 0, "Processes that step the gymnasium evaluation envs (while "
                     "the device trains; collection stays in the main process); 0: the main "
                     "process. Same results at any count.", lower_bound=0)
flags.DEFINE_multi_string("dataset_path", None, "A D4RL HDF5 file or Minari dataset dir instead of "
                          "ours; with several --config tasks once per task, in their order ('' "
                          "keeps that task's own).")
flags.DEFINE_enum("dataset_mode", "d4rl", ("d4rl", "exact"),
                  "d4rl: qlearning_dataset semantics; exact: stored next_observations.")
flags.DEFINE_enum("precision", "default", ("default", "tensorfloat32", "highest"),
                  "jax_default_matmul_precision for float32 matmuls.")
flags.DEFINE_bool("progress", True, "Progress bar on stderr: updates done, env steps, phase.")
flags.DEFINE_float("max_minutes", None, "Wall-clock limit of this process: stop at the last "
                   "iteration boundary before it with a checkpoint, exit status 75 (RunPaused); "
                   "rerun the same command to resume.", lower_bound=0)

def _define_config_flags():
  """One flag per config_lib.CONFIG_FLAGS entry (every section field, every learner's own knob),
  default None = keep the preset; --helpfull lists them by section (their absl module name)."""
  for name, flag in config_lib.CONFIG_FLAGS.items():
    kind = typing.get_type_hints(flag.section)[flag.field.name]
    helptext, group = flag_help.flag_help(flag), flag_help.group(flag)
    if kind is bool:
      flags.DEFINE_bool(name, None, helptext, module_name=group)
    elif kind is int:
      flags.DEFINE_integer(name, None, helptext, module_name=group)
    elif kind in (float, typing.Optional[float]):
      flags.DEFINE_float(name, None, helptext, module_name=group)
    elif kind is str:
      flags.DEFINE_string(name, None, helptext, module_name=group)
    else:  # Sequence[int]
      flags.DEFINE_list(name, None, helptext, module_name=group)


_define_config_flags()
__doc__ += "\n" + flag_help.knob_table() + "\n"  # --help prints the docstring, then the flags above


def _typed(name: str, value):
  """A config flag's parsed value as make_config takes it (a list flag's: a tuple of ints)."""
  if not isinstance(value, list):
    return value
  try:
    return tuple(int(v) for v in value)
  except ValueError:
    raise ValueError(f"--{name}={','.join(value)}: expected comma-separated integers, e.g. "
                     f"--{name}=256,256") from None


def given_flags() -> dict:
  """{flag: value} of the config flags given on the command line."""
  return {name: _typed(name, FLAGS[name].value) for name in config_lib.CONFIG_FLAGS
          if FLAGS[name].value is not None}


def overrides_for(algo: str, values: dict) -> dict:
  """make_config's overrides from config flag values; ValueError for a learner's own knob when
  `algo` (or the values' learner) runs another learner."""
  learner = values.get("learner") or config_lib.preset_learner(algo)
  for name in values:
    flag = config_lib.CONFIG_FLAGS[name]
    if flag.learner is not None and flag.learner != learner:
      users = [a for a in config_lib.ALGOS if config_lib.preset_learner(a) == flag.learner]
      raise ValueError(f"--{name} is a knob of learner {flag.learner} (--algo={'|'.join(users)}), "
                       f"but --algo={algo} runs learner {learner}; drop it or change --algo")
  return config_lib.flag_overrides(values)


VARIANT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")  # a folder name


def parse_variant(text: str) -> tuple[str, str, dict]:
  """(name, algo, {flag: value}) of a --variant=NAME:ALGO[:FLAG=VALUE...]; each value parsed
  by that config flag's own parser. ValueError naming the mistake."""
  name, _, rest = text.partition(":")
  algo, *assignments = rest.split(":")
  if not VARIANT_NAME.fullmatch(name) or not algo:
    raise ValueError(f"--variant={text} must look like NAME:ALGO[:FLAG=VALUE...], NAME a folder "
                     "name, e.g. --variant=p0.3:gcql:online_prob=0.3")
  if algo not in config_lib.ALGOS:
    raise ValueError(f"--variant={text}: unknown algo {algo!r}; choose one of: "
                     f"{', '.join(config_lib.ALGOS)}")
  values = {}
  for assignment in assignments:
    flag, equals, value = assignment.partition("=")
    if flag not in config_lib.CONFIG_FLAGS or not equals:
      raise ValueError(f"--variant={text}: {assignment!r} is not FLAG=VALUE of a config flag "
                       "(e.g. online_prob=0.3)")
    if flag in values:
      raise ValueError(f"--variant={text} sets {flag} more than once; give it once")
    try:
      values[flag] = _typed(flag, FLAGS[flag].parser.parse(value))
    except ValueError as e:
      raise ValueError(f"--variant={text}: {flag}={value}: {e}") from None
  return name, algo, values


def variants() -> list[tuple[str, str, dict]]:
  """(name, algo, {flag: value}) per --variant, or the one run of --algo named by it."""
  if not FLAGS.variant:
    return [(FLAGS.algo, FLAGS.algo, {})]
  if FLAGS["algo"].present:
    raise ValueError("--variant names each run's method; drop --algo")
  out = [parse_variant(v) for v in FLAGS.variant]
  names = [name for name, _, _ in out]
  repeated = sorted({n for n in names if names.count(n) > 1})
  if repeated:
    raise ValueError(f"--variant names {', '.join(repeated)} more than once; give each its own "
                     "name")
  return out


def fail(message: str) -> typing.NoReturn:
  """Exits with status 1 after one line on stderr (no usage text)."""
  print(message, file=sys.stderr)
  sys.exit(1)


def build_runs() -> list[tuple[str, config_lib.Config]]:
  """(variant name, config) per run: each --config task x each --variant (or --algo); their
  runs are packed into one program when several."""
  if not FLAGS.config:
    raise ValueError(f"--config is required; one of: {', '.join(config_lib.TASKS)}")
  repeated = sorted({t for t in FLAGS.config if FLAGS.config.count(t) > 1})
  if repeated:
    raise ValueError(f"--config names {', '.join(repeated)} more than once; name each task once "
                     "(--num_seeds gives each task its seeds)")
  given = given_flags()
  specs = variants()
  columns = [(name, algo, overrides_for(algo, {**given, **own})) for name, algo, own in specs]
  runs = [(name, config_lib.make_config(task, algo, FLAGS.profile, FLAGS.seed, FLAGS.num_seeds,
                                        overrides))
          for task in FLAGS.config for name, algo, overrides in columns]
  config_lib.check_packable([c for _, c in runs], [name for name, _ in runs])
  if FLAGS.variant:
    for note in preset_notes(specs, given, FLAGS.config[0]):
      print(note, file=sys.stderr)
  return runs


def preset_notes(specs: list[tuple[str, str, dict]], given: dict, task: str) -> list[str]:
  """A one-line note per (variant, global config flag) where the flag replaces a value that the
  variant's method preset sets (--online_prob=0.3 makes a gcql_wo variant sample online rows)."""
  notes = []
  for name, algo, own in specs:
    preset = config_lib.preset_values(task, algo, FLAGS.profile)
    for flag, value in given.items():
      if flag in preset and flag not in own and preset[flag] != value:
        notes.append(f"note: --{flag}={flag_text(value)} replaces the preset "
                     f"{flag}={flag_text(preset[flag])} of variant {name} ({algo}); to set it "
                     "for some variants only, give it in their --variant specs")
  return notes


def flag_text(value) -> str:
  """A config value as a flag writes it: (64, 64) as 64,64."""
  return ",".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)


def build_configs() -> list[config_lib.Config]:
  """One config per run (`build_runs`)."""
  return [c for _, c in build_runs()]


def build_config() -> config_lib.Config:
  """The config of the one --config task (commands that run a single task: experiments.sweep)."""
  configs = build_configs()
  if len(configs) > 1:
    raise ValueError(f"--config names {len(configs)} tasks; this command runs one")
  return configs[0]


def dataset_paths(tasks: list[str]) -> list[typing.Optional[str]]:
  """Each task's --dataset_path (None: the task's own dataset)."""
  given = FLAGS.dataset_path or []
  if not given:
    return [None] * len(tasks)
  if len(given) != len(tasks):
    times = "once" if len(given) == 1 else f"{len(given)} times"
    raise ValueError(f"--dataset_path is given {times} for {len(tasks)} tasks "
                     f"(--config={','.join(tasks)}); give it once per task, in their order ('' "
                     "for a task's own dataset)")
  return [path or None for path in given]


def workdirs(runs: list[tuple[str, config_lib.Config]]) -> list[str]:
  """Each run's directory: --workdir (default runs/{task}_<algo>_<profile>_s<seed>, with
  --variant runs/{task}_{variant}_<profile>_s<seed>) with '{task}' and '{variant}' replaced."""
  c = runs[0][1]
  method = "{variant}" if FLAGS.variant else c.algo
  template = FLAGS.workdir or os.path.join("runs", f"{{task}}_{method}_{FLAGS.profile}_s{c.seed}")
  for key, flag, count in (("task", "--config", len(FLAGS.config)),
                           ("variant", "--variant", len(runs) // len(FLAGS.config))):
    if count > 1 and f"{{{key}}}" not in template:
      raise ValueError(f"--workdir={template} must contain {{{key}}} when {flag} names several "
                       f"(each run writes its own directory), e.g. --workdir=runs/{{{key}}}_s0")
  return [template.replace("{task}", c.task).replace("{variant}", name) for name, c in runs]


def deadline() -> typing.Optional[float]:
  """--max_minutes as a time.time() deadline counted from this module's import (None: none);
  ValueError for a value that is not a finite number."""
  if FLAGS.max_minutes is None:
    return None
  if not math.isfinite(FLAGS.max_minutes):
    raise ValueError(f"--max_minutes={FLAGS.max_minutes} must be a finite number of minutes; "
                     "leave it out for no limit")
  return _START + 60 * FLAGS.max_minutes


def pallas_note(configs: list[config_lib.Config], backend: str) -> typing.Optional[str]:
  """The line saying --cql_kernel=pallas runs in the Pallas interpreter on `backend` 'cpu'."""
  if backend != "cpu" or all(c.agent.cql_kernel != "pallas" for c in configs):
    return None
  return ("note: --cql_kernel=pallas on a CPU runs the Pallas interpreter (slow: the fused "
          "kernels are a GPU's); --cql_kernel=xla is the fast path here")


def quiet_backend_probe() -> None:
  """Drops JAX's INFO lines about platforms it probes and cannot use (e.g. "Unable to initialize
  backend 'tpu'"), which absl prints on every run; --verbosity keeps them."""
  if not FLAGS["verbosity"].present:
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)


def main(argv):
  del argv
  quiet_backend_probe()
  from adaptive_q import sharding
  sharding.initialize_distributed()  # before anything touches a JAX backend
  try:
    runs = build_runs()
    configs = [c for _, c in runs]
    paths = [p for p in dataset_paths(FLAGS.config) for _ in range(len(runs) // len(FLAGS.config))]
    dirs = workdirs(runs)
    stop_at = deadline()
  except ValueError as e:
    fail(str(e))
  import jax
  from adaptive_q import runner  # heavy imports after flag validation
  try:
    for config in configs:
      runner.check_run_args(config, FLAGS.env_backend, FLAGS.dataset_mode, FLAGS.precision,
                            FLAGS.checkpoint_every, FLAGS.env_workers)
    sharding.make_layout(sum(c.num_seeds for c in configs), FLAGS.num_devices)
  except ValueError as e:
    fail(str(e))
  note = pallas_note(configs, jax.default_backend())
  if note:
    print(note, file=sys.stderr)
  try:
    summaries = runner.run_packed(
        configs, dirs, paths, profile=FLAGS.profile, env_backend=FLAGS.env_backend,
        dataset_mode=FLAGS.dataset_mode, precision=FLAGS.precision, overwrite=FLAGS.overwrite,
        progress=FLAGS.progress, resume=FLAGS.resume, checkpoint_every=FLAGS.checkpoint_every,
        num_devices=FLAGS.num_devices, deadline=stop_at, env_workers=FLAGS.env_workers,
        names=[name for name, _ in runs])
  except runner.RUN_ERRORS as e:
    print(f"{type(e).__name__}: {e}", file=sys.stderr)
    sys.exit(getattr(e, "exit_code", 1))
  except ValueError as e:  # runs that cannot be packed (one process, distinct workdirs)
    fail(str(e))
  for (name, config), summary, workdir in zip(runs, summaries, dirs):
    best, final = summary["max_normalized_score"], summary["final_normalized_score"]
    print(f"{config.task} {name} x{len(best['per_seed'])}: max normalized "
          f"{best['mean']:.1f} +- {best['std']:.1f}, final {final['mean']:.1f} +- "
          f"{final['std']:.1f} ({summary['wall_time']:.0f} s) -> {workdir}")


if __name__ == "__main__":
  app.run(main)
