"""Off2On (Lee et al. 2021): a pessimistic Q-ensemble fine-tuned online with balanced replay.

The critic and actor math is GCQL's `GCQLLearner` (held, not copied) with N = `num_critics` critics:
  pre-training  (no online rows yet): batches uniform over the dataset with W = weight_offline
                (1: the CQL(H) penalty of eq. 3 is on, as in Off2On's CQL pre-training);
  fine-tuning   (online rows present): W = weight_online (0: plain SAC/REDQ updates, no CQL, as in
                Off2On) and batches drawn from (dataset ++ online rows) of the seed in proportion to
                priorities set by a learned density ratio w(s, a) ~ d_online / d_offline.
Per update, while fine-tuning (examples/ours.py, rlkit/torch/sac/ours.py of shlee94/Off2OnRL):
  w         = relu(MLP(s, a)), last bias 1; trained on a uniform online batch and a uniform
              dataset batch with the Jensen-Shannon f-divergence loss (`density_ratio_loss`);
  priority  of each sampled row <- clip(w^(1/T) / E_dataset[w^(1/T)], 1e-3, 1e3), from the
              network before its update; dataset rows start at 1, online rows enter at the running
              maximum, which the first online rows set to D f / ((1 - f) N) (N: their number) so
              that they first make up a fraction f = init_online_fraction of the draws.

The knobs are the rule's section `Off2OnConfig` (flags --off2on_<name>). The priorities live in
the learner state: a table of `max_rows` positions per seed, indexed
like DeviceReplay rows (dataset ++ online rows in arrival order, none evicted), held as blocks of
about sqrt(C) rows with their sums, so a draw costs O(sqrt C): a block by inverse CDF over block
sums, then a row inside it (`sample_proportional`). The table starts at 1 everywhere, which enters
the dataset rows; positions from max(D, rows entered) on cannot be drawn. Each update writes the
table once, in place: the sampled rows' new priorities and up to B newly arrived online rows in one
scatter whose indices depend on the draw, so XLA orders it after the sampler's reads instead of
copying the table every update. New rows thus become drawable over the first ceil(T_on / B)
updates after they arrive (4 of 1K at the defaults).

Deviations from Off2On, for tractability: one actor and N critics of one agent (Off2On: five
independently pre-trained CQL agents of twin critics, a Gaussian-mixture policy and targets
min(Q1, Q2) per member); pre-training uses GCQL's CQL(H) penalty and schedule, not Off2On's 1M-step
CQL checkpoints; the first fine-tuning iteration is not lengthened (Off2On: 10x updates).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import chex
import flax
import jax
import jax.numpy as jnp
import optax

from adaptive_q.agents.base import AgentBase, init_seeds, select_seeds
from adaptive_q.agents.gcql import GCQLLearner, TrainState
from adaptive_q.knobs import above, at_least, interval, knob
from adaptive_q.networks import MLP
from adaptive_q.replay import FIELDS, Sampler, per_learner, rows_at

PRIORITY_MIN, PRIORITY_MAX = 1e-3, 1e3  # Off2On rlkit/torch/sac/ours.py: new_priority.clamp
NO_POSITION = jnp.iinfo(jnp.int32).max  # a scatter index past the table: the write is dropped


def density_ratio_loss(w_offline, w_online):
  """Off2On's JS f-divergence loss E_off[-log(2 / (w + 1))] - E_on[log(2 w / (w + 1))]; [B] each."""
  f_star = -jnp.log(2.0 / (w_offline + 1.0) + 1e-10)
  f_prime = jnp.log(2.0 * w_online / (w_online + 1.0) + 1e-10)
  return jnp.mean(f_star) - jnp.mean(f_prime)


def ratio_priorities(w, w_offline, temperature: float):
  """clip(w^(1/T) / E_offline[w^(1/T)], 1e-3, 1e3) for the sampled rows; w [B], w_offline [B']."""
  normalizer = jnp.mean(w_offline ** (1.0 / temperature)) + 1e-10
  return jnp.clip(w ** (1.0 / temperature) / normalizer, PRIORITY_MIN, PRIORITY_MAX)


def table_shape(max_rows: int) -> tuple[int, int]:
  """(blocks, rows per block) holding `max_rows` positions; blocks of about sqrt(max_rows)."""
  block = 1 << math.ceil(math.log2(max(math.sqrt(max_rows), 1.0)))
  return -(-max_rows // block), block


def sample_proportional(priorities, block_sums, limit, key, n: int):
  """n positions below `limit` drawn with probability priority / total: a block by inverse CDF
  over the block sums, then a row by inverse CDF inside it. priorities [K, b], block_sums [K]."""
  chex.assert_rank([priorities, block_sums], [2, 1])
  num_blocks, block = priorities.shape
  k_block, k_row = jax.random.split(key)
  last = (limit - 1) // block  # the block holding the last drawable row
  tail = jnp.sum(jnp.where(jnp.arange(block) < limit - last * block, priorities[last], 0.0))
  sums = jnp.where(jnp.arange(num_blocks) < last, block_sums, 0.0).at[last].set(tail)
  block_cdf = jnp.cumsum(sums)
  blk = jnp.searchsorted(block_cdf, jax.random.uniform(k_block, (n,)) * block_cdf[-1], side="right")
  blk = jnp.minimum(blk, last)
  drawable = blk[:, None] * block + jnp.arange(block) < limit
  row_cdf = jnp.cumsum(jnp.where(drawable, priorities[blk], 0.0), axis=-1)  # [n, b]
  u = jax.random.uniform(k_row, (n,)) * row_cdf[:, -1]
  row = jax.vmap(lambda cdf, x: jnp.searchsorted(cdf, x, side="right"))(row_cdf, u)
  return jnp.minimum(blk * block + row, limit - 1)  # float round-off at the top of a CDF


def entering_rows(max_priority, num_rows, total, dataset_size, count: int,
                  init_online_fraction: float):
  """The next `count` online positions to enter, from max(D, num_rows) and below `total`
  (NO_POSITION past it), at the running maximum priority, which the first online rows set to
  D f / ((1 - f) N). Returns (positions [count], max_priority, num_rows after)."""
  f, start = init_online_fraction, jnp.maximum(num_rows, dataset_size)
  first_online = (num_rows <= dataset_size) & (total > dataset_size)
  entry = dataset_size * f / ((1.0 - f) * jnp.maximum(total - dataset_size, 1))
  max_priority = jnp.where(first_online, entry, max_priority).astype(jnp.float32)
  positions = start + jnp.arange(count)
  return (jnp.where(positions < total, positions, NO_POSITION), max_priority,
          jnp.clip(total, start, start + count))


def write_priorities(priorities, block_sums, positions, values):
  """Sets priorities at `positions` [n] (NO_POSITION: skipped) and refreshes their block sums."""
  block = priorities.shape[1]
  blk, row = positions // block, positions % block
  priorities = priorities.at[blk, row].set(values, mode="drop")
  return priorities, block_sums.at[blk].set(priorities[blk].sum(-1), mode="drop")


def uniform_positions(key, n: int, size):
  """n positions uniform in [0, size) (all 0 when size is 0)."""
  return jnp.minimum((jax.random.uniform(key, (n,)) * size).astype(jnp.int32),
                     jnp.maximum(size - 1, 0))


@dataclasses.dataclass(frozen=True)
class Off2OnConfig:
  """Off2On's own knobs (`AgentConfig.rule`), its examples/ours.py values."""
  temperature: float = knob(5.0, "T of the priority w^(1/T) (Off2On's --temperature)",
                            above(0))
  init_online_fraction: float = knob(0.5, "f: the fraction of draws the first online rows make "
                                     "up (--init_online_fraction)",
                                     interval(0, 1, False, False))
  ratio_lr: float = knob(3e-4, "density-ratio network learning rate (--weight_net_lr)",
                         at_least(0))
  ratio_batch_size: int = knob(256, "rows of each density-ratio batch, online and offline "
                               "(--weight_net_batch_size)", at_least(1))
  max_rows: int = knob(3_000_000, "priority table rows (>= dataset rows + online_steps): the "
                       "paper's 3M buffer", at_least(1))

  def capacity_errors(self, dataset_rows: int, online_rows: int) -> list[str]:
    """Whether the table holds `dataset_rows` (the largest dataset of the program) and
    `online_rows` (online_steps) positions."""
    if dataset_rows + max(online_rows, 1) <= math.prod(table_shape(self.max_rows)):
      return []
    return [f"dataset ({dataset_rows} rows) plus online rows ({online_rows}) exceed "
            f"off2on_max_rows={self.max_rows}; raise it to at least {dataset_rows + online_rows}"]


@flax.struct.dataclass
class Off2OnState:
  agent: TrainState          # GCQL's: actor, N critics, temperature
  ratio: Any                 # density-ratio network w(s, a)
  ratio_opt: Any
  priorities: jnp.ndarray    # [K, b] per position of (dataset ++ online rows)
  block_sums: jnp.ndarray    # [K]
  max_priority: jnp.ndarray  # () priority of online rows entering the table
  num_rows: jnp.ndarray      # () int32: positions below max(D, num_rows) can be drawn


@dataclasses.dataclass(frozen=True)
class Off2OnLearner(AgentBase):
  """Off2On for S seeds: GCQL's `agent` plus the density ratio and the priority table."""
  agent: GCQLLearner = dataclasses.field(init=False)
  section = Off2OnConfig

  def __post_init__(self):
    # Every seed is in the same phase (DeviceReplay appends T rows to each), so the CQL penalty
    # runs for none or all of them: only blocks of 0 and S seeds are compiled.
    object.__setattr__(self, "agent", GCQLLearner(self.config, self.obs_dim, self.act_dim,
                                                  self.num_seeds, capacities=(0, self.num_seeds)))

  @property
  def actor(self):
    return self.agent.actor

  @property
  def sampler(self) -> Sampler:
    return self.sample

  def policy_params(self, state: Off2OnState):
    return state.agent.actor

  @property
  def ratio_net(self) -> MLP:
    return MLP(tuple(self.config.hidden_dims), 1, self.dtype)

  def _ratio_optimizer(self):
    return optax.adam(self.rule.ratio_lr)

  def init(self, key) -> Off2OnState:
    """S independent agents from `key` (seed s uses fold_in(key, s) of each part's key)."""
    k_agent, k_ratio = jax.random.split(key)
    return Off2OnState(agent=self.agent.init(k_agent),
                       **init_seeds(self._init_ratio_one, k_ratio, self.num_seeds))

  def _init_ratio_one(self, key) -> dict:
    params = self.ratio_net.init(key, jnp.zeros((1, self.obs_dim + self.act_dim)))["params"]
    last = f"Dense_{len(self.config.hidden_dims)}"
    params = {**params, last: {**params[last], "bias": jnp.ones_like(params[last]["bias"])}}
    num_blocks, block = table_shape(self.rule.max_rows)
    return dict(ratio=params, ratio_opt=self._ratio_optimizer().init(params),
                priorities=jnp.ones((num_blocks, block), jnp.float32),
                block_sums=jnp.full((num_blocks,), float(block), jnp.float32),
                max_priority=jnp.ones((), jnp.float32), num_rows=jnp.zeros((), jnp.int32))

  def _ratio(self, params, obs, actions):
    x = jnp.concatenate([obs, actions], axis=-1)
    return jax.nn.relu(self.ratio_net.apply({"params": params}, x)[..., 0])

  def _ratio_loss(self, params, online_obs, online_actions, offline_obs, offline_actions):
    w_online = self._ratio(params, online_obs, online_actions)
    w_offline = self._ratio(params, offline_obs, offline_actions)
    return density_ratio_loss(w_offline, w_online), (w_online, w_offline)

  # ---- the sampling rule (a `Sampler`, instead of OORB's) -------------------------------------
  def sample(self, state: Off2OnState, replay, keys, replay_config):
    """Per seed: the RL batch (by priority over the drawable rows: uniform over the dataset until
    online rows enter), the density-ratio batches, W, and the fraction of online rows drawn."""
    d_max, max_online = replay.max_dataset_size, replay.online["rewards"].shape[1]
    if d_max == 0:
      raise ValueError("off2on needs an offline dataset (its density ratio is online vs offline)")
    errors = self.rule.capacity_errors(d_max, max_online)
    if errors:
      raise ValueError(errors[0])
    batch_size, ratio_batch = replay_config.batch_size, self.rule.ratio_batch_size

    def one(online_s, n, start, d, priorities, block_sums, num_rows, key, own):
      c = dataclasses.replace(replay_config, **own)  # this learner's W where it is per learner
      k_rl, k_online, k_offline = jax.random.split(key, 3)
      limit = jnp.maximum(num_rows, d)
      positions = sample_proportional(priorities, block_sums, limit, k_rl, batch_size)
      rows = lambda p: rows_at(replay.dataset, online_s, p, d, start)
      online = rows(d + uniform_positions(k_online, ratio_batch, n))
      offline = rows(uniform_positions(k_offline, ratio_batch, d))
      batch = dict(rows(positions), positions=positions,
                   ratio_online_observations=online["observations"],
                   ratio_online_actions=online["actions"],
                   ratio_offline_observations=offline["observations"],
                   ratio_offline_actions=offline["actions"])
      w = jnp.where(n > 0, c.weight_online, c.weight_offline)
      return batch, w.astype(jnp.float32), jnp.mean((positions >= d).astype(jnp.float32))

    batch, weights, online_fraction = jax.vmap(one)(
        replay.online, replay.num_online, replay.dataset_start, replay.dataset_size,
        state.priorities, state.block_sums, state.num_rows, keys, per_learner(replay_config))
    total = replay.dataset_size + replay.num_online
    return dict(batch, num_rows=total, dataset_size=replay.dataset_size), weights, online_fraction

  # ---- one update of all seeds --------------------------------------------------------------
  def step(self, state: Off2OnState, batch, weights, keys):
    """GCQL's update with the sampled W, then the balanced-replay part (`_replay_update`).
    batch: `sample`'s output."""
    agent, metrics = self.agent.step(state.agent, {k: batch[k] for k in FIELDS}, weights, keys)
    state, replay_metrics = self._replay_update(state, batch)
    return state.replace(agent=agent), dict(metrics, **replay_metrics)

  def _replay_update(self, state: Off2OnState, batch):
    """For fine-tuning seeds: one density-ratio update, the priorities of the sampled rows (from the
    network before that update, as in Off2On) and the entry of up to B new online rows."""
    fine_tuning = batch["num_rows"] > batch["dataset_size"]
    grad_fn = jax.vmap(jax.value_and_grad(self._ratio_loss, has_aux=True))
    (ratio_loss, (w_online, w_offline)), grads = grad_fn(
        state.ratio, batch["ratio_online_observations"], batch["ratio_online_actions"],
        batch["ratio_offline_observations"], batch["ratio_offline_actions"])
    updates, ratio_opt = jax.vmap(self._ratio_optimizer().update)(grads, state.ratio_opt)
    ratio = select_seeds(fine_tuning, optax.apply_updates(state.ratio, updates), state.ratio)
    ratio_opt = select_seeds(fine_tuning, ratio_opt, state.ratio_opt)

    w = jax.vmap(self._ratio)(state.ratio, batch["observations"], batch["actions"])
    new = jax.vmap(ratio_priorities, in_axes=(0, 0, None))(w, w_offline, self.rule.temperature)
    count = batch["positions"].shape[-1]
    entering, max_priority, num_rows = jax.vmap(
        lambda *a: entering_rows(*a, count, self.rule.init_online_fraction))(
            state.max_priority, state.num_rows, batch["num_rows"], batch["dataset_size"])
    sampled = jnp.where(fine_tuning[:, None], batch["positions"], NO_POSITION)
    values = jnp.concatenate([new, jnp.broadcast_to(max_priority[:, None], entering.shape)], -1)
    priorities, block_sums = jax.vmap(write_priorities)(
        state.priorities, state.block_sums, jnp.concatenate([sampled, entering], -1), values)
    max_priority = jnp.where(fine_tuning, jnp.maximum(max_priority, new.max(-1)), max_priority)

    new_state = state.replace(ratio=ratio, ratio_opt=ratio_opt, priorities=priorities,
                              block_sums=block_sums, max_priority=max_priority, num_rows=num_rows)
    metrics = dict(ratio_loss=jnp.where(fine_tuning, ratio_loss, 0.0), w_online=w_online.mean(-1),
                   w_offline=w_offline.mean(-1), max_priority=max_priority)
    return new_state, metrics
