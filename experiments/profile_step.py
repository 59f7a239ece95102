r"""Profile the compiled update chunk on the device: where one update's time goes.

    python -m experiments.profile_step --cases=gcql:1,gcql:20,redq:1 --out_dir=$OUT/profile

For each case (method:learners[:variant]; any method, e.g. `cql:2` is CQL's own learner) it
compiles the chunk the loop runs (device sampling + K updates under one lax.scan), times it,
then traces one call with jax.profiler and reduces the trace to a compact table: kernels
launched per update, GPU busy time per update (the union of kernel intervals) against wall time
per update, the top kernels and XLA ops by time, the CUDA driver calls on the host (launches,
synchronisations, copies), and XLA's own count of FLOPs and bytes of one update (the loop body
once, every learner penalised: profile.json's "fields"). The optimized HLO goes beside it
(gzipped), so a fusion named in the table can be read; the raw trace only with --keep_trace.

Variants (third field): `always` computes GCQL's CQL block for every learner with no branch (W
multiplies it); `pallas` scores the CQL rows with the fused Pallas kernels (cql_kernel=pallas;
XLA's FLOP and byte counts leave the kernels out); both only for the GCQL learner's methods
(gcql, redq, gcql_*, redq_online). `base`, for any method, is the step of the reference commit
(default d9295fe) imported from --baseline_dir (made by `experiments/baseline.sh`; see
experiments/baseline.py), so old and new run side by side in one process on one card.
"""
from __future__ import annotations

import glob
import gzip
import json
import os
import sys
import tempfile
import time

import jax
import numpy as np
from absl import app, flags

from adaptive_q.loop import compiled_learner
from experiments import baseline
from experiments.bench import FIELDS, compile_chunk, synthetic_rows  # bench also defines the shared flags
from experiments.trace_table import summarise_trace

FLAGS = flags.FLAGS
flags.DEFINE_list("cases", ["gcql:1", "gcql:20", "redq:1"], "method:learners[:variant] to profile.")
flags.DEFINE_string("dtype", "float32", "compute_dtype.")
# --updates (per compiled and traced call), --repeats, --dataset_size, --profile and
# --baseline_dir are experiments.bench's flags.
flags.DEFINE_string("out_dir", "profile_out", "Where the tables (and HLO) go.")
flags.DEFINE_bool("keep_trace", False, "Also write the raw xplane.pb (gzipped).")
flags.DEFINE_integer("top", 30, "Rows of the top-kernel and top-op tables.")


def profile_case(case: str, rows) -> dict:
  parts = case.split(":")
  algo, num, variant = parts[0], int(parts[1]), (parts[2] if len(parts) > 2 else "default")
  kernel = "pallas" if variant == "pallas" else "xla"
  step = baseline.base(FLAGS.baseline_dir) if variant == "base" else baseline.current()
  cfg = step.make_config("hopper_random", algo, FLAGS.profile,
                         overrides={"agent": {"compute_dtype": FLAGS.dtype, "cql_kernel": kernel}})
  caps = {"default": None, "base": None, "always": (num,), "plain": (0, num), "pallas": None}[variant]
  if cfg.agent.learner == "gcql":
    learner = step.GCQLLearner(cfg.agent, 11, 3, num, caps)
  elif variant in ("default", "base"):
    learner = step.make_learner(cfg.agent, 11, 3, num)
  else:
    raise ValueError(f"{case}: variant {variant} is GCQL's CQL block (methods of the GCQL "
                     "learner: gcql, redq, gcql_*, redq_online); other methods take default or base")
  learner = compiled_learner(learner, cfg.replay)  # what make_train_chunk compiles: the row says so
  replay = step.DeviceReplay.create(rows, num, 20_000)
  replay = replay.add({k: np.stack([v[:20_000]] * num) for k, v in rows.items()})
  chunk = step.make_train_chunk(learner, cfg.replay, FLAGS.updates)
  state = learner.init(jax.random.PRNGKey(0))
  compiled, compile_s, cost = compile_chunk(chunk, state, replay)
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
  return {"case": case, "algo": algo, "learners": num, "variant": variant, "code": step.code,
          "ref": step.ref, "capacities": list(getattr(learner, "capacities", ())),
          "dtype": FLAGS.dtype, "cql_kernel": kernel, "updates_per_call": FLAGS.updates, "compile_s": round(compile_s, 1),
          "wall_us_per_update": round(wall / FLAGS.updates * 1e6, 2),
          "updates_per_s_total": round(num * FLAGS.updates / wall, 1),
          "cql_fraction": float(np.mean(m["conservative_weight"])) if "conservative_weight" in m else None,
          "xla_flops_one_update": float(cost.get("flops", float("nan"))),
          "xla_bytes_one_update": float(cost.get("bytes accessed", float("nan"))),
          **summary}


def main(argv):
  del argv
  os.makedirs(FLAGS.out_dir, exist_ok=True)
  rows = synthetic_rows(FLAGS.dataset_size, 11, 3)
  dev = jax.devices()[0]
  out = {"device_kind": dev.device_kind, "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"),
         "xla_flags": os.environ.get("XLA_FLAGS", ""),
         "fields": {"xla_flops_one_update": FIELDS["xla_flops_one_update"],
                    "xla_bytes_one_update": "the same analysis' bytes accessed, counted alike"},
         "cases": []}
  for case in FLAGS.cases:
    try:
      r = profile_case(case, rows)
    except Exception as e:  # pylint: disable=broad-except
      # a case that fails (a kernel the card's compiler refuses) costs only its own row
      out["cases"].append({"case": case, "error": f"{type(e).__name__}: {e}"[:2000]})
      print(f"{case:18s} FAILED {type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}",
            flush=True)
      _write(out)
      continue
    out["cases"].append(r)
    g = r.get("gpu") or {}
    print(f"{case:18s} wall {r['wall_us_per_update']:8.1f} us/upd  busy {g.get('busy_us_per_update', 0):8.1f}  "
          f"kernels/upd {g.get('kernels_per_update', 0):6.1f}  {r['updates_per_s_total']:8.0f} upd/s", flush=True)
    _write(out)
  failed = [r["case"] for r in out["cases"] if "error" in r]
  if failed:
    print(f"failed: {','.join(failed)} (profile.json says why)", flush=True)
    sys.exit(1)


def _write(out):
  path = os.path.join(FLAGS.out_dir, "profile.json")
  with open(path + ".tmp", "w") as f:
    json.dump(out, f, indent=1)
  os.replace(path + ".tmp", path)


if __name__ == "__main__":
  app.run(main)
