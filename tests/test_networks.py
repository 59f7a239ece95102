"""The untiled CQL paths of the networks against NumPy on explicitly tiled inputs."""
import jax
import numpy as np
import pytest

from adaptive_q.networks import Critic, TanhGaussianActor
from tests.test_learner import np_critics, np_sample

OBS, ACT, B, K = 5, 3, 7, 4


@pytest.mark.parametrize("dims", [(16,), (16, 8)])
def test_apply_tiled_equals_numpy_on_tiled_obs(dims):
  critic = Critic(dims)
  params = critic.init(jax.random.PRNGKey(1), 4, OBS, ACT)
  r = np.random.default_rng(0)
  obs = r.normal(size=(B, OBS)).astype(np.float32)
  actions = r.uniform(-1, 1, (B, K, ACT)).astype(np.float32)
  expected = np_critics(params, np.repeat(obs[:, None], K, 1), actions)  # [C, B, K]
  got = np.asarray(critic.apply_tiled(params, obs, actions))
  assert got.shape == (4, B, K)
  np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_sample_many_equals_numpy_with_the_same_noise():
  actor = TanhGaussianActor((16, 16), ACT)
  params = actor.init(jax.random.PRNGKey(2), OBS)
  obs = np.random.default_rng(1).normal(size=(B, OBS)).astype(np.float32)
  key = jax.random.PRNGKey(3)
  actions, log_prob = actor.sample_many(params, obs, key, K)
  eps = np.asarray(jax.random.normal(key, (B, K, ACT)))  # sample_many's documented noise draw
  ref_a, ref_lp = np_sample(params, np.repeat(obs[:, None], K, 1), eps)
  np.testing.assert_allclose(np.asarray(actions), ref_a, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(log_prob), ref_lp, rtol=1e-4, atol=1e-4)
  # and it is `sample` on the tiled states, draw for draw
  tiled_a, tiled_lp = actor.sample(params, np.repeat(obs[:, None], K, 1), key)
  np.testing.assert_allclose(np.asarray(actions), np.asarray(tiled_a), rtol=1e-6, atol=1e-6)
