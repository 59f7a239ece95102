"""The abort at exit of issue 30 item 4: a thread that outlives its work holding JAX arrays.

`python repro.py MODE [PROGRESS_PY]` in a process with 4 host devices
(XLA_FLAGS=--xla_force_host_platform_device_count=4) makes a compiled program and sharded arrays
(`device_state`), lets a thread own them, and exits. MODE:
  daemon    a daemon thread whose target (a bound method) holds the arrays; told to stop, not
            joined: its last reference to them dies in threading's `del self._target`, racing
            the main thread's interpreter finalization (the abort: exit 134)
  joined    the same thread, joined before the main thread returns
  bar       PROGRESS_PY's ProgressBar (d9295fe's API: ProgressBar(trainer, desc), or today's)
            driven as adaptive_q/runner.py drives it, by a trainer holding the arrays, closed,
            then the process exits
Exit status 0 means it got through interpreter exit; 134 (SIGABRT) is the abort.
"""
import importlib.util
import inspect
import os
import queue
import sys
import threading
import types

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def device_state() -> dict:
  """A run's device side in small, sharded over every device: a compiled program, results
  still being computed (asynchronous dispatch), and many small arrays (the learner state)."""
  mesh = Mesh(np.array(jax.devices()), ("seeds",))
  spec = NamedSharding(mesh, PartitionSpec("seeds"))
  step = jax.jit(lambda x: jnp.tanh(x @ x.T).sum(0), in_shardings=spec, out_shardings=spec)
  small = jax.device_put(jnp.ones((256, 256)), spec)
  big = jax.device_put(jnp.ones((1024, 1024)), spec)
  slow = jax.jit(lambda x: jnp.tanh(x @ x.T @ x @ x.T))
  return {"step": step, "outputs": [step(small) for _ in range(4)],
          "pending": [slow(big) for _ in range(8)],
          "params": [jax.device_put(jnp.arange(256.0) + i, spec) for i in range(500)]}


class Holder:
  """Owns device arrays; its bound method is a thread's target."""

  def __init__(self):
    self.state = device_state()
    self.queue = queue.Queue()

  def wait(self):
    while self.queue.get() is not None:
      pass


def thread_case(join: bool) -> None:
  holder = Holder()
  thread = threading.Thread(target=holder.wait, daemon=True)
  thread.start()
  holder.queue.put(None)
  if join:
    thread.join()


def bar_case(path: str) -> None:
  spec = importlib.util.spec_from_file_location("progress_under_test", path)
  progress = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(progress)
  schedule = types.SimpleNamespace(t_initial=2, t_offline=2)
  trainer = types.SimpleNamespace(config=types.SimpleNamespace(schedule=schedule),
                                  num_iterations=2, updates=0, env_steps=0,
                                  state=device_state())
  old_api = "trainer" in inspect.signature(progress.ProgressBar).parameters
  bar = (progress.ProgressBar(trainer, "repro") if old_api else
         progress.ProgressBar(6, 2, trainer.updates, trainer.env_steps, "repro"))
  for updates in (2, 4, 6):
    metrics = {"loss": trainer.state["pending"][-1] * updates}  # a chunk computing
    if old_api:
      bar.dispatched(metrics, updates)
    else:
      bar.dispatched(metrics, updates, trainer.env_steps)
    trainer.env_steps += 1
  bar.record({"env_steps": 0, "normalized_score": [1.0]})
  bar.close(True)


if __name__ == "__main__":
  assert len(jax.devices()) == 4, "run with XLA_FLAGS=--xla_force_host_platform_device_count=4"
  mode = sys.argv[1]
  if mode in ("daemon", "joined"):
    thread_case(join=mode == "joined")
  elif mode == "bar":
    bar_case(sys.argv[2])
  else:
    sys.exit(f"unknown mode {mode!r}: daemon, joined or bar")
