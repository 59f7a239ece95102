"""The lease's CPU-side pieces (issue 30): the wheel list device.sh setup checks, a dataset built
once however many processes ask for it, the chain's per-campaign arguments, the update-code
hash. The whole chain is rehearsed by `bash experiments/lease.sh rehearse` (.ci/run)."""
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tarfile
import threading
import time

import pytest

from adaptive_q.data import registry
from experiments.lease import chain_args
from experiments.campaign.spec import load_campaign

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WHEELS = os.path.join(REPO, "experiments", "lease", "wheels.txt")


def wheel_specs(path=WHEELS):
  return [l.strip() for l in open(path) if l.strip() and not l.startswith("#")]


def test_the_wheel_list_has_what_gymnasiums_mujoco_envs_import():
  """gymnasium/envs/mujoco/mujoco_rendering.py imports glfw, imageio and packaging at module
  level (the 2026-12-24 lease lacked glfw); MJX's list adds what MJX alone imports (trimesh);
  every line pins one version."""
  names = {s.split("==")[0] for s in wheel_specs()}
  assert {"glfw", "imageio", "packaging", "mujoco", "mujoco-core", "gymnasium"} <= names
  assert not {"pyopengl", "trimesh", "mujoco-studio"} & names  # 4.0 MB that nothing here imports
  assert [s.split("==")[0] for s in wheel_specs(WHEELS.replace("wheels.txt", "wheels_mjx.txt"))] == [
      "mujoco-mjx", "trimesh"]
  assert all(s.count("==") == 1 for s in wheel_specs())


def test_setup_names_a_listed_wheel_missing_from_whl(tmp_path):
  """device.sh setup checks every listed wheel is carried before installing anything: one line
  naming the first missing one and the command that downloads it, exit 1, nothing installed."""
  whl = tmp_path / "whl"
  whl.mkdir()
  for spec in wheel_specs():
    name, version = spec.split("==")
    if name != "glfw":  # as on 2026-12-24
      (whl / f"{name.replace('-', '_')}-{version}-py3-none-any.whl").write_bytes(b"")
  out = subprocess.run(["bash", "experiments/device.sh", "setup"], cwd=REPO, capture_output=True,
                       text=True, env=dict(os.environ, LEASE_WHL=str(whl),
                                           AQ_SITE=str(tmp_path / "site"),
                                           AQ_JOBS=str(tmp_path / "jobs")))
  assert out.returncode == 1
  assert out.stderr.strip() == (
      f"device.sh setup: no wheel of glfw==2.11.1 in {whl}/ (listed in "
      "experiments/lease/wheels.txt); run `bash experiments/lease.sh wheels` and carry " f"{whl}")
  assert not (tmp_path / "site").exists()


def test_a_missing_dataset_is_built_once_for_two_processes(tmp_path, monkeypatch):
  """A lease's dataset builder and a campaign job ask for one missing file at once: one builds
  it, the other waits for it and reads it (before the lock, both generated it)."""
  monkeypatch.setenv("ADAPTIVE_Q_DATA", str(tmp_path))
  builds, real = [], registry.generate.generate_random

  def slow(*args, **kwargs):
    builds.append(threading.get_ident())
    time.sleep(0.5)  # long enough for the other thread to find the file missing
    return real(*args, **kwargs)

  monkeypatch.setattr(registry.generate, "generate_random", slow)
  paths = []
  threads = [threading.Thread(target=lambda: paths.append(
      registry.get_dataset("hopper_random", 300, progress=False))) for _ in range(2)]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  assert len(builds) == 1
  assert paths == [tmp_path / "hopper_random-n300-v0aq.hdf5"] * 2
  assert registry.num_rows(paths[0]) == 300
  assert os.listdir(tmp_path) == ["hopper_random-n300-v0aq.hdf5"]  # no lock file left


def test_chain_args_datasets_and_toy_runs(tmp_path):
  """The chain's datasets stage builds each task a job builds, at the campaign's profile; its
  smoke runs one toy experiments.run per column on the ROWS-row file, the toy schedule last."""
  c = load_campaign(os.path.join(REPO, "experiments", "lease", "rehearsal_campaign.py"))
  assert chain_args.dataset_tasks(c) == ["hopper_random quick"]
  runs = chain_args.smoke_runs(c, "/o", 2000)
  assert len(runs) == 2 and all(r.startswith("python3 -m experiments.run --config=hopper_random")
                                for r in runs)
  assert "--workdir=/o/hopper_random_gcql_long" in runs[1]
  assert runs[1].index("--online_steps=10000") < runs[1].index("--online_steps=200")
  assert f"--dataset_path={registry.dataset_path('hopper_random', 2000)}" in runs[0]
  assert chain_args.dataset_tasks(load_campaign("table1_random")) == [
      "hopper_random paper", "walker2d_random paper", "halfcheetah_random paper"]


@pytest.mark.parametrize("script", ["experiments/baseline.sh", "experiments/device.sh",
                                    "experiments/lease.sh", "experiments/lease/chain.sh",
                                    "experiments/lease/rehearse.sh",
                                    "experiments/lease/update_hash.sh",
                                    "experiments/lease_profile.sh", ".ci/run"])
def test_the_shell_scripts_parse(script):
  """bash -n: a quoting slip in a late stage would otherwise surface only when a lease reaches
  it (the rehearsal reaches the campaign stage after two minutes)."""
  out = subprocess.run(["bash", "-n", script], cwd=REPO, capture_output=True, text=True)
  assert out.returncode == 0, out.stderr


def test_faster_needs_every_program_of_the_flagged_bench_faster_by_the_ratio(tmp_path):
  """chain_args.faster: the campaign adopts BENCH_XLA_FLAGS only when every program timed with
  them beat the bench's current row of the same program by RATIO (a base row, a failed row or
  a missing one is no evidence)."""
  def bench(path, rows):
    path.write_text(json.dumps({"fused": [
        {"algo": a, "compute_dtype": "float32", "num_seeds": 2, "updates_per_s_total": r,
         "code": code} for a, r, code in rows]}))
    return str(path)
  plain = bench(tmp_path / "b.json", [("cql", 1000.0, "current"), ("redq", 4000.0, "current"),
                                      ("redq", 1.0, "base")])
  fast = bench(tmp_path / "x.json", [("cql", 1100.0, "current"), ("redq", 4400.0, "current")])
  ok, lines = chain_args.faster(plain, fast, 1.05)
  assert ok and lines == ["cql float32 x2: 1,100 updates/s with the flags, 1,000 without (1.100x)",
                          "redq float32 x2: 4,400 updates/s with the flags, 4,000 without (1.100x)"]
  assert not chain_args.faster(plain, fast, 1.2)[0]
  one_slow = bench(tmp_path / "y.json", [("cql", 1100.0, "current"), ("redq", 4100.0, "current")])
  assert not chain_args.faster(plain, one_slow, 1.05)[0]
  unmatched = bench(tmp_path / "z.json", [("gcql", 9e9, "current")])
  assert not chain_args.faster(plain, unmatched, 1.05)[0]
  out = subprocess.run([sys.executable, "-m", "experiments.lease.chain_args", "faster", plain,
                        one_slow, "1.05"], cwd=REPO, capture_output=True, text=True)
  assert out.returncode == 1 and "4,100 updates/s with the flags" in out.stdout


def test_update_hash_follows_the_update_code(tmp_path):
  """The hash changes with any file the step is built from, and only with those."""
  tree = tmp_path / "repo"
  for d in ("adaptive_q/agents", "adaptive_q/kernels", "experiments/lease"):
    os.makedirs(tree / d)
  for f in ("adaptive_q/agents/gcql.py", "adaptive_q/agents/cql.py", "adaptive_q/networks.py",
            "adaptive_q/losses.py", "adaptive_q/loop.py", "adaptive_q/kernels/fused_mlp.py",
            "adaptive_q/config.py",
            "experiments/lease/update_hash.sh"):
    shutil.copy(os.path.join(REPO, f), tree / f)
  hash_of = lambda: subprocess.run(["bash", "experiments/lease/update_hash.sh"], cwd=tree,
                                   capture_output=True, text=True, check=True).stdout.strip()
  first = hash_of()
  step = ["agents/gcql.py", "agents/cql.py", "networks.py", "losses.py", "loop.py",
          "kernels/fused_mlp.py"]
  assert first == hashlib.sha256(b"".join(
      (tree / "adaptive_q" / f).read_bytes() for f in step)).hexdigest()
  with open(tree / "adaptive_q" / "config.py", "a") as f:
    f.write("\n")
  assert hash_of() == first
  with open(tree / "adaptive_q" / "kernels" / "fused_mlp.py", "a") as f:
    f.write("\n")
  assert hash_of() != first


def test_poll_prints_the_gpu_busy_share_and_packs_env(tmp_path):
  """A poll's GPU-busy share is the mean of nvidia-smi's utilization samples (percent, one a
  line) x the seconds since `start`; measured.tgz holds env/ (the machine's packages)."""
  jobs, out = tmp_path / "aq", tmp_path / "out"
  (jobs / "env").mkdir(parents=True)
  out.mkdir()
  (jobs / "env" / "t0").write_text(f"{int(time.time()) - 1000}\n")
  (jobs / "env" / "gpu_util.csv").write_text("100\n50\n0\n90\n")  # mean 60%
  (jobs / "env" / "pip_list.txt").write_text("jax 0.11.2\n")
  (jobs / "chain").mkdir()
  (jobs / "chain" / "log").write_text("chain done\n")
  (jobs / "chain" / "rc").write_text("0\n")
  run = subprocess.run(["bash", "experiments/lease.sh", "poll", "0"], cwd=REPO, text=True,
                       capture_output=True, env=dict(os.environ, AQ_JOBS=str(jobs), OUT=str(out)))
  assert run.returncode == 0, run.stderr
  busy = next(l for l in run.stdout.splitlines() if l.startswith("GPU busy"))
  held = int(busy.split(" of ")[1].split()[0])
  assert 1000 <= held < 1100
  assert busy == f"GPU busy: 60% of {held} s held ({0.6 * held:.0f} GPU-s; 4 samples)"
  with tarfile.open(out / "measured.tgz") as tar:
    assert {"env/pip_list.txt", "chain/log"} <= set(tar.getnames())


def test_the_host_envs_and_the_datasets_need_no_mjx():
  """The chain's jobs and dataset builds step the host Gymnasium envs, and a lease carries no
  MJX wheel (wheels_mjx.txt): with `mujoco.mjx` unimportable, a dataset's env is made and
  stepped (the first lease of wheels without MJX failed here: local_envs took Gymnasium's asset
  folder from mjx_env, which imports mjx)."""
  code = ("import sys; sys.modules['mujoco.mjx'] = None\n"
          "import numpy as np, adaptive_q.runner, adaptive_q.data.generate\n"
          "from adaptive_q import envs\n"
          "from adaptive_q.envs.local_envs import make_gym_env\n"
          "env = make_gym_env('hopper'); env.reset(seed=0)\n"
          "print(env.step(np.zeros(3, np.float32))[1] != 0, sys.modules['mujoco.mjx'] is not None)\n")
  out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.split() == ["True", "False"], out.stdout
