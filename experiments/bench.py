r"""Update-throughput benchmark: `python -m experiments.bench --out=experiments/results/bench_X.json`.

Measures, in one process on whatever device JAX has:
  fused     updates/s of the compiled chunk the loop uses (sampling on the device + K updates
            under one lax.scan), per method and number of seeds;
  variant_pack  (--variant_pack) one program of several methods of one update (p, W, cql_alpha
            per learner) against a program per method: seconds for the same learner-updates;
  base      (--base_algos) the fused chunk of a reference commit's step (experiments/baseline.sh;
            default d9295fe), rows with code "base" timed just before the current step's rows
            ("current") of the same case, in this process;
  naive     the same update through the plain path: one jitted update per Python step, each
            batch sampled from the NumPy OORB on the host and copied over;
  flops     XLA's FLOP count of one update of all learners (the JSON's "fields" say what it
            counts), the GCQL family's model count and the card's measured matmul rate;
  memory    peak device memory.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from adaptive_q.agents import make_learner, make_update_fn
from adaptive_q.config import check_packable, learner_values, make_config
from adaptive_q.loop import compiled_learner
from adaptive_q.replay import OnlineOfflineReplay
from experiments import baseline

FLAGS = flags.FLAGS
flags.DEFINE_string("out", None, "Write the results as JSON here.")
flags.DEFINE_list("algos", ["gcql", "cql", "redq"], "Methods to time.")
flags.DEFINE_list("seeds", ["1", "5"], "Numbers of vmapped seeds.")
flags.DEFINE_list("dtypes", ["float32"], "compute_dtype variants (every algo).")
flags.DEFINE_list("cql_kernels", ["xla"], "cql_kernel variants for gcql (xla, pallas), timed "
                  "side by side in this process.")
flags.DEFINE_list("pallas_tiles", ["default"], "Block sizes timed for cql_kernel=pallas, each a "
                  "fused_mlp.Tiles.from_spec spec, e.g. default,bwd_cols=64/splits=16.")
flags.DEFINE_string("precision", "default", "jax_default_matmul_precision.")
flags.DEFINE_integer("updates", 2000, "Updates per timed call (the fused chunk size).")
flags.DEFINE_integer("repeats", 3, "Timed calls after one warm-up call.")
flags.DEFINE_integer("naive_updates", 300, "Updates timed on the naive path.")
flags.DEFINE_integer("dataset_size", 1_000_000, "Synthetic dataset rows.")
flags.DEFINE_string("profile", "paper", "Config profile (quick for a CPU smoke run).")
flags.DEFINE_list("variant_pack", [], "Methods whose runs pack into one program (they differ only "
                  "in p, the W rule and cql_alpha), timed as one program of all of them x "
                  "--variant_seeds seeds against a program per method; empty: not timed.")
flags.DEFINE_integer("variant_seeds", 3, "Seeds per method of --variant_pack.")
flags.DEFINE_list("capacity_variants", ["default", "plain"],
                  "CQL block sizes timed for gcql with S > 1: default (what a run compiles: "
                  "gcql.default_capacities, 0 and every ceil(S/10)-th size), "
                  "plain ((0, S): the penalty for every seed, like a vmapped select), "
                  "exact ((0, 1, ..., S)), coarse ((0, ~S/2, ~3S/4, S): the default up to 8838dab).")
flags.DEFINE_list("base_algos", [], "Methods whose cases are also timed on the reference "
                  "commit's step (rows with code=base, beside code=current), read from "
                  "--baseline_dir; empty: none.")
flags.DEFINE_string("baseline_dir", baseline.DEFAULT_DIR, "Where experiments/baseline.sh wrote "
                    "the reference step (adaptive_q_base and REF).")


def kernel_variants() -> list[tuple[str, object]]:
  """(cql_kernel, Tiles spec or None) pairs to time: each --pallas_tiles spec for pallas."""
  return [(kernel, spec) for kernel in FLAGS.cql_kernels
          for spec in (FLAGS.pallas_tiles if kernel == "pallas" else [None])]


def synthetic_rows(n, obs_dim, act_dim, seed=0):
  r = np.random.default_rng(seed)
  return {"observations": r.normal(size=(n, obs_dim)).astype(np.float32),
          "actions": r.uniform(-1, 1, (n, act_dim)).astype(np.float32),
          "rewards": r.normal(size=n).astype(np.float32),
          "next_observations": r.normal(size=(n, obs_dim)).astype(np.float32),
          "dones": (r.random(n) < 0.01).astype(np.float32)}


def mlp_flops(dims) -> int:
  """Forward matmul FLOPs of one row through dense layers of widths `dims` (2 in x out each)."""
  return sum(2 * a * b for a, b in zip(dims[:-1], dims[1:]))


def model_flops(agent, batch_size, obs_dim, act_dim, cql_fraction):
  """Matmul FLOPs of one update of one learner of the GCQL family (gcql, redq, gcql_*,
  redq_online), counted from the shapes: forward 2 in x out per layer and row; a backward pass to
  the parameters and the layer inputs twice the forward, to the parameters alone once.

  Every update: the target (the actor on s', M target critics), the Bellman term (N critics
  forward and backward) and the actor step (the actor forward and backward, N critics forward and
  backward to their input). A fraction `cql_fraction` of updates (W > 0) adds the CQL(H) block:
  the actor once per state on s and on s' (sample_many draws its K actions from one evaluation),
  and N critics on 3K actions per state with layer 1 split as Critic.apply_tiled computes it
  (s @ W_s once per state, a @ W_a per row), backward to the parameters. Hopper at the paper's
  shapes: 1.10 G + 15.36 G per penalised learner (../shared/notes/gpu_profile_2026-12-24.md
  section 3: 1.09 G and 15.4 G)."""
  h = list(agent.hidden_dims)
  q, pi = mlp_flops([obs_dim + act_dim, *h, 1]), mlp_flops([obs_dim, *h, 2 * act_dim])
  b, n, m = batch_size, agent.num_critics, agent.num_target_critics
  target = b * (pi + m * q)
  bellman = 3 * n * b * q
  actor = 3 * b * pi + 2 * n * b * q
  rows = 3 * agent.cql_num_actions * b  # random, pi(s) and pi(s') actions, all scored at s
  action_rows = 3 * mlp_flops([act_dim, *h, 1]) - 2 * act_dim * h[0]  # no gradient to the actions
  states = 2 * mlp_flops([obs_dim, h[0]])  # s @ W_s forward and its dW, once per state
  cql = 2 * b * pi + n * (rows * action_rows + b * states)
  return target + bellman + actor + cql_fraction * cql


# What the rows' FLOP counts count (the JSON's "fields").
FIELDS = {
    "xla_flops_one_update": "XLA's cost analysis of the compiled chunk as XLA counts it: the "
                            "loop body once (one update of all S learners, not x updates_per_call), "
                            "the largest lax.switch branch (every learner penalised), cuBLAS "
                            "custom calls (a GPU's large GEMMs) and Pallas kernels as 0",
    "model_flops_per_update": "bench.model_flops: matmul FLOPs of one update of one learner of "
                              "the GCQL family at the row's cql_fraction; null for other methods",
    "model_flops_per_s": "model_flops_per_update x num_seeds x updates per second",
}


def _block(tree):
  return jax.block_until_ready(tree)


def compile_chunk(chunk, state, replay):
  """(the compiled train chunk, seconds to compile it, XLA's cost analysis as a dict)."""
  t0 = time.perf_counter()
  compiled = chunk.lower(state, replay, jax.random.PRNGKey(0)).compile()
  compile_s = time.perf_counter() - t0
  cost = compiled.cost_analysis()
  return compiled, compile_s, (cost[0] if isinstance(cost, (list, tuple)) else cost) or {}


def time_chunk(learner, replay_config, rows, values=None, step=None):
  """(median seconds per call, the calls' seconds, compile seconds, XLA's cost analysis, the
  last call's metrics) of the loop's chunk of FLAGS.updates updates for `learner`'s seeds, each
  with 20K online rows (p is live: > T_s); `values`: make_train_chunk's per-learner values;
  `step`: the experiments.baseline.Step whose replay and chunk run (default: the current)."""
  step = step or baseline.current()
  num_seeds = learner.num_seeds
  replay = step.DeviceReplay.create(rows, num_seeds, 20_000)
  online = {k: np.stack([v[:20_000]] * num_seeds) for k, v in rows.items()}
  replay = replay.add(online)
  chunk = step.make_train_chunk(learner, replay_config, FLAGS.updates, values=values)
  state = learner.init(jax.random.PRNGKey(0))
  compiled, compile_s, cost = compile_chunk(chunk, state, replay)
  state, m = compiled(state, replay, jax.random.PRNGKey(1))
  _block(state)
  times = []
  for i in range(FLAGS.repeats):
    t0 = time.perf_counter()
    state, m = compiled(state, replay, jax.random.PRNGKey(2 + i))
    _block(state)
    times.append(time.perf_counter() - t0)
  return float(np.median(times)), times, compile_s, cost, m


def time_fused(config, num_seeds, rows, capacities=None, step=None):
  """The fused chunk's row of `config` at `num_seeds` seeds, on `step`'s code (default: the
  current; a config of that step's make_config)."""
  step = step or baseline.current()
  spec_obs, spec_act = rows["observations"].shape[1], rows["actions"].shape[1]
  learner = (step.GCQLLearner(config.agent, spec_obs, spec_act, num_seeds, capacities)
             if config.agent.learner == "gcql" else step.make_learner(config.agent, spec_obs,
                                                                      spec_act, num_seeds))
  learner = compiled_learner(learner, config.replay)  # what make_train_chunk compiles: the row says so
  sec, times, compile_s, cost, m = time_chunk(learner, config.replay, rows, step=step)
  # W is 0 or 1 in every preset; AWAC has no conservative term (no W among its metrics)
  cql_fraction = float(np.mean(m["conservative_weight"])) if "conservative_weight" in m else 0.0
  model = (model_flops(config.agent, config.replay.batch_size, spec_obs, spec_act, cql_fraction)
           if config.agent.learner == "gcql" else None)
  return {"num_seeds": num_seeds, "capacities": list(getattr(learner, "capacities", ())),
          "model_flops_per_update": model, "cql_fraction": cql_fraction,
          "model_flops_per_s": model and model * num_seeds * FLAGS.updates / sec,
          "updates_per_s_total": num_seeds * FLAGS.updates / sec,
          "updates_per_s_per_seed": FLAGS.updates / sec, "call_s": times, "compile_s": compile_s,
          "xla_flops_one_update": float(cost.get("flops", float("nan"))),
          "online_fraction": float(np.mean(m["online_fraction"]))}


def time_variant_pack(algos, num_seeds, rows):
  """Issue 23's question: does one program of the methods `algos` x `num_seeds` seeds (their
  p, W and cql_alpha per learner: config.learner_values) take fewer seconds per learner-update
  than a program per method, timed one after another in this process? Compile seconds of
  each, too (a job pays them once per program)."""
  configs = [make_config("hopper_random", a, FLAGS.profile, num_seeds=num_seeds) for a in algos]
  check_packable(configs)
  obs, act = rows["observations"].shape[1], rows["actions"].shape[1]
  learner = make_learner(configs[0].agent, obs, act, num_seeds * len(configs))
  sec, times, compile_s, _, _ = time_chunk(learner, configs[0].replay, rows,
                                           learner_values(configs))
  pack = {"learners": learner.num_seeds, "call_s": times, "compile_s": compile_s,
          "updates_per_s_total": learner.num_seeds * FLAGS.updates / sec}
  separate = []
  for algo, config in zip(algos, configs):
    one_sec, one_times, one_compile, _, _ = time_chunk(
        make_learner(config.agent, obs, act, num_seeds), config.replay, rows)
    separate.append({"algo": algo, "learners": num_seeds, "call_s": one_times,
                     "compile_s": one_compile,
                     "updates_per_s_total": num_seeds * FLAGS.updates / one_sec})
  separate_s = sum(float(np.median(r["call_s"])) for r in separate)
  return {"algos": list(algos), "num_seeds": num_seeds, "updates_per_call": FLAGS.updates,
          "pack": pack, "separate": separate,
          # < 1: the pack takes fewer GPU-seconds for the same learner-updates
          "pack_s_over_separate_s": sec / separate_s,
          "pack_compile_s_over_separate": compile_s / sum(r["compile_s"] for r in separate)}


def variant_case(rows) -> dict:
  """time_variant_pack of --variant_pack, printed; a failure is its row with the error."""
  try:
    r = time_variant_pack(FLAGS.variant_pack, FLAGS.variant_seeds, rows)
  except Exception as e:  # pylint: disable=broad-except
    print(f"variant pack: FAILED {type(e).__name__}: {str(e)[:200]}", flush=True)
    return {"algos": FLAGS.variant_pack, "error": f"{type(e).__name__}: {e}"[:2000]}
  print(f"variant pack {'+'.join(r['algos'])} x{r['num_seeds']}: "
        f"{r['pack']['updates_per_s_total']:.0f} upd/s total in one program; pack / separate "
        f"seconds {r['pack_s_over_separate_s']:.2f}, compile {r['pack']['compile_s']:.0f} s vs "
        f"{sum(x['compile_s'] for x in r['separate']):.0f} s", flush=True)
  return r


def time_naive(config, rows):
  """One jitted single-seed update per Python step, batches sampled from the host OORB."""
  obs, act = rows["observations"].shape[1], rows["actions"].shape[1]
  init, update = make_update_fn(config.agent, obs, act)
  update = jax.jit(update, donate_argnums=0)
  oorb = OnlineOfflineReplay(rows, config.replay)
  oorb.add({k: v[:20_000] for k, v in rows.items()})
  rng = np.random.default_rng(0)
  state = init(jax.random.PRNGKey(0))
  key = jax.random.PRNGKey(1)

  def steps(n):
    nonlocal state, key
    for _ in range(n):
      batch, w, _ = oorb.sample(rng, config.replay.batch_size)
      key, k = jax.random.split(key)
      state, metrics = update(state, batch, w, k)
    _block(state)

  steps(20)
  t0 = time.perf_counter()
  steps(FLAGS.naive_updates)
  sec = time.perf_counter() - t0
  return {"num_seeds": 1, "updates_per_s_total": FLAGS.naive_updates / sec}


def matmul_rate(dtype, n=8192):
  a = jax.random.normal(jax.random.PRNGKey(0), (n, n), dtype)
  f = jax.jit(lambda x: x @ x)
  _block(f(a))
  t0 = time.perf_counter()
  for _ in range(5):
    out = f(a)
  _block(out)
  return 5 * 2 * n ** 3 / (time.perf_counter() - t0)


def fused_case(step, tag, num_seeds, capacities, rows) -> dict:
  """time_fused of one case (`tag`: algo, compute_dtype, cql_kernel, pallas_tiles, code) on
  `step`'s code, printed; a failure (a kernel the card's compiler refuses, memory) is its row
  with the error, and costs only that row."""
  algo, dtype, kernel, tiles = (tag[k] for k in ("algo", "compute_dtype", "cql_kernel", "pallas_tiles"))
  head = f"{tag['code']:7s} {algo:5s} {dtype:8s} {kernel:6s} {tiles or '':12s} S={num_seeds}"
  try:
    with step.fused_mlp.using_tiles(step.fused_mlp.Tiles.from_spec(tiles or "default")):
      r = time_fused(step.make_config("hopper_random", algo, FLAGS.profile, overrides={
          "agent": {"compute_dtype": dtype, "cql_kernel": kernel}}), num_seeds, rows, capacities,
                     step)
  except Exception as e:  # pylint: disable=broad-except
    print(f"{head}: FAILED {type(e).__name__}: "
          f"{str(e).splitlines()[0][:200] if str(e) else ''}", flush=True)
    return {"num_seeds": num_seeds, "error": f"{type(e).__name__}: {e}"[:2000], **tag}
  r.update(tag)
  print(f"{head} caps={r['capacities']}: {r['updates_per_s_total']:9.0f} upd/s total, "
        f"{r['updates_per_s_per_seed']:8.0f}/seed, compile {r['compile_s']:.0f}s"
        + (f", {r['model_flops_per_s'] / 1e12:.1f} TFLOP/s (model)" if r["model_flops_per_s"]
           else ""), flush=True)
  return r


def main(argv):
  del argv
  if FLAGS.precision != "default":
    jax.config.update("jax_default_matmul_precision", FLAGS.precision)
  seeds = [int(s) for s in FLAGS.seeds]
  base = make_config("hopper_random", "gcql", FLAGS.profile)
  rows = synthetic_rows(FLAGS.dataset_size, 11, 3)
  dev = jax.devices()[0]
  out = {"device": str(dev), "device_kind": dev.device_kind, "platform": dev.platform,
         "jax": jax.__version__, "host": platform.node(), "date": time.strftime("%Y-%m-%d"),
         "precision": FLAGS.precision, "xla_flags": os.environ.get("XLA_FLAGS", ""),
         "updates_per_call": FLAGS.updates,
         "agent": dataclasses.asdict(base.agent), "batch_size": base.replay.batch_size,
         "fields": FIELDS, "fused": [], "naive": None}
  steps = {"current": baseline.current()}
  if FLAGS.base_algos:
    if not set(FLAGS.base_algos) <= set(FLAGS.algos):
      raise app.UsageError(f"--base_algos={','.join(FLAGS.base_algos)} must be among "
                           f"--algos={','.join(FLAGS.algos)}")
    try:
      steps["base"] = baseline.base(FLAGS.baseline_dir)
    except ValueError as e:
      raise app.UsageError(f"--base_algos={','.join(FLAGS.base_algos)}: {e}") from None
    out["base"] = {"ref": steps["base"].ref, "dir": os.path.abspath(FLAGS.baseline_dir),
                   "algos": list(FLAGS.base_algos)}
  for algo in FLAGS.algos:
    kernels = kernel_variants() if algo == "gcql" else [("xla", None)]  # pallas: GCQL's block
    variants = itertools.product(FLAGS.dtypes, kernels)
    codes = ["base", "current"] if algo in FLAGS.base_algos else ["current"]
    for dtype, (kernel, tiles) in variants:
      for s in seeds:
        named = {"default": None, "plain": (0, s), "exact": tuple(range(s + 1)),
                 "coarse": tuple(sorted({0, (s + 1) // 2, (3 * s + 3) // 4, s}))}
        capacities = [named[v] for v in FLAGS.capacity_variants] if algo == "gcql" and s > 1 else [None]
        for caps, code in itertools.product(capacities, codes):
          if code == "base" and caps != capacities[0]:
            continue  # the reference step at the first capacity variant only
          tag = dict(algo=algo, compute_dtype=dtype, cql_kernel=kernel, pallas_tiles=tiles, code=code)
          out["fused"].append(fused_case(steps[code], tag, s, caps, rows))
          _write(out)  # after every case: a machine taken back keeps what was measured
  if FLAGS.variant_pack:
    out["variant_pack"] = variant_case(rows)
    _write(out)
  if FLAGS.naive_updates:
    out["naive"] = time_naive(base, rows)
    fused1 = next((r for r in out["fused"] if r["algo"] == "gcql" and r["num_seeds"] == 1
                   and r["code"] == "current" and "error" not in r), None)
    if fused1:
      out["fused_over_naive"] = fused1["updates_per_s_total"] / out["naive"]["updates_per_s_total"]
    print(f"naive gcql S=1: {out['naive']['updates_per_s_total']:.0f} upd/s; "
          f"fused/naive = {out.get('fused_over_naive', float('nan')):.1f}x", flush=True)
  timed = [r for r in out["fused"] if "error" not in r]
  case = lambda r: (r["code"], r["algo"], r["cql_kernel"], r["pallas_tiles"])
  singles = {case(r): r for r in timed if r["num_seeds"] == 1 and r["compute_dtype"] == "float32"}
  for r in timed:
    single = singles.get(case(r))
    if r["num_seeds"] > 1 and single:
      r["total_over_single_seed"] = r["updates_per_s_total"] / single["updates_per_s_total"]
  if dev.platform != "cpu":
    out["matmul_flops_per_s"] = {d: matmul_rate(getattr(jnp, d)) for d in ("float32", "bfloat16")}
    out["peak_bytes_in_use"] = dev.memory_stats().get("peak_bytes_in_use")
  _write(out)
  print(json.dumps({k: v for k, v in out.items() if k not in ("fused", "agent")}, indent=1))
  failed = [r for r in out["fused"] + [out.get("variant_pack", {})] if "error" in r]
  if failed:
    print(f"{len(failed)} of {len(out['fused'])} cases failed (their rows say why)", flush=True)
    sys.exit(1)


def _write(out):
  if FLAGS.out:
    with open(FLAGS.out + ".tmp", "w") as f:
      json.dump(out, f, indent=2)
    os.replace(FLAGS.out + ".tmp", FLAGS.out)


if __name__ == "__main__":
  app.run(main)
