"""OORB (section 4.3) of S learners on the device, sampled inside the compiled update loop.

The learners' datasets sit on the device once each (replicated when the learners are sharded),
end to end in one array: the seeds of a run share their dataset, and runs of other datasets
packed into the same program (adaptive_q.loop.Trainer) each find theirs at their own start and
size. Each learner's online transitions are appended in arrival order (sharded by learner). A
ring buffer's content is "the last `capacity` rows ever added", so both buffers of OORB are index
maps over (its dataset ++ its online rows): no row is copied per learner. A learner draws its
batches through a `Sampler`: OORB's rule (`sample_oorb`, lines 14-22 of Algorithm 1), or its own
(Off2On's prioritised replay).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional, Protocol, Sequence

import flax
import jax
import jax.numpy as jnp
import numpy as np

from adaptive_q.knobs import at_least, interval, knob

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
  batch_size: int = knob(256, "rows per seed in each update's batch", at_least(1))
  online_capacity: int = knob(20_000, "rows the online FIFO holds (at least t_online)",
                             at_least(1))
  offline_capacity: int = knob(3_000_000, "rows the offline buffer holds: the newest of (dataset "
                               "++ online rows)", at_least(1))
  online_prob: float = knob(0.5, "p: probability a batch comes from the online buffer",
                            interval(0, 1, True, True))
  t_start: int = knob(5_000, "T_s: the online buffer is used once it holds more than this",
                      at_least(0))
  weight_online: float = knob(0.0, "W for batches from the online buffer (0: greedy, no CQL "
                              "penalty)", at_least(0))
  weight_offline: float = knob(1.0, "W for batches from the offline buffer (1: conservative)",
                               at_least(0))
  use_dataset: bool = knob(True, "False: learn online from scratch (no dataset in the buffer; "
                           "needs t_initial=0)")


@flax.struct.dataclass
class DeviceReplay:
  """OORB of S learners on the device: their datasets, each stored once, and per-learner online
  rows. Learner s's dataset is rows [dataset_start[s], dataset_start[s] + dataset_size[s]) of
  `dataset`."""
  dataset: dict               # [max(sum of the distinct datasets' rows, 1), ...] end to end
  online: dict                # [S, max_online, ...], rows in arrival order
  num_online: jnp.ndarray     # [S] int32, rows appended so far per learner
  dataset_start: jnp.ndarray  # [S] int32, the first row of each learner's dataset
  dataset_size: jnp.ndarray   # [S] int32, D of each learner
  max_dataset_size: int = flax.struct.field(pytree_node=False, default=0)  # max D over learners

  @classmethod
  def create(cls, dataset_rows: Mapping[str, np.ndarray], num_seeds: int, max_online: int,
             dataset_sharding: Optional[Any] = None, seed_sharding: Optional[Any] = None):
    """One dataset shared by `num_seeds` learners, with an empty online part; the shardings
    place the dataset and the per-learner arrays (None: the default device)."""
    return cls.pack([dataset_rows], [0] * num_seeds, max_online, dataset_sharding, seed_sharding)

  @classmethod
  def pack(cls, datasets: Sequence[Mapping[str, np.ndarray]], dataset_of: Sequence[int],
           max_online: int, dataset_sharding: Optional[Any] = None,
           seed_sharding: Optional[Any] = None):
    """Learner s trains on `datasets[dataset_of[s]]`; each dataset is stored once. The datasets
    must have the same row shapes (one env)."""
    sizes = [len(rows["rewards"]) for rows in datasets]
    shapes = {tuple(np.shape(rows[k])[1:] for k in FIELDS) for rows in datasets}
    if len(shapes) > 1:
      raise ValueError(f"datasets of one replay need the same row shapes (one env); got {shapes}")
    data = {k: _end_to_end([np.asarray(rows[k], np.float32) for rows in datasets]) for k in FIELDS}
    if sum(sizes) == 0:
      data = {k: np.zeros((1,) + v.shape[1:], np.float32) for k, v in data.items()}
    dataset = {k: jax.device_put(v, dataset_sharding) for k, v in data.items()}
    online = {k: jnp.zeros((len(dataset_of), max(max_online, 1)) + v.shape[1:], jnp.float32,
                           device=seed_sharding) for k, v in data.items()}
    starts = np.cumsum([0] + sizes[:-1])
    return cls(dataset=dataset, online=online,
               num_online=jnp.zeros((len(dataset_of),), jnp.int32, device=seed_sharding),
               dataset_start=_per_learner(starts, dataset_of, seed_sharding),
               dataset_size=_per_learner(sizes, dataset_of, seed_sharding),
               max_dataset_size=max(sizes[i] for i in dataset_of))

  def add(self, rows: Mapping[str, np.ndarray]) -> "DeviceReplay":
    """Appends [S, T, ...] rows (the same call for every learner: T each)."""
    rows = {k: jnp.asarray(rows[k], jnp.float32) for k in FIELDS}
    online, num_online = append_rows(self.online, self.num_online, rows)
    return self.replace(online=online, num_online=num_online)


def _per_learner(values, dataset_of, sharding) -> jnp.ndarray:
  """[S] int32: each learner's dataset's value, placed by `sharding` (a jitted constant, so it
  also builds a global array when the learners span processes)."""
  out = np.asarray(values, np.int32)[np.asarray(dataset_of, np.int64)]
  return jax.jit(lambda: jnp.asarray(out), out_shardings=sharding)()


def _end_to_end(arrays: list[np.ndarray]) -> np.ndarray:
  """The arrays concatenated on the first axis (one array: itself, not a copy)."""
  return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


def append_rows(online, num_online, rows):
  """(online, num_online) with [S, T, ...] `rows` written after each seed's last row."""
  start = num_online[0]
  t = rows["rewards"].shape[1]
  online = {k: jax.lax.dynamic_update_slice_in_dim(online[k], rows[k], start, axis=1) for k in online}
  return online, num_online + t


def rows_at(dataset, online_s, positions, dataset_size, dataset_start=0):
  """Rows at logical positions of (a learner's dataset ++ its online rows); its dataset is rows
  [dataset_start, dataset_start + dataset_size) of `dataset`."""
  from_dataset = positions < dataset_size
  last = jnp.maximum(dataset_size - 1, 0)
  ds = {k: v[dataset_start + jnp.clip(positions, 0, last)] for k, v in dataset.items()}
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


PER_LEARNER = ("online_prob", "weight_online", "weight_offline")  # config.LEARNER_VALUES here


def per_learner(config: ReplayConfig) -> dict:
  """{field: [S]} of the PER_LEARNER fields that hold one value per learner: runs of other
  values packed into one program (loop.make_train_chunk); a field of one value is not in it."""
  return {k: getattr(config, k) for k in PER_LEARNER if jnp.ndim(getattr(config, k))}


def sample_device(replay: DeviceReplay, keys, config: ReplayConfig):
  """One batch per learner [S, B, ...] (B = config.batch_size) with W [S] and from_online [S];
  keys [S]; jittable. p and W may be [S] arrays (`per_learner`), each learner drawing with its
  own."""
  batch_size = config.batch_size

  def one(online_s, n, dataset_start, dataset_size, key, own):
    c = dataclasses.replace(config, **own)  # this learner's p and W where they are per learner
    k_src, k_on, k_off = jax.random.split(key, 3)
    from_online = (jax.random.uniform(k_src) < c.online_prob) & (n > c.t_start)
    if "online_prob" not in own and c.online_prob <= 0:
      from_online = jnp.zeros((), bool)
    u_on, u_off = jax.random.uniform(k_on, (batch_size,)), jax.random.uniform(k_off, (batch_size,))
    on = rows_at(replay.dataset, online_s,
                 dataset_size + online_positions(n, c.online_capacity, u_on), dataset_size,
                 dataset_start)
    off = rows_at(replay.dataset, online_s,
                  offline_positions(n, dataset_size, c.offline_capacity, u_off), dataset_size,
                  dataset_start)
    batch = {k: jnp.where(from_online, on[k], off[k]) for k in FIELDS}
    w = jnp.where(from_online, c.weight_online, c.weight_offline).astype(jnp.float32)
    return batch, w, from_online

  return jax.vmap(one)(replay.online, replay.num_online, replay.dataset_start,
                       replay.dataset_size, keys, per_learner(config))


class Sampler(Protocol):
  """How a learner's batches are drawn inside the compiled loop (`Learner.sampler`)."""

  def __call__(self, state: Any, replay: DeviceReplay, keys, config: ReplayConfig):
    """(batch {field: [S, B, ...]}, W [S], from_online [S]) for the seeds' keys [S], B =
    config.batch_size; jittable. The PER_LEARNER fields of `config` may be [S] arrays
    (`per_learner`): learner s then samples with its own value."""


def sample_oorb(state, replay: DeviceReplay, keys, config: ReplayConfig):
  """OORB's rule as a `Sampler` (it does not read the learner state)."""
  return sample_device(replay, keys, config)
