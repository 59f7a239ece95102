r"""Profile the compiled update chunk on the device: where one GCQL update's time goes.

    python -m experiments.profile_step --cases=gcql:1,gcql:20,redq:1 --out_dir=$OUT/profile

For each case (method:learners[:variant]) it compiles the chunk the loop runs (device sampling +
K updates under one lax.scan), times it, then traces one call with jax.profiler and reduces the
trace to a compact table: kernels launched per update, GPU busy time per update (the union of
kernel intervals) against wall time per update, the top kernels and XLA ops by time, the CUDA
driver calls on the host (launches, synchronisations, copies), and XLA's own count of FLOPs and
bytes per update. The optimized HLO goes beside it (gzipped), so a fusion named in the table can
be read; the raw trace only with --keep_trace.

Variants (third field): `always` computes the CQL block for every learner with no branch (W
multiplies it); `base` is the step of commit acbed50, imported from build/baseline (made by
`experiments/baseline.sh`), so old and new run side by side in one process on one card.
"""
from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import tempfile
import time

import jax
import numpy as np
from absl import app, flags

from adaptive_q.config import make_config
from adaptive_q.agents.gcql import GCQLLearner
from adaptive_q.loop import make_train_chunk
from adaptive_q.replay import DeviceReplay
from experiments.bench import synthetic_rows  # also defines the shared flags

FLAGS = flags.FLAGS
flags.DEFINE_list("cases", ["gcql:1", "gcql:20", "redq:1"], "method:learners[:variant] to profile.")
flags.DEFINE_string("dtype", "float32", "compute_dtype.")
# --updates (per compiled and traced call), --repeats, --dataset_size and --profile are
# experiments.bench's flags.
flags.DEFINE_string("out_dir", "profile_out", "Where the tables (and HLO) go.")
flags.DEFINE_bool("keep_trace", False, "Also write the raw xplane.pb (gzipped).")
flags.DEFINE_integer("top", 30, "Rows of the top-kernel and top-op tables.")


def _union_ns(intervals):
  """Total length of the union of [start, end) intervals."""
  total, end = 0, -1
  for s, e in sorted(intervals):
    if s >= end:
      total += e - s
      end = e
    elif e > end:
      total += e - end
      end = e
  return total


def kind_of(name: str) -> str:
  n = name.lower()
  if any(t in n for t in ("gemm", "xmma", "cutlass", "cublas", "sm90", "sm80", "ampere", "hopper")):
    return "matmul"
  if "memcpy" in n or "memset" in n:
    return "copy"
  if "triton" in n:
    return "triton"
  return "xla_fusion"


def summarise_trace(path: str, num_updates: int, top: int) -> dict:
  from jax.profiler import ProfileData
  data = ProfileData.from_serialized_xspace(open(path, "rb").read())
  out = {"planes": [], "gpu": None, "host_cuda": {}}
  host_api = collections.defaultdict(lambda: [0, 0])
  for plane in data.planes:
    lines = list(plane.lines)
    out["planes"].append({"name": plane.name, "lines": [ln.name for ln in lines][:40]})
    if plane.name.startswith("/device:GPU"):
      kernels = collections.defaultdict(lambda: [0, 0])
      ops = collections.defaultdict(lambda: [0, 0])
      intervals, t_lo, t_hi = [], None, None
      for ln in lines:
        events = list(ln.events)
        if ln.name.startswith("Stream"):
          for ev in events:
            kernels[ev.name][0] += 1
            kernels[ev.name][1] += ev.duration_ns
            intervals.append((ev.start_ns, ev.start_ns + ev.duration_ns))
        elif ln.name == "XLA Ops":
          for ev in events:
            ops[ev.name][0] += 1
            ops[ev.name][1] += ev.duration_ns
      if intervals:
        t_lo, t_hi = min(s for s, _ in intervals), max(e for _, e in intervals)
      per = lambda v: v / num_updates
      total_kernel_ns = sum(v[1] for v in kernels.values())
      by_kind = collections.defaultdict(lambda: [0, 0])
      for name, (c, ns) in kernels.items():
        by_kind[kind_of(name)][0] += c
        by_kind[kind_of(name)][1] += ns
      rows = lambda d: [{"name": k[:160], "per_update": round(per(c), 2), "us_per_update": round(per(ns) / 1e3, 2),
                         "mean_us": round(ns / c / 1e3, 2), "share": round(ns / max(total_kernel_ns, 1), 4)}
                        for k, (c, ns) in sorted(d.items(), key=lambda kv: -kv[1][1])[:top]]
      out["gpu"] = {
          "plane": plane.name,
          "kernels_per_update": round(per(sum(v[0] for v in kernels.values())), 2),
          "kernel_us_per_update": round(per(total_kernel_ns) / 1e3, 2),
          "busy_us_per_update": round(per(_union_ns(intervals)) / 1e3, 2),
          "span_us_per_update": round(per((t_hi - t_lo) if intervals else 0) / 1e3, 2),
          "by_kind": {k: {"per_update": round(per(c), 2), "us_per_update": round(per(ns) / 1e3, 2)}
                      for k, (c, ns) in by_kind.items()},
          "top_kernels": rows(kernels), "top_ops": rows(ops)}
    elif plane.name.startswith("/host"):
      for ln in lines:
        for ev in ln.events:
          if ev.name.startswith("cu") or "Thunk" in ev.name:
            host_api[ev.name][0] += 1
            host_api[ev.name][1] += ev.duration_ns
  out["host_cuda"] = {k: {"per_update": round(c / num_updates, 2), "us_per_update": round(ns / num_updates / 1e3, 2)}
                      for k, (c, ns) in sorted(host_api.items(), key=lambda kv: -kv[1][1])[:25]}
  return out


def _baseline(algo):
  """The reference step (commit acbed50) as package adaptive_q_base under build/baseline."""
  import sys
  sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "build", "baseline"))
  from adaptive_q_base import config, learner, loop, replay
  cfg = config.make_config("hopper_random", algo, FLAGS.profile,
                           overrides={"agent": {"compute_dtype": FLAGS.dtype}})
  return learner.Learner, replay.DeviceReplay, loop.make_train_chunk, cfg


def profile_case(case: str, rows) -> dict:
  parts = case.split(":")
  algo, num, variant = parts[0], int(parts[1]), (parts[2] if len(parts) > 2 else "default")
  cfg = make_config("hopper_random", algo, FLAGS.profile, overrides={"agent": {"compute_dtype": FLAGS.dtype}})
  caps = {"default": None, "base": None, "always": (num,), "plain": (0, num)}[variant]
  if cfg.agent.learner != "gcql":
    raise ValueError(f"{algo}: profile_step covers the GCQL learner family (gcql, redq, gcql_*, redq_online)")
  learner_cls, replay_cls, chunk_fn = GCQLLearner, DeviceReplay, make_train_chunk
  if variant == "base":
    learner_cls, replay_cls, chunk_fn, cfg = _baseline(algo)
  learner = learner_cls(cfg.agent, 11, 3, num, caps)
  replay = replay_cls.create(rows, num, 20_000)
  replay = replay.add({k: np.stack([v[:20_000]] * num) for k, v in rows.items()})
  chunk = chunk_fn(learner, cfg.replay, FLAGS.updates)
  state = learner.init(jax.random.PRNGKey(0))
  t0 = time.perf_counter()
  compiled = chunk.lower(state, replay, jax.random.PRNGKey(0)).compile()
  compile_s = time.perf_counter() - t0
  cost = compiled.cost_analysis()
  cost = (cost[0] if isinstance(cost, (list, tuple)) else cost) or {}
  tag = case.replace(":", "_")
  with gzip.open(os.path.join(FLAGS.out_dir, f"hlo_{tag}.txt.gz"), "wt") as f:
    f.write(compiled.as_text())
  state, m = compiled(state, replay, jax.random.PRNGKey(1))
  jax.block_until_ready(state)
  times = []
  for i in range(FLAGS.repeats):
    t0 = time.perf_counter()
    state, m = compiled(state, replay, jax.random.PRNGKey(2 + i))
    jax.block_until_ready(state)
    times.append(time.perf_counter() - t0)
  wall = float(np.median(times))
  with tempfile.TemporaryDirectory() as d:
    with jax.profiler.trace(d):
      state, m = compiled(state, replay, jax.random.PRNGKey(99))
      jax.block_until_ready(state)
    pb = glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)
    summary = summarise_trace(pb[0], FLAGS.updates, FLAGS.top) if pb else {"error": "no trace"}
    if pb and FLAGS.keep_trace:
      with open(pb[0], "rb") as src, gzip.open(os.path.join(FLAGS.out_dir, f"trace_{tag}.xplane.pb.gz"), "wb") as dst:
        dst.write(src.read())
  return {"case": case, "algo": algo, "learners": num, "variant": variant, "capacities": list(learner.capacities),
          "dtype": FLAGS.dtype, "updates_per_call": FLAGS.updates, "compile_s": round(compile_s, 1),
          "wall_us_per_update": round(wall / FLAGS.updates * 1e6, 2),
          "updates_per_s_total": round(num * FLAGS.updates / wall, 1),
          "cql_fraction": float(np.mean(m["conservative_weight"])),
          "xla_flops_per_update": float(cost.get("flops", float("nan"))) / FLAGS.updates,
          "xla_bytes_per_update": float(cost.get("bytes accessed", float("nan"))) / FLAGS.updates,
          **summary}


def main(argv):
  del argv
  os.makedirs(FLAGS.out_dir, exist_ok=True)
  rows = synthetic_rows(FLAGS.dataset_size, 11, 3)
  dev = jax.devices()[0]
  out = {"device_kind": dev.device_kind, "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"),
         "xla_flags": os.environ.get("XLA_FLAGS", ""), "cases": []}
  for case in FLAGS.cases:
    r = profile_case(case, rows)
    out["cases"].append(r)
    g = r.get("gpu") or {}
    print(f"{case:18s} wall {r['wall_us_per_update']:8.1f} us/upd  busy {g.get('busy_us_per_update', 0):8.1f}  "
          f"kernels/upd {g.get('kernels_per_update', 0):6.1f}  {r['updates_per_s_total']:8.0f} upd/s", flush=True)
    with open(os.path.join(FLAGS.out_dir, "profile.json"), "w") as f:
      json.dump(out, f, indent=1)


if __name__ == "__main__":
  app.run(main)
