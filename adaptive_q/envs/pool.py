"""Worker processes for the host backend: `GymnasiumBackend(name, num_workers=W)`.

Each of W worker processes owns a fixed contiguous shard of each env group (the collectors, one
env per seed; the evaluation envs, S*E of them) and runs `LocalEnvs` on it, the same code the
sequential backend runs in-process. The main process keeps the policy, its RNG and the returned
arrays; per step it sends each worker the actions of its active envs and gathers the step
results in shard order, so every env sees the same seed and actions as in the sequential
backend and the arrays come back bit for bit (float64 observations and rewards, flags as 0/1).

Wire format (one duplex pipe per worker). A step is raw bytes both ways (cheaper than pickling
NumPy tuples per step; no committed measurement compares them): b"S" + header (group, action
dtype, shard size) + the active mask + the actions, answered by b"R" + float64 rows
[next_obs | obs | reward | terminated | truncated]. Resets and collector states (rare) are
pickled: b"C" + (group, method, args). A worker that fails answers b"E" + the error; one that
dies, or sends no reply within `reply_timeout_s` (stopped by SIGSTOP, or hung), is an
EnvWorkerError.

Workers are forked from multiprocessing's forkserver (started once per parent process by exec,
so no thread of the JAX parent is ever forked; it imports this module once, so pools after the
first start in milliseconds). Workers ignore SIGINT and SIGTERM (a Ctrl-C or a process-group
signal stops the parent, which still checkpoints through them) and exit at EOF on their pipe:
when the pool closes (close(), garbage collection or interpreter exit) or the parent dies. The
pool's shutdown is a multiprocessing finalizer of positive exit priority, so at interpreter exit
it runs before multiprocessing's own exit handler, which would SIGTERM the (deaf) daemonic
workers and join them without a timeout; workers that do not exit (stopped ones) are SIGKILLed.
"""
from __future__ import annotations

import functools
import multiprocessing
import multiprocessing.util
import pickle
import signal
import struct

import numpy as np

from adaptive_q.envs.base import EnvWorkerError
from adaptive_q.envs.local_envs import LocalEnvs, make_gym_env

GROUPS = {"collect": True, "eval": False}  # group -> auto_reset
_HEADER = struct.Struct("<c8sI")  # group initial, action dtype (np.dtype.str), shard size
_CLOSE_TIMEOUT_S = 5.0
REPLY_TIMEOUT_S = 300.0  # a reply is one env step or reset of a few envs: milliseconds


def encode_step(group: str, actions: np.ndarray, active: np.ndarray) -> bytes:
  """A step request: the shard's active mask [n] and the actions [k, act_dim] of its k active
  envs, in their own dtype (the reward's control cost is computed in it)."""
  actions = np.ascontiguousarray(actions)
  header = _HEADER.pack(group[0].encode(), actions.dtype.str.encode(), len(active))
  return b"S" + header + np.asarray(active, np.uint8).tobytes() + actions.tobytes()


def decode_step(msg: bytes) -> tuple[str, np.ndarray, np.ndarray]:
  """The inverse of encode_step: (group, actions [k, act_dim], active [n])."""
  initial, dtype, n = _HEADER.unpack_from(msg, 1)
  start = 1 + _HEADER.size
  active = np.frombuffer(msg, np.uint8, n, start).astype(bool)
  actions = np.frombuffer(msg, np.dtype(dtype.rstrip(b"\0").decode()), offset=start + n)
  group = next(g for g in GROUPS if g[0] == initial.decode())
  return group, actions.reshape(int(active.sum()), -1).copy(), active


def pack_steps(steps: tuple[np.ndarray, ...]) -> bytes:
  """LocalEnvs.step's (next_obs, rewards, terminated, truncated, obs) as float64 rows."""
  next_obs, rewards, terminated, truncated, obs = steps
  rows = np.column_stack([next_obs, obs, rewards, terminated, truncated])
  return rows.astype(np.float64).tobytes()


def unpack_steps(buf: bytes, k: int) -> tuple[np.ndarray, ...]:
  """The inverse of pack_steps for k rows."""
  rows = np.frombuffer(buf, np.float64).reshape(k, -1)
  d = (rows.shape[1] - 3) // 2
  return (rows[:, :d], rows[:, 2 * d], rows[:, 2 * d + 1] != 0, rows[:, 2 * d + 2] != 0,
          rows[:, d:2 * d])


def handle(groups: dict[str, LocalEnvs], msg: bytes) -> bytes:
  """A worker's answer to one request."""
  if msg[:1] == b"S":
    group, actions, active = decode_step(msg)
    return b"R" + pack_steps(groups[group].step(actions, active))
  group, method, args = pickle.loads(msg[1:])
  return b"R" + pickle.dumps(getattr(groups[group], method)(*args))


def serve(conn, env_args: tuple) -> None:
  """A worker's life: answer requests until EOF (the pool closed, or the parent is gone)."""
  signal.signal(signal.SIGINT, signal.SIG_IGN)
  signal.signal(signal.SIGTERM, signal.SIG_IGN)
  make = functools.partial(make_gym_env, *env_args)
  groups = {name: LocalEnvs(make, auto_reset) for name, auto_reset in GROUPS.items()}
  while True:
    try:
      msg = conn.recv_bytes()
      try:
        reply = handle(groups, msg)
      except Exception as e:  # noqa: BLE001 - sent back to the parent, which raises it
        reply = b"E" + f"{type(e).__name__}: {e}".encode()
      conn.send_bytes(reply)
    except (EOFError, OSError):
      return


def _shutdown(procs: list, conns: list) -> None:
  """Closes the parent's ends of the pipes (each worker reads EOF and exits), waits, SIGKILLs
  the workers still there (stopped or hung ones: they ignore SIGTERM), and reaps them all."""
  for conn in conns:
    conn.close()
  for proc in procs:
    proc.join(_CLOSE_TIMEOUT_S)
    if proc.is_alive():
      proc.kill()
      proc.join()


class EnvPool:
  """W worker processes, each holding a shard of each env group. `reply_timeout_s`: how long an
  exchange waits for a worker's reply before the worker counts as lost."""

  def __init__(self, env_args: tuple, num_workers: int, reply_timeout_s: float = REPLY_TIMEOUT_S):
    ctx = multiprocessing.get_context("forkserver")  # no fork of a multithreaded (JAX) parent
    ctx.set_forkserver_preload([__name__])  # workers fork from a server that imported this once
    self.procs, self.conns = [], []
    self.reply_timeout_s = reply_timeout_s
    self.owners: dict[str, PooledEnvs] = {}
    self._broken = None  # why the pool cannot be used any more
    # Before the first start: a Ctrl-C while the workers start still shuts the started ones down.
    self._finalizer = multiprocessing.util.Finalize(self, _shutdown, (self.procs, self.conns),
                                                    exitpriority=100)
    for w in range(num_workers):
      parent, child = ctx.Pipe()
      self.conns.append(parent)
      proc = ctx.Process(target=serve, args=(child, env_args), name=f"env-worker-{w}", daemon=True)
      proc.start()
      child.close()  # so that the worker's death reads as EOF here
      self.procs.append(proc)

  @property
  def num_workers(self) -> int:
    return len(self.procs)

  def group(self, name: str) -> PooledEnvs:
    return PooledEnvs(self, name)

  def close(self) -> None:
    """Stops the workers (idempotent)."""
    self._broken = self._broken or "the env pool is closed"
    self._finalizer()

  def exchange(self, messages: dict[int, bytes]) -> dict[int, bytes]:
    """Sends messages[w] to worker w and returns its answers (without the tag byte)."""
    if self._broken:
      raise EnvWorkerError(self._broken)
    self._broken = "an earlier exchange with the env workers did not finish (interrupted?)"
    for w, msg in messages.items():
      try:
        self.conns[w].send_bytes(msg)
      except OSError:
        self._fail(w)
    replies = {}
    for w in messages:
      try:
        if not self.conns[w].poll(self.reply_timeout_s):
          self._lost(w)
        replies[w] = self.conns[w].recv_bytes()
      except (EOFError, OSError):
        self._fail(w)
    self._broken = None
    for w, reply in replies.items():
      if reply[:1] == b"E":
        raise EnvWorkerError(f"env worker {w} failed: {reply[1:].decode()}")
    return {w: reply[1:] for w, reply in replies.items()}

  def _fail(self, w: int):
    proc = self.procs[w]
    proc.join(1.0)
    self._broken = (f"env worker {w} (pid {proc.pid}) died (exit code {proc.exitcode}), and "
                    "its envs with it; make a new backend (a run resumes from its checkpoint)")
    raise EnvWorkerError(self._broken)

  def _lost(self, w: int):
    self._broken = (f"env worker {w} (pid {self.procs[w].pid}) sent no reply within "
                    f"{self.reply_timeout_s:g} s (stopped, e.g. by SIGSTOP, or hung), so its envs "
                    "cannot continue; make a new backend (a run resumes from its checkpoint)")
    raise EnvWorkerError(self._broken)


class PooledEnvs:
  """Env group `name` of an EnvPool, with LocalEnvs' methods: a reset with n seeds splits the
  group into W contiguous shards (np.array_split), which the workers keep until the next one."""

  def __init__(self, pool: EnvPool, name: str):
    self.pool, self.name, self.bounds = pool, name, []

  def reset(self, seeds) -> np.ndarray:
    self.pool.owners[self.name] = self
    sizes = [len(part) for part in np.array_split(np.arange(len(seeds)), self.pool.num_workers)]
    ends = np.cumsum(sizes)
    self.bounds = [(int(e - s), int(e)) for s, e in zip(sizes, ends)]
    return np.concatenate(self._call("reset", [(list(seeds[a:b]),) for a, b in self.bounds]))

  def step(self, actions: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, ...]:
    self._check()
    messages, counts, start = {}, {}, 0
    for w, (a, b) in enumerate(self.bounds):
      counts[w] = int(active[a:b].sum())
      if counts[w]:
        messages[w] = encode_step(self.name, actions[start:start + counts[w]], active[a:b])
        start += counts[w]
    replies = self.pool.exchange(messages)
    parts = [unpack_steps(replies[w], counts[w]) for w in sorted(replies)]
    return tuple(np.concatenate(column) for column in zip(*parts))

  def states(self) -> tuple[np.ndarray, list, list]:
    parts = self._call("states", [()] * len(self.bounds))
    return (np.concatenate([p[0] for p in parts]), sum((p[1] for p in parts), []),
            sum((p[2] for p in parts), []))

  def set_states(self, physics: np.ndarray, rngs: list, elapsed: list) -> None:
    self._call("set_states", [(physics[a:b], rngs[a:b], elapsed[a:b]) for a, b in self.bounds])

  def _call(self, method: str, args: list[tuple]) -> list:
    """method(*args[w]) on each worker with a non-empty shard; their results in shard order."""
    self._check()
    messages = {w: b"C" + pickle.dumps((self.name, method, a))
                for w, (a, (lo, hi)) in enumerate(zip(args, self.bounds)) if hi > lo}
    replies = self.pool.exchange(messages)
    return [pickle.loads(replies[w]) for w in sorted(replies)]

  def _check(self) -> None:
    if self.pool.owners.get(self.name) is not self:
      raise EnvWorkerError(f"these {self.name} envs were replaced by a later reset of the same "
                           "pooled backend (it holds one set of collectors at a time)")
