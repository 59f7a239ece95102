"""GCQL's critic gradient (the CQL block's gradient taken inside each `lax.switch` branch, the
first layer of the CQL rows as one matmul) against the plain path: `jax.grad` of eq. 3 summed
over the seeds, the penalty computed for every seed by `Critic.apply` on the tiled rows, with no
gather, no switch and no tiling trick. And the structure that makes it fast: no activation of
the CQL rows crosses the switch (shared/notes/gpu_profile_2026-12-24.md, section 1.4)."""
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_q import losses
from adaptive_q.agents import seed_keys
from adaptive_q.agents.gcql import GCQLLearner
from adaptive_q.config import AgentConfig
from tests.rounding import ROUNDING, assert_within_rounding

# The paper profile's shapes on hopper: obs 11, act 3, 256 x 256 networks, N = 5, B = 256,
# K = 10 actions per CQL source (7,680 CQL rows per critic).
OBS, ACT, B = 11, 3, 256
PAPER = AgentConfig()


def batches(num_seeds, b=B, obs=OBS, act=ACT):
  r = np.random.default_rng(num_seeds)
  f = lambda *shape: r.normal(size=(num_seeds, b) + shape).astype(np.float32)
  return dict(observations=f(obs), actions=np.tanh(f(act)), rewards=f(),
              next_observations=f(obs), dones=(r.random((num_seeds, b)) < 0.1).astype(np.float32))


def plain_soft_max(learner, critic, actor, batch, key):
  """CQL(H)'s soft maximum per critic [N], as `_cql_soft_max` draws it, scored by
  `Critic.apply` on the observations tiled K times per source."""
  k = learner.config.cql_num_actions
  k_rand, k_pi, k_next = jax.random.split(key, 3)
  obs, b = batch["observations"], batch["observations"].shape[0]
  rand = jax.random.uniform(k_rand, (b, k, learner.act_dim), minval=-1., maxval=1.)
  a_pi, lp_pi = learner.actor.sample_many(actor, obs, k_pi, k)
  a_nx, lp_nx = learner.actor.sample_many(actor, batch["next_observations"], k_next, k)
  tiled = jnp.repeat(obs[:, None], k, axis=1)
  q = [learner.critic.apply(critic, tiled, jax.lax.stop_gradient(a)) for a in (rand, a_pi, a_nx)]
  return losses.cql_logsumexp(*q, lp_pi, lp_nx, learner.act_dim, learner.config.cql_temperature)


def plain_critic_grads(learner, state, batch, weights, targets, keys):
  def loss(critic_s):
    def one(critic, actor, batch, target, w, key):
      q = learner.critic.apply(critic, batch["observations"], batch["actions"])
      gap = losses.cql_gap(plain_soft_max(learner, critic, actor, batch, key), q).sum()
      return losses.ensemble_bellman_loss(q, target) + w * learner.config.cql_alpha * gap
    return jnp.sum(jax.vmap(one)(critic_s, state.actor, batch, targets, weights, keys))
  return jax.grad(loss)(state.critic)


@pytest.mark.parametrize("num_seeds,weights", [(1, [1.]), (4, [1., 0., 1., 1.]),
                                               (4, [0., 1., 0., 0.])])
def test_critic_grads_equal_the_plain_grad_at_paper_shapes(num_seeds, weights):
  """S = 1, and a pack of 4 (capacities (0, 2, 3, 4)) whose W > 0 seeds fill a block exactly (3)
  and pad one (1 in 2). Within 5 x ROUNDING: the plain path's own sums over 7,680 rows round
  differently, by up to 1.9e-5 of the last layer's largest gradient, the same for d9295fe's step
  (which differentiated through the switch) as for today's; today's and d9295fe's differ by
  at most 1.2e-6 (experiments/results/cql_grads_cpu_2026-12-24/)."""
  learner = GCQLLearner(PAPER, OBS, ACT, num_seeds, (0, 2, 3, 4) if num_seeds == 4 else None)
  state = learner.init(jax.random.PRNGKey(0))
  batch, w = batches(num_seeds), jnp.asarray(weights)
  keys = seed_keys(jax.random.PRNGKey(1), num_seeds)
  targets = jax.random.normal(jax.random.PRNGKey(2), (num_seeds, B))
  got, (_, penalty, _) = jax.jit(learner._critic_grads)(state, batch, w, targets, keys)
  want = jax.jit(lambda *a: plain_critic_grads(learner, *a))(state, batch, w, targets, keys)
  assert np.all((np.asarray(penalty) > 0) == (np.asarray(weights) > 0))
  for (path, g), h in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want)):
    np.testing.assert_allclose(g, h, rtol=0, atol=5 * ROUNDING * np.abs(h).max(),
                               err_msg=jax.tree_util.keystr(path))


def test_critic_grads_equal_the_plain_grad_within_rounding():
  """The same at small shapes, where the plain path's sums are short: within ROUNDING."""
  cfg = AgentConfig(hidden_dims=(16, 16), cql_num_actions=3)
  s = 4
  learner = GCQLLearner(cfg, 4, 2, s, (0, 2, 3, 4))
  state = learner.init(jax.random.PRNGKey(0))
  batch = batches(s, b=8, obs=4, act=2)
  keys = seed_keys(jax.random.PRNGKey(1), s)
  targets = jax.random.normal(jax.random.PRNGKey(2), (s, 8))
  for w in ([1., 0., 1., 1.], [0., 0., 0., 1.], [0.5, 1., 1., 1.], [0.] * 4):
    got, _ = jax.jit(learner._critic_grads)(state, batch, jnp.asarray(w), targets, keys)
    want = plain_critic_grads(learner, state, batch, jnp.asarray(w), targets, keys)
    for g, h in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
      assert_within_rounding(g, h)


def switch_output_shapes(learner, num_seeds):
  """The output shapes of every `cond` (lax.switch) in the update's jaxpr, nested ones too."""
  batch = batches(num_seeds, b=8, obs=4, act=2)
  jaxpr = jax.make_jaxpr(learner.step)(learner.init(jax.random.PRNGKey(0)), batch,
                                       jnp.ones(num_seeds), seed_keys(jax.random.PRNGKey(1), num_seeds))
  shapes = []

  def walk(jaxpr):
    for eqn in jaxpr.eqns:
      if eqn.primitive.name == "cond":
        shapes.extend(v.aval.shape for v in eqn.outvars)
      for param in eqn.params.values():
        for sub in (param if isinstance(param, (tuple, list)) else (param,)):
          if hasattr(sub, "eqns") or hasattr(sub, "jaxpr"):  # a Jaxpr or ClosedJaxpr
            walk(getattr(sub, "jaxpr", sub))
  walk(jaxpr.jaxpr)
  return shapes


def test_no_activation_of_the_cql_rows_crosses_the_switch():
  """Every branch returns the soft maximum [S, N] and the critic gradient, nothing else: under
  `jax.grad` of the switch each branch returned the other branches' residuals too, zero-filled
  (tensors [c, N, B, 3K, H] per block size c)."""
  cfg = AgentConfig(hidden_dims=(16, 16), cql_num_actions=3)
  s = 4
  learner = GCQLLearner(cfg, 4, 2, s)
  critic = learner.init(jax.random.PRNGKey(0)).critic
  allowed = {(s, 5)} | {x.shape for x in jax.tree.leaves(critic)}
  shapes = switch_output_shapes(learner, s)
  assert shapes, "no cond found: the test no longer sees the switch"
  assert set(shapes) == allowed, shapes
