"""Updates/s of the committed table1_random GCQL runs between their records, against the bench's
rate for the same learner count (the time model's --efficiency; BUILD.md quotes the ratios).

  python experiments/results/run_efficiency_2026-12-25/efficiency.py
"""
import json
import os

import numpy as np

RUNS = os.path.join(os.path.dirname(__file__), "..", "table1_random", "hopper_random", "gcql")
# (run, learners, bench updates/s of all learners: lease_h100_2026-12-24_8838dab/bench_updates.json
# at 1, lease_h100_2026-12-25_0ffd3be/bench_small_s.json at 2, the capacities a run compiles)
CASES = (("s0", 1, 2892), ("s1-2", 2, 3743))


def first(value):
  return value[0] if isinstance(value, list) else value


for name, learners, bench in CASES:
  with open(os.path.join(RUNS, name, "metrics.jsonl")) as f:
    records = [json.loads(line) for line in f]
  wall = np.array([first(r["wall_time"]) for r in records])
  updates = np.array([first(r["updates"]) for r in records]) * learners
  for a, b in ((0, 90), (65, 90)):  # iterations a+1..b (1-based), between records a and b
    seconds, done = wall[b] - wall[a], updates[b] - updates[a]
    print(f"{name}: iterations {a + 1}-{b}: {seconds / (b - a):.2f} s per iteration, "
          f"{done / seconds:,.0f} updates/s, {done / seconds / bench:.3f} of the bench's {bench:,}")
