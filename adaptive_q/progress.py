"""A run's progress bar: updates done (of all the run's updates), env steps, phase and score.

Updates are dispatched to the device asynchronously, so the bar counts an update chunk when its
results exist: a watcher thread waits on each dispatched chunk's metrics in order. Before the
first chunk is dispatched the run is compiling; the phase then reads pre-training until
t_initial updates are done, online after, and evaluating once every update is done.
"""
from __future__ import annotations

import queue
import threading

import jax
import numpy as np
from tqdm import tqdm


class ProgressBar:
  def __init__(self, trainer, desc: str):
    s = trainer.config.schedule
    self.trainer, self.t_initial = trainer, s.t_initial
    self.total = s.t_initial + trainer.num_iterations * s.t_offline
    self.postfix = {"phase": "compiling", "env_steps": trainer.env_steps}
    self.bar = tqdm(total=self.total, initial=trainer.updates, unit="update", desc=desc)
    self.bar.set_postfix(self.postfix)
    self._lock, self._closed = threading.Lock(), False
    self._queue: queue.Queue = queue.Queue()
    threading.Thread(target=self._watch, daemon=True).start()

  def dispatched(self, metrics, updates: int) -> None:
    """A chunk was dispatched (so compiled); its results bring the run to `updates` updates."""
    if self.postfix["phase"] == "compiling":
      self._show(phase="pre-training" if self.trainer.updates < self.t_initial else "online")
    self._queue.put((metrics, updates, self.trainer.env_steps))

  def _watch(self) -> None:
    while (item := self._queue.get()) is not None:
      metrics, updates, env_steps = item
      jax.block_until_ready(metrics)
      self._show(updates, env_steps=env_steps)

  def _show(self, updates=None, **postfix) -> None:
    with self._lock:
      if self._closed:
        return
      if updates is not None:
        self.bar.n = updates
        phase = ("pre-training" if updates < self.t_initial else
                 "evaluating" if updates == self.total else "online")
        self.postfix["phase"] = phase
      self.postfix.update(postfix)
      self.bar.set_postfix(self.postfix, refresh=False)
      self.bar.refresh()

  def record(self, record: dict) -> None:
    self._show(env_steps=record["env_steps"],
               score=f"{np.mean(record['normalized_score']):.1f}")

  def close(self, finished: bool) -> None:
    """Stops the bar; `finished`: every update is done (shows the total and phase done)."""
    self._queue.put(None)
    if finished:
      self._show(self.total, phase="done")
    with self._lock:
      self._closed = True
      self.bar.close()
