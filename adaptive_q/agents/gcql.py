"""The GCQL learner: one update of S agents at once, fused K at a time under `lax.scan`.

Every state carries a leading seed axis S. One update (`GCQLLearner.step`) does, per seed:
  critics  <- grad of ensemble Bellman loss + W * cql_alpha * CQL(H)        (eq. 3, 4)
  actor    <- grad of alpha log pi - mean_i Q_i                             (eq. 5)
  alpha    <- SAC's temperature loss;  target critics <- Polyak average.
The actor step uses the critics after this update's critic step (Algorithm 1 lines 23-24) or,
with `actor_after_critic_update=False`, the ones before it (REDQ's and CQL's code); with
`policy_update_delay=k` the actor and temperature keep their new values on every k-th update
only (REDQ), a mask over the computed step.

Why the CQL term is computed the way it is: it costs ~5x the rest of the update, and each seed
draws its own W. Under a plain `vmap` a per-seed `cond` becomes a `select` that computes the
penalty for every seed at every step. Here the seeds that need it (W > 0) are gathered into a
block of static size `c` and only that block runs the penalty; `lax.switch` picks the smallest
capacity c in `capacities` that holds all of them (0 when no seed needs it). Each branch takes
the gradient of its own block (`jax.value_and_grad` inside the branch) and scatter-adds it into
the [S, ...] critic gradient, so each seed's update is exactly its own, and every branch returns
the same small tree: (soft maximum [S, N], critic gradient). Differentiating *through* the
switch instead makes each branch return the residuals of every other branch, zero-filled (up to
[S, N, B, 3K, 256] activations per block size): 30 % of the update at S=20 on an H100
(shared/notes/gpu_profile_2026-12-24.md, section 1.4), and none of it is ever read. Where no
learner of the program can ever draw W > 0 (`for_program`), there is no block and no switch.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from adaptive_q import losses
from adaptive_q.agents.base import AgentBase
from adaptive_q.networks import TanhGaussianActor, select_critics

METRIC_KEYS = ("critic_loss", "bellman_loss", "cql_penalty", "actor_loss", "alpha", "q_mean",
               "entropy", "conservative_weight")


@flax.struct.dataclass
class TrainState:
  actor: Any
  critic: Any
  target_critic: Any
  log_alpha: jnp.ndarray
  actor_opt: Any
  critic_opt: Any
  alpha_opt: Any
  steps: jnp.ndarray


NEVER_PENALISED = (0,)  # the capacities of a program whose learners never pay the penalty


def default_capacities(num_seeds: int) -> tuple[int, ...]:
  """CQL block sizes to compile: 0 and every ceil(S/10)-th size up to S (at most 11 branches;
  with the gradient taken inside each branch a branch costs only compile time). At S=20 on an
  H100 they ran 11 % (float32) and 6 % (bfloat16) more updates/s than (0, 10, 15, 20)
  (experiments/results/lease_h100_2026-12-24_8838dab/)."""
  return tuple(sorted({*range(0, num_seeds, -(-num_seeds // 10)), num_seeds}))


def _take(tree, idx):
  return jax.tree.map(lambda x: x[idx], tree)


@dataclasses.dataclass(frozen=True)
class GCQLLearner(AgentBase):
  """GCQL's update for S seeds (the `Learner` protocol); `capacities`: the CQL block sizes."""
  capacities: Optional[tuple[int, ...]] = None

  def __post_init__(self):
    if self.capacities is None:
      object.__setattr__(self, "capacities", default_capacities(self.num_seeds))
    caps = self.capacities
    if caps != NEVER_PENALISED and (not caps or caps[0] < 0 or caps[-1] != self.num_seeds
                                    or list(caps) != sorted(set(caps))):
      raise ValueError(f"capacities {caps} must rise strictly to num_seeds={self.num_seeds} "
                       "(e.g. (0, num_seeds), or (num_seeds,) for no branch at all), or be "
                       f"{NEVER_PENALISED} for a program in which no learner pays the penalty")

  def for_program(self, replay_config, values=None) -> "GCQLLearner":
    """This learner as a program of `replay_config` and the per-learner `values`
    (loop.make_train_chunk, which calls this) runs it. When no learner can ever pay the penalty
    (W = 0 for both buffers' batches, or for the offline buffer's with p = 0, or cql_alpha = 0:
    redq, gcql_wc, redq_online), capacities NEVER_PENALISED: the same updates with no CQL block
    and no `lax.switch`, whose branch index a GPU reads back to the host at every update."""
    def value(name, section):
      return np.asarray((values or {}).get(name, getattr(section, name)))
    r = replay_config
    no_weight = (value("weight_offline", r) == 0) & (
        (value("weight_online", r) == 0) | (value("online_prob", r) == 0))
    if np.all(no_weight | (value("cql_alpha", self.config) == 0)):
      return dataclasses.replace(self, capacities=NEVER_PENALISED)
    return self

  # ---- construction -------------------------------------------------------------------------
  @property
  def actor(self) -> TanhGaussianActor:
    return TanhGaussianActor(tuple(self.config.hidden_dims), self.act_dim, self.dtype,
                             self.config.log_std_min)

  @property
  def target_entropy(self) -> float:
    te = self.config.target_entropy
    return -float(self.act_dim) if te is None else float(te)

  def _init_one(self, key) -> TrainState:
    actor, critic = self._networks(key)
    log_alpha = jnp.log(jnp.asarray(self.config.init_temperature, jnp.float32))
    actor_opt, critic_opt, alpha_opt = self._optimizers()
    return TrainState(actor=actor, critic=critic, target_critic=critic, log_alpha=log_alpha,
                      actor_opt=actor_opt.init(actor), critic_opt=critic_opt.init(critic),
                      alpha_opt=alpha_opt.init(log_alpha), steps=jnp.zeros((), jnp.int32))

  # ---- the pieces of one update (single seed) -------------------------------------------------
  def _target(self, state: TrainState, batch, key):
    k_action, k_subset = jax.random.split(key)
    next_action, next_log_prob = self.actor.sample(state.actor, batch["next_observations"], k_action)
    subset = jax.random.choice(k_subset, self.config.num_critics,
                               (self.config.num_target_critics,), replace=False)
    next_q = self.critic.apply(select_critics(state.target_critic, subset),
                               batch["next_observations"], next_action)
    return losses.bellman_target(batch["rewards"], batch["dones"], next_q, next_log_prob,
                                 jnp.exp(state.log_alpha), self.config.discount,
                                 self.config.backup_entropy)

  def _cql_soft_max(self, critic_params, actor_params, batch, key):
    """log-sum-exp part of CQL(H) per critic [N] for one seed."""
    c, k = self.config, self.config.cql_num_actions
    k_rand, k_pi, k_next = jax.random.split(key, 3)
    obs, next_obs = batch["observations"], batch["next_observations"]
    random_actions = jax.random.uniform(k_rand, (obs.shape[0], k, self.act_dim), minval=-1., maxval=1.)
    pi_actions, pi_log_prob = self.actor.sample_many(actor_params, obs, k_pi, k)
    next_actions, next_log_prob = self.actor.sample_many(actor_params, next_obs, k_next, k)
    actions = jax.lax.stop_gradient(jnp.concatenate([random_actions, pi_actions, next_actions], 1))
    q = self.critic.apply_tiled(critic_params, obs, actions)  # [N, B, 3K]: Q(s, a) of s's actions
    q_rand, q_pi, q_next = jnp.split(q, 3, axis=-1)
    return losses.cql_logsumexp(q_rand, q_pi, q_next, pi_log_prob, next_log_prob, self.act_dim,
                                c.cql_temperature)

  def _cql_soft_max_grads(self, critic_s, actor_s, batch_s, weights, keys):
    """CQL(H)'s soft maximum per seed and critic [S, N] (0 where W = 0) and the critic gradient
    of its weighted sum, sum_s W_s cql_alpha_s sum_i soft_{s, i}, computed only for the seeds
    with W > 0 (see the module doc). The data term of the gap, - E[Q(s, a)], is left to the
    caller, which computes Q(s, a) for every seed anyway."""
    needed = weights > 0
    order = jnp.argsort(jnp.logical_not(needed), stable=True)  # seeds with W > 0 first
    scale = jnp.where(needed, weights * self.config.cql_alpha, 0.0)  # cql_alpha may be [S]
    num_critics = jax.tree.leaves(critic_s)[0].shape[1]

    def block(size):
      def run(critic_s):
        soft_s = jnp.zeros((self.num_seeds, num_critics), jnp.float32)
        grads_s = jax.tree.map(jnp.zeros_like, critic_s)
        if size == 0:
          return soft_s, grads_s
        idx = order[:size]

        def weighted_soft_max(critic_block):
          soft = jax.vmap(self._cql_soft_max)(critic_block, _take(actor_s, idx),
                                              _take(batch_s, idx), keys[idx])
          return jnp.sum(scale[idx, None] * soft), soft

        (_, soft), grads = jax.value_and_grad(weighted_soft_max, has_aux=True)(
            _take(critic_s, idx))
        soft_s = soft_s.at[idx].add(jnp.where(needed[idx, None], soft, 0.0))
        return soft_s, jax.tree.map(lambda z, g: z.at[idx].add(g), grads_s, grads)
      return run

    caps = jnp.asarray(self.capacities)
    branch = jnp.searchsorted(caps, needed.sum())
    return jax.lax.switch(branch, [block(c) for c in self.capacities], critic_s)

  def _actor_loss(self, actor_params, critic_params, log_alpha, obs, key):
    action, log_prob = self.actor.sample(actor_params, obs, key)
    q = self.critic.apply(critic_params, obs, action)
    return losses.sac_actor_loss(q, log_prob, jnp.exp(log_alpha)), log_prob

  # ---- one update of all seeds --------------------------------------------------------------
  def _critic_grads(self, state: TrainState, batch, weights, targets, keys):
    """Gradient of eq. 3 summed over the S seeds w.r.t. the critics [S, ...], and per seed the
    Bellman loss, the penalty W cql_alpha CQL(H) (summed over critics) and the mean Q(s, a)."""
    soft, cql_grads = self._cql_soft_max_grads(state.critic, state.actor, batch, weights, keys)

    def critic_loss(critic_s):
      q_data = jax.vmap(self.critic.apply)(critic_s, batch["observations"], batch["actions"])
      bellman = jax.vmap(losses.ensemble_bellman_loss)(q_data, targets)
      gaps = jax.vmap(losses.cql_gap)(soft, q_data).sum(-1)  # soft: a constant here
      penalty = weights * self.config.cql_alpha * gaps
      return jnp.sum(bellman + penalty), (bellman, penalty, q_data.mean(axis=(1, 2)))

    grads, aux = jax.grad(critic_loss, has_aux=True)(state.critic)
    return jax.tree.map(jnp.add, grads, cql_grads), aux

  def step(self, state: TrainState, batch, weights, keys):
    """One GCQL update of S seeds. batch: dict of [S, B, ...]; weights: W per seed [S];
    keys: one PRNG key per seed [S] (see `seed_keys`)."""
    cfg = self.config
    actor_opt, critic_opt, alpha_opt = self._optimizers()
    keys = jax.vmap(lambda k: jax.random.split(k, 3), out_axes=1)(keys)  # [3, S]
    targets = jax.vmap(self._target)(state, batch, keys[0])

    critic_grads, (bellman, penalty, q_mean) = self._critic_grads(state, batch, weights, targets,
                                                                  keys[1])
    updates, critic_opt_state = jax.vmap(critic_opt.update)(critic_grads, state.critic_opt)
    critic = optax.apply_updates(state.critic, updates)

    actor_grad_fn = jax.vmap(jax.value_and_grad(self._actor_loss, has_aux=True))
    (actor_loss, log_prob), actor_grads = actor_grad_fn(
        state.actor, critic if cfg.actor_after_critic_update else state.critic, state.log_alpha,
        batch["observations"], keys[2])
    updates, actor_opt_state = jax.vmap(actor_opt.update)(actor_grads, state.actor_opt)
    actor = optax.apply_updates(state.actor, updates)

    alpha_grads = jax.vmap(jax.grad(losses.temperature_loss), in_axes=(0, 0, None))(
        state.log_alpha, log_prob, self.target_entropy)
    updates, alpha_opt_state = jax.vmap(alpha_opt.update)(alpha_grads, state.alpha_opt)
    log_alpha = optax.apply_updates(state.log_alpha, updates)
    if cfg.policy_update_delay > 1:  # a per-step mask: REDQ moves them on every k-th update only
      due = (state.steps[0] + 1) % cfg.policy_update_delay == 0
      actor, actor_opt_state, log_alpha, alpha_opt_state = jax.tree.map(
          lambda new, old: jnp.where(due, new, old),
          (actor, actor_opt_state, log_alpha, alpha_opt_state),
          (state.actor, state.actor_opt, state.log_alpha, state.alpha_opt))

    new_state = TrainState(
        actor=actor, critic=critic, target_critic=losses.polyak(state.target_critic, critic, cfg.tau),
        log_alpha=log_alpha, actor_opt=actor_opt_state, critic_opt=critic_opt_state,
        alpha_opt=alpha_opt_state, steps=state.steps + 1)
    metrics = dict(critic_loss=bellman + penalty, bellman_loss=bellman, cql_penalty=penalty,
                   actor_loss=actor_loss, alpha=jnp.exp(state.log_alpha), q_mean=q_mean,
                   entropy=-log_prob.mean(-1), conservative_weight=weights)
    return new_state, metrics
