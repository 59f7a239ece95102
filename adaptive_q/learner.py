"""The GCQL learner: one update of S agents at once, fused K at a time under `lax.scan`.

Every state carries a leading seed axis S. One update (`Learner.step`) does, per seed:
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
capacity c in `capacities` that holds all of them (0 when no seed needs it). Gradients flow back
through the gather as a scatter-add, so each seed's update is exactly its own.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional

import flax
import jax
import jax.numpy as jnp
import optax

from adaptive_q import losses
from adaptive_q.config import AgentConfig, Config
from adaptive_q.networks import Critic, TanhGaussianActor, select_critics

BATCH_KEYS = ("observations", "actions", "rewards", "next_observations", "dones")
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


def default_capacities(num_seeds: int) -> tuple[int, ...]:
  """CQL block sizes to compile: 0, then about half and three quarters of S, then S."""
  return tuple(sorted({0, (num_seeds + 1) // 2, (3 * num_seeds + 3) // 4, num_seeds}))


def seed_keys(key, num_seeds: int, first_seed: int = 0):
  """Per-seed keys [S]: seed s gets fold_in(key, first_seed + s), so a seed's random numbers do
  not depend on how many seeds share the process or the device."""
  return jax.vmap(lambda s: jax.random.fold_in(key, s))(first_seed + jnp.arange(num_seeds))


def _take(tree, idx):
  return jax.tree.map(lambda x: x[idx], tree)


@dataclasses.dataclass(frozen=True)
class Learner:
  config: AgentConfig
  obs_dim: int
  act_dim: int
  num_seeds: int = 1
  capacities: Optional[tuple[int, ...]] = None

  def __post_init__(self):
    if self.capacities is None:
      object.__setattr__(self, "capacities", default_capacities(self.num_seeds))
    caps = self.capacities
    if not caps or caps[0] < 0 or caps[-1] != self.num_seeds or list(caps) != sorted(set(caps)):
      raise ValueError(f"capacities {caps} must rise strictly to num_seeds={self.num_seeds} "
                       "(e.g. (0, num_seeds), or (num_seeds,) for no branch at all)")

  # ---- construction -------------------------------------------------------------------------
  @property
  def dtype(self):
    return jnp.bfloat16 if self.config.compute_dtype == "bfloat16" else jnp.float32

  @property
  def actor(self) -> TanhGaussianActor:
    return TanhGaussianActor(tuple(self.config.hidden_dims), self.act_dim, self.dtype,
                             self.config.log_std_min)

  @property
  def critic(self) -> Critic:
    return Critic(tuple(self.config.hidden_dims), self.dtype)

  @property
  def target_entropy(self) -> float:
    te = self.config.target_entropy
    return -float(self.act_dim) if te is None else float(te)

  def _optimizers(self):
    c = self.config
    return optax.adam(c.actor_lr), optax.adam(c.critic_lr), optax.adam(c.alpha_lr)

  def init(self, key) -> TrainState:
    """S independent agents from `key` (seed s uses fold_in(key, s))."""
    return jax.jit(jax.vmap(self._init_one))(seed_keys(key, self.num_seeds))  # jit: distinct buffers, safe to donate

  def _init_one(self, key) -> TrainState:
    k_actor, k_critic = jax.random.split(key)
    actor = self.actor.init(k_actor, self.obs_dim)
    critic = self.critic.init(k_critic, self.config.num_critics, self.obs_dim, self.act_dim)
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

  def _cql_gaps(self, critic_s, actor_s, batch_s, weights, keys, q_data_s):
    """Summed CQL(H) gap per seed [S], computed only for seeds with W > 0 (see module doc)."""
    needed = weights > 0
    order = jnp.argsort(jnp.logical_not(needed), stable=True)  # seeds with W > 0 first

    def block(size):
      def run(critic_s, q_data_s):
        if size == 0:
          return jnp.zeros((self.num_seeds,), jnp.float32)
        idx = order[:size]
        soft = jax.vmap(self._cql_soft_max)(_take(critic_s, idx), _take(actor_s, idx),
                                            _take(batch_s, idx), keys[idx])
        gap = jax.vmap(losses.cql_gap)(soft, q_data_s[idx]).sum(-1)
        return jnp.zeros((self.num_seeds,), jnp.float32).at[idx].add(gap * needed[idx])
      return run

    caps = jnp.asarray(self.capacities)
    branch = jnp.searchsorted(caps, needed.sum())
    return jax.lax.switch(branch, [block(c) for c in self.capacities], critic_s, q_data_s)

  def _actor_loss(self, actor_params, critic_params, log_alpha, obs, key):
    action, log_prob = self.actor.sample(actor_params, obs, key)
    q = self.critic.apply(critic_params, obs, action)
    return losses.sac_actor_loss(q, log_prob, jnp.exp(log_alpha)), log_prob

  # ---- one update of all seeds --------------------------------------------------------------
  def step(self, state: TrainState, batch, weights, keys):
    """One GCQL update of S seeds. batch: dict of [S, B, ...]; weights: W per seed [S];
    keys: one PRNG key per seed [S] (see `seed_keys`)."""
    cfg = self.config
    actor_opt, critic_opt, alpha_opt = self._optimizers()
    keys = jax.vmap(lambda k: jax.random.split(k, 3), out_axes=1)(keys)  # [3, S]
    targets = jax.vmap(self._target)(state, batch, keys[0])

    def critic_loss(critic_s):
      q_data = jax.vmap(self.critic.apply)(critic_s, batch["observations"], batch["actions"])
      bellman = jax.vmap(losses.ensemble_bellman_loss)(q_data, targets)
      gaps = self._cql_gaps(critic_s, state.actor, batch, weights, keys[1], q_data)
      penalty = weights * cfg.cql_alpha * gaps
      return jnp.sum(bellman + penalty), (bellman, penalty, q_data.mean(axis=(1, 2)))

    critic_grads, (bellman, penalty, q_mean) = jax.grad(critic_loss, has_aux=True)(state.critic)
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


def make_learner(config: AgentConfig, obs_dim: int, act_dim: int, num_seeds: int = 1):
  """The learner named by `config.learner` ('gcql', or one registered in adaptive_q.algos)."""
  if config.learner == "gcql":
    return Learner(config, obs_dim, act_dim, num_seeds)
  from adaptive_q import algos
  if config.learner not in algos.LEARNERS:
    raise ValueError(f"unknown learner {config.learner!r}; choose one of: gcql, "
                     f"{', '.join(algos.LEARNERS)}")
  return algos.LEARNERS[config.learner](config, obs_dim, act_dim, num_seeds)


def _agent_config(config) -> AgentConfig:
  return config.agent if isinstance(config, Config) else config


def _dims(config, obs_dim, act_dim):
  if obs_dim is None or act_dim is None:
    if not isinstance(config, Config):
      raise ValueError("pass obs_dim and act_dim with an AgentConfig (or pass a full Config)")
    from adaptive_q.envs import ENV_SPECS
    spec = ENV_SPECS[config.env_name]
    obs_dim, act_dim = spec.obs_dim, spec.act_dim
  return obs_dim, act_dim


def check_batch(batch) -> dict:
  """`batch` with the keys an update needs; our dataset loaders' `terminals` is taken as
  `dones`. ValueError naming the expected keys when one is missing."""
  if "dones" not in batch and "terminals" in batch:
    batch = {**batch, "dones": batch["terminals"]}
  missing = [k for k in BATCH_KEYS if k not in batch]
  if missing:
    raise ValueError(f"the batch has no {', '.join(map(repr, missing))}; an update needs "
                     f"{', '.join(BATCH_KEYS)} ('terminals', as adaptive_q.data's loaders name "
                     f"it, is accepted for 'dones')")
  return batch


def make_update_fn(config, obs_dim: Optional[int] = None, act_dim: Optional[int] = None):
  """The public single-agent API: `init_fn, update_fn = make_update_fn(config)`.

  It builds the learner `config.learner` names: GCQL's (the Q-penalty form of eq. 2) or, e.g.,
  TD3+BC's (the policy-penalty form), both taking W as `conservative_weight`.

  init_fn(key) -> TrainState
  update_fn(state, batch, conservative_weight, key) -> (state, metrics)
    batch: observations [B, obs], actions [B, act], rewards [B], next_observations [B, obs],
    dones [B] (or terminals [B], as adaptive_q.data's loaders return); conservative_weight: W
    of eq. 6, a traced scalar (GCQL's learner skips the CQL work, not just zeroes it, when it
    is 0). Pure and jittable. For many seeds prefer `make_update_many_fn`,
    which keeps that skipping under a seed axis.
  """
  obs_dim, act_dim = _dims(config, obs_dim, act_dim)
  learner = make_learner(_agent_config(config), obs_dim, act_dim, num_seeds=1)
  add, drop = (lambda t: jax.tree.map(lambda x: x[None], t)), (lambda t: jax.tree.map(lambda x: x[0], t))

  def init_fn(key):
    return drop(learner.init(key))

  def update_fn(state, batch, conservative_weight, key):
    w = jnp.asarray(conservative_weight, jnp.float32).reshape(1)
    new_state, metrics = learner.step(add(state), add(check_batch(batch)), w, key[None])
    return drop(new_state), drop(metrics)

  return init_fn, update_fn


def make_update_many_fn(config, num_seeds: int = 1, obs_dim: Optional[int] = None,
                        act_dim: Optional[int] = None):
  """Fused form for S seeds: init_fn(key) -> TrainState [S]; update_many_fn(state,
  batches [K, S, B, ...], weights [K, S], key) -> (state, metrics [K, S]). Jit it with
  `donate_argnums=0` to update the state in place."""
  obs_dim, act_dim = _dims(config, obs_dim, act_dim)
  learner = make_learner(_agent_config(config), obs_dim, act_dim, num_seeds=num_seeds)

  def update_many_fn(state, batches, weights, key):
    def body(state, xs):
      batch, w, k = xs
      return learner.step(state, batch, w, seed_keys(k, num_seeds))
    return jax.lax.scan(body, state, (check_batch(batches), weights,
                                      jax.random.split(key, weights.shape[0])))

  return learner.init, update_many_fn
