"""Which packs keep a GCQL learner's floats bitwise equal to its run alone (README / BUILD.md
"What equals what"), on the CPU: `python experiments/results/pack_floats_2026-12-24/check.py`
from the repository root.

A tiny hopper run of gcql (seeds 3, 4; one pre-training update, then 3 iterations of 20
updates with online rows) alone, then packed with
  gcql_wo  p = 0: every batch offline, W = 1: a learner always in the CQL block
  gcql_wg  W = 1 on every batch (online ones too): always in the block
  redq     W = 0 on every batch: a learner never in the block
GCQL gathers the learners with W > 0 of an update into a block whose size is the smallest
compiled capacity that holds them (agents/gcql.py, default_capacities of the pack's S = 3:
0, 2, 3; alone, S = 2: 0, 1, 2), so the block of the gcql learners' update has the run alone's
size exactly when the other learner is outside it and the pack's capacities hold that count.
and the gcql run's checkpoint 0 (after ONE update) and its final checkpoint are compared with
the run alone's, leaf by leaf: bitwise equal, or the largest difference.
"""
import functools
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.getcwd())
from adaptive_q import runner  # noqa: E402
from adaptive_q.checkpoint import Checkpointer  # noqa: E402
from adaptive_q.config import make_config  # noqa: E402
from adaptive_q.data import generate_random, write_d4rl  # noqa: E402

OVERRIDES = {"agent": dict(hidden_dims=(32, 32), cql_num_actions=4),
             "replay": dict(batch_size=32, online_capacity=150, t_start=50),
             "schedule": dict(t_initial=1, t_online=100, t_offline=20, online_steps=300,
                              updates_per_call=1, eval_episodes=1)}
LAST = 3


def config(algo, seed, num_seeds):
  return make_config("hopper_random", algo, "quick", seed=seed, num_seeds=num_seeds,
                     overrides=OVERRIDES)


def state(workdir, iteration):
  """The learner state leaves of a checkpoint (not the key, online rows or collectors)."""
  arrays = Checkpointer(os.path.join(workdir, "checkpoints")).load(iteration).arrays
  return {k: v for k, v in arrays.items() if k.startswith("state")}


def compare(got, want) -> str:
  differ = {k: float(np.max(np.abs(got[k].astype(np.float64) - want[k]))) for k in want
            if not np.array_equal(got[k], want[k])}
  if not differ:
    return f"bitwise equal ({len(want)} leaves)"
  worst = max(differ, key=differ.get)
  return f"{len(differ)} of {len(want)} leaves differ (largest {differ[worst]:.3g} in {worst})"


def main():
  runner.Checkpointer = functools.partial(Checkpointer, keep=LAST + 1)  # keep checkpoint 0 too
  root = tempfile.mkdtemp()
  data = os.path.join(root, "hopper.hdf5")
  write_d4rl(data, generate_random("hopper", 2000, seed=0), {"task": "hopper_random"})
  kw = dict(profile="quick", env_backend="gymnasium", progress=False, checkpoint_every=1)
  alone = os.path.join(root, "alone")
  runner.run(config("gcql", 3, 2), alone, dataset_path=data, **kw)
  for other in ("gcql_wo", "gcql_wg", "redq"):
    dirs = [os.path.join(root, other, "gcql"), os.path.join(root, other, other)]
    runner.run_packed([config("gcql", 3, 2), config(other, 5, 1)], dirs, [data, data], **kw)
    for it, what in ((0, "after one update"), (LAST, "final")):
      print(f"gcql packed with {other}, {what}: {compare(state(dirs[0], it), state(alone, it))}")


if __name__ == "__main__":
  main()
