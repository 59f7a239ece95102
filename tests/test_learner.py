"""The learner against NumPy re-computations on fixed parameters, and its invariants."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_q.agents import make_update_fn, make_update_many_fn, seed_keys
from adaptive_q.agents.gcql import NEVER_PENALISED, GCQLLearner
from adaptive_q.config import AgentConfig
from adaptive_q.replay import ReplayConfig
from tests.rounding import assert_within_rounding

OBS, ACT, B = 4, 2, 8
CFG = AgentConfig(hidden_dims=(16, 16), cql_num_actions=3, num_critics=5, num_target_critics=2)


def np_mlp(params, x):
  n = len(params)
  for i in range(n):
    x = x @ np.asarray(params[f"Dense_{i}"]["kernel"]) + np.asarray(params[f"Dense_{i}"]["bias"])
    if i < n - 1:
      x = np.maximum(x, 0)
  return x


def np_critics(params, obs, act):
  x = np.concatenate([obs, act], -1)
  n = jax.tree.leaves(params)[0].shape[0]
  return np.stack([np_mlp(jax.tree.map(lambda p: np.asarray(p[i]), params), x)[..., 0] for i in range(n)])


def np_sample(actor, obs, eps):
  out = np_mlp(actor, obs)
  mean, log_std = np.split(out, 2, -1)
  log_std = np.clip(log_std, -5, 2)
  pre = mean + np.exp(log_std) * eps
  a = np.tanh(pre)
  logp = np.sum(-0.5 * eps ** 2 - log_std - 0.5 * np.log(2 * np.pi) - np.log(1 - a ** 2), -1)
  return a, logp


def make_batch(seed=0, b=B):
  r = np.random.default_rng(seed)
  return dict(observations=r.normal(size=(b, OBS)).astype(np.float32),
              actions=r.uniform(-0.9, 0.9, (b, ACT)).astype(np.float32),
              rewards=r.normal(size=b).astype(np.float32),
              next_observations=r.normal(size=(b, OBS)).astype(np.float32),
              dones=(r.random(b) < 0.25).astype(np.float32))


@pytest.fixture(scope="module")
def one():
  learner = GCQLLearner(CFG, OBS, ACT, num_seeds=1)
  state = jax.tree.map(lambda x: x[0], learner.init(jax.random.PRNGKey(0)))
  state = state.replace(log_alpha=jnp.log(jnp.float32(0.3)))
  return learner, state


def test_shapes_honour_n(one):
  learner, state = one
  assert all(x.shape[0] == CFG.num_critics for x in jax.tree.leaves(state.critic))


def test_bellman_target_against_numpy(one):
  learner, state = one
  batch, key = make_batch(), jax.random.PRNGKey(3)
  y = learner._target(state, batch, key)
  k_action, k_subset = jax.random.split(key)
  eps = np.asarray(jax.random.normal(k_action, (B, ACT)))
  subset = np.asarray(jax.random.choice(k_subset, 5, (2,), replace=False))
  a, logp = np_sample(state.actor, batch["next_observations"], eps)
  q = np_critics(state.target_critic, batch["next_observations"], a)[subset]
  expect = batch["rewards"] + 0.99 * (1 - batch["dones"]) * (q.min(0) - 0.3 * logp)
  np.testing.assert_allclose(y, expect, rtol=1e-4, atol=1e-4)


def test_cql_soft_max_against_numpy(one):
  learner, state = one
  batch, key, k = make_batch(1), jax.random.PRNGKey(4), CFG.cql_num_actions
  soft = learner._cql_soft_max(state.critic, state.actor, batch, key)
  k_rand, k_pi, k_next = jax.random.split(key, 3)
  rand = np.asarray(jax.random.uniform(k_rand, (B, k, ACT), minval=-1., maxval=1.))
  tile = lambda x: np.repeat(x[:, None], k, 1)
  a_pi, lp_pi = np_sample(state.actor, tile(batch["observations"]), np.asarray(jax.random.normal(k_pi, (B, k, ACT))))
  a_nx, lp_nx = np_sample(state.actor, tile(batch["next_observations"]),
                          np.asarray(jax.random.normal(k_next, (B, k, ACT))))
  obs = tile(batch["observations"])
  logits = np.concatenate([np_critics(state.critic, obs, rand) + ACT * np.log(2),
                           np_critics(state.critic, obs, a_pi) - lp_pi,
                           np_critics(state.critic, obs, a_nx) - lp_nx], -1)
  expect = np.log(np.exp(logits).sum(-1)).mean(-1)
  np.testing.assert_allclose(soft, expect, rtol=1e-4, atol=1e-4)


def test_w_zero_is_redq_exactly(one):
  """W=0 skips the penalty: same update as the same learner with cql_alpha = 0."""
  learner, state = one
  batch, key = make_batch(2), jax.random.PRNGKey(5)
  _, update = make_update_fn(CFG, OBS, ACT)
  _, redq_update = make_update_fn(dataclasses.replace(CFG, cql_alpha=0.0), OBS, ACT)
  s0, m0 = jax.jit(update)(state, batch, 0.0, key)
  s1, m1 = jax.jit(redq_update)(state, batch, 1.0, key)
  assert float(m0["cql_penalty"]) == 0.0 and float(m0["critic_loss"]) == float(m0["bellman_loss"])
  for a, b in zip(jax.tree.leaves(s0), jax.tree.leaves(s1)):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
  s2, m2 = jax.jit(update)(state, batch, 1.0, key)
  assert float(m2["cql_penalty"]) > 0
  np.testing.assert_allclose(m2["critic_loss"], m2["bellman_loss"] + m2["cql_penalty"], rtol=1e-6)
  assert not np.allclose(s2.critic["Dense_2"]["kernel"], s0.critic["Dense_2"]["kernel"])


def test_target_uses_min_over_m_random_critics():
  """Critic i outputs the constant c_i: the target's min must range over M-subsets only."""
  consts = np.array([5.0, 1.0, 4.0, 2.0, 3.0], np.float32)
  for m, expected in [(1, set(consts)), (2, {1.0, 2.0, 3.0, 4.0}), (5, {1.0})]:
    learner = GCQLLearner(dataclasses.replace(CFG, num_target_critics=m), OBS, ACT, num_seeds=1)
    state = jax.tree.map(lambda x: x[0], learner.init(jax.random.PRNGKey(0)))
    last = f"Dense_{len(CFG.hidden_dims)}"
    target = jax.tree.map(lambda x: x, state.target_critic)
    target[last] = {"kernel": jnp.zeros_like(target[last]["kernel"]), "bias": jnp.asarray(consts)[:, None]}
    state = state.replace(target_critic=target)
    batch = dict(make_batch(), rewards=np.zeros(B, np.float32), dones=np.zeros(B, np.float32))
    cfg_no_entropy = dataclasses.replace(learner.config, backup_entropy=False, discount=0.5)
    learner = dataclasses.replace(learner, config=cfg_no_entropy)
    seen = {float(learner._target(state, batch, jax.random.PRNGKey(k))[0]) / 0.5 for k in range(60)}
    assert seen == expected, (m, seen)


def test_cql_pushes_ood_q_down():
  """Data actions sit at +0.5; after conservative updates Q(s, OOD) falls below Q(s, data)."""
  cfg = dataclasses.replace(CFG, cql_alpha=10.0, critic_lr=1e-3)
  r = np.random.default_rng(0)
  batch = dict(observations=r.normal(size=(32, OBS)).astype(np.float32),
               actions=np.full((32, ACT), 0.5, np.float32), rewards=np.zeros(32, np.float32),
               next_observations=r.normal(size=(32, OBS)).astype(np.float32),
               dones=np.ones(32, np.float32))
  init, update = make_update_fn(cfg, OBS, ACT)
  update = jax.jit(update)
  ood = np.full((32, ACT), -0.8, np.float32)
  gaps = {}
  for w in (0.0, 1.0):
    state = init(jax.random.PRNGKey(1))
    for i in range(100):
      state, m = update(state, batch, w, jax.random.PRNGKey(i))
    q_data = np_critics(state.critic, batch["observations"], batch["actions"]).mean()
    q_ood = np_critics(state.critic, batch["observations"], ood).mean()
    gaps[w] = q_data - q_ood
    if w == 1.0:
      assert float(m["cql_penalty"]) > 0
  assert gaps[1.0] > 1.0 and gaps[1.0] > gaps[0.0] + 1.0, gaps  # seen: 1.96 vs -0.06


def test_seed_blocks_give_the_same_update():
  """Gathering the W>0 seeds into blocks (padded where the count falls between capacities)
  gives the same update for every seed as computing the penalty for all seeds in one block
  (capacities (S,), no branch). The W patterns below use every block of (0, 3, 4): 0, 3 padded
  (1 or 2 seeds), 3 exact and 4. Each is ONE update from the same state: the two programs'
  blocks have other sizes, so their sums round differently, and only one update is free of the
  amplification of that by training (tests/test_sharding.py)."""
  s = 4
  batches = {k: np.stack([make_batch(i)[k] for i in range(s)]) for k in make_batch()}
  key = jax.random.PRNGKey(7)
  start = jax.jit(GCQLLearner(CFG, OBS, ACT, num_seeds=s).init)(jax.random.PRNGKey(0))
  steps = [jax.jit(GCQLLearner(CFG, OBS, ACT, num_seeds=s, capacities=caps).step)
           for caps in [(s,), (0, 3, 4)]]
  for w in ([1, 0, 1, 0], [0, 0, 0, 1], [1, 1, 1, 0], [1, 1, 1, 1], [0, 0, 0, 0]):
    outs = [step(start, batches, jnp.asarray(w, jnp.float32), seed_keys(key, s)) for step in steps]
    for _, m in outs:
      assert np.all((np.asarray(m["cql_penalty"]) > 0) == np.asarray(w, bool))
    (one, m_one), (blocks, m_blocks) = outs
    for a, b in zip(jax.tree.leaves((blocks, m_blocks)), jax.tree.leaves((one, m_one))):
      assert_within_rounding(a, b)


def test_a_never_penalised_program_drops_the_cql_block_and_keeps_the_update():
  """W = 0 for every seed (redq's batches): the NEVER_PENALISED learner's update equals the
  default capacities' (whose switch takes its empty branch) within rounding (another program:
  tests/rounding.py), ONE update from each of three states, with the same draws."""
  s = 3
  batches = {k: np.stack([make_batch(i)[k] for i in range(s)]) for k in make_batch()}
  state = jax.jit(GCQLLearner(CFG, OBS, ACT, num_seeds=s).init)(jax.random.PRNGKey(0))
  w = jnp.zeros(s, jnp.float32)
  default, never = (GCQLLearner(CFG, OBS, ACT, num_seeds=s, capacities=c)
                    for c in (None, NEVER_PENALISED))
  assert default.capacities == (0, 1, 2, 3)
  steps = [jax.jit(default.step), jax.jit(never.step)]
  for i in range(3):
    keys = seed_keys(jax.random.PRNGKey(i), s)
    (want, m_want), (got, m_got) = (step(state, batches, w, keys) for step in steps)
    for a, b in zip(jax.tree.leaves((got, m_got)), jax.tree.leaves((want, m_want))):
      assert_within_rounding(a, b)
    np.testing.assert_array_equal(m_got["cql_penalty"], 0.0)
    assert all(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(want.critic),
                                                       jax.tree.leaves(state.critic)))
    state = want  # the next state: the critics trained, so the comparison is not of zeros


@pytest.mark.parametrize("replay, expected", [
    (dict(online_prob=0.0, weight_offline=0.0), NEVER_PENALISED),  # redq
    (dict(weight_offline=0.0), NEVER_PENALISED),                   # gcql_wc: W_online 0 too
    (dict(online_prob=0.0), (0, 1, 2)),                            # gcql_wo: W = 1 offline
    (dict(weight_offline=0.0, weight_online=1.0), (0, 1, 2)),      # W = 1 online, p > 0
    (dict(online_prob=0.0, weight_offline=0.0, weight_online=1.0), NEVER_PENALISED),
    (dict(), (0, 1, 2))])                                          # gcql
def test_for_program_drops_the_block_only_where_no_learner_can_pay(replay, expected):
  learner = GCQLLearner(CFG, OBS, ACT, num_seeds=2)
  assert learner.for_program(ReplayConfig(**replay)).capacities == expected
  # cql_alpha = 0 pays nothing either; per-learner values (a pack) count learner by learner
  zero_alpha = GCQLLearner(dataclasses.replace(CFG, cql_alpha=0.0), OBS, ACT, num_seeds=2)
  assert zero_alpha.for_program(ReplayConfig(**replay)).capacities == NEVER_PENALISED
  mixed = {"weight_offline": np.array([0.0, 1.0]), "online_prob": np.array([0.0, 0.0])}
  assert learner.for_program(ReplayConfig(), mixed).capacities == (0, 1, 2)
  mixed["weight_offline"][1] = 0.0
  assert learner.for_program(ReplayConfig(), mixed).capacities == NEVER_PENALISED


def test_update_many_scans_k_updates():
  init, many = make_update_many_fn(CFG, num_seeds=2, obs_dim=OBS, act_dim=ACT)
  state = init(jax.random.PRNGKey(0))
  k = 3
  batches = {key: np.stack([np.stack([v, v])] * k) for key, v in make_batch().items()}
  state, metrics = jax.jit(many, donate_argnums=0)(state, batches, jnp.ones((k, 2)), jax.random.PRNGKey(1))
  assert metrics["critic_loss"].shape == (k, 2)
  np.testing.assert_array_equal(state.steps, [k, k])


def test_bad_capacities_rejected():
  for caps in [(0, 2), (0, 3, 1, 3), (-1, 3), ()]:
    with pytest.raises(ValueError, match="capacities .* must rise strictly to num_seeds=3"):
      GCQLLearner(CFG, OBS, ACT, num_seeds=3, capacities=caps)


def test_public_api_covers_the_policy_penalty_form():
  """make_update_fn builds TD3+BC from its preset; W reaches its BC term (eq. 2's policy form)."""
  from adaptive_q.config import make_config
  cfg = make_config("hopper_random", "td3bc", "quick").agent
  init, update = make_update_fn(cfg, OBS, ACT)
  update = jax.jit(update)
  actors = []
  for w in (0.0, 1.0):
    state = init(jax.random.PRNGKey(0))
    for i in range(2):  # the actor moves on the 2nd update (policy delay 2)
      state, metrics = update(state, make_batch(i), w, jax.random.PRNGKey(i))
    assert all(np.isfinite(v).all() for v in jax.tree.leaves(metrics))
    actors.append(state.actor)
  assert not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(actors[0]), jax.tree.leaves(actors[1])))
