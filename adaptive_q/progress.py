"""A run's progress bar: updates done (of all the run's updates), env steps, phase and score.

Updates are dispatched to the device asynchronously, so the bar counts an update chunk when its
results exist: a watcher thread waits on each dispatched chunk's metrics in order. Before the
first chunk is dispatched the run is compiling; the phase then reads pre-training until
t_initial updates are done, online after, and evaluating once every update is done.

env_steps is one monotonic count: the env steps collected when the chunk shown was dispatched.
The score is the last evaluated record's, labelled with that record's own env steps (it lags).

The watcher holds no trainer and nothing of the run but plain numbers and the metrics of the
chunk it waits on, dropped once ready; close() joins it. A thread that outlived its work holding
device arrays would let their last reference die on it at interpreter exit, where the array
destructor's wait for the GIL ends the thread and the process aborts (issue 30 item 4,
experiments/results/progress_abort_2026-12-24/).
"""
from __future__ import annotations

import queue
import threading

import jax
import numpy as np
from tqdm import tqdm


def _watch(chunks: queue.Queue, show) -> None:
  """The watcher: waits on each queued chunk's metrics in order, then shows its counts; None
  ends it."""
  while (item := chunks.get()) is not None:
    metrics, updates, env_steps = item
    del item
    jax.block_until_ready(metrics)
    del metrics  # the device arrays are not kept while the next chunk is awaited
    show(updates, env_steps=env_steps)


class ProgressBar:
  """`total` updates of which `t_initial` pre-train; the run is at `updates` and `env_steps`."""

  def __init__(self, total: int, t_initial: int, updates: int, env_steps: int, desc: str):
    self.total, self.t_initial = int(total), int(t_initial)
    self.postfix = {"phase": "compiling", "env_steps": int(env_steps)}
    self.bar = tqdm(total=self.total, initial=int(updates), unit="update", desc=desc)
    self.bar.set_postfix(self.postfix)
    self._lock, self._closed = threading.Lock(), False
    self._queue: queue.Queue = queue.Queue()
    self._thread = threading.Thread(target=_watch, args=(self._queue, self._show),
                                    name="progress-watcher", daemon=True)
    self._thread.start()

  def dispatched(self, metrics, updates: int, env_steps: int) -> None:
    """A chunk was dispatched (so compiled); its results bring the run to `updates` updates,
    with `env_steps` env steps collected by then."""
    if self.postfix["phase"] == "compiling":
      self._show(phase="pre-training" if updates <= self.t_initial else "online")
    self._queue.put((metrics, int(updates), int(env_steps)))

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
    """An evaluated record: its score, labelled with its own env steps."""
    self._show(score=f"{np.mean(record['normalized_score']):.1f} "
                     f"(at {int(record['env_steps'])} env steps)")

  def close(self, finished: bool) -> None:
    """Stops the bar and joins its watcher; `finished`: every update is done (the watcher shows
    the last chunks, then the total and phase done). An unfinished run's chunks not yet awaited
    are dropped here, on the calling thread."""
    if not finished:
      with self._lock:
        self._closed = True
      try:
        while True:
          self._queue.get_nowait()
      except queue.Empty:
        pass
    self._queue.put(None)
    self._thread.join()
    if finished:
      self._show(self.total, phase="done")
    with self._lock:
      self._closed = True
      self.bar.close()
