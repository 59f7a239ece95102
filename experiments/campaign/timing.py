"""The time model: how long a planned job takes, from a bench table (experiments.bench output)."""
from __future__ import annotations

import json
import math

from adaptive_q.agents.gcql import NEVER_PENALISED, default_capacities
from experiments.campaign.spec import CampaignError

# TimeModel's tables (--bench: one or more, comma-separated): GCQL at 8838dab (1 and 20 learners)
# and 0ffd3be (2, 3, 5), the other methods at 9a9caee (5 learners), e180a7e (1 and 2) and 0ffd3be
# (cql at 3), each on an H100
DEFAULT_BENCH = ("experiments/results/lease_h100_2026-12-24_8838dab/bench_updates.json,"
                 "experiments/results/lease_h100_2026-12-24_9a9caee/bench_others.json,"
                 "experiments/results/lease_h100_2026-12-25_e180a7e/bench_small_s.json,"
                 "experiments/results/lease_h100_2026-12-25_0ffd3be/bench_small_s.json")
FALLBACK_UPDATES_PER_S = 500.0  # all seeds together, when the table knows nothing at all


def _read_bench(path: str) -> list[tuple[tuple[str, str], int, float, bool]]:
  """[((algo, dtype), S, updates/s of all S seeds, compiled)] of a bench table (a committed
  one, whose "runs" are experiments.bench outputs, or one experiments.bench output: the lease
  chain's), the current step's rows (a reference commit's, code=base, and failed cases, with an
  error, are left out); compiled: the row has the CQL block sizes a run compiles
  (gcql.default_capacities, or NEVER_PENALISED for a method that never pays the penalty;
  a bench also times coarser ones beside them). CampaignError naming
  the file when it cannot be read or is not such a table."""
  rows = []
  try:
    with open(path) as f:
      bench = json.load(f)
    for run in bench["runs"] if "runs" in bench else [bench]:  # committed tables, or one bench
      for r in run["fused"]:
        if r.get("code", "current") != "current" or "error" in r:
          continue
        key, seeds = (str(r["algo"]), str(r["compute_dtype"])), int(r["num_seeds"])
        rate = float(r["updates_per_s_total"])
        if not (seeds >= 1 and rate > 0):
          raise ValueError(f"num_seeds={seeds}, updates_per_s_total={rate} must be >= 1 and > 0")
        rows.append((key, seeds, rate,
                     r.get("capacities") in (None, [], list(NEVER_PENALISED),
                                             list(default_capacities(seeds)))))
  except (OSError, ValueError, KeyError, TypeError) as e:  # ValueError: also not JSON or UTF-8
    raise CampaignError(f"cannot read the throughput table --bench={path} ({type(e).__name__}: "
                        f"{e}); pass an experiments.bench output, or --bench='' for the "
                        "fallback") from None
  return rows


def _add_rate(points: dict, key: tuple, seeds: int, rate: float, compiled: bool) -> None:
  """Adds one row's rate to points {key: {S: (updates/s, compiled)}}: of several rows of one S,
  those a run compiles (`compiled`) where there are any, and of those the slowest (kernels)."""
  old_rate, old_compiled = points.setdefault(key, {}).get(seeds, (math.inf, False))
  if compiled == old_compiled:
    points[key][seeds] = (min(rate, old_rate), compiled)
  elif compiled:
    points[key][seeds] = (rate, True)


def check_minutes(name: str, value, zero_ok: bool = False) -> None:
  """CampaignError unless the flag --`name` is a finite number of minutes > 0 (or 0 with
  `zero_ok`: --minutes=0 runs nothing); None: unset."""
  if value is not None and not (math.isfinite(value) and (value > 0 or zero_ok and value == 0)):
    raise CampaignError(f"--{name}={value:g} must be a finite number of minutes > 0"
                        + (" (or 0)" if zero_ok else ""))


class TimeModel:
  """How long a job takes: startup plus updates at the measured speed of an S-seed program
  ((algo, dtype, S) points of a bench table), plus building a missing dataset."""

  def __init__(self, points: dict, efficiency: float, startup_s: float, dataset_s: float):
    self.points = points  # {(algo, dtype): {S: updates/s of all S seeds}}
    self.efficiency, self.startup_s, self.dataset_s = efficiency, startup_s, dataset_s

  @classmethod
  def from_flags(cls, path: str, overrides: list[str], efficiency: float, startup_s: float,
                 dataset_s: float):
    merged = {}  # {key: {S: (updates/s, compiled)}}
    for table in filter(None, path.split(",")):
      for row in _read_bench(table):
        _add_rate(merged, *row)
    points = {key: {s: rate for s, (rate, _) in rates.items()} for key, rates in merged.items()}
    for spec in overrides:
      try:
        head, rate = spec.split("=")
        algo, s = head.split(":")
        s, rate = int(s), float(rate)
      except ValueError:
        raise CampaignError(f"--updates_per_s={spec!r} must look like ALGO:S=RATE, "
                            "e.g. gcql:5=2967") from None
      if s < 1 or not 0 < rate < math.inf:
        raise CampaignError(f"--updates_per_s={spec}: S={s} must be >= 1 seeds and RATE={rate:g} "
                            "a finite number of updates/s > 0, e.g. gcql:5=2967")
      points.setdefault((algo, "float32"), {})[s] = rate
    finite = all(map(math.isfinite, (startup_s, dataset_s)))
    if not 0 < efficiency <= 1 or not finite or min(startup_s, dataset_s) < 0:
      raise CampaignError(f"--efficiency={efficiency} must be in (0, 1], --startup_s={startup_s} "
                          f"and --dataset_s={dataset_s} finite and >= 0")
    return cls(points, efficiency, startup_s, dataset_s)

  def step_s(self, algo: str, dtype: str, seeds: int) -> tuple[float, str]:
    """(seconds per update of all `seeds` seeds, where the number came from)."""
    for key, source in (((algo, dtype), "table"), ((algo, "float32"), "table (float32)")):
      if key in self.points:
        return _interpolate(self.points[key], seeds), source
    if self.points:  # an unmeasured method: twice the slowest measured one
      return 2 * max(_interpolate(p, seeds) for p in self.points.values()), "fallback"
    return seeds / FALLBACK_UPDATES_PER_S, "fallback"

  def measured(self) -> list[str]:
    """The methods the table (or --updates_per_s) has numbers for."""
    return sorted({algo for algo, _ in self.points})

  def seconds(self, algo: str, dtype: str, seeds: int, updates: int) -> float:
    return self.startup_s + updates * self.step_s(algo, dtype, seeds)[0] / self.efficiency


def _interpolate(rates: dict, s: int) -> float:
  """Seconds per step at `s` seeds: linear in s between measured points and beyond the last two
  (beyond a single point: linear from 0); below the first point, the first point's."""
  xs = sorted(rates)
  ts = [x / rates[x] for x in xs]
  if s <= xs[0]:
    return ts[0]
  if len(xs) == 1:
    return ts[0] * s / xs[0]
  i = next((k for k in range(1, len(xs)) if s <= xs[k]), len(xs) - 1)
  return ts[i - 1] + (ts[i] - ts[i - 1]) * (s - xs[i - 1]) / (xs[i] - xs[i - 1])
