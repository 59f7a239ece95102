"""Variants as data (issue 23): runs of one update rule that differ only in p, the W rule and
cql_alpha (config.LEARNER_VALUES) share one compiled program, each learner with its own values;
the campaign planner packs such columns of one experiment into one job.

What is tested is what packing guarantees (tests/test_pack.py): a packed learner equals its run
alone in every draw, in its counters and in its first update's floats within rounding; the same
pack stopped at a boundary resumes as it would alone. One tiny campaign of two columns (gcql,
and gcql_wg with its four values changed) is planned into one job, run by its command (stopped
at its first boundary and resumed), and compared with each column's run alone.
"""
import dataclasses
import json
import os

import numpy as np
import pytest
from absl import flags

from adaptive_q import runner
from adaptive_q.config import check_packable, learner_values, make_config
from adaptive_q.data import generate_random, write_d4rl
from experiments.campaign import grid
from experiments.campaign import plan as planner
from experiments.campaign import spec as campaign_spec
from experiments.campaign import timing
from tests import in_process
from tests.test_pack import final_arrays, metrics
from tests.test_sharding import assert_one_update_close, assert_same_draws

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# test_pack's tiny run as campaign flags: pre-training is ONE update (checkpoint 0 holds its
# state), then 3 iterations of 100 env steps and 20 updates with online rows (t_start=50).
TINY = dict(hidden_dims=[32, 32], cql_num_actions=4, batch_size=32, t_initial=1, t_online=100,
            t_offline=20, online_steps=300, updates_per_call=1, eval_episodes=1,
            online_capacity=150, t_start=50, env_backend="gymnasium")
# gcql is p 0.5, W 0 online / 1 offline, cql_alpha 10: this column changes all four.
OTHER = dict(algo="gcql_wg", overrides=dict(online_prob=0.3, weight_offline=0.5, cql_alpha=3.0))
# 10 updates/s for one learner, 16 for two, 1 s startup: two columns of 61 updates take 8.6 s
# in one program, 2 x 7.1 s apart.
MODEL = timing.TimeModel({("gcql", "float32"): {1: 10.0, 2: 16.0}}, 1.0, 1.0, 0.0)


def write(path, **config):
  path.write_text(f"def get_config():\n  return {config!r}\n")
  return str(path)


def quick(algo, **values):
  """A quick-profile hopper config of `algo` with agent / replay values by name."""
  sections = {"cql_alpha": "agent", "num_critics": "agent", "t_offline": "schedule"}
  overrides = {}
  for name, value in values.items():
    overrides.setdefault(sections.get(name, "replay"), {})[name] = value
  return make_config("hopper_random", algo, "quick", overrides=overrides)


def test_packable_configs_differ_only_in_learner_values():
  """The GCQL ablations, REDQ and other p / W / cql_alpha pack (those values become [S]
  arrays, only where they differ); another ensemble size, update rule or schedule is refused in
  one line naming the field."""
  same_rule = [quick(a) for a in ("gcql", "gcql_wo", "gcql_wg", "gcql_wc", "gcql_wgo", "redq")]
  check_packable(same_rule + [quick("gcql", cql_alpha=3.0, online_prob=0.7)])
  check_packable([quick("td3bc"), quick("td3bc_gc")])
  values = learner_values([make_config("hopper_random", "gcql", "quick", num_seeds=2),
                           quick("gcql_wo"), quick("redq")])
  assert {k: v.tolist() for k, v in values.items()} == {
      "online_prob": [0.5, 0.5, 0.0, 0.0], "weight_offline": [1.0, 1.0, 1.0, 0.0]}
  assert learner_values([quick("gcql"), quick("gcql")]) == {}  # a run alone: constants
  for other, field in ((quick("gcql_we"), "agent.num_critics: 5 vs 2"),
                       (quick("gcql", t_offline=100), "schedule.t_offline: 200 vs 100"),
                       (quick("cql"), "agent.learner: 'gcql' vs 'cql'")):
    with pytest.raises(ValueError) as e:
      check_packable([quick("gcql"), other])
    message = str(e.value)
    assert f"differ in {field}" in message and "\n" not in message, message
    assert message.startswith(f"hopper_random {other.algo} cannot share a program with "
                              "hopper_random gcql")


@pytest.fixture
def run_flags():
  """experiments.run with its flags parsed from a command line in this process (reset after)."""
  from experiments import run as run_cli

  def parse(*args):
    flags.FLAGS.unparse_flags()
    flags.FLAGS(["run", *args])
    return run_cli
  yield parse
  flags.FLAGS.unparse_flags()


def test_run_cli_builds_a_run_per_task_and_variant(run_flags):
  run = lambda *args: run_flags("--config=hopper_random", "--profile=quick", *args)
  run_cli = run("--variant=gcql:gcql", "--variant=p0.3:gcql_wg:online_prob=0.3:cql_alpha=3",
                      "--t_offline=100", "--workdir=/r/{task}/{variant}")
  runs = run_cli.build_runs()
  assert [(name, c.algo, c.replay.online_prob, c.replay.weight_online, c.agent.cql_alpha,
           c.schedule.t_offline) for name, c in runs] == [
      ("gcql", "gcql", 0.5, 0.0, 10.0, 100), ("p0.3", "gcql_wg", 0.3, 1.0, 3.0, 100)]
  assert run_cli.workdirs(runs) == ["/r/hopper_random/gcql", "/r/hopper_random/p0.3"]
  for args, message in (
      (["--variant=a:gcql", "--variant=b:gcql_we"], "differ in agent.num_critics: 5 vs 2"),
      (["--variant=a:nope"], "--variant=a:nope: unknown algo 'nope'"),
      (["--variant=a:gcql:online_prob=x"], "--variant=a:gcql:online_prob=x: online_prob=x:"),
      (["--variant=a:gcql:nope=1"], "'nope=1' is not FLAG=VALUE of a config flag"),
      (["--variant=a/b:gcql"], "must look like NAME:ALGO[:FLAG=VALUE...]"),
      (["--algo=redq", "--variant=a:gcql"], "--variant names each run's method; drop --algo"),
      (["--variant=a:gcql", "--variant=a:redq"], "--variant names a more than once")):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace(".", r"\.")):
      run(*args).build_runs()
  run_cli = run("--variant=a:gcql", "--variant=b:redq", "--workdir=/r/{task}")
  with pytest.raises(ValueError, match="must contain {variant} when --variant names several"):
    run_cli.workdirs(run_cli.build_runs())


def test_fig3_packs_each_datasets_ablations_where_the_time_model_says_it_pays():
  """fig3 (walker2d x 5 datasets x gcql and its 4 ablations x 3 seeds; gcql's cells are
  table1's): with 2-hour jobs each dataset's gcql_wo, gcql_wg and gcql_wc are one job of 9
  learners (12 with gcql, were its cells fig3's), gcql_we (N = 2: another program) packs
  datasets as before; with 20-minute jobs one learner is what fits and the plan is the plan
  without variant packing."""
  fig3 = campaign_spec.load_campaign("fig3")
  # the planning maths on a fixed table (d9295fe's H100 bench), not the newest default
  model = timing.TimeModel.from_flags(
      os.path.join(REPO, "experiments/results/bench_updates_h100_2026-12-24.json"), [], 0.75, 90, 150)
  assert planner.column_groups(fig3, "walker2d_random") == [
      ("gcql", "gcql_wo", "gcql_wg", "gcql_wc"), ("gcql_we",)]
  unpacked = dataclasses.replace(fig3, pack_variants=False)
  jobs = planner.plan(fig3, "/nonexistent", 120 * 60, model)
  ablations = [j for j in jobs if j.columns != ("gcql_we",)]
  assert [(j.tasks, j.columns, j.seed, j.num_seeds) for j in ablations] == [
      ((t,), ("gcql_wo", "gcql_wg", "gcql_wc"), 0, 3) for t in fig3.tasks]
  assert ablations[0].workdirs == [f"/nonexistent/fig3/walker2d_random/{c}/s0-2"
                                   for c in ("gcql_wo", "gcql_wg", "gcql_wc")]
  assert "--variant=gcql_wc:gcql_wc" in ablations[0].argv(fig3)
  we = [j for j in jobs if j.columns == ("gcql_we",)]
  assert we == [j for j in planner.plan(unpacked, "/nonexistent", 120 * 60, model)
                if j.columns == ("gcql_we",)]
  gpu_s = lambda js: sum(j.estimate_s for j in js)
  assert gpu_s(jobs) < gpu_s(planner.plan(unpacked, "/nonexistent", 120 * 60, model))
  own = planner.plan(dataclasses.replace(fig3, sources=()), "/nonexistent", 120 * 60, model)
  assert [j.learners for j in own if j.columns[0] == "gcql"] == [12] * 5
  text = planner.describe(fig3, "/nonexistent", jobs, model, 120 * 60)
  assert "walker2d_random/gcql_wo+gcql_wg+gcql_wc/s0-2" in text
  short = planner.plan(fig3, "/nonexistent", 20 * 60, model)
  assert short == planner.plan(unpacked, "/nonexistent", 20 * 60, model)
  assert {j.learners for j in short} == {1}


def fake_run(path, seed, num_seeds, updates):
  """An unfinished run directory as a kill leaves it: config.json and a checkpoint's meta."""
  os.makedirs(f"{path}/checkpoints/iter_000001")
  json.dump({"config": {"seed": seed, "num_seeds": num_seeds,
                        "schedule": dict(online_steps=300, t_online=100)}},
            open(f"{path}/config.json", "w"))
  json.dump({"updates": updates}, open(f"{path}/checkpoints/iter_000001/meta.json", "w"))


def test_a_stopped_variant_pack_resumes_as_one_job(tmp_path):
  """The run directories of a variant pack stopped after a checkpoint resume in one job (every
  column's --variant, each cell its own directory); a budget that holds one column but not the
  pack resumes each column alone; pack_variants=False plans a job per column."""
  spec = write(tmp_path / "two.py", tasks=["hopper_random"], algos=["gcql"], seeds=1,
               profile="quick", overrides=TINY, variants={"other": OTHER})
  c = campaign_spec.load_campaign(spec)
  root = str(tmp_path / "results")
  job, = planner.plan(c, root, 200, MODEL)
  assert (job.columns, job.learners, job.resume) == (("gcql", "other"), 2, False)
  assert job.estimate_s == pytest.approx(1 + 61 * 2 / 16)
  for column in c.columns:
    fake_run(f"{root}/two/hopper_random/{column}/s0", 0, 1, 21)
  job, = planner.plan(c, root, 200, MODEL)
  assert (job.columns, job.resume, job.updates_left) == (("gcql", "other"), True, 40)
  assert job.workdir == f"{root}/two/hopper_random/{{variant}}/s0"
  assert job.workdirs == [f"{root}/two/hopper_random/{col}/s0" for col in c.columns]
  assert [a for a in job.argv(c) if a.startswith("--variant")] == [
      "--variant=gcql:gcql", "--variant=other:gcql_wg:cql_alpha=3.0:online_prob=0.3:"
      "weight_offline=0.5"]
  # 1 s + 40 updates x 0.125 s = 6 s in one program; 1 s + 40 x 0.1 s = 5 s alone
  assert [j.columns for j in planner.plan(c, root, 5.5, MODEL)] == [("gcql",), ("other",)]
  alone = planner.plan(dataclasses.replace(c, pack_variants=False), root, 200, MODEL)
  assert [(j.columns, j.workdir) for j in alone] == [
      ((col,), f"{root}/two/hopper_random/{col}/s0") for col in c.columns]
  bad = write(tmp_path / "bad.py", tasks=["hopper_random"], algos=["gcql"], pack_variants="yes")
  with pytest.raises(campaign_spec.CampaignError, match="pack_variants='yes' must be True or"):
    campaign_spec.load_campaign(bad)


def test_a_variant_pack_equals_its_runs_alone(tmp_path, capsys):
  """The tiny campaign's one job of two columns, by its command (experiments.run's main in this
  process): stopped at its first boundary (--max_minutes=0, as a lease's end stops it), then
  resumed by the same command; each column's run alone. Per learner: every draw (batch sources,
  W) and counter exact over the run, the first update within rounding, the last checkpoint's
  layout and key; each cell's config.json is its run's alone."""
  dataset = str(tmp_path / "hopper_random.hdf5")
  write_d4rl(dataset, generate_random("hopper", 1500, seed=0), {"task": "hopper_random"})
  spec = write(tmp_path / "two.py", tasks=["hopper_random"], algos=["gcql"], seeds=1,
               profile="quick", overrides=TINY, variants={"other": OTHER},
               datasets={"hopper_random": dataset})
  c = campaign_spec.load_campaign(spec)
  root = str(tmp_path / "results")
  job, = planner.plan(c, root, 200, MODEL)

  command = lambda *extra: in_process.main("run", *job.argv(c)[3:], *extra)
  assert command("--max_minutes=0") == runner.RunPaused.EXIT_CODE  # checkpoint 0: one update
  alone = [tmp_path / "alone" / column for column in job.columns]
  for column, workdir in zip(job.columns, alone):  # checkpoints 0 and 3 are the ones kept
    runner.run(c.config("hopper_random", column, 0, 1), str(workdir), "quick", "gymnasium",
               dataset, progress=False, checkpoint_every=10)
  for cell, workdir in zip(job.workdirs, alone):
    assert_one_update_close(cell, workdir)
  capsys.readouterr()
  assert command() == 0
  assert [line.split(":")[0] for line in capsys.readouterr().out.splitlines()] == [
      "hopper_random gcql x1", "hopper_random other x1"]
  for cell, workdir in zip(job.workdirs, alone):
    assert_same_draws(metrics(cell), metrics(workdir))
    got, want = final_arrays(cell), final_arrays(workdir)
    assert {k: (v.shape, v.dtype) for k, v in got.items()} == {
        k: (v.shape, v.dtype) for k, v in want.items()}
    np.testing.assert_array_equal(got["key"], want["key"])
    saved, solo = (json.load(open(os.path.join(d, "config.json"))) for d in (cell, workdir))
    assert saved["config"] == solo["config"]
    assert saved["pack"]["runs"] == [{"task": "hopper_random", "variant": name, "algo": algo,
                                      "seed": 0, "num_seeds": 1}
                                     for name, algo in (("gcql", "gcql"), ("other", "gcql_wg"))]
    assert len(saved["resumes"]) == 1
  ours, other = (metrics(cell) for cell in job.workdirs)  # each drew with its own p and W rule
  assert [r["conservative_weight"] for r in ours[:1] + other[:1]] == [[1.0], [0.5]]
  for mine, theirs in zip(ours[1:], other[1:]):  # W = 1 - online; 0.5 + 0.5 online
    assert mine["conservative_weight"] == pytest.approx(1 - np.array(mine["online_fraction"]))
    assert theirs["conservative_weight"] == pytest.approx(
        0.5 + 0.5 * np.array(theirs["online_fraction"]))
  assert not planner.plan(c, root, 200, MODEL)
  assert set(grid.cell_states(c, root).values()) == {"done"}
