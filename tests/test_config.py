"""Presets, profiles and validation."""
import dataclasses
import json

import pytest

from adaptive_q.config import ALGOS, TASKS, make_config


def test_fifteen_tasks():
  assert len(TASKS) == 15 and "walker2d_medium_replay" in TASKS


@pytest.mark.parametrize("algo,n,p,w_on,w_off", [
    ("gcql", 5, 0.5, 0.0, 1.0), ("cql", 2, 0.0, 0.0, 1.0), ("redq", 5, 0.0, 0.0, 0.0),
    ("gcql_we", 2, 0.5, 0.0, 1.0), ("gcql_wo", 5, 0.0, 0.0, 1.0), ("gcql_wg", 5, 0.5, 1.0, 1.0),
    ("gcql_wc", 5, 0.5, 0.0, 0.0), ("gcql_wgo", 5, 0.0, 1.0, 1.0)])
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
     "random_steps=1500 must be a multiple of t_online=1000"),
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
  for algo in ("gcql", "cql", "gcql_we", "gcql_wo", "gcql_wg", "gcql_wgo", "off2on"):
    assert make_config("hopper_random", algo).agent.cql_alpha == 10.0


def test_cql_preset_is_the_cql_code_setting():
  c = make_config("walker2d_medium", "cql")
  a, r = c.agent, c.replay
  assert (a.learner, a.num_critics, tuple(a.hidden_dims), a.backup_entropy) == (
      "cql", 2, (256,) * 3, False)
  assert (a.actor_lr, a.critic_lr, a.alpha_lr, a.tau, a.discount) == (1e-4, 3e-4, 1e-4, 5e-3, 0.99)
  assert (a.cql_num_actions, a.cql_temperature, a.rule.policy_eval_start, a.log_std_min) == (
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
  """config.json of the committed short-protocol run (before issue 16, and in the flat layout of
  before issue 17): experiments.report reads it, and resuming it (through upgrade_layout, as the
  runner reads it) lists exactly the new fields and the changed cql_alpha."""
  from adaptive_q.checkpoint import config_differences
  from adaptive_q.config import to_dict, upgrade_layout
  from experiments import report
  path = "experiments/results/short_protocol_h200_2026-12-13"
  assert report.load_run(path)["algo"] == "gcql"
  saved = json.load(open(f"{path}/config.json"))
  saved = {**saved, "config": upgrade_layout(saved["config"])}
  # That run's T_s = 5000 above its 3000 online steps never sampled the online buffer, which
  # validate refuses today (issue 32 E14): its schedule is set here without validation.
  now = make_config("hopper_random", "gcql", num_seeds=5,
                    overrides={"schedule": dict(t_initial=10_000)})
  now = dataclasses.replace(now, schedule=dataclasses.replace(now.schedule, online_steps=3_000))
  fields = [d.split(":")[0] for d in config_differences(saved, {**saved, "config": to_dict(now)})]
  assert fields == ["config.agent.actor_after_critic_update", "config.agent.cql_alpha",
                    "config.agent.log_std_min", "config.agent.policy_update_delay",
                    "config.schedule.random_steps"]
  assert "config.agent.cql_alpha: 5.0 in config.json, 10.0 now" in config_differences(
      saved, {**saved, "config": to_dict(now)})


# The knobs AgentConfig held flat before issue 17 (all of them, whatever the learner), with their
# defaults then: (the learner whose knob it is, its field in that learner's section, default).
FLAT_KNOBS = {
    "cql_policy_eval_start": ("cql", "policy_eval_start", 0),
    "td3bc_alpha": ("td3bc", "alpha", 2.5), "td3bc_policy_noise": ("td3bc", "policy_noise", 0.2),
    "td3bc_noise_clip": ("td3bc", "noise_clip", 0.5),
    "td3bc_policy_freq": ("td3bc", "policy_freq", 2),
    "td3bc_exploration_noise": ("td3bc", "exploration_noise", 0.1),
    "awac_lambda": ("awac", "lambda_", 1.0), "awac_exp_adv_max": ("awac", "exp_adv_max", 100.0),
    "off2on_temperature": ("off2on", "temperature", 5.0),
    "off2on_init_online_fraction": ("off2on", "init_online_fraction", 0.5),
    "off2on_ratio_lr": ("off2on", "ratio_lr", 3e-4),
    "off2on_ratio_batch_size": ("off2on", "ratio_batch_size", 256),
    "off2on_max_rows": ("off2on", "max_rows", 3_000_000)}


def flat_layout(config: dict) -> dict:
  """config.json's `config` (today's layout, JSON) as adaptive_q wrote it before issue 17:
  `batch_size` and every learner's knobs in one flat agent section."""
  agent = {k: v for k, v in config["agent"].items() if k != "rule"}
  agent["batch_size"] = config["replay"]["batch_size"]
  for name, (learner, field, default) in FLAT_KNOBS.items():
    agent[name] = config["agent"]["rule"][field] if learner == agent["learner"] else default
  replay = {k: v for k, v in config["replay"].items() if k != "batch_size"}
  return {**config, "agent": agent, "replay": replay}


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_the_flat_layout_of_old_runs_reads_as_todays(algo):
  from adaptive_q.config import to_dict, upgrade_layout
  now = json.loads(json.dumps(to_dict(make_config("hopper_random", algo, "quick"))))
  assert "batch_size" not in now["agent"] and now["replay"]["batch_size"] == 64
  assert upgrade_layout(flat_layout(now)) == now
  assert upgrade_layout(now) == now


def test_a_run_written_before_cql_kernel_reads_as_the_xla_kernel():
  """Runs written before the knob existed ran the XLA path: they resume under cql_kernel=xla."""
  from adaptive_q.config import to_dict, upgrade_layout
  now = json.loads(json.dumps(to_dict(make_config("hopper_random", "gcql", "quick"))))
  before = {**now, "agent": {k: v for k, v in now["agent"].items() if k != "cql_kernel"}}
  assert upgrade_layout(before) == now and upgrade_layout(flat_layout(before)) == now


@pytest.mark.parametrize("algo,section,knobs", [
    ("gcql", None, {}), ("cql", "CQLConfig", {"policy_eval_start": 40_000}),
    ("td3bc_gc", "TD3BCConfig", {"alpha": 2.5, "policy_freq": 2}),
    ("awac", "AWACConfig", {"lambda_": 1.0, "exp_adv_max": 100.0}),
    ("off2on", "Off2OnConfig", {"temperature": 5.0, "max_rows": 3_000_000})])
def test_each_learner_holds_its_own_section(algo, section, knobs):
  rule = make_config("hopper_random", algo).agent.rule
  assert type(rule).__name__ == section if section else rule is None
  assert all(getattr(rule, k) == v for k, v in knobs.items())


@pytest.mark.parametrize("algo,rule,match", [
    ("td3bc", {"alpha": 3.0, "bogus": 1}, r"unknown TD3BCConfig field\(s\) \['bogus'\]"),
    ("gcql", {"alpha": 3.0},
     r"learner 'gcql' has no knobs of its own \(agent.rule\); got \['alpha'\]"),
    ("td3bc", {"policy_freq": 0}, "td3bc_policy_freq=0 must be >= 1"),
    ("awac", {"lambda_": 0.0}, "awac_lambda=0.0 must be > 0"),
    ("off2on", {"temperature": float("nan")}, "off2on_temperature=nan must be finite"),
    ("off2on", {"init_online_fraction": 1.0},
     r"off2on_init_online_fraction=1.0 must be in \(0, 1\)"),
    ("off2on", {"ratio_batch_size": 0}, "off2on_ratio_batch_size=0 must be >= 1"),
    ("off2on", {"max_rows": 0}, "off2on_max_rows=0 must be >= 1"),
    ("cql", {"policy_eval_start": -1}, "cql_policy_eval_start=-1 must be >= 0")])
def test_bad_knobs_of_a_learner_are_named(algo, rule, match):
  with pytest.raises(ValueError, match=match):
    make_config("hopper_random", algo, overrides={"agent": {"rule": rule}})


def test_a_learner_refuses_another_learners_section():
  from adaptive_q.agents import make_learner
  from adaptive_q.agents.td3bc import TD3BCConfig
  config = make_config("hopper_random", "awac").agent
  with pytest.raises(ValueError, match="agent.rule is a TD3BCConfig, but learner 'awac' takes its "
                                       "section AWACConfig"):
    make_learner(dataclasses.replace(config, rule=TD3BCConfig()), 11, 3)
