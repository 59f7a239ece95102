"""The baseline learners against NumPy re-computations on fixed parameters, and their invariants."""
import dataclasses
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_q import agents
from adaptive_q.agents import make_learner
from adaptive_q.agents.awac import AWACConfig, AWACLearner
from adaptive_q.agents.off2on import (Off2OnConfig, Off2OnLearner, density_ratio_loss,
                                      ratio_priorities)
from adaptive_q.agents.td3bc import TD3BCConfig, TD3BCLearner
from adaptive_q.config import AgentConfig, learner_values, make_config
from adaptive_q.envs.base import EnvSpec
from adaptive_q.loop import Trainer, UniformPolicy, make_train_chunk
from adaptive_q.replay import DeviceReplay
from tests.test_learner import make_batch, np_critics, np_mlp  # the same NumPy references and shapes

OBS, ACT, B = 4, 2, 8
CFG = AgentConfig(hidden_dims=(16, 16), num_critics=2, cql_num_actions=2)
TINY = dict(hidden_dims=(16, 16), cql_num_actions=2)
TINY_RULES = {"off2on": dict(max_rows=100, ratio_batch_size=B)}  # a learner's own knobs


def rows(start, n):
  """Replay rows whose observations and rewards encode their global index."""
  i = np.arange(start, start + n, dtype=np.float32)
  r = np.random.default_rng(start)
  return {"observations": np.repeat(i[:, None], OBS, 1), "rewards": i,
          "actions": r.uniform(-1, 1, (n, ACT)).astype(np.float32),
          "next_observations": r.normal(size=(n, OBS)).astype(np.float32),
          "dones": (r.random(n) < 0.1).astype(np.float32)}


def stack_seeds(*per_seed):
  return {k: np.stack([p[k] for p in per_seed]) for k in per_seed[0]}


def first_seed(tree):
  return jax.tree.map(lambda x: x[0], tree)


# ---- TD3+BC -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def td3_seeds():
  learner = TD3BCLearner(CFG, OBS, ACT, num_seeds=2)
  return learner, learner.init(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def td3(td3_seeds):
  """One seed whose target networks differ from the online ones."""
  learner, state = td3_seeds
  state = first_seed(state)
  scale = lambda t, c: jax.tree.map(lambda x: c * x, t)
  return learner, state.replace(target_actor=scale(state.actor, 1.3),
                                target_critic=scale(state.critic, 0.8))


@pytest.mark.parametrize("w", [0.0, 1.0])
def test_td3bc_actor_loss_against_numpy(td3, w):
  learner, state = td3
  batch = make_batch(1)
  loss, (lam, bc) = learner._actor_loss(state.actor, state.critic, batch["observations"],
                                        batch["actions"], w)
  pi = np.tanh(np_mlp(state.actor, batch["observations"]))
  q1 = np_critics(state.critic, batch["observations"], pi)[0]
  expect_lam = 2.5 / np.abs(q1).mean()
  expect_bc = ((pi - batch["actions"]) ** 2).mean()
  np.testing.assert_allclose([lam, bc], [expect_lam, expect_bc], rtol=1e-5)
  np.testing.assert_allclose(loss, -expect_lam * q1.mean() + w * expect_bc, rtol=1e-5, atol=1e-6)


def test_w_zero_removes_the_bc_term_exactly(td3):
  """With W = 0 the actor's gradient does not depend on the data actions at all."""
  learner, state = td3
  batch, other = make_batch(2), make_batch(3)["actions"]
  grad = jax.jit(jax.grad(lambda p, a, w: learner._actor_loss(p, state.critic, batch["observations"],
                                                              a, w)[0]))
  for a, b in zip(jax.tree.leaves(grad(state.actor, batch["actions"], 0.0)),
                  jax.tree.leaves(grad(state.actor, other, 0.0))):
    np.testing.assert_array_equal(a, b)
  assert not np.allclose(grad(state.actor, batch["actions"], 1.0)["Dense_2"]["kernel"],
                         grad(state.actor, other, 1.0)["Dense_2"]["kernel"])


@pytest.mark.parametrize("noise,clip", [(0.2, 0.5), (1.0, 0.3)])
def test_td3bc_target_policy_smoothing_against_numpy(td3, noise, clip):
  learner, state = td3
  learner = dataclasses.replace(learner, config=dataclasses.replace(
      CFG, rule=TD3BCConfig(policy_noise=noise, noise_clip=clip)))
  batch, key = make_batch(4), jax.random.PRNGKey(5)
  y = learner._target(state, batch, key)
  eps = np.asarray(jax.random.normal(key, (B, ACT)))
  a = np.clip(np.tanh(np_mlp(state.target_actor, batch["next_observations"]))
              + np.clip(noise * eps, -clip, clip), -1, 1)
  q = np_critics(state.target_critic, batch["next_observations"], a)
  np.testing.assert_allclose(y, batch["rewards"] + 0.99 * (1 - batch["dones"]) * q.min(0),
                             rtol=1e-5, atol=1e-5)


def test_td3bc_policy_delay(td3_seeds):
  """The actor and both targets move on the 2nd, 4th, ... updates only; the critics on every one."""
  learner, state = td3_seeds
  batch = stack_seeds(make_batch(6), make_batch(7))
  step = jax.jit(learner.step)
  same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
  for i in range(1, 5):
    new, metrics = step(state, batch, jnp.ones(2), jax.random.split(jax.random.PRNGKey(i), 2))
    assert not same(new.critic, state.critic)
    for part in ("actor", "target_actor", "target_critic", "actor_opt"):
      assert same(getattr(new, part), getattr(state, part)) == (i % 2 == 1), (i, part)
    assert np.isfinite(metrics["actor_loss"]).all()
    state = new
  np.testing.assert_array_equal(state.steps, [4, 4])


def test_deterministic_actor_policy_numpy_matches_jax(td3_seeds):
  learner, state = td3_seeds
  params = state.actor
  obs = np.random.default_rng(0).normal(size=(2, 500, OBS)).astype(np.float32)
  det = learner.actor.act_numpy(jax.device_get(params), obs, np.random.default_rng(1), True)
  np.testing.assert_allclose(det, learner.actor.act_jax(params, obs, None, True), rtol=1e-5, atol=1e-6)
  for noisy in (learner.actor.act_numpy(jax.device_get(params), obs, np.random.default_rng(1), False),
                np.asarray(learner.actor.act_jax(params, obs, jax.random.PRNGKey(2), False))):
    assert noisy.shape == det.shape and np.abs(noisy).max() <= 1.0
    inside = np.abs(det) < 0.5  # far from the clip: the noise is N(0, 0.1^2)
    assert abs((noisy - det)[inside].std() - 0.1) < 0.01


# ---- AWAC -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def awac():
  learner = AWACLearner(CFG, OBS, ACT, num_seeds=2)
  return learner, learner.init(jax.random.PRNGKey(0))


@pytest.mark.parametrize("lam", [1.0, 0.02])  # 0.02: some exp(A / lambda) hit the clip at 100
def test_awac_weights_and_actor_loss_against_numpy(awac, lam):
  learner, state = awac
  learner = dataclasses.replace(learner, config=dataclasses.replace(CFG, rule=AWACConfig(lam)))
  state = first_seed(state)
  actor = dict(state.actor, log_std=jnp.asarray([-0.5, 0.3]))
  batch, key = make_batch(8), jax.random.PRNGKey(9)
  obs, act = batch["observations"], batch["actions"]
  loss, (w, adv) = learner._actor_loss(actor, state.critic, obs, act, key)
  mean, log_std = np_mlp(actor["mean"], obs), np.array([-0.5, 0.3])
  a_pi = np.clip(mean + np.exp(log_std) * np.asarray(jax.random.normal(key, (B, ACT))), -1, 1)
  expect_adv = np_critics(state.critic, obs, act).min(0) - np_critics(state.critic, obs, a_pi).min(0)
  expect_w = np.minimum(np.exp(expect_adv / lam), 100.0)
  log_prob = (-0.5 * ((act - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
  np.testing.assert_allclose(adv, expect_adv, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(w, expect_w, rtol=1e-3)
  np.testing.assert_allclose(loss, -(expect_w * log_prob).mean(), rtol=1e-3)
  if lam < 1:
    assert (np.asarray(w) == 100.0).any()


def test_gaussian_actor_policy_numpy_matches_jax(awac):
  learner, state = awac
  params = dict(state.actor, log_std=jnp.asarray([[-0.5, 0.3], [0.1, -1.0]]))
  obs = np.random.default_rng(0).normal(size=(2, 300, OBS)).astype(np.float32)
  det = learner.actor.act_numpy(jax.device_get(params), obs, np.random.default_rng(1), True)
  np.testing.assert_allclose(det, learner.actor.act_jax(params, obs, None, True), rtol=1e-5, atol=1e-6)
  noisy = learner.actor.act_numpy(jax.device_get(params), obs, np.random.default_rng(1), False)
  assert noisy.shape == det.shape and np.abs(noisy).max() <= 1.0 and not np.allclose(noisy, det)


# ---- Off2On -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def off2on():
  """Learner, fresh state of 2 seeds, and a compiled sampler of 20 batches of 1000 per seed."""
  config = dataclasses.replace(CFG, learner="off2on", rule=Off2OnConfig(max_rows=40,
                                                                        ratio_batch_size=B))
  learner = Off2OnLearner(config, OBS, ACT, num_seeds=2)
  replay_config = dataclasses.replace(make_config("hopper_random").replay, batch_size=1000)
  draw = jax.jit(lambda state, replay: jax.vmap(
      lambda k: learner.sample(state, replay, jax.random.split(k, 2), replay_config))(
          jax.random.split(jax.random.PRNGKey(0), 20)))
  return learner, learner.init(jax.random.PRNGKey(0)), lambda *a: jax.device_get(draw(*a))


def test_density_ratio_loss_and_priorities_against_numpy(off2on):
  learner, state, _ = off2on
  params = first_seed(state.ratio)
  np.testing.assert_array_equal(params["Dense_2"]["bias"], [1.0])  # Off2On: last bias 1
  params = dict(params, Dense_2=dict(params["Dense_2"], bias=jnp.asarray([0.05])))  # some w = 0
  on, off = make_batch(10), make_batch(11)
  loss, (w_on, w_off) = learner._ratio_loss(params, on["observations"], on["actions"],
                                            off["observations"], off["actions"])
  w = lambda b: np.maximum(np_mlp(params, np.hstack([b["observations"], b["actions"]])), 0)[:, 0]
  expect_on, expect_off = w(on), w(off)
  assert (expect_on == 0).any() or (expect_off == 0).any()
  np.testing.assert_allclose(w_on, expect_on, rtol=1e-5, atol=1e-6)
  expect = (np.mean(-np.log(2 / (expect_off + 1) + 1e-10))
            - np.mean(np.log(2 * expect_on / (expect_on + 1) + 1e-10)))
  np.testing.assert_allclose(loss, expect, rtol=1e-5)
  np.testing.assert_allclose(density_ratio_loss(jnp.asarray(expect_off), jnp.asarray(expect_on)),
                             expect, rtol=1e-5)
  p = ratio_priorities(jnp.asarray(expect_on), jnp.asarray(expect_off), 5.0)
  expect_p = np.clip(expect_on ** 0.2 / (np.mean(expect_off ** 0.2) + 1e-10), 1e-3, 1e3)
  np.testing.assert_allclose(p, expect_p, rtol=1e-5)


def off2on_replay(num_online, d=30, seeds=2):
  replay = DeviceReplay.create(rows(1000, d), seeds, 10)
  if num_online:
    replay = replay.add(stack_seeds(*[rows(100 * (s + 1), num_online) for s in range(seeds)]))
  return replay


def test_off2on_sampler_follows_the_priorities(off2on):
  """Draws follow priority / total over positions below max(D, num_rows) = 36 only."""
  _, state, draw = off2on
  replay = off2on_replay(10)
  r = np.random.default_rng(0)
  p = r.uniform(0.1, 5.0, (2, 40)).astype(np.float32)
  p[:, [3, 35]] = 0.0  # never drawn
  table = p.reshape(state.priorities.shape)
  state = state.replace(priorities=jnp.asarray(table), block_sums=jnp.asarray(table.sum(-1)),
                        num_rows=jnp.full((2,), 36, jnp.int32))
  batch, w, online_fraction = draw(state, replay)  # 20,000 draws per seed
  positions = batch["positions"]  # [draws, S, B]
  np.testing.assert_array_equal(w, 0.0)  # fine-tuning: W = weight_online
  np.testing.assert_allclose(online_fraction, (positions >= 30).mean(-1))
  offset = np.array([100, 200])[None, :, None]
  expect_rows = np.where(positions < 30, 1000 + positions, offset + positions - 30)
  np.testing.assert_array_equal(batch["rewards"], expect_rows)  # the rows at those positions
  assert positions.max() < 36
  for s in range(2):
    counts = np.bincount(positions[:, s].ravel(), minlength=36)
    n, prob = counts.sum(), p[s, :36] / p[s, :36].sum()
    assert counts[3] == 0 and counts[35] == 0
    z = np.abs(counts - n * prob) / np.sqrt(n * prob * (1 - prob) + 1e-12)
    assert z.max() < 5, z.max()


def test_off2on_enters_new_rows_with_the_initial_online_fraction(off2on):
  """Pre-training draws the dataset uniformly with W = 1. Fresh online rows are drawable once an
  update has entered them, at priority D f / ((1 - f) N): with w = 1 everywhere they then make up
  about f = 0.5 of the draws."""
  learner, state, draw = off2on
  batch, w, online_fraction = draw(state, off2on_replay(0))
  np.testing.assert_array_equal(w, 1.0)
  counts = np.bincount(batch["positions"].ravel(), minlength=30)
  assert len(counts) == 30 and counts.min() > 0.5 * counts.mean()
  batch, w, online_fraction = draw(state, off2on_replay(10))
  np.testing.assert_array_equal(w, 0.0)
  np.testing.assert_array_equal(online_fraction, 0.0)  # not entered yet
  last = state.ratio["Dense_2"]
  constant = state.replace(ratio=dict(state.ratio, Dense_2=dict(last, kernel=0 * last["kernel"])))
  state, _ = jax.jit(learner._replay_update)(constant, jax.tree.map(lambda x: x[0], batch))
  np.testing.assert_array_equal(state.num_rows, [40, 40])
  _, _, online_fraction = draw(state, off2on_replay(10))
  n = 20 * 1000
  assert np.all(np.abs(online_fraction.mean(0) - 0.5) < 5 * np.sqrt(0.25 / n)), online_fraction


def test_off2on_update_sets_priorities_of_sampled_and_new_rows(off2on):
  learner, state, draw = off2on
  batch = draw(state, off2on_replay(10))[0]  # the first 16 rows of the first draw
  batch = jax.tree.map(lambda x: x[0, :, :16] if x.ndim > 2 else x[0], batch)
  new, metrics = jax.jit(learner._replay_update)(state, batch)
  np.testing.assert_array_equal(new.num_rows, [40, 40])  # all 10 online rows entered (B = 16)
  table = np.asarray(new.priorities).reshape(2, -1)
  np.testing.assert_allclose(new.block_sums, np.asarray(new.priorities).sum(-1), rtol=1e-6)
  entry = 30 * 0.5 / (0.5 * 10)  # D f / ((1 - f) N)
  for s in range(2):
    ratio = jax.tree.map(lambda x: x[s], state.ratio)
    w = lambda obs, act: np.maximum(np_mlp(ratio, np.concatenate([obs[s], act[s]], -1)), 0)[:, 0]
    w_off = w(batch["ratio_offline_observations"], batch["ratio_offline_actions"])
    w_rl = w(batch["observations"], batch["actions"])
    expect = np.clip(w_rl ** 0.2 / (np.mean(w_off ** 0.2) + 1e-10), 1e-3, 1e3)
    sampled = batch["positions"][s]
    assert sampled.max() < 30  # online rows were not drawable yet
    np.testing.assert_allclose(table[s, sampled], expect, rtol=1e-5)
    untouched = np.setdiff1d(np.arange(30), sampled)
    assert len(untouched) > 10
    np.testing.assert_array_equal(table[s, untouched], 1.0)
    np.testing.assert_allclose(table[s, 30:], entry)
    np.testing.assert_allclose(new.max_priority[s], max(entry, expect.max()), rtol=1e-6)
  assert not np.allclose(new.ratio["Dense_0"]["kernel"], state.ratio["Dense_0"]["kernel"])
  assert np.isfinite(metrics["ratio_loss"]).all() and np.all(metrics["ratio_loss"] != 0)


# ---- every learner in the loop --------------------------------------------------------------
@pytest.mark.parametrize("algo", ["cql", "td3bc", "td3bc_gc", "awac", "off2on"])
def test_learners_run_train_chunks(algo):
  """A pre-training chunk (no online rows) then one with online rows, through
  loop.make_train_chunk; metrics finite. (redq_online: the Trainer test below.)"""
  config = make_config("hopper_random", algo, "quick", num_seeds=2,
                       overrides=dict(agent=dict(TINY, rule=TINY_RULES.get(algo, {})),
                                      replay=dict(batch_size=B, t_start=5)))
  learner = make_learner(config.agent, OBS, ACT, config.num_seeds)
  assert isinstance(learner, agents.LEARNERS[config.agent.learner])
  replay = DeviceReplay.create(rows(1000, 50), 2, 20)
  chunk = make_train_chunk(learner, config.replay, 3)
  state = learner.init(jax.random.PRNGKey(0))
  for i in range(2):
    state, metrics = chunk(state, replay, jax.random.PRNGKey(i))
    assert np.all(metrics["finite"]), (i, metrics)
    replay = replay.add(stack_seeds(rows(110, 10), rows(210, 10)))
  assert all(np.isfinite(x).all() for x in jax.tree.leaves(jax.device_get(learner.policy_params(state))))


@pytest.mark.parametrize("algo", ["gcql", "cql", "td3bc", "awac"])
def test_compute_dtype_reaches_every_learners_matmuls(algo):
  """compute_dtype=bfloat16 (the bench's --dtypes for every method) makes the critics' dots
  bfloat16 in the chunk each method compiles; float32 leaves none."""
  def dot_dtypes(dtype):
    config = make_config("hopper_random", algo, "quick", num_seeds=2,
                         overrides=dict(agent=dict(TINY, compute_dtype=dtype),
                                        replay=dict(batch_size=B, t_start=5)))
    learner = make_learner(config.agent, OBS, ACT, config.num_seeds)
    replay = DeviceReplay.create(rows(1000, 50), 2, 20)
    chunk = make_train_chunk(learner, config.replay, 2)
    text = chunk.lower(learner.init(jax.random.PRNGKey(0)), replay,
                       jax.random.PRNGKey(1)).as_text()
    return {line.split("-> tensor<")[-1].split("x")[-1].rstrip(">") for line in text.splitlines()
            if "stablehlo.dot_general" in line and "-> tensor<" in line}
  assert "bf16" not in dot_dtypes("float32")
  assert "bf16" in dot_dtypes("bfloat16")


@pytest.mark.parametrize("algo, switches", [("redq", 0), ("gcql_wc", 0), ("redq_online", 0),
                                              ("gcql", 1), ("gcql_wo", 1), ("redq+gcql", 1),
                                              ("cql", 0)])
def test_the_chunk_branches_per_update_only_where_it_must(algo, switches):
  """A `case` in the update is a host read-back per update on a GPU. make_train_chunk compiles
  GCQL's CQL block (one `case`) only when some learner can draw W > 0 (redq+gcql: a pack whose
  per-learner W differ keeps it); CQL selects its actor loss's value (cloning or Q) instead."""
  algos = algo.split("+")
  configs = [make_config("hopper_random", a, "quick", num_seeds=2,
                         overrides=dict(agent=TINY, replay=dict(batch_size=B, t_start=5)))
             for a in algos]
  learner = make_learner(configs[0].agent, OBS, ACT, 2 * len(configs))
  values = learner_values(configs) if len(configs) > 1 else None
  chunk = make_train_chunk(learner, configs[0].replay, 2, runs=[2] * len(configs), values=values)
  replay = DeviceReplay.create(rows(1000, 50), 2 * len(configs), 20)
  text = chunk.lower(learner.init(jax.random.PRNGKey(0)), replay,
                     jnp.stack([jax.random.PRNGKey(i) for i in range(len(configs))])).as_text()
  assert text.count("stablehlo.case") == switches


class RandomWalkEnv:
  """A stand-in backend: observations are noise, reward is -|a|^2, episodes last 5 steps."""
  spec = EnvSpec("hopper", OBS, ACT, max_episode_steps=5)
  kind = "random_walk"

  def init_collectors(self, num_seeds, seed):
    return np.random.default_rng(seed)

  def save_collectors(self, rng):
    return {}, {"rng": rng.bit_generator.state}

  def collect(self, policy, params, rng, num_steps):
    s = jax.tree.leaves(params)[0].shape[0]
    obs = rng.normal(size=(s, num_steps, OBS)).astype(np.float32)
    actions = policy.act_numpy(params, obs, rng, False).astype(np.float32)
    ends = np.broadcast_to((np.arange(num_steps) % 5 == 4).astype(np.float32), (s, num_steps))
    transitions = dict(observations=obs, actions=actions, rewards=-(actions ** 2).sum(-1),
                       next_observations=rng.normal(size=obs.shape).astype(np.float32),
                       terminals=np.zeros((s, num_steps), np.float32), timeouts=ends.copy())
    return transitions, rng, {"episode_returns": None}

  def evaluate(self, policy, params, num_episodes, seed):
    s = jax.tree.leaves(params)[0].shape[0]
    obs = np.random.default_rng(seed).normal(size=(s, num_episodes, OBS)).astype(np.float32)
    return -(policy.act_numpy(params, obs, np.random.default_rng(seed), True) ** 2).sum(-1)


class PolicyLog(RandomWalkEnv):
  """RandomWalkEnv that records the policy of each collection."""

  def __init__(self):
    self.policies = []

  def collect(self, policy, params, rng, num_steps):
    self.policies.append(policy)
    return super().collect(policy, params, rng, num_steps)


def test_trainer_runs_redq_online_from_an_empty_dataset_after_a_random_warm_up():
  """REDQ's start_steps: uniform actions while fewer than random_steps = 16 env steps were taken,
  and no training until more than 16 are stored (iterations 1 and 2 of T_on = 8)."""
  config = make_config("hopper_random", "redq_online", "quick", num_seeds=2, overrides=dict(
      agent=TINY, replay=dict(batch_size=B),
      schedule=dict(t_online=8, t_offline=4, online_steps=32, updates_per_call=2,
                                eval_episodes=2, random_steps=16)))
  empty = {k: np.zeros((0,) + v.shape[1:], np.float32) for k, v in rows(0, 1).items()}
  empty = dict(empty, terminals=empty.pop("dones"))
  records, env = [], PolicyLog()
  trainer = Trainer(config, env, empty, lambda r: r)
  trainer.run(records.append)
  assert [r["updates"] for r in records] == [0, 0, 0, 4, 8] and records[-1]["env_steps"] == 32
  assert "critic_loss" not in records[2] and np.isfinite(records[-1]["critic_loss"]).all()
  assert env.policies == [UniformPolicy(ACT)] * 2 + [trainer.learner.actor] * 2


def test_uniform_policy_is_uniform_on_the_action_box():
  policy, obs = UniformPolicy(ACT), np.zeros((2, 20_000, OBS), np.float32)
  for a in (policy.act_numpy(None, obs, np.random.default_rng(0), False),
            np.asarray(policy.act_jax(None, obs, jax.random.PRNGKey(0), False))):
    assert a.shape == (2, 20_000, ACT) and a.dtype == np.float32
    assert a.min() >= -1 and a.max() <= 1
    np.testing.assert_allclose([a.mean(), a.var()], [0.0, 1 / 3], atol=0.01)


# ---- the dispatch thread (Trainer(overlap=...)) ---------------------------------------------
def dataset(n):
  d = rows(0, n)
  return dict(d, terminals=d.pop("dones"))


def overlap_config():
  return make_config("hopper_random", "gcql", "quick", num_seeds=2, overrides=dict(
      agent=TINY, replay=dict(batch_size=B, t_start=5),
      schedule=dict(t_initial=4, t_online=8, t_offline=4, online_steps=24, updates_per_call=4,
                    eval_episodes=2)))


def test_overlap_and_serial_dispatch_run_the_same_updates():
  """The dispatch thread changes when the host waits, not what is computed: the records, the
  final state and each boundary's snapshot (its online rows from the host's copy) are equal,
  and those online rows are the device buffer's."""
  runs = []
  for overlap in (False, True):
    records, snaps = [], []
    trainer = Trainer(overlap_config(), RandomWalkEnv(), dataset(40), lambda r: r, overlap=overlap)
    trainer.run(records.append, lambda t, host, _: snaps.append(t.snapshots(host)))
    runs.append((records, snaps, jax.device_get(trainer.state)))
    assert not [t for t in threading.enumerate() if t.name.startswith("dispatch")]
    replay = trainer.device_replay
    n = int(np.asarray(replay.num_online)[0])
    assert n == 24
    (arrays, _), = snaps[-1]
    for k, v in replay.online.items():
      np.testing.assert_array_equal(arrays[f"online/{k}"], np.asarray(v)[:, :n])
  (serial, serial_snaps, serial_state), (overlap, overlap_snaps, overlap_state) = runs
  assert [r["iteration"] for r in serial] == [0, 1, 2, 3]
  untimed = lambda records: [{k: v for k, v in r.items() if k != "wall_time"} for r in records]
  assert untimed(serial) == untimed(overlap)
  jax.tree.map(np.testing.assert_array_equal, serial_state, overlap_state)
  for [(a, meta_a)], [(b, meta_b)] in zip(serial_snaps, overlap_snaps):
    assert a.keys() == b.keys() and meta_a == meta_b
    for k in a:
      np.testing.assert_array_equal(a[k], b[k])


class GatedEnv(RandomWalkEnv):
  """Closes `gate` when it collects (just before a training call), opens it when it evaluates:
  a call that waits on the gate returns at once when the evaluation runs beside it, and only
  after its timeout when the two take turns."""

  def __init__(self):
    self.gate = threading.Event()

  def collect(self, policy, params, rng, num_steps):
    self.gate.clear()
    return super().collect(policy, params, rng, num_steps)

  def evaluate(self, policy, params, num_episodes, seed):
    self.gate.set()
    return super().evaluate(policy, params, num_episodes, seed)


@pytest.mark.parametrize("overlap,timeout", [(True, 120.0), (False, 0.2)])
def test_the_evaluation_runs_while_the_training_call_is_in_flight(overlap, timeout):
  """A GPU's call of the train chunk returns only when the device is done (the scan's loop,
  lax.switch); here the chunk blocks until the evaluation has started. With the dispatch thread
  every online iteration's call sees the gate opened by the previous iteration's evaluation;
  without it, the evaluation can only start after the call returned, so each one times out."""
  env, opened = GatedEnv(), []
  trainer = Trainer(overlap_config(), env, dataset(40), lambda r: r, overlap=overlap)
  chunk = trainer._chunk

  def gated(state, replay, keys):
    if trainer.iteration >= 1:  # an online iteration's call (one per iteration here)
      opened.append(env.gate.wait(timeout))
    return chunk(state, replay, keys)
  trainer._chunk = gated
  trainer.run(lambda record: None)
  assert opened == [overlap] * trainer.num_iterations
