"""Loop benchmark: Algorithm 1's online iterations as a run drives them, host and device in turn
(`Trainer(overlap=False)`) beside the training dispatched from a worker thread (the default),
in one process on one device.

  python -m experiments.bench_loop --out=FILE.json [--env=halfcheetah] [--algo=gcql]
      [--num_seeds=2] [--iterations=6] [--modes=serial,overlap,serial] [--profile=paper]
      [--t_start=1000] [--dataset_size=20000]

Each mode builds a fresh Trainer of the `--profile` preset (T_initial cut to one call of
updates_per_call updates, `--iterations` x T_on online steps, the online buffer sampled once it
holds more than `--t_start` rows: from iteration 2 at the default, as in 85 of the paper run's 90
iterations) on a random dataset generated here, and runs it with a checkpoint of every boundary
written as the runner writes it (snapshot at the boundary, write while the device trains).
halfcheetah by default: its episodes always last 1000 steps, as a trained policy's do, so the
evaluation costs what it costs in a run (a random policy ends hopper's in tens of steps).

An iteration's seconds are from one boundary to the next (each boundary follows its iteration's
training, settled), the same span in both modes; per mode, their mean over iterations 2 on, and
the mean of each host phase (timing.jsonl's fields, adaptive_q/loop.py) over those iterations, and
learner-updates per second. The first mode compiles; the others hit the compile cache (one
program), so list the baseline twice to see the warm-up. Also: whether the modes' evaluation
returns are equal (the same programs on the same data, so they should be), and the seconds a
snapshot's online rows took to fetch from the device (the path before the host kept its own copy)
against the host copy's.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import jax
import numpy as np

from adaptive_q import data, envs
from adaptive_q.checkpoint import Checkpointer
from adaptive_q.config import make_config
from adaptive_q.loop import Trainer
from adaptive_q.runner import git_commit

PHASES = ("wait_s", "boundary_s", "collect_s", "dispatch_s", "checkpoint_s", "evaluate_s")


def run_mode(config, env, dataset, overlap: bool, ckpt_dir: str) -> dict:
  """One Trainer driven through every iteration; returns its timings and evaluation returns."""
  trainer = Trainer(config, env, dataset, lambda r: r, overlap=overlap)
  saver = Checkpointer(ckpt_dir, keep=1)
  stamps, phases, returns = [], [], []

  def boundary(trainer, host_state, elapsed):
    stamps.append(time.perf_counter())
    (arrays, meta), = trainer.snapshots(host_state)
    return lambda: saver.save(trainer.iteration, arrays, {**meta, "records": [], "wall_time": elapsed})

  def report(record):
    phases.append(dict(trainer.phase_s))
    returns.append(record["eval_return"])

  trainer.run(report, boundary)  # returns settled: nothing is left on the device's queue
  t = time.perf_counter()
  n = int(np.asarray(trainer.device_replay.num_online)[0])
  jax.device_get({k: v[:, :n] for k, v in trainer.device_replay.online.items()})
  device_fetch_s = time.perf_counter() - t
  t = time.perf_counter()
  trainer.host_online_rows()
  host_copy_s = time.perf_counter() - t
  s = config.schedule
  seconds = np.diff(stamps)  # [i - 1]: iteration i, boundary i - 1 to boundary i
  # phases[i] (record i's): the wait for iteration i's training, boundary i, then iteration
  # i + 1's collection and dispatch, the checkpoint's write and record i's evaluation
  later = phases[1:-1]
  return {
      "overlap": overlap,
      "iteration_s": [round(float(x), 4) for x in seconds],
      "mean_iteration_s": float(np.mean(seconds[1:])),
      "updates_per_s_total": float(s.t_offline * config.num_seeds / np.mean(seconds[1:])),
      "phase_means_s": {k: float(np.mean([p.get(k, 0.0) for p in later])) for k in PHASES},
      "eval_returns": returns,
      "online_rows": n,
      "snapshot_online_device_fetch_s": device_fetch_s,
      "snapshot_online_host_copy_s": host_copy_s,
  }


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--out", required=True, help="the JSON to write")
  p.add_argument("--env", default="halfcheetah", choices=sorted(envs.ENV_SPECS))
  p.add_argument("--algo", default="gcql")
  p.add_argument("--num_seeds", type=int, default=2)
  p.add_argument("--iterations", type=int, default=6, help="online iterations per mode (>= 3)")
  p.add_argument("--modes", default="serial,overlap,serial",
                 help="comma-separated serial|overlap, run in this order")
  p.add_argument("--profile", default="paper")
  p.add_argument("--t_start", type=int, default=1000,
                 help="T_s: online rows the online buffer holds before it is sampled")
  p.add_argument("--dataset_size", type=int, default=20_000)
  args = p.parse_args(argv)
  modes = args.modes.split(",")
  if not modes or any(m not in ("serial", "overlap") for m in modes):
    p.error(f"--modes={args.modes}: each must be serial or overlap, e.g. --modes=serial,overlap")
  if args.iterations < 3:
    p.error(f"--iterations={args.iterations}: the means skip the first; pass 3 or more")
  return args


def bench_config(args):
  """The `--profile` preset with T_initial one call, `--iterations` x T_on online steps and
  `--t_start`."""
  base = make_config(f"{args.env}_random", args.algo, args.profile, num_seeds=args.num_seeds)
  s = base.schedule
  return make_config(f"{args.env}_random", args.algo, args.profile, num_seeds=args.num_seeds,
                     overrides=dict(replay=dict(t_start=args.t_start),
                                    schedule=dict(t_initial=s.updates_per_call,
                                                  online_steps=args.iterations * s.t_online)))


def main(argv=None):
  args = parse_args(argv)
  try:
    config = bench_config(args)
  except ValueError as e:  # the preset's checks, e.g. a --t_start the iterations never pass
    sys.exit(f"bench_loop: {e}")
  s = config.schedule
  dataset = data.generate_random(args.env, args.dataset_size, seed=0)
  env = envs.make(args.env)
  out = {"command": "python -m experiments.bench_loop " + " ".join(sys.argv[1:] if argv is None else argv),
         "commit": git_commit(), "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
         "device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind,
         "jax": jax.__version__, "cpus": os.cpu_count(), "args": vars(args),
         "t_offline": s.t_offline, "t_online": s.t_online, "eval_episodes": s.eval_episodes,
         "modes": []}
  for mode in args.modes.split(","):
    with tempfile.TemporaryDirectory() as d:
      t = time.perf_counter()
      row = run_mode(config, env, dataset, mode == "overlap", d)
      row.update(mode=mode, total_s=time.perf_counter() - t)
    out["modes"].append(row)
    print(f"{mode:8s} {row['mean_iteration_s']:.3f} s per iteration, "
          f"{row['updates_per_s_total']:.0f} updates/s, phases "
          + " ".join(f"{k}={v:.3f}" for k, v in row["phase_means_s"].items()), flush=True)
    first = out["modes"][0]["eval_returns"]
    out["eval_returns_equal"] = all(m["eval_returns"] == first for m in out["modes"])
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
      json.dump(out, f, indent=1)
    os.replace(tmp, args.out)  # whole after each mode: a lease taken back keeps what finished
  print(f"evaluation returns equal across modes: {out['eval_returns_equal']} -> {args.out}")


if __name__ == "__main__":
  main()
