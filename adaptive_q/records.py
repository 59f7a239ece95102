"""What a run leaves in its workdir: config.json, metrics.jsonl (one line per evaluation),
timing.jsonl (where the host's seconds went at each of those boundaries: loop.Trainer.phase_s),
checkpoints/ (adaptive_q/checkpoint.py), summary.json, and tensorboard/ when tensorboardX is
installed. Finished results are never overwritten unless asked to."""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import sys
import tempfile
from typing import Any, Iterable, Optional

import numpy as np


class ResultsExist(FileExistsError):
  pass


class WorkdirError(RuntimeError):
  """The workdir cannot be created, written, or is in use by another run."""


def _write_failed(path: str, e: OSError) -> WorkdirError:
  """The one-line error of a workdir file that could not be written (a full disk, say)."""
  return WorkdirError(f"cannot write {path} ({e.strerror or e}); free disk space or fix the "
                      "folder's permissions, then rerun the same command")


def _atomic_write(path: str, text: str) -> None:
  """Writes `path` through a temporary file renamed over it; on failure the temporary file is
  removed, `path` is as it was, and WorkdirError names it."""
  tmp = f"{path}.tmp.{os.getpid()}"
  try:
    with open(tmp, "w") as f:
      f.write(text)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except OSError as e:
    with contextlib.suppress(OSError):
      os.remove(tmp)
    raise _write_failed(path, e) from None


class RunRecords:
  def __init__(self, workdir: str):
    self.workdir = workdir
    self.created = not os.path.isdir(workdir)  # removed again if the run leaves it empty
    _check_writable(workdir)
    self.metrics_path = os.path.join(workdir, "metrics.jsonl")
    self.timing_path = os.path.join(workdir, "timing.jsonl")  # appended: a resume's lines follow
    self.timing_failed = False
    self.summary_path = os.path.join(workdir, "summary.json")

  @property
  def finished(self) -> bool:
    """Whether summary.json holds a finished run."""
    return os.path.exists(self.summary_path)

  def lock(self) -> "WorkdirLock":
    """Takes the workdir for this process until the lock is closed (or the process exits);
    raises WorkdirError while another run holds it."""
    path = os.path.join(self.workdir, ".lock")
    handle, owner = take_lock(path)
    if handle is None:
      raise WorkdirError(f"workdir {self.workdir} is in use by another run (pid {owner}); wait "
                         "for it to finish or stop it, or pass another --workdir")
    return WorkdirLock(handle, path, self.workdir if self.created else None)

  def write_config(self, config: dict[str, Any]) -> None:
    _atomic_write(os.path.join(self.workdir, "config.json"), json.dumps(config, indent=2) + "\n")

  def read_config(self) -> Optional[dict[str, Any]]:
    """config.json (None: none); WorkdirError naming it and the fix when it is damaged."""
    path = os.path.join(self.workdir, "config.json")
    if not os.path.exists(path):
      return None
    return _read_json(path, "pass --overwrite to start this run over (this deletes its "
                            "checkpoints), or choose another --workdir")

  def start_metrics(self, records: Iterable[dict[str, Any]] = ()) -> None:
    """Rewrites metrics.jsonl with `records` (none: a fresh file; on resume, a checkpoint's)."""
    _atomic_write(self.metrics_path, "".join(json.dumps(r) + "\n" for r in records))

  def append(self, record: dict[str, Any]) -> None:
    """Appends one line (a torn last line of a failed write is rewritten on resume: the
    checkpoint's records replace the file, `start_metrics`)."""
    try:
      with open(self.metrics_path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())
    except OSError as e:
      raise _write_failed(self.metrics_path, e) from None

  def append_timing(self, line: dict[str, Any]) -> None:
    """Appends one line to timing.jsonl, where the host's seconds went at this boundary
    (Trainer.phase_s): a diagnostic, so a failed write warns once and never stops the run."""
    if self.timing_failed:
      return
    try:
      with open(self.timing_path, "a") as f:
        f.write(json.dumps(line) + "\n")
    except OSError as e:
      self.timing_failed = True
      print(f"warning: cannot write {self.timing_path} ({e.strerror or e}); the run goes on "
            "without it", file=sys.stderr, flush=True)

  def read_metrics(self) -> list[dict[str, Any]]:
    if not os.path.exists(self.metrics_path):
      return []
    with open(self.metrics_path) as f:
      return [json.loads(line) for line in f if line.strip()]

  def discard_summary(self) -> None:
    """Removes summary.json (a run that starts over must not leave the old one behind)."""
    if os.path.exists(self.summary_path):
      os.remove(self.summary_path)

  def write_summary(self, summary: dict[str, Any]) -> None:
    _atomic_write(self.summary_path, json.dumps(summary, indent=2) + "\n")

  def read_summary(self) -> dict[str, Any]:
    """summary.json; WorkdirError naming it and the fix when it is damaged."""
    return _read_json(self.summary_path, "delete it and rerun the same command (the run resumes "
                                         "from its last checkpoint and writes it again), or pass "
                                         "--overwrite to start the run over")


class TensorBoardEvents:
  """Each record's per-seed fields, averaged over seeds, as TensorBoard scalars at step
  env_steps in <workdir>/tensorboard: a live view of a run. Does nothing without tensorboardX
  (the `tensorboard` extra). `next_step`: env_steps of the next record; events a killed run
  wrote from there on are dropped (TensorBoard's purge_step), so a resume does not repeat them."""

  def __init__(self, workdir: str, next_step: int):
    self.writer, self.directory = None, os.path.join(workdir, "tensorboard")
    try:
      from tensorboardX import SummaryWriter
    except ImportError:
      return
    try:
      self.writer = SummaryWriter(self.directory, purge_step=next_step)
    except OSError as e:
      self._stop(e)

  def add(self, record: dict[str, Any]) -> None:
    if self.writer is None:
      return
    number = lambda v: isinstance(v, (int, float))
    try:
      for name, value in record.items():
        per_seed = isinstance(value, list) and value and all(map(number, value))
        if name not in ("iteration", "env_steps") and (number(value) or per_seed):
          self.writer.add_scalar(name, float(np.mean(value)), record["env_steps"])
      self.writer.flush()
    except OSError as e:
      self._stop(e)

  def close(self) -> None:
    """Closes the writer (its thread joined); a write error is a one-line note, not raised:
    the events are a live view, and the run's own error (if any) is the one to report."""
    if self.writer is None:
      return
    try:
      self.writer.close()
      self.writer = None
    except OSError as e:
      self._stop(e)

  def _stop(self, error: OSError) -> None:
    """Drops the events after a write error with a one-line note; stops the writer's logger
    thread (tensorboardX's close stops it only after a flush that succeeded)."""
    print(f"note: TensorBoard events in {self.directory} stopped ({error.strerror or error}); "
          "metrics.jsonl keeps every record", file=sys.stderr, flush=True)
    writer, self.writer = self.writer, None
    for file_writer in ((writer and writer.all_writers) or {}).values():
      events = file_writer.event_writer
      worker = getattr(events, "_worker", None)
      if worker is not None and worker.is_alive():
        worker.stop()
      if getattr(events, "_event_queue", None) is not None:
        events._event_queue.close()
        events._event_queue.join_thread()
      events._closed = True


def _read_json(path: str, fix: str) -> Any:
  """A workdir's JSON object; WorkdirError naming the file and `fix` when it is torn or not
  a JSON object."""
  try:
    with open(path, "rb") as f:
      value = json.loads(f.read().decode())
    problem = None if isinstance(value, dict) else f"a JSON {type(value).__name__}, not an object"
  except (ValueError, UnicodeDecodeError) as e:  # json.JSONDecodeError is a ValueError
    problem = f"not JSON: {e}"
  if problem:
    raise WorkdirError(f"{path} is damaged ({problem}; a run killed while writing it?); {fix}")
  return value


def take_lock(path: str):
  """An exclusive flock on the file `path`, which then holds this process's pid, as a run takes
  its workdir's .lock: (the open file, None), or (None, the holder's pid) while another process
  holds it."""
  while True:
    handle = open(path, "a+")
    try:
      fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      handle.seek(0)
      owner = handle.read().strip() or "unknown"
      handle.close()
      return None, owner
    if _same_file(handle, path):
      break
    handle.close()  # its holder removed it as we opened it: take the new one
  handle.truncate(0)
  handle.write(f"{os.getpid()}\n")
  handle.flush()
  return handle, None


def _same_file(handle, path: str) -> bool:
  """Whether the open `handle` is the file `path` names now."""
  try:
    return os.path.samestat(os.fstat(handle.fileno()), os.stat(path))
  except FileNotFoundError:
    return False


class WorkdirLock:
  """A held workdir lock. Closing it removes `.lock` (a refused run leaves nothing behind), and
  `created_dir` (the workdir, when this run created it) if that is then empty."""

  def __init__(self, handle, path: str, created_dir: Optional[str]):
    self.handle, self.path, self.created_dir = handle, path, created_dir

  def close(self) -> None:
    if self.handle.closed:
      return
    with contextlib.suppress(FileNotFoundError):  # removed while held: whoever opened it too
      os.remove(self.path)                         # finds it gone and retries (`RunRecords.lock`)
    self.handle.close()
    if self.created_dir is not None:
      try:
        os.rmdir(self.created_dir)
      except OSError:  # it holds the run's files
        pass

  def __enter__(self) -> "WorkdirLock":
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def _check_writable(workdir: str) -> None:
  """Creates `workdir` and writes a probe file in it; WorkdirError naming the fix otherwise."""
  try:
    os.makedirs(workdir, exist_ok=True)
    with tempfile.TemporaryFile(dir=workdir):
      pass
  except OSError as e:
    raise WorkdirError(f"workdir {workdir} is not writable ({e.strerror or e}); pass a writable "
                       "--workdir") from None


def summarize(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
  """Max over training (as the paper's Table 1) and final normalized score, per seed and
  mean/std over seeds."""
  records = list(records)
  scores = np.array([r["normalized_score"] for r in records])  # [evals, S]
  best, final = scores.max(0), scores[-1]
  stat = lambda x: {"mean": float(x.mean()), "std": float(x.std()), "per_seed": x.tolist()}
  return {"max_normalized_score": stat(best), "final_normalized_score": stat(final),
          "final_return": stat(np.array(records[-1]["eval_return"])),
          "evaluations": len(records), "updates": records[-1]["updates"],
          "env_steps": records[-1]["env_steps"], "wall_time": records[-1]["wall_time"]}
