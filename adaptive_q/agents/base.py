"""The learner contract, and the pieces every learner here shares.

A learner is one update rule for S seeds at once. The loop (adaptive_q.loop) and the public API
(`make_update_fn`) use nothing but the `Learner` protocol below; `AgentBase` gives a new rule the
construction every rule here shares (compute dtype, critic ensemble, Adam optimisers, seed-batched
init), so a new rule is one file with its state, `_init_one` and `step`, plus a line in
`adaptive_q.agents.LEARNERS`.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import optax

from adaptive_q import losses
from adaptive_q.config import AgentConfig
from adaptive_q.networks import Critic
from adaptive_q.replay import Sampler, sample_oorb


class Learner(Protocol):
  """One update rule for `num_seeds` seeds; every state leaf carries a leading seed axis S."""
  config: AgentConfig   # `batch_size` sets the rows per seed the loop's sampler draws
  obs_dim: int
  act_dim: int
  num_seeds: int

  @property
  def actor(self) -> Any:
    """The `Policy` (adaptive_q.envs.base) the env backends run on `policy_params(state)`."""

  @property
  def sampler(self) -> Sampler:
    """How the loop draws each update's batches on the device (OORB's rule by default)."""

  def init(self, key) -> Any:
    """S independent states; seed s's from fold_in(key, s) (`seed_keys`)."""

  def policy_params(self, state) -> Any:
    """The actor's parameters [S, ...] inside `state`."""

  def step(self, state, batch, weights, keys) -> tuple[Any, dict]:
    """One update of S seeds: batch {field: [S, B, ...]} as the sampler draws it, W [S], one
    key per seed [S]. Returns (state, metrics {name: [S]})."""


def seed_keys(key, num_seeds: int, first_seed: int = 0):
  """Per-seed keys [S]: seed s gets fold_in(key, first_seed + s), so a seed's random numbers do
  not depend on how many seeds share the process or the device."""
  return jax.vmap(lambda s: jax.random.fold_in(key, s))(first_seed + jnp.arange(num_seeds))


def init_seeds(init_one, key, num_seeds: int):
  """S independent states from `key` (seed s uses fold_in(key, s)), built by one jitted call so
  every leaf is its own buffer (safe to donate)."""
  return jax.jit(jax.vmap(init_one))(seed_keys(key, num_seeds))


def select_seeds(pred, on_true, on_false):
  """Per-seed choice between two pytrees whose leaves carry a leading seed axis; pred [S] bool."""
  def pick(a, b):
    return jnp.where(pred.reshape(pred.shape + (1,) * (a.ndim - 1)), a, b)
  return jax.tree.map(pick, on_true, on_false)


def clipped_double_q_target(rewards, dones, next_q, discount: float):
  """y = r + gamma (1 - d) min_i Q'_i(s', a') with no entropy term (TD3, AWAC); next_q [N, B]."""
  return losses.bellman_target(rewards, dones, next_q, jnp.zeros_like(rewards), 0.0, discount,
                               backup_entropy=False)


@dataclasses.dataclass(frozen=True)
class AgentBase:
  """Construction shared by the learners: subclasses define `actor`, `_init_one(key)` (one
  seed's state) and `step`."""
  config: AgentConfig
  obs_dim: int
  act_dim: int
  num_seeds: int = 1

  @property
  def dtype(self):
    return jnp.bfloat16 if self.config.compute_dtype == "bfloat16" else jnp.float32

  @property
  def critic(self) -> Critic:
    return Critic(tuple(self.config.hidden_dims), self.dtype)

  @property
  def sampler(self) -> Sampler:
    return sample_oorb

  def _optimizers(self):
    """Adam for the actor, the critics and the temperature (a rule uses those it has)."""
    c = self.config
    return optax.adam(c.actor_lr), optax.adam(c.critic_lr), optax.adam(c.alpha_lr)

  def _networks(self, key):
    """One seed's fresh (actor, critic ensemble) parameters."""
    k_actor, k_critic = jax.random.split(key)
    return (self.actor.init(k_actor, self.obs_dim),
            self.critic.init(k_critic, self.config.num_critics, self.obs_dim, self.act_dim))

  def _critic_step(self, state, batch, targets, critic_opt):
    """The plain critic step of S seeds on sum_i E[(Q_i(s, a) - y)^2] (no penalty). Returns
    (critics, optimiser state, Bellman loss [S], mean Q [S])."""
    def critic_loss(critic_s):
      q = jax.vmap(self.critic.apply)(critic_s, batch["observations"], batch["actions"])
      bellman = jax.vmap(losses.ensemble_bellman_loss)(q, targets)
      return jnp.sum(bellman), (bellman, q.mean(axis=(1, 2)))

    critic_grads, (bellman, q_mean) = jax.grad(critic_loss, has_aux=True)(state.critic)
    updates, critic_opt_state = jax.vmap(critic_opt.update)(critic_grads, state.critic_opt)
    return optax.apply_updates(state.critic, updates), critic_opt_state, bellman, q_mean

  def init(self, key):
    """S independent agents from `key` (seed s uses fold_in(key, s))."""
    return init_seeds(self._init_one, key, self.num_seeds)

  def policy_params(self, state):
    return state.actor
