r"""Runs one experiment per combination of flag values: one result directory per point, laid out
exactly as `experiments.run` lays out a run (config.json, metrics.jsonl, checkpoints/,
summary.json).

  python -m experiments.sweep --config=hopper_random --seeds=5 \
      --sweep=online_prob=0.3,0.5,0.7 [--sweep=cql_alpha=1,5 ...] [--workdir=runs/my_sweep]

Every flag of experiments.run is accepted and applies to every point; each --sweep=NAME=V1,V2,...
names one of them (a config field such as online_prob, or seed, algo, config, ...) and the values
it takes; several --sweep flags give their cartesian product. Values are split on ',' (on ';' when
the list holds one, for list-valued flags: --sweep="hidden_dims=64,64;256,256"). Point
NAME1=V1+NAME2=V2 is written to <workdir>/NAME1=V1+NAME2=V2 (default workdir
runs/sweep_<config>_<algo>_<profile>_s<seed>); <workdir>/sweep.json lists the points, their
directories and summaries.

Points run one after another, each with its seeds vmapped and sharded over the devices as in
experiments.run (--seeds is --num_seeds). Hyper-parameter values are not packed into one batch:
the config fields are Python constants of the compiled update (several change shapes or the
program's structure: hidden_dims, batch_size, num_critics, cql_num_actions, online_prob = 0,
use_dataset, the learner), so packing would need per-seed traced copies of those that don't
through the learner, losses and samplers; a point's S seeds already fill the devices. Rerunning
the same command skips finished points and resumes an unfinished one from its checkpoints.
"""
from __future__ import annotations

import itertools
import json
import os
import sys

from absl import app, flags

from experiments import run as run_cli  # defines every experiments.run flag

FLAGS = flags.FLAGS
flags.DEFINE_multi_string("sweep", [], "NAME=V1,V2,...: a flag of experiments.run and its values; "
                          "repeat for a cartesian product.")
flags.DEFINE_integer("seeds", None, "Seeds per point (same as --num_seeds).", lower_bound=1)

_NOT_SWEPT = ("sweep", "seeds", "workdir", "overwrite", "resume", "progress", "max_minutes")


def parse_sweeps(specs: list[str]) -> list[tuple[str, list[str]]]:
  """['online_prob=0.3,0.5'] -> [('online_prob', ['0.3', '0.5'])], checking each name."""
  out, seen = [], set()
  for spec in specs:
    name, sep, values = spec.partition("=")
    name = name.strip().lstrip("-")
    if not sep or not name or not values:
      raise app.UsageError(f"--sweep={spec!r} must look like NAME=V1,V2,...")
    if name not in FLAGS or name in _NOT_SWEPT:
      raise app.UsageError(f"--sweep names {name!r}, which is not a flag of experiments.run that a "
                           "sweep can vary (e.g. online_prob, cql_alpha, seed, algo, config)")
    if name in seen:
      raise app.UsageError(f"--sweep names {name!r} twice; give all its values in one --sweep")
    seen.add(name)
    parts = [v.strip() for v in values.split(";" if ";" in values else ",")]
    if any(not v for v in parts) or len(set(parts)) != len(parts):
      raise app.UsageError(f"--sweep={spec!r} has an empty or repeated value")
    out.append((name, parts))
  return out


def points(sweeps: list[tuple[str, list[str]]]) -> list[dict[str, str]]:
  names = [n for n, _ in sweeps]
  return [dict(zip(names, combo)) for combo in itertools.product(*(v for _, v in sweeps))]


def point_name(point: dict[str, str]) -> str:
  return "+".join(f"{k}={v}" for k, v in point.items()).replace("/", "_") or "default"


def set_flags(point: dict[str, str], defaults: dict[str, object]) -> None:
  """Flags back to the command line's values, then the point's on top (parsed as absl would)."""
  for name, value in defaults.items():
    FLAGS[name].value = value
  for name, value in point.items():
    FLAGS[name].present = 0  # a multi flag (--dataset_path) would append to the restored value
    FLAGS[name].parse(value)


def main(argv):
  del argv
  run_cli.quiet_backend_probe()
  from adaptive_q import sharding
  sharding.initialize_distributed()
  if FLAGS.seeds is not None:
    FLAGS.num_seeds = FLAGS.seeds
  sweeps = parse_sweeps(FLAGS.sweep)
  if not sweeps:
    raise app.UsageError("give at least one --sweep=NAME=V1,V2,... (experiments.run runs one point)")
  defaults = {name: FLAGS[name].value for name, _ in sweeps}
  from adaptive_q import runner

  # Build and check every point before running any.
  plan = []
  for point in points(sweeps):
    try:
      set_flags(point, defaults)
      config = run_cli.build_config()
      runner.check_run_args(config, FLAGS.env_backend, FLAGS.dataset_mode, FLAGS.precision,
                            FLAGS.checkpoint_every)
      sharding.make_layout(config.num_seeds, FLAGS.num_devices)
    except (ValueError, flags.Error) as e:
      run_cli.fail(f"sweep point {point_name(point)}: {e}")
    plan.append((point, config))
  set_flags({}, defaults)
  try:
    dataset_path, = run_cli.dataset_paths([plan[0][1].task])
  except ValueError as e:
    run_cli.fail(str(e))
  root = FLAGS.workdir or os.path.join(
      "runs", f"sweep_{FLAGS.config and ','.join(FLAGS.config)}_{FLAGS.algo}_{FLAGS.profile}"
      f"_s{FLAGS.seed}")
  os.makedirs(root, exist_ok=True)

  results, failed = [], 0
  for i, (point, config) in enumerate(plan):
    workdir = os.path.join(root, point_name(point))
    entry = {"point": point, "workdir": point_name(point)}
    summary_path = os.path.join(workdir, "summary.json")
    print(f"[{i + 1}/{len(plan)}] {point_name(point)} -> {workdir}", flush=True)
    if os.path.exists(summary_path) and not FLAGS.overwrite:
      with open(summary_path) as f:
        entry["summary"] = json.load(f)
      entry["status"] = "done before"
    else:
      try:
        entry["summary"] = runner.run(
            config, workdir, profile=FLAGS.profile, env_backend=FLAGS.env_backend,
            dataset_path=dataset_path, dataset_mode=FLAGS.dataset_mode,
            precision=FLAGS.precision, overwrite=FLAGS.overwrite, progress=FLAGS.progress,
            resume=FLAGS.resume, checkpoint_every=FLAGS.checkpoint_every,
            num_devices=FLAGS.num_devices, deadline=run_cli.deadline())
        entry["status"] = "finished"
      except runner.RunInterrupted as e:
        print(f"{type(e).__name__}: {e}; rerun the same sweep to continue", file=sys.stderr)
        sys.exit(e.exit_code)
      except runner.RUN_ERRORS as e:
        print(f"{type(e).__name__}: {e}", file=sys.stderr)
        entry.update(status="failed", error=f"{type(e).__name__}: {e}")
        failed += 1
    results.append(entry)
    _write_index(root, sweeps, results)

  print(f"{'point':<40} {'max normalized':>16} {'final normalized':>18}")
  for entry in results:
    s = entry.get("summary")
    cells = (f"{s['max_normalized_score']['mean']:7.1f} +- {s['max_normalized_score']['std']:5.1f}",
             f"{s['final_normalized_score']['mean']:7.1f} +- {s['final_normalized_score']['std']:5.1f}"
             ) if s else (entry["status"], "")
    print(f"{point_name(entry['point']):<40} {cells[0]:>16} {cells[1]:>18}")
  if failed:
    sys.exit(1)


def _write_index(root: str, sweeps, results) -> None:
  index = {"sweep": {name: values for name, values in sweeps},
           "points": [{k: v for k, v in e.items() if k != "summary"} |
                      ({"max_normalized_score": e["summary"]["max_normalized_score"]["mean"],
                        "final_normalized_score": e["summary"]["final_normalized_score"]["mean"]}
                       if e.get("summary") else {}) for e in results]}
  tmp = os.path.join(root, "sweep.json.tmp")
  with open(tmp, "w") as f:
    json.dump(index, f, indent=2)
    f.write("\n")
  os.replace(tmp, os.path.join(root, "sweep.json"))


if __name__ == "__main__":
  app.run(main)
