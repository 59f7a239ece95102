"""Presets, profiles and validation."""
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
])
def test_bad_values_are_named(kwargs, match):
  with pytest.raises(ValueError, match=match):
    make_config(**kwargs)


def test_every_algo_builds():
  for algo in ALGOS:
    make_config("walker2d_medium_replay", algo, "quick")
