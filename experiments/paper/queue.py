"""The paper as one queue: each campaign's pending jobs in the order leases run them, timed by the
campaign planner's model (the committed bench table), and the next job a lease takes.
"""
from __future__ import annotations

import dataclasses

from experiments.campaign import grid
from experiments.campaign import spec as campaign_spec
from experiments.campaign import timing
from experiments.campaign import plan as plan_lib


@dataclasses.dataclass
class Entry:
  """One campaign of the queue and what is left of it."""
  campaign: campaign_spec.Campaign
  jobs: list          # plan_lib.plan's jobs: its own cells not finished, in run order
  states: dict        # {(task, column, seed): done | partial | pending} of its own cells
  reused: int         # cells read from another campaign (planned there)

  @property
  def hours(self) -> float:
    """GPU-hours of its pending jobs (the planner's estimates, one process each)."""
    return sum(j.estimate_s for j in self.jobs) / 3600

  def count(self, state: str) -> int:
    return list(self.states.values()).count(state)


def entry(campaign: campaign_spec.Campaign, root: str, budget_s: float, model: timing.TimeModel) -> Entry:
  """The campaign's queue entry: its plan under `root` (reused cells are not in it)."""
  states, own = grid.cell_states(campaign, root), grid.own_cells(campaign)
  return Entry(campaign, plan_lib.plan(campaign, root, budget_s, model),
               {k: v for k, v in states.items() if k in own}, len(states) - len(own))


def build(specs, root: str, budget_s: float, model: timing.TimeModel) -> list[Entry]:
  """The queue's entries for the campaigns `specs`, in that order."""
  return [entry(campaign_spec.load_campaign(s), root, budget_s, model) for s in specs]


def next_job(entries):
  """(entry, job) of the first pending job in queue order, or None when all is done; `entries`
  may be a generator (planned only up to the first campaign with a job)."""
  return next(((e, e.jobs[0]) for e in entries if e.jobs), None)


def lazy(specs, root: str, budget_s: float, model: timing.TimeModel):
  """build's entries one at a time."""
  return (entry(campaign_spec.load_campaign(s), root, budget_s, model) for s in specs)


def run_command(e: Entry, budget_min: float) -> str:
  """The command a lease runs to take the campaign's next jobs (it stops before one that does
  not fit the minutes left)."""
  return (f"python -m experiments.campaign run --campaign={e.campaign.name} "
          f"--budget_min={budget_min:g}")
