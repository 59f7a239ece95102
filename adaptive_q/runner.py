"""Wires a Config to its dataset, environment, Trainer and records: one call runs an experiment.

A run is resumable: it checkpoints at iteration boundaries (adaptive_q/checkpoint.py), and the
same call on a workdir with checkpoints continues from the newest good one, producing the same
records and parameters as an uninterrupted run. SIGTERM / SIGINT stop it at the next boundary
with a checkpoint (RunInterrupted); a second signal stops it at once.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from typing import Optional

import jax
import numpy as np

from adaptive_q import config as config_lib
from adaptive_q import data, envs, sharding
from adaptive_q.checkpoint import (Checkpointer, CheckpointError, check_same_run,
                                   config_differences)
from adaptive_q.loop import Trainer, TrainingDiverged
from adaptive_q.progress import ProgressBar
from adaptive_q.records import (ResultsExist, RunRecords, TensorBoardEvents, WorkdirError,
                                summarize)

PRECISIONS = ("default", "tensorfloat32", "highest")


class RunInterrupted(RuntimeError):
  """A signal stopped the run at an iteration boundary, after a checkpoint."""

  def __init__(self, message: str, signum: int):
    super().__init__(message)
    self.exit_code = 128 + signum


class RunPaused(RunInterrupted):
  """The run's wall-clock limit (`deadline`, --max_minutes) would pass during the next
  iteration: it stopped at an iteration boundary, after a checkpoint. Exit status 75."""

  EXIT_CODE = 75  # EX_TEMPFAIL: unfinished, rerun the same command to continue

  def __init__(self, message: str):
    RuntimeError.__init__(self, message)
    self.exit_code = self.EXIT_CODE


# What the command line reports as a one-line error (others keep their traceback).
RUN_ERRORS = (data.DatasetError, ResultsExist, WorkdirError, CheckpointError, TrainingDiverged,
              RunInterrupted, envs.EnvWorkerError)


def default_backend() -> str:
  """The faster collector for this protocol's few, long rollouts: the host Gymnasium backend
  (BUILD.md "Environments") until MJX is measured faster on a GPU at this batch size."""
  return "gymnasium"


def load_dataset(config: config_lib.Config, path: Optional[str], mode: str, progress: bool = True):
  """(dataset dict, path): ours for the task (built on first use), or a D4RL / Minari file;
  no rows at all when the method learns from scratch (use_dataset=False)."""
  spec = envs.ENV_SPECS[config.env_name]
  if not config.replay.use_dataset:
    empty = lambda *d: np.zeros((0,) + d, np.float32)
    return {"observations": empty(spec.obs_dim), "actions": empty(spec.act_dim), "rewards": empty(),
            "next_observations": empty(spec.obs_dim), "terminals": empty()}, None
  path = str(path or data.get_dataset(config.task, progress=progress))
  if os.path.isdir(path) or not path.endswith((".hdf5", ".h5")):
    dataset = data.load_minari(path, obs_dim=spec.obs_dim, act_dim=spec.act_dim)
  else:
    dataset = data.load_d4rl(path, mode=mode, obs_dim=spec.obs_dim, act_dim=spec.act_dim)
  return dataset, path


def _checksum(path: str) -> str:
  """sha256 of a dataset file, or of a dataset folder's file names and contents."""
  if os.path.isfile(path):
    return data.dataset_checksum(path)
  digest = hashlib.sha256()
  for root, dirs, files in os.walk(path):
    dirs.sort()
    for name in sorted(files):
      full = os.path.join(root, name)
      name = os.path.relpath(full, path)
      digest.update(f"{name}\0{data.dataset_checksum(full)}\n".encode())
  return digest.hexdigest()


def check_run_args(config: config_lib.Config, env_backend: str, dataset_mode: str, precision: str,
                   checkpoint_every: int, env_workers: int = 0) -> None:
  """Rejects run arguments (config values are config.validate's) before heavy work."""
  backend = default_backend() if env_backend == "auto" else env_backend
  checks = [
      (checkpoint_every >= 1, f"checkpoint_every={checkpoint_every} must be >= 1"),
      (env_backend in ("auto",) + tuple(envs.BACKENDS),
       f"env_backend={env_backend!r} must be one of auto, {', '.join(envs.BACKENDS)}"),
      (env_workers == 0 or (env_workers > 0 and backend == "gymnasium"),
       f"env_workers={env_workers} must be 0, or > 0 with the gymnasium env backend"),
      (dataset_mode in data.d4rl.MODES, f"dataset_mode={dataset_mode!r} must be one of "
                                        f"{', '.join(data.d4rl.MODES)}"),
      (precision in PRECISIONS, f"precision={precision!r} must be one of {', '.join(PRECISIONS)}"),
  ]
  errors = [msg for ok, msg in checks if not ok]
  if errors:
    raise ValueError("invalid run arguments: " + "; ".join(errors))


@contextlib.contextmanager
def stop_on_signals():
  """Within the block, the first SIGTERM / SIGINT is recorded in the yielded list instead of
  acting (the run stops at the next boundary); a second one acts as usual."""
  received: list[int] = []
  if threading.current_thread() is not threading.main_thread():
    yield received
    return
  previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}

  def handler(signum, frame):
    received.append(signum)
    for s, h in previous.items():
      signal.signal(s, h)
    sys.stderr.write(f"\n{signal.Signals(signum).name}: stopping after the current record and a "
                     "checkpoint; send it again to stop at once\n")

  for s in previous:
    signal.signal(s, handler)
  try:
    yield received
  finally:
    for s, h in previous.items():
      signal.signal(s, h)


def git_commit(directory: str = os.path.dirname(os.path.abspath(__file__))) -> str:
  """The commit hash checked out at `directory`, or 'unknown' (no git, no commit yet)."""
  try:
    out = subprocess.run(["git", "-C", directory, "rev-parse", "--verify", "--quiet", "HEAD"],
                         capture_output=True, text=True, timeout=10)
  except (OSError, subprocess.SubprocessError):
    return "unknown"
  commit = out.stdout.strip()
  return commit if out.returncode == 0 and len(commit) == 40 else "unknown"


def run(config: config_lib.Config, workdir: str, profile: str = "paper", env_backend: str = "auto",
        dataset_path: Optional[str] = None, dataset_mode: str = "d4rl", precision: str = "default",
        overwrite: bool = False, progress: bool = True, resume: bool = True,
        checkpoint_every: int = 1, num_devices: Optional[int] = None,
        deadline: Optional[float] = None, env_workers: int = 0) -> dict:
  """Runs Algorithm 1 for `config` and writes config.json, metrics.jsonl, checkpoints/ and
  summary.json. A workdir with checkpoints of an unfinished run is resumed (`resume`, refused
  when the configuration or dataset differ); one with this run finished returns its summary
  (another finished run raises ResultsExist); `overwrite` starts over, replacing everything.

  The seeds are sharded over `num_devices` devices (None: all of them, on every process; see
  adaptive_q/sharding.py). A seed's random draws do not depend on it (its floats only up to
  rounding, tests/test_sharding.py), so a run may resume on another device count. With several processes (jax.distributed), process p writes the run of its seeds
  to <workdir>/process_<p>.

  `deadline` (a time.time() value): stop with a checkpoint and RunPaused at the first iteration
  boundary from which the next iteration (timed like the last one) would end after it.
  `env_workers` > 0 steps the gymnasium envs in that many processes (the same results, so a run
  may resume with another count)."""
  check_run_args(config, env_backend, dataset_mode, precision, checkpoint_every, env_workers)
  sharding.initialize_distributed()
  layout = sharding.make_layout(config.num_seeds, num_devices)
  if layout.process_count > 1:
    workdir = os.path.join(workdir, f"process_{layout.process_index}")
  records = RunRecords(workdir)
  with records.lock():
    checkpoints = Checkpointer(os.path.join(workdir, "checkpoints"))
    if overwrite:
      checkpoints.clear()
      records.discard_summary()
    elif checkpoints.iterations() and not resume and not records.finished:
      raise CheckpointError(f"{checkpoints.directory} holds checkpoints of an unfinished run; drop "
                            "--noresume to continue it, or pass --overwrite to start over")
    if precision != "default":
      jax.config.update("jax_default_matmul_precision", precision)
    dataset, path = load_dataset(config, dataset_path, dataset_mode, progress)
    backend = default_backend() if env_backend == "auto" else env_backend
    info = {"config": config_lib.to_dict(config), "profile": profile, "env_backend": backend,
            "env_workers": env_workers,
            "dataset": {"path": path and os.path.abspath(path), "mode": dataset_mode,
                        "rows": int(len(dataset["rewards"])), "sha256": path and _checksum(path)},
            "precision": precision, "commit": git_commit(),
            "devices": [str(d) for d in jax.devices()], "sharding": layout.describe(),
            "jax": jax.__version__,
            "host": platform.node(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if records.finished:
      return _finished_summary(records, info)
    ckpt = None
    if checkpoints.iterations():
      saved = _saved_config(records)
      check_same_run(saved, info, workdir)
      ckpt = checkpoints.load_latest(warn=lambda msg: print(msg, file=sys.stderr, flush=True))
      sharding.same_on_every_process(ckpt.iteration, "the checkpoint iteration to resume from")
      resumed = {"iteration": ckpt.iteration, "commit": info["commit"], "at": info["started"],
                 "devices": layout.num_devices, "env_workers": env_workers}
      info = {**saved, "resumes": saved.get("resumes", []) + [resumed]}
    env = envs.make(config.env_name, backend=backend,
                    **({"num_workers": env_workers} if env_workers else {}))
    trainer = Trainer(config, env, dataset, lambda r: data.normalized_score(config.env_name, r),
                      layout)
    written = []
    if ckpt is not None:
      trainer.restore(ckpt)
      written = list(ckpt.meta["records"])
    records.write_config(info)  # only once the dataset, env and learner were built
    records.start_metrics(written)
    with stop_on_signals() as received:
      _drive(trainer, records, checkpoints, written, ckpt, checkpoint_every, received, progress,
             deadline)
    summary = summarize(records.read_metrics())
    records.write_summary(summary)
  return summary


def _saved_config(records: RunRecords) -> Optional[dict]:
  """The workdir's config.json (None: none) with its `config` in today's layout (an older run's
  is mapped: config_lib.upgrade_layout), so that it compares with the current run's."""
  saved = records.read_config()
  if saved is None or not isinstance(saved.get("config"), dict):
    return saved
  return {**saved, "config": config_lib.upgrade_layout(saved["config"])}


def _finished_summary(records: RunRecords, info: dict) -> dict:
  """The summary of the finished run in the workdir when it is this run; ResultsExist when it
  is another one (or cannot be identified)."""
  saved = _saved_config(records)
  differences = config_differences(saved, info) if saved else []
  if saved is None or differences:
    what = (f"of another configuration ({'; '.join(differences)})" if differences else
            "without config.json (so it cannot be compared with this one)")
    raise ResultsExist(f"{records.summary_path} holds a finished run {what}; pass --overwrite to "
                       "replace it or choose another --workdir")
  print(f"{records.workdir} already holds this finished run ({records.summary_path}); nothing "
        "to do (pass --overwrite to run it again)", file=sys.stderr, flush=True)
  return records.read_summary()


def _drive(trainer: Trainer, records: RunRecords, checkpoints: Checkpointer, written: list,
           ckpt, checkpoint_every: int, received: list, progress: bool,
           deadline: Optional[float] = None) -> None:
  """trainer.run with its records, TensorBoard events, checkpoints, the stop signal, the
  deadline and a progress bar."""
  config = trainer.config
  bar = ProgressBar(trainer, f"{config.task} {config.algo}") if progress else None
  events = TensorBoardEvents(records.workdir, len(written) * config.schedule.t_online)

  def report(record):
    records.append(record)
    written.append(record)
    events.add(record)
    if bar is not None:
      bar.record(record)

  last = [time.time(), trainer.updates]  # the previous boundary: when, and updates by then

  def boundary(trainer, host_state, elapsed):
    i = trainer.iteration
    now, updates = time.time(), trainer.updates
    per_update = (now - last[0]) / (updates - last[1]) if updates > last[1] else 0.0
    last[:] = now, updates
    next_s = per_update * trainer.config.schedule.t_offline
    out_of_time = deadline is not None and i < trainer.num_iterations and now + next_s > deadline
    due = i % checkpoint_every == 0 or i == trainer.num_iterations or received or out_of_time
    if due and (ckpt is None or i != ckpt.iteration):
      arrays, meta = trainer.snapshot(host_state)
      checkpoints.save(i, arrays, {**meta, "records": written, "wall_time": elapsed})
    if received:
      name = signal.Signals(received[0]).name
      raise RunInterrupted(f"stopped by {name} after the record of iteration {i - 1}; "
                           f"{checkpoints.path(i)} holds iteration {i}; rerun the same command "
                           "to resume", received[0])
    if out_of_time:
      raise RunPaused(f"the time limit would pass during iteration {i + 1} of "
                      f"{trainer.num_iterations}; {checkpoints.path(i)} holds iteration {i}; "
                      "rerun the same command to resume")

  start = time.time() - (ckpt.meta["wall_time"] if ckpt is not None else 0.0)
  finished = False
  try:
    trainer.run(report, boundary, start_time=start, dispatched=bar and bar.dispatched)
    finished = True
  except TrainingDiverged as e:
    kept = checkpoints.iterations()
    kept_note = (f"the last good checkpoint, {checkpoints.path(kept[-1])} (iteration {kept[-1]}), "
                 "is kept" if kept else "no checkpoint was written")
    raise TrainingDiverged(f"{e}; {kept_note}") from None
  finally:
    events.close()
    if bar is not None:
      bar.close(finished)
