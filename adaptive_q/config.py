"""Configuration: a run's sections, one preset per method, two profiles.

A `Config` holds three sections, each declared where it is consumed: `AgentConfig`
(adaptive_q/agents/base.py: what the update rules share, plus `rule`, the learner's own section
that its file declares, e.g. agents/td3bc.py's `TD3BCConfig`), `ReplayConfig`
(adaptive_q/replay/device.py: OORB's buffers, W and the batch size the sampler draws) and
`ScheduleConfig` (below: Algorithm 1's schedule). Flags name a rule's knob `<learner>_<field>`
(`rule_flag`: --td3bc_alpha is agent.rule.alpha of learner td3bc).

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
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from adaptive_q.agents import LEARNERS, AgentConfig, learner_class, rule_errors, rule_flag
from adaptive_q.envs.tasks import ENVS, TASKS
from adaptive_q.knobs import at_least, knob, show, value_errors
from adaptive_q.replay import ReplayConfig


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
  """Algorithm 1's schedule."""
  t_initial: int = knob(100_000, "T_initial: offline updates before any interaction",
                        at_least(0))
  t_online: int = knob(1_000, "T_on: env steps per iteration", at_least(1))
  t_offline: int = knob(10_000, "T_off: updates per iteration", at_least(0))
  online_steps: int = knob(90_000, "interaction budget: env steps in all (a multiple of "
                           "t_online)", at_least(0))
  eval_episodes: int = knob(10, "evaluation episodes per seed after each iteration", at_least(1))
  updates_per_call: int = knob(10_000, "updates fused into one compiled call (divides t_initial "
                               "and t_offline; speed only)", at_least(1))
  random_steps: int = knob(0, "REDQ's start_steps: env steps of uniform actions before the "
                           "policy acts; no iteration trains until more online steps than this "
                           "are stored (a multiple of t_online)", at_least(0))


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
                           rule=dict(policy_eval_start=40_000)),
                replay=dict(online_prob=0.0)),
    "redq": dict(replay=dict(online_prob=0.0, weight_offline=0.0)),
    "gcql_we": dict(agent=dict(num_critics=2)),
    "gcql_wo": dict(replay=dict(online_prob=0.0)),
    "gcql_wg": dict(replay=dict(weight_online=1.0)),
    "gcql_wc": dict(replay=dict(weight_offline=0.0)),
    # Appendix C: GCQL without the greedy scheme (W = 1, as gcql_wg) and without the two-level
    # buffer (every batch from the offline buffer, as gcql_wo): the same draws as gcql_wo.
    "gcql_wgo": dict(replay=dict(online_prob=0.0, weight_online=1.0)),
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
        agent=dict(hidden_dims=(64, 64), cql_num_actions=4),
        replay=dict(batch_size=64, online_capacity=1_000, t_start=200),
        schedule=dict(t_initial=300, t_online=200, t_offline=200, online_steps=600,
                      eval_episodes=2, updates_per_call=100)),
}
# A profile's values for one method, over the method's preset: the quick profile keeps cql's and
# awac's depth, cql's BC warm start (40% of T_initial, as 40K of 100K), redq_online's UTD 20 over
# its T_on = 200 and a warm-up of one iteration.
PROFILE_PRESETS = {"quick": {
    "cql": dict(agent=dict(hidden_dims=(64, 64, 64), rule=dict(policy_eval_start=120))),
    "awac": dict(agent=dict(hidden_dims=(64, 64, 64))),
    "redq_online": dict(schedule=dict(t_offline=4_000, random_steps=200))}}

# Rows of the datasets a profile generates (random, medium, expert, and each part of
# medium_expert; medium_replay is the shipped buffer): the quick profile's 100K are built in
# seconds, not minutes, and cached under their own name (<task>-n100000-v0aq.hdf5).
PROFILE_TRANSITIONS = {"paper": None, "quick": 100_000}  # None: adaptive_q.data's default 1M


def dataset_transitions(task: str, profile: str) -> Optional[int]:
  """The num_transitions of the dataset `task` reads at `profile` (None: the default file)."""
  return None if TASKS[task][1] == "medium_replay" else PROFILE_TRANSITIONS[profile]


SECTIONS = {"agent": AgentConfig, "replay": ReplayConfig, "schedule": ScheduleConfig}


@dataclasses.dataclass(frozen=True)
class ConfigFlag:
  """A config field as experiments.run's flags and campaigns' overrides name it."""
  path: tuple[str, ...]          # ("agent", "hidden_dims"), ("agent", "rule", "alpha"), ...
  section: type                  # the dataclass that declares it
  field: dataclasses.Field
  learner: Optional[str] = None  # for a learner's own knob: that learner


def _config_flags() -> dict[str, ConfigFlag]:
  """Every section field by its name (but agent.rule), and every learner's own knob by
  `rule_flag`."""
  out = {f.name: ConfigFlag((name, f.name), cls, f) for name, cls in SECTIONS.items()
         for f in dataclasses.fields(cls) if f.name != "rule"}
  for learner, cls in LEARNERS.items():
    for f in dataclasses.fields(cls.section) if cls.section else ():
      out[rule_flag(learner, f.name)] = ConfigFlag(("agent", "rule", f.name), cls.section, f,
                                                   learner)
  return out


CONFIG_FLAGS = _config_flags()


def flag_overrides(values: Mapping[str, Any]) -> dict:
  """make_config's overrides {section: {field: value}} for values by flag name."""
  out = {}
  for name, value in values.items():
    *parents, field = CONFIG_FLAGS[name].path
    node = out
    for key in parents:
      node = node.setdefault(key, {})
    node[field] = value
  return out


def preset_learner(algo: str) -> str:
  """The learner (update rule) the preset of method `algo` runs."""
  return ALGOS[algo].get("agent", {}).get("learner", AgentConfig.learner)


def _merge(layers) -> dict[str, dict]:
  """{section: {field: value}} of the layers, later layers winning field by field (also inside
  agent.rule, a dict of the rule's fields)."""
  merged = {name: {} for name in SECTIONS}
  for layer in layers:
    for name, values in layer.items():
      if name not in SECTIONS:
        raise ValueError(f"unknown config section {name!r}; sections are {sorted(SECTIONS)}")
      rule = {**merged[name].get("rule", {}), **values.get("rule", {})}
      merged[name].update(values)
      if rule:
        merged[name]["rule"] = rule
  return merged


def _build(cls, values: dict):
  unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
  if unknown:
    raise ValueError(f"unknown {cls.__name__} field(s) {sorted(unknown)}")
  return cls(**values)


def _agent(values: dict) -> AgentConfig:
  """The AgentConfig with its learner's section built from values['rule'] (None for a learner
  without one)."""
  rule = values.get("rule", {})
  agent = _build(AgentConfig, {k: v for k, v in values.items() if k != "rule"})
  section = learner_class(agent.learner).section
  if section is None:
    if rule:
      raise ValueError(f"learner {agent.learner!r} has no knobs of its own (agent.rule); got "
                       f"{sorted(rule)}")
    return agent
  return dataclasses.replace(agent, rule=_build(section, rule))


def make_config(task: str, algo: str = "gcql", profile: str = "paper", seed: int = 0,
                num_seeds: int = 1, overrides: Optional[dict] = None) -> Config:
  """The preset for (task, algo, profile) with `overrides` {section: {field: value}} on top;
  the learner's own knobs go in {"agent": {"rule": {field: value}}}."""
  for name, value, valid in (("task", task, tuple(TASKS)), ("algo", algo, tuple(ALGOS)),
                             ("profile", profile, tuple(PROFILES))):
    if value not in valid:
      raise ValueError(f"unknown {name} {value!r}; choose one of: {', '.join(valid)}")
  # A method's preset comes after the profile: its schedule (e.g. redq_online's UTD 20) wins.
  env = task.split("_", 1)[0]
  merged = _merge((PROFILES[profile], ALGOS[algo], ENV_PRESETS.get(algo, {}).get(env, {}),
                   PROFILE_PRESETS.get(profile, {}).get(algo, {}), overrides or {}))
  config = Config(task=task, algo=algo, seed=seed, num_seeds=num_seeds,
                  agent=_agent(merged["agent"]), replay=_build(ReplayConfig, merged["replay"]),
                  schedule=_build(ScheduleConfig, merged["schedule"]))
  validate(config)
  return config


RUN_VALUES = {"seed": at_least(0), "num_seeds": at_least(1)}  # Config's own, beside its sections

# Checks between values: (the values each reads, whether it holds, its message). Each runs only
# when every value it reads passed its own check (knobs.value_errors), so none assumes another.
RELATIONS = (
    (("num_target_critics", "num_critics"), lambda v: v["num_target_critics"] <= v["num_critics"],
     "num_target_critics={num_target_critics} must be <= num_critics={num_critics}"),
    (("cql_kernel", "hidden_dims"), lambda v: v["cql_kernel"] != "pallas"
     or len(v["hidden_dims"]) == 2,
     "cql_kernel=pallas fuses critics of two hidden layers; hidden_dims={hidden_dims} has a "
     "different depth: use cql_kernel=xla"),
    (("t_online", "online_capacity"), lambda v: v["t_online"] <= v["online_capacity"],
     "t_online={t_online} exceeds online_capacity={online_capacity}: one chunk would overwrite "
     "itself; raise online_capacity or lower t_online"),
    (("online_steps", "t_online"), lambda v: v["online_steps"] % v["t_online"] == 0,
     "online_steps={online_steps} must be a multiple of t_online={t_online}"),
    (("random_steps", "t_online"), lambda v: v["random_steps"] % v["t_online"] == 0,
     "random_steps={random_steps} must be a multiple of t_online={t_online}"),
    (("updates_per_call", "t_initial", "t_offline"),
     lambda v: v["t_initial"] % v["updates_per_call"] == 0
     and v["t_offline"] % v["updates_per_call"] == 0,
     "updates_per_call={updates_per_call} must divide t_initial={t_initial} and "
     "t_offline={t_offline}"),
    (("use_dataset", "t_initial"), lambda v: v["use_dataset"] or v["t_initial"] == 0,
     "use_dataset=False leaves nothing to pre-train on: set t_initial=0 (got {t_initial})"),
    # The online buffer is sampled once it holds more than T_s rows; it holds online_steps at most.
    (("t_start", "online_steps", "online_prob"), lambda v: v["online_prob"] == 0
     or v["online_steps"] == 0 or v["t_start"] < v["online_steps"],
     "t_start={t_start} is not below online_steps={online_steps}: the online buffer "
     "(online_prob={online_prob}) would never be sampled; lower t_start, or set online_prob=0"),
    # An iteration trains once more online steps than random_steps are stored.
    (("random_steps", "online_steps"), lambda v: v["random_steps"] == 0
     or v["random_steps"] < v["online_steps"],
     "random_steps={random_steps} is not below online_steps={online_steps}: no iteration would "
     "train online; lower random_steps below online_steps"),
)

# The most device memory one seed's learner and replay may need (`device_bytes`): an H200's
# 141 GB, the largest device lent. A run estimated above it is refused before anything is written.
DEVICE_BYTES_LIMIT = 141e9


def _mlp_params(sizes) -> int:
  """Weights and biases of a dense net through layer sizes `sizes`."""
  return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))


def device_bytes(agent: AgentConfig, replay: ReplayConfig, obs_dim: int, act_dim: int) -> int:
  """A rough upper estimate of one seed's device memory (float32): params, targets and Adam's
  two moments of the critics (and the actor's params and moments); one update's activations and
  their gradients over its critic rows (a batch and its 3 x cql_num_actions CQL(H) rows); the
  offline and online buffers' rows. For refusing absurd sizes, not for planning."""
  hidden = list(agent.hidden_dims)
  critic = _mlp_params([obs_dim + act_dim] + hidden + [1])
  actor = _mlp_params([obs_dim] + hidden + [2 * act_dim])
  rows = replay.batch_size * (1 + 3 * agent.cql_num_actions)
  activations = 2 * rows * agent.num_critics * (sum(hidden) + obs_dim + act_dim)
  row_floats = 2 * obs_dim + act_dim + 2
  buffers = (replay.offline_capacity + replay.online_capacity) * row_floats
  return 4 * (4 * critic * agent.num_critics + 3 * actor + activations + buffers)


def memory_errors(config: Config) -> list[str]:
  """The one-line refusal of a run whose `device_bytes` estimate exceeds DEVICE_BYTES_LIMIT."""
  env = ENVS[config.env_name]
  need = device_bytes(config.agent, config.replay, env.obs_dim, env.act_dim)
  if need <= DEVICE_BYTES_LIMIT:
    return []
  a, r = config.agent, config.replay
  return [f"the run needs about {need / 1e9:.3g} GB of device memory per seed (hidden_dims="
          f"{show(a.hidden_dims)}, num_critics={a.num_critics}, batch_size={r.batch_size}, "
          f"cql_num_actions={a.cql_num_actions}, offline_capacity={r.offline_capacity}, "
          f"online_capacity={r.online_capacity}), above the largest device's "
          f"{DEVICE_BYTES_LIMIT / 1e9:.0f} GB: lower them"]


def flag_values(config: Config) -> dict[str, object]:
  """Every value of the agent, replay and schedule sections by its flag name (`rule_flag` for
  the learner's own knobs): how a campaign names the fields where two configs differ."""
  a, rule = config.agent, config.agent.rule
  out = {f.name: getattr(c, f.name) for c in (a, config.replay, config.schedule)
         for f in dataclasses.fields(c) if f.name != "rule"}
  if rule is not None:
    out.update({rule_flag(a.learner, f.name): getattr(rule, f.name)
                for f in dataclasses.fields(rule)})
  return out


def _allowed(config: Config) -> dict[str, tuple[Any, Any]]:
  """(value, knobs.Allowed or None) of every section field (but agent.rule) and of seed and
  num_seeds, by flag name."""
  out = {f.name: (getattr(c, f.name), f.metadata.get("allowed"))
         for c in (config.agent, config.replay, config.schedule)
         for f in dataclasses.fields(c) if f.name != "rule"}
  out.update({name: (getattr(config, name), allowed) for name, allowed in RUN_VALUES.items()})
  return out


def validate(config: Config) -> None:
  """Rejects inconsistent values before any heavy work, naming each one and the fix: every
  value against its own allowed values, then the RELATIONS among those that passed, then the
  learner's own knobs (agents.rule_errors); all errors in one ValueError."""
  values = _allowed(config)
  own = value_errors(values)
  good = {name: value for name, (value, _) in values.items() if name not in own}
  related = [message.format(**{n: show(good[n]).strip("'") for n in names})
             for names, holds, message in RELATIONS
             if all(n in good for n in names) and not holds(good)]
  errors = list(own.values()) + related + rule_errors(config.agent)
  if not errors:  # the estimate reads values that passed
    errors = memory_errors(config)
  if errors:
    raise ValueError("invalid config: " + "; ".join(errors))


PACK_FREE = ("task", "seed", "num_seeds", "algo")  # what runs packed into one program may differ in
# ... and these values, which a packed program holds per learner (an [S] array where its runs
# differ, loop.make_train_chunk; the constant it is alone): p and the W rule of OORB (the GCQL
# ablations, REDQ, TD3BC's p), the CQL weight. Each only selects or scales a number, so no shape,
# branch or draw depends on it. {field: its section}.
LEARNER_VALUES = {"online_prob": "replay", "weight_online": "replay", "weight_offline": "replay",
                  "cql_alpha": "agent"}


def _flat(tree: dict, prefix: str = "") -> dict:
  out = {}
  for k, v in tree.items():
    out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
  return out


def _shared(config: Config) -> dict:
  """The values every run of one program must share: all but PACK_FREE and LEARNER_VALUES (a
  learner without a section of its own has no agent.rule entries)."""
  per_learner = {f"{section}.{name}" for name, section in LEARNER_VALUES.items()}
  flat = _flat({k: v for k, v in to_dict(config).items() if k not in PACK_FREE})
  return {k: v for k, v in flat.items()
          if k not in per_learner and not (k == "agent.rule" and v is None)}


def check_packable(configs, names: Optional[Sequence[str]] = None) -> None:
  """Raises ValueError unless the runs of `configs` can share one compiled program: one env, and
  every value but task, seed, num_seeds, the preset's name (PACK_FREE) and the LEARNER_VALUES
  the same (the update rule, shapes, schedule: constants of the compiled update). `names`: each
  run's name in the message (experiments.run's --variant names; default: its algo)."""
  envs = sorted({c.env_name for c in configs})
  if len(envs) > 1:
    raise ValueError(f"runs packed into one program need one env, got {', '.join(envs)} (tasks "
                     f"{', '.join(c.task for c in configs)}); run each env on its own")
  names = list(names or [c.algo for c in configs])
  label = lambda k: (f"{configs[k].task} {names[k]}" if names[k] == configs[k].algo else
                     f"{configs[k].task} {names[k]} ({configs[k].algo})")
  first = _shared(configs[0])
  for k, c in enumerate(configs[1:], 1):
    other = _shared(c)
    keys = list(first) + [key for key in other if key not in first]
    differ = [f"{key}: {first.get(key, '<none>')!r} vs {other.get(key, '<none>')!r}"
              for key in keys if first.get(key, "<none>") != other.get(key, "<none>")]
    if differ:
      raise ValueError(f"{label(k)} cannot share a program with {label(0)}: they differ in "
                       f"{'; '.join(differ)}; packed runs differ only in task, seed, num_seeds "
                       f"and the per-learner values {', '.join(LEARNER_VALUES)}")


def preset_values(task: str, algo: str, profile: str) -> dict[str, Any]:
  """{flag: value} of the fields that method `algo`'s own preset layers set (ALGOS, ENV_PRESETS,
  PROFILE_PRESETS) at `task` and `profile`: what a config flag given for every run overrides."""
  learner = preset_learner(algo)
  layers = (ALGOS[algo], ENV_PRESETS.get(algo, {}).get(task.split("_", 1)[0], {}),
            PROFILE_PRESETS.get(profile, {}).get(algo, {}))
  out = {}
  for name, values in _merge(layers).items():
    for field, value in values.items():
      if field == "rule":
        out.update({rule_flag(learner, f): v for f, v in value.items()})
      elif field != "learner":
        out[field] = value
  return out


def learner_values(configs) -> dict[str, np.ndarray]:
  """{field: float32 [S]} of the LEARNER_VALUES in which the runs of `configs` differ, learner by
  learner (run r's value for each of its num_seeds learners, runs end to end); {} when they
  share every one (a run alone: its program holds them as constants, as before packing)."""
  out = {}
  for name, section in LEARNER_VALUES.items():
    values = [getattr(getattr(c, section), name) for c in configs]
    if len(set(values)) > 1:
      out[name] = np.repeat(np.asarray(values, np.float32), [c.num_seeds for c in configs])
  return out


def to_dict(config: Config) -> dict:
  return dataclasses.asdict(config)


# Fields added to a section after runs were written, with the value every such run ran with.
ADDED_FIELDS = {"agent": {"cql_kernel": "xla"}}


def upgrade_layout(config: dict) -> dict:
  """config.json's `config` entry in today's layout. Before the per-rule sections (issue 17),
  AgentConfig held `batch_size` and every rule's knobs flat (`td3bc_alpha`, `awac_lambda`, ...,
  named as their flags are today, `rule_flag`); such an entry gets `replay.batch_size`, its
  learner's knobs as `agent.rule` and the other rules' knobs dropped (they never acted on the
  run), so an old run directory resumes. A field of ADDED_FIELDS that an entry lacks gets the
  value its run ran with. Today's layout is returned unchanged."""
  config = {**config, **{name: {**added, **config.get(name, {})}
                         for name, added in ADDED_FIELDS.items()}}
  agent = dict(config.get("agent", {}))
  if "batch_size" not in agent:
    return config
  replay = {**config.get("replay", {}), "batch_size": agent.pop("batch_size")}
  knobs = {name: flag for name, flag in CONFIG_FLAGS.items() if flag.learner is not None}
  rule = {flag.path[-1]: agent.pop(name) for name, flag in knobs.items()
          if name in agent and flag.learner == agent.get("learner")}
  for name in set(knobs) & set(agent):
    del agent[name]
  has_section = agent.get("learner") in LEARNERS and LEARNERS[agent["learner"]].section
  return {**config, "agent": {**agent, "rule": rule if has_section else None}, "replay": replay}
