"""OORB, the online-offline replay buffer (section 4.3), on the host and mirrored on the device.

Host (NumPy, the source of truth):
  RingBuffer            fixed-capacity FIFO of transition rows.
  OnlineOfflineReplay   the pair: a small online FIFO of fresh interaction data and the offline
                        buffer (the dataset, then every online transition). `sample` is lines
                        14-22 of Algorithm 1: with probability p, and once more than T_s online
                        transitions were stored, the whole batch comes from the online buffer
                        (W = weight_online), else from the offline buffer (W = weight_offline).

Device (`DeviceReplay`): the same two buffers for S seeds without copying the dataset per seed.
The dataset sits on the device once; each seed's online transitions are appended in arrival
order. A ring buffer's content is "the last `capacity` rows ever added", so both buffers are
index maps over (dataset ++ online rows): no row is copied, and sampling runs inside the
compiled update loop. `tests/test_replay.py` checks row by row that the two agree.
"""
from __future__ import annotations

from typing import Any, Mapping, Protocol

import flax
import jax
import jax.numpy as jnp
import numpy as np

from adaptive_q.config import ReplayConfig

FIELDS = ("observations", "actions", "rewards", "next_observations", "dones")


def transitions_to_rows(transitions: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
  """Env transitions (terminals/timeouts) -> replay rows; only termination cuts the bootstrap."""
  return {"observations": transitions["observations"], "actions": transitions["actions"],
          "rewards": transitions["rewards"], "next_observations": transitions["next_observations"],
          "dones": transitions["terminals"]}


def dataset_to_rows(dataset: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
  """A loaded dataset (adaptive_q.data: ..., terminals) -> float32 replay rows."""
  return {k: np.asarray(dataset["terminals" if k == "dones" else k], np.float32) for k in FIELDS}


class RingBuffer:
  """A FIFO of at most `capacity` rows; row i (0 = oldest) of `size` is retrievable."""

  def __init__(self, capacity: int, example: Mapping[str, np.ndarray]):
    """`example` gives each field's per-row shape and dtype (e.g. a batch of rows)."""
    if capacity < 1:
      raise ValueError(f"capacity must be >= 1, got {capacity}")
    self.capacity = capacity
    self.data = {k: np.empty((capacity,) + np.shape(v)[1:], np.asarray(v).dtype)
                 for k, v in example.items()}
    self.cursor = 0      # next physical slot to write
    self.size = 0
    self.total_added = 0

  def __len__(self) -> int:
    return self.size

  def add(self, rows: Mapping[str, np.ndarray]) -> None:
    n = len(next(iter(rows.values())))
    if set(rows) != set(self.data):
      raise ValueError(f"rows have fields {sorted(rows)}, buffer expects {sorted(self.data)}")
    if n > self.capacity:  # only the newest `capacity` rows survive
      rows = {k: v[n - self.capacity:] for k, v in rows.items()}
      self.cursor, self.total_added = (self.cursor + n - self.capacity) % self.capacity, \
          self.total_added + n - self.capacity
      n = self.capacity
    slots = (self.cursor + np.arange(n)) % self.capacity
    for k, v in rows.items():
      self.data[k][slots] = v
    self.cursor = (self.cursor + n) % self.capacity
    self.size = min(self.size + n, self.capacity)
    self.total_added += n

  def get(self, indices) -> dict[str, np.ndarray]:
    """Rows by logical index (0 = oldest still held)."""
    indices = np.asarray(indices)
    if indices.size and (indices.min() < 0 or indices.max() >= self.size):
      raise IndexError(f"index out of range for a buffer holding {self.size} rows")
    slots = (self.cursor - self.size + indices) % self.capacity
    return {k: v[slots] for k, v in self.data.items()}

  def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, np.ndarray]:
    if self.size == 0:
      raise ValueError("cannot sample from an empty buffer")
    return self.get(rng.integers(0, self.size, batch_size))

  def state_dict(self) -> dict:
    """Contents in logical order plus counters (enough to rebuild an identical buffer)."""
    return {"rows": self.get(np.arange(self.size)), "total_added": self.total_added}

  @classmethod
  def from_state_dict(cls, capacity: int, state: Mapping, example: Mapping) -> "RingBuffer":
    buf = cls(capacity, example)
    if state["rows"] and len(next(iter(state["rows"].values()))):
      buf.add(state["rows"])
    buf.total_added = int(state["total_added"])
    return buf


class OnlineOfflineReplay:
  """The buffer pair of one agent. The offline buffer starts as the dataset."""

  def __init__(self, dataset_rows: Mapping[str, np.ndarray], config: ReplayConfig):
    self.config = config
    self.online = RingBuffer(config.online_capacity, dataset_rows)
    self.offline = RingBuffer(config.offline_capacity, dataset_rows)
    self.offline.add(dataset_rows)

  @property
  def num_online(self) -> int:
    """S_on of Algorithm 1: online transitions stored so far."""
    return self.online.total_added

  def add(self, rows: Mapping[str, np.ndarray]) -> None:
    """Line 11 of Algorithm 1: fresh experience goes to both buffers."""
    self.online.add(rows)
    self.offline.add(rows)

  def uses_online(self) -> bool:
    return self.config.online_prob > 0 and self.num_online > self.config.t_start

  def sample(self, rng: np.random.Generator, batch_size: int):
    """One batch and its (W, from_online), lines 14-22 of Algorithm 1."""
    from_online = self.uses_online() and rng.random() < self.config.online_prob
    buf = self.online if from_online else self.offline
    w = self.config.weight_online if from_online else self.config.weight_offline
    return buf.sample(rng, batch_size), np.float32(w), from_online

  def stage(self, rng: np.random.Generator, num_batches: int, batch_size: int):
    """`num_batches` batches stacked [K, B, ...] with their W [K], for a fused update call."""
    draws = [self.sample(rng, batch_size) for _ in range(num_batches)]
    batches = {k: np.stack([d[0][k] for d in draws]) for k in FIELDS}
    return batches, np.array([d[1] for d in draws], np.float32), np.array([d[2] for d in draws])


@flax.struct.dataclass
class DeviceReplay:
  """OORB of S seeds on the device: a shared dataset and per-seed online rows."""
  dataset: dict            # [max(D, 1), ...] (one unused row when there is no dataset)
  online: dict             # [S, max_online, ...], rows in arrival order
  num_online: jnp.ndarray  # [S] int32, rows appended so far per seed
  dataset_size: int = flax.struct.field(pytree_node=False, default=0)  # D

  @classmethod
  def create(cls, dataset_rows: Mapping[str, np.ndarray], num_seeds: int, max_online: int):
    size = len(dataset_rows["rewards"])
    dataset = {k: jnp.asarray(dataset_rows[k], jnp.float32) for k in FIELDS}
    if size == 0:
      dataset = {k: jnp.zeros((1,) + v.shape[1:], jnp.float32) for k, v in dataset.items()}
    online = {k: jnp.zeros((num_seeds, max(max_online, 1)) + v.shape[1:], jnp.float32)
              for k, v in dataset.items()}
    return cls(dataset=dataset, online=online, num_online=jnp.zeros((num_seeds,), jnp.int32),
               dataset_size=size)

  def add(self, rows: Mapping[str, np.ndarray]) -> "DeviceReplay":
    """Appends [S, T, ...] rows (the same call for every seed: T each)."""
    t = np.shape(rows["rewards"])[1]
    start = self.num_online[0]
    online = {k: jax.lax.dynamic_update_slice_in_dim(self.online[k], jnp.asarray(rows[k], jnp.float32),
                                                    start, axis=1) for k in FIELDS}
    return self.replace(online=online, num_online=self.num_online + t)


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


def sample_device(replay: DeviceReplay, keys, config: ReplayConfig, batch_size: int):
  """One batch per seed [S, B, ...] with W [S] and from_online [S]; keys [S]; jittable."""
  dataset_size = replay.dataset_size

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

  def __call__(self, state: Any, replay: DeviceReplay, keys, config: ReplayConfig,
               batch_size: int):
    """(batch {field: [S, B, ...]}, W [S], from_online [S]) for the seeds' keys [S]; jittable."""


def sample_oorb(state, replay: DeviceReplay, keys, config: ReplayConfig, batch_size: int):
  """OORB's rule as a `Sampler` (it does not read the learner state)."""
  return sample_device(replay, keys, config, batch_size)
