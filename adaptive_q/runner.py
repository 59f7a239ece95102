"""Wires a Config to its dataset, environment, Trainer and records: one call runs an experiment.

A run is resumable: it checkpoints at iteration boundaries (adaptive_q/checkpoint.py), and the
same call on a workdir with checkpoints continues from the newest good one, producing the same
records and parameters as an uninterrupted run. SIGTERM / SIGINT stop it at the next boundary
with a checkpoint (RunInterrupted); a second signal stops it at once.
"""
from __future__ import annotations

import contextlib
import copy
import functools
import hashlib
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from typing import Optional, Sequence

import jax
import numpy as np

from adaptive_q import config as config_lib
from adaptive_q import agents, data, envs, sharding
from adaptive_q.checkpoint import (Checkpointer, CheckpointError, check_same_run,
                                   config_differences)
from adaptive_q.loop import Trainer, TrainingDiverged, split_record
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


D4RL_SUFFIXES = (".hdf5", ".h5", ".hdf")


def dataset_format(path: str) -> str:
  """'d4rl' for a file (whatever its name: HDF5 or not, load_d4rl says) or a missing path named
  like one; 'minari' for a folder or a dataset id under the Minari root."""
  return "d4rl" if os.path.isfile(path) or path.endswith(D4RL_SUFFIXES) else "minari"


def load_dataset(config: config_lib.Config, path: Optional[str], mode: str, progress: bool = True,
                 profile: str = "paper"):
  """(dataset dict, path): ours for the task at `profile`'s size (built on first use), or a D4RL
  / Minari file; no rows at all when the method learns from scratch (use_dataset=False)."""
  spec = envs.ENV_SPECS[config.env_name]
  if not config.replay.use_dataset:
    empty = lambda *d: np.zeros((0,) + d, np.float32)
    return {"observations": empty(spec.obs_dim), "actions": empty(spec.act_dim), "rewards": empty(),
            "next_observations": empty(spec.obs_dim), "terminals": empty()}, None
  size = config_lib.dataset_transitions(config.task, profile)
  path = str(path or data.get_dataset(config.task, size, progress=progress))
  if dataset_format(path) == "minari":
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
  """The commit hash checked out at `directory`, or 'unknown' (no git, no commit yet).
  $ADAPTIVE_Q_COMMIT, when set, is the answer: a lent machine's copy of the tree carries a .git
  whose HEAD is not the commit of the files it was sent (experiments/lease.sh sets it)."""
  if os.environ.get("ADAPTIVE_Q_COMMIT"):
    return os.environ["ADAPTIVE_Q_COMMIT"]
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
  rounding, tests/test_sharding.py), so a run may resume on another device count. With several
  processes (jax.distributed), process p writes the run of its seeds to <workdir>/process_<p>.

  `deadline` (a time.time() value): stop with a checkpoint and RunPaused at the first iteration
  boundary from which the next iteration (timed like the last one) would end after it.
  `env_workers` > 0 steps the gymnasium evaluation envs in that many processes while the
  collectors step in this one (the same results, so a run may resume with another count)."""
  return run_packed([config], [workdir], [dataset_path], profile=profile, env_backend=env_backend,
                    dataset_mode=dataset_mode, precision=precision, overwrite=overwrite,
                    progress=progress, resume=resume, checkpoint_every=checkpoint_every,
                    num_devices=num_devices, deadline=deadline, env_workers=env_workers)[0]


def run_packed(configs: Sequence[config_lib.Config], workdirs: Sequence[str],
               dataset_paths: Optional[Sequence[Optional[str]]] = None, profile: str = "paper",
               env_backend: str = "auto", dataset_mode: str = "d4rl", precision: str = "default",
               overwrite: bool = False, progress: bool = True, resume: bool = True,
               checkpoint_every: int = 1, num_devices: Optional[int] = None,
               deadline: Optional[float] = None, env_workers: int = 0,
               names: Optional[Sequence[str]] = None) -> list[dict]:
  """`run` for several runs of one env and update rule (config.check_packable: they differ in
  task, seed, num_seeds, the preset's name and config.LEARNER_VALUES only, e.g. the GCQL
  ablations) whose learners share one compiled program, each on its own dataset
  (`dataset_paths[r]`, None: its task's; a file named by several runs is stored once). Run r
  writes the standard run directory to `workdirs[r]`, as it would alone, and its checkpoints are
  the ones it would write alone. Returns the summaries in order.

  Finished runs are not run again (their summary is returned, as `run` does); the others resume
  together from the newest checkpoint iteration they all hold, or start fresh when none holds a
  checkpoint (CheckpointError when they hold none in common: run them one by one, each resumes
  alone). One process (jax.distributed runs take one run); `names`: each run's name
  (experiments.run's --variant; default its algo), in errors and config.json's `pack`; the
  other arguments are `run`'s."""
  for config in configs:
    check_run_args(config, env_backend, dataset_mode, precision, checkpoint_every, env_workers)
  dataset_paths = list(dataset_paths or [None] * len(configs))
  if not len(configs) == len(workdirs) == len(dataset_paths) >= 1:
    raise ValueError(f"run_packed takes one workdir and dataset path per config: {len(configs)} "
                     f"configs, {len(workdirs)} workdirs, {len(dataset_paths)} dataset paths")
  if len({os.path.abspath(w) for w in workdirs}) < len(workdirs):
    raise ValueError(f"packed runs need distinct workdirs, got {list(workdirs)}")
  names = list(names or [c.algo for c in configs])
  config_lib.check_packable(configs, names)
  sharding.initialize_distributed()
  layout = sharding.make_layout(sum(c.num_seeds for c in configs), num_devices)
  if layout.process_count > 1:
    if len(configs) > 1:
      raise ValueError("packed runs need one process; run them one by one under jax.distributed")
    workdirs = [os.path.join(workdirs[0], f"process_{layout.process_index}")]
  records = [RunRecords(w) for w in workdirs]
  with contextlib.ExitStack() as locks:
    for r in records:
      locks.enter_context(r.lock())
    checkpoints = [Checkpointer(os.path.join(w, "checkpoints")) for w in workdirs]
    for r, c in zip(records, checkpoints):
      if overwrite:
        c.clear()
        r.discard_summary()
      elif c.iterations() and not resume and not r.finished:
        raise CheckpointError(f"{c.directory} holds checkpoints of an unfinished run; drop "
                              "--noresume to continue it, or pass --overwrite to start over")
    if precision != "default":
      jax.config.update("jax_default_matmul_precision", precision)
    backend = default_backend() if env_backend == "auto" else env_backend
    datasets, infos = _datasets_and_infos(configs, dataset_paths, dataset_mode, progress,
                                          dict(profile=profile, env_backend=backend,
                                               env_workers=env_workers, precision=precision))
    errors = agents.capacity_errors(configs[0].agent, max(len(d["rewards"]) for d in datasets),
                                    configs[0].schedule.online_steps)
    if errors:
      raise ValueError("; ".join(errors))
    summaries = [_finished_summary(r, i) if r.finished else None for r, i in zip(records, infos)]
    todo = [k for k, s in enumerate(summaries) if s is None]
    if todo:
      pick = lambda xs: [xs[k] for k in todo]
      layout = sharding.make_layout(sum(configs[k].num_seeds for k in todo), num_devices)
      done = _run_together(pick(configs), pick(names), pick(records), pick(checkpoints),
                           pick(infos), pick(datasets), layout, backend, env_workers,
                           checkpoint_every, progress, deadline)
      for k, summary in zip(todo, done):
        summaries[k] = summary
  return summaries


def _datasets_and_infos(configs, dataset_paths, dataset_mode, progress, run_info):
  """Each run's dataset (one dict per distinct file) and its config.json (`info`; `sharding`
  is set once the runs to train are known)."""
  loaded, datasets, infos = {}, [], []
  for config, dataset_path in zip(configs, dataset_paths):
    key = os.path.abspath(dataset_path) if dataset_path else config.task
    if key not in loaded:
      dataset, path = load_dataset(config, dataset_path, dataset_mode, progress,
                                   run_info["profile"])
      loaded[key] = dataset, path, path and _checksum(path)
    dataset, path, checksum = loaded[key]
    datasets.append(dataset)
    infos.append({"config": config_lib.to_dict(config), "profile": run_info["profile"],
                  "env_backend": run_info["env_backend"], "env_workers": run_info["env_workers"],
                  "dataset": {"path": path and os.path.abspath(path), "mode": dataset_mode,
                              "rows": int(len(dataset["rewards"])), "sha256": checksum},
                  "precision": run_info["precision"], "commit": git_commit(),
                  "devices": [str(d) for d in jax.devices()], "sharding": None,
                  "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
                  "host": platform.node(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
  return datasets, infos


def _run_together(configs, names, records, checkpoints, infos, datasets, layout, backend,
                  env_workers, checkpoint_every, progress, deadline) -> list[dict]:
  """The unfinished runs in one program, from their common checkpoint (or fresh); summaries."""
  pack = _pack_info(configs, names)
  for info, part, config in zip(infos, pack, configs):
    info.update(sharding=layout.describe_packed(config.num_seeds) if part else layout.describe(),
                **part)
  ckpts = _resume_point(records, checkpoints, infos)
  if ckpts is not None:
    sharding.same_on_every_process(ckpts[0].iteration, "the checkpoint iteration to resume from")
    for k, ckpt in enumerate(ckpts):
      saved = _saved_config(records[k])
      resumed = {"iteration": ckpt.iteration, "commit": infos[k]["commit"],
                 "at": infos[k]["started"], "devices": layout.num_devices,
                 "env_workers": env_workers, **pack[k]}
      infos[k] = {**saved, "resumes": saved.get("resumes", []) + [resumed]}
  env_name = configs[0].env_name
  # the workers step the evaluation envs, which run while the device trains; the collectors
  # step here, since the device waits for them and the pool's exchanges made them slower at 5
  # learners (experiments/results/lease_h100_2026-12-25_0ffd3be/)
  env = envs.make(env_name, backend=backend,
                  **({"num_workers": env_workers, "pool_collection": False} if env_workers else {}))
  try:
    trainer = Trainer(configs, env, datasets, lambda r: data.normalized_score(env_name, r),
                      layout)
    written = [[] for _ in configs]
    if ckpts is not None:
      trainer.restore(*ckpts)
      written = [list(ckpt.meta["records"]) for ckpt in ckpts]
    for r, info, w in zip(records, infos, written):
      r.write_config(info)  # only once the datasets, env and learners were built
      r.start_metrics(w)
    with stop_on_signals() as received:
      _drive(trainer, records, checkpoints, written, ckpts, checkpoint_every, received,
             progress, deadline)
  finally:
    if hasattr(env, "close"):  # the env worker processes end with the training, not at exit
      env.close()
  summaries = [summarize(r.read_metrics()) for r in records]
  for r, summary in zip(records, summaries):
    r.write_summary(summary)
  return summaries


def _pack_info(configs, names) -> list[dict]:
  """config.json's `pack` of each packed run: the runs of its program (task, variant name, algo,
  seed, num_seeds) and its learners there [first, last + 1); nothing for a run alone."""
  if len(configs) == 1:
    return [{}]
  runs = [{"task": c.task, "variant": name, "algo": c.algo, "seed": c.seed,
           "num_seeds": c.num_seeds} for c, name in zip(configs, names)]
  ends = np.cumsum([c.num_seeds for c in configs]).tolist()
  return [{"pack": {"runs": runs, "learners": [end - c.num_seeds, end]}}
          for c, end in zip(configs, ends)]


def _resume_point(records, checkpoints, infos) -> Optional[list]:
  """One checkpoint per run to resume from (None: start fresh, no run holds one): the newest good
  one of a single run; the newest iteration every packed run holds and loads."""
  if not any(c.iterations() for c in checkpoints):
    return None
  for r, c, info in zip(records, checkpoints, infos):
    if c.iterations():
      check_same_run(_saved_config(r), info, r.workdir)
  warn = lambda msg: print(msg, file=sys.stderr, flush=True)
  if len(checkpoints) == 1:
    return [checkpoints[0].load_latest(warn=warn)]
  held = [c.iterations() for c in checkpoints]
  common = sorted(set.intersection(*map(set, held)))
  refused = []
  for it in reversed(common):
    try:
      return [c.load(it) for c in checkpoints]
    except CheckpointError as e:
      refused.append(str(e))
      warn(f"refusing checkpoint: {e}; trying the previous iteration every packed run holds")
  what = (f"no usable checkpoint iteration common to the packed runs ({'; '.join(refused)})"
          if refused else "the packed runs hold no checkpoint iteration in common (" + "; ".join(
              f"{c.directory}: {held[k] or 'none'}" for k, c in enumerate(checkpoints)) + ")")
  raise CheckpointError(f"{what}; run them one by one (each resumes from its own checkpoints), "
                        "or pass --overwrite to start them over (this deletes their checkpoints)")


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


def _drive(trainer: Trainer, records: list, checkpoints: list, written: list, ckpts,
           checkpoint_every: int, received: list, progress: bool,
           deadline: Optional[float] = None) -> None:
  """trainer.run with each run's records, TensorBoard events and checkpoints, the stop signal,
  the deadline and a progress bar."""
  config = trainer.config
  tasks, algos = ("+".join(dict.fromkeys(getattr(c, k) for c in trainer.configs))
                  for k in ("task", "algo"))
  events = [TensorBoardEvents(r.workdir, len(w) * config.schedule.t_online)
            for r, w in zip(records, written)]
  s = config.schedule
  bar = (ProgressBar(s.t_initial + trainer.num_iterations * s.t_offline, s.t_initial,
                     trainer.updates, trainer.env_steps, f"{tasks} {algos}")
         if progress else None)
  dispatched = bar and (lambda metrics, updates: bar.dispatched(metrics, updates,
                                                                trainer.env_steps))

  def report(record):
    for k, part in enumerate(split_record(record, trainer.slices)):
      records[k].append(part)
      written[k].append(part)
      events[k].add(part)
      records[k].append_timing(trainer.phase_s)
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
    stop = bool(received) or out_of_time
    due = i % checkpoint_every == 0 or i == trainer.num_iterations or stop
    saves = []
    if due and (ckpts is None or i != ckpts[0].iteration):
      saves = [functools.partial(c.save, i, arrays, copy.deepcopy({**meta, "records": w,
                                                                   "wall_time": elapsed}))
               for c, w, (arrays, meta) in zip(checkpoints, written, trainer.snapshots(host_state))]
    if not stop:  # written while the device trains the next iteration (Trainer.run)
      return (lambda: [save() for save in saves]) if saves else None
    for save in saves:
      save()
    where = _holding([c.path(i) for c in checkpoints], f"iteration {i}")
    if received:
      name = signal.Signals(received[0]).name
      raise RunInterrupted(f"stopped by {name} after the record of iteration {i - 1}; {where}; "
                           "rerun the same command to resume", received[0])
    if out_of_time:
      raise RunPaused(f"the time limit would pass during iteration {i + 1} of "
                      f"{trainer.num_iterations}; {where}; rerun the same command to resume")

  start = time.time() - (ckpts[0].meta["wall_time"] if ckpts is not None else 0.0)
  finished = False
  try:
    trainer.run(report, boundary, start_time=start, dispatched=dispatched)
    finished = True
  except TrainingDiverged as e:
    kept = checkpoints[0].iterations()
    paths = ", ".join(c.path(kept[-1]) for c in checkpoints) if kept else ""
    kept_note = ("no checkpoint was written" if not kept else
                 f"the last good checkpoint, {paths} (iteration {kept[-1]}), is kept"
                 if len(checkpoints) == 1 else
                 f"the last good checkpoints, {paths} (iteration {kept[-1]}), are kept")
    raise TrainingDiverged(f"{e}; {kept_note}") from None
  finally:  # neither raises: the run's own error, if any, is the one reported
    if bar is not None:
      bar.close(finished)
    for e in events:
      e.close()


def _holding(paths: list[str], what: str) -> str:
  """'<path> holds <what>', or for several runs' paths '<path>, <path> hold <what>'."""
  return f"{', '.join(paths)} {'holds' if len(paths) == 1 else 'hold'} {what}"
