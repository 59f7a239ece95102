"""D4RL HDF5 files: read, validate, turn into Q-learning transitions, write.

Layout (D4RL `scripts/generation/mujoco/collect_data.py`): one row per environment step with
`observations`, `actions`, `rewards`, `terminals` (bool, the env fell over before step 1000),
`timeouts` (bool, the 1000th step), and in v1/v2 files `next_observations`, `infos/qpos`,
`infos/qvel` (MuJoCo state before the step), `infos/action_log_probs` and `metadata/*`.
Episodes are stored back to back; a file usually ends inside an episode.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path
from typing import Mapping

import h5py
import numpy as np

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
FLAG_KEYS = ("terminals", "timeouts")
MAX_EPISODE_STEPS = 1000
MODES = ("d4rl", "exact")
_FIX = ("regenerate it with `python -m experiments.make_datasets --task=<task>` "
        "(or re-download the D4RL file)")


class DatasetError(ValueError):
  """A dataset file is missing, unreadable or inconsistent. The message names the fix."""


def _check_readable(path: Path) -> None:
  """Raises DatasetError unless `path` is an existing HDF5 file."""
  if not path.exists():
    raise DatasetError(f"{path} does not exist; {_FIX}.")
  if not path.is_file():
    raise DatasetError(f"{path} is not a file (a directory?); pass the path of the .hdf5 file.")
  if not h5py.is_hdf5(path):
    raise DatasetError(f"{path} is not an HDF5 file (truncated download or wrong file?); {_FIX}.")


@contextlib.contextmanager
def open_hdf5(path):
  """h5py.File(path, 'r') for reading; an unreadable file or chunk (a truncated download, a
  corrupt block) raises DatasetError instead of h5py's OSError."""
  try:
    with h5py.File(path, "r") as f:
      yield f
  except OSError as e:
    raise DatasetError(f"{path} cannot be read ({e}) (truncated download or wrong file?); "
                       f"{_FIX}.") from None


def _dataset_names(f: h5py.File) -> list[str]:
  """Full path names of every dataset in the file, as D4RL's `get_keys` lists them."""
  names = []
  f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
  return names


def read_d4rl(path, keys=None) -> dict[str, np.ndarray]:
  """Reads the raw arrays of a D4RL file, like `OfflineEnv.get_dataset` (no validation).

  `keys` selects datasets by full name ('infos/qpos'); None reads all of them. Missing selected
  keys are left out (validate() reports them). `rewards`, `terminals` and `timeouts` of shape
  (N, 1) are squeezed to (N,). Scalar datasets (metadata) come back as NumPy scalars or bytes.
  """
  path = Path(path)
  _check_readable(path)
  with open_hdf5(path) as f:
    names = _dataset_names(f)
    wanted = names if keys is None else [k for k in keys if k in names]
    arrays = {k: f[k][()] for k in wanted}
  for k in ("rewards",) + FLAG_KEYS:
    if k in arrays and arrays[k].ndim == 2 and arrays[k].shape[1] == 1:
      arrays[k] = arrays[k][:, 0]
  return arrays


def num_rows(path) -> int:
  """Number of steps (rows of `rewards`) in a D4RL file, read without loading the data."""
  path = Path(path)
  _check_readable(path)
  with open_hdf5(path) as f:
    if "rewards" not in f:
      raise DatasetError(f"{path} is missing key 'rewards'; {_FIX}.")
    return len(f["rewards"])


def _row_keys(arrays: Mapping[str, np.ndarray]) -> list[str]:
  """Keys with one row per step (everything but `metadata/*`)."""
  return [k for k in arrays if not k.startswith("metadata/")]


def _check_dim(source: str, key: str, array: np.ndarray, expected: int | None, what: str) -> None:
  """Raises DatasetError unless `array` is [N, d] with d == expected (when given)."""
  if array.ndim != 2:
    raise DatasetError(f"{source}: '{key}' must be 2-D [N, {what}] but has shape {array.shape}; "
                       f"{_FIX}.")
  if expected is not None and array.shape[1] != expected:
    raise DatasetError(f"{source}: '{key}' has {what}={array.shape[1]} but {what}={expected} was "
                       f"expected (the dataset of another env?); load the matching task's file or "
                       f"{_FIX}.")


def validate(arrays: Mapping[str, np.ndarray], source: str, obs_dim: int | None = None,
             act_dim: int | None = None, required=REQUIRED_KEYS) -> None:
  """Raises DatasetError on missing keys, row-count mismatches, wrong dims or NaN/Inf values.

  `source` names the file (or other origin) in the messages.
  """
  for k in required:
    if k not in arrays:
      raise DatasetError(f"{source} is missing key '{k}' (D4RL files need "
                         f"{', '.join(required)}); {_FIX}.")
  rows = _row_keys(arrays)
  n = len(arrays["rewards"])
  if n == 0:
    raise DatasetError(f"{source} has 0 rows; {_FIX}.")
  for k in rows:
    if len(arrays[k]) != n:
      raise DatasetError(f"{source}: key '{k}' has {len(arrays[k])} rows but 'rewards' has {n} "
                         f"(every per-step key needs one row per step); {_FIX}.")
  for k in ("observations", "next_observations"):
    if k in arrays:
      _check_dim(source, k, arrays[k], obs_dim, "obs_dim")
  _check_dim(source, "actions", arrays["actions"], act_dim, "act_dim")
  for k in rows:
    a = arrays[k]
    if np.issubdtype(a.dtype, np.floating):
      bad = ~np.isfinite(a)
      if bad.any():
        first = int(np.argmax(bad.reshape(len(a), -1).any(axis=1)))
        raise DatasetError(f"{source}: key '{k}' contains {int(bad.sum())} NaN/Inf values "
                           f"(first at row {first}); the file is corrupt, {_FIX}.")


def step_counter_timeouts(terminals: np.ndarray, max_steps: int = MAX_EPISODE_STEPS) -> np.ndarray:
  """Rows `qlearning_dataset` treats as final when a file has no `timeouts` key (v0 files).

  D4RL counts steps: a row is final when its counter is max_steps - 1. The counter starts at 0,
  restarts at 0 after a final row but at 1 after a kept terminal row (the loop resets it, then
  increments it). A terminal that lands on a final row is just a final row. The loop here runs
  over terminal rows only; the finals between them are placed by slicing.
  """
  final = np.zeros(len(terminals), dtype=bool)
  start, count0 = 0, 0  # row `start` has counter value `count0`
  for r in np.flatnonzero(terminals):
    first_final = start + max_steps - 1 - count0
    if r >= first_final and (r - first_final) % max_steps == 0:
      continue
    final[first_final:r + 1:max_steps] = True
    start, count0 = r + 1, 1
  final[start + max_steps - 1 - count0::max_steps] = True
  return final


def qlearning_transitions(arrays: Mapping[str, np.ndarray], mode: str = "d4rl"
                          ) -> dict[str, np.ndarray]:
  """Turns raw D4RL arrays into float32 (s, a, r, s', terminal) transitions.

  mode='d4rl' is `d4rl.qlearning_dataset` (terminate_on_end=False), vectorized: rows 0..N-2,
  s' = observations[i+1], rows that are final (timeouts, or the step counter without them) are
  dropped, terminal rows are kept. mode='exact' keeps all N rows with the stored
  `next_observations`, so time-limit rows stay as ordinary transitions (terminals as stored,
  0 on D4RL timeout rows).
  """
  if mode == "exact":
    return {
      "observations": arrays["observations"].astype(np.float32),
      "actions": arrays["actions"].astype(np.float32),
      "rewards": arrays["rewards"].astype(np.float32),
      "next_observations": arrays["next_observations"].astype(np.float32),
      "terminals": (arrays["terminals"] != 0).astype(np.float32),
    }
  if mode != "d4rl":
    raise DatasetError(f"Unknown mode {mode!r}; use one of {MODES}.")
  n = len(arrays["rewards"]) - 1
  terminals = arrays["terminals"][:n] != 0
  if "timeouts" in arrays:
    final = arrays["timeouts"][:n] != 0
  else:
    final = step_counter_timeouts(terminals)
  keep = ~final
  obs = arrays["observations"]
  return {
    "observations": obs[:n][keep].astype(np.float32),
    "actions": arrays["actions"][:n][keep].astype(np.float32),
    "rewards": arrays["rewards"][:n][keep].astype(np.float32),
    "next_observations": obs[1:n + 1][keep].astype(np.float32),
    "terminals": terminals[keep].astype(np.float32),
  }


def load_d4rl(path, mode: str = "d4rl", obs_dim: int | None = None, act_dim: int | None = None
              ) -> dict[str, np.ndarray]:
  """Loads a D4RL file as float32 `observations, actions, rewards, next_observations, terminals`.

  See qlearning_transitions for the two modes. `obs_dim`/`act_dim`, when given, are checked.
  Raises DatasetError when the file is missing, not HDF5, unreadable (truncated, corrupt), lacks
  keys, has rows of different lengths, wrong dims, NaN/Inf values or no usable transition.
  """
  if mode not in MODES:
    raise DatasetError(f"Unknown mode {mode!r}; use one of {MODES}.")
  required = REQUIRED_KEYS + (("next_observations",) if mode == "exact" else ())
  arrays = read_d4rl(path, keys=required + ("timeouts",))
  if mode == "exact" and "next_observations" not in arrays:
    raise DatasetError(f"{path} has no 'next_observations' key, which mode='exact' needs (D4RL v0 "
                       f"files lack it); use mode='d4rl' or {_FIX}.")
  validate(arrays, str(path), obs_dim, act_dim, required)
  transitions = qlearning_transitions(arrays, mode)
  if len(transitions["rewards"]) == 0:
    raise DatasetError(f"{path} has {len(arrays['rewards'])} rows but 0 usable transitions (in "
                       f"mode='d4rl' the last row and time-limit rows are dropped); {_FIX}.")
  return transitions


def episode_ends(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
  """Bool mask of rows that end an episode: terminals or timeouts (step counter without them)."""
  terminals = arrays["terminals"] != 0
  if "timeouts" in arrays:
    return terminals | (arrays["timeouts"] != 0)
  return terminals | step_counter_timeouts(terminals)


def episode_returns(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
  """Undiscounted returns (float64) of the complete episodes; a trailing partial one is left out."""
  ends = np.flatnonzero(episode_ends(arrays))
  totals = np.cumsum(arrays["rewards"], dtype=np.float64)[ends]
  return np.diff(totals, prepend=0.0)


def _as_stored(key: str, value: np.ndarray) -> np.ndarray:
  """The dtype D4RL writes: bool flags, float32 for every other float array."""
  value = np.asarray(value)
  if key in FLAG_KEYS:
    return value != 0
  if np.issubdtype(value.dtype, np.floating):
    return value.astype(np.float32)
  return value


def _flatten(metadata: Mapping, prefix: str) -> dict:
  """{'policy': {'fc0': {'weight': w}}} -> {'metadata/policy/fc0/weight': w}."""
  flat = {}
  for k, v in metadata.items():
    name = f"{prefix}/{k}"
    if isinstance(v, Mapping):
      flat.update(_flatten(v, name))
    else:
      flat[name] = np.bytes_(v.encode()) if isinstance(v, str) else np.asarray(v)
  return flat


def write_d4rl(path, arrays: Mapping[str, np.ndarray], metadata: Mapping | None = None) -> Path:
  """Writes a D4RL-layout HDF5 file atomically (temp file in the same folder, then rename).

  `arrays` maps full key names ('observations', 'infos/qpos', ...) to per-step arrays; they are
  validated first. Flags are stored as bool, other floats as float32, all with gzip. `metadata`
  (nested dict or 'a/b' keys) goes under `metadata/`; strings become fixed-length bytes like
  D4RL's `np.string_`. Returns the path.
  """
  path = Path(path)
  validate(arrays, "arrays passed to write_d4rl")
  entries = {k: _as_stored(k, v) for k, v in arrays.items()}
  entries.update(_flatten(metadata or {}, "metadata"))
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
  try:
    with h5py.File(tmp, "w") as f:
      for k, v in entries.items():
        f.create_dataset(k, data=v, compression="gzip" if v.ndim else None)
    os.replace(tmp, path)
  finally:
    tmp.unlink(missing_ok=True)
  return path


def dataset_checksum(path, chunk_bytes: int = 1 << 20) -> str:
  """Hex sha256 of the file's bytes, read in chunks (for provenance records)."""
  digest = hashlib.sha256()
  with open(path, "rb") as f:
    for chunk in iter(lambda: f.read(chunk_bytes), b""):
      digest.update(chunk)
  return digest.hexdigest()
