"""Checkpoints: everything a run needs to continue exactly, taken at iteration boundaries.

A boundary is the moment iteration k's training has finished and its evaluation has not run
(`Trainer.run`): the records of iterations 0..k-1 are written, the device is idle. Layout:

  <workdir>/checkpoints/iter_000007/   k = 7; the last `keep` (2) checkpoints are kept
    arrays.npz   state*       learner state of every seed (params, targets, optimiser states)
                 key          the loop's JAX key
                 online/*     every online transition of every seed, in arrival order [S, n, ...]
                 collectors*  the env backend's own (EnvBackend.save_collectors): gymnasium:
                              each collector env's last obs, episode return and full MuJoCo
                              integration state; mjx: the collector pytree
    meta.json    format version, iteration, counters, wall time, the records written so far,
                 iteration k's training record (its evaluation runs on resume), collector RNG
                 states and TimeLimit step counters (gymnasium), and arrays.npz's size and sha256. Last.

The offline dataset is not copied: config.json records its sha256 and a resume with another
dataset is refused. The device replay is rebuilt from the dataset plus `online/*`: each OORB
buffer holds "the last `capacity` rows ever added", so re-adding the same rows in order gives the
same logical content.

Writes are atomic (a `.tmp-*` folder, fsynced, renamed to `iter_*`), so a folder named `iter_*`
is complete unless damaged later; loading checks the format version, the size and the sha256,
and `load_latest` falls back to the previous checkpoint when the newest is refused.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import re
import shutil
import tempfile
from typing import Any, Callable, Mapping, Optional

import jax
import numpy as np

FORMAT_VERSION = 1
ARRAYS, META = "arrays.npz", "meta.json"
_NAME = re.compile(r"^iter_(\d{6,})$")
_START_OVER = "pass --overwrite to start the run over (this deletes its checkpoints)"


class CheckpointError(RuntimeError):
  """A checkpoint cannot be used (damaged, another format version, or another run's)."""


class ConfigMismatch(CheckpointError):
  """The workdir's run was made with another configuration than the current one."""


@dataclasses.dataclass
class Checkpoint:
  path: str
  meta: dict[str, Any]
  arrays: dict[str, np.ndarray]

  @property
  def iteration(self) -> int:
    return int(self.meta["iteration"])


def _sha256(data: bytes) -> str:
  return hashlib.sha256(data).hexdigest()


def _fsync_dir(path: str) -> None:
  fd = os.open(path, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


def _write(path: str, data: bytes) -> None:
  with open(path, "wb") as f:
    f.write(data)
    f.flush()
    os.fsync(f.fileno())


class Checkpointer:
  """The checkpoints of one run, in `directory` (created on the first save)."""

  def __init__(self, directory: str, keep: int = 2):
    if keep < 1:
      raise ValueError(f"keep={keep} must be >= 1")
    self.directory, self.keep = directory, keep

  def path(self, iteration: int) -> str:
    return os.path.join(self.directory, f"iter_{iteration:06d}")

  def iterations(self) -> list[int]:
    """Iterations of the checkpoint folders present, oldest first (not yet verified)."""
    if not os.path.isdir(self.directory):
      return []
    found = (_NAME.match(name) for name in os.listdir(self.directory))
    return sorted(int(m.group(1)) for m in found if m)

  def save(self, iteration: int, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> str:
    """Writes checkpoint `iteration` atomically (replacing a refused one of the same number),
    then deletes all but the newest `keep`. Returns its path."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    data = buffer.getvalue()
    meta = {"format_version": FORMAT_VERSION, "iteration": iteration, **meta,
            "arrays": {"file": ARRAYS, "bytes": len(data), "sha256": _sha256(data)}}
    final, tmp = self.path(iteration), None
    try:
      os.makedirs(self.directory, exist_ok=True)
      tmp = tempfile.mkdtemp(prefix=".tmp-", dir=self.directory)
      _write(os.path.join(tmp, ARRAYS), data)
      _write(os.path.join(tmp, META), (json.dumps(meta) + "\n").encode())
      _fsync_dir(tmp)
      if os.path.exists(final):
        shutil.rmtree(final)
      os.rename(tmp, final)
      _fsync_dir(self.directory)
    except OSError as e:
      older = [it for it in self.iterations() if it != iteration]
      kept = ("the older checkpoints are intact" if older else
              "no earlier checkpoint exists, so the rerun starts the run over")
      raise CheckpointError(f"cannot write checkpoint {final} ({e.strerror or e}); {kept}: free "
                            "disk space or fix the folder's permissions, then rerun the same "
                            "command") from None
    finally:
      if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    self._prune()
    return final

  def _prune(self) -> None:
    """Deletes all but the newest `keep` checkpoints, and temp folders of interrupted saves."""
    for it in self.iterations()[:-self.keep]:
      shutil.rmtree(self.path(it), ignore_errors=True)
    for name in os.listdir(self.directory):
      if name.startswith(".tmp-"):
        shutil.rmtree(os.path.join(self.directory, name), ignore_errors=True)

  def load(self, iteration: int) -> Checkpoint:
    """Reads and verifies checkpoint `iteration`; raises CheckpointError naming the problem."""
    path = self.path(iteration)
    try:
      with open(os.path.join(path, META)) as f:
        meta = json.load(f)
    except FileNotFoundError:
      raise CheckpointError(f"{path} has no {META} (an incomplete or damaged checkpoint)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
      raise CheckpointError(f"{path}/{META} is corrupt ({e})") from None
    version = meta.get("format_version") if isinstance(meta, dict) else None
    if version != FORMAT_VERSION:
      raise CheckpointError(
          f"{path} has checkpoint format version {version}, but this adaptive_q reads version "
          f"{FORMAT_VERSION}; resume it with the adaptive_q commit that wrote it (see the "
          f"workdir's config.json), or {_START_OVER}")
    try:
      with open(os.path.join(path, ARRAYS), "rb") as f:
        data = f.read()
    except FileNotFoundError:
      raise CheckpointError(f"{path} has no {ARRAYS} (a damaged checkpoint)") from None
    expected = meta.get("arrays")
    if not isinstance(expected, dict) or not {"bytes", "sha256"} <= set(expected):
      raise CheckpointError(f"{path}/{META} lacks the size and sha256 of {ARRAYS} (damaged)")
    if len(data) != expected["bytes"]:
      raise CheckpointError(f"{path}/{ARRAYS} is truncated or damaged: {len(data)} bytes, "
                            f"{expected['bytes']} were written")
    if _sha256(data) != expected["sha256"]:
      raise CheckpointError(f"{path}/{ARRAYS} is corrupt: its sha256 differs from the one "
                            "recorded when it was written")
    with np.load(io.BytesIO(data)) as npz:
      arrays = {k: npz[k] for k in npz.files}
    return Checkpoint(path, meta, arrays)

  def load_latest(self, warn: Callable[[str], None]) -> Optional[Checkpoint]:
    """The newest checkpoint that verifies (`warn` hears of each refused newer one); None when
    there is none at all; CheckpointError when every one is refused."""
    refused = []
    for it in reversed(self.iterations()):
      try:
        return self.load(it)
      except CheckpointError as e:
        refused.append(str(e))
        warn(f"refusing checkpoint: {e}; trying the previous one")
    if refused:
      raise CheckpointError(f"no usable checkpoint in {self.directory}: {'; '.join(refused)}. "
                            f"Restore a good checkpoint there, or {_START_OVER}")
    return None

  def clear(self) -> None:
    shutil.rmtree(self.directory, ignore_errors=True)


# ---- pytrees <-> named arrays ---------------------------------------------------------------
def tree_to_arrays(prefix: str, tree) -> dict[str, np.ndarray]:
  """{prefix + key path: leaf} for every leaf of `tree` (on the host)."""
  leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))[0]
  return {prefix + jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def tree_from_arrays(prefix: str, template, arrays: Mapping[str, np.ndarray], source: str):
  """The inverse of tree_to_arrays, shaped like `template`; every leaf's name, shape and dtype
  must match (a mismatch means the checkpoint is another configuration's)."""
  leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
  names = [prefix + jax.tree_util.keystr(path) for path, _ in leaves]
  stored = {k for k in arrays if k.startswith(prefix)}
  if stored != set(names):
    raise CheckpointError(f"{source} holds {prefix} leaves {sorted(stored ^ set(names))[:4]} that "
                          f"the current configuration does not build (or lacks ones it does); "
                          f"resume with the run's original configuration, or {_START_OVER}")
  values = []
  for name, (_, leaf) in zip(names, leaves):
    value = arrays[name]
    if value.shape != np.shape(leaf) or value.dtype != leaf.dtype:
      raise CheckpointError(f"{source}: {name} is {value.dtype}{list(value.shape)} but the current "
                            f"configuration builds {leaf.dtype}{list(np.shape(leaf))}; resume with "
                            f"the run's original configuration, or {_START_OVER}")
    values.append(value)
  return jax.tree_util.tree_unflatten(treedef, values)


# ---- collector state (each backend saves and restores its own: EnvBackend.save_collectors) ----
def collector_arrays(env, collectors) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
  """(arrays, JSON-able meta) of the collector state of backend `env`."""
  arrays, meta = env.save_collectors(collectors)
  return arrays, {"kind": env.kind, **meta}


def restore_collectors(env, template, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any],
                       source: str):
  """Freshly initialised collectors (`template`) of backend `env` set to the checkpointed state."""
  if meta["kind"] != env.kind:
    raise CheckpointError(f"{source} holds {meta['kind']} collectors but this run uses the "
                          f"{env.kind} backend; resume with --env_backend={meta['kind']}")
  try:
    return env.restore_collectors(template, arrays, meta, source)
  except ValueError as e:
    raise CheckpointError(f"{source}: {e}; resume with the original versions, or "
                          f"{_START_OVER}") from None


# ---- the run's identity -----------------------------------------------------------------------
# config.json entries that must match for a resume to continue the same run.
RESUME_KEYS = ("config", "profile", "env_backend", "precision", "dataset.mode", "dataset.rows",
               "dataset.sha256")


def _flatten(tree: Mapping, prefix: str = "") -> dict[str, Any]:
  out = {}
  for k, v in tree.items():
    if isinstance(v, Mapping):
      out.update(_flatten(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


def config_differences(saved: Mapping, current: Mapping) -> list[str]:
  """'key: saved -> current' for each RESUME_KEYS entry (flattened) that differs."""
  saved, current = _flatten(saved), _flatten(json.loads(json.dumps(current)))
  keys = sorted(k for k in set(saved) | set(current)
                if any(k == r or k.startswith(r + ".") for r in RESUME_KEYS))
  missing = "<absent>"
  return [f"{k}: {saved.get(k, missing)!r} in config.json, {current.get(k, missing)!r} now"
          for k in keys if saved.get(k, missing) != current.get(k, missing)]


def check_same_run(saved: Optional[Mapping], current: Mapping, workdir: str) -> None:
  """Raises ConfigMismatch unless `current` continues the run that `saved` (its config.json)
  describes."""
  if saved is None:
    raise ConfigMismatch(f"{workdir} has checkpoints but no config.json, so the run they belong to "
                         f"is unknown; restore config.json, or {_START_OVER}")
  differences = config_differences(saved, current)
  if differences:
    raise ConfigMismatch(f"cannot resume the run in {workdir}: its configuration differs in "
                         f"{'; '.join(differences)}. Resume with the original flags and dataset, "
                         f"use another --workdir, or {_START_OVER}")
