"""experiments.campaign on bad or unusual inputs (issue 24): an older archive collected after a
newer one, damaged archives, a torn config.json, campaign-file and flag mistakes, packing a
missing results root, a plan with nothing left, messages naming each run directory, dataset
minutes only for datasets a job builds, a dataset of another env. Run directories are written
by hand (config.json, metrics.jsonl, a checkpoint's meta.json, summary.json): nothing trains."""
import dataclasses
import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile

import pytest

from adaptive_q.data import generate_random, write_d4rl
from experiments.campaign import archive as campaign_archive
from experiments.campaign import spec as campaign_spec
from experiments.campaign import timing
from experiments.campaign import jobs as campaign_jobs
from experiments.campaign import plan as planner
from tests import in_process

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = dict(hidden_dims=[32, 32], batch_size=32, t_initial=50, t_online=100, t_offline=50,
            online_steps=200, updates_per_call=50, eval_episodes=1, online_capacity=200,
            t_start=50, env_backend="gymnasium")
RATES = ["--bench=", "--updates_per_s=gcql:1=10", "--updates_per_s=gcql:2=16", "--startup_s=1",
         "--efficiency=1", "--dataset_s=0"]
TASKS = ("hopper_random", "hopper_medium")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
  """A folder with a tiny hopper dataset per task and a tiny walker2d one."""
  root = tmp_path_factory.mktemp("data")
  for task in TASKS:
    write_d4rl(root / f"{task}.hdf5", generate_random("hopper", 200, seed=0), {"task": task})
  write_d4rl(root / "walker2d.hdf5", generate_random("walker2d", 200, seed=0), {})
  return root


def write_campaign(path, data, tasks=TASKS, seeds=1, datasets=None, text=None):
  """A campaign file `path` (its name is the campaign's): the tasks x gcql, quick profile, TINY
  overrides, each task's tiny dataset (or `datasets`); `text` replaces the whole file."""
  datasets = {t: str(data / f"{t}.hdf5") for t in tasks} if datasets is None else datasets
  path.write_text(text if text is not None else
                  f"def get_config():\n  return dict(tasks={list(tasks)!r}, algos=['gcql'], "
                  f"seeds={seeds!r}, profile='quick', overrides={TINY!r}, "
                  f"datasets={datasets!r})\n")
  return str(path)


def fake_run(path, records=1, done=False, seed=0, num_seeds=1):
  """A run directory as experiments.run leaves it after `records` evaluations of 3: unfinished
  with its newest checkpoint, or finished (summary.json, no checkpoints)."""
  os.makedirs(path, exist_ok=True)
  config = {"config": {"seed": seed, "num_seeds": num_seeds, "task": path.split("/")[-3],
                       "schedule": {"online_steps": 200, "t_online": 100}}}
  with open(f"{path}/config.json", "w") as f:
    json.dump(config, f)
  with open(f"{path}/metrics.jsonl", "w") as f:
    f.writelines(json.dumps({"iteration": i, "eval_return": [float(i)]}) + "\n"
                 for i in range(records))
  if done:
    with open(f"{path}/summary.json", "w") as f:
      json.dump({"evaluations": records}, f)
  else:
    ckpt = f"{path}/checkpoints/iter_{records - 1:06d}"
    os.makedirs(ckpt)
    with open(f"{ckpt}/meta.json", "w") as f:
      json.dump({"updates": 50 * records}, f)
    with open(f"{ckpt}/arrays.npz", "wb") as f:
      f.write(b"weights")


def tree(root) -> dict:
  """{relative path: sha256} of every file under `root`."""
  out = {}
  for folder, _, files in os.walk(root):
    for name in files:
      path = os.path.join(folder, name)
      out[os.path.relpath(path, root)] = hashlib.sha256(open(path, "rb").read()).hexdigest()
  return out


cli = in_process.campaign  # in this process; one refusal below goes through a real process


def real_cli(*args):
  return subprocess.run([sys.executable, "-m", "experiments.campaign", *args], cwd=REPO,
                        capture_output=True, text=True, timeout=300)


def one_line(out) -> str:
  """The single stderr line of a refused command (exit status 1, no traceback)."""
  lines = out.stderr.strip().splitlines()
  assert out.returncode == 1 and len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
  return lines[0]


def test_collect_keeps_a_run_further_along_here(tmp_path):
  """Item 1: the older archive (the run unfinished) collected after the newer (finished): kept,
  exit 0, nothing changed here."""
  device, here = tmp_path / "device" / "tiny", tmp_path / "here"
  run = f"{device}/hopper_random/gcql/s0"
  fake_run(run, records=1)
  campaign_archive.pack(str(device), str(tmp_path / "old.tgz"))
  shutil.rmtree(f"{run}/checkpoints")
  fake_run(run, records=3, done=True)
  campaign_archive.pack(str(device), str(tmp_path / "new.tgz"))
  assert campaign_archive.collect(str(tmp_path / "new.tgz"), str(here))["added"] == [
      "hopper_random/gcql/s0"]
  before = tree(here)
  out = cli("collect", f"--archive={tmp_path / 'old.tgz'}", f"--results_root={here}")
  assert out.returncode == 0, out.stdout + out.stderr
  assert out.stdout.strip() == "kept: hopper_random/gcql/s0"
  assert tree(here) == before
  assert len(open(f"{here}/tiny/hopper_random/gcql/s0/metrics.jsonl").readlines()) == 3


def test_collect_skips_an_unfinished_run_without_a_checkpoint(tmp_path):
  """A run stopped on the device whose checkpoint did not travel (over --max_checkpoint_mib):
  its job starts over, so collect leaves it out (skipped, exit 0), beside a finished run it adds;
  the planner then plans the cell as pending, not as a resume."""
  device, here = tmp_path / "device" / "tiny", tmp_path / "here"
  fake_run(f"{device}/hopper_random/gcql/s0", records=3, done=True)
  fake_run(f"{device}/hopper_medium/gcql/s0", records=2)
  shutil.rmtree(f"{device}/hopper_medium/gcql/s0/checkpoints")
  campaign_archive.pack(str(device), str(tmp_path / "a.tgz"))
  out = cli("collect", f"--archive={tmp_path / 'a.tgz'}", f"--results_root={here}")
  assert out.returncode == 0, out.stdout + out.stderr
  assert out.stdout.splitlines() == [
      "added: hopper_random/gcql/s0",
      "skipped: hopper_medium/gcql/s0 is unfinished and the archive holds no checkpoint of it "
      "(its job starts over; its log is in the campaign's logs/)"]
  assert sorted(os.listdir(f"{here}/tiny")) == ["hopper_random", "provenance.json"]
  entry = json.load(open(f"{here}/tiny/provenance.json"))[-1]
  assert entry["added"] == ["hopper_random/gcql/s0"]
  assert entry["skipped"] == ["hopper_medium/gcql/s0"]


def test_collect_refuses_a_damaged_archive_writing_nothing(tmp_path):
  """Item 3: a missing, truncated, corrupt, non-tar, manifest-less archive, or one without a run
  its manifest lists: one line, exit 1, the results tree byte-identical."""
  device, here = tmp_path / "device" / "tiny", tmp_path / "here"
  fake_run(f"{device}/hopper_random/gcql/s0", records=3, done=True)
  fake_run(f"{device}/hopper_medium/gcql/s0", records=1)
  good = str(tmp_path / "good.tgz")
  campaign_archive.pack(str(device), good)
  campaign_archive.collect(good, str(here))
  fake_run(f"{device}/hopper_medium/gcql/s1", records=2, seed=1)
  campaign_archive.pack(str(device), good)  # one more run than here
  raw = open(good, "rb").read()
  damaged = {"truncated": raw[:len(raw) // 2],
             "corrupt": raw[:len(raw) // 3] + bytes(64) + raw[len(raw) // 3 + 64:],
             "nontar": b"<html>502 Bad Gateway</html>\n"}
  with tarfile.open(good) as tar:
    members = [(m, tar.extractfile(m).read()) for m in tar.getmembers() if m.isfile()]
  for name, keep in (("nomanifest", lambda n: n != "manifest.json"),
                     ("incomplete", lambda n: "s1/" not in n)):
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as tar:
      for member, content in members:
        if keep(member.name):
          tar.addfile(member, io.BytesIO(content))
    damaged[name] = buffer.getvalue()
  for name, content in damaged.items():
    (tmp_path / f"{name}.tgz").write_bytes(content)
  before = tree(here)
  for name in ["missing"] + list(damaged):
    archive = str(tmp_path / f"{name}.tgz")
    line = one_line(cli("collect", f"--archive={archive}", f"--results_root={here}"))
    assert line.startswith(f"CampaignError: {archive} is damaged or incomplete"), (name, line)
    assert "copy it again" in line, (name, line)
    assert tree(here) == before, name


def test_torn_config_json_marks_its_cell_damaged(tmp_path, data):
  """Item 6: plan, status and run name the torn file and call its cell damaged; the rest of the
  campaign plans (hopper_medium's job), run exits 1 once the rest is done."""
  spec = write_campaign(tmp_path / "tiny.py", data)
  root = tmp_path / "results"
  fake_run(f"{root}/tiny/hopper_random/gcql/s0", records=1)
  torn = f"{root}/tiny/hopper_random/gcql/s0/config.json"
  with open(torn, "r+") as f:
    f.truncate(30)
  common = [f"--campaign={spec}", f"--results_root={root}", "--budget_min=1", *RATES]
  out = cli("plan", *common)
  assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
  assert f"damaged: {torn} " in out.stdout
  assert "cells: 0 done, 0 partial, 1 pending, 1 damaged" in out.stdout
  commands = [l for l in out.stdout.splitlines() if l.startswith("python -m experiments.run")]
  assert len(commands) == 1 and "--config=hopper_medium " in commands[0]
  out = cli("status", f"--campaign={spec}", f"--results_root={root}")
  assert out.returncode == 0 and f"damaged: {torn} " in out.stdout, out.stderr
  row = next(l for l in out.stdout.splitlines() if l.startswith("hopper_random"))
  assert row.split() == ["hopper_random", "gcql", "damaged"]
  fake_run(f"{root}/tiny/hopper_medium/gcql/s0", records=3, done=True)
  line = one_line(cli("run", *common))
  assert line.startswith(f"CampaignError: damaged: {torn} ")


def test_campaign_file_and_flag_mistakes_in_one_line(tmp_path, data):
  """Item 8: each mistake in a campaign file, --bench, pack --out: one line naming the file and
  what is wrong."""
  head = "def get_config():\n  return "
  good = "dict(tasks=['hopper_random'], algos=['gcql'], profile='quick'"
  cases = {"syntax": ("def get_config(:\n", "SyntaxError"),
           "noget": ("X = 1\n", "defines no get_config()"),
           "nodict": (f"{head}[1, 2]\n", "get_config() returned list, not a dict"),
           "raises": (f"{head}1 / 0\n", "get_config() raised ZeroDivisionError"),
           "overrides": (f"{head}{good}, overrides=[1])\n", "overrides=[1] must be a dict"),
           "batch": (f"{head}{good}, overrides=dict(batch_size='big'))\n",
                     "overrides: batch_size='big' must be an integer"),
           "dims": (f"{head}{good}, overrides=dict(hidden_dims=5))\n",
                    "overrides: hidden_dims=5 must be a list of integers"),
           "tasks": (f"{head}dict(tasks='hopper_random', algos=['gcql'])\n",
                     "tasks='hopper_random' must be a list"),
           "every": (f"{head}{good}, overrides=dict(checkpoint_every=True))\n",
                     "overrides: checkpoint_every=True must be an integer")}
  for name, (text, message) in cases.items():
    spec = write_campaign(tmp_path / f"{name}.py", data, text=text)
    with pytest.raises(campaign_spec.CampaignError) as e:
      campaign_spec.load_campaign(spec)
    assert str(e.value).startswith(f"{spec}: ") and message in str(e.value), (name, e.value)
    assert "\n" not in str(e.value) and not re.search(r"_campaign_\d", str(e.value))
  line = one_line(real_cli("plan", f"--campaign={tmp_path / 'syntax.py'}"))
  assert line.startswith(f"CampaignError: {tmp_path / 'syntax.py'}: SyntaxError")

  spec = write_campaign(tmp_path / "tiny.py", data)
  for name, content in (("text", b"not json"), ("list", b"[1, 2]"), ("runs", b'{"runs": 5}'),
                        ("binary", bytes(range(128, 256))),
                        ("rate", b'{"runs": [{"fused": [{"algo": "gcql", "compute_dtype": '
                                 b'"float32", "num_seeds": 1, "updates_per_s_total": "x"}]}]}')):
    bench = tmp_path / f"{name}.json"
    bench.write_bytes(content)
    line = one_line(cli("plan", f"--campaign={spec}", f"--results_root={tmp_path}",
                        f"--bench={bench}"))
    assert line.startswith(f"CampaignError: cannot read the throughput table --bench={bench}")
  fake_run(f"{tmp_path}/tiny/hopper_random/gcql/s0")
  out = tmp_path / "no_folder" / "x.tgz"
  line = one_line(cli("pack", f"--campaign={spec}", f"--results_root={tmp_path}", f"--out={out}"))
  assert line == (f"CampaignError: pack --out={out}: the folder {out.parent} does not exist; "
                  "create it or pass another --out")


def test_pack_refuses_a_results_root_that_does_not_exist(tmp_path, data):
  """Item 10: one line, exit 1, no archive."""
  spec = write_campaign(tmp_path / "tiny.py", data)
  root, out = tmp_path / "typo", tmp_path / "tiny.tgz"
  line = one_line(cli("pack", f"--campaign={spec}", f"--results_root={root}", f"--out={out}"))
  assert line == (f"CampaignError: pack: {root}/tiny does not exist (no run of campaign tiny "
                  f"under --results_root={root}); check --results_root")
  assert not os.path.exists(out) and not os.path.exists(root)


def test_run_starts_the_first_later_job_that_fits_the_time_left(tmp_path, data, monkeypatch,
                                                                 capsys):
  """First fit: a job longer than the time left is passed over (logged as a stop before it) and
  the next one that fits runs; the exit status says jobs are left (75)."""
  campaign = campaign_spec.load_campaign(write_campaign(tmp_path / "tiny.py", data, seeds=2))
  root = str(tmp_path / "results")
  model = timing.TimeModel({("gcql", "float32"): {1: 10.0, 2: 12.0}}, 1.0, 1.0, 0.0)
  long, short = planner.plan(campaign, root, 30, model)[:2]
  short = dataclasses.replace(short, estimate_s=long.estimate_s / 4)
  started = []
  fake = lambda argv, logs, **popen: (started.append(argv), subprocess.Popen(
      [sys.executable, "-c", "print('finished')"], stdout=subprocess.PIPE))[1]
  monkeypatch.setattr(campaign_jobs, "_start", fake)
  for w in short.workdirs:
    os.makedirs(w)
  minutes = long.estimate_s / 2 / 60
  assert campaign_jobs.execute(campaign, root, [long, short], model, minutes) == 75
  assert [[a for a in argv if a.startswith("--workdir=")] for argv in started] == [
      [f"--workdir={short.workdir}"]]
  assert f"not starting {', '.join(long.workdirs)}" in capsys.readouterr().out
  entries = [json.loads(l) for l in open(f"{root}/tiny/campaign_log.jsonl")]
  assert [e["event"] for e in entries] == ["start", "stop", "job"]
  assert (entries[1]["before"], entries[2]["workdirs"]) == (long.workdirs, short.workdirs)


def test_run_starts_a_job_whose_dataset_exists_before_one_that_waits(tmp_path, data,
                                                                     monkeypatch):
  """A job whose dataset is still being built (the chain builds them all at once) goes after a
  later one whose dataset is there; both run."""
  campaign = campaign_spec.load_campaign(write_campaign(tmp_path / "tiny.py", data))
  root = str(tmp_path / "results")
  model = timing.TimeModel({("gcql", "float32"): {1: 10.0}}, 1.0, 1.0, 0.0)
  waits, ready = planner.plan(campaign, root, 30, model)[:2]
  started = []
  fake = lambda argv, logs, **popen: (started.append(argv), subprocess.Popen(
      [sys.executable, "-c", "print('finished')"], stdout=subprocess.PIPE))[1]
  monkeypatch.setattr(campaign_jobs, "_start", fake)
  monkeypatch.setattr(campaign_jobs, "_missing_datasets", lambda c, job: int(job is waits))
  for w in waits.workdirs + ready.workdirs:
    os.makedirs(w)
  assert campaign_jobs.execute(campaign, root, [waits, ready], model, minutes=60) == 0
  assert [[a for a in argv if a.startswith("--workdir=")] for argv in started] == [
      [f"--workdir={ready.workdir}"], [f"--workdir={waits.workdir}"]]


def test_run_with_nothing_left_says_so(tmp_path, data):
  """`campaign run` of a finished campaign: one line saying so, exit 0, nothing logged."""
  spec = write_campaign(tmp_path / "tiny.py", data)
  for task in TASKS:
    fake_run(f"{tmp_path}/tiny/{task}/gcql/s0", records=3, done=True)
  out = cli("run", f"--campaign={spec}", f"--results_root={tmp_path}", *RATES)
  assert out.returncode == 0, out.stderr
  assert out.stdout.strip() == ("campaign tiny: nothing left to run (2 cells: 2 done, 0 partial, "
                                "0 pending)")
  assert not os.path.exists(f"{tmp_path}/tiny/campaign_log.jsonl")


def test_packed_job_messages_name_each_run_directory(tmp_path, data, monkeypatch, capsys):
  """A packed job's workdir is a {task} template: the printed lines and campaign_log.jsonl name
  each task's run directory instead (the command keeps the template: experiments.run's flag)."""
  campaign = campaign_spec.load_campaign(write_campaign(tmp_path / "tiny.py", data))
  root = str(tmp_path / "results")
  model = timing.TimeModel({("gcql", "float32"): {1: 10.0, 2: 16.0}}, 1.0, 1.0, 0.0)
  job, = planner.plan(campaign, root, 30, model)
  assert "{task}" in job.workdir and len(job.workdirs) == 2
  assert campaign_jobs.execute(campaign, root, [job], model, minutes=0.1) == 75
  fake = lambda argv, logs, **popen: subprocess.Popen(
      [sys.executable, "-c", "print('finished')"], stdout=subprocess.PIPE)
  monkeypatch.setattr(campaign_jobs, "_start", fake)
  for w in job.workdirs:
    os.makedirs(w)
  assert campaign_jobs.execute(campaign, root, [job], model, minutes=1) == 0
  printed = capsys.readouterr().out
  assert f"not starting {', '.join(job.workdirs)}: it needs ~0.3 min" in printed
  entries = [json.loads(l) for l in open(f"{root}/tiny/campaign_log.jsonl")]
  assert [e["event"] for e in entries] == ["start", "stop", "start", "job"]
  assert entries[1]["before"] == entries[3]["workdirs"] == job.workdirs
  assert "{task}" in entries[3]["command"]
  lines = [l for l in printed.splitlines() if "{task}" in l]
  assert len(lines) == 1 and lines[0].startswith("[1/1] python -m experiments.run")


def test_plan_counts_no_build_for_datasets_the_campaign_names(tmp_path, data):
  """Dataset minutes only for tasks whose dataset a job builds: none when the campaign names
  every file (two 16 s jobs fit one 40 s lease, with 150 s per build they would need two)."""
  named = campaign_spec.load_campaign(write_campaign(tmp_path / "named.py", data))
  model = timing.TimeModel({("gcql", "float32"): {1: 10.0, 2: 16.0}}, 1.0, 1.0, 150.0)
  jobs = planner.plan(dataclasses.replace(named, pack_tasks=False), str(tmp_path), 40, model)
  assert [j.estimate_s for j in jobs] == [16.0, 16.0]
  assert planner.leases_needed(named, jobs, 40, model) == 1
  text = planner.describe(named, str(tmp_path), jobs, model, 40)
  assert "2 jobs, ~1 GPU-min, no dataset to build: about 1 leases of 0.666667 min" in text
  built = campaign_spec.load_campaign(write_campaign(tmp_path / "built.py", data, datasets={}))
  jobs = planner.plan(built, str(tmp_path), 400, model)  # 1 s + 150 x 0.125 s, + 2 x 150 s
  assert [j.tasks for j in jobs] == [TASKS]
  assert planner.leases_needed(built, jobs, 400, model) == 1
  assert ("plus 2.5 min for each of 2 datasets a machine lacks (hopper_random, hopper_medium)"
          in planner.describe(built, str(tmp_path), jobs, model, 400))


def test_campaign_refuses_a_dataset_of_another_env(tmp_path, data):
  """A hopper task named a walker2d file: refused when the campaign loads, not at its job."""
  spec = write_campaign(tmp_path / "other.py", data,
                        datasets={"hopper_random": str(data / "walker2d.hdf5")}, tasks=TASKS[:1])
  line = one_line(cli("plan", f"--campaign={spec}", *RATES))
  assert line == (f"CampaignError: {spec}: datasets: hopper_random: {data / 'walker2d.hdf5'} "
                  "holds observations of 17 and actions of 6 numbers, hopper's are 11 and 3 "
                  "(the dataset of another env?)")
