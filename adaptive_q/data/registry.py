"""The 15 offline tasks and their cached dataset files.

Files live in `data_dir()` as `<env>_<kind>-v0aq.hdf5`: D4RL's layout and naming style, but our
own version tag, since they come from Gymnasium v5 envs rather than D4RL's mujoco-py v2 ones.
"""
from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np

from adaptive_q.data import generate
from adaptive_q.data.d4rl import DatasetError, load_d4rl, num_rows, write_d4rl

ENVS = ("hopper", "walker2d", "halfcheetah")
KINDS = ("random", "medium", "medium_replay", "medium_expert", "expert")
TASKS = {f"{env}_{kind}": (env, kind) for env in ENVS for kind in KINDS}
ENV_DIMS = {"hopper": (11, 3), "walker2d": (17, 6), "halfcheetah": (17, 6)}  # (obs_dim, act_dim)
VERSION_TAG = "v0aq"
DEFAULT_NUM_TRANSITIONS = 1_000_000
GENERATION_SEED = 0


def data_dir() -> Path:
  """$ADAPTIVE_Q_DATA, else ~/.adaptive_q/datasets."""
  return Path(os.environ.get("ADAPTIVE_Q_DATA", Path.home() / ".adaptive_q" / "datasets"))


def task_spec(task: str) -> tuple[str, str]:
  """(env, kind) of a task name such as 'hopper_medium_replay'."""
  if task not in TASKS:
    raise DatasetError(f"Unknown task {task!r}; valid tasks are: {', '.join(TASKS)}.")
  return TASKS[task]


def dataset_path(task: str) -> Path:
  """`<data_dir>/<env>_<kind>-v0aq.hdf5`."""
  env, kind = task_spec(task)
  return data_dir() / f"{env}_{kind}-{VERSION_TAG}.hdf5"


def _provenance(task: str, num_transitions: int, seed: int) -> dict:
  """What a generated file records under `metadata/` to say how it was made."""
  env, kind = task_spec(task)
  return {"task": task, "env_id": generate.ENV_IDS[env], "kind": kind, "seed": seed,
          "num_transitions": num_transitions, "generator": "adaptive_q.data.generate",
          "policy": "uniform" if kind == "random" else "behaviour",
          "gymnasium_version": gym.__version__, "mujoco_version": mujoco.__version__}


def get_dataset(task: str, num_transitions: int | None = None, progress: bool = True) -> Path:
  """Path of the task's cached file, generating and writing it first when a random one is missing.

  `num_transitions` (default 1,000,000) applies when generating; a cached file of another size
  raises DatasetError rather than being silently reused. Medium/expert kinds need the shipped
  behaviour policies and are built by `experiments.make_datasets`.
  """
  env, kind = task_spec(task)
  path = dataset_path(task)
  if path.exists():
    if num_transitions is not None and num_rows(path) != num_transitions:
      raise DatasetError(f"{path} has {num_rows(path)} rows but num_transitions={num_transitions} "
                         f"was requested; delete the file to regenerate it, or omit "
                         f"num_transitions.")
    return path
  if kind != "random":
    raise DatasetError(f"{path} is missing. {kind} data need the shipped behaviour policies; build "
                       f"it with `python -m experiments.make_datasets --task={task}`.")
  n = num_transitions or DEFAULT_NUM_TRANSITIONS
  arrays = generate.generate_random(env, n, GENERATION_SEED, progress=progress)
  return write_d4rl(path, arrays, _provenance(task, n, GENERATION_SEED))


def load_task(task: str, mode: str = "d4rl") -> dict[str, np.ndarray]:
  """get_dataset + load_d4rl with the task env's obs/act dims checked."""
  env, _ = task_spec(task)
  obs_dim, act_dim = ENV_DIMS[env]
  return load_d4rl(get_dataset(task), mode=mode, obs_dim=obs_dim, act_dim=act_dim)
