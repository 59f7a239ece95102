"""Minari 0.5.x datasets (HDF5 storage), written and read with h5py alone.

On disk (Minari `storage/local.py`, `dataset/_storages/hdf5_storage.py`):
  <root>/<dataset_id>/data/metadata.json   dataset metadata (spaces and env spec as JSON strings)
  <root>/<dataset_id>/data/main_data.hdf5  one group `episode_{i}` per episode, holding
      observations [T+1, obs_dim] (reset obs + every post-step obs), actions, rewards,
      terminations, truncations [T], an `infos` group, and attrs id, total_steps, rewards_*.
The real s' is stored at time limits, so `load_minari` returns exact transitions.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import gymnasium as gym
import h5py
import numpy as np

from adaptive_q.data.d4rl import DatasetError, episode_ends, open_hdf5, validate

MAIN_FILE = "main_data.hdf5"
METADATA_FILE = "metadata.json"
# The Minari version recorded in metadata.json: the HDF5 layout written here is that of 0.5.3,
# and both minari 0.5.3 and 0.5.4 accept datasets tagged with it.
MINARI_VERSION = "0.5.3"


def minari_root(root=None) -> Path:
  """The datasets root: `root`, else $MINARI_DATASETS_PATH, else ~/.minari/datasets."""
  if root is not None:
    return Path(root)
  return Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))


def _serialize_box(space: gym.spaces.Box) -> str:
  """Minari's `serialize_space` for a Box (json writes +-inf as Infinity)."""
  if not isinstance(space, gym.spaces.Box):
    raise DatasetError(f"Only Box spaces are supported, got {space}.")
  return json.dumps({"type": "Box", "dtype": str(space.dtype), "shape": list(space.shape),
                     "low": space.low.tolist(), "high": space.high.tolist()})


def d4rl_to_minari(arrays: Mapping[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
  """Splits raw D4RL arrays (with `next_observations`) into Minari episodes.

  Episodes end at terminals or timeouts; observations get the last stored next observation
  appended (T+1 rows). A trailing unfinished episode is kept with truncations[-1] = True, as
  Minari's DataCollector marks an episode cut short.
  """
  if "next_observations" not in arrays:
    raise DatasetError("d4rl_to_minari needs 'next_observations' (D4RL v0 files lack it); "
                       "regenerate the dataset with `python -m experiments.make_datasets`.")
  n = len(arrays["rewards"])
  ends = episode_ends(arrays)
  bounds = np.flatnonzero(ends) + 1
  if len(bounds) == 0 or bounds[-1] != n:
    bounds = np.append(bounds, n)
  terminals = arrays["terminals"] != 0
  episodes, start = [], 0
  for stop in bounds:
    truncations = ends[start:stop] & ~terminals[start:stop]
    truncations[-1] |= not ends[stop - 1]
    episodes.append({
      "observations": np.concatenate([arrays["observations"][start:stop],
                                      arrays["next_observations"][stop - 1:stop]]),
      "actions": arrays["actions"][start:stop],
      "rewards": arrays["rewards"][start:stop],
      "terminations": terminals[start:stop],
      "truncations": truncations,
    })
    start = stop
  return episodes


def _check_episode(source: str, i: int, ep: Mapping[str, np.ndarray]) -> int:
  """Returns the episode's step count T; raises DatasetError on inconsistent lengths."""
  t = len(ep["actions"])
  if t == 0 or len(ep["observations"]) != t + 1:
    raise DatasetError(f"{source}: episode {i} has {len(ep['observations'])} observations and {t} "
                       f"actions; Minari episodes need T >= 1 actions and T+1 observations.")
  for k in ("rewards", "terminations", "truncations"):
    if len(ep[k]) != t:
      raise DatasetError(f"{source}: episode {i}: '{k}' has {len(ep[k])} rows, expected {t}.")
  return t


def _write_episodes(file_path: Path, episodes: Sequence[Mapping], obs_dtype, act_dtype) -> int:
  """Writes `episode_{i}` groups as Minari's HDF5Storage does; returns the total step count."""
  total = 0
  with h5py.File(file_path, "w", track_order=True) as f:
    for i, ep in enumerate(episodes):
      t = _check_episode("write_minari", i, ep)
      g = f.create_group(f"episode_{i}")
      g.attrs["id"] = i
      g.attrs["total_steps"] = t
      data = {
        "observations": np.asarray(ep["observations"], dtype=obs_dtype),
        "actions": np.asarray(ep["actions"], dtype=act_dtype),
        "rewards": np.asarray(ep["rewards"], dtype=np.float64),
        "terminations": np.asarray(ep["terminations"], dtype=bool),
        "truncations": np.asarray(ep["truncations"], dtype=bool),
      }
      for k, v in data.items():
        g.create_dataset(k, data=v, chunks=True, maxshape=(None,) + v.shape[1:])
      g.create_group("infos")
      r = data["rewards"]
      g.attrs.update({"rewards_sum": r.sum(), "rewards_mean": r.mean(), "rewards_std": r.std(),
                      "rewards_max": r.max(), "rewards_min": r.min()})
      total += t
  return total


def _size_mb(folder: Path) -> float:
  """Minari's `get_size`: the folder's file sizes in MB, rounded to 0.1."""
  return float(np.round(sum(p.stat().st_size for p in folder.glob("**/*")) / 1e6, 1))


def write_minari(root, dataset_id: str, episodes: Iterable[Mapping[str, np.ndarray]],
                 env_spec_id: str, ref_min_score: float | None = None,
                 ref_max_score: float | None = None, algorithm_name: str | None = None,
                 author: str | None = None, description: str | None = None,
                 requirements: Sequence[str] | None = None, overwrite: bool = False) -> Path:
  """Writes `<root>/<dataset_id>/data/{metadata.json, main_data.hdf5}` in Minari 0.5.x layout.

  `episodes` are dicts with observations [T+1, obs_dim], actions, rewards, terminations and
  truncations [T] (see d4rl_to_minari). Arrays are stored in the dtypes of the Gymnasium env's
  spaces (`env_spec_id`, e.g. 'Hopper-v5'), as Minari's DataCollector stores them. Reference
  scores are written only together (Minari reads them for get_normalized_score). The data folder
  is built next to its final place and renamed into it. Returns the data folder.
  """
  if (ref_min_score is None) != (ref_max_score is None):
    raise DatasetError("Pass both ref_min_score and ref_max_score, or neither.")
  data_dir = minari_root(root) / dataset_id / "data"
  if data_dir.exists() and not overwrite:
    raise DatasetError(f"A Minari dataset already exists at {data_dir}; delete it or pass "
                       f"overwrite=True.")
  env = gym.make(env_spec_id)
  obs_space, act_space, spec_json = env.observation_space, env.action_space, env.spec.to_json()
  env.close()
  tmp = data_dir.with_name(f".data.tmp-{os.getpid()}")
  shutil.rmtree(tmp, ignore_errors=True)
  tmp.mkdir(parents=True)
  try:
    episodes = list(episodes)
    total_steps = _write_episodes(tmp / MAIN_FILE, episodes, obs_space.dtype, act_space.dtype)
    metadata = {
      "dataset_id": dataset_id, "total_episodes": len(episodes), "total_steps": total_steps,
      "data_format": "hdf5", "jpeg_encoding": False,
      "observation_space": _serialize_box(obs_space), "action_space": _serialize_box(act_space),
      "env_spec": spec_json, "minari_version": MINARI_VERSION,
    }
    optional = {"algorithm_name": algorithm_name, "author": [author] if author else None,
                "description": description,
                "requirements": list(requirements) if requirements else None}
    metadata.update({k: v for k, v in optional.items() if v is not None})
    if ref_max_score is not None:
      metadata.update(ref_min_score=float(ref_min_score), ref_max_score=float(ref_max_score),
                      num_episodes_average_score=100)
    metadata["dataset_size"] = _size_mb(tmp)
    (tmp / METADATA_FILE).write_text(json.dumps(metadata))
    if data_dir.exists():
      shutil.rmtree(data_dir)
    os.replace(tmp, data_dir)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  return data_dir


def _data_dir(path_or_id, root) -> Path:
  """Resolves a dataset folder, its `data` folder, or a dataset id under the root."""
  p = Path(path_or_id)
  candidates = [p / "data", p] if p.is_dir() else [minari_root(root) / str(path_or_id) / "data"]
  for c in candidates:
    if (c / METADATA_FILE).exists():
      return c
  raise DatasetError(f"No Minari dataset at {candidates[0]} (no {METADATA_FILE}); pass a dataset "
                     f"folder or an id under {minari_root(root)} (set root= or "
                     f"$MINARI_DATASETS_PATH), or export one with `python -m "
                     f"experiments.make_datasets --minari_export_dir=...`.")


def load_minari(path_or_id, root=None, obs_dim: int | None = None, act_dim: int | None = None
                ) -> dict[str, np.ndarray]:
  """Loads a Minari HDF5 dataset as float32 transitions, like load_d4rl(mode='exact').

  Returns observations, actions, rewards, next_observations (the stored s', also at time limits)
  and terminals (= terminations; truncations are not terminal), episodes concatenated in order.
  `obs_dim`/`act_dim`, when given, are checked; NaN/Inf values raise DatasetError.
  """
  data_dir = _data_dir(path_or_id, root)
  metadata = json.loads((data_dir / METADATA_FILE).read_text())
  if metadata.get("data_format", "hdf5") != "hdf5":
    raise DatasetError(f"{data_dir} uses data_format={metadata['data_format']!r}; only 'hdf5' "
                       f"is supported. Convert it with minari (data_format='hdf5').")
  parts = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals")}
  with open_hdf5(data_dir / MAIN_FILE) as f:
    for i in range(int(metadata["total_episodes"])):
      g = f[f"episode_{i}"]
      if not isinstance(g["observations"], h5py.Dataset):
        raise DatasetError(f"{data_dir}: episode_{i} has dict/tuple observations; only Box "
                           f"observation spaces are supported.")
      ep = {k: g[k][()] for k in ("observations", "actions", "rewards", "terminations",
                                  "truncations")}
      _check_episode(str(data_dir), i, ep)
      parts["observations"].append(ep["observations"][:-1])
      parts["next_observations"].append(ep["observations"][1:])
      parts["actions"].append(ep["actions"])
      parts["rewards"].append(ep["rewards"])
      parts["terminals"].append(ep["terminations"])
  if not parts["rewards"]:
    raise DatasetError(f"{data_dir} holds no episodes.")
  out = {k: np.concatenate(v).astype(np.float32) for k, v in parts.items()}
  validate(out, str(data_dir), obs_dim, act_dim)
  return out
