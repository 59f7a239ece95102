"""Runs of one env and method packed into one program (loop.Trainer over several configs,
runner.run_packed, `experiments.run --config=a,b`): a packed learner equals the same learner run
alone, each run writes the directory and checkpoints it writes alone, and a killed packed run
resumes bit-exactly.

What is guaranteed, and so what is tested (as for sharded seeds, tests/test_sharding.py):
everything a learner draws from its keys (the source of every batch and its W, hence
`online_fraction` and `conservative_weight`), the counters, the record layout and the checkpoint
layout are identical to the run alone; the state after ONE update agrees within rounding, not
bitwise: the packed program vmaps another number of learners (and GCQL's CQL block,
GCQLLearner._cql_gaps, gathers the learners with W > 0 among ALL packed learners into a block of
another size), and XLA's CPU code for another operand shape rounds differently. Training
amplifies that, so no float of a trained state is compared. The same packed program repeated (or
killed and resumed) is bitwise identical.
"""
import json
import os
import shutil
import signal
import sys

import numpy as np
import pytest

from adaptive_q import runner
from adaptive_q.checkpoint import Checkpointer, CheckpointError
from adaptive_q.config import check_packable, make_config
from adaptive_q.data import generate_random, write_d4rl
from tests import in_process
from tests.test_checkpoint import signal_after_records
from tests.test_sharding import assert_one_update_close, assert_same_draws

# Pre-training is ONE update, so checkpoint 0 holds the state after one update (`run` checkpoints
# every LAST iterations: 0 and LAST are kept); batches mix online and offline rows from
# iteration 1 on (t_start=50 < the 100 rows collected).
TINY = {"agent": dict(hidden_dims=(32, 32), cql_num_actions=4),
        "schedule": dict(t_initial=1, t_online=100, t_offline=20, online_steps=300,
                         updates_per_call=1, eval_episodes=1),
        "replay": dict(batch_size=32, online_capacity=150, t_start=50)}
LAST = 3  # online_steps / t_online: records 0..3
TASKS = ("hopper_random", "hopper_medium")


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
  """A tiny dataset per task, of different sizes and data."""
  root = tmp_path_factory.mktemp("data")
  out = {}
  for task, rows, seed in ((TASKS[0], 1500, 0), (TASKS[1], 1000, 1)):
    out[task] = str(root / f"{task}.hdf5")
    write_d4rl(out[task], generate_random("hopper", rows, seed=seed), {"task": task})
  return out


def config(task, algo="gcql", seed=3, num_seeds=2):
  return make_config(task, algo, "quick", seed=seed, num_seeds=num_seeds, overrides=TINY)


def run(configs, workdirs, datasets, **kwargs):
  """runner.run_packed, keeping checkpoints 0 (the first update) and LAST."""
  return runner.run_packed(configs, [str(w) for w in workdirs],
                           [datasets[c.task] for c in configs], profile="quick",
                           env_backend="gymnasium", progress=False, checkpoint_every=LAST,
                           **kwargs)


def metrics(workdir):
  """metrics.jsonl without wall_time (the one field that differs between runs)."""
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [{k: v for k, v in json.loads(line).items() if k != "wall_time"} for line in f]


def final_arrays(workdir):
  return Checkpointer(os.path.join(workdir, "checkpoints")).load(LAST).arrays


def assert_same_arrays(got, want):
  assert sorted(got) == sorted(want)
  for k in want:  # learner state, optimiser states, key, online rows, collectors
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)


@pytest.fixture(scope="module")
def packed(datasets, tmp_path_factory):
  """GCQL on both tasks, seeds 3 and 4 each, in one program (the CLI test's runs)."""
  root = tmp_path_factory.mktemp("packed")
  run([config(t) for t in TASKS], [root / t for t in TASKS], datasets)
  return {t: str(root / t) for t in TASKS}


def assert_packed_equals_alone(packed, alone):
  """A packed run against the same run alone: draws exact, the first update (checkpoint 0)
  within rounding, the checkpoint layout and key of its last iteration identical."""
  assert_same_draws(metrics(packed), metrics(alone))
  assert_one_update_close(packed, alone)
  got, want = final_arrays(packed), final_arrays(alone)
  assert {k: (v.shape, v.dtype) for k, v in got.items()} == {
      k: (v.shape, v.dtype) for k, v in want.items()}
  np.testing.assert_array_equal(got["key"], want["key"])


def test_packed_redq_runs_equal_their_runs_alone(datasets, tmp_path):
  """Runs of other seeds and seed counts in one program: each one's records equal its run
  alone's, and its checkpoint is the one it writes alone (names, shapes, dtypes, key). The pack
  evaluates in two env worker processes, the runs alone in this one."""
  configs = [config(TASKS[0], "redq", seed=0, num_seeds=1), config(TASKS[1], "redq")]
  dirs = [tmp_path / "packed" / c.task for c in configs]
  summaries = run(configs, dirs, datasets, env_workers=2)
  assert [len(s["max_normalized_score"]["per_seed"]) for s in summaries] == [1, 2]
  for c, packed in zip(configs, dirs):
    alone = tmp_path / "alone" / c.task
    run([c], [alone], datasets)
    assert_packed_equals_alone(packed, alone)
    saved, solo = (json.load(open(d / "config.json")) for d in (packed, alone))
    assert saved["config"] == solo["config"]
    assert saved["dataset"]["path"] == datasets[c.task]
    assert (saved["env_workers"], solo["env_workers"]) == (2, 0)
    assert solo["sharding"] == {"devices": 1, "processes": 1, "seeds_per_device": c.num_seeds,
                                "first_seed": 0, "local_seeds": c.num_seeds}
    assert saved["sharding"] == {"devices": 1, "processes": 1, "first_seed": 0,  # the run's seeds
                                 "local_seeds": c.num_seeds, "program_learners_per_device": 3}


def test_packed_gcql_learner_equals_its_run_alone(datasets, packed, tmp_path):
  """The same with the CQL penalty (W = 1 on the offline batches, so the CQL block gathers
  another number of learners packed); the two packed runs learn from their own datasets."""
  alone = tmp_path / TASKS[1]
  run([config(TASKS[1])], [alone], datasets)
  assert_packed_equals_alone(packed[TASKS[1]], alone)
  weights = np.array(metrics(alone)[-1]["conservative_weight"])
  assert (weights > 0).all() and (weights < 1).all()
  assert metrics(packed[TASKS[0]])[0]["critic_loss"] != metrics(alone)[0]["critic_loss"]


def run_args(workdirs, datasets):
  """experiments.run's flags for the packed TINY runs of TASKS."""
  values = {k: ",".join(map(str, v)) if isinstance(v, tuple) else v
            for section in TINY.values() for k, v in section.items()}
  return [f"--config={','.join(TASKS)}",
          "--profile=quick", "--seed=3", "--num_seeds=2", "--env_backend=gymnasium",
          *(f"--dataset_path={datasets[t]}" for t in TASKS), f"--workdir={workdirs}",
          "--noprogress", *(f"--{k}={v}" for k, v in values.items())]


def test_killed_packed_cli_run_resumes_bit_exactly(datasets, packed, tmp_path, capsys):
  """The command SIGKILLed after 2 records, then the same command again (its main in this
  process) resumes it; once more, it finds both runs finished."""
  template = str(tmp_path / "{task}")
  last = str(tmp_path / TASKS[-1] / "metrics.jsonl")
  command = [sys.executable, "-m", "experiments.run", *run_args(template, datasets)]
  rc, _ = signal_after_records(command, last, signal.SIGKILL, 2)
  assert rc == -signal.SIGKILL
  assert not any(os.path.exists(tmp_path / t / "summary.json") for t in TASKS)
  assert in_process.main("run", *run_args(template, datasets)) == 0
  assert [line.split(":")[0] for line in capsys.readouterr().out.splitlines()] == [
      f"{t} gcql x2" for t in TASKS]
  for t in TASKS:
    assert metrics(tmp_path / t) == metrics(packed[t])
    assert_same_arrays(final_arrays(tmp_path / t), final_arrays(packed[t]))
    assert len(json.load(open(tmp_path / t / "config.json"))["resumes"]) == 1
  summary = open(tmp_path / TASKS[0] / "summary.json", "rb").read()
  assert in_process.main("run", *run_args(template, datasets)) == 0
  assert capsys.readouterr().err.count("already holds this finished run") == 2
  assert open(tmp_path / TASKS[0] / "summary.json", "rb").read() == summary


def test_packed_runs_resume_from_their_common_checkpoint(datasets, packed, tmp_path):
  """Killed while saving the last boundary (one run has its newest checkpoint, the other not):
  both resume from the iteration both hold and end as the uninterrupted runs did. With one run
  finished, only the other trains; with no iteration in common, the resume is refused."""
  dirs = {t: str(tmp_path / t) for t in TASKS}
  for t in TASKS:
    shutil.copytree(packed[t], dirs[t])
    os.remove(os.path.join(dirs[t], "summary.json"))
  shutil.rmtree(Checkpointer(os.path.join(dirs[TASKS[1]], "checkpoints")).path(LAST))
  run([config(t) for t in TASKS], dirs.values(), datasets)
  for t in TASKS:
    assert metrics(dirs[t]) == metrics(packed[t])
    assert_same_arrays(final_arrays(dirs[t]), final_arrays(packed[t]))

  summary = open(os.path.join(dirs[TASKS[0]], "summary.json"), "rb").read()
  os.remove(os.path.join(dirs[TASKS[1]], "summary.json"))
  shutil.rmtree(os.path.join(dirs[TASKS[1]], "checkpoints"))
  _, second = run([config(t) for t in TASKS], dirs.values(), datasets)
  assert open(os.path.join(dirs[TASKS[0]], "summary.json"), "rb").read() == summary
  assert second["evaluations"] == LAST + 1  # trained alone, from the start

  for t in TASKS:
    os.remove(os.path.join(dirs[t], "summary.json"))
  shutil.rmtree(os.path.join(dirs[TASKS[1]], "checkpoints"))
  with pytest.raises(CheckpointError, match="hold no checkpoint iteration in common"):
    run([config(t) for t in TASKS], dirs.values(), datasets)


def test_what_cannot_be_packed_is_refused(capsys):
  with pytest.raises(ValueError, match="need one env, got hopper, walker2d"):
    check_packable([config("hopper_random"), config("walker2d_random")])
  other = make_config("hopper_medium", "gcql", "quick", seed=3, num_seeds=2,
                      overrides={**TINY, "agent": {**TINY["agent"], "tau": 0.01}})
  with pytest.raises(ValueError, match="differ in agent.tau: 0.005 vs 0.01"):
    check_packable([config("hopper_random"), other])
  check_packable([config("hopper_random", seed=0, num_seeds=1), config("hopper_medium")])
  assert in_process.main("run", "--config=hopper_random,hopper_medium",
                         "--workdir=/tmp/one_dir") == 1
  assert "must contain {task} when --config names several" in capsys.readouterr().err
