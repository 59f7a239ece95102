"""Seeds sharded over devices (adaptive_q/sharding.py), on CPU with 4 simulated devices.

XLA_FLAGS=--xla_force_host_platform_device_count=4 must be set before JAX starts, so every sharded
run is an `experiments.run` / `experiments.sweep` subprocess; the unsharded reference runs in
this process (one CPU device).

What is guaranteed, and so what is tested: everything a seed draws from its keys (the source of
every batch and its W, hence `online_fraction` and `conservative_weight`), the counters, the
record and checkpoint layouts are identical, over the whole run. The floats are not: XLA compiles
another program when the per-device seed axis is 1 instead of 4 (and for a shard_map'd module;
GCQL's CQL block, GCQLLearner._cql_gaps, then has another size), and its CPU reduction and fusion
code depends on the whole operand shape, so a seed's sums round differently. After ONE update
they agree within rounding (tests/rounding.py: seen up to 1e-6 of a leaf's largest entry);
training amplifies that, so the floats of a trained state are equal in distribution, not in
value, and no test compares them with a tolerance. Repeating the same sharded run is bitwise
identical (the resume test).
"""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest

from adaptive_q import runner
from adaptive_q.checkpoint import Checkpointer
from adaptive_q.config import make_config
from adaptive_q.data import generate_random, write_d4rl
from tests import in_process
from tests.rounding import assert_within_rounding
from tests.test_checkpoint import signal_after_records

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEEDS, DEVICES, LAST = 4, 4, 3  # online_steps / t_online = 3: records 0..3
# Pre-training is ONE update, so checkpoint 0 holds the state after one update (the reference
# runs checkpoint every LAST iterations, so they keep checkpoints 0 and LAST); batches mix online
# and offline rows from iteration 1 on (t_start=50 < the 100 rows collected), so W differs
# between seeds.
TINY = {"agent": dict(hidden_dims=(32, 32), cql_num_actions=4),
        "schedule": dict(t_initial=1, t_online=100, t_offline=20, online_steps=100 * LAST,
                         updates_per_call=1, eval_episodes=1),
        "replay": dict(batch_size=32, online_capacity=150, t_start=50)}
SHORT = {**TINY, "schedule": dict(TINY["schedule"], online_steps=100)}  # keeps checkpoint 0
ENV = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} "
                                  f"--xla_force_host_platform_device_count={DEVICES}",
       "JAX_PLATFORMS": "cpu"}
EXACT = ("iteration", "updates", "env_steps", "online_fraction", "conservative_weight")
TRAINING = ("critic_loss", "bellman_loss", "cql_penalty", "actor_loss", "alpha", "q_mean",
            "entropy")  # an update's metrics, of the state before it
def assert_one_update_close(got_dir, want_dir, rows=slice(None)):
  """Checkpoint 0 of two runs (`rows`: the learners of `want_dir` that `got_dir` holds): the
  learner state after one update within rounding, its counters and the loop key exact, and the
  collectors too when `got_dir` holds every learner (another process seeds its envs apart)."""
  got, want = (Checkpointer(os.path.join(d, "checkpoints")).load(0).arrays
               for d in (got_dir, want_dir))
  assert sorted(got) == sorted(want)
  for k, w in want.items():
    if k.startswith("state"):
      w = w[rows]
      assert got[k].dtype == w.dtype, k
      if np.issubdtype(w.dtype, np.floating):
        assert_within_rounding(got[k], w, err_msg=k)
        continue
    if k.startswith("state") or k == "key" or rows == slice(None):
      np.testing.assert_array_equal(got[k], w, err_msg=k)


def assert_same_draws(got, want, rows=slice(None)):
  """Records of two runs of the same seeds: layout, counters and draws exact; the training
  metrics of record 0 (one update) within rounding; no other float compared."""
  assert [sorted(r) for r in got] == [sorted(r) for r in want]
  for g, w in zip(got, want):
    for k in EXACT:
      assert g[k] == (w[k][rows] if isinstance(w[k], list) else w[k]), (k, g["iteration"])
  for k in TRAINING:
    assert_within_rounding(got[0][k], want[0][k][rows], err_msg=k)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
  path = tmp_path_factory.mktemp("data") / "hopper_tiny.hdf5"
  write_d4rl(path, generate_random("hopper", 2000, seed=0), {"task": "hopper_random"})
  return str(path)


def flag_args(workdir, dataset, *extra, num_seeds=SEEDS, overrides=TINY):
  values = {k: ",".join(map(str, v)) if isinstance(v, tuple) else v
            for section in overrides.values() for k, v in section.items()}
  return ["--config=hopper_random", "--profile=quick", "--seed=3", f"--num_seeds={num_seeds}",
          "--env_backend=gymnasium", f"--dataset_path={dataset}", f"--workdir={workdir}",
          "--noprogress", *(f"--{k}={v}" for k, v in values.items()), *extra]


def cli(module, *args, timeout=600):
  return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=ENV,
                        capture_output=True, text=True, timeout=timeout)


def metrics(workdir):
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [{k: v for k, v in json.loads(line).items() if k != "wall_time"} for line in f]


def final_arrays(workdir):
  return Checkpointer(os.path.join(workdir, "checkpoints")).load(LAST).arrays


def tiny_config(num_seeds=SEEDS, overrides=TINY, task="hopper_random"):
  return make_config(task, "gcql", "quick", seed=3, num_seeds=num_seeds, overrides=overrides)


def run_unsharded(workdir, dataset, **kwargs):
  runner.run(tiny_config(), workdir, profile="quick", env_backend="gymnasium",
             dataset_path=dataset, progress=False, num_devices=1, **kwargs)


@pytest.fixture(scope="module")
def unsharded(tiny_dataset, tmp_path_factory):
  """The reference: TINY's 4 seeds on this process's one CPU device; it keeps checkpoint 0 (the
  state after one update) beside checkpoint LAST."""
  workdir = str(tmp_path_factory.mktemp("unsharded") / "run")
  run_unsharded(workdir, tiny_dataset, checkpoint_every=LAST)
  return workdir


@pytest.fixture(scope="module")
def sharded(tiny_dataset, tmp_path_factory):
  """The same run through the CLI, its 4 seeds sharded over 4 devices (one each); it keeps
  checkpoints 0 and LAST too."""
  workdir = str(tmp_path_factory.mktemp("sharded") / "run")
  out = cli("experiments.run", *flag_args(workdir, tiny_dataset), f"--checkpoint_every={LAST}")
  assert out.returncode == 0, out.stderr
  return workdir


def test_sharded_run_matches_unsharded_per_seed(unsharded, sharded):
  saved = json.load(open(f"{sharded}/config.json"))
  assert saved["sharding"] == {"devices": 4, "processes": 1, "seeds_per_device": 1,
                               "first_seed": 0, "local_seeds": 4}
  assert json.load(open(f"{unsharded}/config.json"))["sharding"]["devices"] == 1
  assert saved["config"] == json.load(open(f"{unsharded}/config.json"))["config"]
  want = metrics(unsharded)
  assert len(want) == LAST + 1
  assert_same_draws(metrics(sharded), want)
  # W differs between seeds within a step, so the per-device CQL blocks differ from the 4-seed one
  weights = np.array(want[-1]["conservative_weight"])
  assert (weights > 0).all() and (weights < 1).all() and len(set(weights)) > 1
  assert_one_update_close(sharded, unsharded)
  a, b = final_arrays(sharded), final_arrays(unsharded)
  layout = lambda arrays: {k: (v.shape, v.dtype) for k, v in arrays.items()}
  assert layout(a) == layout(b)
  for k in b:  # the key and the counters; no float of a trained state (see the module doc)
    if not np.issubdtype(b[k].dtype, np.floating):
      np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_packed_runs_sharded_match_unsharded(tiny_dataset, tmp_path):
  """Two tasks' runs packed into one program, their 2 + 2 learners over the 4 devices: each run's
  draws exact, its first update within rounding, against the same pack on one device."""
  other = str(tmp_path / "hopper_medium.hdf5")
  write_d4rl(other, generate_random("hopper", 1500, seed=1), {"task": "hopper_medium"})
  tasks, paths = ("hopper_random", "hopper_medium"), (tiny_dataset, other)
  configs = [tiny_config(2, SHORT, t) for t in tasks]
  runner.run_packed(configs, [str(tmp_path / "one" / t) for t in tasks], paths, profile="quick",
                    env_backend="gymnasium", progress=False, num_devices=1)
  args = [a for a in flag_args(str(tmp_path / "four" / "{task}"), tiny_dataset, num_seeds=2,
                               overrides=SHORT)
          if not a.startswith(("--config=", "--dataset_path="))]
  out = cli("experiments.run", *args, f"--config={','.join(tasks)}",
            *(f"--dataset_path={p}" for p in paths))
  assert out.returncode == 0, out.stderr
  for k, t in enumerate(tasks):
    saved = json.load(open(tmp_path / "four" / t / "config.json"))
    assert saved["sharding"]["devices"] == 4 and saved["pack"]["learners"] == [2 * k, 2 * k + 2]
    assert_same_draws(metrics(tmp_path / "four" / t), metrics(tmp_path / "one" / t))
    assert_one_update_close(tmp_path / "four" / t, tmp_path / "one" / t)


def test_num_seeds_must_be_a_multiple_of_the_devices(tiny_dataset, tmp_path):
  out = cli("experiments.run", *flag_args(str(tmp_path / "run"), tiny_dataset, num_seeds=6))
  assert out.returncode != 0
  assert ("num_seeds=6 is not a multiple of the 4 cpu devices the seeds are sharded over; use "
          "--num_seeds=8 (or 4), or shard over fewer devices with --num_devices=3") in out.stderr
  assert not os.path.exists(tmp_path / "run")


def test_sigkilled_sharded_run_resumes_bit_exactly(tiny_dataset, sharded, tmp_path):
  workdir = str(tmp_path / "run")
  args = [sys.executable, "-m", "experiments.run", *flag_args(workdir, tiny_dataset)]
  rc, _ = signal_after_records(args, os.path.join(workdir, "metrics.jsonl"), signal.SIGKILL, 2,
                               env=ENV)
  assert rc == -signal.SIGKILL
  assert not os.path.exists(f"{workdir}/summary.json") and len(metrics(workdir)) < LAST + 1
  out = cli("experiments.run", *flag_args(workdir, tiny_dataset))
  assert out.returncode == 0, out.stderr
  assert metrics(workdir) == metrics(sharded)
  a, b = final_arrays(workdir), final_arrays(sharded)
  assert sorted(a) == sorted(b)
  for k in b:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  assert len(json.load(open(f"{workdir}/config.json"))["resumes"]) == 1


def test_sweep_writes_one_run_directory_per_point(tiny_dataset, sharded, tmp_path):
  root = str(tmp_path / "sweep")
  args = [a for a in flag_args(root, tiny_dataset) if not a.startswith("--num_seeds")]
  out = cli("experiments.sweep", *args, "--sweep=online_prob=0.5,0.2", f"--seeds={SEEDS}")
  assert out.returncode == 0, out.stderr
  index = json.load(open(f"{root}/sweep.json"))
  assert index["sweep"] == {"online_prob": ["0.5", "0.2"]}
  assert [p["workdir"] for p in index["points"]] == ["online_prob=0.5", "online_prob=0.2"]
  assert [p["status"] for p in index["points"]] == ["finished", "finished"]
  single = sorted(os.listdir(sharded))
  for p, prob in zip(index["points"], (0.5, 0.2)):
    workdir = os.path.join(root, p["workdir"])
    assert sorted(os.listdir(workdir)) == single  # config.json, metrics.jsonl, summary.json, ...
    saved = json.load(open(f"{workdir}/config.json"))
    assert saved["config"]["replay"]["online_prob"] == prob and saved["config"]["num_seeds"] == SEEDS
    summary = json.load(open(f"{workdir}/summary.json"))
    assert summary["evaluations"] == LAST + 1
    assert p["final_normalized_score"] == summary["final_normalized_score"]["mean"]
  # the point with experiments.run's values is that run, bit for bit
  assert metrics(f"{root}/online_prob=0.5") == metrics(sharded)
  assert metrics(f"{root}/online_prob=0.2") != metrics(sharded)
  assert in_process.main("sweep", *args, "--sweep=online_prob=0.5,0.2",
                         f"--seeds={SEEDS}") == 0  # run again, here
  statuses = [p["status"] for p in json.load(open(f"{root}/sweep.json"))["points"]]
  assert statuses == ["done before", "done before"]


def test_sweep_rejects_unknown_names_and_bad_points(tiny_dataset, tmp_path, capsys):
  """What the sweep checks before any point runs (in this process: no device needed)."""
  from absl import app
  root = str(tmp_path / "sweep")
  with pytest.raises(app.UsageError, match="not a flag of experiments.run"):
    in_process.main("sweep", *flag_args(root, tiny_dataset), "--sweep=online_probability=0.1")
  assert in_process.main("sweep", *flag_args(root, tiny_dataset),
                         "--sweep=online_prob=0.5,1.5") != 0
  assert ("sweep point online_prob=1.5: invalid config: online_prob=1.5 must be in [0, 1]"
          in capsys.readouterr().err)
  assert not os.path.exists(f"{root}/online_prob=0.5")  # nothing ran


def free_port():
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def test_two_processes_split_the_seeds(tiny_dataset, sharded, tmp_path):
  """jax.distributed on one machine: 2 processes x 2 CPU devices (gloo stands in for NCCL).
  Process p runs global seeds [2p, 2p + 2), each with the keys of its global index, and writes
  <workdir>/process_<p>. Its host envs are seeded from (seed, p), so episodes (hence the online
  rows) differ from the one-process run; what the keys decide does not: the draws, and the
  parameters and first update (pre-training: dataset and keys only)."""
  workdir, port = str(tmp_path / "run"), free_port()
  args = flag_args(workdir, tiny_dataset, overrides=SHORT)
  procs = [subprocess.Popen(
      [sys.executable, "-m", "experiments.run", *args], cwd=REPO, stdout=subprocess.PIPE,
      stderr=subprocess.PIPE, text=True,
      env={**ENV, "XLA_FLAGS": ENV["XLA_FLAGS"].replace(f"count={DEVICES}", "count=2"),
           "JAX_CPU_COLLECTIVES_IMPLEMENTATION": "gloo", "JAX_NUM_PROCESSES": "2",
           "JAX_COORDINATOR_ADDRESS": f"localhost:{port}", "JAX_PROCESS_ID": str(p)})
      for p in range(2)]
  outs = [proc.communicate(timeout=600) for proc in procs]
  assert [proc.returncode for proc in procs] == [0, 0], [err[-2000:] for _, err in outs]
  assert sorted(os.listdir(workdir)) == ["process_0", "process_1"]
  one = metrics(sharded)
  for p in range(2):
    run = os.path.join(workdir, f"process_{p}")
    saved = json.load(open(f"{run}/config.json"))
    assert saved["sharding"] == {"devices": 4, "processes": 2, "seeds_per_device": 1,
                                 "first_seed": 2 * p, "local_seeds": 2}
    mine = slice(2 * p, 2 * p + 2)
    records = metrics(run)
    assert [r["iteration"] for r in records] == [0, 1]
    assert_same_draws(records, one[:2], mine)
    assert_one_update_close(run, sharded, mine)
    assert len(json.load(open(f"{run}/summary.json"))["final_normalized_score"]["per_seed"]) == 2


def test_sharded_run_resumes_on_another_device_count(tiny_dataset, sharded, unsharded, tmp_path):
  """A 4-device run's checkpoint continues on this process's one device (on the program of
  `unsharded`)."""
  workdir = str(tmp_path / "run")
  shutil.copytree(sharded, workdir)
  os.remove(f"{workdir}/summary.json")
  shutil.rmtree(f"{workdir}/checkpoints/iter_{LAST:06d}")  # checkpoint 0 is left: resume from it
  run_unsharded(workdir, tiny_dataset)
  resumes = json.load(open(f"{workdir}/config.json"))["resumes"]
  assert [(r["iteration"], r["devices"]) for r in resumes] == [(0, 1)]
  got, want = metrics(workdir), metrics(sharded)
  assert got[:1] == want[:1]  # the record written before the checkpoint
  assert_same_draws(got, want)  # iterations 1..LAST trained on another program: draws only


def test_multi_process_detection(monkeypatch):
  from adaptive_q.sharding import _multi_process_env
  for name in ("JAX_COORDINATOR_ADDRESS", "OMPI_COMM_WORLD_SIZE", "SLURM_NTASKS", "SLURM_JOB_ID",
               "SLURM_STEP_NODELIST", "SLURM_PROCID", "SLURM_LOCALID", "SLURM_STEP_NUM_TASKS"):
    monkeypatch.delenv(name, raising=False)
  assert _multi_process_env() is None
  monkeypatch.setenv("SLURM_NTASKS", "8")  # a many-task allocation, but not inside srun
  assert _multi_process_env() is None
  for name, value in (("SLURM_JOB_ID", "7"), ("SLURM_STEP_NODELIST", "node[1-2]"),
                      ("SLURM_PROCID", "0"), ("SLURM_LOCALID", "0"), ("SLURM_STEP_NUM_TASKS", "1")):
    monkeypatch.setenv(name, value)
  assert _multi_process_env() is None  # a one-task step
  monkeypatch.setenv("SLURM_STEP_NUM_TASKS", "16")
  assert _multi_process_env() == "SLURM_STEP_NUM_TASKS"
  monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "host0:1234")
  assert _multi_process_env() == "JAX_COORDINATOR_ADDRESS"
