"""OORB (section 4.3) of S seeds on the device, sampled inside the compiled update loop.

The dataset sits on the device once (replicated when the seeds are sharded); each seed's online
transitions are appended in arrival order (seed-sharded). A ring buffer's content is "the last
`capacity` rows ever added", so both buffers of OORB are index maps over (dataset ++ online
rows): no row is copied per seed. A learner draws its batches through a `Sampler`: OORB's rule
(`sample_oorb`, lines 14-22 of Algorithm 1), or its own (Off2On's prioritised replay).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional, Protocol

import flax
import jax
import jax.numpy as jnp
import numpy as np

FIELDS = ("observations", "actions", "rewards", "next_observations", "dones")


def transitions_to_rows(transitions: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
  """Env transitions (terminals/timeouts) -> replay rows; only termination cuts the bootstrap."""
  return {"observations": transitions["observations"], "actions": transitions["actions"],
          "rewards": transitions["rewards"], "next_observations": transitions["next_observations"],
          "dones": transitions["terminals"]}


def dataset_to_rows(dataset: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
  """A loaded dataset (adaptive_q.data: ..., terminals) -> float32 replay rows."""
  return {k: np.asarray(dataset["terminals" if k == "dones" else k], np.float32) for k in FIELDS}


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
  """OORB (section 4.3): the online FIFO and the offline buffer, W of eq. 6, and the batches a
  `Sampler` draws from them."""
  batch_size: int = 256          # rows per seed in each update's batch
  online_capacity: int = 20_000
  offline_capacity: int = 3_000_000
  online_prob: float = 0.5       # p: probability a batch comes from the online buffer
  t_start: int = 5_000           # T_s: the online buffer is used once it holds more than this
  weight_online: float = 0.0     # W for batches from the online buffer (greedy)
  weight_offline: float = 1.0    # W for batches from the offline buffer (conservative)
  use_dataset: bool = True       # False: learn online from scratch (no dataset in the buffer)


@flax.struct.dataclass
class DeviceReplay:
  """OORB of S seeds on the device: a shared dataset and per-seed online rows."""
  dataset: dict            # [max(D, 1), ...] (one unused row when there is no dataset)
  online: dict             # [S, max_online, ...], rows in arrival order
  num_online: jnp.ndarray  # [S] int32, rows appended so far per seed
  dataset_size: int = flax.struct.field(pytree_node=False, default=0)  # D

  @classmethod
  def create(cls, dataset_rows: Mapping[str, np.ndarray], num_seeds: int, max_online: int,
             dataset_sharding: Optional[Any] = None, seed_sharding: Optional[Any] = None):
    """An empty online part for `num_seeds` seeds; the shardings place the dataset and the
    per-seed arrays (None: the default device)."""
    size = len(dataset_rows["rewards"])
    data = {k: np.asarray(dataset_rows[k], np.float32) for k in FIELDS}
    if size == 0:
      data = {k: np.zeros((1,) + v.shape[1:], np.float32) for k, v in data.items()}
    dataset = {k: jax.device_put(v, dataset_sharding) for k, v in data.items()}
    online = {k: jnp.zeros((num_seeds, max(max_online, 1)) + v.shape[1:], jnp.float32,
                           device=seed_sharding) for k, v in data.items()}
    num_online = jnp.zeros((num_seeds,), jnp.int32, device=seed_sharding)
    return cls(dataset=dataset, online=online, num_online=num_online, dataset_size=size)

  def add(self, rows: Mapping[str, np.ndarray]) -> "DeviceReplay":
    """Appends [S, T, ...] rows (the same call for every seed: T each)."""
    rows = {k: jnp.asarray(rows[k], jnp.float32) for k in FIELDS}
    online, num_online = append_rows(self.online, self.num_online, rows)
    return self.replace(online=online, num_online=num_online)


def append_rows(online, num_online, rows):
  """(online, num_online) with [S, T, ...] `rows` written after each seed's last row."""
  start = num_online[0]
  t = rows["rewards"].shape[1]
  online = {k: jax.lax.dynamic_update_slice_in_dim(online[k], rows[k], start, axis=1) for k in online}
  return online, num_online + t


def rows_at(dataset, online_s, positions, dataset_size):
  """Rows at logical positions of (dataset ++ online rows of one seed)."""
  from_dataset = positions < dataset_size
  ds = {k: v[jnp.clip(positions, 0, v.shape[0] - 1)] for k, v in dataset.items()}
  on = {k: v[jnp.clip(positions - dataset_size, 0, v.shape[0] - 1)] for k, v in online_s.items()}
  mask = lambda x: from_dataset.reshape(from_dataset.shape + (1,) * (x.ndim - 1))
  return {k: jnp.where(mask(ds[k]), ds[k], on[k]) for k in FIELDS}


def offline_positions(num_online, dataset_size, offline_capacity, u):
  """Logical positions in (dataset ++ online) of offline-buffer draws; u uniform in [0, 1)."""
  total = dataset_size + num_online
  held = jnp.minimum(total, offline_capacity)
  return total - held + jnp.minimum((u * held).astype(jnp.int32), held - 1)


def online_positions(num_online, online_capacity, u):
  held = jnp.maximum(jnp.minimum(num_online, online_capacity), 1)
  return num_online - held + jnp.minimum((u * held).astype(jnp.int32), held - 1)


def sample_device(replay: DeviceReplay, keys, config: ReplayConfig):
  """One batch per seed [S, B, ...] (B = config.batch_size) with W [S] and from_online [S];
  keys [S]; jittable."""
  dataset_size, batch_size = replay.dataset_size, config.batch_size

  def one(online_s, n, key):
    k_src, k_on, k_off = jax.random.split(key, 3)
    from_online = (jax.random.uniform(k_src) < config.online_prob) & (n > config.t_start)
    if config.online_prob <= 0:
      from_online = jnp.zeros((), bool)
    u_on, u_off = jax.random.uniform(k_on, (batch_size,)), jax.random.uniform(k_off, (batch_size,))
    on = rows_at(replay.dataset, online_s, dataset_size + online_positions(n, config.online_capacity, u_on),
               dataset_size)
    off = rows_at(replay.dataset, online_s,
                offline_positions(n, dataset_size, config.offline_capacity, u_off), dataset_size)
    batch = {k: jnp.where(from_online, on[k], off[k]) for k in FIELDS}
    w = jnp.where(from_online, config.weight_online, config.weight_offline).astype(jnp.float32)
    return batch, w, from_online

  return jax.vmap(one)(replay.online, replay.num_online, keys)


class Sampler(Protocol):
  """How a learner's batches are drawn inside the compiled loop (`Learner.sampler`)."""

  def __call__(self, state: Any, replay: DeviceReplay, keys, config: ReplayConfig):
    """(batch {field: [S, B, ...]}, W [S], from_online [S]) for the seeds' keys [S], B =
    config.batch_size; jittable."""


def sample_oorb(state, replay: DeviceReplay, keys, config: ReplayConfig):
  """OORB's rule as a `Sampler` (it does not read the learner state)."""
  return sample_device(replay, keys, config)
