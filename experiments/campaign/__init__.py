"""Lease-sized campaigns: a grid of experiments.run jobs, each sized to finish inside one GPU lease.

One concern per module: grid (the campaign file, its cells, the shared types Campaign,
CampaignError, Job, TimeModel), plan (the jobs of the cells not finished, timed),
checkpoint_size (how big a run's checkpoint gets: whether a job may span leases), jobs (the
executors: `run` as local subprocesses, `submit` through submitit), archive (`pack` on the
device, `collect` here), cli (the flags and main of `python -m experiments.campaign`).
BUILD.md "Campaigns" describes the tool.
"""
