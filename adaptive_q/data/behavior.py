"""Shipped behaviour policies and replay buffers: the inputs of the medium/expert datasets.

D4RL (notes/formats_envs.md §1.5) trains SAC online and keeps two snapshots of the run:
  medium         the actor once its evaluation return reaches ~1/3 of expert (our
                 `experiments.train_behavior --medium_fraction`, default 1/3 of D4RL's
                 REF_MAX_SCORE); medium data = 1M transitions of that policy's *stochastic*
                 actions (`collect_data.py`, `distr.sample()`).
  medium_replay  the SAC replay buffer at the medium snapshot (`convert_buffer.py`): every
                 transition collected up to then. It cannot be regenerated from a policy.
  expert         the actor at (or closest to) expert level; expert data = 1M stochastic steps.
  medium_expert  medium cut after its last complete episode, then expert (`stitch_dataset.py`).

Artifacts, in `POLICY_DIR` (adaptive_q/data/policies/), made by `experiments.train_behavior`:
  <env>_<level>.npz    actor params, keys 'Dense_<i>/kernel' [in, out] and 'Dense_<i>/bias'
                       (float32; the last layer outputs [mean, log_std]), level medium|expert.
  <env>_<level>.json   metadata: env, seed, env_steps, eval returns, command, versions, sha256.
  <env>_medium_replay.hdf5  the buffer, compactly (see `write_replay_buffer`).

Why medium-replay is shipped rather than regenerated: regeneration means re-running the whole
SAC run (about an hour of CPU for hopper) with a bit-identical pipeline, and that holds only on
the same machine and software. Measured (hopper, 3K steps, this 2-core CPU): two runs with the
same seed and threads gave bit-identical buffers and params; the same run with XLA's CPU
thread pool off (--xla_cpu_multi_thread_eigen=false, one core) already differed in the first
action collected after the first 1K updates (row 1000), with params 0.15 apart after 2K
updates. Another CPU (vector width), thread count, or jax/XLA/MuJoCo version does the same, so a
"regenerated" buffer would be another dataset under the same name. The buffer is a few MB
(~55 B/row), so it is shipped: gzip-9 + shuffle HDF5, `observations` rebuilt bit-exactly from
infos/qpos+qvel and `next_observations` from the next row (see `write_replay_buffer`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Mapping

import h5py
import numpy as np

from adaptive_q.data.d4rl import DatasetError, open_hdf5
from adaptive_q.networks import numpy_tanh_gaussian_dist
from adaptive_q.envs.tasks import ENVS

POLICY_DIR = Path(__file__).resolve().parent / "policies"
LEVELS = ("medium", "expert")
REPLAY_FORMAT = "adaptive_q.behavior.replay/1"
_HALF_LOG_2PI = 0.5 * np.log(2.0 * np.pi)


def train_command(env: str, level: str) -> str:
  """The command that makes the artifacts of (env, level)."""
  expert = " --expert" if level == "expert" else ""
  return f"python -m experiments.train_behavior --env={env}{expert}"


def policy_paths(env: str, level: str, policy_dir=None) -> tuple[Path, Path]:
  """(<env>_<level>.npz, <env>_<level>.json) in `policy_dir` (default POLICY_DIR)."""
  d = Path(policy_dir) if policy_dir is not None else POLICY_DIR
  return d / f"{env}_{level}.npz", d / f"{env}_{level}.json"


def replay_path(env: str, policy_dir=None) -> Path:
  d = Path(policy_dir) if policy_dir is not None else POLICY_DIR
  return d / f"{env}_medium_replay.hdf5"


def file_sha256(path) -> str:
  return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ---- the NumPy tanh-Gaussian actor ------------------------------------------------------------
def _layers(params: Mapping) -> list[tuple[np.ndarray, np.ndarray]]:
  """[(kernel, bias)] of Dense_0, Dense_1, ... from flat ('Dense_0/kernel') or nested params."""
  out, i = [], 0
  while True:
    name = f"Dense_{i}"
    if name in params:
      layer = params[name]
      out.append((np.asarray(layer["kernel"], np.float32), np.asarray(layer["bias"], np.float32)))
    elif f"{name}/kernel" in params:
      out.append((np.asarray(params[f"{name}/kernel"], np.float32),
                  np.asarray(params[f"{name}/bias"], np.float32)))
    else:
      break
    i += 1
  if len(out) < 2:
    raise ValueError("actor params need at least two Dense layers (Dense_0, Dense_1, ...)")
  return out


def flatten_params(params: Mapping) -> dict[str, np.ndarray]:
  """Flax actor params {'Dense_i': {'kernel', 'bias'}} (one seed) -> {'Dense_i/kernel': ...}."""
  return {f"Dense_{i}/{k}": v for i, (kern, bias) in enumerate(_layers(params))
          for k, v in (("kernel", kern), ("bias", bias))}


def unflatten_params(flat: Mapping) -> dict:
  """The inverse of `flatten_params`: Flax's nested layout (what TanhGaussianActor applies)."""
  return {f"Dense_{i}": {"kernel": k, "bias": b} for i, (k, b) in enumerate(_layers(flat))}


def tanh_gaussian_log_prob(pre: np.ndarray, eps: np.ndarray, log_std: np.ndarray) -> np.ndarray:
  """log pi(tanh(pre)) summed over action dims; the formula of TanhGaussianActor.sample
  (log N(eps) - log_std - log(1 - tanh(pre)^2) in the stable 2(log2 - pre - softplus(-2pre)))."""
  pre, eps, log_std = (np.asarray(x, np.float64) for x in (pre, eps, log_std))
  log_det = 2.0 * (np.log(2.0) - pre - np.logaddexp(0.0, -2.0 * pre))
  return np.sum(-0.5 * eps ** 2 - log_std - _HALF_LOG_2PI - log_det, axis=-1)


@dataclasses.dataclass
class NumpyActor:
  """TanhGaussianActor (default log-std floor) of one seed's params, on the host: its
  `numpy_tanh_gaussian_dist`. Actions are float32 like act_numpy's."""
  params: dict  # {'Dense_i': {'kernel', 'bias'}} float32

  @classmethod
  def from_params(cls, params: Mapping) -> "NumpyActor":
    return cls(unflatten_params(params))

  @property
  def obs_dim(self) -> int:
    return self.params["Dense_0"]["kernel"].shape[0]

  @property
  def act_dim(self) -> int:
    return self.params[f"Dense_{len(self.params) - 1}"]["kernel"].shape[1] // 2

  def _dist(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return numpy_tanh_gaussian_dist(self.params, obs)

  def mode(self, obs: np.ndarray) -> np.ndarray:
    return np.tanh(self._dist(obs)[0])

  def sample_with_noise(self, obs: np.ndarray, eps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(tanh(mean + std * eps) float32, log prob float32) for given standard-normal noise."""
    mean, log_std = self._dist(obs)
    eps = np.asarray(eps, np.float32)
    pre = mean + np.exp(log_std) * eps
    return np.tanh(pre), tanh_gaussian_log_prob(pre, eps, log_std).astype(np.float32)

  def sample(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Draws the noise as act_numpy does (rng.standard_normal(mean.shape), cast to float32)."""
    shape = np.shape(obs)[:-1] + (self.act_dim,)
    return self.sample_with_noise(obs, rng.standard_normal(shape).astype(np.float32))

  def log_prob(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """log pi(a|s) of given actions (float64; actions are clipped just inside (-1, 1))."""
    mean, log_std = self._dist(obs)
    a = np.clip(np.asarray(actions, np.float64), -1 + 1e-7, 1 - 1e-7)
    pre = np.arctanh(a)
    eps = (pre - mean) / np.exp(log_std.astype(np.float64))
    return tanh_gaussian_log_prob(pre, eps, log_std)

  def act_fn(self):
    """The `generate.ActFn` of this policy: stochastic samples and their log probs."""
    return lambda obs, rng: self.sample(obs, rng)


class LogProbPolicy:
  """Wraps a TanhGaussianActor for `EnvBackend.collect`: the same actions as its act_numpy
  (same noise draws, same float32 arithmetic), and it records each call's log probs."""

  def __init__(self, actor):
    self.actor = actor
    self.log_probs: list[np.ndarray] = []

  def act_numpy(self, params, obs, rng, deterministic):
    if deterministic:
      return self.actor.act_numpy(params, obs, rng, True)
    # TanhGaussianActor.act_numpy, keeping eps and log_std for the log prob.
    mean, log_std = self.actor.numpy_dist(params, obs)
    eps = rng.standard_normal(mean.shape).astype(np.float32)
    pre = mean + np.exp(log_std) * eps
    self.log_probs.append(tanh_gaussian_log_prob(pre, eps, log_std).astype(np.float32))
    return np.tanh(pre)

  def act_jax(self, params, obs, key, deterministic):
    return self.actor.act_jax(params, obs, key, deterministic)


# ---- policy files -----------------------------------------------------------------------------
def save_policy(env: str, level: str, params: Mapping, metadata: Mapping, policy_dir=None
                ) -> tuple[Path, Path]:
  """Writes <env>_<level>.npz (float32 params of one seed) and .json (metadata + npz sha256)."""
  npz, meta = policy_paths(env, level, policy_dir)
  npz.parent.mkdir(parents=True, exist_ok=True)
  np.savez(npz, **flatten_params(params))
  info = dict(metadata, env=env, level=level, params_sha256=file_sha256(npz))
  meta.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
  return npz, meta


@dataclasses.dataclass
class BehaviourPolicy:
  env: str
  level: str
  actor: NumpyActor
  metadata: dict
  path: Path

  def act_fn(self):
    return self.actor.act_fn()


def load_policy(env: str, level: str, policy_dir=None) -> BehaviourPolicy:
  """The shipped (env, level) policy; DatasetError naming the training command if missing."""
  npz, meta = policy_paths(env, level, policy_dir)
  if not npz.exists() or not meta.exists():
    raise DatasetError(
        f"The {env} {level} behaviour policy is missing ({npz.name} and {meta.name} expected in "
        f"{npz.parent}); train it with `{train_command(env, level)}`.")
  metadata = json.loads(meta.read_text())
  if metadata.get("params_sha256") not in (None, file_sha256(npz)):
    raise DatasetError(f"{npz} does not match the sha256 recorded in {meta}; the artifacts are "
                       f"from different runs. Re-run `{train_command(env, level)}`.")
  with np.load(npz) as f:
    actor = NumpyActor.from_params(dict(f))
  return BehaviourPolicy(env, level, actor, metadata, npz)


# ---- the medium-replay buffer ------------------------------------------------------------------
def observation_from_state(env: str, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
  """Gymnasium v5 `_get_obs` (exclude x): qpos[1:] and qvel, clipped to +-10 for hopper and
  walker2d. On float32 qpos/qvel it equals float32(obs) exactly (rounding is monotone)."""
  clip = ENVS[env].qvel_clip  # Gymnasium v5 _get_obs
  qvel = np.asarray(qvel, np.float32)
  if clip is not None:
    qvel = np.clip(qvel, np.float32(-clip), np.float32(clip))
  return np.concatenate([np.asarray(qpos, np.float32)[:, 1:], qvel], axis=1)


def _ends(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
  """Rows whose next_observation is not the next row's observation: episode ends, last row."""
  n = len(arrays["rewards"])
  done = (np.asarray(arrays["terminals"]) != 0) | (np.asarray(arrays["timeouts"]) != 0)
  done[n - 1] = True
  return np.flatnonzero(done)


def write_replay_buffer(path, env: str, arrays: Mapping[str, np.ndarray], metadata: Mapping
                        ) -> Path:
  """Writes a buffer (D4RL keys) compactly: gzip-9 + shuffle HDF5, no `next_observations`
  (next_observations[t] = observations[t + 1] inside an episode; only episode ends are kept),
  and no `observations` when they equal `observation_from_state(infos/qpos, infos/qvel)`
  bit for bit (checked here). `read_replay_buffer` restores every key exactly."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  obs, next_obs = np.asarray(arrays["observations"], np.float32), np.asarray(arrays["next_observations"], np.float32)
  n = len(obs)
  ends = _ends(arrays)
  inside = np.setdiff1d(np.arange(n - 1), ends)
  if not np.array_equal(next_obs[inside], obs[inside + 1]):
    raise ValueError("next_observations differ from the next row's observations inside an "
                     "episode; this buffer cannot be stored compactly.")
  derived = "infos/qpos" in arrays and np.array_equal(
      observation_from_state(env, arrays["infos/qpos"], arrays["infos/qvel"]), obs)
  opts = dict(compression="gzip", compression_opts=9, shuffle=True)
  tmp = path.with_suffix(path.suffix + ".tmp")
  with h5py.File(tmp, "w") as f:
    f.attrs["format"] = REPLAY_FORMAT
    f.attrs["env"] = env
    f.attrs["observations_from_state"] = bool(derived)
    for k, v in arrays.items():
      if k == "next_observations" or (k == "observations" and derived):
        continue
      v = np.asarray(v)
      v = v.astype(bool) if k in ("terminals", "timeouts") else v.astype(np.float32)
      f.create_dataset(k, data=v, chunks=(min(n, 65536),) + v.shape[1:], **opts)
    f.create_dataset("end_rows", data=ends.astype(np.int64), **opts)
    f.create_dataset("end_next_observations", data=next_obs[ends], **opts)
    for k, v in metadata.items():
      f[f"metadata/{k}"] = v if not isinstance(v, (dict, list)) else json.dumps(v)
  tmp.replace(path)
  restored = read_replay_buffer(path)
  for k, v in arrays.items():
    if not np.array_equal(restored[k], np.asarray(v).astype(restored[k].dtype)):
      raise AssertionError(f"write_replay_buffer: {k} does not round-trip")
  return path


def read_replay_buffer(path) -> dict[str, np.ndarray]:
  """All D4RL keys of a buffer written by `write_replay_buffer` (metadata under metadata/)."""
  path = Path(path)
  if not path.exists():
    raise DatasetError(f"{path} does not exist.")
  with open_hdf5(path) as f:
    if f.attrs.get("format") != REPLAY_FORMAT:
      raise DatasetError(f"{path} is not an adaptive_q replay buffer ({REPLAY_FORMAT}).")
    env = str(f.attrs["env"])
    out = {k: f[k][()] for k in ("actions", "rewards", "terminals", "timeouts", "infos/qpos",
                                 "infos/qvel", "infos/action_log_probs", "observations")
           if k in f}
    ends, end_next = f["end_rows"][()], f["end_next_observations"][()]
    out.update({f"metadata/{k}": f[f"metadata/{k}"][()] for k in f.get("metadata", {})})
    derived = bool(f.attrs.get("observations_from_state", False))
  if derived or "observations" not in out:
    out["observations"] = observation_from_state(env, out["infos/qpos"], out["infos/qvel"])
  obs = out["observations"]
  next_obs = np.empty_like(obs)
  next_obs[:-1] = obs[1:]
  next_obs[ends] = end_next
  out["next_observations"] = next_obs
  return out
