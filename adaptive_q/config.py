"""Configuration: three small frozen dataclasses, one preset per method, two profiles.

Names follow the paper (section 5.1, Algorithm 1). Where the paper leaves a value open, the
default says where it comes from (BUILD.md "Hyper-parameters" has every method's full table):
  hidden_dims (256, 256)  REDQ's and SAC's critic/actor size (the paper "follows the baselines").
  cql_alpha 10.0          the CQL(H) weight in the CQL authors' code units (min_q_weight: the
                          Bellman term is plain squared error, losses.ensemble_bellman_loss); 10 is
                          one of the two values their README gives for Gym MuJoCo (5 or 10,
                          Lagrange off) and CORL's for all 15 D4RL MuJoCo configs. CQL(H) with
                          importance sampling, 10 random + 10 pi(s) + 10 pi(s') actions. One weight
                          for GCQL, CQL, the ablations and Off2On's pre-training.
  actor_lr 1e-4           original CQL's policy learning rate for MuJoCo; critics 3e-4 (REDQ/CQL).
  init_temperature 1.0    SAC / REDQ (log alpha = 0); target entropy -|A| (SAC, CQL).
  t_start 5000            T_s of Algorithm 1: the online buffer is sampled only once it holds more
                          than this; 5K is the warm-up size REDQ and RLPD use before learning from
                          fresh data ("many updates on very little data cause bias accumulation").
  backup_entropy True     the SAC entropy term in the Bellman target (REDQ; the brief's eq. 4).
  log_std_min -5          the CQL code's policy (rlkit policies.py LOG_SIG_MIN); REDQ uses -20.
  actor_after_critic_update True   Algorithm 1 updates Q (line 23), then pi (line 24).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Optional, Sequence

from adaptive_q.envs.tasks import ENVS, TASKS


@dataclasses.dataclass(frozen=True)
class AgentConfig:
  """The learner: networks, losses and optimisers."""
  learner: str = "gcql"          # which update rule (adaptive_q.agents.LEARNERS)
  hidden_dims: Sequence[int] = (256, 256)
  num_critics: int = 5           # N, the ensemble size
  num_target_critics: int = 2    # M, the random subset whose min forms the target (eq. 4)
  discount: float = 0.99
  tau: float = 0.005             # Polyak rate of the target critics
  actor_lr: float = 1e-4
  critic_lr: float = 3e-4
  alpha_lr: float = 3e-4
  init_temperature: float = 1.0
  target_entropy: Optional[float] = None  # None: -act_dim
  backup_entropy: bool = True
  log_std_min: float = -5.0      # actor's log-std floor (CQL code's policy; REDQ, CORL: -20)
  actor_after_critic_update: bool = True  # actor step on this update's new critics (Algorithm 1
                                          # lines 23-24); False: on the ones before (REDQ, CQL)
  policy_update_delay: int = 1   # actor and temperature move on every k-th update only (REDQ: 20)
  cql_alpha: float = 10.0        # eq. 3's alpha in CQL-code units (min_q_weight; no 1/2)
  cql_num_actions: int = 10      # per source: random, pi(s), pi(s')
  cql_temperature: float = 1.0
  batch_size: int = 256
  compute_dtype: str = "float32"  # matmul dtype: float32 | bfloat16
  cql_policy_eval_start: int = 0  # `cql`: the actor clones the data while update t (1-based) < this
  td3bc_alpha: float = 2.5       # TD3+BC paper and code: lambda = alpha / mean|Q|
  td3bc_policy_noise: float = 0.2  # TD3 / TD3+BC code: std of the target policy smoothing noise
  td3bc_noise_clip: float = 0.5  # TD3 / TD3+BC code: clip of that noise
  td3bc_policy_freq: int = 2     # TD3 / TD3+BC code: one actor and target update per 2 updates
  td3bc_exploration_noise: float = 0.1  # TD3 / TD3+BC code (expl_noise): collection noise std
  awac_lambda: float = 1.0       # CORL algorithms/finetune/awac.py (awac_lambda)
  awac_exp_adv_max: float = 100.0  # CORL finetune/awac.py (exp_adv_max): clip of exp(A / lambda)
  off2on_temperature: float = 5.0  # Off2On examples/ours.py --temperature: priority w^(1/T)
  off2on_init_online_fraction: float = 0.5  # Off2On examples/ours.py --init_online_fraction
  off2on_ratio_lr: float = 3e-4  # Off2On examples/ours.py --weight_net_lr
  off2on_ratio_batch_size: int = 256  # Off2On examples/ours.py --weight_net_batch_size
  off2on_max_rows: int = 3_000_000  # priority table rows (>= D + online steps): the paper's 3M buffer


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
  """OORB (section 4.3): the online FIFO and the offline buffer, and W of eq. 6."""
  online_capacity: int = 20_000
  offline_capacity: int = 3_000_000
  online_prob: float = 0.5       # p: probability a batch comes from the online buffer
  t_start: int = 5_000           # T_s: the online buffer is used once it holds more than this
  weight_online: float = 0.0     # W for batches from the online buffer (greedy)
  weight_offline: float = 1.0    # W for batches from the offline buffer (conservative)
  use_dataset: bool = True       # False: learn online from scratch (the offline buffer starts empty)


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
  """Algorithm 1's schedule."""
  t_initial: int = 100_000       # offline updates before any interaction
  t_online: int = 1_000          # T_on: env steps per iteration
  t_offline: int = 10_000        # T_off: updates per iteration
  online_steps: int = 90_000     # interaction budget
  eval_episodes: int = 10
  updates_per_call: int = 10_000  # updates fused into one compiled call (a divisor of the above)
  random_steps: int = 0          # REDQ's start_steps: env steps of uniform actions before the policy
                                 # acts; no iteration trains until more online steps than this are
                                 # stored (a multiple of t_online)


@dataclasses.dataclass(frozen=True)
class Config:
  task: str
  algo: str
  agent: AgentConfig = AgentConfig()
  replay: ReplayConfig = ReplayConfig()
  schedule: ScheduleConfig = ScheduleConfig()
  seed: int = 0
  num_seeds: int = 1

  @property
  def env_name(self) -> str:
    return self.task.split("_", 1)[0]

  @property
  def dataset_kind(self) -> str:
    return self.task.split("_", 1)[1]


# Each method is a configuration of one loop over an update rule (sections 5.2-5.3); BUILD.md
# "Hyper-parameters" gives every value with its source.
ALGOS = {
    "gcql": {},
    # CQL as its authors' D4RL MuJoCo code runs it (adaptive_q.agents.cql), offline buffer only.
    "cql": dict(agent=dict(learner="cql", num_critics=2, hidden_dims=(256, 256, 256),
                           backup_entropy=False, alpha_lr=1e-4, actor_after_critic_update=False,
                           cql_policy_eval_start=40_000),
                replay=dict(online_prob=0.0)),
    "redq": dict(replay=dict(online_prob=0.0, weight_offline=0.0)),
    "gcql_we": dict(agent=dict(num_critics=2)),
    "gcql_wo": dict(replay=dict(online_prob=0.0)),
    "gcql_wg": dict(replay=dict(weight_online=1.0)),
    "gcql_wc": dict(replay=dict(weight_offline=0.0)),
    # Baselines (adaptive_q.agents). TD3+BC with one buffer (W = 1), and TD3BCGC (Appendix D)
    # with OORB; its p = 0.1 is the third-party APL re-implementation's (notes/anchors_o2o.md).
    "td3bc": dict(agent=dict(learner="td3bc", num_critics=2, actor_lr=3e-4),
                  replay=dict(online_prob=0.0)),
    "td3bc_gc": dict(agent=dict(learner="td3bc", num_critics=2, actor_lr=3e-4),
                     replay=dict(online_prob=0.1)),
    "awac": dict(agent=dict(learner="awac", num_critics=2, actor_lr=3e-4,
                            hidden_dims=(256, 256, 256)),  # CORL finetune/awac.py: 3 x 256
                 replay=dict(online_prob=0.0)),
    # Off2On fine-tunes at UTD 1 (1K updates per 1K env steps; its SAC lr 3e-4).
    "off2on": dict(agent=dict(learner="off2on", actor_lr=3e-4), replay=dict(online_prob=0.0),
                   schedule=dict(t_offline=1_000, updates_per_call=100)),
    # Appendix F: official REDQ (redq/algos/redq_sac.py) from scratch with no dataset: N=10, M=2,
    # lr 3e-4, UTD 20 (20K updates per t_online = 1K steps), policy delay 20, 5K uniform-action
    # steps before updates start, log-std floor -20, actor on the pre-update critics; target
    # entropy "mbpo" per env (ENV_PRESETS).
    "redq_online": dict(agent=dict(num_critics=10, actor_lr=3e-4, log_std_min=-20.0,
                                   actor_after_critic_update=False, policy_update_delay=20),
                        replay=dict(online_prob=0.0, weight_offline=0.0, use_dataset=False),
                        schedule=dict(t_initial=0, t_offline=20_000, random_steps=5_000)),
}

# Per-environment values of a method's preset: REDQ's target_entropy='mbpo' (adaptive_q.envs.tasks).
ENV_PRESETS = {"redq_online": {env: dict(agent=dict(target_entropy=row.redq_target_entropy))
                               for env, row in ENVS.items()}}

PROFILES = {
    "paper": {},
    # Small enough for a 2-core CPU in a few minutes; same code path.
    "quick": dict(
        agent=dict(hidden_dims=(64, 64), batch_size=64, cql_num_actions=4),
        replay=dict(online_capacity=1_000, t_start=200),
        schedule=dict(t_initial=300, t_online=200, t_offline=200, online_steps=600,
                      eval_episodes=2, updates_per_call=100)),
}
# A profile's values for one method, over the method's preset: the quick profile keeps cql's and
# awac's depth, cql's BC warm start (40% of T_initial, as 40K of 100K), redq_online's UTD 20 over
# its T_on = 200 and a warm-up of one iteration.
PROFILE_PRESETS = {"quick": {
    "cql": dict(agent=dict(hidden_dims=(64, 64, 64), cql_policy_eval_start=120)),
    "awac": dict(agent=dict(hidden_dims=(64, 64, 64))),
    "redq_online": dict(schedule=dict(t_offline=4_000, random_steps=200))}}

SECTIONS = {"agent": AgentConfig, "replay": ReplayConfig, "schedule": ScheduleConfig}


def _apply(section, overrides: dict):
  unknown = set(overrides) - {f.name for f in dataclasses.fields(section)}
  if unknown:
    raise ValueError(f"unknown {type(section).__name__} field(s) {sorted(unknown)}")
  return dataclasses.replace(section, **overrides)


def make_config(task: str, algo: str = "gcql", profile: str = "paper", seed: int = 0,
                num_seeds: int = 1, overrides: Optional[dict] = None) -> Config:
  """The preset for (task, algo, profile) with `overrides` {section: {field: value}} on top."""
  for name, value, valid in (("task", task, tuple(TASKS)), ("algo", algo, tuple(ALGOS)),
                             ("profile", profile, tuple(PROFILES))):
    if value not in valid:
      raise ValueError(f"unknown {name} {value!r}; choose one of: {', '.join(valid)}")
  sections = {k: cls() for k, cls in SECTIONS.items()}
  # A method's preset comes after the profile: its schedule (e.g. redq_online's UTD 20) wins.
  env = task.split("_", 1)[0]
  for layer in (PROFILES[profile], ALGOS[algo], ENV_PRESETS.get(algo, {}).get(env, {}),
                PROFILE_PRESETS.get(profile, {}).get(algo, {}), overrides or {}):
    for key, values in layer.items():
      if key not in sections:
        raise ValueError(f"unknown config section {key!r}; sections are {sorted(SECTIONS)}")
      sections[key] = _apply(sections[key], values)
  config = Config(task=task, algo=algo, seed=seed, num_seeds=num_seeds, **sections)
  validate(config)
  return config


def validate(config: Config) -> None:
  """Rejects inconsistent values before any heavy work, naming the flag and the fix."""
  a, r, s = config.agent, config.replay, config.schedule
  not_finite = [f"{f.name}={getattr(c, f.name)}" for c in (a, r, s) for f in dataclasses.fields(c)
                if isinstance(getattr(c, f.name), float) and not math.isfinite(getattr(c, f.name))]
  if not_finite:
    raise ValueError(f"invalid config: {', '.join(not_finite)} must be finite")
  checks = [
      (a.cql_alpha >= 0, f"cql_alpha={a.cql_alpha} must be >= 0 (0 turns the penalty off)"),
      (a.awac_lambda > 0 and a.off2on_temperature > 0,
       f"awac_lambda={a.awac_lambda} and off2on_temperature={a.off2on_temperature} must be > 0"),
      (0.0 <= r.online_prob <= 1.0, f"online_prob={r.online_prob} must be in [0, 1]"),
      (a.num_critics >= 1, f"num_critics={a.num_critics} must be >= 1"),
      (1 <= a.num_target_critics <= a.num_critics,
       f"num_target_critics={a.num_target_critics} must be in [1, num_critics={a.num_critics}]"),
      (0.0 < a.discount < 1.0, f"discount={a.discount} must be in (0, 1)"),
      (0.0 < a.tau <= 1.0, f"tau={a.tau} must be in (0, 1]"),
      (a.batch_size >= 1, f"batch_size={a.batch_size} must be >= 1"),
      (a.compute_dtype in ("float32", "bfloat16"),
       f"compute_dtype={a.compute_dtype!r} must be float32 or bfloat16"),
      (s.t_online <= r.online_capacity,
       f"t_online={s.t_online} exceeds online_capacity={r.online_capacity}: one chunk would "
       "overwrite itself; raise online_capacity or lower t_online"),
      (s.t_online >= 1 and s.online_steps >= 0 and s.online_steps % s.t_online == 0,
       f"online_steps={s.online_steps} must be a non-negative multiple of t_online={s.t_online}"),
      (s.updates_per_call >= 1 and s.t_initial % s.updates_per_call == 0
       and s.t_offline % s.updates_per_call == 0,
       f"updates_per_call={s.updates_per_call} must divide t_initial={s.t_initial} and "
       f"t_offline={s.t_offline}"),
      (s.eval_episodes >= 1, f"eval_episodes={s.eval_episodes} must be >= 1"),
      (r.use_dataset or s.t_initial == 0,
       f"use_dataset=False leaves nothing to pre-train on: set t_initial=0 (got {s.t_initial})"),
      (config.num_seeds >= 1, f"num_seeds={config.num_seeds} must be >= 1"),
      (config.seed >= 0, f"seed={config.seed} must be >= 0"),
      (s.t_initial >= 0 and s.t_offline >= 0,
       f"t_initial={s.t_initial} and t_offline={s.t_offline} must be >= 0"),
      (r.online_capacity >= 1 and r.offline_capacity >= 1,
       f"online_capacity={r.online_capacity} and offline_capacity={r.offline_capacity} must be "
       ">= 1"),
      (r.t_start >= 0, f"t_start={r.t_start} must be >= 0"),
      (r.weight_online >= 0 and r.weight_offline >= 0,
       f"weight_online={r.weight_online} and weight_offline={r.weight_offline} must be >= 0"),
      (min(a.actor_lr, a.critic_lr, a.alpha_lr) >= 0,
       f"actor_lr={a.actor_lr}, critic_lr={a.critic_lr} and alpha_lr={a.alpha_lr} must be >= 0"),
      (a.init_temperature > 0, f"init_temperature={a.init_temperature} must be > 0"),
      (a.cql_num_actions >= 1 and a.cql_temperature > 0,
       f"cql_num_actions={a.cql_num_actions} must be >= 1 and cql_temperature="
       f"{a.cql_temperature} > 0"),
      (all(h >= 1 for h in a.hidden_dims), f"hidden_dims={list(a.hidden_dims)} must all be >= 1"),
      (a.log_std_min < 2.0, f"log_std_min={a.log_std_min} must be below the log-std ceiling 2"),
      (a.policy_update_delay >= 1, f"policy_update_delay={a.policy_update_delay} must be >= 1"),
      (a.cql_policy_eval_start >= 0,
       f"cql_policy_eval_start={a.cql_policy_eval_start} must be >= 0"),
      (s.random_steps >= 0 and s.random_steps % s.t_online == 0,
       f"random_steps={s.random_steps} must be a non-negative multiple of t_online={s.t_online}"),
  ]
  errors = [msg for ok, msg in checks if not ok]
  if errors:
    raise ValueError("invalid config: " + "; ".join(errors))


def to_dict(config: Config) -> dict:
  return dataclasses.asdict(config)
