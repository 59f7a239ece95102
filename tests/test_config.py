"""Presets, profiles and validation."""
import json

import pytest

from adaptive_q.config import ALGOS, TASKS, make_config


def test_fifteen_tasks():
  assert len(TASKS) == 15 and "walker2d_medium_replay" in TASKS


@pytest.mark.parametrize("algo,n,p,w_on,w_off", [
    ("gcql", 5, 0.5, 0.0, 1.0), ("cql", 2, 0.0, 0.0, 1.0), ("redq", 5, 0.0, 0.0, 0.0),
    ("gcql_we", 2, 0.5, 0.0, 1.0), ("gcql_wo", 5, 0.0, 0.0, 1.0), ("gcql_wg", 5, 0.5, 1.0, 1.0),
    ("gcql_wc", 5, 0.5, 0.0, 0.0)])
def test_method_presets(algo, n, p, w_on, w_off):
  c = make_config("hopper_random", algo)
  assert (c.agent.num_critics, c.replay.online_prob, c.replay.weight_online,
          c.replay.weight_offline) == (n, p, w_on, w_off)


def test_paper_defaults():
  c = make_config("hopper_random")
  s, r = c.schedule, c.replay
  assert (s.t_initial, s.t_online, s.t_offline, s.online_steps) == (100_000, 1_000, 10_000, 90_000)
  assert s.t_initial + s.online_steps // s.t_online * s.t_offline == 1_000_000  # 1M updates
  assert (r.online_capacity, r.offline_capacity, r.online_prob) == (20_000, 3_000_000, 0.5)


@pytest.mark.parametrize("kwargs,match", [
    (dict(task="hopper_nope"), "unknown task 'hopper_nope'; choose one of: hopper_random"),
    (dict(task="hopper_random", algo="sac"), "unknown algo 'sac'"),
    (dict(task="hopper_random", profile="fast"), "unknown profile"),
    (dict(task="hopper_random", overrides={"replay": {"online_prob": 1.5}}), "online_prob=1.5"),
    (dict(task="hopper_random", overrides={"replay": {"online_capacity": 500}}), "exceeds online_capacity"),
    (dict(task="hopper_random", overrides={"agent": {"num_target_critics": 9}}), "num_target_critics"),
    (dict(task="hopper_random", overrides={"agent": {"bogus": 1}}), "unknown AgentConfig field"),
    (dict(task="hopper_random", overrides={"schedule": {"updates_per_call": 3000}}), "must divide"),
    (dict(task="hopper_random", overrides={"schedule": {"random_steps": 1500}}),
     "random_steps=1500 must be a non-negative multiple of t_online=1000"),
    (dict(task="hopper_random", overrides={"agent": {"policy_update_delay": 0}}),
     "policy_update_delay=0 must be >= 1"),
])
def test_bad_values_are_named(kwargs, match):
  with pytest.raises(ValueError, match=match):
    make_config(**kwargs)


def test_every_algo_builds():
  for algo in ALGOS:
    make_config("walker2d_medium_replay", algo, "quick")


def test_one_cql_weight_in_cql_code_units():
  """cql_alpha is min_q_weight (the Bellman term has no 1/2): 10 for every method with the penalty."""
  for algo in ("gcql", "cql", "gcql_we", "gcql_wo", "gcql_wg", "off2on"):
    assert make_config("hopper_random", algo).agent.cql_alpha == 10.0


def test_cql_preset_is_the_cql_code_setting():
  c = make_config("walker2d_medium", "cql")
  a, r = c.agent, c.replay
  assert (a.learner, a.num_critics, tuple(a.hidden_dims), a.backup_entropy) == (
      "cql", 2, (256,) * 3, False)
  assert (a.actor_lr, a.critic_lr, a.alpha_lr, a.tau, a.discount) == (1e-4, 3e-4, 1e-4, 5e-3, 0.99)
  assert (a.cql_num_actions, a.cql_temperature, a.cql_policy_eval_start, a.log_std_min) == (
      10, 1.0, 40_000, -5.0)
  assert (a.actor_after_critic_update, a.target_entropy, r.online_prob, r.weight_offline) == (
      False, None, 0.0, 1.0)


@pytest.mark.parametrize("task,entropy", [("hopper_random", -1.0), ("walker2d_expert", -3.0),
                                          ("halfcheetah_medium", -3.0)])
def test_redq_online_preset_is_official_redq(task, entropy):
  c = make_config(task, "redq_online")
  a, s = c.agent, c.schedule
  assert (a.learner, a.num_critics, a.num_target_critics, a.target_entropy) == ("gcql", 10, 2, entropy)
  assert (a.actor_lr, a.critic_lr, a.alpha_lr, a.init_temperature) == (3e-4, 3e-4, 3e-4, 1.0)
  assert (a.policy_update_delay, a.actor_after_critic_update, a.log_std_min) == (20, False, -20.0)
  assert (s.t_initial, s.t_offline // s.t_online, s.random_steps) == (0, 20, 5_000)
  assert c.replay.use_dataset is False and c.replay.weight_offline == 0.0
  quick = make_config(task, "redq_online", "quick").schedule
  assert (quick.t_offline // quick.t_online, quick.random_steps) == (20, quick.t_online)
  assert make_config(task, "gcql").agent.target_entropy is None  # -|A|


def test_an_old_run_config_still_reads_and_shows_the_changed_defaults():
  """config.json of the committed short-protocol run (before issue 16): experiments.report reads
  it, and resuming it lists exactly the new fields and the changed cql_alpha."""
  from adaptive_q.checkpoint import config_differences
  from adaptive_q.config import to_dict
  from experiments import report
  path = "experiments/results/short_protocol_h200_2026-12-13"
  assert report.load_run(path)["algo"] == "gcql"
  saved = json.load(open(f"{path}/config.json"))
  now = make_config("hopper_random", "gcql", num_seeds=5,
                    overrides={"schedule": dict(t_initial=10_000, online_steps=3_000)})
  fields = [d.split(":")[0] for d in config_differences(saved, {**saved, "config": to_dict(now)})]
  assert fields == ["config.agent.actor_after_critic_update", "config.agent.cql_alpha",
                    "config.agent.cql_policy_eval_start", "config.agent.log_std_min",
                    "config.agent.policy_update_delay", "config.schedule.random_steps"]
  assert "config.agent.cql_alpha: 5.0 in config.json, 10.0 now" in config_differences(
      saved, {**saved, "config": to_dict(now)})
