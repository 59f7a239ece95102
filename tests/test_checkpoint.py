"""Resuming: a killed or stopped run continues bit-exactly; damaged, foreign or mismatched
checkpoints are refused with a message; divergence keeps the last good checkpoint."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_q import runner
from adaptive_q.checkpoint import Checkpointer, CheckpointError, ConfigMismatch
from adaptive_q.config import make_config
from adaptive_q.data import generate_random, write_d4rl
from adaptive_q.loop import Trainer, TrainingDiverged

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QUICK = {"schedule": dict(t_initial=100, t_online=100, t_offline=100, online_steps=500,
                          updates_per_call=50, eval_episodes=2),
         "replay": dict(online_capacity=150, t_start=100)}
LAST = 5  # online_steps / t_online: records 0..5, final checkpoint iter_000005
SAFETY_NET_S = 1800  # ends a hung subprocess; a healthy one takes well under a minute


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
  path = tmp_path_factory.mktemp("data") / "hopper_tiny.hdf5"
  write_d4rl(path, generate_random("hopper", 3000, seed=0), {"task": "hopper_random"})
  return str(path)


def quick_config(**schedule):
  overrides = {"schedule": {**QUICK["schedule"], **schedule}, "replay": QUICK["replay"]}
  return make_config("hopper_random", "gcql", "quick", seed=3, num_seeds=2, overrides=overrides)


def run_inprocess(workdir, dataset, config=None, **kwargs):
  return runner.run(config or quick_config(), str(workdir), profile="quick",
                    env_backend="gymnasium", dataset_path=dataset, progress=False, **kwargs)


@pytest.fixture(scope="module")
def reference(tiny_dataset, tmp_path_factory):
  """The uninterrupted run."""
  workdir = tmp_path_factory.mktemp("reference") / "run"
  run_inprocess(workdir, tiny_dataset)
  return str(workdir)


def cli_args(workdir, dataset):
  flags = {**QUICK["schedule"], **QUICK["replay"]}
  return [sys.executable, "-m", "experiments.run", "--config=hopper_random", "--profile=quick",
          "--seed=3", "--num_seeds=2", "--env_backend=gymnasium", f"--dataset_path={dataset}",
          f"--workdir={workdir}", "--noprogress", *(f"--{k}={v}" for k, v in flags.items())]


def metrics(workdir):
  """metrics.jsonl without wall_time (the one field that differs between runs)."""
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [{k: v for k, v in json.loads(line).items() if k != "wall_time"} for line in f]


def signal_after_records(args, path, signum, after_records, env=None):
  """Starts `args` (an experiments.run command line) and sends `signum` once the metrics.jsonl
  at `path` holds `after_records` records -> (returncode, stderr). It waits for that event, not
  for a time (SAFETY_NET_S only ends a hung run); the run ending first fails the test."""
  proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True)
  give_up = time.time() + SAFETY_NET_S
  while proc.poll() is None and not (os.path.exists(path)
                                     and sum(1 for _ in open(path)) >= after_records):
    if time.time() > give_up:
      proc.kill()
      raise AssertionError(f"no {after_records} records in {path} after {SAFETY_NET_S} s: hung?")
    time.sleep(0.01)
  assert proc.poll() is None, "the run ended before it could be signalled"
  proc.send_signal(signum)
  _, err = proc.communicate()
  return proc.returncode, err


def start_and_signal(workdir, dataset, signum, after_records):
  """Starts the CLI and sends `signum` once `after_records` records are in metrics.jsonl."""
  return signal_after_records(cli_args(workdir, dataset), os.path.join(workdir, "metrics.jsonl"),
                              signum, after_records)


def assert_same_as_reference(workdir, reference):
  assert metrics(workdir) == metrics(reference)
  got = Checkpointer(os.path.join(workdir, "checkpoints")).load(LAST).arrays
  want = Checkpointer(os.path.join(reference, "checkpoints")).load(LAST).arrays
  assert sorted(got) == sorted(want)
  for k in want:  # learner state of both seeds, optimiser states, key, online rows, collectors
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_stopped_then_killed_cli_run_resumes_bit_exactly(tiny_dataset, reference, tmp_path):
  """SIGTERM: the CLI checkpoints at the next boundary and exits 128 + SIGTERM, naming that
  checkpoint; rerunning the same command resumes from it. That rerun SIGKILLed (and a record
  torn by the kill), the run resumes in this process with quick_config() (the config.json the
  CLI wrote is that config, else ConfigMismatch) and checkpoint_every=3, and ends bit-exactly
  as the uninterrupted reference: records, and checkpoint LAST's arrays. Checkpoints keep the
  last two: the reference's LAST - 1 and LAST; every 3 iterations: 3 and LAST."""
  workdir = str(tmp_path / "run")
  rc, err = start_and_signal(workdir, tiny_dataset, signal.SIGTERM, after_records=1)
  assert rc == 128 + signal.SIGTERM, err
  assert "stopped by SIGTERM" in err and "rerun the same command to resume" in err
  latest = Checkpointer(f"{workdir}/checkpoints").iterations()[-1]
  assert len(metrics(workdir)) == latest  # records 0..latest-1; latest's evaluation runs on resume
  assert f"iter_{latest:06d} holds iteration {latest}" in err
  rc, _ = start_and_signal(workdir, tiny_dataset, signal.SIGKILL, after_records=latest + 2)
  assert rc == -signal.SIGKILL and not os.path.exists(f"{workdir}/summary.json")
  assert len(metrics(workdir)) < LAST + 1
  with open(f"{workdir}/metrics.jsonl", "a") as f:
    f.write('{"iteration": 7, "upd')  # a record torn by the kill
  run_inprocess(workdir, tiny_dataset, checkpoint_every=3)
  assert_same_as_reference(workdir, reference)
  saved = json.load(open(f"{workdir}/config.json"))
  assert saved["config"] == json.load(open(f"{reference}/config.json"))["config"]
  assert len(saved["resumes"]) == 2  # the CLI's rerun, then this process
  assert Checkpointer(f"{reference}/checkpoints").iterations() == [LAST - 1, LAST]
  assert Checkpointer(f"{workdir}/checkpoints").iterations() == [3, LAST]


def unfinished_copy(reference, tmp_path):
  """The reference workdir as if the run had died before writing summary.json."""
  workdir = str(tmp_path / "run")
  shutil.copytree(reference, workdir)
  os.remove(f"{workdir}/summary.json")
  return workdir


def test_damaged_latest_checkpoint_falls_back_to_the_previous(tiny_dataset, reference, tmp_path,
                                                              capsys):
  workdir = unfinished_copy(reference, tmp_path)
  arrays = f"{workdir}/checkpoints/iter_{LAST:06d}/arrays.npz"
  os.truncate(arrays, os.path.getsize(arrays) // 2)
  run_inprocess(workdir, tiny_dataset)
  err = capsys.readouterr().err
  latest = f"{workdir}/checkpoints/iter_{LAST:06d}"
  assert f"refusing checkpoint: {latest}/arrays.npz is truncated" in err
  assert "trying the previous one" in err
  assert_same_as_reference(workdir, reference)  # resumed from LAST - 1, rewrote LAST


def test_no_usable_checkpoint_is_refused(tiny_dataset, reference, tmp_path):
  workdir = unfinished_copy(reference, tmp_path)
  with open(f"{workdir}/checkpoints/iter_{LAST:06d}/arrays.npz", "r+b") as f:
    f.seek(1000)
    byte = f.read(1)
    f.seek(1000)
    f.write(bytes([byte[0] ^ 1]))
  meta_path = f"{workdir}/checkpoints/iter_{LAST - 1:06d}/meta.json"
  meta = json.load(open(meta_path))
  json.dump({**meta, "format_version": 0}, open(meta_path, "w"))
  with pytest.raises(CheckpointError) as e:
    run_inprocess(workdir, tiny_dataset)
  message = str(e.value)
  assert "arrays.npz is corrupt: its sha256 differs" in message
  assert "has checkpoint format version 0, but this adaptive_q reads version 1" in message
  assert "pass --overwrite to start the run over" in message


def test_a_run_of_the_flat_config_layout_resumes(tiny_dataset, reference, tmp_path):
  """config.json as adaptive_q wrote it before issue 17 (batch_size and every learner's knobs in
  one flat agent section; tests.test_config.flat_layout writes it from today's): an unfinished
  run resumes to the same records and parameters and its config.json is rewritten in today's
  layout; a finished one is recognised and returns its summary."""
  from tests.test_config import flat_layout

  def flatten(workdir):
    info = json.load(open(f"{workdir}/config.json"))
    json.dump({**info, "config": flat_layout(info["config"])}, open(f"{workdir}/config.json", "w"))

  workdir = unfinished_copy(reference, tmp_path)
  shutil.rmtree(f"{workdir}/checkpoints/iter_{LAST:06d}")  # resume from LAST - 1: it trains
  flatten(workdir)
  run_inprocess(workdir, tiny_dataset)
  assert_same_as_reference(workdir, reference)
  saved = json.load(open(f"{workdir}/config.json"))
  assert saved["config"] == json.load(open(f"{reference}/config.json"))["config"]
  assert len(saved["resumes"]) == 1
  finished = str(tmp_path / "finished")
  shutil.copytree(reference, finished)
  flatten(finished)
  assert run_inprocess(finished, tiny_dataset) == json.load(open(f"{reference}/summary.json"))


def test_a_run_resumes_with_env_workers_to_the_same_result(tiny_dataset, reference, tmp_path):
  """env_workers is not part of a run's identity: resumed from LAST - 1 with two env worker
  processes (they evaluate; the collectors are restored in this process), the run ends as the
  uninterrupted sequential one, records, parameters and collector state alike."""
  workdir = unfinished_copy(reference, tmp_path)
  shutil.rmtree(f"{workdir}/checkpoints/iter_{LAST:06d}")
  run_inprocess(workdir, tiny_dataset, env_workers=2)
  assert_same_as_reference(workdir, reference)
  saved = json.load(open(f"{workdir}/config.json"))
  assert saved["env_workers"] == 0 and saved["resumes"][-1]["env_workers"] == 2


def test_resume_refuses_another_config_or_dataset(tiny_dataset, reference, tmp_path):
  workdir = unfinished_copy(reference, tmp_path)
  with pytest.raises(ConfigMismatch, match=r"config\.schedule\.t_offline: 100 in config\.json, "
                                           r"50 now"):
    run_inprocess(workdir, tiny_dataset, config=quick_config(t_offline=50))
  other = str(tmp_path / "other.hdf5")
  write_d4rl(other, generate_random("hopper", 3000, seed=1), {"task": "hopper_random"})
  with pytest.raises(ConfigMismatch, match=r"dataset\.sha256: '[0-9a-f]{64}' in config\.json"):
    run_inprocess(workdir, other)
  with pytest.raises(CheckpointError, match="drop --noresume to continue it, or pass --overwrite"):
    run_inprocess(workdir, tiny_dataset, resume=False)


@pytest.mark.parametrize("when", ["losses", "parameters"])
def test_divergence_names_the_iteration_and_keeps_the_last_good_checkpoint(
    tiny_dataset, tmp_path, monkeypatch, when):
  train = Trainer.train

  def poisoned(self, num_updates, dispatched=None):
    poison = lambda: self.state.replace(actor=jax.tree.map(lambda x: x * jnp.nan, self.state.actor))
    if self.iteration == 2 and when == "losses":
      self.state = poison()
    chunks = train(self, num_updates, dispatched)
    if self.iteration == 2 and when == "parameters":
      self.state = poison()
    return chunks

  monkeypatch.setattr(Trainer, "train", poisoned)
  workdir = tmp_path / "run"
  with pytest.raises(TrainingDiverged) as e:
    run_inprocess(workdir, tiny_dataset)
  message = str(e.value)
  expected = ("actor_loss, " if when == "losses" else "non-finite parameters (.actor[")
  assert expected in message
  assert ("during iteration 2" if when == "losses" else "after iteration 2") in message
  assert f"the last good checkpoint, {workdir}/checkpoints/iter_000001 (iteration 1), is kept" \
      in message
  checkpoints = Checkpointer(f"{workdir}/checkpoints")
  assert checkpoints.iterations() == [0, 1]
  assert len(checkpoints.load(1).meta["records"]) == 1
