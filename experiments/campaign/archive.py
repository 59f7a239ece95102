"""A campaign's runs as ONE compact archive (device side, `campaign pack`) and back into the
repository (`campaign collect`), with a provenance record; a finished run is never overwritten.

An archive holds manifest.json (campaign, host, card, commit, date, the device's campaign log:
the commands it ran),
<campaign>/<task>/<algo>/<run>/{config.json, metrics.jsonl, summary.json, log.txt} of every run
directory, the newest checkpoint of an unfinished run when it is small, and logs/<job>.log.
"""
from __future__ import annotations

import glob
import hashlib
import io
import json
import os
import shutil
import subprocess
import tarfile
import tempfile
import time

from adaptive_q.runner import git_commit

RUN_FILES = ("config.json", "metrics.jsonl", "log.txt", "summary.json")  # summary.json last
MAX_ARCHIVE_BYTES = 15 * 2 ** 20  # one $OUT file holds at most 16 MiB
MAX_LOG_BYTES = 2 ** 20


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


def pack(campaign_dir: str, out: str, logs: str | None = None, max_checkpoint_mib: float = 8.0,
         checkpoints: bool = True) -> list[str]:
  """Writes the archive `out`; returns its member names. Drops the checkpoints when the archive
  would exceed MAX_ARCHIVE_BYTES."""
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


def _same(a: str, b: str) -> bool:
  """Whether two run directories hold the same summary.json and metrics.jsonl."""
  def read(d, f):
    return open(os.path.join(d, f), "rb").read() if os.path.isfile(os.path.join(d, f)) else None
  return all(read(a, f) == read(b, f) for f in ("summary.json", "metrics.jsonl"))


def collect(archive: str, results_root: str) -> dict[str, list[str]]:
  """Unpacks `archive` into <results_root>/<campaign>/; when that adds or updates a run, appends
  an entry (archive, device's card / commit / date / commands) to its provenance.json.
  Returns {added, updated, unchanged, kept, refused}: a finished run here is left alone (refused
  when the archive's differs), an unfinished one is replaced by the archive's unless it has more
  records here (kept)."""
  out = {k: [] for k in ("added", "updated", "unchanged", "kept", "refused")}
  with tempfile.TemporaryDirectory() as tmp:
    with tarfile.open(archive) as tar:
      tar.extractall(tmp, filter="data")
    with open(os.path.join(tmp, "manifest.json")) as f:
      manifest = json.load(f)
    name = manifest["campaign"]
    dest_campaign = os.path.join(results_root, name)
    for run in run_dirs(os.path.join(tmp, name)):
      rel = os.path.relpath(run, os.path.join(tmp, name))
      dest = os.path.join(dest_campaign, rel)
      done = os.path.isfile(os.path.join(run, "summary.json"))
      if os.path.isfile(os.path.join(dest, "summary.json")):
        out["unchanged" if done and _same(run, dest) else "refused"].append(rel)
        continue
      if not done and _records(os.path.join(dest, "metrics.jsonl")) > _records(
          os.path.join(run, "metrics.jsonl")):
        out["kept"].append(rel)
        continue
      out["updated" if os.path.isdir(dest) else "added"].append(rel)
      os.makedirs(dest, exist_ok=True)
      if os.path.isdir(os.path.join(run, "checkpoints")) or done:
        shutil.rmtree(os.path.join(dest, "checkpoints"), ignore_errors=True)
      if os.path.isdir(os.path.join(run, "checkpoints")):
        shutil.copytree(os.path.join(run, "checkpoints"), os.path.join(dest, "checkpoints"))
      for f in RUN_FILES:
        if os.path.isfile(os.path.join(run, f)):
          shutil.copyfile(os.path.join(run, f), os.path.join(dest, f))
    stamp = manifest["packed_at"].replace(":", "")
    for log in sorted(glob.glob(os.path.join(tmp, "logs", "*.log"))):
      os.makedirs(os.path.join(dest_campaign, "logs"), exist_ok=True)
      shutil.copyfile(log, os.path.join(dest_campaign, "logs", f"{stamp}_{os.path.basename(log)}"))
  with open(archive, "rb") as f:
    digest = hashlib.sha256(f.read()).hexdigest()
  entry = {"archive": os.path.basename(archive), "sha256": digest,
           "collected_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "collector_commit": git_commit(),
           "device": {k: manifest[k] for k in ("host", "card", "commit", "packed_at")},
           "commands": [e["command"] for e in manifest["campaign_log"] if "command" in e],
           **{k: v for k, v in out.items() if v}}
  if not (out["added"] or out["updated"]):
    return out
  path = os.path.join(dest_campaign, "provenance.json")
  history = json.load(open(path)) if os.path.isfile(path) else []
  with open(path + ".tmp", "w") as f:
    json.dump(history + [entry], f, indent=1)
    f.write("\n")
  os.replace(path + ".tmp", path)
  return out


def collect_main(archive: str, results_root: str) -> int:
  """collect, a line per outcome; exit status 1 when a finished run was refused."""
  out = collect(archive, results_root)
  for kind, runs in out.items():
    if runs and kind != "refused":
      print(f"{kind}: {', '.join(runs)}")
  for rel in out["refused"]:
    print(f"refused: {rel} is finished here and differs in the archive; it was not overwritten "
          "(move it away to take the archive's)")
  return 1 if out["refused"] else 0
