"""Runs a campaign's planned jobs (experiments/campaign/plan.py): in order as local subprocesses
within a time budget (`campaign run`), or as a submitit job array (`campaign submit`)."""
from __future__ import annotations

import functools
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import time
from typing import Optional

from adaptive_q import config as config_lib
from experiments.campaign.grid import Job, campaign_dir, dataset_builds
from experiments.campaign.spec import Campaign, CampaignError
from experiments.campaign.timing import TimeModel

PAUSED = 75  # exit status: stopped with jobs left (experiments.run --max_minutes uses it too)
QUICK_FAILURE_S = 60.0  # a job failing this soon, then the next one alike: a systematic failure


def _missing_datasets(campaign: Campaign, job: Job) -> int:
  """How many of the job's tasks' datasets this machine would have to build first."""
  from adaptive_q.data import registry
  size = lambda t: config_lib.dataset_transitions(t, campaign.profile)  # the file its runs read
  return sum(not registry.dataset_path(t, size(t)).exists()
             for t in dataset_builds(campaign, job.tasks, job.columns[0]))


def _death_signal():
  """A preexec_fn that makes the child SIGKILLed when the campaign process dies (a killed
  campaign kills its job), or None where prctl is not there (not Linux). prctl is looked up
  here, in the parent: a child forked from a process with threads must not load libraries or
  import before its exec, so it only calls the function."""
  try:
    import ctypes
    prctl = ctypes.CDLL(None, use_errno=True).prctl
  except (OSError, AttributeError):
    return None
  return functools.partial(prctl, 1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _start(argv: list[str], log_paths: list[str], **popen) -> subprocess.Popen:
  """The job's process, its output piped to `_tee`."""
  for path in log_paths:
    os.makedirs(os.path.dirname(path), exist_ok=True)
  return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **popen)


def _tee(process: subprocess.Popen, log_paths: list[str]) -> int:
  """Appends the process's output to every log (each run directory of a packed job has the
  job's whole log); its exit status once it ends."""
  logs = [open(path, "ab") for path in log_paths]
  try:
    for line in process.stdout:
      for log in logs:
        log.write(line)
        log.flush()
  finally:
    for log in logs:
      log.close()
  return process.wait()


def _log(path: str, **entry) -> None:
  with open(path, "a") as f:
    f.write(json.dumps({"at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **entry}) + "\n")


def machine_flags(env_workers: int) -> list[str]:
  """experiments.run flags of the machine a job runs on, not of its runs' identity."""
  return [f"--env_workers={env_workers}"] if env_workers else []


def execute(campaign: Campaign, root: str, jobs: list[Job], model: TimeModel,
            minutes: float, env_workers: int = 0) -> int:
  """Runs `jobs` in order as subprocesses, each with --max_minutes of the time left (and
  `env_workers`: machine_flags), passing over one that would not fit the time left (a later,
  shorter one may: first fit) and over a too_long job (longer than a budget, its checkpoint too
  big to continue on another lease) that does not fit; the ones passed over wait for the next
  run. A job whose datasets this machine has goes before the ones still waiting for theirs (a
  lease's chain builds them all at once: the GPU trains meanwhile instead of waiting). Exit
  status: 0 all done, 75 jobs left, 1 a job failed (the others still ran), 128 + signal when
  stopped by SIGTERM / SIGINT (forwarded to the job, which checkpoints). A job whose runs all
  wrote summary.json is done whatever its exit status (the log says it exited badly). A systematic failure stops the campaign at once, exit
  1: a job that failed within QUICK_FAILURE_S and the next one failing with the same last line
  (a missing module or dataset fails every job alike)."""
  os.makedirs(campaign_dir(campaign, root), exist_ok=True)
  log = os.path.join(campaign_dir(campaign, root), "campaign_log.jsonl")
  _log(log, event="start", cwd=os.getcwd(), host=os.uname().nodename,
       command=shlex.join(["python", "-m", "experiments.campaign"] + sys.argv[1:]))
  start, failed, skipped, child, received = time.time(), [], [], [None], []
  quick_failure = None  # the last line of the previous job when it failed within QUICK_FAILURE_S

  def forward(signum, frame):
    received.append(signum)
    if child[0] is not None and child[0].poll() is None:
      child[0].send_signal(signum)

  previous = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGINT)}
  try:
    queue = list(enumerate(jobs, 1))
    while queue:
      missing = [_missing_datasets(campaign, job) for _, job in queue]
      k = missing.index(0) if 0 in missing else 0
      i, job = queue.pop(k)
      left = minutes * 60 - (time.time() - start)
      need = (job.segment_s if job.split else job.estimate_s) + model.dataset_s * missing[k]
      if received:
        print(f"stopping before {', '.join(job.workdirs)}: stopped by a signal; rerun to "
              "continue", flush=True)
        _log(log, event="stop", before=job.workdirs, need_s=round(need), left_s=round(left))
        return 128 + received[0]
      if need > left:  # first fit: a later, shorter job may fit the time left
        times = f"it needs ~{need / 60:.1f} min and {max(left, 0) / 60:.1f} are left"
        if job.too_long:  # rerunning with as little time would not help it
          print(f"skipping {', '.join(job.workdirs)}: {times}, and its checkpoint (~"
                f"{job.checkpoint_bytes / 2 ** 20:.1f} MiB) is too big to continue on another "
                f"lease: it runs when {math.ceil(need / 60)} min are left for it (--minutes)",
                flush=True)
          _log(log, event="skip", workdirs=job.workdirs, need_s=round(need), left_s=round(left))
        else:
          print(f"not starting {', '.join(job.workdirs)}: {times}; a later job that fits runs "
                "instead, a rerun continues with it", flush=True)
          _log(log, event="stop", before=job.workdirs, need_s=round(need), left_s=round(left))
        skipped += job.workdirs
        continue
      argv = (job.argv(campaign, sys.executable) + machine_flags(env_workers)
              + [f"--max_minutes={left / 60:.3f}"])
      print(f"[{i}/{len(jobs)}] python {' '.join(argv[1:])}", flush=True)
      t0 = time.time()
      logs = [os.path.join(w, "log.txt") for w in job.workdirs]
      child[0] = _start(argv, logs, start_new_session=True, preexec_fn=_death_signal())
      rc = _tee(child[0], logs)
      child[0] = None
      rc, seconds, last = 128 - rc if rc < 0 else rc, time.time() - t0, _last_line(job.workdirs[-1])
      finished = _finished(job)
      _log(log, event="job", workdirs=job.workdirs, command=shlex.join(["python"] + argv[1:]),
           rc=rc, seconds=round(seconds, 1), **({"finished": True} if rc and finished else {}))
      print(f"  rc={rc} after {seconds:.0f} s: {last}", flush=True)
      if rc != 0 and finished:  # its results are whole: done, whatever ended the process
        print(f"  its runs finished (summary.json written) but the process exited badly "
              f"(rc={rc}): counted as done", flush=True)
        rc = 0
      if rc == PAUSED or rc >= 128:
        return rc
      if rc != 0:
        failed += job.workdirs
        if quick_failure is not None and last == quick_failure:
          cause = (f"two jobs in a row failed the same way, the first within "
                   f"{QUICK_FAILURE_S:.0f} s: {last}")
          print(f"stopping: {cause}; the other {len(queue)} jobs would too. Fix that and "
                f"rerun (log.txt in {', '.join(failed)})", file=sys.stderr, flush=True)
          _log(log, event="systematic_failure", cause=last, left=len(queue))
          return 1
      quick_failure = last if rc not in (0, PAUSED) and seconds < QUICK_FAILURE_S else None
  finally:
    for s, h in previous.items():
      signal.signal(s, h)
  if failed:
    print(f"failed: {', '.join(failed)} (see log.txt there)", file=sys.stderr)
  return 1 if failed else PAUSED if skipped else 0


def _finished(job: Job) -> bool:
  """Whether every run of the job wrote its finished summary (summary.json)."""
  return all(os.path.isfile(os.path.join(w, "summary.json")) for w in job.workdirs)


def _last_line(workdir: str) -> str:
  with open(os.path.join(workdir, "log.txt"), errors="replace") as f:
    lines = [line.strip() for line in f if line.strip()]
  return lines[-1][:300] if lines else ""


def run_command(argv: list[str], cwd: str, log_paths: list[str]) -> int:
  """One job as a submitit task: the command, its output appended to each of `log_paths` (one
  per run directory); its exit status."""
  return _tee(_start(argv, log_paths, cwd=cwd), log_paths)


def submit(campaign: Campaign, root: str, jobs: list[Job], executor: str, budget_min: float,
           partition: Optional[str] = None, env_workers: int = 0) -> int:
  """The jobs as one submitit job array (SLURM), or local processes; each with --max_minutes
  of the budget. Waits for local jobs; rerun after a SLURM array ended to continue."""
  try:
    import submitit
  except ImportError:
    raise CampaignError("submit needs submitit: pip install -e '.[campaign]'") from None
  folder = os.path.join(campaign_dir(campaign, root), "submitit")
  if executor == "local":
    ex = submitit.LocalExecutor(folder)
  else:
    ex = submitit.AutoExecutor(folder, cluster="slurm")
    ex.update_parameters(gpus_per_node=1, slurm_partition=partition)
  ex.update_parameters(timeout_min=math.ceil(budget_min) + 5)
  argvs = [j.argv(campaign, sys.executable) + machine_flags(env_workers)
           + [f"--max_minutes={budget_min}"] for j in jobs]
  handles = ex.map_array(run_command, argvs, [os.getcwd()] * len(jobs),
                         [[os.path.join(w, "log.txt") for w in j.workdirs] for j in jobs])
  for job, handle in zip(jobs, handles):
    print(f"submitted {handle.job_id}: {', '.join(job.workdirs)}", flush=True)
  if executor != "local":
    return 0
  rcs = [h.result() for h in handles]
  for job, rc in zip(jobs, rcs):
    print(f"  rc={rc}: {', '.join(job.workdirs)}")
  return 0 if all(rc == 0 for rc in rcs) else PAUSED if all(rc in (0, PAUSED) for rc in rcs) else 1
