"""The learner contract, its configuration, and the pieces every learner here shares.

A learner is one update rule for S seeds at once. The loop (adaptive_q.loop) and the public API
(`make_update_fn`) use nothing but the `Learner` protocol below; `AgentBase` gives a new rule the
construction every rule here shares (compute dtype, critic ensemble, Adam optimisers, seed-batched
init), so a new rule is one file with its state, `_init_one` and `step`, plus a line in
`adaptive_q.agents.LEARNERS`.

`AgentConfig` holds what the rules share; a rule's own knobs are its section, a small frozen
dataclass its file declares (`AgentBase.section`, e.g. `td3bc.TD3BCConfig`), held in
`AgentConfig.rule` (config.json: `config.agent.rule`). Each field is an `adaptive_q.knobs.knob`:
its meaning and the values it allows, which config.validate checks.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Optional, Protocol, Sequence

import jax
import jax.numpy as jnp
import optax

from adaptive_q import losses
from adaptive_q.knobs import above, at_least, below, interval, knob, one_of, widths
from adaptive_q.networks import Critic
from adaptive_q.replay import Sampler, sample_oorb


@dataclasses.dataclass(frozen=True)
class AgentConfig:
  """The learner: networks, losses and optimisers (adaptive_q/config.py says where each default
  comes from)."""
  learner: str = knob("gcql", "the update rule: gcql, cql, td3bc, awac or off2on "
                      "(adaptive_q.agents.LEARNERS; --algo sets it)")
  hidden_dims: Sequence[int] = knob((256, 256), "hidden layer widths of the actor and each "
                                    "critic (a list: 256,256)", widths())
  num_critics: int = knob(5, "N, the critic ensemble size", at_least(1))
  num_target_critics: int = knob(2, "M, the random subset of critics whose min forms the "
                                 "target (eq. 4; <= num_critics)", at_least(1))
  discount: float = knob(0.99, "gamma", interval(0, 1, False, False))
  tau: float = knob(0.005, "Polyak rate of the target critics", interval(0, 1, False, True))
  actor_lr: float = knob(1e-4, "actor learning rate (Adam)", at_least(0))
  critic_lr: float = knob(3e-4, "critic learning rate (Adam)", at_least(0))
  alpha_lr: float = knob(3e-4, "entropy temperature learning rate (Adam)", at_least(0))
  init_temperature: float = knob(1.0, "the entropy temperature alpha at the start", above(0))
  target_entropy: Optional[float] = knob(None, "the temperature's entropy target (unset: "
                                         "-action dim)")
  backup_entropy: bool = knob(True, "the SAC entropy term in the Bellman target")
  log_std_min: float = knob(-5.0, "the actor's log-std floor (CQL code's policy; REDQ, CORL: "
                            "-20)", below(2, "the log-std ceiling"))
  actor_after_critic_update: bool = knob(True, "actor step on this update's new critics "
                                         "(Algorithm 1 lines 23-24); False: on the ones before "
                                         "(REDQ, CQL)")
  policy_update_delay: int = knob(1, "actor and temperature move on every k-th update only "
                                  "(REDQ: 20)", at_least(1))
  cql_alpha: float = knob(10.0, "eq. 3's CQL(H) weight alpha in CQL-code units (min_q_weight)",
                          at_least(0, " (0 turns the penalty off)"))
  cql_num_actions: int = knob(10, "CQL(H) actions per source: random, pi(s), pi(s')",
                              at_least(1))
  cql_temperature: float = knob(1.0, "temperature of CQL(H)'s logsumexp", above(0))
  compute_dtype: str = knob("float32", "matmul compute dtype (params and optimiser state "
                            "stay float32)", one_of("float32", "bfloat16"))
  cql_kernel: str = knob("xla", "Q of the CQL(H) rows: xla, or pallas (the fused kernels of "
                         "adaptive_q.kernels.fused_mlp; two hidden layers; a GPU's, on a CPU "
                         "the slow Pallas interpreter)", one_of("xla", "pallas"))
  rule: Any = None               # the learner's own section (LEARNERS[learner].section); None:
                                 # its defaults, or a rule without one (gcql)


class Learner(Protocol):
  """One update rule for `num_seeds` seeds; every state leaf carries a leading seed axis S."""
  config: AgentConfig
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

  # Optional: `for_program(replay_config, values) -> Learner`, the learner that
  # loop.make_train_chunk compiles for a program of that replay config and per-learner values
  # (GCQLLearner's: no CQL block where W is always 0).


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
  seed's state) and `step`, and `section` when they have knobs of their own."""
  config: AgentConfig
  obs_dim: int
  act_dim: int
  num_seeds: int = 1
  section: ClassVar[Optional[type]] = None  # the rule's own config section, if it has one

  @property
  def rule(self):
    """This rule's own knobs: `config.rule`, or its section's defaults when that is None."""
    if self.config.rule is not None or self.section is None:
      return self.config.rule
    return self.section()

  @property
  def dtype(self):
    return jnp.bfloat16 if self.config.compute_dtype == "bfloat16" else jnp.float32

  @property
  def critic(self) -> Critic:
    return Critic(tuple(self.config.hidden_dims), self.dtype, self.config.cql_kernel)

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
