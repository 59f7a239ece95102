"""End to end: the quick profile through experiments.run, and the files it writes."""
import contextlib
import io
import json
import os
import re
import struct
import subprocess
import sys

import numpy as np
import pytest

from adaptive_q.config import ALGOS, make_config
from adaptive_q.data import generate_random, normalized_score, write_d4rl
from adaptive_q.records import ResultsExist
from adaptive_q import runner
from tests.test_checkpoint import QUICK

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
  path = tmp_path_factory.mktemp("data") / "hopper_tiny.hdf5"
  write_d4rl(path, generate_random("hopper", 3000, seed=0), {"task": "hopper_random"})
  return str(path)


def quick_config(seed=3):
  """tests/test_checkpoint.py's run (and dataset), so that its compiled programs serve here."""
  return make_config("hopper_random", "gcql", "quick", seed=seed, num_seeds=2, overrides=QUICK)


@pytest.fixture(scope="module")
def quick_run(tiny_dataset, tmp_path_factory):
  """One run of quick_config() with its progress bar -> (workdir, summary, its stderr)."""
  workdir = str(tmp_path_factory.mktemp("quick") / "run")
  err = io.StringIO()
  with contextlib.redirect_stderr(err):
    summary = runner.run(quick_config(), workdir, profile="quick", env_backend="gymnasium",
                         dataset_path=tiny_dataset)
  return workdir, summary, err.getvalue()


def test_quick_profile_writes_consistent_metrics(quick_run, tiny_dataset, capsys):
  workdir, summary, _ = quick_run
  config = quick_config()
  records = [json.loads(line) for line in open(f"{workdir}/metrics.jsonl")]
  assert [r["iteration"] for r in records] == [0, 1, 2, 3, 4, 5]
  assert [r["env_steps"] for r in records] == [0, 100, 200, 300, 400, 500]
  assert [r["updates"] for r in records] == [100, 200, 300, 400, 500, 600]
  for r in records:
    assert len(r["eval_return"]) == 2
    np.testing.assert_allclose(r["normalized_score"],
                               normalized_score("hopper", np.array(r["eval_return"])), rtol=1e-6)
    np.testing.assert_allclose(r["critic_loss"], np.add(r["bellman_loss"], r["cql_penalty"]), rtol=1e-5)
  # T_s = 100: online batches appear only once more than 100 online steps were stored
  assert records[0]["online_fraction"] == [0.0, 0.0] and records[1]["online_fraction"] == [0.0, 0.0]
  assert all(0.0 < f < 1.0 for r in records[2:] for f in r["online_fraction"])
  scores = np.array([r["normalized_score"] for r in records])
  np.testing.assert_allclose(summary["max_normalized_score"]["per_seed"], scores.max(0))
  np.testing.assert_allclose(summary["final_normalized_score"]["per_seed"], scores[-1])
  saved = json.load(open(f"{workdir}/config.json"))
  assert saved["config"]["num_seeds"] == 2 and saved["dataset"]["rows"] > 0
  assert len(saved["dataset"]["sha256"]) == 64
  assert saved["commit"] == runner.git_commit() and len(saved["commit"]) == 40
  assert saved["xla_flags"] == os.environ.get("XLA_FLAGS", "")  # what the step compiled under
  documented = documented_fields()
  fields = set(records[1])
  assert fields <= documented["metrics.jsonl"], fields - documented["metrics.jsonl"]
  assert set(summary) == documented["summary.json"]
  # TensorBoard: each record's per-seed fields, averaged over seeds, at step env_steps
  events = tensorboard_scalars(f"{workdir}/tensorboard")
  assert sorted(events["normalized_score"]) == [0, 100, 200, 300, 400, 500]
  for r in records:
    for name in ("normalized_score", "critic_loss"):
      assert events[name][r["env_steps"]] == pytest.approx(np.mean(r[name])), name
  # a rerun of the finished run (e.g. "retry until exit 0" after a kill) returns its summary
  assert runner.run(config, workdir, profile="quick", env_backend="gymnasium",
                    dataset_path=tiny_dataset, progress=False) == summary
  assert "already holds this finished run" in capsys.readouterr().err
  other = quick_config(seed=4)
  with pytest.raises(ResultsExist, match=r"holds a finished run of another configuration "
                                         r"\(config.seed: 3 in config.json, 4 now\); pass "
                                         "--overwrite"):
    runner.run(other, workdir, profile="quick", env_backend="gymnasium",
               dataset_path=tiny_dataset, progress=False)


def test_timing_says_where_each_boundarys_seconds_went(quick_run):
  """timing.jsonl: a line per record, its fields BUILD.md's table; each boundary's phases add
  up to no more than the wall time between its record and the previous one (they lie inside
  it), and every phase of the iterations that collect is there."""
  workdir, _, _ = quick_run
  records = [json.loads(line) for line in open(f"{workdir}/metrics.jsonl")]
  lines = [json.loads(line) for line in open(f"{workdir}/timing.jsonl")]
  assert [t["iteration"] for t in lines] == [r["iteration"] for r in records]
  phases = {"wait_s", "boundary_s", "collect_s", "dispatch_s", "checkpoint_s", "evaluate_s"}
  assert all(set(t) == {"iteration"} | phases for t in lines[:-1])  # a checkpoint at every one
  assert set(lines[-1]) == {"iteration", "wait_s", "boundary_s", "checkpoint_s",
                            "evaluate_s"}  # nothing to collect
  assert set(lines[0]) <= documented_fields()["timing.jsonl"]
  previous = 0.0
  for t, r in zip(lines, records):
    spent = sum(v for k, v in t.items() if k != "iteration")
    assert all(v >= 0 for k, v in t.items() if k != "iteration")
    assert spent <= r["wall_time"] - previous + 0.01, (t, r["wall_time"], previous)
    previous = r["wall_time"]
  assert all(t["evaluate_s"] > 0 and t["collect_s"] > 0 for t in lines[:-1])


def documented_fields() -> dict[str, set]:
  """Field names of BUILD.md's tables of metrics.jsonl, summary.json and timing.jsonl fields."""
  build = open(os.path.join(REPO, "BUILD.md")).read()
  out = {}
  for name in ("metrics.jsonl", "summary.json", "timing.jsonl"):
    table = build.split(f"| {name} field |")[1].split("\n\n")[0]
    out[name] = set(re.findall(r"^\| `(\w+)`", table, re.M))
  return out


def tensorboard_scalars(folder) -> dict[str, dict[int, float]]:
  """{tag: {step: value}} read back from the TFRecord event files in `folder`."""
  from tensorboardX.proto import event_pb2
  out = {}
  for name in sorted(os.listdir(folder)):
    data = open(os.path.join(folder, name), "rb").read()
    i = 0
    while i < len(data):
      (n,) = struct.unpack("<Q", data[i:i + 8])
      event = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
      i += 12 + n + 4
      for v in event.summary.value:
        out.setdefault(v.tag, {})[event.step] = v.simple_value
  return out


def test_progress_bar_counts_updates_and_env_steps(quick_run):
  frames = quick_run[2].replace("\r", "\n").splitlines()
  # 100 pre-training updates, then 5 iterations of 100, in chunks of 50
  seen = [re.search(r"\| (\d+)/600 .*phase=([\w-]+)", f).groups() for f in frames
          if "phase=" in f]
  assert ("0", "compiling") in seen and ("50", "pre-training") in seen
  assert ("150", "online") in seen and seen[-1] == ("600", "done"), seen
  assert "env_steps=500" in frames[-1] and "score=" in frames[-1]


def help_text(flag):
  out = subprocess.run([sys.executable, "-m", "experiments.run", flag], cwd=REPO,
                       capture_output=True, text=True, timeout=120).stdout
  return out, " ".join(out.split())  # absl wraps long help lines


def test_help_lists_each_knob_with_meaning_and_allowed_values_by_section():
  """--help: one entry per config flag under its section's heading, its meaning, allowed values
  and each profile's preset, from the field's knob (adaptive_q.knobs)."""
  out, text = help_text("--help")
  headings = [line for line in out.splitlines() if line.startswith("config: ")]
  assert headings == ["config: schedule (Algorithm 1):", "config: replay (OORB and batches):",
                      "config: agent (networks, losses, optimisers):",
                      "config: learner awac's own knobs (--algo=awac):",
                      "config: learner cql's own knobs (--algo=cql):",
                      "config: learner off2on's own knobs (--algo=off2on):",
                      "config: learner td3bc's own knobs (--algo=td3bc|td3bc_gc):"]
  assert "--t_online: T_on: env steps per iteration; >= 1 [paper: 1000, quick: 200]" in text
  assert ("--compute_dtype: matmul compute dtype (params and optimiser state stay float32); "
          "float32 or bfloat16 [paper: float32]") in text
  assert "interpreter); xla or pallas [paper: xla]" in text
  assert ("--learner: the update rule: gcql, cql, td3bc, awac or off2on (adaptive_q.agents."
          "LEARNERS; --algo sets it) [paper: gcql; varies by --algo]") in text
  assert "--online_prob: p: probability a batch comes from the online buffer; in [0, 1]" in text
  from adaptive_q.agents import LEARNERS
  from adaptive_q.config import CONFIG_FLAGS
  named = re.findall(r"\w+", CONFIG_FLAGS["learner"].field.metadata["help"].split(" (")[0])
  assert set(LEARNERS) <= set(named)  # the learner's help names every registered rule
  assert all(f"--{name}: " in text for name in CONFIG_FLAGS)
  assert "--t_online: schedule.t_online" not in text  # the per-flag presets are --helpfull's


def test_helpfull_shows_each_profiles_presets():
  _, text = help_text("--helpfull")
  assert ("--hidden_dims: hidden layer widths of the actor and each critic (a list: 256,256); "
          "one or more widths, all >= 1 (e.g. 256,256). "
          "agent.hidden_dims (paper profile: 256,256; quick: 64,64; set by "
          "--algo=cql|awac)") in text
  assert ("--num_critics: N, the critic ensemble size; >= 1. agent.num_critics (paper profile: 5; "
          "set by --algo=cql|gcql_we|td3bc|td3bc_gc|awac|redq_online)") in text
  assert "replay.batch_size (paper profile: 256; quick: 64)" in text
  assert ("--td3bc_alpha: the actor's Q weight lambda = alpha / mean|Q| (TD3+BC paper and code); "
          ">= 0. agent.rule.alpha of learner td3bc (--algo=td3bc|td3bc_gc; paper "
          "profile: 2.5)") in text


def test_git_commit(tmp_path, monkeypatch):
  monkeypatch.delenv("ADAPTIVE_Q_COMMIT", raising=False)
  git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True,
                                  capture_output=True, text=True).stdout.strip()
  git("init", "-q")
  assert runner.git_commit(str(tmp_path)) == "unknown"  # no commit yet (git would say "HEAD")
  git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "x")
  assert runner.git_commit(str(tmp_path)) == git("rev-parse", "HEAD")
  assert runner.git_commit(str(tmp_path / "nowhere")) == "unknown"
  # a lent machine's copy: its .git's HEAD is not the sent files' commit; the lease names it
  monkeypatch.setenv("ADAPTIVE_Q_COMMIT", "b" * 40)
  assert runner.git_commit(str(tmp_path)) == "b" * 40


def test_cli_rejects_unknown_config_and_bad_flags():
  run = lambda *a: subprocess.run([sys.executable, "-m", "experiments.run", *a],
                                  capture_output=True, text=True, timeout=120)
  out = run("--config=hopper_nope")
  assert out.returncode != 0 and "hopper_random" in out.stderr
  out = run("--config=hopper_random", "--online_prob=1.5")
  assert out.returncode != 0 and "online_prob=1.5 must be in [0, 1]" in out.stderr
  out = run("--config=hopper_random", "--awac_lambda=2")
  assert out.returncode == 1 and out.stderr.strip() == (
      "--awac_lambda is a knob of learner awac (--algo=awac), but --algo=gcql runs learner gcql; "
      "drop it or change --algo")


TINY = {"agent": dict(hidden_dims=(32, 32)),
        "schedule": dict(t_initial=50, t_online=100, t_offline=50, online_steps=100,
                         updates_per_call=50, eval_episodes=1),
        "replay": dict(batch_size=32, online_capacity=100, t_start=50)}


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_every_algo_runs_end_to_end(algo, tiny_dataset, tmp_path):
  overrides = {k: dict(v) for k, v in TINY.items()}
  iterations = 1
  if not make_config("hopper_random", algo).replay.use_dataset:
    overrides["schedule"]["t_initial"] = 0
  if make_config("hopper_random", algo).schedule.random_steps:  # one warm-up, one trained iteration
    iterations = 2
    overrides["schedule"].update(random_steps=100, online_steps=200)
  config = make_config("hopper_random", algo, "quick", num_seeds=1, overrides=overrides)
  summary = runner.run(config, str(tmp_path / algo), env_backend="gymnasium",
                       dataset_path=tiny_dataset, progress=False)
  assert summary["evaluations"] == iterations + 1 and summary["env_steps"] == 100 * iterations
  assert summary["updates"] == overrides["schedule"]["t_initial"] + 50  # one iteration trains
  assert np.isfinite(summary["final_normalized_score"]["mean"])


def test_no_tensorboard_events_without_tensorboardx(tmp_path, monkeypatch):
  from adaptive_q.records import TensorBoardEvents
  monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import tensorboardX -> ImportError
  events = TensorBoardEvents(str(tmp_path), next_step=0)
  events.add({"iteration": 0, "env_steps": 0, "normalized_score": [1.0]})
  events.close()
  assert os.listdir(tmp_path) == []
