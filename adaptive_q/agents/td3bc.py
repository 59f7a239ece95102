"""TD3+BC (Fujimoto & Gu 2021) and its greedy-conservative variant TD3BCGC (Appendix D).

One update of S seeds does, per seed:
  critics  <- grad of sum_i E[(Q_i(s, a) - y)^2],
              y = r + gamma (1 - d) min_i Q'_i(s', clip(pi'(s') + clip(sigma eps, -c, c), -1, 1))
  and on every `policy_freq`-th update only (`TD3BCConfig`, the rule's section):
  actor    <- grad of -E[lambda Q_1(s, pi(s)) - W (pi(s) - a)^2],  lambda = alpha / E|Q_1| (detached)
  targets  <- Polyak average of the actor and the critics.
W is eq. 6's weight of the seed's batch, the policy-penalty form of eq. 2 (Appendix D): with W = 1
always (preset `td3bc`) this is TD3+BC, with OORB's W (preset `td3bc_gc`) it is TD3BCGC.

As in Appendix D, states are not normalized. As in the TD3+BC code, (pi(s) - a)^2 is averaged over
the action dimensions too (F.mse_loss), and the critic loss is the sum of the critics' mean
squared errors (adaptive_q.losses). The policy delay is a `lax.cond` on the traced
step counter, so the actor's gradient is not computed on the skipped updates (its loss still is,
for the metrics).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import chex
import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from adaptive_q import losses
from adaptive_q.agents.base import AgentBase, clipped_double_q_target
from adaptive_q.knobs import at_least, knob
from adaptive_q.networks import MLP, numpy_mlp, select_critics


@dataclasses.dataclass(frozen=True)
class TD3BCConfig:
  """TD3+BC's own knobs (`AgentConfig.rule`; flags --td3bc_<name>), from the TD3 / TD3+BC code."""
  alpha: float = knob(2.5, "the actor's Q weight lambda = alpha / mean|Q| (TD3+BC paper and "
                      "code)", at_least(0))
  policy_noise: float = knob(0.2, "std of the target policy smoothing noise", at_least(0))
  noise_clip: float = knob(0.5, "clip of that noise", at_least(0))
  policy_freq: int = knob(2, "one actor and target update per this many updates", at_least(1))
  exploration_noise: float = knob(0.1, "expl_noise: collection noise std", at_least(0))


@dataclasses.dataclass(frozen=True)
class DeterministicActor:
  """a = tanh(mu(s)); collection adds N(0, exploration_noise^2) and clips to [-1, 1] (TD3)."""
  hidden_dims: Sequence[int]
  act_dim: int
  exploration_noise: float = 0.1
  dtype: Any = jnp.float32

  @property
  def module(self) -> MLP:
    return MLP(tuple(self.hidden_dims), self.act_dim, self.dtype)

  def init(self, key, obs_dim: int):
    return self.module.init(key, jnp.zeros((1, obs_dim)))["params"]

  def apply(self, params, obs):
    return jnp.tanh(self.module.apply({"params": params}, obs))

  # The Policy protocol of adaptive_q.envs.base: params [S, ...], obs [S, n, obs_dim].
  def act_jax(self, params, obs, key, deterministic: bool):
    action = jax.vmap(self.apply)(params, obs)
    if deterministic:
      return action
    return jnp.clip(action + self.exploration_noise * jax.random.normal(key, action.shape), -1.0, 1.0)

  def act_numpy(self, params, obs: np.ndarray, rng: np.random.Generator,
                deterministic: bool) -> np.ndarray:
    action = np.tanh(numpy_mlp(params, np.asarray(obs, np.float32)))
    if deterministic:
      return action
    noise = self.exploration_noise * rng.standard_normal(action.shape).astype(np.float32)
    return np.clip(action + noise, -1.0, 1.0)


def target_policy_smoothing(next_action, noise, policy_noise: float, noise_clip: float):
  """TD3's target action clip(pi'(s') + clip(sigma eps, -c, c), -1, 1); noise is N(0, 1)."""
  chex.assert_equal_shape([next_action, noise])
  return jnp.clip(next_action + jnp.clip(policy_noise * noise, -noise_clip, noise_clip), -1.0, 1.0)


def td3bc_actor_loss(q, policy_action, data_action, weight, alpha: float):
  """Appendix D's objective as a loss: -E[lambda Q(s, pi(s))] + W E[(pi(s) - a)^2].

  lambda = alpha / E|Q| is detached (TD3+BC); q [B] is Q_1(s, pi(s)). Returns (loss, (lambda, bc)).
  """
  chex.assert_rank(q, 1)
  chex.assert_equal_shape([policy_action, data_action])
  lam = alpha / jax.lax.stop_gradient(jnp.mean(jnp.abs(q)))
  bc = jnp.mean((policy_action - data_action) ** 2)
  return -lam * jnp.mean(q) + weight * bc, (lam, bc)


@flax.struct.dataclass
class TD3BCState:
  actor: Any
  target_actor: Any
  critic: Any
  target_critic: Any
  actor_opt: Any
  critic_opt: Any
  steps: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class TD3BCLearner(AgentBase):
  """TD3+BC for S seeds; `config.num_critics` critics (2 in the presets), target min over all."""
  section = TD3BCConfig

  @property
  def actor(self) -> DeterministicActor:
    return DeterministicActor(tuple(self.config.hidden_dims), self.act_dim,
                              self.rule.exploration_noise, self.dtype)

  def _init_one(self, key) -> TD3BCState:
    actor, critic = self._networks(key)
    actor_opt, critic_opt, _ = self._optimizers()
    return TD3BCState(actor=actor, target_actor=actor, critic=critic, target_critic=critic,
                      actor_opt=actor_opt.init(actor), critic_opt=critic_opt.init(critic),
                      steps=jnp.zeros((), jnp.int32))

  # ---- the pieces of one update (single seed) -------------------------------------------------
  def _target(self, state: TD3BCState, batch, key):
    next_obs = batch["next_observations"]
    next_action = target_policy_smoothing(self.actor.apply(state.target_actor, next_obs),
                                          jax.random.normal(key, batch["actions"].shape),
                                          self.rule.policy_noise, self.rule.noise_clip)
    next_q = self.critic.apply(state.target_critic, next_obs, next_action)
    return clipped_double_q_target(batch["rewards"], batch["dones"], next_q, self.config.discount)

  def _actor_loss(self, actor_params, critic_params, obs, actions, weight):
    policy_action = self.actor.apply(actor_params, obs)
    q1 = self.critic.apply(select_critics(critic_params, jnp.arange(1)), obs, policy_action)[0]
    return td3bc_actor_loss(q1, policy_action, actions, weight, self.rule.alpha)

  def _delayed(self, update: bool):
    """The actor and target part of one update for all seeds; with `update` False it only
    evaluates the actor loss (the updates the policy delay skips)."""
    actor_opt, tau = self._optimizers()[0], self.config.tau

    def run(state: TD3BCState, critic, batch, weights):
      args = (critic, batch["observations"], batch["actions"], weights)
      if not update:
        loss, aux = jax.vmap(self._actor_loss)(state.actor, *args)
        return (state.actor, state.actor_opt, state.target_actor, state.target_critic), (loss, aux)
      grad_fn = jax.vmap(jax.value_and_grad(self._actor_loss, has_aux=True))
      (loss, aux), grads = grad_fn(state.actor, *args)
      updates, opt_state = jax.vmap(actor_opt.update)(grads, state.actor_opt)
      actor = optax.apply_updates(state.actor, updates)
      return (actor, opt_state, losses.polyak(state.target_actor, actor, tau),
              losses.polyak(state.target_critic, critic, tau)), (loss, aux)
    return run

  # ---- one update of all seeds --------------------------------------------------------------
  def step(self, state: TD3BCState, batch, weights, keys):
    """One TD3+BC update of S seeds. batch: dict of [S, B, ...]; weights: W per seed [S]."""
    _, critic_opt, _ = self._optimizers()
    targets = jax.vmap(self._target)(state, batch, keys)
    critic, critic_opt_state, bellman, q_mean = self._critic_step(state, batch, targets, critic_opt)

    update_actor = (state.steps[0] + 1) % self.rule.policy_freq == 0
    (actor, actor_opt_state, target_actor, target_critic), (actor_loss, (lam, bc)) = jax.lax.cond(
        update_actor, self._delayed(True), self._delayed(False), state, critic, batch, weights)

    new_state = TD3BCState(actor=actor, target_actor=target_actor, critic=critic,
                           target_critic=target_critic, actor_opt=actor_opt_state,
                           critic_opt=critic_opt_state, steps=state.steps + 1)
    metrics = dict(critic_loss=bellman, actor_loss=actor_loss, bc_loss=bc, q_lambda=lam,
                   q_mean=q_mean, conservative_weight=weights)
    return new_state, metrics
