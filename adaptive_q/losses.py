"""Pure loss terms of GCQL (eq. 3-5) for one agent; the learner vmaps them over seeds.

Shapes: B batch, N critics, M target critics, K sampled actions per source.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def bellman_target(rewards, dones, next_q, next_log_prob, alpha, discount: float,
                   backup_entropy: bool = True):
  """Eq. 4: y = r + gamma (1 - d) (min_{i in M} Q_i(s', a') - alpha log pi(a'|s')).

  next_q [M, B] are the target critics of the random subset at (s', a' ~ pi(s')).
  """
  chex.assert_rank(next_q, 2)
  chex.assert_equal_shape([rewards, dones, next_log_prob, next_q[0]])
  soft_q = jnp.min(next_q, axis=0)
  if backup_entropy:
    soft_q = soft_q - alpha * next_log_prob
  return jax.lax.stop_gradient(rewards + discount * (1.0 - dones) * soft_q)


def ensemble_bellman_loss(q, target):
  """Sum over critics of E[(Q_i(s, a) - y)^2]; q [N, B], target [B].

  Plain squared error, as the CQL, REDQ, TD3+BC and CORL code computes it (MSELoss per critic,
  summed), not eq. 3's 1/2 E[...]: penalty weights (`cql_alpha`) are thus in the CQL authors'
  code units (min_q_weight). BUILD.md "Loss scale" says why.
  """
  chex.assert_rank(q, 2)
  chex.assert_equal_shape([q[0], target])
  return jnp.sum(jnp.mean((q - target[None]) ** 2, axis=1))


def cql_logsumexp(q_random, q_policy, q_policy_next, log_prob_policy, log_prob_policy_next,
                  act_dim: int, temperature: float = 1.0):
  """The soft maximum of CQL(H) with importance sampling (original CQL, min_q_version=3).

  log sum_a exp Q(s, a) is estimated from K uniform actions (density 2^-|A| on [-1, 1]^|A|), K
  actions of pi(.|s) and K actions of pi(.|s'), each corrected by its log density.
  q_* [N, B, K]; log_prob_* [B, K]. Returns [N]: the batch mean per critic.
  """
  chex.assert_rank([q_random, q_policy, q_policy_next], 3)
  random_log_density = -act_dim * jnp.log(2.0)
  logits = jnp.concatenate([
      q_random - random_log_density,
      q_policy - jax.lax.stop_gradient(log_prob_policy)[None],
      q_policy_next - jax.lax.stop_gradient(log_prob_policy_next)[None],
  ], axis=-1)
  return jnp.mean(temperature * jax.nn.logsumexp(logits / temperature, axis=-1), axis=1)


def cql_gap(soft_max_q, q_data):
  """CQL(H) per critic: E_s[log sum exp Q(s, .)] - E_{s,a~D}[Q(s, a)]; [N], q_data [N, B]."""
  return soft_max_q - jnp.mean(q_data, axis=1)


def sac_actor_loss(q, log_prob, alpha):
  """Eq. 5 as a loss: E[alpha log pi(a|s) - mean_i Q_i(s, a)], a ~ pi(.|s); q [N, B]."""
  chex.assert_equal_shape([q[0], log_prob])
  return jnp.mean(alpha * log_prob - jnp.mean(q, axis=0))


def temperature_loss(log_alpha, log_prob, target_entropy: float):
  """SAC's automatic temperature: -log alpha * E[log pi + target_entropy]."""
  return -log_alpha * jnp.mean(jax.lax.stop_gradient(log_prob) + target_entropy)


def polyak(target, online, tau: float):
  return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)
