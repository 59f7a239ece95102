"""End to end: the quick profile through experiments.run, and the files it writes."""
import json
import subprocess
import sys

import numpy as np
import pytest

from adaptive_q.config import ALGOS, make_config
from adaptive_q.data import generate_random, normalized_score, write_d4rl
from adaptive_q.records import ResultsExist
from adaptive_q import runner


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
  path = tmp_path_factory.mktemp("data") / "hopper_tiny.hdf5"
  write_d4rl(path, generate_random("hopper", 3000, seed=0), {"task": "hopper_random"})
  return str(path)


QUICK = {"schedule": dict(t_initial=100, t_online=100, t_offline=100, online_steps=300,
                          updates_per_call=50, eval_episodes=2),
         "replay": dict(online_capacity=150, t_start=100)}


def test_quick_profile_writes_consistent_metrics(tiny_dataset, tmp_path):
  config = make_config("hopper_random", "gcql", "quick", seed=3, num_seeds=2, overrides=QUICK)
  workdir = str(tmp_path / "run")
  summary = runner.run(config, workdir, profile="quick", env_backend="gymnasium",
                       dataset_path=tiny_dataset, progress=False)
  records = [json.loads(line) for line in open(f"{workdir}/metrics.jsonl")]
  assert [r["iteration"] for r in records] == [0, 1, 2, 3]
  assert [r["env_steps"] for r in records] == [0, 100, 200, 300]
  assert [r["updates"] for r in records] == [100, 200, 300, 400]
  for r in records:
    assert len(r["eval_return"]) == 2
    np.testing.assert_allclose(r["normalized_score"],
                               normalized_score("hopper", np.array(r["eval_return"])), rtol=1e-6)
    np.testing.assert_allclose(r["critic_loss"], np.add(r["bellman_loss"], r["cql_penalty"]), rtol=1e-5)
  # T_s = 100: online batches appear only once more than 100 online steps were stored
  assert records[0]["online_fraction"] == [0.0, 0.0] and records[1]["online_fraction"] == [0.0, 0.0]
  assert all(0.0 < f < 1.0 for r in records[2:] for f in r["online_fraction"])
  scores = np.array([r["normalized_score"] for r in records])
  np.testing.assert_allclose(summary["max_normalized_score"]["per_seed"], scores.max(0))
  np.testing.assert_allclose(summary["final_normalized_score"]["per_seed"], scores[-1])
  saved = json.load(open(f"{workdir}/config.json"))
  assert saved["config"]["num_seeds"] == 2 and saved["dataset"]["rows"] > 0
  assert len(saved["dataset"]["sha256"]) == 64
  with pytest.raises(ResultsExist, match="--overwrite"):
    runner.run(config, workdir, env_backend="gymnasium", dataset_path=tiny_dataset, progress=False)


def test_cli_rejects_unknown_config_and_bad_flags():
  run = lambda *a: subprocess.run([sys.executable, "-m", "experiments.run", *a],
                                  capture_output=True, text=True, timeout=120)
  out = run("--config=hopper_nope")
  assert out.returncode != 0 and "hopper_random" in out.stderr
  out = run("--config=hopper_random", "--online_prob=1.5")
  assert out.returncode != 0 and "online_prob=1.5 must be in [0, 1]" in out.stderr


TINY = {"agent": dict(hidden_dims=(32, 32), batch_size=32),
        "schedule": dict(t_initial=50, t_online=100, t_offline=50, online_steps=100,
                         updates_per_call=50, eval_episodes=1),
        "replay": dict(online_capacity=100, t_start=50)}


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_every_algo_runs_end_to_end(algo, tiny_dataset, tmp_path):
  overrides = {k: dict(v) for k, v in TINY.items()}
  iterations = 1
  if not make_config("hopper_random", algo).replay.use_dataset:
    overrides["schedule"]["t_initial"] = 0
  if make_config("hopper_random", algo).schedule.random_steps:  # one warm-up, one trained iteration
    iterations = 2
    overrides["schedule"].update(random_steps=100, online_steps=200)
  config = make_config("hopper_random", algo, "quick", num_seeds=1, overrides=overrides)
  summary = runner.run(config, str(tmp_path / algo), env_backend="gymnasium",
                       dataset_path=tiny_dataset, progress=False)
  assert summary["evaluations"] == iterations + 1 and summary["env_steps"] == 100 * iterations
  assert summary["updates"] == overrides["schedule"]["t_initial"] + 50  # one iteration trains
  assert np.isfinite(summary["final_normalized_score"]["mean"])
