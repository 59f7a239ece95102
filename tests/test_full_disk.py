"""A full disk or a torn file in a workdir (issue 32 E4, E6, E17): one line naming the file and
the fix, nothing half-written left behind, no traceback of a later clean-up burying the cause.
The disk is filled by an OSError(ENOSPC) where the write happens (a tmpfs of a few KiB shows the
same through experiments.run: BUILD.md "Reliability")."""
import errno
import json
import os
import threading

import numpy as np
import pytest

from adaptive_q import checkpoint, records
from adaptive_q.checkpoint import Checkpointer, CheckpointError
from adaptive_q.records import RunRecords, TensorBoardEvents, WorkdirError

ENOSPC = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def no_space(*args, **kwargs):
  raise ENOSPC


def test_atomic_write_on_a_full_disk_leaves_the_file_as_it_was(tmp_path, monkeypatch):
  """config.json, metrics.jsonl's rewrite, summary.json: WorkdirError naming the file, the old
  content kept, no <file>.tmp.<pid> left (E4)."""
  run = RunRecords(str(tmp_path))
  run.write_config({"a": 1})
  monkeypatch.setattr(records.os, "fsync", no_space)
  for write, name in ((lambda: run.write_config({"a": 2}), "config.json"),
                      (lambda: run.write_summary({"s": 1}), "summary.json"),
                      (lambda: run.start_metrics([{"i": 0}]), "metrics.jsonl")):
    with pytest.raises(WorkdirError) as e:
      write()
    assert str(e.value) == (f"cannot write {tmp_path / name} (No space left on device); free "
                            "disk space or fix the folder's permissions, then rerun the same "
                            "command")
  assert sorted(os.listdir(tmp_path)) == ["config.json"]
  assert run.read_config() == {"a": 1}
  with pytest.raises(WorkdirError, match="cannot write .*metrics.jsonl \\(No space left"):
    run.append({"i": 1})


def test_checkpoint_on_a_full_disk_says_whether_older_ones_exist(tmp_path, monkeypatch):
  """Before the first checkpoint there is none to fall back to: the message must not say the
  older ones are intact (E17); after one, it does."""
  ckpts = Checkpointer(str(tmp_path / "checkpoints"))
  write = checkpoint._write
  monkeypatch.setattr(checkpoint, "_write", no_space)
  with pytest.raises(CheckpointError) as e:
    ckpts.save(0, {"a": np.zeros(3)}, {})
  message = str(e.value)
  assert "intact" not in message, message
  assert "no earlier checkpoint exists, so the rerun starts the run over" in message, message
  monkeypatch.setattr(checkpoint, "_write", write)
  ckpts.save(0, {"a": np.zeros(3)}, {})
  monkeypatch.setattr(checkpoint, "_write", no_space)
  with pytest.raises(CheckpointError, match="iter_000001 \\(No space left on device\\); the "
                                            "older checkpoints are intact: free disk space"):
    ckpts.save(1, {"a": np.ones(3)}, {})
  assert ckpts.iterations() == [0] and not [n for n in os.listdir(ckpts.directory)
                                            if n.startswith(".tmp-")]


def test_tensorboard_write_errors_are_a_note_and_stop_its_thread(tmp_path, monkeypatch, capsys):
  """Closing the events writer on a full disk (runner._drive's finally, while a CheckpointError
  propagates) raises nothing and leaves no writer thread; one note names the folder (E17)."""
  pytest.importorskip("tensorboardX")
  before = set(threading.enumerate())
  events = TensorBoardEvents(str(tmp_path), 0)
  events.add({"iteration": 0, "env_steps": 0, "critic_loss": [1.0, 2.0]})
  file_writer = events.writer.file_writer.event_writer
  monkeypatch.setattr(file_writer._ev_writer, "flush", no_space)
  events.close()
  events.close()  # idempotent
  assert capsys.readouterr().err == (f"note: TensorBoard events in {tmp_path / 'tensorboard'} "
                                     "stopped (No space left on device); metrics.jsonl keeps "
                                     "every record\n")
  assert set(threading.enumerate()) <= before, threading.enumerate()


@pytest.mark.parametrize("text", ['{"config": {"task": ', "", "[1, 2]", "\xff\xfe"])
def test_torn_config_and_summary_name_the_file_and_the_fix(tmp_path, text):
  """A run killed while writing, or a damaged file: WorkdirError (experiments.run prints it in
  one line) naming the file and what to do, not the JSON decoder's text alone (E6)."""
  run = RunRecords(str(tmp_path))
  for name, read, fix in (("config.json", run.read_config, "pass --overwrite to start this run "
                                                           "over"),
                          ("summary.json", run.read_summary, "delete it and rerun the same "
                                                             "command")):
    (tmp_path / name).write_bytes(text.encode("latin-1"))
    with pytest.raises(WorkdirError) as e:
      read()
    message = str(e.value)
    assert message.startswith(f"{tmp_path / name} is damaged (") and fix in message, message
    assert "\n" not in message
