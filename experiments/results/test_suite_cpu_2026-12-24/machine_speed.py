"""How fast this machine's cores are, so that suite times taken on different machines can be
compared: a pure-Python loop (one core) and a float32 NumPy matmul (all cores), best of 3."""
import json, os, platform, time
import numpy as np


def best(f, n=3):
  times = []
  for _ in range(n):
    t = time.perf_counter(); f(); times.append(time.perf_counter() - t)
  return round(min(times), 2)


def loop():
  s = 0
  for i in range(20_000_000):
    s += i

a = np.random.default_rng(0).random((1500, 1500), dtype=np.float32)
print(json.dumps({"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                  "python_loop_20M_s": best(loop),
                  "matmul_10x1500_f32_s": best(lambda: [a @ a for _ in range(10)])}))
