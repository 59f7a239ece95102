"""experiments.campaign.jobs.execute on jobs that fail or end oddly (issue 30): a systematic
failure stops the campaign after its second job; a job whose runs wrote summary.json is done
whatever its exit status. The jobs are fake processes (jobs._start replaced): nothing trains."""
import dataclasses
import json
import os
import subprocess
import sys

import pytest

from experiments.campaign import jobs as campaign_jobs
from experiments.campaign import plan as planner
from experiments.campaign import spec as campaign_spec
from experiments.campaign import timing
from tests.test_campaign_inputs import data, write_campaign  # noqa: F401 (the fixture)

MODEL = timing.TimeModel({("gcql", "float32"): {1: 10.0, 2: 16.0}}, 1.0, 1.0, 0.0)


def four_jobs(tmp_path, data):
  """(campaign, results root, 4 jobs of one tiny campaign, each its own run directory)."""
  campaign = campaign_spec.load_campaign(write_campaign(tmp_path / "tiny.py", data,
                                                        tasks=("hopper_random",)))
  root = str(tmp_path / "results")
  job, = planner.plan(campaign, root, 30, MODEL)
  return campaign, root, [dataclasses.replace(job, workdir=f"{job.workdir}_{k}") for k in range(4)]


def fake_jobs(monkeypatch, code_of):
  """Replaces each job's process by `python -c code_of(workdir)`; the workdirs started."""
  started = []

  def start(argv, logs, **popen):
    workdir = os.path.dirname(logs[0])
    os.makedirs(workdir, exist_ok=True)
    started.append(workdir)
    return subprocess.Popen([sys.executable, "-c", code_of(workdir)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)

  monkeypatch.setattr(campaign_jobs, "_start", start)
  return started


def events(root):
  return [json.loads(line) for line in open(f"{root}/tiny/campaign_log.jsonl")]


def test_systematic_failure_stops_after_the_second_job(tmp_path, data, monkeypatch, capsys):
  """The 2026-12-24 lease: every job failed in 3 s with the same ModuleNotFoundError. The first
  two alike stop the campaign: 2 of 4 jobs started, exit 1, the cause printed, logged once."""
  campaign, root, jobs = four_jobs(tmp_path, data)
  error = "ModuleNotFoundError: No module named 'glfw'"
  started = fake_jobs(monkeypatch, lambda w: f"import sys; print('loading'); sys.exit({error!r})")
  assert campaign_jobs.execute(campaign, root, jobs, MODEL, minutes=10) == 1
  assert started == [j.workdir for j in jobs[:2]]
  err = capsys.readouterr().err
  assert err.count(error) == 1 and "two jobs in a row failed the same way" in err
  assert "the other 2 jobs would too" in err
  last = events(root)[-1]
  assert (last["event"], last["cause"], last["left"]) == ("systematic_failure", error, 2)


def test_failures_that_differ_or_come_late_do_not_stop_the_campaign(tmp_path, data, monkeypatch):
  """Jobs failing each with its own last line all run; so do alike failures after the first
  minute (QUICK_FAILURE_S set to 0 here: every failure counts as late)."""
  campaign, root, jobs = four_jobs(tmp_path, data)
  started = fake_jobs(monkeypatch, lambda w: f"import sys; sys.exit('diverged in {w}')")
  assert campaign_jobs.execute(campaign, root, jobs, MODEL, minutes=10) == 1
  assert len(started) == 4
  monkeypatch.setattr(campaign_jobs, "QUICK_FAILURE_S", 0.0)
  started.clear()
  fake_jobs_alike = fake_jobs(monkeypatch, lambda w: "import sys; sys.exit('same error')")
  assert campaign_jobs.execute(campaign, root, jobs, MODEL, minutes=10) == 1
  assert len(fake_jobs_alike) == 4
  assert "systematic_failure" not in [e["event"] for e in events(root)]


def test_a_finished_run_that_aborts_at_exit_counts_as_done(tmp_path, data, monkeypatch, capsys):
  """Issue 30 item 4: a run printed its result, wrote summary.json, then aborted (rc 134). It
  is done: the campaign goes on to the next job (it used to stop, taking rc >= 128 for a
  signal) and exits 0; the log keeps rc 134 and says the runs finished."""
  campaign, root, jobs = four_jobs(tmp_path, data)
  jobs = jobs[:2]
  started = fake_jobs(monkeypatch, lambda w: (
      f"import os; open({os.path.join(w, 'summary.json')!r}, 'w').write('{{}}'); "
      "print('result'); os.abort()"))
  assert campaign_jobs.execute(campaign, root, jobs, MODEL, minutes=10) == 0
  assert started == [j.workdir for j in jobs]
  job_events = [e for e in events(root) if e["event"] == "job"]
  assert [(e["rc"], e.get("finished")) for e in job_events] == [(134, True), (134, True)]
  assert capsys.readouterr().out.count("exited badly (rc=134): counted as done") == 2


def test_a_signalled_job_without_a_summary_still_stops_the_campaign(tmp_path, data, monkeypatch):
  """rc >= 128 and no summary.json: the job was stopped by a signal; the campaign stops too."""
  campaign, root, jobs = four_jobs(tmp_path, data)
  started = fake_jobs(monkeypatch, lambda w: "import os; os.abort()")
  assert campaign_jobs.execute(campaign, root, jobs, MODEL, minutes=10) == 134
  assert len(started) == 1
