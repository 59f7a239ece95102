"""What the lease chain (experiments/lease/chain.sh) runs for a campaign, one item a line:

  python3 -m experiments.lease.chain_args tasks CAMPAIGN
      the tasks whose datasets the campaign's jobs build, each with the profile whose size they
      read: `<task> <profile>` (the datasets stage builds each in its own process)
  python3 -m experiments.lease.chain_args smoke_runs CAMPAIGN OUT_DIR ROWS
      one experiments.run command per column at toy size (TOY's schedule, the campaign's network
      and flags) on the ROWS-row dataset make_datasets --num_transitions=ROWS writes, each in
      OUT_DIR/<task>_<column>: the smoke stage's stand-in for the campaign's jobs
  python3 -m experiments.lease.chain_args faster BENCH.json BENCH_XLA.json RATIO
      one line per program of BENCH_XLA.json (algo, dtype, learners) with its updates/s beside
      BENCH.json's row of the same program (the current step's); exit status 0 when every one
      of them ran at least RATIO times as fast, 1 otherwise (the campaign then keeps the
      default XLA flags)
"""
from __future__ import annotations

import dataclasses
import json
import shlex
import sys

from adaptive_q.data import registry
from experiments.campaign import grid
from experiments.campaign.spec import load_campaign

# The schedule of tests/test_campaign.py's TINY: 50 + 2 x 50 updates, 200 env steps, one eval.
TOY = dict(t_initial=50, t_online=100, t_offline=50, online_steps=200, updates_per_call=50,
           eval_episodes=1, online_capacity=200, t_start=50)


def dataset_tasks(campaign) -> list[str]:
  """`<task> <profile>` for each task whose dataset a job of the campaign builds."""
  return [f"{t} {campaign.profile}" for t in grid.dataset_builds(campaign, campaign.tasks,
                                                                 campaign.columns[0])]


def smoke_runs(campaign, out_dir: str, rows: int) -> list[str]:
  """One toy experiments.run command per column, on the first task's ROWS-row dataset."""
  task = campaign.tasks[0]
  toy = dataclasses.replace(campaign, datasets={task: str(registry.dataset_path(task, rows))})
  commands = []
  for column in campaign.columns:
    job = grid.Job((task,), (column,), 0, 1, f"{out_dir}/{task}_{column}", False, 0, 0, 0.0, 0.0,
                   False, 1, "")
    argv = job.argv(toy, "python3") + [f"--{k}={v}" for k, v in TOY.items()]  # the last wins
    commands.append(shlex.join(argv))
  return commands


def faster(bench_path: str, flagged_path: str, ratio: float) -> tuple[bool, list[str]]:
  """Whether every program timed in `flagged_path` ran >= `ratio` x its rate in `bench_path`
  (both experiments.bench outputs; rows of the current step without an error), and a line per
  program. A program the bench lacks, or that failed in either, counts as not faster."""
  def rates(path):
    with open(path) as f:
      rows = json.load(f)["fused"]
    return {(r["algo"], r["compute_dtype"], r["num_seeds"]): r.get("updates_per_s_total")
            for r in rows if r.get("code", "current") == "current" and "error" not in r}
  old, new = rates(bench_path), rates(flagged_path)
  lines, ok = [], bool(new)
  for key, rate in sorted(new.items()):
    base = old.get(key)
    gain = rate / base if base else None
    ok = ok and gain is not None and gain >= ratio
    lines.append(f"{key[0]} {key[1]} x{key[2]}: {rate:,.0f} updates/s with the flags, "
                 + (f"{base:,.0f} without ({gain:.3f}x)" if base else "not in the bench"))
  return ok, lines


def main(argv: list[str]) -> None:
  if len(argv) == 5 and argv[1] == "faster":
    ok, lines = faster(argv[2], argv[3], float(argv[4]))
    print("\n".join(lines))
    sys.exit(0 if ok else 1)
  if len(argv) < 3 or argv[1] not in ("tasks", "smoke_runs"):
    sys.exit(__doc__)
  campaign = load_campaign(argv[2])
  lines = dataset_tasks(campaign) if argv[1] == "tasks" else smoke_runs(campaign, argv[3],
                                                                        int(argv[4]))
  print("\n".join(lines))


if __name__ == "__main__":
  main(sys.argv)
