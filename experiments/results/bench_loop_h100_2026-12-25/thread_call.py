"""One train chunk call (10K updates, hopper gcql x2, paper profile) from the main thread and
from a worker thread, alternately: seconds until the call returns and until the state is ready.

  python experiments/results/bench_loop_h100_2026-12-25/thread_call.py
"""
import concurrent.futures
import time

import jax

from adaptive_q import data, envs
from adaptive_q.config import make_config
from adaptive_q.loop import Trainer

config = make_config("hopper_random", "gcql", num_seeds=2)
trainer = Trainer(config, envs.make("hopper"), data.generate_random("hopper", 20000, seed=0),
                  lambda r: r)
pool = concurrent.futures.ThreadPoolExecutor(1)
trainer.train(10_000)
jax.block_until_ready(trainer.state)
print(jax.devices()[0].device_kind, flush=True)
for rep in range(2):
  for where in ("main", "thread"):
    t0 = time.perf_counter()
    if where == "main":
      trainer.train(10_000)
    else:
      pool.submit(trainer.train, 10_000).result()
    t1 = time.perf_counter()
    jax.block_until_ready(trainer.state)
    t2 = time.perf_counter()
    print(f"{where:6s} call returned after {t1 - t0:.3f} s, state ready after {t2 - t0:.3f} s",
          flush=True)
