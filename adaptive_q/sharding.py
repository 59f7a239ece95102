"""Seeds sharded over devices and hosts: a 1-D `Mesh` with one axis, "seeds".

A run of S seeds on D devices (every visible device by default, S a multiple of D) keeps, per
device, S / D seeds' learner state and online replay rows; the dataset is replicated. The train
chunk (loop.make_train_chunk) runs under `jax.shard_map` with a per-device learner of S / D seeds:
each device gathers its own CQL block (`GCQLLearner._cql_soft_max_grads` picks a block size
from how many of ITS seeds have W > 0, a count that is local to the device), and builds its
seeds' keys with `seed_keys(key, S / D, first_seed=device index * S / D)`, so every seed draws
the same numbers as in an unsharded run. Nothing crosses devices inside a chunk.

Several hosts (processes): `initialize_distributed` calls `jax.distributed.initialize()` when the
environment describes a multi-process job (JAX_COORDINATOR_ADDRESS, or SLURM / Open MPI with more
than one task). The mesh then spans every process's devices, ordered by process; process p owns
global seeds [p * S_local, (p + 1) * S_local) with S_local = S / P: it collects, evaluates and
records only those (host env collection and evaluation stay on the host of the seed).

`SeedLayout` is the one object the loop asks about placement: where the state and the replay
live, how host rows become device arrays (`put_seeds`) and back (`fetch`). Unsharded (one device,
one process) it is the plain single-device path the loop had before.
"""
from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from adaptive_q.replay import FIELDS, DeviceReplay
from adaptive_q.replay.device import append_rows

AXIS = "seeds"


def _multi_process_env() -> Optional[str]:
  """The variable that says this process is one of several, or None."""
  env = os.environ
  if env.get("JAX_COORDINATOR_ADDRESS"):
    return "JAX_COORDINATOR_ADDRESS"
  # SLURM: a job step (srun) of several tasks, with the variables JAX's SLURM detection reads; a
  # plain `python -m ...` in a batch script of a many-task allocation stays one process.
  names = ["OMPI_COMM_WORLD_SIZE"]
  if all(v in env for v in ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_PROCID", "SLURM_LOCALID")):
    names.insert(0, "SLURM_STEP_NUM_TASKS" if "SLURM_STEP_NUM_TASKS" in env else "SLURM_NTASKS")
  for name in names:
    try:
      if int(env.get(name, "1")) > 1:
        return name
    except ValueError:
      pass
  return None


def initialize_distributed() -> bool:
  """`jax.distributed.initialize()` (cluster auto-detection) when the environment describes a
  multi-process job; call it before anything touches a JAX backend. True when initialised."""
  if jax.distributed.is_initialized():
    return True
  if _multi_process_env() is None:
    return False
  env = os.environ  # without a cluster to detect, JAX_NUM_PROCESSES and JAX_PROCESS_ID say it
  count, index = env.get("JAX_NUM_PROCESSES"), env.get("JAX_PROCESS_ID")
  jax.distributed.initialize(num_processes=int(count) if count else None,
                             process_id=int(index) if index else None)
  return True


def _suggest(num_seeds: int, num_devices: int) -> str:
  up = math.ceil(num_seeds / num_devices) * num_devices
  down = (num_seeds // num_devices) * num_devices
  seeds = f"--num_seeds={up}" + (f" (or {down})" if down and down != up else "")
  divisor = max(d for d in range(1, num_devices + 1) if num_seeds % d == 0)
  return f"use {seeds}, or shard over fewer devices with --num_devices={divisor}"


@dataclasses.dataclass(frozen=True)
class SeedLayout:
  """Where the S seeds of a run live. mesh None: one device, nothing sharded."""
  num_seeds: int
  mesh: Optional[Mesh] = None

  # ---- sizes --------------------------------------------------------------------------------
  @property
  def sharded(self) -> bool:
    return self.mesh is not None

  @property
  def num_devices(self) -> int:
    return 1 if self.mesh is None else self.mesh.size

  @property
  def process_count(self) -> int:
    return 1 if self.mesh is None else len({d.process_index for d in self.mesh.devices.flat})

  @property
  def process_index(self) -> int:
    return 0 if self.process_count == 1 else jax.process_index()

  @property
  def seeds_per_device(self) -> int:
    return self.num_seeds // self.num_devices

  @property
  def local_seeds(self) -> int:
    """Seeds this process collects, evaluates and records (S on one host)."""
    return self.num_seeds // self.process_count

  @property
  def first_seed(self) -> int:
    """Global index of this process's first seed."""
    return self.process_index * self.local_seeds

  def host_seed(self, seed: int) -> int:
    """The seed of this process's host RNGs (env collection, evaluation): `seed` itself on one
    host; mixed with the process index on several (so their envs differ)."""
    if self.process_count == 1:
      return seed
    return int(np.random.SeedSequence([seed, self.process_index]).generate_state(1)[0])

  def describe(self) -> dict[str, Any]:
    """config.json's `sharding` of the run this layout holds alone."""
    return {"devices": self.num_devices, "processes": self.process_count,
            "seeds_per_device": self.seeds_per_device, "first_seed": self.first_seed,
            "local_seeds": self.local_seeds}

  def describe_packed(self, run_seeds: int) -> dict[str, Any]:
    """config.json's `sharding` of a run of `run_seeds` seeds packed into this layout's program
    (one process): the run's seeds, all on this host, and the program's learners (every packed
    run's) per device; config.json's `pack` says which learners are the run's."""
    return {"devices": self.num_devices, "processes": self.process_count, "first_seed": 0,
            "local_seeds": run_seeds, "program_learners_per_device": self.seeds_per_device}

  # ---- placement ----------------------------------------------------------------------------
  @property
  def seed_sharding(self) -> NamedSharding:
    return NamedSharding(self.mesh, P(AXIS))

  @property
  def replicated(self) -> NamedSharding:
    return NamedSharding(self.mesh, P())

  def put_seeds(self, tree):
    """Host arrays of this process's seeds [S_local, ...] -> device arrays of all seeds, sharded
    on the seed axis (fresh buffers, safe to donate)."""
    if not self.sharded:
      return jax.tree.map(jnp.array, tree)
    if self.process_count == 1:
      return jax.device_put(jax.tree.map(np.asarray, tree), self.seed_sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(
        self.seed_sharding, np.asarray(x), (self.num_seeds,) + np.shape(x)[1:]), tree)

  def fetch(self, tree):
    """Device arrays with a seed axis -> NumPy of this process's seeds (all seeds on one host)."""
    if self.process_count == 1:
      return jax.device_get(tree)
    return jax.tree.map(self._fetch_local, tree)

  def _fetch_local(self, x):
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
      x = np.asarray(jax.device_get(x))
      return x[self.first_seed:self.first_seed + self.local_seeds] if x.ndim else x
    out = np.empty((self.local_seeds,) + x.shape[1:], x.dtype)
    shards = x.addressable_shards
    for shard, data in zip(shards, jax.device_get([s.data for s in shards])):
      start = shard.index[0].start or 0
      out[start - self.first_seed:start - self.first_seed + len(data)] = data
    return out

  def replicate(self, x):
    """A small array every device needs whole (the chunk's key)."""
    if not self.sharded:
      return x
    if self.process_count > 1:
      x = np.asarray(x)
    return jax.device_put(x, self.replicated)

  def init(self, learner, key):
    """`learner.init(key)` (a learner of all S seeds) with every leaf sharded on the seed axis.
    Seed s's parameters come from fold_in(key, s) either way, so they match an unsharded run."""
    if not self.sharded:
      return learner.init(key)
    return jax.jit(learner.init, out_shardings=self.seed_sharding)(self.replicate(key))

  def device_replay(self, datasets: Sequence[Mapping[str, np.ndarray]], dataset_of: Sequence[int],
                    max_online: int) -> DeviceReplay:
    """DeviceReplay.pack for all S learners (learner s on `datasets[dataset_of[s]]`): the
    datasets replicated, online rows and each learner's dataset start and size sharded."""
    if not self.sharded:
      return DeviceReplay.pack(datasets, dataset_of, max_online)
    return DeviceReplay.pack(datasets, dataset_of, max_online, self.replicated, self.seed_sharding)

  def add_rows(self, replay: DeviceReplay, rows: Mapping[str, np.ndarray]) -> DeviceReplay:
    """DeviceReplay.add of this process's rows [S_local, T, ...] (in place when sharded)."""
    if not self.sharded:
      return replay.add(rows)
    rows = self.put_seeds({k: np.asarray(rows[k], np.float32) for k in FIELDS})
    online, num_online = _append(replay.online, replay.num_online, rows)
    return replay.replace(online=online, num_online=num_online)

  def replay_specs(self, replay: DeviceReplay) -> DeviceReplay:
    """shard_map specs of a DeviceReplay: datasets replicated, online rows, counts and each
    learner's dataset start and size per seed."""
    return replay.replace(dataset=jax.tree.map(lambda _: P(), replay.dataset),
                          online=jax.tree.map(lambda _: P(AXIS), replay.online),
                          num_online=P(AXIS), dataset_start=P(AXIS), dataset_size=P(AXIS))

  def shard_chunk(self, chunk):
    """chunk(state, replay, key) of one device's seeds -> the same over all seeds, each device
    running its own (loop.make_train_chunk)."""
    def sharded(state, replay, key):
      # check_vma off: the learner's lax.switch mixes a constant branch (no CQL block) with
      # device-varying ones; nothing inside communicates, and every output is per seed.
      return jax.shard_map(chunk, mesh=self.mesh,
                           in_specs=(P(AXIS), self.replay_specs(replay), P()),
                           out_specs=(P(AXIS), P(AXIS)), check_vma=False)(state, replay, key)
    return sharded


_append = jax.jit(append_rows, donate_argnums=(0, 1))  # in place


def same_on_every_process(value: int, what: str) -> None:
  """Raises unless every process passes the same `value` (e.g. the checkpoint each resumes
  from: processes that disagree would run different programs and hang)."""
  if jax.process_count() == 1:
    return
  from jax.experimental import multihost_utils
  values = np.asarray(multihost_utils.process_allgather(np.int64(value))).reshape(-1).tolist()
  if len(set(values)) > 1:
    raise ValueError(f"the processes disagree on {what}: {values} (process p's value at index p); "
                     "make them agree (e.g. remove the newer checkpoints of the processes ahead)")


def make_layout(num_seeds: int, num_devices: Optional[int] = None) -> SeedLayout:
  """The layout of `num_seeds` seeds over `num_devices` devices (None: every device of every
  process). ValueError, suggesting values, unless the seeds split evenly."""
  devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
  processes = jax.process_count()
  if num_devices is None or num_devices == 0:
    num_devices = len(devices)
  if num_devices < 1 or num_devices > len(devices):
    raise ValueError(f"num_devices={num_devices} must be in [1, {len(devices)}] (the "
                     f"{devices[0].platform} devices visible)")
  if processes > 1 and num_devices != len(devices):
    raise ValueError(f"num_devices={num_devices}: a multi-process run ({processes} processes) "
                     f"shards over all {len(devices)} devices; drop --num_devices")
  if processes > 1 and jax.local_device_count() * processes != len(devices):
    raise ValueError(f"the {processes} processes hold unequal numbers of devices ({len(devices)} in "
                     f"all, {jax.local_device_count()} here); give every process the same number")
  if num_seeds % num_devices:
    raise ValueError(f"num_seeds={num_seeds} is not a multiple of the {num_devices} "
                     f"{devices[0].platform} devices the seeds are sharded over; "
                     f"{_suggest(num_seeds, num_devices)}")
  if num_devices == 1 and processes == 1:
    return SeedLayout(num_seeds)
  if processes == 1:
    devices = jax.local_devices()
  return SeedLayout(num_seeds, Mesh(np.array(devices[:num_devices]), (AXIS,)))
