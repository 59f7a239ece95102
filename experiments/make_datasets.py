"""Builds and caches offline datasets, prints one summary line each, optionally exports to Minari.

  python -m experiments.make_datasets --task=hopper_random                   (1M rows)
  python -m experiments.make_datasets --task=hopper_random --profile=quick   (100K rows)
  python -m experiments.make_datasets --task=walker2d_medium_replay
  python -m experiments.make_datasets --all --envs=walker2d
  python -m experiments.make_datasets --all --num_transitions=1000000 --minari_export_dir=/tmp/m

random: uniform actions. medium / expert: 1M steps of the shipped behaviour policy's stochastic
actions (adaptive_q/data/policies/<env>_<level>.npz); medium_expert: the two stitched;
medium_replay: the shipped SAC replay buffer. The policies and buffers come from
`python -m experiments.train_behavior --env=<env> [--expert]`; a missing one is reported with
that command. `python -m experiments.dataset_table` tabulates what was built.
"""
from __future__ import annotations

import sys

from absl import app, flags

from adaptive_q import config as config_lib
from adaptive_q import data
from adaptive_q.envs.tasks import ENVS

_TASK = flags.DEFINE_string("task", None, f"One of: {', '.join(data.TASKS)}.")
_ALL = flags.DEFINE_bool("all", False, "Build every task (those that cannot be built are listed).")
_ENVS = flags.DEFINE_list("envs", None, "With --all: only these envs' tasks (e.g. walker2d,hopper).")
_NUM = flags.DEFINE_integer("num_transitions", None, "Rows to generate (default: --profile's "
                           "size); another size than 1M is cached under its own name, "
                           "<task>-n<rows>-v0aq.hdf5.")
_PROFILE = flags.DEFINE_enum("profile", "paper", tuple(config_lib.PROFILES),
                             "Build the size this experiments.run profile reads (paper: 1M rows; "
                             "quick: 100K).")
_MINARI = flags.DEFINE_string("minari_export_dir", None,
                              "Also export each dataset as Minari 'adaptive_q/<env>/<kind>-v0' "
                              "under this root.")


def summary(task: str, path, arrays: dict) -> str:
  """One line: rows, episodes, mean/min/max complete-episode return, D4RL-normalized mean."""
  env, _ = data.TASKS[task]
  returns = data.episode_returns(arrays)
  if len(returns) == 0:
    stats = "no complete episode"
  else:
    stats = (f"return mean {returns.mean():.1f} min {returns.min():.1f} max {returns.max():.1f} "
             f"normalized {data.normalized_score(env, returns.mean()):.1f}")
  return (f"{task}: {len(arrays['rewards'])} rows, {len(returns)} episodes, {stats}, {path}, "
          f"sha256 {data.dataset_checksum(path)[:16]}")


def export_minari(task: str, arrays: dict, root: str) -> None:
  """Writes the task as Minari dataset 'adaptive_q/<env>/<kind with dashes>-v0'."""
  env, kind = data.TASKS[task]
  lo, hi = data.reference_scores(env)
  dataset_id = f"adaptive_q/{env}/{kind.replace('_', '-')}-v0"
  out = data.write_minari(root, dataset_id, data.d4rl_to_minari(arrays), ENVS[env].gym_id,
                          ref_min_score=lo, ref_max_score=hi, algorithm_name="adaptive_q",
                          overwrite=True)
  print(f"  minari {dataset_id} -> {out}")


def build(task: str) -> None:
  """Gets (generating if needed) one task's dataset, prints its summary, exports it."""
  n = config_lib.dataset_transitions(task, _PROFILE.value)
  if data.TASKS[task][1] != "medium_replay" and _NUM.value is not None:  # fixed size
    n = _NUM.value
  path = data.get_dataset(task, num_transitions=n)
  arrays = data.read_d4rl(path, keys=("observations", "actions", "rewards", "next_observations",
                                      "terminals", "timeouts"))
  print(summary(task, path, arrays), flush=True)
  if not any(path == data.dataset_path(task, config_lib.dataset_transitions(task, p))
             for p in config_lib.PROFILES):
    print(f"  no profile's size, so experiments.run does not pick it up: train on it with "
          f"`python -m experiments.run --config={task} --dataset_path={path}`", flush=True)
  if _MINARI.value:
    export_minari(task, arrays, _MINARI.value)


def main(argv):
  del argv
  if _ALL.value == (_TASK.value is not None):
    raise app.UsageError("Pass exactly one of --task=<name> or --all.")
  if _ENVS.value and not _ALL.value:
    raise app.UsageError("--envs filters --all; with --task, name the task alone.")
  unknown = set(_ENVS.value or ()) - set(data.registry.ENVS)
  if unknown:
    raise app.UsageError(f"unknown env(s) {sorted(unknown)}; valid: {', '.join(data.registry.ENVS)}")
  tasks = ([t for t, (e, _) in data.TASKS.items() if not _ENVS.value or e in _ENVS.value]
           if _ALL.value else [_TASK.value])
  failed = []
  for task in tasks:
    try:
      build(task)
    except data.DatasetError as e:
      if not _ALL.value:
        raise
      failed.append(task)
      print(f"{task}: not built: {e}", flush=True)
  if failed:
    print(f"{len(failed)} of {len(tasks)} tasks not built: {', '.join(failed)}")
    sys.exit(1)


if __name__ == "__main__":
  app.run(main)
