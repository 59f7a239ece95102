"""Pieces the baseline learners share: seed-batched init, per-seed selects, the clipped double-Q
target, and the NumPy forward pass of `networks.MLP` used by the host-side policies."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from adaptive_q import losses


def init_seeds(init_one, key, num_seeds: int):
  """S independent states from `key` (seed s uses fold_in(key, s)), built by one jitted call so
  every leaf is its own buffer (safe to donate)."""
  keys = jax.vmap(lambda s: jax.random.fold_in(key, s))(jnp.arange(num_seeds))
  return jax.jit(jax.vmap(init_one))(keys)


def select_seeds(pred, on_true, on_false):
  """Per-seed choice between two pytrees whose leaves carry a leading seed axis; pred [S] bool."""
  def pick(a, b):
    return jnp.where(pred.reshape(pred.shape + (1,) * (a.ndim - 1)), a, b)
  return jax.tree.map(pick, on_true, on_false)


def clipped_double_q_target(rewards, dones, next_q, discount: float):
  """y = r + gamma (1 - d) min_i Q'_i(s', a') with no entropy term (TD3, AWAC); next_q [N, B]."""
  return losses.bellman_target(rewards, dones, next_q, jnp.zeros_like(rewards), 0.0, discount,
                               backup_entropy=False)


def numpy_mlp(params, x: np.ndarray) -> np.ndarray:
  """`networks.MLP` in NumPy for seed-stacked params: x [S, n, d] -> [S, n, out]."""
  num_layers = len(params)
  for i in range(num_layers):
    layer = params[f"Dense_{i}"]
    x = np.einsum("snd,sdh->snh", x, np.asarray(layer["kernel"])) + np.asarray(layer["bias"])[:, None]
    if i < num_layers - 1:
      x = np.maximum(x, 0.0)
  return x
