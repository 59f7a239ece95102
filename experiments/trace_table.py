"""A jax.profiler trace (xplane.pb) reduced to a compact table: experiments.profile_step's reader.

Kernels per update and their time by name and kind, the GPU busy time (the union of kernel
intervals) and span, the XLA ops by time, and the CUDA driver calls on the host.
"""
from __future__ import annotations

import collections


def union_ns(intervals):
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


# The names adaptive_q/kernels' pallas_call give their kernels (fused_mlp: fused_critic_q_fwd,
# fused_critic_q_bwd); XLA suffixes copies with __1, __2.
PALLAS_KERNELS = ("fused_critic_q",)


def kind_of(name: str) -> str:
  """The kind of a GPU kernel by its name: pallas (the project's own kernels), matmul (cuBLAS,
  CUTLASS, XLA's GEMM fusions), copy, triton (other Triton kernels) or xla_fusion."""
  n = name.lower()
  if n.startswith(PALLAS_KERNELS):
    return "pallas"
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
          "busy_us_per_update": round(per(union_ns(intervals)) / 1e3, 2),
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
