"""AWAC (Nair et al. 2020): advantage-weighted actor-critic, pre-trained offline and fine-tuned
online in Algorithm 1's loop with one buffer (preset `awac`: online_prob 0, so every batch comes
from the offline buffer, the dataset plus all online rows, as AWAC and CORL keep one buffer).

One update of S seeds does, per seed (following CORL's algorithms/finetune/awac.py):
  critics <- grad of sum_i E[(Q_i(s, a) - y)^2]  (CORL: mse_loss(q1) + mse_loss(q2)),
             y = r + gamma (1 - d) min_i Q'_i(s', a'), a' ~ pi(.|s'): SAC's target without the
             entropy term
  actor   <- grad of -E[w(s, a) log pi(a|s)],  w = min(exp(A / lambda), exp_adv_max),
             A = min_i Q_i(s, a) - min_i Q_i(s, a_pi), a_pi ~ pi(.|s), all of w detached
  targets <- Polyak average.
The actor is CORL's Gaussian: N(mu(s), diag(exp(2 log_std))) with a learned state-independent
log std clipped to [-20, 2] and no tanh, so log pi of a dataset action needs no inverse tanh.
Samples are clipped to [-1, 1]; the deterministic action is clip(mu(s), -1, 1).

Deviations, all small: w is exp(A / lambda) clipped at 100 (CORL's exp_adv_max), not the AWAC
code's softmax over the batch; states are not normalized (CORL normalizes them; no other method
here does). Networks: `hidden_dims`, 3 x 256 in the preset as CORL's. W of eq. 6 is ignored: AWAC has no penalty term
for it to weight.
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
from adaptive_q.knobs import above, knob
from adaptive_q.networks import MLP, numpy_mlp

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # CORL finetune/awac.py Actor


@dataclasses.dataclass(frozen=True)
class AWACConfig:
  """AWAC's own knobs (`AgentConfig.rule`; flags --awac_lambda, --awac_exp_adv_max), CORL's
  algorithms/finetune/awac.py values."""
  lambda_: float = knob(1.0, "the temperature of exp(A / lambda)", above(0))
  exp_adv_max: float = knob(100.0, "clip of exp(A / lambda)", above(0))


def gaussian_log_prob(mean, log_std, x):
  """log N(x; mean, diag(exp(2 log_std))) summed over the last axis."""
  return jnp.sum(-0.5 * ((x - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi),
                 axis=-1)


@dataclasses.dataclass(frozen=True)
class GaussianActor:
  """pi(a|s) = N(mu(s), diag(exp(2 log_std))); params {'mean': MLP params, 'log_std': [A]}."""
  hidden_dims: Sequence[int]
  act_dim: int
  dtype: Any = jnp.float32

  @property
  def module(self) -> MLP:
    return MLP(tuple(self.hidden_dims), self.act_dim, self.dtype)

  def init(self, key, obs_dim: int):
    return {"mean": self.module.init(key, jnp.zeros((1, obs_dim)))["params"],
            "log_std": jnp.zeros((self.act_dim,), jnp.float32)}

  def _dist(self, params, obs):
    mean = self.module.apply({"params": params["mean"]}, obs)
    return mean, jnp.clip(params["log_std"], LOG_STD_MIN, LOG_STD_MAX)

  def log_prob(self, params, obs, actions):
    mean, log_std = self._dist(params, obs)
    return gaussian_log_prob(mean, log_std, actions)

  def sample(self, params, obs, key):
    mean, log_std = self._dist(params, obs)
    return jnp.clip(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape), -1.0, 1.0)

  # The Policy protocol of adaptive_q.envs.base: params [S, ...], obs [S, n, obs_dim].
  def act_jax(self, params, obs, key, deterministic: bool):
    if deterministic:
      return jnp.clip(jax.vmap(lambda p, o: self._dist(p, o)[0])(params, obs), -1.0, 1.0)
    keys = jax.random.split(key, obs.shape[0])
    return jax.vmap(self.sample)(params, obs, keys)

  def act_numpy(self, params, obs: np.ndarray, rng: np.random.Generator,
                deterministic: bool) -> np.ndarray:
    mean = numpy_mlp(params["mean"], np.asarray(obs, np.float32))
    if deterministic:
      return np.clip(mean, -1.0, 1.0)
    std = np.exp(np.clip(np.asarray(params["log_std"]), LOG_STD_MIN, LOG_STD_MAX))[:, None, :]
    return np.clip(mean + std * rng.standard_normal(mean.shape).astype(np.float32), -1.0, 1.0)


def awac_weights(q_data, q_policy, awac_lambda: float, exp_adv_max: float):
  """w = min(exp(A / lambda), exp_adv_max), A = min_i Q_i(s, a) - min_i Q_i(s, a_pi), detached.

  q_data, q_policy [N, B]. Returns (w, A), each [B].
  """
  chex.assert_rank([q_data, q_policy], 2)
  advantage = jax.lax.stop_gradient(jnp.min(q_data, axis=0) - jnp.min(q_policy, axis=0))
  return jnp.minimum(jnp.exp(advantage / awac_lambda), exp_adv_max), advantage


def awac_actor_loss(log_prob, weights):
  """Advantage-weighted regression: -E[w(s, a) log pi(a|s)]; log_prob, weights [B]."""
  chex.assert_equal_shape([log_prob, weights])
  return -jnp.mean(jax.lax.stop_gradient(weights) * log_prob)


@flax.struct.dataclass
class AWACState:
  actor: Any
  critic: Any
  target_critic: Any
  actor_opt: Any
  critic_opt: Any
  steps: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class AWACLearner(AgentBase):
  """AWAC for S seeds; `config.num_critics` critics (2 in the preset), min over all of them."""
  section = AWACConfig

  @property
  def actor(self) -> GaussianActor:
    return GaussianActor(tuple(self.config.hidden_dims), self.act_dim, self.dtype)

  def _init_one(self, key) -> AWACState:
    actor, critic = self._networks(key)
    actor_opt, critic_opt, _ = self._optimizers()
    return AWACState(actor=actor, critic=critic, target_critic=critic,
                     actor_opt=actor_opt.init(actor), critic_opt=critic_opt.init(critic),
                     steps=jnp.zeros((), jnp.int32))

  # ---- the pieces of one update (single seed) -------------------------------------------------
  def _target(self, state: AWACState, batch, key):
    next_obs = batch["next_observations"]
    next_q = self.critic.apply(state.target_critic, next_obs,
                               self.actor.sample(state.actor, next_obs, key))
    return clipped_double_q_target(batch["rewards"], batch["dones"], next_q, self.config.discount)

  def _actor_loss(self, actor_params, critic_params, obs, actions, key):
    policy_action = self.actor.sample(actor_params, obs, key)
    weights, advantage = awac_weights(self.critic.apply(critic_params, obs, actions),
                                      self.critic.apply(critic_params, obs, policy_action),
                                      self.rule.lambda_, self.rule.exp_adv_max)
    loss = awac_actor_loss(self.actor.log_prob(actor_params, obs, actions), weights)
    return loss, (weights, advantage)

  # ---- one update of all seeds --------------------------------------------------------------
  def step(self, state: AWACState, batch, weights, keys):
    """One AWAC update of S seeds. batch: dict of [S, B, ...]; `weights` (W) is unused."""
    del weights
    actor_opt, critic_opt, _ = self._optimizers()
    keys = jax.vmap(lambda k: jax.random.split(k, 2), out_axes=1)(keys)  # [2, S]
    targets = jax.vmap(self._target)(state, batch, keys[0])
    critic, critic_opt_state, bellman, q_mean = self._critic_step(state, batch, targets, critic_opt)

    actor_grad_fn = jax.vmap(jax.value_and_grad(self._actor_loss, has_aux=True))
    (actor_loss, (adv_weights, advantage)), actor_grads = actor_grad_fn(
        state.actor, critic, batch["observations"], batch["actions"], keys[1])
    updates, actor_opt_state = jax.vmap(actor_opt.update)(actor_grads, state.actor_opt)
    actor = optax.apply_updates(state.actor, updates)

    new_state = AWACState(actor=actor, critic=critic,
                          target_critic=losses.polyak(state.target_critic, critic, self.config.tau),
                          actor_opt=actor_opt_state, critic_opt=critic_opt_state,
                          steps=state.steps + 1)
    metrics = dict(critic_loss=bellman, actor_loss=actor_loss, q_mean=q_mean,
                   advantage=advantage.mean(-1), adv_weight=adv_weights.mean(-1))
    return new_state, metrics
