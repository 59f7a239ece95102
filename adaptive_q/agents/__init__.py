"""Update rules (learners), each one file, registered by the name `AgentConfig.learner` uses.

  gcql    GCQL (REDQ ensemble + CQL(H) weighted by W); REDQ and the ablations are presets of it
  cql     CQL as its authors' D4RL MuJoCo code runs it
  td3bc   TD3+BC and TD3BCGC (Appendix D)
  awac    AWAC, offline then online
  off2on  Off2On's balanced replay over GCQL
The contract the loop relies on is `base.Learner`; `base.AgentBase` holds the shared
construction and `base.AgentConfig` the shared knobs; a rule's own knobs are the section its file
declares (`AgentBase.section`, held in `AgentConfig.rule`). A new rule is one file here plus a
line in `LEARNERS`.

The public API: `init_fn, update_fn = make_update_fn(config)` (one agent) and
`make_update_many_fn(config, num_seeds)` (S seeds, K updates fused under `lax.scan`).
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp

from adaptive_q.agents.awac import AWACLearner
from adaptive_q.agents.base import AgentConfig, Learner, seed_keys
from adaptive_q.agents.cql import CQLLearner
from adaptive_q.agents.gcql import GCQLLearner, TrainState
from adaptive_q.agents.off2on import Off2OnLearner
from adaptive_q.agents.td3bc import TD3BCLearner
from adaptive_q.envs.tasks import ENVS
from adaptive_q.knobs import value_errors
from adaptive_q.replay import FIELDS

__all__ = ["LEARNERS", "AgentConfig", "Learner", "TrainState", "capacity_errors", "check_batch",
           "learner_class", "make_learner", "make_update_fn", "make_update_many_fn", "rule_errors",
           "rule_flag", "seed_keys"]

LEARNERS = {"gcql": GCQLLearner, "cql": CQLLearner, "td3bc": TD3BCLearner, "awac": AWACLearner,
            "off2on": Off2OnLearner}


def learner_class(name: str) -> type:
  """The learner registered as `name`; ValueError naming the choices for another name."""
  if name not in LEARNERS:
    raise ValueError(f"unknown learner {name!r}; choose one of: {', '.join(LEARNERS)}")
  return LEARNERS[name]


def rule_flag(learner: str, field: str) -> str:
  """The flag (and pre-issue-17 AgentConfig field) of a rule's knob: td3bc, alpha -> td3bc_alpha;
  a trailing underscore (a Python keyword's escape: awac's lambda_) is dropped."""
  return f"{learner}_{field.rstrip('_')}"


def rule_errors(config: AgentConfig) -> list[str]:
  """What is wrong with `config.rule` for `config.learner`: another rule's section, or knobs
  outside the allowed values their fields declare (adaptive_q.knobs), named by flag."""
  section, rule = learner_class(config.learner).section, config.rule
  if rule is None:
    return []
  if section is None or not isinstance(rule, section):
    wanted = f"its section {section.__name__}" if section else "no section (agent.rule = None)"
    return [f"agent.rule is a {type(rule).__name__}, but learner {config.learner!r} takes {wanted}"]
  values = {rule_flag(config.learner, f.name): (getattr(rule, f.name), f.metadata.get("allowed"))
            for f in dataclasses.fields(rule)}
  return list(value_errors(values).values())


def capacity_errors(config: AgentConfig, dataset_rows: int, online_rows: int) -> list[str]:
  """What the learner cannot hold of a program whose largest dataset has `dataset_rows` rows
  and whose learners append `online_rows` each (Off2On's priority table); known once the
  datasets are loaded, checked before a run writes anything."""
  check = getattr(config.rule, "capacity_errors", None)
  return check(dataset_rows, online_rows) if check else []


def make_learner(config: AgentConfig, obs_dim: int, act_dim: int, num_seeds: int = 1) -> Learner:
  """The learner `config.learner` names, for `num_seeds` seeds."""
  cls, errors = learner_class(config.learner), rule_errors(config)
  if errors:
    raise ValueError("invalid config: " + "; ".join(errors))
  return cls(config, obs_dim, act_dim, num_seeds)


def _agent_config(config) -> AgentConfig:
  """The AgentConfig of a full Config (adaptive_q.config: it has `.agent`) or an AgentConfig."""
  return config if isinstance(config, AgentConfig) else config.agent


def _dims(config, obs_dim, act_dim):
  if obs_dim is None or act_dim is None:
    if isinstance(config, AgentConfig):
      raise ValueError("pass obs_dim and act_dim with an AgentConfig (or pass a full Config)")
    row = ENVS[config.env_name]
    obs_dim, act_dim = row.obs_dim, row.act_dim
  return obs_dim, act_dim


def check_batch(batch) -> dict:
  """`batch` with the keys an update needs; our dataset loaders' `terminals` is taken as
  `dones`. ValueError naming the expected keys when one is missing."""
  if "dones" not in batch and "terminals" in batch:
    batch = {**batch, "dones": batch["terminals"]}
  missing = [k for k in FIELDS if k not in batch]
  if missing:
    raise ValueError(f"the batch has no {', '.join(map(repr, missing))}; an update needs "
                     f"{', '.join(FIELDS)} ('terminals', as adaptive_q.data's loaders name "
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
