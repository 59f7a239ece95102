"""A campaign's runs as ONE compact archive (device side, `campaign pack`) and back into the
repository (`campaign collect`), with a provenance record; a finished run is never overwritten.

An archive holds manifest.json (campaign, host, card, commit, date, the device's campaign log:
the commands it ran),
<campaign>/<task>/<column>/<run>/{config.json, metrics.jsonl, summary.json, log.txt} of every run
directory, the newest checkpoint of an unfinished run when it is small, and logs/<job>.log.
"""
from __future__ import annotations

import contextlib
import errno
import glob
import gzip
import hashlib
import io
import json
import os
import shutil
import subprocess
import tarfile
import tempfile
import time
import zlib

from adaptive_q import records
from adaptive_q.runner import git_commit
from experiments.campaign import grid
from experiments.campaign.spec import CampaignError

RUN_FILES = ("config.json", "metrics.jsonl", "log.txt", "timing.jsonl",
             "summary.json")  # summary.json last
MAX_ARCHIVE_BYTES = 15 * 2 ** 20  # one $OUT file holds at most 16 MiB
MAX_LOG_BYTES = 2 ** 20
MANIFEST_KEYS = ("campaign", "packed_at", "host", "card", "commit", "runs", "campaign_log")


def run_dirs(campaign_dir: str) -> list[str]:
  return sorted(os.path.dirname(p) for p in glob.glob(os.path.join(campaign_dir, "*", "*", "*",
                                                                   "config.json")))


def newest_checkpoint(run: str):
  """(path, bytes) of the newest complete checkpoint of a run directory, or None."""
  found = sorted(glob.glob(os.path.join(run, "checkpoints", "iter_*", "meta.json")))
  if not found:
    return None
  path = os.path.dirname(found[-1])
  return path, sum(os.path.getsize(os.path.join(path, f)) for f in os.listdir(path))


def _records(path: str) -> int:
  if not os.path.isfile(path):
    return 0
  with open(path) as f:
    return sum(1 for line in f if line.strip())


def _card() -> str:
  try:
    out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                         capture_output=True, text=True, timeout=20).stdout.strip()
    return ", ".join(out.splitlines()) or "unknown"
  except (OSError, subprocess.SubprocessError):
    return "unknown (no nvidia-smi)"


def _check_pack_paths(campaign_dir: str, out: str) -> None:
  """CampaignError unless the campaign folder and the folder of the archive `out` exist."""
  root, name = os.path.split(campaign_dir)
  if not os.path.isdir(campaign_dir):
    raise CampaignError(f"pack: {campaign_dir} does not exist (no run of campaign {name} under "
                       f"--results_root={root}); check --results_root")
  folder = os.path.dirname(os.path.abspath(out))
  if os.path.isdir(out):
    raise CampaignError(f"pack --out={out} is a folder; pass the archive's file name, e.g. "
                        f"--out={os.path.join(out, name + '.tgz')}")
  if not os.path.isdir(folder):
    raise CampaignError(f"pack --out={out}: the folder {folder} does not exist; create it or pass "
                       "another --out")


def pack(campaign_dir: str, out: str, logs: str | None = None,
         max_checkpoint_mib: float = grid.MAX_CHECKPOINT_MIB,
         checkpoints: bool = True) -> list[str]:
  """Writes the archive `out`; returns its member names. Drops the checkpoints when the archive
  would exceed MAX_ARCHIVE_BYTES. CampaignError when there is no campaign folder or no folder
  for `out`."""
  _check_pack_paths(campaign_dir, out)
  parent, name = os.path.split(os.path.abspath(campaign_dir))
  members, states = [], {}
  for run in run_dirs(campaign_dir):
    rel = os.path.relpath(run, parent)
    done = os.path.isfile(os.path.join(run, "summary.json"))
    states[rel] = "done" if done else "partial"
    members += [(os.path.join(run, f), os.path.join(rel, f)) for f in RUN_FILES
                if os.path.isfile(os.path.join(run, f))]
    ckpt = None if done or not checkpoints else newest_checkpoint(run)
    if ckpt and ckpt[1] <= max_checkpoint_mib * 2 ** 20:
      members += [(os.path.join(ckpt[0], f), os.path.join(rel, os.path.relpath(ckpt[0], run), f))
                  for f in sorted(os.listdir(ckpt[0]))]
  log_path = os.path.join(campaign_dir, "campaign_log.jsonl")
  campaign_log = []
  if os.path.isfile(log_path):
    with open(log_path) as f:
      campaign_log = [json.loads(line) for line in f if line.strip()]
  for job_log in sorted(glob.glob(os.path.join(logs, "*", "log"))) if logs else ():
    members.append((job_log, f"logs/{os.path.basename(os.path.dirname(job_log))}.log"))
  manifest = {"campaign": name, "packed_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "host": os.uname().nodename, "card": _card(), "commit": git_commit(), "runs": states,
              "campaign_log": campaign_log}
  tmp = f"{out}.tmp"
  try:
    _write_archive(tmp, manifest, members)
  except OSError as e:
    with contextlib.suppress(OSError):
      os.remove(tmp)
    raise CampaignError(f"pack --out={out}: cannot write {e.filename or tmp} ({e.strerror or e}); "
                        "make room or pass another --out (nothing was written)") from None
  if os.path.getsize(tmp) > MAX_ARCHIVE_BYTES and checkpoints:
    os.remove(tmp)
    print("archive too big with checkpoints; packing without them")
    return pack(campaign_dir, out, logs, max_checkpoint_mib, checkpoints=False)
  os.replace(tmp, out)
  n_ckpt = len({os.path.dirname(a) for _, a in members if "/checkpoints/" in a})
  print(f"packed {list(states.values()).count('done')} finished and "
        f"{list(states.values()).count('partial')} unfinished runs ({n_ckpt} checkpoints) -> {out} "
        f"({os.path.getsize(out) / 1024:.0f} KiB)")
  return ["manifest.json"] + [a for _, a in members]


def _write_archive(tmp: str, manifest: dict, members: list) -> None:
  """The gzipped tar `tmp`: manifest.json, then each (source, name) of `members` (a job log's
  last MAX_LOG_BYTES)."""
  with tarfile.open(tmp, "w:gz") as tar:
    data = json.dumps(manifest, indent=1).encode()
    info = tarfile.TarInfo("manifest.json")
    info.size, info.mtime = len(data), int(time.time())
    tar.addfile(info, io.BytesIO(data))
    for src, arcname in members:
      if arcname.startswith("logs/") and os.path.getsize(src) > MAX_LOG_BYTES:
        with open(src, "rb") as f:
          f.seek(-MAX_LOG_BYTES, os.SEEK_END)
          data = f.read()
        info = tarfile.TarInfo(arcname)
        info.size, info.mtime = len(data), int(os.path.getmtime(src))
        tar.addfile(info, io.BytesIO(data))
      else:
        tar.add(src, arcname)


def _unpack(archive: str, tmp: str) -> dict:
  """Extracts `archive` into `tmp`; its manifest, checked: every run it lists is there.
  CampaignError for a missing, truncated, corrupt, non-tar or incomplete archive."""
  try:
    if not os.path.isfile(archive):
      raise ValueError("no such file")
    with gzip.open(archive) as f:  # the whole stream: a truncated or corrupt one fails here
      while f.read(2 ** 20):
        pass
    with tarfile.open(archive, "r:gz") as tar:
      tar.extractall(tmp, filter="data")
    if not os.path.isfile(os.path.join(tmp, "manifest.json")):
      raise ValueError("it holds no manifest.json")
    with open(os.path.join(tmp, "manifest.json")) as f:
      manifest = json.load(f)
    missing = [k for k in MANIFEST_KEYS if k not in manifest]
    if missing:
      raise ValueError(f"its manifest lacks {', '.join(missing)}")
    name = manifest["campaign"]
    if not isinstance(name, str) or name in ("", ".", "..") or os.sep in name:
      raise ValueError(f"its manifest names campaign {name!r}")
    for rel, state in manifest["runs"].items():
      files = ("config.json", "summary.json") if state == "done" else ("config.json",)
      if not all(os.path.isfile(os.path.join(tmp, rel, f)) for f in files):
        raise ValueError(f"its manifest lists {rel}, which it does not hold")
  except OSError as e:
    if e.errno != errno.ENOSPC:
      raise CampaignError(f"{archive} is damaged or incomplete ({e}); copy it again from the "
                          "device (nothing was collected)") from None
    raise CampaignError(f"collect: no room to unpack {archive} in {tmp} ({e.strerror}); make "
                        "room there or set TMPDIR (nothing was collected)") from None
  except (EOFError, ValueError, TypeError, AttributeError, zlib.error,
          tarfile.TarError) as e:
    raise CampaignError(f"{archive} is damaged or incomplete ({e}); copy it again from the "
                       "device (nothing was collected)") from None
  return manifest


def _lock(run: str):
  """Takes run directory `run` as experiments.run does (records.RunRecords.lock): (the open
  .lock, None), or (None, the pid of the process that holds it)."""
  return records.take_lock(os.path.join(run, ".lock"))


def _unlock(handle, run: str) -> None:
  """Releases _lock's `handle`: removes run/.lock when it is still that file (after a swap it
  went with the old directory), then closes it."""
  try:
    if os.path.samestat(os.fstat(handle.fileno()), os.stat(os.path.join(run, ".lock"))):
      os.remove(os.path.join(run, ".lock"))
  except FileNotFoundError:
    pass
  handle.close()


def _same(a: str, b: str) -> bool:
  """Whether two run directories hold the same summary.json and metrics.jsonl."""
  def read(d, f):
    return open(os.path.join(d, f), "rb").read() if os.path.isfile(os.path.join(d, f)) else None
  return all(read(a, f) == read(b, f) for f in ("summary.json", "metrics.jsonl"))


def _finished(run: str) -> bool:
  """Whether `run` holds a finished run: a summary.json, and every file readable (an empty or
  torn summary.json, a full disk's, is no finished run: the archive's copy replaces it)."""
  return os.path.isfile(os.path.join(run, "summary.json")) and not grid.run_damage(run)[0]


def _swap(run: str, dest: str, stage: str, old: str) -> None:
  """Makes `dest` the archive's `run`, whole or not at all: its files are copied to `stage`
  first (a full disk stops here, `dest` as it was), with the entries of `dest` the archive does
  not bring (its checkpoints when the archive holds none and the run is unfinished, a
  tensorboard folder); then two renames put `stage` in its place and `dest` is removed (`old`)."""
  os.makedirs(stage)
  for f in RUN_FILES:
    if os.path.isfile(os.path.join(run, f)):
      shutil.copyfile(os.path.join(run, f), os.path.join(stage, f))
  if os.path.isdir(os.path.join(run, "checkpoints")):
    shutil.copytree(os.path.join(run, "checkpoints"), os.path.join(stage, "checkpoints"))
  done = os.path.isfile(os.path.join(run, "summary.json"))
  keep = [n for n in os.listdir(dest) if n not in RUN_FILES and n != ".lock"
          and not os.path.exists(os.path.join(stage, n)) and not (n == "checkpoints" and done)]
  moved = []
  try:
    for name in keep:
      os.rename(os.path.join(dest, name), os.path.join(stage, name))
      moved.append(name)
    os.makedirs(os.path.dirname(old), exist_ok=True)
    os.rename(dest, old)
  except OSError:
    for name in moved:  # dest as it was
      os.rename(os.path.join(stage, name), os.path.join(dest, name))
    raise
  try:
    os.rename(stage, dest)
  except OSError:
    os.rename(old, dest)
    raise
  shutil.rmtree(old, ignore_errors=True)


def _alive(pid: str) -> bool:
  """Whether the process `pid` (digits) is running."""
  try:
    os.kill(int(pid), 0)
  except (ValueError, ProcessLookupError):
    return False
  except PermissionError:  # another user's
    pass
  return True


def _clean(stage_root: str, dest_campaign: str) -> None:
  """Removes a collect's staging folder `stage_root`: a run directory it had moved away (old/)
  and not replaced is renamed back first; one whose place was taken meanwhile stays there."""
  old = os.path.join(stage_root, "old")
  moved = lambda: [p for p in glob.glob(os.path.join(old, "*", "*", "*")) if os.path.isdir(p)]
  for run in moved():
    dest = os.path.join(dest_campaign, os.path.relpath(run, old))
    if not os.path.exists(dest):
      os.makedirs(os.path.dirname(dest), exist_ok=True)
      os.rename(run, dest)
  shutil.rmtree(os.path.join(stage_root, "new"), ignore_errors=True)
  if not moved():
    shutil.rmtree(stage_root, ignore_errors=True)


def _recover(dest_campaign: str) -> None:
  """Cleans up what an earlier collect that was killed left (.collect-<pid>/ of a process
  gone)."""
  for leftover in glob.glob(os.path.join(dest_campaign, ".collect-*")):
    if not _alive(leftover.rsplit("-", 1)[-1]):  # else a collect that is running
      _clean(leftover, dest_campaign)


def _collect_run(run: str, dest: str, stage_root: str, rel: str) -> tuple[str, str]:
  """(outcome, why) of collecting the archive's run directory `run` into `dest`, holding the
  workdir lock of `dest` meanwhile: busy (a live run holds the lock: its pid), kept, unchanged,
  refused, skipped (unfinished and without a checkpoint: nothing a rerun could resume from), or
  the archive's copied whole (added, updated)."""
  done = os.path.isfile(os.path.join(run, "summary.json"))
  if not done and newest_checkpoint(run) is None:
    return "skipped", ""
  existed = os.path.isdir(dest)
  os.makedirs(dest, exist_ok=True)
  handle, owner = _lock(dest)
  if handle is None:
    return "busy", owner
  try:
    if _finished(dest):
      return ("kept" if not done else "unchanged" if _same(run, dest) else "refused"), ""
    if not done and _records(os.path.join(dest, "metrics.jsonl")) > _records(
        os.path.join(run, "metrics.jsonl")):
      return "kept", ""
    _swap(run, dest, os.path.join(stage_root, "new", rel), os.path.join(stage_root, "old", rel))
    return ("updated" if existed else "added"), ""
  finally:
    _unlock(handle, dest)
    if not existed and os.path.isdir(dest) and not os.listdir(dest):
      os.rmdir(dest)


def _copy_logs(tmp: str, dest_campaign: str, stamp: str) -> None:
  """The archive's job logs into <campaign>/logs/<packed_at>_<job>.log, each whole or not."""
  for log in sorted(glob.glob(os.path.join(tmp, "logs", "*.log"))):
    os.makedirs(os.path.join(dest_campaign, "logs"), exist_ok=True)
    path = os.path.join(dest_campaign, "logs", f"{stamp}_{os.path.basename(log)}")
    shutil.copyfile(log, f"{path}.tmp.{os.getpid()}")
    os.replace(f"{path}.tmp.{os.getpid()}", path)


OUTCOMES = ("added", "updated", "unchanged", "kept", "skipped", "refused", "busy", "damaged")


def collect(archive: str, results_root: str) -> dict[str, list]:
  """Unpacks `archive` into <results_root>/<campaign>/, each run directory whole or not at all
  (copied beside it, then renamed into place); when that adds or updates a run, appends an
  entry (archive, device's card / commit / date / commands) to its provenance.json. Returns
  {added, updated, unchanged, kept, skipped, refused: run names; busy, damaged: (run name,
  why)}: an unfinished run the archive brings without a checkpoint is skipped (its job starts
  over, so nothing of it is worth keeping; its log is collected); a finished run here is left alone (kept when the archive's is unfinished, refused when it is
  finished and differs), an unfinished one is replaced by the archive's unless it has more
  records here (kept); one a live run holds (its workdir lock) is left alone (busy: the pid),
  and an archive's run with a file that cannot be read is not collected (damaged). CampaignError,
  with nothing written, for an archive that is damaged or incomplete; and when a file cannot be
  written (a full disk), naming it, the run being written as it was, the ones before it
  collected: a retry finishes the job."""
  out = {k: [] for k in OUTCOMES}
  failed = ""
  with tempfile.TemporaryDirectory() as tmp:
    manifest = _unpack(archive, tmp)
    name = manifest["campaign"]
    dest_campaign = os.path.join(results_root, name)
    stage_root = os.path.join(dest_campaign, f".collect-{os.getpid()}")
    try:
      os.makedirs(dest_campaign, exist_ok=True)
      _recover(dest_campaign)
      for run in run_dirs(os.path.join(tmp, name)):
        rel = os.path.relpath(run, os.path.join(tmp, name))
        file, why = grid.run_damage(run)
        if file:
          out["damaged"].append((rel, f"its {file} cannot be read ({why})"))
          continue
        outcome, why = _collect_run(run, os.path.join(dest_campaign, rel), stage_root, rel)
        out[outcome].append((rel, why) if outcome == "busy" else rel)
      _copy_logs(tmp, dest_campaign, manifest["packed_at"].replace(":", ""))
    except OSError as e:
      failed = f"cannot write {e.filename or dest_campaign} ({e.strerror or e})"
    finally:
      _clean(stage_root, dest_campaign)
  if out["added"] or out["updated"]:
    try:
      _provenance(archive, manifest, dest_campaign, out)
    except OSError as e:
      failed = failed or f"cannot write {e.filename} ({e.strerror or e})"
  if failed:
    done = len(out["added"]) + len(out["updated"])
    raise CampaignError(f"collect: {failed}; each run is as it was or as the archive has it "
                        f"({done} collected): make room (or fix the folder) and collect again "
                        "to finish")
  return out


def _provenance(archive: str, manifest: dict, dest_campaign: str, out: dict) -> None:
  """Appends the collect's entry to <campaign>/provenance.json (rewritten whole)."""
  with open(archive, "rb") as f:
    digest = hashlib.sha256(f.read()).hexdigest()
  entry = {"archive": os.path.basename(archive), "sha256": digest,
           "collected_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "collector_commit": git_commit(),
           "device": {k: manifest[k] for k in ("host", "card", "commit", "packed_at")},
           "commands": [e["command"] for e in manifest["campaign_log"] if "command" in e],
           **{k: [r if isinstance(r, str) else f"{r[0]}: {r[1]}" for r in v]
              for k, v in out.items() if v}}
  path = os.path.join(dest_campaign, "provenance.json")
  history = json.load(open(path)) if os.path.isfile(path) else []
  try:
    with open(path + ".tmp", "w") as f:
      json.dump(history + [entry], f, indent=1)
      f.write("\n")
    os.replace(path + ".tmp", path)
  except OSError:
    with contextlib.suppress(OSError):
      os.remove(path + ".tmp")
    raise


def collect_main(archive: str, results_root: str) -> int:
  """collect, a line per outcome; exit status 1 when a run was refused, busy or damaged."""
  out = collect(archive, results_root)
  for kind in ("added", "updated", "unchanged", "kept"):
    if out[kind]:
      print(f"{kind}: {', '.join(out[kind])}")
  for rel in out["skipped"]:
    print(f"skipped: {rel} is unfinished and the archive holds no checkpoint of it (its job "
          "starts over; its log is in the campaign's logs/)")
  for rel in out["refused"]:
    print(f"refused: {rel} is finished here and differs in the archive; it was not overwritten "
          "(move it away to take the archive's)")
  for rel, pid in out["busy"]:
    print(f"busy: {rel} is in use by a run here (pid {pid}); nothing of it was copied (collect "
          "again once that run ends)")
  for rel, why in out["damaged"]:
    print(f"damaged: {rel} in the archive: {why}; it was not collected (pack it again on the "
          "device)")
  return 1 if out["refused"] or out["busy"] or out["damaged"] else 0
