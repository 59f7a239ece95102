"""What the lease chain (experiments/lease/chain.sh) runs for a campaign, one item a line:

  python3 -m experiments.lease.chain_args tasks CAMPAIGN
      the tasks whose datasets the campaign's jobs build, each with the profile whose size they
      read: `<task> <profile>` (the datasets stage builds each in its own process)
  python3 -m experiments.lease.chain_args smoke_runs CAMPAIGN OUT_DIR ROWS
      one experiments.run command per column at toy size (TOY's schedule, the campaign's network
      and flags) on the ROWS-row dataset make_datasets --num_transitions=ROWS writes, each in
      OUT_DIR/<task>_<column>: the smoke stage's stand-in for the campaign's jobs
"""
from __future__ import annotations

import dataclasses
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


def main(argv: list[str]) -> None:
  if len(argv) < 3 or argv[1] not in ("tasks", "smoke_runs"):
    sys.exit(__doc__)
  campaign = load_campaign(argv[2])
  lines = dataset_tasks(campaign) if argv[1] == "tasks" else smoke_runs(campaign, argv[3],
                                                                        int(argv[4]))
  print("\n".join(lines))


if __name__ == "__main__":
  main(sys.argv)
