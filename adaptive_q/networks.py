"""Networks: MLP, the critic ensemble, and the tanh-Gaussian actor (with a NumPy twin).

The ensemble is one Flax MLP whose parameters are stacked along a leading critic axis and applied
with `jax.vmap`; any subset of critics is selected by indexing that axis of every parameter leaf
(how REDQ's random target subset is drawn, as in rlpd).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from adaptive_q.kernels.fused_mlp import fused_critic_q

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class MLP(nn.Module):
  """ReLU MLP with a linear head. `dtype` is the matmul compute dtype; params stay float32."""
  hidden_dims: Sequence[int]
  out_dim: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    for width in self.hidden_dims:
      x = nn.relu(nn.Dense(width, dtype=self.dtype)(x))
    return nn.Dense(self.out_dim, dtype=self.dtype)(x).astype(jnp.float32)


@dataclasses.dataclass(frozen=True)
class Critic:
  """An ensemble of Q(s, a) MLPs; params carry a leading critic axis. `kernel` says how
  `apply_tiled` computes: "xla" (plain JAX) or "pallas" (adaptive_q.kernels.fused_mlp, two hidden
  layers only)."""
  hidden_dims: Sequence[int]
  dtype: Any = jnp.float32
  kernel: str = "xla"

  @property
  def module(self) -> MLP:
    return MLP(tuple(self.hidden_dims), 1, self.dtype)

  def init(self, key, num_critics: int, obs_dim: int, act_dim: int):
    dummy = jnp.zeros((1, obs_dim + act_dim))
    return jax.vmap(lambda k: self.module.init(k, dummy)["params"])(
        jax.random.split(key, num_critics))

  def apply(self, params, obs, actions):
    """Q values of every critic in `params`: obs [..., obs_dim], actions [..., act_dim] -> [C, ...]."""
    x = jnp.concatenate([obs, actions], axis=-1)
    q = jax.vmap(lambda p: self.module.apply({"params": p}, x))(params)
    return q[..., 0]

  def apply_tiled(self, params, obs, actions):
    """Q of K actions per state: obs [B, obs_dim], actions [B, K, act_dim] -> [C, B, K].

    The same function as `apply` on the B x K rows [s; a]. With kernel "xla" the first layer is
    one matmul of the rows [s; a; 1] (15 columns on hopper, shared by the critics) with [W; b]:
    its backward is one pass over the [C, B K, H] gradient of that layer, where a bias, a state
    and a per-action-dimension term are one pass each (the activations of these rows are the
    largest tensors of the update).
    With kernel "pallas" the rows are scored by `fused_critic_q`.
    """
    b, k, _ = actions.shape
    rows = jnp.concatenate([jnp.repeat(obs, k, axis=0), actions.reshape(b * k, -1)], axis=-1)
    if self.kernel == "pallas":
      return fused_critic_q(params, rows, self.dtype).reshape(-1, b, k)
    d, depth = self.dtype, len(self.hidden_dims)
    rows = jnp.concatenate([rows, jnp.ones((b * k, 1), rows.dtype)], axis=-1).astype(d)

    def one(p):
      first = p["Dense_0"]
      h = nn.relu(rows @ jnp.concatenate([first["kernel"], first["bias"][None]]).astype(d))
      for i in range(1, depth + 1):
        layer = p[f"Dense_{i}"]
        h = h @ layer["kernel"].astype(d) + layer["bias"].astype(d)
        h = nn.relu(h) if i < depth else h
      return h[..., 0].astype(jnp.float32)

    return jax.vmap(one)(params).reshape(-1, b, k)


def numpy_mlp(params, x: np.ndarray) -> np.ndarray:
  """`MLP` in NumPy, the one host twin of every network here: seed-stacked params (kernels
  [S, d, h]) map x [S, n, d] -> [S, n, out]; one agent's params map x [..., d] -> [..., out]."""
  num_layers = len(params)
  for i in range(num_layers):
    kernel, bias = (np.asarray(params[f"Dense_{i}"][k]) for k in ("kernel", "bias"))
    if kernel.ndim == 3:
      x = np.einsum("snd,sdh->snh", x, kernel) + bias[:, None]
    else:
      x = np.einsum("...d,dh->...h", x, kernel) + bias
    if i < num_layers - 1:
      x = np.maximum(x, 0.0)
  return x


def numpy_tanh_gaussian_dist(params, obs: np.ndarray, log_std_min: float = LOG_STD_MIN
                             ) -> tuple[np.ndarray, np.ndarray]:
  """`TanhGaussianActor`'s (mean, clipped log std) in NumPy float32 (`numpy_mlp` of `params`)."""
  mean, log_std = np.split(numpy_mlp(params, np.asarray(obs, np.float32)), 2, axis=-1)
  return mean, np.clip(log_std, log_std_min, LOG_STD_MAX)


def select_critics(params, indices):
  """The sub-ensemble `indices` of stacked critic params (indexes every leaf's leading axis)."""
  return jax.tree.map(lambda x: x[indices], params)


@dataclasses.dataclass(frozen=True)
class TanhGaussianActor:
  """pi(a|s) = tanh(N(mu(s), sigma(s))), log sigma clipped to [log_std_min, 2]; deterministic
  action tanh(mu(s))."""
  hidden_dims: Sequence[int]
  act_dim: int
  dtype: Any = jnp.float32
  log_std_min: float = LOG_STD_MIN

  @property
  def module(self) -> MLP:
    return MLP(tuple(self.hidden_dims), 2 * self.act_dim, self.dtype)

  def init(self, key, obs_dim: int):
    return self.module.init(key, jnp.zeros((1, obs_dim)))["params"]

  def _dist(self, params, obs):
    out = self.module.apply({"params": params}, obs)
    mean, log_std = jnp.split(out, 2, axis=-1)
    return mean, jnp.clip(log_std, self.log_std_min, LOG_STD_MAX)

  def sample(self, params, obs, key):
    """(action, log_prob) with the tanh change of variables; obs [..., obs_dim]."""
    mean, log_std = self._dist(params, obs)
    return self._squash(mean, log_std, jax.random.normal(key, mean.shape))

  def sample_many(self, params, obs, key, num: int):
    """`num` draws per state: obs [B, obs_dim] -> actions [B, num, act_dim], log_prob [B, num].

    Equals `sample` on obs tiled `num` times (the same noise for the same key), with the
    network evaluated once per state instead of once per draw.
    """
    mean, log_std = (x[:, None] for x in self._dist(params, obs))
    eps = jax.random.normal(key, (obs.shape[0], num, self.act_dim))
    return self._squash(mean, log_std, eps)

  def _squash(self, mean, log_std, eps):
    pre = mean + jnp.exp(log_std) * eps
    log_prob = jnp.sum(-0.5 * eps ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
                       - 2.0 * (jnp.log(2.0) - pre - jax.nn.softplus(-2.0 * pre)), axis=-1)
    return jnp.tanh(pre), log_prob

  def mode(self, params, obs):
    return jnp.tanh(self._dist(params, obs)[0])

  # The Policy protocol of adaptive_q.envs.base: params carry a leading seed axis S,
  # obs is [S, n, obs_dim].
  def act_jax(self, params, obs, key, deterministic: bool):
    if deterministic:
      return jax.vmap(self.mode)(params, obs)
    keys = jax.random.split(key, obs.shape[0])
    return jax.vmap(lambda p, o, k: self.sample(p, o, k)[0])(params, obs, keys)

  def act_numpy(self, params, obs: np.ndarray, rng: np.random.Generator,
                deterministic: bool) -> np.ndarray:
    """The same map in NumPy (no device round trip per env step on host backends)."""
    mean, log_std = self.numpy_dist(params, obs)
    if deterministic:
      return np.tanh(mean)
    return np.tanh(mean + np.exp(log_std) * rng.standard_normal(mean.shape).astype(np.float32))

  def numpy_dist(self, params, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean, clipped log std) in NumPy float32, for seed-stacked or one agent's params."""
    return numpy_tanh_gaussian_dist(params, obs, self.log_std_min)
