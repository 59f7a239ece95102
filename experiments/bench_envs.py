"""Environment benchmark: MJX throughput and fidelity, backend timings, native MuJoCo.

  python -m experiments.bench_envs --out=FILE.json [--envs=hopper,...] [--batches=1,16]
      [--solvers=default,4/8,1/4] [--parts=mjx,fidelity,backends,native]
      [--backends=mjx,gymnasium,pool] [--backend_seeds=1,5] [--workers=2,4,8]
      [--scan_steps=200] [--quick]

Per env, on whatever device JAX has:
- mjx: env steps/s of `MJXEnv` at each batch size (uniform random actions, auto-reset, one
  jitted lax.scan of --scan_steps steps, timed after a warm-up call with block_until_ready),
  plus the compile time, for each solver setting (default = Gymnasium's 100 / 50 iterations /
  line-search iterations, 4 / 8, 1 / 4);
- fidelity: for each solver setting, max and median |d qvel| of one MJX step from each of 200
  states of a C MuJoCo trajectory (Gymnasium's solver, random actions), i.e. one-step error
  resynced to C MuJoCo (open-loop errors are dominated by chaos: see tests/test_envs.py);
- backends: at each pack size S of --backend_seeds, wall time of one 1000-step collection
  chunk (S envs) and of a 10-episode-per-seed evaluation (S*10 envs), timed on the second call,
  for MJXBackend (4 / 8; its compile time reported separately), GymnasiumBackend (sequential)
  and "pool<W>", GymnasiumBackend(num_workers=W) for each W of --workers (its start time,
  worker start-up and first reset, reported separately), with a 2x256 MLP tanh policy (random
  weights);
- native: C MuJoCo env steps/s on one thread, with an mj_step loop and with mujoco.rollout.

XLA flags: on a GPU host (/dev/nvidia0 exists) `--xla_gpu_triton_gemm_any=true` is appended
to XLA_FLAGS before JAX starts (MJX's tuning guide: up to ~30% on NVIDIA GPUs); nothing is set
on CPU. The flags in effect are recorded in the JSON.
"""
from __future__ import annotations

import os

if os.path.exists("/dev/nvidia0"):  # must happen before JAX initializes its backends
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                             + " --xla_gpu_triton_gemm_any=true").strip()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from typing import Callable  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import rollout as mj_rollout  # noqa: E402

from adaptive_q.envs import GymnasiumBackend  # noqa: E402
from adaptive_q.envs.tasks import ENVS  # noqa: E402
from adaptive_q.networks import numpy_mlp  # noqa: E402
from adaptive_q.runner import git_commit  # noqa: E402

SOLVERS = {"default": (100, 50), "4/8": (4, 8), "1/4": (1, 4)}


@dataclasses.dataclass(frozen=True)
class MLPPolicy:
  """A 2x256 ReLU MLP with tanh-squashed Gaussian actions, per seed (Policy protocol)."""

  def act_numpy(self, params, obs, rng, deterministic):
    x = numpy_mlp(params, obs)
    if not deterministic:
      x = x + 0.3 * rng.standard_normal(x.shape).astype(np.float32)
    return np.tanh(x)

  def act_jax(self, params, obs, key, deterministic):
    x = obs
    for i in range(len(params)):
      w, b = params[f"Dense_{i}"]["kernel"], params[f"Dense_{i}"]["bias"]
      x = jnp.einsum("snd,sdh->snh", x, w) + b[:, None]
      x = jax.nn.relu(x) if i < len(params) - 1 else x
    if not deterministic:
      x = x + 0.3 * jax.random.normal(key, x.shape)
    return jnp.tanh(x)


def _mjx():
  """(mjx_backend, mjx_env), imported on first use: the host backends' timings run where
  mujoco.mjx is not installed (a lease carries no MJX wheel, BUILD.md)."""
  from adaptive_q.envs import mjx_backend, mjx_env
  return mjx_backend, mjx_env


def mlp_params(obs_dim: int, act_dim: int, num_seeds: int, seed: int = 0):
  """Random float32 MLP weights with a leading seed axis."""
  rng = np.random.default_rng(seed)
  dims = [obs_dim, 256, 256, act_dim]
  return {f"Dense_{n}": {"kernel": rng.normal(0, 1 / np.sqrt(i), (num_seeds, i, o)).astype(np.float32),
                        "bias": np.zeros((num_seeds, o), np.float32)}
          for n, (i, o) in enumerate(zip(dims[:-1], dims[1:]))}


@functools.partial(jax.jit, static_argnums=(0, 1))
def _random_steps(env, num_steps, state, key):
  """`num_steps` uniform-random, auto-resetting steps of a batch; returns the reward sum."""
  act = _mjx()[0].uniform_act_fn(env.spec.act_dim)

  def body(carry, k):
    state, total = carry
    stepped, state = _mjx()[0].autoreset_step(env, state, act(state.obs, k))
    return (state, total + stepped.reward.sum()), None
  return jax.lax.scan(body, (state, 0.0), jax.random.split(key, num_steps))[0][1]


def bench_mjx(name: str, solver: str, batch: int, num_steps: int) -> dict:
  """Compile time and env steps/s of a jitted random-action scan at one batch size."""
  env = _mjx()[1].MJXEnv(name, *SOLVERS[solver])
  key = jax.random.PRNGKey(0)
  state = _mjx()[0].reset_batch(env, batch, key)
  start = time.perf_counter()
  compiled = _random_steps.lower(env, num_steps, state, key).compile()
  compile_s = time.perf_counter() - start
  compiled(state, key).block_until_ready()  # warm-up
  start = time.perf_counter()
  compiled(state, jax.random.PRNGKey(1)).block_until_ready()
  run_s = time.perf_counter() - start
  return {"compile_s": compile_s, "run_s": run_s, "steps_per_s": batch * num_steps / run_s}


def c_trajectory(name: str, num_steps: int, seed: int = 0):
  """States before each step and actions of a C MuJoCo (Gymnasium solver) random rollout,
  restarted from qpos0 whenever the hopper / walker leaves its healthy z range."""
  cfg = ENVS[name]
  model = _mjx()[1].load_model(name, *SOLVERS["default"])
  data = mujoco.MjData(model)
  rng = np.random.default_rng(seed)
  qpos, qvel, actions = [], [], rng.uniform(-1, 1, (num_steps, model.nu))
  for action in actions:
    qpos.append(data.qpos.copy())
    qvel.append(data.qvel.copy())
    data.ctrl[:] = action
    mujoco.mj_step(model, data, nstep=cfg.frame_skip)
    if cfg.healthy_z_range is not None and not cfg.healthy_z_range[0] < data.qpos[1]:
      mujoco.mj_resetData(model, data)
  return np.array(qpos), np.array(qvel), actions, model


def bench_fidelity(name: str, solver: str, num_steps: int = 200) -> dict:
  """One-step |d qvel| of MJX (this solver setting) against C MuJoCo (Gymnasium's solver)."""
  qpos, qvel, actions, model = c_trajectory(name, num_steps)
  data = mujoco.MjData(model)
  ref = []
  for q, v, a in zip(qpos, qvel, actions):
    mujoco.mj_resetData(model, data)
    data.qpos[:], data.qvel[:], data.ctrl[:] = q, v, a
    mujoco.mj_step(model, data, nstep=ENVS[name].frame_skip)
    ref.append(data.qvel.copy())
  env = _mjx()[1].MJXEnv(name, *SOLVERS[solver])
  step = jax.jit(jax.vmap(lambda q, v, a: env.step(env.reset_to(q, v), a).data.qvel))
  err = np.abs(np.asarray(step(qpos, qvel, actions)) - np.array(ref)).max(1)
  return {"max_dqvel": float(err.max()), "median_dqvel": float(np.median(err))}


def _timed(fn) -> float:
  start = time.perf_counter()
  jax.block_until_ready(fn())
  return time.perf_counter() - start


def backend_makers(name: str, backends: list[str], workers: list[int]) -> dict:
  """{label: constructor} of the backends to time: mjx, gymnasium, pool<W> for each W."""
  makers = {"mjx": lambda: _mjx()[0].MJXBackend(name), "gymnasium": lambda: GymnasiumBackend(name)}
  unknown = set(backends) - set(makers) - {"pool"}
  if unknown:
    raise ValueError(f"unknown --backends {sorted(unknown)}; choose from mjx, gymnasium, pool")
  out = {label: makers[label] for label in backends if label != "pool"}
  if "pool" in backends:
    out.update({f"pool{w}": functools.partial(GymnasiumBackend, name, num_workers=w)
                for w in workers})
  return out


def bench_backends(name: str, backends: list[str], seeds: list[int], workers: list[int],
                   eval_episodes: int = 10, collect_steps: int = 1000, out: dict | None = None,
                   measured: Callable[[], None] = lambda: None) -> dict:
  """Wall time of a collection chunk and of an evaluation at each pack size, per backend, into
  `out` (returned); `measured()` after each backend and pack size (main writes the file)."""
  out = {} if out is None else out
  for label, make in backend_makers(name, backends, workers).items():
    start = time.perf_counter()
    backend = make()
    if label.startswith("pool"):  # worker start-up, and the envs' first creation and reset
      backend.init_collectors(max(seeds), 0)
      out[f"{label}_start_s"] = time.perf_counter() - start
    policy, spec = MLPPolicy(), backend.spec
    for num_seeds in seeds:
      params = mlp_params(spec.obs_dim, spec.act_dim, num_seeds)
      collectors = backend.init_collectors(num_seeds, 0)
      first = _timed(lambda: backend.collect(policy, params, collectors, collect_steps))
      second = _timed(lambda: backend.collect(policy, params, collectors, collect_steps))
      out[f"{label}_collect_S{num_seeds}_s"] = second
      out[f"{label}_collect_S{num_seeds}_steps_per_s"] = num_seeds * collect_steps / second
      if label == "mjx":
        out[f"mjx_collect_S{num_seeds}_compile_s"] = first - second
      first = _timed(lambda: backend.evaluate(policy, params, eval_episodes, 0))
      second = _timed(lambda: backend.evaluate(policy, params, eval_episodes, 0))
      key = f"{label}_eval_S{num_seeds}x{eval_episodes}"
      out[f"{key}_s"] = second
      if label == "mjx":
        out[f"{key}_compile_s"] = first - second
      else:  # env steps actually taken (each eval env's TimeLimit counter)
        out[f"{key}_steps_per_s"] = sum(backend._eval_envs.states()[2]) / second
      measured()
    if label.startswith("pool"):
      backend.close()
  return out


def bench_native(name: str, num_steps: int) -> dict:
  """Single-thread C MuJoCo env steps/s: an mj_step loop and mujoco.rollout."""
  frame_skip = ENVS[name].frame_skip
  model = _mjx()[1].load_model(name, *SOLVERS["default"])
  data = mujoco.MjData(model)
  actions = np.random.default_rng(0).uniform(-1, 1, (num_steps, model.nu))
  start = time.perf_counter()
  for action in actions:
    data.ctrl[:] = action
    mujoco.mj_step(model, data, nstep=frame_skip)
  loop_s = time.perf_counter() - start
  mujoco.mj_resetData(model, data)
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  state0 = np.empty(mujoco.mj_stateSize(model, spec))
  mujoco.mj_getState(model, data, state0, spec)
  control = np.repeat(actions, frame_skip, axis=0)[None]
  start = time.perf_counter()
  mj_rollout.rollout(model, data, state0[None], control)
  rollout_s = time.perf_counter() - start
  return {"mj_step_steps_per_s": num_steps / loop_s, "rollout_steps_per_s": num_steps / rollout_s}


def _ints(text: str) -> list[int]:
  return [int(v) for v in text.split(",")]


def parse_args(argv=None) -> argparse.Namespace:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--out", required=True, help="JSON output path")
  parser.add_argument("--envs", default="hopper,walker2d,halfcheetah")
  parser.add_argument("--batches", default="1,16,256,4096")
  parser.add_argument("--solvers", default=",".join(SOLVERS))
  parser.add_argument("--parts", default="mjx,fidelity,backends,native")
  parser.add_argument("--backends", default="mjx,gymnasium,pool", help="for --parts=backends")
  parser.add_argument("--backend_seeds", default="1,5",
                      help="pack sizes S (learners) for --parts=backends")
  parser.add_argument("--workers", default="2,4,8",
                      help="worker processes of each timed pool (--backends=...,pool)")
  parser.add_argument("--scan_steps", type=int, default=200, help="steps per timed MJX scan")
  parser.add_argument("--native_steps", type=int, default=5000)
  parser.add_argument("--quick", action="store_true",
                      help="CPU smoke run: halfcheetah, batch 1, 4/8, 20 steps, no backends")
  args = parser.parse_args(argv)
  if args.quick:
    args.envs, args.batches, args.solvers = "halfcheetah", "1", "4/8"
    args.parts, args.scan_steps, args.native_steps = "mjx,fidelity,native", 20, 500
  return args


def main(argv=None):
  argv = sys.argv[1:] if argv is None else argv
  args = parse_args(argv)
  parts = set(args.parts.split(","))
  results = {"command": " ".join(["python -m experiments.bench_envs", *argv]),
             "commit": git_commit(), "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
             "cpus": os.cpu_count(), "loadavg_1_5_15min": os.getloadavg(),
             "device": str(jax.devices()[0]), "backend": jax.default_backend(),
             "xla_flags": os.environ.get("XLA_FLAGS", ""), "jax": jax.__version__,
             "mujoco": mujoco.__version__, "args": vars(args), "envs": {}}
  rows = []

  def write():  # after each measurement, so a run cut short keeps what it measured; whole:
    with open(args.out + ".tmp", "w") as f:  # a write cut short leaves the previous file
      json.dump(results, f, indent=1)
    os.replace(args.out + ".tmp", args.out)

  for name in args.envs.split(","):
    res = results["envs"][name] = {}
    for solver in args.solvers.split(","):
      if "mjx" in parts:
        for batch in map(int, args.batches.split(",")):
          r = res[f"mjx_{solver}_B{batch}"] = bench_mjx(name, solver, batch, args.scan_steps)
          rows.append((name, f"mjx {solver} B={batch}", f"{r['steps_per_s']:.0f} steps/s",
                       f"compile {r['compile_s']:.1f}s"))
      if "fidelity" in parts:
        r = res[f"fidelity_{solver}"] = bench_fidelity(name, solver)
        rows.append((name, f"fidelity {solver}", f"max|dqvel| {r['max_dqvel']:.1e}",
                     f"median {r['median_dqvel']:.1e}"))
    if "backends" in parts:
      res["backends"] = {}
      bench_backends(name, args.backends.split(","), _ints(args.backend_seeds),
                     _ints(args.workers), out=res["backends"], measured=write)
      rows += [(name, k, f"{v:.3g}", "") for k, v in res["backends"].items()]
    if "native" in parts:
      res["native"] = bench_native(name, args.native_steps)
      rows += [(name, k, f"{v:.0f}", "") for k, v in res["native"].items()]
    write()
  print(f"device: {results['device']}  XLA_FLAGS={results['xla_flags']!r}")
  for row in rows:
    print("{:<12} {:<34} {:<24} {}".format(*row))


if __name__ == "__main__":
  main()
