"""CQL (Kumar et al. 2020) as its authors' D4RL MuJoCo code runs it (aviralkumar2907/CQL,
d4rl/rlkit/torch/sac/cql.py, CQLTrainer.train_from_torch, with the README's MuJoCo command:
min_q_version 3, Lagrange off, deterministic backup, policy_eval_start 40000).

One update of S seeds does, per seed, in the order of that code:
  a_pi, log pi(a_pi|s)  one reparameterised draw from the actor before this update
  alpha   <- one Adam step on -log alpha E[log pi(a_pi|s) + target_entropy]; alpha' is its new value
  actor   <- grad of E[alpha' log pi(a_pi|s) - min_i Q_i(s, a_pi)]    (critics before this update)
             or, while the update's 1-based count t < policy_eval_start (`CQLConfig`), of
             E[alpha' log pi(a_pi|s) - log pi(a|s)]: behaviour cloning of the data action a
  critics <- grad of sum_i E[(Q_i(s, a) - y)^2] + W cql_alpha sum_i CQL(H)_i,
             y = r + gamma (1 - d) min_i Q'_i(s', a'), a' ~ pi(.|s') (no entropy term);
             CQL(H)_i = E_s[log sum exp Q_i(s, .)] - E[Q_i(s, a)] from 10 uniform, 10 pi(.|s) and
             10 pi(.|s') actions with importance weights (GCQL's estimator, _cql_soft_max)
  targets <- Polyak average (tau 5e-3).
All samples come from the actor before this update. W is eq. 6's weight (1 in the `cql` preset,
as the offline algorithm). Every value and its source: BUILD.md "Hyper-parameters".

Conventions settled here (the code's numbers are not in doubt, its mechanics are):
* The actor loss's forward pass uses the critics before this update. The CQL code steps the
  critics before calling policy_loss.backward(); under the PyTorch of its time (Adam writes
  p.data) that backward ran through the already-stepped weights with the old activations, and
  since PyTorch 1.5 it raises an in-place-modification error. CORL's port uses the pre-update
  critics throughout; so do we (`actor_after_critic_update=False` in the preset).
* log pi(a|s) of a data action is rlkit's TanhGaussianPolicy.log_prob: atanh of the action with
  1 +- a clamped at 1e-6, the mean clamped to [-9, 9], and log(1 - a^2 + 1e-6). Our samples' log pi
  uses the exact form log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) (as CORL's TanhTransform);
  rlkit adds 1e-6 inside that log too, which changes it by under 1e-4 for |a| < 0.99.
"""
from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import optax

from adaptive_q import losses
from adaptive_q.agents.base import AgentBase
from adaptive_q.agents.gcql import GCQLLearner, TrainState
from adaptive_q.knobs import at_least, knob

MEAN_MIN, MEAN_MAX = -9.0, 9.0  # rlkit/torch/sac/policies.py, used by TanhGaussianPolicy.log_prob
ATANH_EPS = 1e-6                # policies.py atanh clamp and TanhNormal's epsilon


def data_log_prob(mean, log_std, actions):
  """rlkit's log pi(a|s) of given actions in [-1, 1]: mean [.., A] (before the clamp), log_std
  [.., A] (already clipped to the actor's bounds), actions [.., A] -> [..]."""
  chex.assert_equal_shape([mean, log_std, actions])
  pre = 0.5 * jnp.log(jnp.maximum(1.0 + actions, ATANH_EPS) / jnp.maximum(1.0 - actions, ATANH_EPS))
  mean = jnp.clip(mean, MEAN_MIN, MEAN_MAX)
  normal = -0.5 * ((pre - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
  return jnp.sum(normal - jnp.log(1.0 - actions ** 2 + ATANH_EPS), axis=-1)


def policy_loss(value, log_prob, alpha):
  """E[alpha log pi(a_pi|s) - value]: value is min_i Q_i(s, a_pi) [B], or log pi(a|s) of the data
  action while cloning; log_prob [B]."""
  chex.assert_equal_shape([value, log_prob])
  return jnp.mean(alpha * log_prob - value)


@dataclasses.dataclass(frozen=True)
class CQLConfig:
  """CQL's own knob (`AgentConfig.rule`; flag --cql_policy_eval_start). Its CQL(H) penalty's
  weight, actions and temperature are GCQL's (`AgentConfig.cql_*`)."""
  policy_eval_start: int = knob(0, "the actor clones the data while update t (1-based) < this "
                                "(the CQL code's MuJoCo setting, the `cql` preset: 40K)",
                                at_least(0))


@dataclasses.dataclass(frozen=True)
class CQLLearner(AgentBase):
  """CQL for S seeds; `config.num_critics` critics (2 in the preset), target min over all."""
  agent: GCQLLearner = dataclasses.field(init=False)
  section = CQLConfig

  def __post_init__(self):
    # GCQL's learner holds the networks, optimisers, state layout and the CQL(H) estimator.
    object.__setattr__(self, "agent", GCQLLearner(self.config, self.obs_dim, self.act_dim,
                                                  self.num_seeds))

  @property
  def actor(self):
    return self.agent.actor

  def init(self, key) -> TrainState:
    """S independent agents from `key` (seed s uses fold_in(key, s)); log alpha = 0 at 1.0."""
    return self.agent.init(key)

  # ---- the pieces of one update (single seed) -------------------------------------------------
  def _target(self, actor, target_critic, batch, alpha, key):
    next_obs = batch["next_observations"]
    next_action, next_log_prob = self.actor.sample(actor, next_obs, key)
    return losses.bellman_target(batch["rewards"], batch["dones"],
                                 self.critic.apply(target_critic, next_obs, next_action),
                                 next_log_prob, alpha, self.config.discount,
                                 self.config.backup_entropy)

  def _actor_loss(self, actor, critic, alpha, batch, key, cloning):
    """The actor loss of one seed: its value is log pi(a|s) of the data action while `cloning`
    (a traced bool), else min_i Q_i(s, a_pi). Both are computed and one is selected, so the
    update holds no `lax.cond`, whose predicate a GPU reads back to the host at every update;
    the other's gradient is 0, and the sampling network's forward pass is shared."""
    obs = batch["observations"]
    action, log_prob = self.actor.sample(actor, obs, key)
    value = jnp.where(cloning, data_log_prob(*self.actor._dist(actor, obs), batch["actions"]),
                      jnp.min(self.critic.apply(critic, obs, action), axis=0))
    return policy_loss(value, log_prob, alpha), log_prob

  # ---- one update of all seeds --------------------------------------------------------------
  def step(self, state: TrainState, batch, weights, keys):
    """One CQL update of S seeds. batch: dict of [S, B, ...]; weights: W per seed [S]."""
    cfg = self.config
    actor_opt, critic_opt, alpha_opt = self.agent._optimizers()
    keys = jax.vmap(lambda k: jax.random.split(k, 3), out_axes=1)(keys)  # [3, S]
    obs = batch["observations"]

    # The temperature first: its loss takes log pi of the draw the actor loss uses (same key).
    log_prob = jax.vmap(lambda p, o, k: self.actor.sample(p, o, k)[1])(state.actor, obs, keys[0])
    alpha_grads = jax.vmap(jax.grad(losses.temperature_loss), in_axes=(0, 0, None))(
        state.log_alpha, log_prob, self.agent.target_entropy)
    updates, alpha_opt_state = jax.vmap(alpha_opt.update)(alpha_grads, state.alpha_opt)
    log_alpha = optax.apply_updates(state.log_alpha, updates)
    alpha = jnp.exp(log_alpha)

    targets = jax.vmap(self._target)(state.actor, state.target_critic, batch, alpha, keys[1])

    def critic_loss(critic_s):
      q_data = jax.vmap(self.critic.apply)(critic_s, obs, batch["actions"])
      bellman = jax.vmap(losses.ensemble_bellman_loss)(q_data, targets)
      soft = jax.vmap(self.agent._cql_soft_max)(critic_s, state.actor, batch, keys[2])
      penalty = weights * cfg.cql_alpha * jax.vmap(losses.cql_gap)(soft, q_data).sum(-1)
      return jnp.sum(bellman + penalty), (bellman, penalty, q_data.mean(axis=(1, 2)))

    critic_grads, (bellman, penalty, q_mean) = jax.grad(critic_loss, has_aux=True)(state.critic)
    updates, critic_opt_state = jax.vmap(critic_opt.update)(critic_grads, state.critic_opt)
    critic = optax.apply_updates(state.critic, updates)

    policy_critic = critic if cfg.actor_after_critic_update else state.critic
    cloning = state.steps[0] + 1 < self.rule.policy_eval_start  # CQL code: _current_epoch < start
    loss = jax.value_and_grad(self._actor_loss, has_aux=True)
    (actor_loss, log_prob), actor_grads = jax.vmap(loss, in_axes=(0, 0, 0, 0, 0, None))(
        state.actor, policy_critic, alpha, batch, keys[0], cloning)
    updates, actor_opt_state = jax.vmap(actor_opt.update)(actor_grads, state.actor_opt)
    actor = optax.apply_updates(state.actor, updates)

    new_state = TrainState(
        actor=actor, critic=critic, target_critic=losses.polyak(state.target_critic, critic, cfg.tau),
        log_alpha=log_alpha, actor_opt=actor_opt_state, critic_opt=critic_opt_state,
        alpha_opt=alpha_opt_state, steps=state.steps + 1)
    metrics = dict(critic_loss=bellman + penalty, bellman_loss=bellman, cql_penalty=penalty,
                   actor_loss=actor_loss, alpha=alpha, q_mean=q_mean, entropy=-log_prob.mean(-1),
                   conservative_weight=weights,
                   behavior_cloning=jnp.broadcast_to(cloning, weights.shape).astype(jnp.float32))
    return new_state, metrics
