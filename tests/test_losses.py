"""Loss terms against hand-written NumPy references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_q import losses

RNG = np.random.default_rng(0)


def test_bellman_target_matches_numpy():
  m, b = 2, 7
  next_q = RNG.normal(size=(m, b)).astype(np.float32)
  r, logp = RNG.normal(size=b).astype(np.float32), RNG.normal(size=b).astype(np.float32)
  d = (RNG.random(b) < 0.3).astype(np.float32)
  y = losses.bellman_target(r, d, next_q, logp, 0.2, 0.99)
  expect = r + 0.99 * (1 - d) * (next_q.min(0) - 0.2 * logp)
  np.testing.assert_allclose(y, expect, rtol=1e-6)
  y_no_ent = losses.bellman_target(r, d, next_q, logp, 0.2, 0.99, backup_entropy=False)
  np.testing.assert_allclose(y_no_ent, r + 0.99 * (1 - d) * next_q.min(0), rtol=1e-6)


def test_bellman_target_hand_computed():
  # r=1, d=0: 1 + 0.5 * (min(3, 2) - 0.1 * 4) = 1.8 ; d=1: r only.
  y = losses.bellman_target(jnp.array([1.0, 1.0]), jnp.array([0.0, 1.0]),
                            jnp.array([[3.0, 3.0], [2.0, 2.0]]), jnp.array([4.0, 4.0]), 0.1, 0.5)
  np.testing.assert_allclose(y, [1.8, 1.0], rtol=1e-6)


def test_ensemble_bellman_loss_sums_critics():
  q = RNG.normal(size=(5, 11)).astype(np.float32)
  y = RNG.normal(size=11).astype(np.float32)
  expect = sum(np.mean((q[i] - y) ** 2) for i in range(5))
  np.testing.assert_allclose(losses.ensemble_bellman_loss(q, y), expect, rtol=1e-5)


def test_ensemble_bellman_loss_is_plain_squared_error_hand_computed():
  """No 1/2: errors (1, -2) and (3, 0) give (1 + 4) / 2 + (9 + 0) / 2 = 7 (REDQ: MSE * N)."""
  q = jnp.array([[1.0, 0.0], [3.0, 2.0]])
  np.testing.assert_allclose(losses.ensemble_bellman_loss(q, jnp.array([0.0, 2.0])), 7.0)


def test_cql_logsumexp_matches_numpy():
  n, b, k, a = 3, 4, 5, 2
  q = [RNG.normal(size=(n, b, k)).astype(np.float32) for _ in range(3)]
  lp = [RNG.normal(size=(b, k)).astype(np.float32) for _ in range(2)]
  out = losses.cql_logsumexp(q[0], q[1], q[2], lp[0], lp[1], act_dim=a, temperature=1.0)
  expect = np.zeros(n)
  for i in range(n):
    for j in range(b):
      logits = np.concatenate([q[0][i, j] + a * np.log(2.0), q[1][i, j] - lp[0][j], q[2][i, j] - lp[1][j]])
      expect[i] += np.log(np.sum(np.exp(logits))) / b
  np.testing.assert_allclose(out, expect, rtol=1e-5)


def test_cql_gap_positive_when_data_q_is_low():
  soft = jnp.array([2.0, 3.0])
  q_data = jnp.array([[1.0, 1.0], [4.0, 2.0]])
  np.testing.assert_allclose(losses.cql_gap(soft, q_data), [1.0, 0.0])


def test_actor_and_temperature_losses():
  q = RNG.normal(size=(5, 6)).astype(np.float32)
  logp = RNG.normal(size=6).astype(np.float32)
  np.testing.assert_allclose(losses.sac_actor_loss(q, logp, 0.3),
                             np.mean(0.3 * logp - q.mean(0)), rtol=1e-5)
  la = jnp.log(0.5)
  np.testing.assert_allclose(losses.temperature_loss(la, logp, -3.0), -la * np.mean(logp - 3.0), rtol=1e-5)
  # entropy below target (log pi + target > 0) -> gradient raises alpha (descent on -log alpha*x)
  g = jax.grad(losses.temperature_loss)(0.0, jnp.full(4, 5.0), -3.0)
  assert g < 0


def test_polyak():
  out = losses.polyak({"w": jnp.zeros(3)}, {"w": jnp.ones(3)}, 0.25)
  np.testing.assert_allclose(out["w"], 0.25)


@pytest.mark.parametrize("bad", [np.zeros((2, 3, 1)), np.zeros(3)])
def test_bellman_loss_rejects_wrong_rank(bad):
  with pytest.raises(AssertionError):
    losses.ensemble_bellman_loss(bad, np.zeros(3))
