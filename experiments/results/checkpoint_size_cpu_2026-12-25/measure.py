"""A paper-protocol checkpoint's size, written for real beside the planner's estimate
(experiments/campaign/checkpoint_size.py): hopper_random, online rows at half (45K) and all
(90K) of the run's, one gcql learner and five redq learners; and how long writing it takes.

  python experiments/results/checkpoint_size_cpu_2026-12-25/measure.py > .../output.txt
"""
import os
import tempfile
import time

import numpy as np

from adaptive_q import data, envs
from adaptive_q.checkpoint import Checkpointer
from adaptive_q.config import make_config
from adaptive_q.loop import Trainer
from adaptive_q.runner import git_commit
from experiments.campaign.checkpoint_size import checkpoint_bytes

print(f"commit {git_commit()}, {time.strftime('%Y-%m-%d')}, {os.cpu_count()}-core CPU")
dataset, env = data.generate_random("hopper", 20000, seed=0), envs.make("hopper")
for algo, seeds in (("gcql", 1), ("redq", 5)):
  config = make_config("hopper_random", algo, seed=0, num_seeds=seeds)
  for rows in (45_000, 90_000):
    trainer = Trainer(config, env, dataset, lambda r: r)
    online = {k: np.zeros((seeds, rows) + v.shape[2:], v.dtype)
              for k, v in trainer.device_replay.online.items()}
    trainer.add_online_rows(online)
    trainer.pending = {"iteration": rows // 1000, "updates": 0, "env_steps": rows}
    t = time.time()
    (arrays, meta), = trainer.snapshots(trainer._settle())
    with tempfile.TemporaryDirectory() as d:
      path = Checkpointer(d).save(rows // 1000, arrays, {**meta, "records": [], "wall_time": 0.0})
      took = time.time() - t
      real = os.path.getsize(os.path.join(path, "arrays.npz"))
    end = (f"; the planner's estimate at the run's end: {checkpoint_bytes(config) / 2**20:.2f} MiB"
           if rows == config.schedule.online_steps else "")
    print(f"{algo} x{seeds}, {rows} online rows: arrays.npz {real / 2**20:.2f} MiB, snapshot and "
          f"write {took:.2f} s{end}")
