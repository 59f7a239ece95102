"""Critic gradients of one update at paper shapes: today (gradient inside the switch branch, layer 1 as one
matmul), d9295fe (grad through the switch; build/baseline) and the plain jax.grad path of tests/test_cql_grads.py.
Run from the repository root: python experiments/results/cql_grads_cpu_2026-12-24/compare_d9295fe.py"""
import sys; sys.path.insert(0, "build/baseline"); sys.path.insert(0, ".")
import jax, jax.numpy as jnp, numpy as np
from tests.test_cql_grads import *
from adaptive_q_base.agents.gcql import GCQLLearner as Old
from adaptive_q_base.config import AgentConfig as OldCfg
for S, W in [(1, [1.]), (4, [1., 0., 1., 1.])]:
  new = GCQLLearner(PAPER, OBS, ACT, S); old = Old(OldCfg(), OBS, ACT, S)
  state = new.init(jax.random.PRNGKey(0))
  batch, w = jax.tree.map(jnp.asarray, batches(S)), jnp.asarray(W); keys = seed_keys(jax.random.PRNGKey(1), S)
  targets = jax.random.normal(jax.random.PRNGKey(2), (S, B))
  got, _ = jax.jit(new._critic_grads)(state, batch, w, targets, keys)
  want = jax.jit(lambda *a: plain_critic_grads(new, *a))(state, batch, w, targets, keys)
  def old_loss(critic_s):
    q_data = jax.vmap(old.critic.apply)(critic_s, batch["observations"], batch["actions"])
    bellman = jax.vmap(losses.ensemble_bellman_loss)(q_data, targets)
    gaps = old._cql_gaps(critic_s, state.actor, batch, w, keys, q_data)
    return jnp.sum(bellman + w * 10.0 * gaps)
  oldg = jax.jit(jax.grad(old_loss))(state.critic)
  for (p, g), h, o in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want), jax.tree.leaves(oldg)):
    m = np.abs(h).max()
    print(S, jax.tree_util.keystr(p), "new-plain %.2e old-plain %.2e new-old %.2e (of max)" % (np.abs(g-h).max()/m, np.abs(o-h).max()/m, np.abs(g-o).max()/m))
