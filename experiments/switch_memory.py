r"""What the CQL block's `lax.switch` costs in memory, without a GPU: `python -m experiments.switch_memory`.

Compiles the loop's chunk (GCQL, hopper_random, paper profile) for this machine's backend and
prints, per case, XLA's `memory_analysis().temp_size_in_bytes` and the largest array among the
outputs of any `conditional` of the optimized HLO. Differentiating through the switch made every
branch return the other branches' residuals, zero-filled ([c, 5, 256, 30, 256] activations of the
CQL rows per block size c: shared/notes/gpu_profile_2026-12-24.md, section 1.4); with the gradient
taken inside each branch the conditionals return the soft maximum [S, 5] and the critic gradient.

A case is `learners[:variant]`: `default` capacities, `always` ((S,), no switch); a `base:`
prefix compiles the reference commit's step from build/baseline (experiments/baseline.sh) in the
same process.
"""
from __future__ import annotations

import json
import os
import re
import sys
import time

import jax
import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_list("cases", ["20:default", "20:always", "base:20:default", "base:20:always"],
                  "[base:]learners:variant to compile.")
flags.DEFINE_integer("updates", 10, "Updates per chunk (the loop body is what is measured).")
flags.DEFINE_string("out", None, "Also write the rows as JSON here.")

OBS, ACT = 11, 3


def package(base: bool):
  """(make_config, GCQLLearner, DeviceReplay, make_train_chunk) of today's code or of the
  reference commit under build/baseline."""
  if base:
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "build", "baseline"))
    from adaptive_q_base import agents, config, loop, replay  # pylint: disable=import-error
  else:
    from adaptive_q import agents, config, loop, replay
  return config.make_config, agents.GCQLLearner, replay.DeviceReplay, loop.make_train_chunk


def largest_conditional_output(hlo: str) -> tuple[str, int]:
  """(shape, bytes) of the largest array among the outputs of the HLO's conditionals."""
  sizes = {"f32": 4, "bf16": 2, "s32": 4, "u32": 4, "pred": 1, "f16": 2}
  best = ("none", 0)
  for line in hlo.splitlines():
    m = re.match(r"\s*(?:ROOT )?%?\S+ = \(?(.*?)\)? conditional\(", line)
    if not m:
      continue
    for dtype, dims in re.findall(r"(\w+)\[([\d,]*)\]", m.group(1)):
      n = int(np.prod([int(d) for d in dims.split(",") if d])) * sizes.get(dtype, 4)
      if n > best[1]:
        best = (f"{dtype}[{dims}]", n)
  return best


def compile_case(case: str, rows) -> dict:
  parts = case.split(":")
  base = parts[0] == "base"
  num, variant = int(parts[base]), parts[base + 1]
  make_config, learner_cls, replay_cls, chunk_fn = package(base)
  cfg = make_config("hopper_random", "gcql", "paper")
  caps = {"default": None, "always": (num,)}[variant]
  learner = learner_cls(cfg.agent, OBS, ACT, num, caps)
  replay = replay_cls.create(rows, num, 20_000)
  chunk = chunk_fn(learner, cfg.replay, FLAGS.updates)
  state = jax.eval_shape(learner.init, jax.random.PRNGKey(0))
  t0 = time.perf_counter()
  compiled = chunk.lower(state, replay, jax.random.PRNGKey(1)).compile()
  shape, nbytes = largest_conditional_output(compiled.as_text())
  return {"case": case, "capacities": list(learner.capacities),
          "compile_s": round(time.perf_counter() - t0, 1),
          "temp_size_gib": round(compiled.memory_analysis().temp_size_in_bytes / 2 ** 30, 3),
          "largest_conditional_output": shape,
          "largest_conditional_output_mib": round(nbytes / 2 ** 20, 1)}


def main(argv):
  del argv
  r = np.random.default_rng(0)
  n = 1_000_000
  rows = dict(observations=r.normal(size=(n, OBS)).astype(np.float32),
              actions=r.uniform(-1, 1, (n, ACT)).astype(np.float32),
              rewards=r.normal(size=n).astype(np.float32),
              next_observations=r.normal(size=(n, OBS)).astype(np.float32),
              dones=np.zeros(n, np.float32))
  out = {"backend": jax.default_backend(), "jax": jax.__version__, "cases": []}
  for case in FLAGS.cases:
    row = compile_case(case, rows)
    out["cases"].append(row)
    print(json.dumps(row), flush=True)
  if FLAGS.out:
    with open(FLAGS.out, "w") as f:
      json.dump(out, f, indent=1)


if __name__ == "__main__":
  app.run(main)
