"""experiments.campaign: a tiny campaign planned within its budget, run, killed mid-job, resumed,
packed on the "device", collected and reported; experiments.run --max_minutes; submitit."""
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import tarfile
import time

import numpy as np
import pytest

from adaptive_q import runner
from adaptive_q.data import generate_random, write_d4rl
from experiments.campaign import archive as campaign_archive
from experiments.campaign import grid
from experiments.campaign import spec as campaign_spec
from experiments.campaign import timing
from experiments.campaign import jobs as campaign_jobs
from experiments.campaign import plan as planner
from tests import in_process

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = dict(hidden_dims=[32, 32], batch_size=32, t_initial=50, t_online=100, t_offline=50,
            online_steps=200, updates_per_call=50, eval_episodes=1, online_capacity=200, t_start=50,
            env_backend="gymnasium")
H200_BENCH = "experiments/results/bench_updates_h200_2026-12-13.json"  # gcql, cql and redq rows
# Two tasks of one env share compiled programs. A learner makes 50 + 2 x 50 = 150 updates; at
# 10 updates/s for one seed, 16 for two (0.1 / 0.125 s a step) and 1 s startup, a job of one
# seed takes 16 s, of two 19.75 s (MODEL, for planning in this process).
MODEL = timing.TimeModel({(a, "float32"): {1: 10.0, 2: 16.0} for a in ("gcql", "redq")}, 1.0, 1.0,
                       0.0)
# The campaign commands that start jobs get the same model with every time 100 x longer, and
# budgets 100 x larger (SCALE): they plan exactly as MODEL does with the budget / 100, while the
# jobs, tiny runs that take well under a minute on any machine, get --max_minutes of half an hour
# and more. So the plans (and so the tests) follow the injected rates, never this machine's speed.
SCALE = 100
RATES = ["--bench=", *(f"--updates_per_s={a}:{s}={r / SCALE:g}" for a in ("gcql", "redq")
                       for s, r in ((1, 10), (2, 16))),
         f"--startup_s={SCALE}", "--efficiency=1", "--dataset_s=0"]
BUDGET = f"--budget_min={0.35 * SCALE:g}"  # MODEL's 21 s


def write_campaign(path, tasks=("hopper_random", "hopper_medium"), algos=("gcql", "redq"), seeds=2,
                   overrides=TINY, datasets=None):
  datasets = {t: str(path.parent / "data" / f"{t}_tiny.hdf5") for t in tasks} if datasets is None else datasets
  path.write_text(f"def get_config():\n  return dict(tasks={list(tasks)!r}, algos={list(algos)!r}, "
                  f"seeds={seeds!r}, profile='quick', overrides={overrides!r}, "
                  f"datasets={datasets!r})\n")
  return str(path)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
  """(campaign file, environment with a data dir holding both tasks' tiny datasets)."""
  root = tmp_path_factory.mktemp("campaign")
  (root / "data").mkdir()
  arrays = generate_random("hopper", 2000, seed=0)
  for task in ("hopper_random", "hopper_medium"):
    write_d4rl(root / "data" / f"{task}_tiny.hdf5", arrays, {"task": task})
  env = dict(os.environ, ADAPTIVE_Q_DATA=str(root / "data"),
             PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"])
  return write_campaign(root / "tiny.py"), env


def cli(env, *args, timeout=300):
  """The command in a process of its own: where the process is what is checked (--help, the
  program's one-line error) and where it starts jobs (forked with a preexec_fn, unsafe in this
  process once JAX runs threads here); in_process.campaign runs the others in this one."""
  return subprocess.run([sys.executable, "-m", "experiments.campaign", *args], cwd=REPO, env=env,
                        capture_output=True, text=True, timeout=timeout)


def test_plan_packs_seeds_within_the_budget(setup, tmp_path):
  campaign = campaign_spec.load_campaign(setup[0])
  every = {(t, a, s) for t in campaign.tasks for a in campaign.algos for s in (0, 1)}
  for budget, seeds, estimate in ((21, 2, 19.75), (18, 1, 16.0)):
    jobs = planner.plan(campaign, str(tmp_path), budget, MODEL)
    assert len(jobs) == 8 // seeds and {j.num_seeds for j in jobs} == {seeds}
    assert all(j.estimate_s == pytest.approx(estimate) and not j.split for j in jobs)
    assert sorted((t, j.column, j.seed + k) for j in jobs for t in j.tasks
                  for k in range(j.num_seeds)) == sorted(every)
  jobs = planner.plan(campaign, str(tmp_path), 12, MODEL)  # one learner (16 s) does not fit: split
  assert [(j.num_seeds, j.split, j.leases) for j in jobs] == [(2, True, 2)] * 4  # 18.75 s / 11 s
  assert "runs across ~2 leases" in planner.describe(campaign, str(tmp_path), jobs, MODEL, 12)
  jobs = planner.plan(campaign, str(tmp_path), 7, MODEL)  # 2 seeds reach no checkpoint (7.25 s): 1
  assert [(j.num_seeds, j.split, j.leases) for j in jobs] == [(1, True, 3)] * 8  # 15 s / 6 s
  with pytest.raises(campaign_spec.CampaignError, match="too small.*first checkpoint"):
    planner.plan(campaign, str(tmp_path), 5, MODEL)  # 1 s + 50 updates x 0.1 s > 5 s

  paper = campaign_spec.load_campaign("table1_random")
  tables = ",".join(os.path.join(REPO, t) for t in timing.DEFAULT_BENCH.split(","))
  default = timing.TimeModel.from_flags(tables, [], 0.75, 90, 150)
  assert timing.DEFAULT_BENCH.split(",") == [  # gcql at 1 and 20 learners, the rest at 5, then
      "experiments/results/lease_h100_2026-12-24_8838dab/bench_updates.json",  # 1-2, then gcql
      "experiments/results/lease_h100_2026-12-24_9a9caee/bench_others.json",  # at 2, 3, 5 and
      "experiments/results/lease_h100_2026-12-25_e180a7e/bench_small_s.json",  # cql at 3
      "experiments/results/lease_h100_2026-12-25_0ffd3be/bench_small_s.json"]
  assert default.measured() == ["awac", "cql", "gcql", "redq", "td3bc"]
  assert default.step_s("cql", "float32", 5) == (pytest.approx(5 / 4029, rel=1e-3), "table")
  assert default.step_s("cql", "float32", 1) == (pytest.approx(1 / 2072, rel=1e-3), "table")
  assert default.step_s("cql", "float32", 3) == (pytest.approx(3 / 3481, rel=1e-3), "table")
  assert default.step_s("redq", "float32", 2) == (pytest.approx(2 / 7064, rel=1e-3), "table")
  # the row of the capacities a run compiles (0, 2, ..., 20): not the coarser (0, 10, 15, 20)'s
  # 5,625 beside it, nor d9295fe's 3,164 (code=base)
  assert default.step_s("gcql", "float32", 20) == (pytest.approx(20 / 6268, rel=1e-3), "table")
  # (0, 1, ..., 5): 4,833, not (0, 5)'s 3,220
  assert default.step_s("gcql", "float32", 5) == (pytest.approx(5 / 4833, rel=1e-3), "table")
  assert default.step_s("gcql", "float32", 2) == (pytest.approx(2 / 3743, rel=1e-3), "table")
  assert default.step_s("gcql", "bfloat16", 1)[0] == pytest.approx(1 / 3698, rel=1e-3)
  # the planning maths below, on the 2026-12-13 H200 table (it measures gcql, cql and redq)
  model = timing.TimeModel.from_flags(os.path.join(REPO, H200_BENCH), [], 0.75, 90, 150)
  # neither of its two S=5 rows has today's capacities (0, 1, ..., 5): the slower of the two
  assert model.step_s("gcql", "float32", 5) == (pytest.approx(5 / 2967, rel=1e-4), "table")
  assert model.step_s("gcql", "bfloat16", 1)[0] == pytest.approx(1 / 3040, rel=1e-3)
  assert model.step_s("td3bc", "float32", 1) == (pytest.approx(2 / 2282, rel=1e-3), "fallback")
  jobs = planner.plan(paper, str(tmp_path), 20 * 60, model)
  assert len({(t, j.column, j.seed + k) for j in jobs for t in j.tasks for k in range(j.num_seeds)}) == 45
  assert sum(j.num_seeds for j in jobs) == 45 and not any(j.split for j in jobs)
  assert all(j.estimate_s + 150 <= 20 * 60 for j in jobs)
  assert [j.num_seeds for j in jobs[:10]] == [1] * 5 + [2, 2, 1] + [3, 2]  # gcql, cql, redq
  # one gcql learner needs 11.2 min; where any checkpoint travels (a disk that stays): pack 5,
  # 1M updates x 5 / 2967 s / 0.75 = 2247 s over leases of 600 - 90 - 150 s: 7
  jobs = planner.plan(paper, str(tmp_path), 10 * 60, model, max_checkpoint_mib=math.inf)
  assert jobs[0].split and jobs[0].num_seeds == 5 and jobs[0].leases == 7
  # a paper checkpoint (~15.4 MiB for one learner) does not travel: one seed per job, too long
  jobs = planner.plan(paper, str(tmp_path), 10 * 60, model)
  assert [(j.num_seeds, j.split, j.too_long) for j in jobs[:5]] == [(1, False, True)] * 5


# A campaign of one paper-protocol task (1M updates: 100K + 90 x 10K; 90K online rows), its
# dataset named (none to build); at 2,000 updates/s for one seed and 3,000 for two and 90 s
# startup, one learner takes 590 s, two 757 s: neither fits a 7-min job, both reach their first
# checkpoint (100K updates) within it. The "tiny" column runs the same schedule with small nets
# and 9K online rows (T_on = 100): its checkpoint is small.
PAPER_LIKE = """def get_config():
  return dict(tasks=["hopper_random"], algos=["gcql"], seeds=2, profile="paper", overrides={},
              variants={"tiny": dict(algo="gcql", overrides=dict(
                  hidden_dims=[32, 32], t_online=100, online_steps=9_000, t_start=500))},
              datasets={"hopper_random": "%s"}, pack_variants=False)
"""
PAPER_MODEL = timing.TimeModel({("gcql", "float32"): {1: 2000.0, 2: 3000.0}}, 1.0, 90.0, 0.0)
PAPER_RATES = ["--bench=", "--updates_per_s=gcql:1=2000", "--updates_per_s=gcql:2=3000",
               "--startup_s=90", "--efficiency=1", "--dataset_s=0", "--budget_min=7"]


def test_the_time_model_reads_the_rows_of_the_capacities_a_run_compiles(tmp_path):
  """Of several bench rows of one S, the model takes the capacities a run compiles
  (gcql.default_capacities: (0, 1, 2, 3, 4) at S=4; NEVER_PENALISED for redq), the slower of two such rows (kernels),
  across tables too; only where no such row exists, the slower of the others."""
  def row(algo, s, rate, caps, kernel="xla"):
    return {"algo": algo, "compute_dtype": "float32", "num_seeds": s, "capacities": caps,
            "cql_kernel": kernel, "updates_per_s_total": rate, "code": "current"}
  first = {"fused": [row("gcql", 4, 1000.0, [0, 4]), row("gcql", 4, 2000.0, [0, 1, 2, 3, 4]),
                     row("gcql", 4, 1800.0, [0, 1, 2, 3, 4], "pallas"),
                     row("gcql", 6, 900.0, [0, 6]), row("gcql", 6, 1100.0, [0, 3, 6]),
                     row("cql", 4, 700.0, []),
                     row("redq", 5, 14000.0, [0]), row("redq", 5, 9000.0, [0, 5])]}
  second = {"runs": [{"fused": [row("gcql", 4, 500.0, [0, 4]), row("gcql", 6, 800.0, [0, 6]),
                                row("cql", 4, 650.0, [])]}]}
  paths = [tmp_path / "first.json", tmp_path / "second.json"]
  for path, table in zip(paths, (first, second)):
    path.write_text(json.dumps(table))
  model = timing.TimeModel.from_flags(",".join(map(str, paths)), [], 1.0, 0, 0)
  # redq's (0,): what make_train_chunk compiles for a method that never pays the penalty
  assert model.points == {("gcql", "float32"): {4: 1800.0, 6: 800.0},
                          ("cql", "float32"): {4: 650.0}, ("redq", "float32"): {5: 14000.0}}


def paper_like(tmp_path) -> str:
  """PAPER_LIKE's campaign file, with a dataset of 100 rows (the campaign checks it reads)."""
  write_d4rl(tmp_path / "data.hdf5", generate_random("hopper", 100, seed=0),
             {"task": "hopper_random"})
  (tmp_path / "paper_like.py").write_text(PAPER_LIKE % (tmp_path / "data.hdf5"))
  return str(tmp_path / "paper_like.py")


def test_a_job_whose_checkpoint_cannot_travel_is_not_split(tmp_path):
  """A paper-size checkpoint (~15.4 MiB for one gcql learner by the run's end) is over
  --max_checkpoint_mib (14): a job too long for one lease cannot continue on the next, so its
  seeds are one-seed jobs, each too long, with a note, not one job split across leases. The same
  schedule with a small checkpoint still splits (s0-1: 667 s over 420 - 90 s a lease: 3); and
  --max_checkpoint_mib decides: at 20 one learner's travels, two learners' do not."""
  spec = paper_like(tmp_path)
  common = [f"--campaign={spec}", f"--results_root={tmp_path / 'results'}", *PAPER_RATES]
  out = in_process.campaign("plan", *common)
  assert out.returncode == 0, out.stdout + out.stderr
  rows = [line.split() for line in out.stdout.splitlines() if line[:3].strip().isdigit()]
  assert [r[1] for r in rows] == ["hopper_random/gcql/s0", "hopper_random/gcql/s1",
                                  "hopper_random/tiny/s0-1"]
  assert [" ".join(r[5:]) for r in rows] == ["table; one longer lease"] * 2 + ["table; ~3 leases"]
  notes = [line for line in out.stdout.splitlines() if line.startswith("note:")]
  assert notes[:2] == [
      f"note: job {i} (hopper_random gcql x1) needs 9.8 min, more than one 7-min job, and its "
      "checkpoint (~15.4 MiB by the run's end) is over --max_checkpoint_mib=14, so it cannot "
      "continue on another lease: it needs a lease that long (`campaign run --minutes`, which "
      "skips it while fewer minutes are left) or a smaller protocol" for i in (1, 2)]
  assert len(notes) == 3 and "runs across ~3 leases" in notes[2]
  assert "that checkpoint (~2.1 MiB by the run's end) must come back" in notes[2]
  assert "(2 of them longer: one per too long job)" in out.stdout

  campaign, model = campaign_spec.load_campaign(spec), PAPER_MODEL
  root = str(tmp_path / "results")
  jobs = planner.plan(campaign, root, 420, model, max_checkpoint_mib=20)
  assert [(j.column, j.num_seeds, j.split, j.too_long, j.leases) for j in jobs] == [
      ("gcql", 1, True, False, 2), ("gcql", 1, True, False, 2), ("tiny", 2, True, False, 3)]
  jobs = planner.plan(campaign, root, 420, model, max_checkpoint_mib=40)
  assert [(j.column, j.num_seeds, j.split) for j in jobs] == [("gcql", 2, True), ("tiny", 2, True)]
  assert planner.plan(campaign, root, 420, model)[0].checkpoint_bytes == pytest.approx(
      15.43 * 2 ** 20, rel=1e-3)


def test_campaign_run_skips_a_too_long_job_it_cannot_finish(tmp_path, monkeypatch, capsys):
  """`campaign run` starts no job it cannot finish in the minutes left: a too-long job (its
  checkpoint would not come back) is skipped, not stopped before, so the jobs after it still run;
  exit 75, the skips logged. With minutes enough, it runs."""
  campaign, model = campaign_spec.load_campaign(paper_like(tmp_path)), PAPER_MODEL
  root = str(tmp_path / "results")
  jobs = planner.plan(campaign, root, 420, model)
  assert [(j.column, j.too_long) for j in jobs] == [("gcql", True), ("gcql", True), ("tiny", False)]
  started = []
  real_start = campaign_jobs._start

  def start(argv, logs, **popen):  # a stand-in process: what runs is not the point here
    started.append(next(a for a in argv if a.startswith("--workdir=")))
    return real_start([sys.executable, "-c", "print('ran')"], logs)

  monkeypatch.setattr(campaign_jobs, "_start", start)
  tiny = jobs[2].workdir
  assert campaign_jobs.execute(campaign, root, jobs[1:], model, minutes=8) == 75
  assert started == [f"--workdir={tiny}"]
  out = capsys.readouterr().out
  assert (f"skipping {jobs[1].workdir}: it needs ~9.8 min and 8.0 are left, and its checkpoint "
          "(~15.4 MiB) is too big to continue on another lease: it runs when 10 min are left "
          "for it (--minutes)") in out
  log = [json.loads(line) for line in open(f"{root}/paper_like/campaign_log.jsonl")]
  assert [e["event"] for e in log] == ["start", "skip", "job"]
  assert "rc" not in log[1] and log[2]["rc"] == 0
  assert campaign_jobs.execute(campaign, root, jobs[:1], model, minutes=11) == 0
  assert started[1:] == [f"--workdir={jobs[0].workdir}"]


@pytest.mark.parametrize("algo,num_seeds", [("gcql", 2), ("cql", 1), ("td3bc", 1), ("off2on", 1)])
def test_the_checkpoint_estimate_is_the_size_of_a_real_one(tmp_path, algo, num_seeds):
  """checkpoint_bytes against the folder Checkpointer.save writes (what pack weighs) at the run's
  end, every online row filled, at small shapes (where the npz headers and the collectors weigh
  the most): within 5% (it leaves out meta.json, which holds the records)."""
  from adaptive_q import config as config_lib, envs
  from adaptive_q.checkpoint import Checkpointer
  from adaptive_q.loop import Trainer
  from experiments.campaign.checkpoint_size import checkpoint_bytes
  flags = {k: v for k, v in TINY.items() if k in config_lib.CONFIG_FLAGS}
  config = config_lib.make_config("hopper_random", algo, "quick", num_seeds=num_seeds,
                                  overrides=config_lib.flag_overrides(flags))
  trainer = Trainer(config, envs.make("hopper", backend="gymnasium"),
                    generate_random("hopper", 300, seed=0), lambda r: r)
  s, n = config.schedule, config.schedule.online_steps
  rows = {k: np.ones((num_seeds, n) + v.shape[2:], v.dtype)
          for k, v in trainer.device_replay.online.items()}
  trainer.add_online_rows(rows)
  trainer.iteration = trainer.num_iterations
  trainer.pending = {"iteration": trainer.iteration, "env_steps": n,
                     "updates": s.t_initial + trainer.num_iterations * s.t_offline}
  arrays, meta = trainer.snapshot(trainer._settle())
  assert arrays["online/rewards"].shape == (num_seeds, n)
  Checkpointer(str(tmp_path / "run" / "checkpoints")).save(
      trainer.iteration, arrays, {**meta, "records": [], "wall_time": 1.0})
  path, real = campaign_archive.newest_checkpoint(str(tmp_path / "run"))
  assert checkpoint_bytes(config) == pytest.approx(real, rel=0.05)
  assert checkpoint_bytes(config) >= os.path.getsize(os.path.join(path, "arrays.npz"))


def test_cli_rejects_bad_campaigns_in_one_line(setup, tmp_path):
  """Each mistake is a CampaignError naming it (checked in this process: load and plan are what
  `campaign plan` runs); the command line prints it as one line, exit status 1 (checked once)."""
  env = setup[1]
  bad = write_campaign(tmp_path / "bad.py", algos=("gcql", "nope"), datasets={})
  badflag = write_campaign(tmp_path / "badflag.py", overrides=dict(TINY, env_backend="cuda"),
                           datasets={})
  nofile = write_campaign(tmp_path / "nofile.py")  # tmp_path/data holds no datasets
  for spec, message in ((bad, "unknown algo 'nope'"),
                        (badflag, "env_backend='cuda' must be one of auto"),
                        (nofile, "datasets: hopper_random: "), ("nope", "no campaign 'nope'")):
    with pytest.raises(campaign_spec.CampaignError, match=message):
      campaign_spec.load_campaign(spec)
  with pytest.raises(campaign_spec.CampaignError, match="too small"):
    planner.plan(campaign_spec.load_campaign(setup[0]), str(tmp_path), 0.05 * 60, MODEL)
  out = cli(env, "plan", f"--campaign={bad}", *RATES)
  assert out.returncode == 1 and out.stderr.strip().startswith("CampaignError:"), out.stderr
  assert "unknown algo 'nope'" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_help_lists_the_flags(setup):
  """--help (not only --helpfull) names the tool's flags with their defaults (absl's --help
  exits with status 1)."""
  out = cli(setup[1], "--help")
  for line in ("--campaign: A name in experiments/campaigns/", "--budget_min: GPU-minutes",
               "(default: '20.0')", "--max_checkpoint_mib", "--archive: collect"):
    assert line in out.stdout, out.stdout
  assert "python -m experiments.campaign plan" in out.stdout  # the usage


def test_max_minutes_stops_at_a_boundary_with_exit_75(setup, tmp_path, monkeypatch):
  env, workdir = setup[1], str(tmp_path / "run")
  dataset = os.path.join(env["ADAPTIVE_Q_DATA"], "hopper_random_tiny.hdf5")
  args = ["--config=hopper_random", "--profile=quick", "--num_seeds=2", f"--workdir={workdir}",
          "--noprogress", f"--dataset_path={dataset}"] + [f"--{k}={','.join(map(str, v)) if isinstance(v, list) else v}"
                             for k, v in TINY.items()]
  out = subprocess.run([sys.executable, "-m", "experiments.run", *args, "--max_minutes=0"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
  assert out.returncode == 75 and "RunPaused:" in out.stderr, out.stderr
  assert os.listdir(f"{workdir}/checkpoints") == ["iter_000000"]
  assert not os.path.exists(f"{workdir}/summary.json")
  config = campaign_spec.Campaign("t", (), (), (0,), "quick", TINY).config("hopper_random", "gcql", 0, 2)
  monkeypatch.setenv("ADAPTIVE_Q_DATA", env["ADAPTIVE_Q_DATA"])
  summary = runner.run(config, workdir, profile="quick", env_backend="gymnasium", progress=False,
                       dataset_path=dataset)
  assert summary["evaluations"] == 3
  assert [r["iteration"] for r in map(json.loads, open(f"{workdir}/metrics.jsonl"))] == [0, 1, 2]
  assert [r["iteration"] for r in json.load(open(f"{workdir}/config.json"))["resumes"]] == [0]


def _running(pid: int) -> bool:
  """Whether a process runs (a zombie, left unreaped by some init processes, does not)."""
  try:
    with open(f"/proc/{pid}/status") as f:
      return "\nState:\tZ" not in f.read()
  except FileNotFoundError:
    return False


def _wait_for(ready, what, safety_net_s=1800):
  """Waits until `ready()`, however long this machine takes (the safety net only ends a hang)."""
  end = time.time() + safety_net_s
  while not ready():
    assert time.time() < end, f"{what} after {safety_net_s} s"
    time.sleep(0.05)


def test_campaign_run_kill_resume_pack_collect_report(setup, tmp_path, monkeypatch, capsys):
  """A campaign of one task x gcql, redq (2 seeds: a job each) run and killed during the second
  job, packed on the "device", collected, resumed, collected again and reported."""
  env = setup[1]
  spec = write_campaign(tmp_path / "tiny.py", tasks=("hopper_random",), datasets={
      "hopper_random": os.path.join(env["ADAPTIVE_Q_DATA"], "hopper_random_tiny.hdf5")})
  root, here = str(tmp_path / "device"), str(tmp_path / "repo")
  common = [f"--campaign={spec}", f"--results_root={root}", BUDGET, *RATES]
  out = in_process.campaign("plan", *common, env=env)
  assert out.returncode == 0 and out.stdout.count("python -m experiments.run") == 2, out.stderr
  first, second = (f"{root}/tiny/hopper_random/{a}/s0-1" for a in ("gcql", "redq"))

  # Kill the campaign (and with it its job) once the second job has its first checkpoint.
  proc = subprocess.Popen([sys.executable, "-m", "experiments.campaign", "run", *common,
                           f"--minutes={10 * SCALE}"], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL, start_new_session=True)
  path = f"{second}/checkpoints/iter_000000/meta.json"
  _wait_for(lambda: os.path.exists(path), f"no {path}")
  os.killpg(proc.pid, signal.SIGKILL)
  proc.wait()
  job_pid = int(open(f"{second}/.lock").read())
  _wait_for(lambda: not _running(job_pid), "the job outlived the campaign")  # PDEATHSIG
  campaign = campaign_spec.load_campaign(spec)
  states = grid.cell_states(campaign, root)
  assert [list(states.values()).count(k) for k in ("done", "partial", "pending")] == [2, 2, 0]
  assert not os.path.exists(f"{second}/summary.json")
  done_bytes = open(f"{first}/summary.json", "rb").read()
  done_mtime = os.stat(f"{first}/summary.json").st_mtime_ns

  # The device's poll: one archive with the finished run and the unfinished one's checkpoint.
  jobs, device_out = tmp_path / "jobs", tmp_path / "out"
  (jobs / "c1").mkdir(parents=True)
  (jobs / "c1" / "log").write_text("campaign output\n")
  (jobs / "c1" / "rc").write_text("0\n")
  device_out.mkdir()
  out = subprocess.run(["bash", "experiments/device.sh", "poll", "0", spec, root], cwd=REPO,
                       env=dict(env, AQ_JOBS=str(jobs), OUT=str(device_out)),
                       capture_output=True, text=True, timeout=120)
  assert out.returncode == 0 and os.listdir(device_out) == ["tiny.tgz"], out.stdout + out.stderr
  with tarfile.open(device_out / "tiny.tgz") as tar:
    names = tar.getnames()
  assert "tiny/hopper_random/gcql/s0-1/summary.json" in names and "logs/c1.log" in names
  assert not any(n.startswith("tiny/hopper_random/gcql/s0-1/checkpoints") for n in names)
  assert [n for n in names if n.endswith(".npz")] == [
      "tiny/hopper_random/redq/s0-1/checkpoints/iter_000000/arrays.npz"]
  out = campaign_archive.collect(str(device_out / "tiny.tgz"), here)
  assert out["added"] == ["hopper_random/gcql/s0-1", "hopper_random/redq/s0-1"]
  assert os.path.isfile(f"{here}/tiny/hopper_random/redq/s0-1/checkpoints/iter_000000/arrays.npz")
  provenance = json.load(open(f"{here}/tiny/provenance.json"))
  assert len(provenance) == 1 and provenance[0]["device"]["card"]
  assert any("experiments.campaign run" in c for c in provenance[0]["commands"])

  # Too little time for the next job (the resumed one, 1 s + 100 updates x 0.125 s): it is not
  # started, exit 75 (the log's last entry is the stop before it).
  jobs = planner.plan(campaign, root, 21, MODEL)
  assert [(j.workdir, j.resume, j.updates_left) for j in jobs] == [(second, True, 100)]
  monkeypatch.setenv("ADAPTIVE_Q_DATA", env["ADAPTIVE_Q_DATA"])
  assert campaign_jobs.execute(campaign, root, jobs, MODEL, minutes=13.4 / 60) == 75
  assert "not starting " + second in capsys.readouterr().out
  last = json.loads(open(f"{root}/tiny/campaign_log.jsonl").readlines()[-1])
  assert (last["event"], last["before"]) == ("stop", [second])

  # Resume: the unfinished job continues from its checkpoint, the finished one is not rerun.
  out = cli(env, "run", *common, f"--minutes={10 * SCALE}")
  assert out.returncode == 0, out.stdout + out.stderr
  started = [line for line in out.stdout.splitlines() if line.startswith("[")]
  assert len(started) == 1 and out.stdout.count("rc=0") == 1 and f"--workdir={second}" in started[0]
  assert open(f"{first}/summary.json", "rb").read() == done_bytes
  assert os.stat(f"{first}/summary.json").st_mtime_ns == done_mtime
  assert [r["iteration"] for r in json.load(open(f"{second}/config.json"))["resumes"]] == [0]
  assert set(grid.cell_states(campaign, root).values()) == {"done"}
  assert planner.plan(campaign, root, 21, MODEL) == []

  # Collect again: the resumed run replaces its unfinished copy, the finished run is unchanged
  # (collect adding runs new here: the first collect); a finished run that differs here is
  # refused, not overwritten.
  archive = str(tmp_path / "all.tgz")
  campaign_archive.pack(f"{root}/tiny", archive)
  out = campaign_archive.collect(archive, here)
  assert out["updated"] == ["hopper_random/redq/s0-1"]
  assert out["unchanged"] == ["hopper_random/gcql/s0-1"]
  assert not out["added"] and not out["refused"]
  assert not os.path.exists(f"{here}/tiny/hopper_random/redq/s0-1/checkpoints")
  tampered = f"{here}/tiny/hopper_random/gcql/s0-1/summary.json"
  open(tampered, "w").write("{}")
  out = in_process.campaign("collect", f"--archive={archive}", f"--results_root={here}")
  assert out.returncode == 1 and "refused: hopper_random/gcql/s0-1" in out.stdout
  assert open(tampered).read() == "{}"
  os.remove(tampered)
  campaign_archive.collect(archive, here)

  # Report: one row per (task, method) with both seeds, max and final from the records.
  out = subprocess.run([sys.executable, "-m", "experiments.report", f"--campaign={here}/tiny"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
  assert out.returncode == 0, out.stderr
  report = open(f"{here}/tiny/report.md").read()
  rows = [line for line in report.splitlines() if line.startswith("| hopper_")]
  assert len(rows) == 2 and all("| 2 | 3 |" in r for r in rows)
  scores = np.array([json.loads(l)["normalized_score"] for l in open(f"{second}/metrics.jsonl")])
  best, final = scores.max(0), scores[-1]
  row = next(r for r in rows if r.startswith("| hopper_random | redq |"))
  assert (f"{best.mean():.1f} ± {best.std():.1f} | {final.mean():.1f} ± {final.std():.1f} "
          "| 12±17 |") in row
  assert os.path.getsize(f"{here}/tiny/curves.png") > 0


def test_submitit_local_executor_runs_the_plan(setup, tmp_path):
  pytest.importorskip("submitit")
  env = setup[1]
  spec = write_campaign(tmp_path / "one.py", tasks=("hopper_random",), algos=("gcql",),
                        datasets={"hopper_random": os.path.join(env["ADAPTIVE_Q_DATA"],
                                                                "hopper_random_tiny.hdf5")})
  out = cli(env, "submit", f"--campaign={spec}", f"--results_root={tmp_path}", BUDGET,
            "--executor=local", *RATES)
  assert out.returncode == 0, out.stdout + out.stderr
  assert out.stdout.count("submitted") == 1
  summary = json.load(open(f"{tmp_path}/one/hopper_random/gcql/s0-1/summary.json"))
  assert summary["evaluations"] == 3 and len(summary["max_normalized_score"]["per_seed"]) == 2


def fake_unfinished_run(path, seeds, updates_done):
  """A run directory as a killed job leaves it: config.json and a checkpoint's meta.json."""
  os.makedirs(f"{path}/checkpoints/iter_000001")
  s = dict(online_steps=200, t_online=100)
  json.dump({"config": {"seed": seeds[0], "num_seeds": len(seeds), "schedule": s}},
            open(f"{path}/config.json", "w"))
  json.dump({"updates": updates_done}, open(f"{path}/checkpoints/iter_000001/meta.json", "w"))


def test_plan_packs_tasks_of_one_env_within_the_budget(setup, tmp_path):
  """Tasks of one env with the same pending seeds share a job when all their learners fit (4
  learners: 0.175 s a step, 1 s + 150 x 0.175 = 27.25 s; 6: 34.75 s), in near-equal packs;
  unfinished run directories at one checkpoint resume in one job; pack_tasks=False: one task
  per job."""
  data = os.path.dirname(campaign_spec.load_campaign(setup[0]).datasets["hopper_random"])
  tasks = ("hopper_random", "hopper_medium", "hopper_expert")
  spec = write_campaign(tmp_path / "three.py", tasks=tasks, algos=("gcql",),
                        datasets={t: f"{data}/hopper_random_tiny.hdf5" for t in tasks})
  campaign = campaign_spec.load_campaign(spec)
  root = str(tmp_path / "results")
  jobs = planner.plan(campaign, root, 30, MODEL)
  assert [(j.tasks, j.num_seeds, j.learners) for j in jobs] == [(tasks[:2], 2, 4), (tasks[2:], 2, 2)]
  assert jobs[0].estimate_s == pytest.approx(MODEL.seconds("gcql", "float32", 4, 150))
  assert jobs[0].workdir == f"{root}/three/{{task}}/gcql/s0-1"
  assert jobs[0].workdirs == [f"{root}/three/{t}/gcql/s0-1" for t in tasks[:2]]
  argv = jobs[0].argv(campaign)
  assert "--config=hopper_random,hopper_medium" in argv and f"--workdir={jobs[0].workdir}" in argv
  assert [a for a in argv if a.startswith("--dataset_path=")] == [
      f"--dataset_path={campaign.datasets[t]}" for t in tasks[:2]]
  assert [j.tasks for j in planner.plan(campaign, root, 40, MODEL)] == [tasks]
  single = dataclasses.replace(campaign, pack_tasks=False)
  assert [j.tasks for j in planner.plan(single, root, 40, MODEL)] == [(t,) for t in tasks]

  for t in tasks[:2]:
    fake_unfinished_run(f"{root}/three/{t}/gcql/s0-1", (0, 1), 100)
  resume, rest = planner.plan(campaign, root, 30, MODEL)
  assert (resume.tasks, resume.resume, resume.updates_left) == (tasks[:2], True, 50)
  assert resume.workdirs == [f"{root}/three/{t}/gcql/s0-1" for t in tasks[:2]]
  assert rest.tasks == tasks[2:] and not rest.resume
  assert "hopper_random+hopper_medium/gcql/s0-1 (resume)" in planner.describe(campaign, root, [resume],
                                                                          MODEL, 30)


def test_an_unfinished_run_without_a_checkpoint_is_no_resume(setup, tmp_path):
  """A run directory a job left before its first checkpoint (grid's updates_done 0) is planned
  into the same folder, but it starts over: all its updates left, not shown as a resume."""
  campaign, root = campaign_spec.load_campaign(setup[0]), str(tmp_path / "results")
  path = f"{root}/tiny/hopper_random/gcql/s0-1"
  fake_unfinished_run(path, (0, 1), 100)
  os.remove(f"{path}/checkpoints/iter_000001/meta.json")
  job = planner.plan(campaign, root, 21, MODEL)[0]
  assert (job.workdir, job.resume, job.updates_left) == (path, False, 150)
  text = planner.describe(campaign, root, [job], MODEL, 21)
  assert "  hopper_random/gcql/s0-1  " in text and "(resume)" not in text


def test_packed_campaign_job_killed_resumes_per_cell(setup, tmp_path):
  """A job of two tasks x one seed (2 learners: MODEL's 19.75 s of 21 s; see SCALE) killed after
  its first checkpoint: both cells partial, resumed by one packed job, then done and never
  rerun."""
  spec = write_campaign(tmp_path / "packed.py", algos=("gcql",), seeds=1,
                        datasets={t: os.path.join(setup[1]["ADAPTIVE_Q_DATA"], f"{t}_tiny.hdf5")
                                  for t in ("hopper_random", "hopper_medium")})
  env, root = setup[1], str(tmp_path / "results")
  common = [f"--campaign={spec}", f"--results_root={root}", BUDGET, *RATES]
  runs = [f"{root}/packed/{t}/gcql/s0" for t in ("hopper_random", "hopper_medium")]
  proc = subprocess.Popen([sys.executable, "-m", "experiments.campaign", "run", *common],
                          cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                          start_new_session=True)
  path = f"{runs[1]}/checkpoints/iter_000000/meta.json"
  _wait_for(lambda: os.path.exists(path), f"no {path}")
  os.killpg(proc.pid, signal.SIGKILL)
  proc.wait()
  campaign = campaign_spec.load_campaign(spec)
  assert list(grid.cell_states(campaign, root).values()) == ["partial", "partial"]
  job, = planner.plan(campaign, root, 21, MODEL)
  assert job.resume and job.tasks == ("hopper_random", "hopper_medium")
  out = cli(env, "run", *common)
  assert out.returncode == 0 and out.stdout.count("rc=0") == 1, out.stdout + out.stderr
  assert list(grid.cell_states(campaign, root).values()) == ["done", "done"]
  for run in runs:
    assert len(json.load(open(f"{run}/config.json"))["resumes"]) == 1
    assert "hopper_medium gcql x1: max normalized" in open(f"{run}/log.txt").read()
  out = in_process.campaign("status", f"--campaign={spec}", f"--results_root={root}")
  assert "2 done, 0 partial, 0 pending" in out.stdout
  out = in_process.campaign("run", *common, env=env)
  assert out.returncode == 0 and "rc=" not in out.stdout


def test_missing_datasets_are_the_files_the_campaigns_profile_reads(tmp_path, monkeypatch):
  """The plan's dataset-build time counts the file the job's runs read: the quick profile's 100K
  rows file, the paper profile's default one."""
  import types
  monkeypatch.setenv("ADAPTIVE_Q_DATA", str(tmp_path))
  job = types.SimpleNamespace(tasks=("hopper_random",), columns=("gcql",))
  quick, paper = (campaign_spec.Campaign("c", ("hopper_random",), ("gcql",), (0,), p, {})
                  for p in ("quick", "paper"))
  assert [campaign_jobs._missing_datasets(c, job) for c in (quick, paper)] == [1, 1]
  (tmp_path / "hopper_random-n100000-v0aq.hdf5").write_bytes(b"")
  assert [campaign_jobs._missing_datasets(c, job) for c in (quick, paper)] == [0, 1]
  (tmp_path / "hopper_random-v0aq.hdf5").write_bytes(b"")
  assert [campaign_jobs._missing_datasets(c, job) for c in (quick, paper)] == [0, 0]
