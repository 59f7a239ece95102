"""experiments.bench on the CPU at toy size: the reference step timed beside the current one, what
its FLOP counts count, and the planner's reading of its rows."""
import json
import os
import subprocess

import pytest
from absl import app

from adaptive_q.config import make_config
from tests import in_process

REPO = in_process.REPO
TOY = ["--profile=quick", "--updates=2", "--repeats=1", "--dataset_size=500", "--naive_updates=0",
       "--capacity_variants=default"]


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
  """(the bench JSON of gcql with its base rows and redq, S=1, 2 updates a call; HEAD's hash,
  the baseline's folder): baseline.sh writes HEAD's adaptive_q as adaptive_q_base."""
  tmp = tmp_path_factory.mktemp("bench")
  base_dir, path = tmp / "baseline", tmp / "bench.json"
  subprocess.run(["bash", "experiments/baseline.sh", "HEAD", str(base_dir)], cwd=REPO, check=True,
                 capture_output=True)
  head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                        check=True).stdout.strip()
  assert in_process.main("bench", "--algos=gcql,redq", "--base_algos=gcql", "--seeds=1",
                         f"--baseline_dir={base_dir}", f"--out={path}", *TOY) == 0
  return json.load(open(path)), head, base_dir


def test_base_rows_beside_current_rows_and_the_ref_in_the_json(bench):
  """Every gcql case is timed on the base step (code=base) just before the current step
  (code=current), in one process; the JSON names the base's commit."""
  out, head, base_dir = bench
  assert out["base"]["ref"] == head and out["base"]["algos"] == ["gcql"]
  cases = [(r["code"], r["algo"], r["num_seeds"]) for r in out["fused"]]
  assert cases == [("base", "gcql", 1), ("current", "gcql", 1), ("current", "redq", 1)]
  assert all("error" not in r and r["updates_per_s_total"] > 0 for r in out["fused"])
  import adaptive_q_base  # the base rows ran the copy, not this checkout's package
  assert os.path.dirname(adaptive_q_base.__file__) == str(base_dir / "adaptive_q_base")


def test_xla_count_is_one_update_with_every_learner_penalised(bench):
  """XLA counts the chunk's loop body once and the switch's largest branch: the count of one
  update with the CQL block (the model's matmul FLOPs at cql_fraction=1; XLA adds the elementwise
  ops: 6 % here), whatever the call's number of updates; not divided by it."""
  from experiments import bench as bench_module  # its flags: imported in the test (conftest)
  out, _, _ = bench
  row = next(r for r in out["fused"] if (r["code"], r["algo"]) == ("current", "gcql"))
  config = make_config("hopper_random", "gcql", "quick")
  one = bench_module.model_flops(config.agent, config.replay.batch_size, 11, 3, 1.0)
  assert 1.0 < row["xla_flops_one_update"] / one < 1.15
  assert "largest lax.switch branch" in out["fields"]["xla_flops_one_update"]
  assert row["model_flops_per_update"] == pytest.approx(
      bench_module.model_flops(config.agent, config.replay.batch_size, 11, 3, row["cql_fraction"]))


def test_model_flops_at_the_papers_hopper_shapes():
  """The counts from the shapes in ../shared/notes/gpu_profile_2026-12-24.md section 3: 1.09 G
  per update without the CQL block (HLO dots: 1.088 G) and 15.4 G more per penalised learner
  (the actor once per state on s and s', N = 5 critics on 7,680 rows)."""
  from experiments import bench as bench_module
  config = make_config("hopper_random", "gcql", "paper")
  b = config.replay.batch_size
  assert (b, config.agent.num_critics, config.agent.cql_num_actions) == (256, 5, 10)
  plain = bench_module.model_flops(config.agent, b, 11, 3, 0.0)
  penalised = bench_module.model_flops(config.agent, b, 11, 3, 1.0) - plain
  assert plain == pytest.approx(1.09e9, rel=0.02) and penalised == pytest.approx(15.4e9, rel=0.02)


def test_base_algos_without_a_baseline_names_the_fix(tmp_path):
  with pytest.raises(app.UsageError, match="baseline.sh d9295fe"):
    in_process.main("bench", "--algos=gcql", "--base_algos=gcql",
                    f"--baseline_dir={tmp_path}", *TOY)
  with pytest.raises(app.UsageError, match="must be among --algos=gcql"):
    in_process.main("bench", "--algos=gcql", "--base_algos=redq", *TOY)


def test_the_planner_reads_only_the_current_steps_rows(tmp_path):
  """A reference step's row (code=base) and a failed case are no throughput of today's code."""
  from experiments.campaign import timing
  row = lambda rate, **kw: {"algo": "gcql", "compute_dtype": "float32", "num_seeds": 5,
                            "updates_per_s_total": rate, **kw}
  bench = tmp_path / "bench.json"
  bench.write_text(json.dumps({"runs": [{"fused": [
      row(1000.0, code="base"), row(3000.0, code="current"), row(4000.0),  # no code: current
      {"algo": "gcql", "compute_dtype": "float32", "num_seeds": 5, "code": "current",
       "error": "XlaRuntimeError: out of memory"}]}]}))
  model = timing.TimeModel.from_flags(str(bench), [], 1.0, 0.0, 0.0)
  assert model.step_s("gcql", "float32", 5) == (pytest.approx(5 / 3000), "table")


def test_the_planner_reads_a_bench_output_as_written(tmp_path):
  """The lease chain hands the planner its fresh experiments.bench output (one run, no "runs"
  list) beside the committed tables: its rows count, the slower rate of a point wins."""
  from experiments.campaign import timing
  row = lambda algo, s, rate: {"algo": algo, "compute_dtype": "float32", "num_seeds": s,
                               "updates_per_s_total": rate}
  raw, table = tmp_path / "bench_updates.json", tmp_path / "committed.json"
  raw.write_text(json.dumps({"device": "cuda:0", "fused": [row("cql", 1, 900.0),
                                                          row("redq", 5, 9000.0)]}))
  table.write_text(json.dumps({"runs": [{"fused": [row("redq", 5, 12000.0)]}]}))
  model = timing.TimeModel.from_flags(f"{table},{raw}", [], 1.0, 0.0, 0.0)
  assert model.step_s("cql", "float32", 1) == (pytest.approx(1 / 900), "table")
  assert model.step_s("redq", "float32", 5) == (pytest.approx(5 / 9000), "table")


def test_env_bench_writes_each_measurement_as_it_goes(tmp_path, monkeypatch):
  """experiments.bench_envs rewrites its file after each backend and pack size, whole: cut short
  during the second write (an error from json.dump), the file holds the first one's timings,
  read back, those of a 1000-step chunk and a 10-episode evaluation."""
  from experiments import bench_envs
  out = tmp_path / "bench_envs.json"
  writes = []
  original = json.dump

  def dump(obj, f, **kwargs):
    writes.append(1)
    if len(writes) == 2:
      raise KeyboardInterrupt  # as a lease taken back would stop it
    original(obj, f, **kwargs)

  monkeypatch.setattr(bench_envs.json, "dump", dump)
  with pytest.raises(KeyboardInterrupt):
    bench_envs.main(["--parts=backends", "--envs=hopper", "--backends=gymnasium",
                     "--backend_seeds=1,2", f"--out={out}"])
  monkeypatch.undo()
  backends = json.loads(out.read_text())["envs"]["hopper"]["backends"]
  assert sorted(backends) == ["gymnasium_collect_S1_s", "gymnasium_collect_S1_steps_per_s",
                              "gymnasium_eval_S1x10_s", "gymnasium_eval_S1x10_steps_per_s"]
  assert backends["gymnasium_collect_S1_steps_per_s"] == pytest.approx(
      1000 / backends["gymnasium_collect_S1_s"])


# ---- experiments.bench_loop -----------------------------------------------------------------
def test_loop_bench_defaults_are_a_valid_paper_config():
  """A lease runs bench_loop at its defaults on the paper preset: the config validates (one
  pre-training call, 6 iterations of T_on) and the online buffer is sampled from iteration 2."""
  from experiments import bench_loop
  config = bench_loop.bench_config(bench_loop.parse_args(["--out=x"]))
  s, paper = config.schedule, make_config("halfcheetah_random", "gcql").schedule
  assert (s.t_initial, s.t_offline, s.online_steps) == (10_000, paper.t_offline, 6 * paper.t_online)
  assert s.t_online <= config.replay.t_start < 2 * s.t_online


def test_loop_bench_refuses_a_t_start_never_passed_in_one_line():
  from experiments import bench_loop
  with pytest.raises(SystemExit) as e:
    bench_loop.main(["--out=x", "--iterations=3", "--t_start=3000"])
  assert str(e.value.code).startswith("bench_loop: invalid config: t_start=3000 is not below "
                                      "online_steps=3000")


def test_loop_bench_times_both_modes_of_the_same_run(tmp_path):
  """Toy size: the JSON holds each mode's iterations (boundary to boundary), and the two modes
  evaluated the same returns (the same updates, serial or overlapped)."""
  from experiments import bench_loop
  out = tmp_path / "loop.json"
  bench_loop.main(["--profile=quick", "--env=hopper", "--iterations=3", "--t_start=100",
                   "--modes=serial,overlap", "--dataset_size=500", f"--out={out}"])
  result = json.loads(out.read_text())
  serial, overlap = result["modes"]
  assert (serial["overlap"], overlap["overlap"]) == (False, True)
  assert [len(m["iteration_s"]) for m in (serial, overlap)] == [3, 3]
  assert len(serial["eval_returns"]) == 4 and serial["eval_returns"] == overlap["eval_returns"]
  assert result["eval_returns_equal"] is True and serial["online_rows"] == 600
  assert overlap["mean_iteration_s"] == pytest.approx(sum(overlap["iteration_s"][1:]) / 2, abs=1e-3)
