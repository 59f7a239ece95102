"""The 15 offline tasks (adaptive_q.envs.tasks.TASKS) and their cached dataset files.

Files live in `data_dir()` as `<env>_<kind>-v0aq.hdf5`: D4RL's layout and naming style, but our
own version tag, since they come from Gymnasium v5 envs rather than D4RL's mujoco-py v2 ones.
A file of another size than the default 1M rows is `<env>_<kind>-n<rows>-v0aq.hdf5`, so the
default name always holds the default dataset.

How each kind is built on first use (D4RL's recipe, notes/formats_envs.md §1.5):
  random         1M steps of uniform actions.
  medium/expert  1M steps of the shipped behaviour policy's stochastic actions
                 (adaptive_q/data/policies/<env>_<level>.npz, see adaptive_q.data.behavior).
  medium_expert  medium cut after its last complete episode, then expert (<= 2M rows).
  medium_replay  the shipped SAC replay buffer at the medium snapshot, unpacked.
A missing artifact raises DatasetError naming `experiments.train_behavior`, which makes it.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import sys
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np

from adaptive_q.data import behavior, generate
from adaptive_q.data.d4rl import DatasetError, load_d4rl, num_rows, read_d4rl, write_d4rl
from adaptive_q.envs.tasks import ENVS, TASKS

VERSION_TAG = "v0aq"
DEFAULT_NUM_TRANSITIONS = 1_000_000
GENERATION_SEED = 0
KIND_SEED_OFFSET = {"random": 0, "medium": 1, "expert": 2}  # distinct env resets per kind


def data_dir() -> Path:
  """$ADAPTIVE_Q_DATA, else ~/.adaptive_q/datasets."""
  return Path(os.environ.get("ADAPTIVE_Q_DATA", Path.home() / ".adaptive_q" / "datasets"))


def policy_dir() -> Path:
  """$ADAPTIVE_Q_POLICY_DIR, else the shipped adaptive_q/data/policies."""
  return Path(os.environ.get("ADAPTIVE_Q_POLICY_DIR", behavior.POLICY_DIR))


def task_spec(task: str) -> tuple[str, str]:
  """(env, kind) of a task name such as 'hopper_medium_replay'."""
  if task not in TASKS:
    raise DatasetError(f"Unknown task {task!r}; valid tasks are: {', '.join(TASKS)}.")
  return TASKS[task]


def dataset_path(task: str, num_transitions: int | None = None) -> Path:
  """`<data_dir>/<env>_<kind>-v0aq.hdf5`, or `...-n<num_transitions>-v0aq.hdf5` for another
  size than the default."""
  env, kind = task_spec(task)
  size = "" if num_transitions in (None, DEFAULT_NUM_TRANSITIONS) else f"-n{num_transitions}"
  return data_dir() / f"{env}_{kind}{size}-{VERSION_TAG}.hdf5"


def _provenance(task: str, num_transitions: int, seed: int, **extra) -> dict:
  """What a generated file records under `metadata/` to say how it was made."""
  env, kind = task_spec(task)
  return {"task": task, "env_id": ENVS[env].gym_id, "kind": kind, "seed": seed,
          "num_transitions": num_transitions, "generator": "adaptive_q.data.generate",
          "policy": "uniform" if kind == "random" else "behaviour",
          "gymnasium_version": gym.__version__, "mujoco_version": mujoco.__version__, **extra}


def _missing(task: str, what: str, n: int | None = None) -> DatasetError:
  env, kind = task_spec(task)
  level = "expert" if kind == "expert" else "medium"
  return DatasetError(
      f"{dataset_path(task, n)} is missing; {task} is built from the shipped behaviour policies "
      f"and {what}. Make them with `{behavior.train_command(env, level)}` (writes "
      f"{policy_dir()}/{env}_{level}*), then build the file with "
      f"`python -m experiments.make_datasets --task={task}`.")


def _policy_info(policy: behavior.BehaviourPolicy) -> dict:
  m = policy.metadata
  return {"behaviour_policy": policy.path.name, "behaviour_policy_sha256": m.get("params_sha256", ""),
          "behaviour_env_steps": m.get("env_steps", -1),
          "behaviour_eval_return_mean": m.get("eval_return_mean", float("nan")),
          "behaviour_command": m.get("command", "")}


def _build_policy(task: str, n: int, progress: bool) -> Path:
  env, kind = task_spec(task)
  try:
    policy = behavior.load_policy(env, kind, policy_dir())
  except DatasetError as e:
    msg = str(e).split("; train it")[0]
    raise _missing(task, msg[0].lower() + msg[1:], n) from None
  seed = GENERATION_SEED + KIND_SEED_OFFSET[kind]
  if progress:
    print(f"Generating {task}: {n} steps of the {kind} policy ({policy.path.name}) -> "
          f"{dataset_path(task, n)}", flush=True)
  arrays = generate.generate_policy_dataset(env, policy.act_fn(), n, seed, progress=progress)
  return write_d4rl(dataset_path(task, n), arrays,
                    _provenance(task, n, seed, **_policy_info(policy)))


def _build_medium_expert(task: str, n: int | None, progress: bool) -> Path:
  env, _ = task_spec(task)
  parts = [read_d4rl(get_dataset(f"{env}_{k}", n, progress)) for k in ("medium", "expert")]
  arrays = generate.stitch_medium_expert(*parts)
  meta = _provenance(task, len(arrays["rewards"]), -1, generator="adaptive_q.data.generate."
                     "stitch_medium_expert (D4RL stitch_dataset.py)",
                     medium_sha256=str(parts[0]["metadata/behaviour_policy_sha256"].decode()),
                     expert_sha256=str(parts[1]["metadata/behaviour_policy_sha256"].decode()))
  return write_d4rl(dataset_path(task, n), arrays, meta)


def _build_medium_replay(task: str) -> Path:
  env, _ = task_spec(task)
  src = behavior.replay_path(env, policy_dir())
  if not src.exists():
    raise _missing(task, f"the replay buffer {src} is missing")
  arrays = behavior.read_replay_buffer(src)
  meta = {k.split("/", 1)[1]: (v.decode() if isinstance(v, bytes) else v)
          for k, v in arrays.items() if k.startswith("metadata/")}
  arrays = {k: v for k, v in arrays.items() if not k.startswith("metadata/")}
  meta = _provenance(task, len(arrays["rewards"]), int(meta.get("seed", -1)),
                     generator="SAC replay buffer (experiments.train_behavior; D4RL "
                     "convert_buffer.py)", policy="SAC training run",
                     buffer_sha256=behavior.file_sha256(src),
                     **{f"behaviour_{k}": v for k, v in meta.items() if k != "seed"})
  return write_d4rl(dataset_path(task), arrays, meta)


def get_dataset(task: str, num_transitions: int | None = None, progress: bool = True) -> Path:
  """Path of the task's cached file, building and writing it first when it is missing.

  `num_transitions` (default 1,000,000) is the size of a random/medium/expert file, and of each
  of the two parts of medium_expert; each size has its own file (dataset_path), and a cached
  file of the wrong size raises DatasetError rather than being silently reused. medium_replay
  has the shipped buffer's size (pass None).
  Policy kinds need the shipped artifacts (`policy_dir()`); DatasetError names the command that
  makes a missing one.
  """
  env, kind = task_spec(task)
  path = dataset_path(task, num_transitions)
  if kind == "medium_replay" and num_transitions is not None:
    raise DatasetError(f"{task} has the fixed size of the shipped replay buffer; call "
                       f"get_dataset({task!r}) without num_transitions.")
  n = num_transitions or DEFAULT_NUM_TRANSITIONS
  if not path.exists():
    with _build_lock(path):
      if not path.exists():  # else another process built it while this one waited
        return _build(task, num_transitions, progress)
  if kind not in ("medium_expert", "medium_replay") and num_rows(path) != n:
    raise DatasetError(f"{path} has {num_rows(path)} rows but {n} were expected (older "
                       f"adaptive_q wrote every size under the default name); delete it to "
                       f"regenerate it, or train on it with --dataset_path={path}.")
  return path


@contextlib.contextmanager
def _build_lock(path: Path):
  """Holds an exclusive lock on `.<file>.lock` beside `path` while this process builds it, so
  that processes asking for one missing file (a lease's dataset builders and its campaign's
  jobs) build it once: the others wait, then read the builder's file."""
  path.parent.mkdir(parents=True, exist_ok=True)
  lock_path = path.with_name(f".{path.name}.lock")
  with open(lock_path, "a") as lock:
    try:
      fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      print(f"waiting for {path}: another process is building it", file=sys.stderr, flush=True)
      fcntl.flock(lock, fcntl.LOCK_EX)
    try:
      yield
    finally:  # removed while held: a later process that locks a new one finds the file there
      lock_path.unlink(missing_ok=True)


def _build(task: str, num_transitions: int | None, progress: bool) -> Path:
  """Builds the task's missing file (get_dataset's recipe per kind); its path."""
  env, kind = task_spec(task)
  path = dataset_path(task, num_transitions)
  n = num_transitions or DEFAULT_NUM_TRANSITIONS
  if kind == "medium_replay":
    return _build_medium_replay(task)
  if kind == "medium_expert":
    return _build_medium_expert(task, num_transitions, progress)
  if kind != "random":
    return _build_policy(task, n, progress)
  if progress:
    print(f"Generating {task}: {n} steps of uniform actions -> {path} (once; cached)",
          file=sys.stderr, flush=True)  # beside the progress bar, off a script's stdout
  arrays = generate.generate_random(env, n, GENERATION_SEED, progress=progress)
  return write_d4rl(path, arrays, _provenance(task, n, GENERATION_SEED))


def load_task(task: str, mode: str = "d4rl") -> dict[str, np.ndarray]:
  """get_dataset + load_d4rl with the task env's obs/act dims checked."""
  env, _ = task_spec(task)
  return load_d4rl(get_dataset(task), mode=mode, obs_dim=ENVS[env].obs_dim,
                   act_dim=ENVS[env].act_dim)
