"""The campaign tool's command line: its flags and main, run by `python -m experiments.campaign`
(experiments/campaign/__main__.py holds the usage)."""
from __future__ import annotations

import math
import sys

from absl import app, flags

from experiments.campaign import archive, grid, jobs, plan, timing
from experiments.campaign.grid import (MAX_CHECKPOINT_MIB, campaign_dir, cell_states, count_text,
                                       damage_text, damaged_runs, stale_text, status_text)
from experiments.campaign.spec import CampaignError, load_campaign
from experiments.campaign.timing import DEFAULT_BENCH, TimeModel

FLAGS = flags.FLAGS


def define_flags(flag_values: flags.FlagValues = FLAGS):
  """The command line's flags on `flag_values` (defined only when run as a program:
  experiments.report has --campaign and --out too; tests/in_process.py runs main on flags of
  its own)."""
  on = dict(flag_values=flag_values)
  flags.DEFINE_string("campaign", None, "A name in experiments/campaigns/ or a path to a .py "
                      "file.", **on)
  flags.DEFINE_string("results_root", "experiments/results", "Campaign folders go here.", **on)
  flags.DEFINE_float("budget_min", 20.0, "GPU-minutes one job may take (a lease's usable "
                     "time).", **on)
  flags.DEFINE_float("minutes", None, "run: the minutes the jobs may take together; one that "
                     "would not fit what is left is passed over for a later one that does "
                     "(default --budget_min).", **on)
  flags.DEFINE_string("bench", DEFAULT_BENCH, "Throughput tables (experiments.bench outputs), "
                      "comma-separated; '' for none.", **on)
  flags.DEFINE_multi_string("updates_per_s", [], "ALGO:S=RATE: updates/s of all S seeds together "
                            "(float32), overriding the table (repeatable).", **on)
  flags.DEFINE_float("efficiency", 0.75, "Run throughput / bench throughput (the short protocol's "
                     "454 vs the bench's 593 updates/s per seed: env steps and evaluation; "
                     "experiments/results/short_protocol_h200_2026-12-13).", **on)
  flags.DEFINE_float("startup_s", 90.0, "Seconds per process before training: imports, dataset "
                     "load, compilation (a margin over the short protocol's first record).", **on)
  flags.DEFINE_float("dataset_s", 150.0, "Seconds to build a missing 1M-row dataset (an "
                     "estimate).", **on)
  flags.DEFINE_enum("executor", "local", ("local", "slurm"), "submit: submitit executor.", **on)
  flags.DEFINE_string("slurm_partition", None, "submit --executor=slurm: the partition.", **on)
  flags.DEFINE_string("out", None, "pack: the archive to write.", **on)
  flags.DEFINE_string("logs", None, "pack: a folder of job logs to include (device.sh's "
                      "/tmp/aq).", **on)
  flags.DEFINE_float("max_checkpoint_mib", MAX_CHECKPOINT_MIB, "The biggest checkpoint that "
                     "travels from one lease to the next: pack includes an unfinished run's newest "
                     "checkpoint only when it is at most this big; plan, run and submit let a job "
                     "span leases only when its runs' checkpoints, estimated at their end "
                     "(experiments/campaign/checkpoint_size.py), are no bigger. Where run "
                     "directories stay (a cluster's shared disk), pass a large value.", **on)
  flags.DEFINE_string("archive", None, "collect: an archive written by pack.", **on)
  flags.DEFINE_integer("env_workers", 0, "run, submit: each job's experiments.run "
                       "--env_workers (processes of this machine that step the evaluation envs; "
                       "not part of a run's identity); 0: none.", lower_bound=0, **on)



COMMANDS = ("plan", "run", "status", "submit", "pack", "collect")


def main(argv):
  """One command of COMMANDS with the flags; a CampaignError is one line and exit status 1."""
  if len(argv) != 2 or argv[1] not in COMMANDS:
    raise app.UsageError(f"give one command: {', '.join(COMMANDS)}")
  command = argv[1]
  try:
    grid.check_results_root(FLAGS.results_root)
    if command == "collect":
      if not FLAGS.archive:
        raise CampaignError("collect needs --archive=PATH (written by `campaign pack`)")
      sys.exit(archive.collect_main(FLAGS.archive, FLAGS.results_root))
    if not FLAGS.campaign:
      raise CampaignError("--campaign is required: a name in experiments/campaigns/ or a .py file")
    campaign = load_campaign(FLAGS.campaign)
    if command == "status":
      print(status_text(campaign, FLAGS.results_root))
      return
    if not 0 <= FLAGS.max_checkpoint_mib < math.inf:
      raise CampaignError(f"--max_checkpoint_mib={FLAGS.max_checkpoint_mib:g} must be a finite "
                          "number of MiB >= 0")
    if command == "pack":
      if not FLAGS.out:
        raise CampaignError("pack needs --out=PATH.tgz")
      archive.pack(campaign_dir(campaign, FLAGS.results_root), FLAGS.out, FLAGS.logs,
                   FLAGS.max_checkpoint_mib)
      return
    timing.check_minutes("budget_min", FLAGS.budget_min)
    timing.check_minutes("minutes", FLAGS.minutes, zero_ok=True)
    model = TimeModel.from_flags(FLAGS.bench, FLAGS.updates_per_s, FLAGS.efficiency,
                                 FLAGS.startup_s, FLAGS.dataset_s)
    planned = plan.plan(campaign, FLAGS.results_root, FLAGS.budget_min * 60, model,
                        FLAGS.max_checkpoint_mib)
    if command == "plan":
      print(plan.describe(campaign, FLAGS.results_root, planned, model, FLAGS.budget_min * 60,
                          FLAGS.max_checkpoint_mib))
      return
    if not planned:
      states = list(cell_states(campaign, FLAGS.results_root).values())
      print(f"campaign {campaign.name}: nothing left to run ({len(states)} cells: "
            f"{count_text(states)})")
      rc = 0
    elif plan.blocked(campaign, FLAGS.results_root, planned):
      raise CampaignError(f"{stale_text(plan.blocked(campaign, FLAGS.results_root, planned))}; "
                          "nothing was run")
    elif command == "run":
      minutes = FLAGS.budget_min if FLAGS.minutes is None else FLAGS.minutes
      rc = jobs.execute(campaign, FLAGS.results_root, planned, model, minutes, FLAGS.env_workers)
    else:
      rc = jobs.submit(campaign, FLAGS.results_root, planned, FLAGS.executor, FLAGS.budget_min,
                       FLAGS.slurm_partition, FLAGS.env_workers)
    damage = damage_text(damaged_runs(campaign, FLAGS.results_root))
    if rc == 0 and damage:  # the rest is done: those cells need a hand
      raise CampaignError(damage)
    sys.exit(rc)
  except CampaignError as e:
    print(f"CampaignError: {e}", file=sys.stderr)
    sys.exit(1)

