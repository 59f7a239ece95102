"""OORB on the host (NumPy): for users who stage batches for `make_update_many_fn` themselves,
and the "naive" path of experiments/bench.py. The training loop samples on the device
(adaptive_q.replay.device); `tests/test_replay.py` checks that the two agree row by row.

  RingBuffer            fixed-capacity FIFO of transition rows.
  OnlineOfflineReplay   the pair: a small online FIFO of fresh interaction data and the offline
                        buffer (the dataset, then every online transition). `sample` is lines
                        14-22 of Algorithm 1: with probability p, and once more than T_s online
                        transitions were stored, the whole batch comes from the online buffer
                        (W = weight_online), else from the offline buffer (W = weight_offline).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from adaptive_q.replay.device import FIELDS, ReplayConfig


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
