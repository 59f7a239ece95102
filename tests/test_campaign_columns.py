"""experiments.campaign's columns: named variants (a preset with overrides of its own), cells
reused from another campaign (read there, planned there), a column without a dataset run once
per env; and issue 24's input checks on columns (the types of variants, their overrides and
reuse; dataset builds by each column's preset; damaged run directories of a variant or of a
reused campaign)."""
import dataclasses
import json
import os
import subprocess
import sys

import pytest

from experiments.campaign import grid
from experiments.campaign import spec as campaign_spec
from experiments.campaign import timing
from experiments.campaign import jobs as campaign_jobs
from experiments.campaign import plan as planner

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TINY = dict(hidden_dims=[32, 32], batch_size=32, t_initial=50, t_online=100, t_offline=50,
            online_steps=200, updates_per_call=50, eval_episodes=1, online_capacity=200,
            t_start=50, env_backend="gymnasium")
# 10 updates/s for one seed, 16 for two (0.1 / 0.125 s a step), 1 s startup, 100 s a dataset.
MODEL = timing.TimeModel({("gcql", "float32"): {1: 10.0, 2: 16.0}}, 1.0, 1.0, 100.0)


def write(path, **config):
  """A campaign file whose get_config() returns `config`."""
  path.write_text(f"def get_config():\n  return {config!r}\n")
  return str(path)


def fake_run(path, seeds, done=True, schedule=None):
  """A run directory as a job leaves it: config.json (TINY's schedule, or `schedule`), and
  summary.json when finished."""
  os.makedirs(path)
  json.dump({"config": {"seed": seeds[0], "num_seeds": len(seeds),
                        "schedule": schedule or dict(online_steps=200, t_online=100)}},
            open(f"{path}/config.json", "w"))
  if done:
    open(f"{path}/summary.json", "w").write("{}")


def test_variants_are_columns_with_their_folders_flags_and_schedules(tmp_path):
  spec = write(tmp_path / "var.py", tasks=["hopper_random"], algos=["gcql"], seeds=2,
               profile="quick", overrides=TINY, pack_variants=False,  # one job per column
               variants={"gcql_p0.3": dict(algo="gcql", overrides={"online_prob": 0.3}),
                         "gcql_o1e2": dict(algo="gcql", overrides={"t_offline": 100})})
  c = campaign_spec.load_campaign(spec)
  assert c.columns == ("gcql", "gcql_p0.3", "gcql_o1e2")
  assert [c.config("hopper_random", col).replay.online_prob for col in c.columns] == [
      0.5, 0.3, 0.5]
  root = str(tmp_path / "results")
  jobs = planner.plan(c, root, 200, MODEL)
  assert [(j.column, j.workdir) for j in jobs] == [
      (col, f"{root}/var/hopper_random/{col}/s0-1") for col in c.columns]
  argvs = [j.argv(c) for j in jobs]
  assert all("--algo=gcql" in a for a in argvs)
  assert ["--online_prob=0.3" in a for a in argvs] == [False, True, False]
  assert ["--t_offline=100" in a for a in argvs] == [False, False, True]
  # 1 s + 150 (or 50 + 2 x 100 = 250) updates x 0.125 s, plus one dataset of 100 s not counted
  assert [j.estimate_s for j in jobs] == pytest.approx([19.75, 19.75, 32.25])
  assert [j.updates for j in jobs] == [150, 150, 250]
  fake_run(f"{root}/var/hopper_random/gcql_p0.3/s0-1", (0, 1))
  assert [j.column for j in planner.plan(c, root, 200, MODEL)] == ["gcql", "gcql_o1e2"]
  status = grid.status_text(c, root)
  assert "gcql_p0.3        done     done" in status and "column" in status.splitlines()[1]


@pytest.mark.parametrize("variants,message", [
    ({"gcql": dict(algo="gcql")}, "variants: 'gcql' is also one of algos"),
    ({"a/b": dict(algo="gcql")}, "variants: 'a/b' is not a folder name"),
    ({"v": dict(algo="sac")}, "variants: 'v' algo 'sac' is not one of gcql"),
    ({"v": dict(algo="gcql", overrides={"nope": 1})},
     "variants: v: overrides: 'nope' is not a config field"),
    ({"v": dict(algo="gcql", overrides={"online_prob": 2.0})}, "hopper_random x v: invalid "
                                                               "config: online_prob=2.0"),
    ({"v": dict(algo="gcql", overrides={"env_backend": "cuda"})},
     "variants: v: overrides: invalid run arguments: env_backend='cuda' must be one of auto"),
    ({"v": dict(algo="gcql", seeds=3)}, "variants: 'v' must be dict(algo=<preset>, overrides="),
])
def test_bad_variants_are_named(tmp_path, variants, message):
  spec = write(tmp_path / "bad.py", tasks=["hopper_random"], algos=["gcql"], profile="quick",
               variants=variants)
  with pytest.raises(campaign_spec.CampaignError, match="bad.py: " + message.replace("(", r"\(")):
    campaign_spec.load_campaign(spec)


def test_reused_cells_are_read_from_their_campaign_and_planned_there(tmp_path):
  """b reuses a: its gcql cells of seeds a plans (0-1) live in a's folder and are not planned in
  b, its seed 2 and its variant are b's; a column of the same name with another config, or a
  circle of reuse, is refused."""
  common = dict(tasks=["hopper_random"], profile="quick", overrides=TINY)
  a = write(tmp_path / "a.py", algos=["gcql", "redq"], seeds=2, **common)
  b = write(tmp_path / "b.py", algos=["gcql"], seeds=3, reuse=[a],
            variants={"gcql_p0.3": dict(algo="gcql", overrides={"online_prob": 0.3})}, **common)
  c = campaign_spec.load_campaign(b)
  homes = grid.homes(c)
  assert [str(homes[("hopper_random", "gcql", s)]) for s in range(3)] == [
      "a/hopper_random/gcql"] * 2 + ["b/hopper_random/gcql"]
  assert grid.own_cells(c) == {("hopper_random", "gcql", 2)} | {
      ("hopper_random", "gcql_p0.3", s) for s in range(3)}
  root = str(tmp_path / "results")
  jobs = planner.plan(c, root, 200, MODEL)
  assert [(j.column, j.seed, j.num_seeds) for j in jobs] == [("gcql", 2, 1), ("gcql_p0.3", 0, 3)]
  fake_run(f"{root}/a/hopper_random/gcql/s0-1", (0, 1))
  states = grid.cell_states(c, root)
  assert [states[("hopper_random", "gcql", s)] for s in range(3)] == ["done", "done", "pending"]
  assert grid.locate(c, root)[("hopper_random", "gcql", 1)].run.path == (
      f"{root}/a/hopper_random/gcql/s0-1")
  assert [(j.column, j.seed) for j in planner.plan(c, root, 200, MODEL)] == [
      ("gcql", 2), ("gcql_p0.3", 0)]
  assert "done^" in grid.status_text(c, root)
  assert grid.status_text(c, root).endswith("\n^ read from a (reuse)")

  other = write(tmp_path / "other.py", algos=["gcql"], seeds=2, reuse=[a],
                **dict(common, overrides=dict(TINY, batch_size=64)))
  with pytest.raises(campaign_spec.CampaignError, match=r"other.py: reuse: a runs hopper_random x gcql "
                     r"with another config \(batch_size differ\)"):
    campaign_spec.load_campaign(other)
  for reuse, message in (("a", r"reuse='a' must be a list of campaign names"),
                         (["nope"], r"reuse: no campaign 'nope' \(")):
    bad = write(tmp_path / "bad.py", algos=["gcql"], reuse=reuse, **common)
    with pytest.raises(campaign_spec.CampaignError, match="bad.py: " + message):
      campaign_spec.load_campaign(bad)
  write(tmp_path / "a.py", algos=["gcql"], seeds=2, reuse=[b], **common)
  with pytest.raises(campaign_spec.CampaignError, match="reuse: .*b.py' must name another campaign, not "
                                               "one that reuses this one"):
    campaign_spec.load_campaign(b)


def test_a_column_without_a_dataset_runs_once_per_env(tmp_path):
  """redq_online reads no dataset: its hopper_medium cells are its hopper_random run's, planned
  once, with no dataset build in the estimate."""
  spec = write(tmp_path / "online.py", tasks=["hopper_random", "hopper_medium", "walker2d_random"],
               algos=["redq_online"], seeds=1, profile="quick")
  c = campaign_spec.load_campaign(spec)
  assert str(grid.homes(c)[("hopper_medium", "redq_online", 0)]) == (
      "online/hopper_random/redq_online")
  root = str(tmp_path / "results")
  model = timing.TimeModel({("redq_online", "float32"): {1: 1000.0}}, 1.0, 1.0, 100.0)
  jobs = planner.plan(c, root, 60, model)
  assert [j.tasks for j in jobs] == [("hopper_random",), ("walker2d_random",)]
  s = c.config("hopper_random", "redq_online").schedule
  updates = s.online_steps // s.t_online * s.t_offline  # t_initial 0: 3 x 4000
  assert jobs[0].estimate_s == pytest.approx(1 + updates / 1000) and updates == 12_000
  fake_run(f"{root}/online/hopper_random/redq_online/s0", (0,),
           schedule=dict(online_steps=s.online_steps, t_online=s.t_online))
  states = grid.cell_states(c, root)
  assert [states[(t, "redq_online", 0)] for t in c.tasks] == ["done", "done", "pending"]
  assert grid.status_text(c, root).splitlines()[-3:] == [
      f"{'hopper_medium':<28}{'redq_online':<12}{'done^':>9}",
      f"{'walker2d_random':<28}{'redq_online':<12}{'pending':>9}",
      "^ the run of its env's first task (a column without a dataset)"]


def test_an_unmeasured_ablation_is_timed_at_its_measured_preset():
  """gcql_wo / gcql_we run GCQL's update (same learner, N <= 5, same layers): gcql's speed;
  redq_online (N = 10) and td3bc (another learner) keep the fallback."""
  c = campaign_spec.Campaign("t", ("hopper_random",), ("gcql_wo", "gcql_we", "redq_online", "td3bc"),
                    (0,), "paper", {})
  model = timing.TimeModel({("gcql", "float32"): {1: 10.0}, ("cql", "float32"): {1: 20.0}},
                         1.0, 0.0, 0.0)
  assert [planner.rate_algo(c, model, "hopper_random", a) for a in c.columns] == [
      "gcql", "gcql", "redq_online", "td3bc"]


@pytest.mark.parametrize("extra,message", [
    (dict(variants=["gcql"]), "variants=['gcql'] must be a dict {name: dict(algo=<preset>, "),
    (dict(variants={"v": dict(overrides={})}), "variants: 'v' algo None is not one of gcql"),
    (dict(variants={"v": dict(algo="gcql", overrides={"batch_size": "big"})}),
     "variants: v: overrides: batch_size='big' must be an integer"),
    (dict(variants={"v": dict(algo="gcql", overrides={"hidden_dims": 5})}),
     "variants: v: overrides: hidden_dims=5 must be a list of integers"),
    (dict(overrides={"online_prob": "half"}), "overrides: online_prob='half' must be a number"),
    (dict(reuse="table1"), "reuse='table1' must be a list of campaign names"),
])
def test_column_keys_of_the_wrong_type_are_one_line_naming_the_file(tmp_path, extra, message):
  """variants must be a dict of dict(algo, overrides) whose overrides have their fields' types,
  reuse a list: each mistake is one line naming the campaign file."""
  spec = write(tmp_path / "bad.py", tasks=["hopper_random"], algos=["gcql"], profile="quick",
               **extra)
  with pytest.raises(campaign_spec.CampaignError) as e:
    campaign_spec.load_campaign(spec)
  assert str(e.value).startswith(f"{spec}: {message}") and "\n" not in str(e.value), e.value


def test_dataset_builds_follow_each_columns_preset():
  """A variant of redq_online reads no dataset: it builds none; a variant of gcql builds the
  datasets of its tasks that the campaign does not name."""
  c = campaign_spec.Campaign("ds", ("hopper_random", "hopper_medium"), ("gcql",), (0,), "quick", TINY,
                    variants={"online": ("redq_online", {"t_initial": 0, "random_steps": 100}),
                              "gcql_p0.3": ("gcql", {"online_prob": 0.3})},
                    pack_variants=False)  # a job per column
  assert [grid.dataset_builds(c, c.tasks, col) for col in c.columns] == [
      list(c.tasks), [], list(c.tasks)]
  named = dataclasses.replace(c, datasets={"hopper_random": "/named.hdf5"})
  assert [grid.dataset_builds(named, c.tasks, col) for col in c.columns] == [
      ["hopper_medium"], [], ["hopper_medium"]]
  jobs = planner.plan(c, "/nonexistent", 1000, MODEL)
  assert [(j.column, j.tasks) for j in jobs] == [
      ("gcql", c.tasks), ("online", ("hopper_random",)), ("gcql_p0.3", c.tasks)]
  assert ("plus 1.7 min for each of 2 datasets a machine lacks (hopper_random, hopper_medium)"
          in planner.describe(c, "/nonexistent", jobs, MODEL, 1000))
  assert campaign_jobs._missing_datasets(c, jobs[1]) == 0
  online = planner.plan(dataclasses.replace(c, algos=(), variants={"online": c.variants[
      "online"]}), "/nonexistent", 1000, MODEL)
  assert "no dataset to build" in planner.describe(c, "/nonexistent", online, MODEL, 1000)


def test_the_plan_tables_job_column_fits_its_longest_name():
  """A packed job's name can pass 40 characters: the column widens, so each row's learner count
  still ends where the header's "learners" does."""
  c = campaign_spec.Campaign("wide", ("hopper_random", "hopper_medium"), (), (0,), "quick", TINY,
                             variants={"gcql_p0.3_alpha3": ("gcql", {"online_prob": 0.3})})
  jobs = planner.plan(c, "/nonexistent", 1000, MODEL)
  header, row = planner.describe(c, "/nonexistent", jobs, MODEL, 1000).splitlines()[1:3]
  end = header.index("learners") + len("learners")
  assert row.startswith("  1  hopper_random+hopper_medium/gcql_p0.3_alpha3/s0  ")
  assert row[:end].split()[-1] == "2" and row[end] == " "


def torn(path):
  """A run directory whose config.json was cut mid-write."""
  os.makedirs(path)
  open(f"{path}/config.json", "w").write('{"config": {"se')


def test_damaged_runs_of_a_variant_and_of_a_reused_campaign(tmp_path):
  """A torn config.json in a variant's folder, and in the reused campaign's folder: those cells
  are damaged (^ where read from a), not planned, named after the table; run exits 1 naming
  them once nothing else is left."""
  common = dict(tasks=["hopper_random"], profile="quick", overrides=TINY)
  a = write(tmp_path / "a.py", algos=["gcql"], seeds=2, **common)
  b = write(tmp_path / "b.py", algos=["gcql"], seeds=2, reuse=[a],
            variants={"gcql_p0.3": dict(algo="gcql", overrides={"online_prob": 0.3})}, **common)
  c, root = campaign_spec.load_campaign(b), str(tmp_path / "results")
  mine, theirs = f"{root}/b/hopper_random/gcql_p0.3/s0-1", f"{root}/a/hopper_random/gcql/s0"
  torn(mine)
  torn(theirs)
  states = grid.cell_states(c, root)
  assert [states[("hopper_random", col, s)] for col in c.columns for s in (0, 1)] == [
      "damaged", "pending", "damaged", "damaged"]
  assert planner.plan(c, root, 200, MODEL) == []
  assert [(j.column, j.seed) for j in planner.plan(campaign_spec.load_campaign(a), root, 200, MODEL)] == [
      ("gcql", 1)]
  lines = grid.status_text(c, root).splitlines()
  assert lines[2:5] == [f"{'hopper_random':<28}{'gcql':<12}{'damaged^':>9}{'pending^':>9}",
                        f"{'hopper_random':<28}{'gcql_p0.3':<12}{'damaged':>9}{'damaged':>9}",
                        "^ read from a (reuse)"]
  assert lines[5].startswith(f"damaged: {mine}/config.json cannot be read (JSONDecodeError: ")
  assert f"; {theirs}/config.json cannot be read (JSONDecodeError: " in lines[5]
  assert "cells: 0 done, 0 partial, 1 pending, 3 damaged" in planner.describe(c, root, [], MODEL,
                                                                                200)
  out = subprocess.run([sys.executable, "-m", "experiments.campaign", "run", f"--campaign={b}",
                        f"--results_root={root}", "--bench=", "--updates_per_s=gcql:1=10"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
  assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
  assert out.stdout.strip() == ("campaign b: nothing left to run (4 cells: 0 done, 0 partial, "
                                "1 pending, 3 damaged)")
  assert out.stderr.strip() == f"CampaignError: {lines[5]}"
