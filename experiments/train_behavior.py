"""Trains a SAC behaviour agent online from scratch; saves the medium (and expert) snapshots.

D4RL's recipe (notes/formats_envs.md §1.5): SAC (rlkit) from scratch; the "medium" policy is an
early-stopped snapshot (~1/3 of expert return), medium-replay is that run's whole replay buffer
at the snapshot, and "expert" is the fully trained policy. Here SAC is our own Learner + Trainer
configured as SAC (N = M = 2 critics, W = 0, no online/offline split, lr 3e-4 everywhere,
UTD 1: 1K updates per 1K env steps, batch 256, learned temperature) on an empty dataset.

  python -m experiments.train_behavior --env=hopper            # medium + medium-replay
  python -m experiments.train_behavior --env=walker2d --expert # then on to expert level

Artifacts (adaptive_q/data/policies/ by default, see adaptive_q.data.behavior):
  <env>_medium.npz / .json, <env>_medium_replay.hdf5, and with --expert <env>_expert.npz / .json.
Run log (experiments/results/behavior/<env>_s<seed>/): config.json, metrics.jsonl (one record
per evaluation), summary.json (the targets; `saved`: the snapshots saved; `reached`: whether each
level's saved snapshot has a tested return, the one its rule compares, of at least the target).

The run is `Trainer.run` with the snapshot rule (`SnapshotRule`) as its boundary hook and no
per-iteration evaluation of its own. Resumable: every --checkpoint_every env steps and when it
stops (budget, --max_wall_minutes, or the medium snapshot without --expert) the rule writes the
Trainer's checkpoint (adaptive_q/checkpoint.py: learner state, key, online rows, exact collector
MuJoCo state and RNGs) to runs/behavior/<env>_s<seed>/iter_* (git-ignored), with the recorded
buffer (the backend's collector state) and the rule's own state (snapshots taken, best so far,
records written); re-running the same command with --resume continues it, e.g. with more
--max_wall_minutes, or with --expert to go on from the medium snapshot to expert level. A fresh
start on a folder with checkpoints needs --overwrite.

Schedule per iteration: collect 1K env steps with the current stochastic policy (the first with
the untrained one, as rlkit's SAC: no uniform warm-up), then 1K updates; every --eval_every
steps, --eval_episodes deterministic episodes of the actor that collected the last 1K steps.
The target test uses that evaluation's mean return, or with --medium_rule=stochastic (the
default) the stochastic policy's.
"""
from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import time

import numpy as np
from absl import app, flags

_ENV = flags.DEFINE_enum("env", None, ["hopper", "walker2d", "halfcheetah"], "Environment.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the SAC run (network init, env resets, noise).")
_MEDIUM_FRACTION = flags.DEFINE_float(
    "medium_fraction", 1 / 3, "Medium target = this fraction of D4RL's expert reference return "
    "(REF_MAX_SCORE: hopper 3234.3, walker2d 4592.3, halfcheetah 12135).")
_MEDIUM_RULE = flags.DEFINE_enum(
    "medium_rule", "stochastic", ["stochastic", "deterministic"], "Which evaluation must reach "
    "the medium target: the stochastic policy the datasets are sampled from (D4RL's reading, "
    "adaptive_q/data/policies/README.md) or its deterministic tanh(mean).")
_EXPERT = flags.DEFINE_bool("expert", False, "After the medium snapshot, train on to "
                            "--expert_fraction of the expert reference or --max_steps.")
_EXPERT_FRACTION = flags.DEFINE_float("expert_fraction", 1.0, "Expert target fraction.")
_MAX_STEPS = flags.DEFINE_integer("max_steps", 1_000_000, "Env-step budget of the run.")
_EVAL_EVERY = flags.DEFINE_integer("eval_every", 5_000, "Env steps between evaluations "
                                   "(a multiple of 1000).")
_EXPERT_EVAL_EVERY = flags.DEFINE_integer("expert_eval_every", 10_000, "Env steps between "
                                          "evaluations once the medium snapshot is taken.")
_EVAL_EPISODES = flags.DEFINE_integer("eval_episodes", 10, "Episodes per evaluation.")
_HIDDEN = flags.DEFINE_list("hidden_dims", ["256", "256"], "Actor and critic hidden widths.")
_POLICY_DIR = flags.DEFINE_string("policy_dir", None, "Where the artifacts go (default "
                                  "adaptive_q/data/policies).")
_WORKDIR = flags.DEFINE_string("workdir", None, "Run log directory (default "
                               "experiments/results/behavior/<env>_s<seed>).")
_MAX_MINUTES = flags.DEFINE_float("max_wall_minutes", None, "Stop (as at the step budget) after "
                                  "this many minutes of this session; the best actor so far is "
                                  "in the workdir and the checkpoint allows --resume.")
_CHECKPOINT_DIR = flags.DEFINE_string(
    "checkpoint_dir", None, "Where the resumable checkpoints go (default runs/behavior/"
    "<env>_s<seed>, git-ignored: the last two, each holding the whole replay buffer "
    "uncompressed twice, as the Trainer's online rows and as the recorded D4RL buffer).")
_CHECKPOINT_EVERY = flags.DEFINE_integer("checkpoint_every", 20_000, "Env steps between "
                                         "checkpoints (one is also written when the run stops).")
_RESUME = flags.DEFINE_bool("resume", False, "Continue the run from its checkpoint (same flags; "
                            "--max_steps / --max_wall_minutes may be raised).")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing artifacts of this env (and "
                               "start over, deleting the checkpoints, unless --resume).")

T_ONLINE = 1_000


def behaviour_config(env: str, seed: int, max_steps: int, hidden_dims=(256, 256),
                     eval_episodes: int = 10):
  """Config of the SAC behaviour agent: the GCQL learner with N = M = 2 and W = 0 (SAC's
  clipped double Q), p = 0 (one buffer holding every transition), UTD 1."""
  from adaptive_q.config import make_config
  return make_config(f"{env}_random", "gcql", seed=seed, overrides=dict(
      agent=dict(num_critics=2, num_target_critics=2, actor_lr=3e-4, critic_lr=3e-4,
                 alpha_lr=3e-4, hidden_dims=tuple(hidden_dims)),
      replay=dict(online_prob=0.0, weight_offline=0.0, weight_online=0.0,
                  offline_capacity=max(max_steps, 1), online_capacity=T_ONLINE),
      schedule=dict(t_initial=0, t_online=T_ONLINE, t_offline=T_ONLINE, online_steps=max_steps,
                    eval_episodes=eval_episodes, updates_per_call=T_ONLINE)))


class RecordingBackend:
  """An EnvBackend wrapper that keeps every collected transition in D4RL form, with the MuJoCo
  state before each step (infos/qpos, infos/qvel) and the action's log prob. Its collector state
  for checkpoints is the inner backend's plus that recording (`recording/<key>` arrays)."""

  def __init__(self, inner):
    import gymnasium
    self.inner, self.spec, self.kind = inner, inner.spec, inner.kind
    self.chunks: list[dict] = []

    class StateRecorder(gymnasium.Wrapper):
      def __init__(self, env):
        super().__init__(env)
        self.qpos, self.qvel = [], []

      def step(self, action):
        data = self.env.unwrapped.data
        self.qpos.append(data.qpos.astype(np.float32))
        self.qvel.append(data.qvel.astype(np.float32))
        return self.env.step(action)

    self._wrapper = StateRecorder

  def init_collectors(self, num_seeds, seed):
    c = self.inner.init_collectors(num_seeds, seed)
    c.envs.envs = [self._wrapper(e) for e in c.envs.envs]
    return c

  def collect(self, policy, params, collectors, num_steps):
    from adaptive_q.data.behavior import LogProbPolicy
    recorder = LogProbPolicy(policy)
    transitions, collectors, info = self.inner.collect(recorder, params, collectors, num_steps)
    env = collectors.envs.envs[0]  # seed 0 (the behaviour run has one seed)
    chunk = {k: transitions[k][0].copy() for k in ("observations", "actions", "rewards",
                                                   "next_observations")}
    chunk["terminals"] = transitions["terminals"][0] != 0
    chunk["timeouts"] = transitions["timeouts"][0] != 0
    chunk["infos/qpos"], chunk["infos/qvel"] = np.stack(env.qpos), np.stack(env.qvel)
    chunk["infos/action_log_probs"] = np.concatenate([lp[0] for lp in recorder.log_probs])
    env.qpos, env.qvel = [], []
    self.chunks.append(chunk)
    return transitions, collectors, info

  def evaluate(self, policy, params, num_episodes, seed):
    return self.inner.evaluate(policy, params, num_episodes, seed)

  def buffer(self) -> dict:
    """Every transition collected so far, in order (D4RL keys)."""
    return {k: np.concatenate([c[k] for c in self.chunks]) for k in self.chunks[0]}

  def save_collectors(self, collectors):
    arrays, meta = self.inner.save_collectors(collectors)
    recording = {f"recording/{k}": v for k, v in self.buffer().items()} if self.chunks else {}
    return {**arrays, **recording}, meta

  def restore_collectors(self, collectors, arrays, meta, source: str):
    """The inner backend's collectors, and the recording, as `save_collectors` saved them."""
    recording = {k[len("recording/"):]: v for k, v in arrays.items() if k.startswith("recording/")}
    self.chunks = [recording] if recording else []
    return self.inner.restore_collectors(collectors, arrays, meta, source)


def _versions() -> dict:
  import gymnasium
  import jax
  import mujoco
  return {"jax": jax.__version__, "gymnasium": gymnasium.__version__, "mujoco": mujoco.__version__,
          "numpy": np.__version__, "python": platform.python_version(),
          "devices": [str(d) for d in jax.devices()], "host": platform.node()}


class StopRun(Exception):
  """The snapshot rule ended the run at an iteration boundary, after its checkpoint."""


class SnapshotRule:
  """A behaviour run's rule at each iteration boundary of `Trainer.run` (its `boundary` hook).

  At the boundary after iteration k's training, when an evaluation is due (every --eval_every env
  steps; every --expert_eval_every once the medium snapshot is taken; at the budget's end), it
  evaluates the actor that collected iteration k's steps (trained through iteration k - 1, so the
  medium-replay buffer dumped with it holds the steps it has seen plus its own 1000), records
  that with iteration k's training metrics and episodes, and applies the snapshot rule: the
  medium snapshot and its replay buffer once the --medium_rule evaluation reaches the target;
  with --expert, the best evaluation after it, until the expert target. It checkpoints (the
  Trainer's checkpoint, plus this rule's state) every --checkpoint_every env steps, at the end,
  and when it stops the run (StopRun): at the medium snapshot without --expert, at the expert
  target, or past --max_wall_minutes.
  """

  def __init__(self, trainer, backend, records, checkpoints, targets: dict, command: str,
               commit: str):
    self.trainer, self.backend, self.records = trainer, backend, records
    self.checkpoints, self.targets, self.command = checkpoints, targets, command
    self.commit = commit  # of the code this process runs: read at its start, not at a snapshot
    self.env_name, self.seed = backend.spec.name, trainer.config.seed
    self.saved, self.best, self.best_any, self.written = {}, None, None, []
    self.resumed_at = None  # the iteration of the checkpoint resumed from: its boundary ran
    self.previous = None    # the actor of the previous boundary: it collected the last iteration
    self.start = self.session_start = self.last_eval_time = time.time()
    self.last_eval_steps = self.last_checkpoint = 0

  def restore(self, ckpt) -> None:
    """The trainer and this rule as `_checkpoint` saved them in `ckpt`."""
    from adaptive_q import checkpoint
    self.trainer.restore(ckpt)
    state = ckpt.meta["snapshot_rule"]
    self.saved, self.best_any = state["saved"], state["best_any"]
    self.written = ckpt.meta["records"]
    if state["best_record"] is not None:
      template = self.trainer.learner.policy_params(self.trainer.state)
      params = checkpoint.tree_from_arrays("best", template, ckpt.arrays, ckpt.path)
      self.best = (params, state["best_record"])
    self.resumed_at = ckpt.iteration
    self.start = time.time() - ckpt.meta["wall_time"]  # wall_time counts the earlier sessions
    self.last_eval_steps = self.last_checkpoint = self.trainer.env_steps

  def __call__(self, trainer, host_state, elapsed) -> None:
    i, final, stop = trainer.iteration, trainer.iteration == trainer.num_iterations, False
    if i not in (0, self.resumed_at) and self._evaluation_due():
      stop = self._evaluate(self.previous)
    self.previous = trainer.learner.policy_params(host_state)
    due = trainer.env_steps - self.last_checkpoint >= _CHECKPOINT_EVERY.value
    if i != self.resumed_at and (stop or final or due):
      self._checkpoint(host_state)
    if stop:
      raise StopRun()

  def _evaluation_due(self) -> bool:
    every = _EXPERT_EVAL_EVERY.value if "medium" in self.saved else _EVAL_EVERY.value
    steps = self.trainer.env_steps
    return steps % every == 0 or steps >= self.trainer.config.schedule.online_steps

  def _eval_stats(self, params, iteration, deterministic=True):
    if deterministic:
      r = self.trainer.evaluate(params, iteration)[0]
    else:  # the stochastic policy the datasets are sampled from
      r = self.backend.inner.evaluate(_Stochastic(self.trainer.learner.actor), params,
                                      self.trainer.config.schedule.eval_episodes,
                                      self.seed * 100_003 + iteration + 7_919)[0]
    return float(np.mean(r)), float(np.std(r)), [float(x) for x in r]

  def _evaluate(self, actor_host) -> bool:
    """Records the evaluation of `actor_host` and applies the snapshot rule; True: stop."""
    from adaptive_q import data
    from adaptive_q.data import behavior
    trainer, env_name, i = self.trainer, self.env_name, self.trainer.iteration
    mean, std, returns = self._eval_stats(actor_host, i)
    stochastic = None  # the data-collecting policy's evaluation, where the medium rule needs it
    if "medium" not in self.saved and _MEDIUM_RULE.value == "stochastic":
      stochastic = self._eval_stats(actor_host, i, deterministic=False)
    medium_test = mean if stochastic is None else stochastic[0]  # what the rule compares
    training = trainer.training_record
    now = time.time()
    record = {"iteration": i, "env_steps": trainer.env_steps,
              "updates": trainer.updates - trainer.config.schedule.t_offline,
              "wall_time": round(now - self.start, 2),
              "sec_per_10k_steps": round((now - self.last_eval_time)
                                         / (trainer.env_steps - self.last_eval_steps) * 1e4, 1),
              "eval_return_mean": mean, "eval_return_std": std, "eval_returns": returns,
              **({} if stochastic is None else {"stochastic_eval_return_mean": stochastic[0]}),
              "normalized_score": float(data.normalized_score(env_name, mean)),
              "train_episode_returns": training["train_episode_returns"][0],
              **{k: float(np.mean(v)) for k, v in training.items()
                 if k in ("critic_loss", "actor_loss", "alpha", "q_mean", "entropy")}}
    self.last_eval_time, self.last_eval_steps = now, trainer.env_steps
    self.records.append(record)
    self.written.append(record)
    print(f"{env_name} steps {trainer.env_steps:>7d}  eval {mean:7.1f} +- {std:6.1f}  "
          f"alpha {record['alpha']:.3f}  q {record['q_mean']:.1f}  "
          f"{record['sec_per_10k_steps']:.0f} s/10K  ({record['wall_time']:.0f} s)", flush=True)
    if self.best_any is None or mean > self.best_any:
      self.best_any = mean
      behavior.save_policy(env_name, "best", _one_seed(actor_host),
                           {"env_steps": trainer.env_steps, "eval_return_mean": mean,
                            "eval_return_std": std, "command": self.command},
                           self.records.workdir)
    out_of_time = (_MAX_MINUTES.value is not None
                   and now - self.session_start > 60 * _MAX_MINUTES.value)
    if "medium" not in self.saved and medium_test >= self.targets["medium"]:
      self.saved["medium"] = self._snapshot("medium", actor_host, record, stochastic)
      self._save_replay(record)
      if not _EXPERT.value:
        return True
    if _EXPERT.value and "medium" in self.saved:
      if self.best is None or mean > self.best[1]["eval_return_mean"]:
        self.best = (actor_host, record)
      if mean >= self.targets["expert"]:
        return True
    if out_of_time:
      print(f"stopping: --max_wall_minutes={_MAX_MINUTES.value} reached", flush=True)
    return out_of_time

  def _snapshot(self, level, params, record, stochastic=None):
    """Saves `level`'s policy; `stochastic`: its stochastic evaluation if already run."""
    from adaptive_q import data
    from adaptive_q.data import behavior
    from adaptive_q.envs.tasks import ENVS
    from adaptive_q.networks import LOG_STD_MAX
    env_name, spec, actor = self.env_name, self.backend.spec, self.trainer.learner.actor
    config = self.trainer.config
    mean_s, std_s, _ = stochastic or self._eval_stats(params, record["iteration"], False)
    meta = {"env_id": ENVS[env_name].gym_id, "seed": self.seed, "env_steps": record["env_steps"],
            "updates": record["updates"], "wall_time_s": record["wall_time"],
            "eval_return_mean": record["eval_return_mean"], "eval_return_std": record["eval_return_std"],
            "eval_returns": record["eval_returns"], "eval_episodes": config.schedule.eval_episodes,
            "eval_policy": "deterministic tanh(mean)",
            "stochastic_eval_return_mean": mean_s, "stochastic_eval_return_std": std_s,
            "normalized_eval_return": float(data.normalized_score(env_name, record["eval_return_mean"])),
            "target_return": self.targets[level], "hidden_dims": list(config.agent.hidden_dims),
            **({"medium_rule": _MEDIUM_RULE.value} if level == "medium" else {}),
            "obs_dim": spec.obs_dim, "act_dim": spec.act_dim,
            "log_std_bounds": [actor.log_std_min, LOG_STD_MAX],
            "algorithm": "SAC (adaptive_q Learner: num_critics=2, num_target_critics=2, W=0, UTD 1)",
            "config": self.records.read_config()["config"], "command": self.command,
            "commit": self.commit, "versions": _versions()}
    npz, js = behavior.save_policy(env_name, level, _one_seed(params), meta, _policy_dir())
    print(f"saved {level}: {npz} ({os.path.getsize(npz) / 1e3:.0f} KB), {js}; "
          f"stochastic eval {mean_s:.1f} +- {std_s:.1f}", flush=True)
    return meta

  def _save_replay(self, record) -> None:
    """The medium-replay buffer: every transition collected up to the medium snapshot."""
    from adaptive_q.data import behavior
    from adaptive_q.envs.tasks import ENVS
    buf = self.backend.buffer()
    path = behavior.write_replay_buffer(
        behavior.replay_path(self.env_name, _policy_dir()), self.env_name, buf,
        {"env_id": ENVS[self.env_name].gym_id, "seed": self.seed,
         "env_steps": self.trainer.env_steps, "policy_env_steps": record["env_steps"],
         "command": self.command,
         "note": "the SAC replay buffer at the medium snapshot (D4RL convert_buffer.py)"})
    print(f"saved medium_replay: {path} ({len(buf['rewards'])} rows, "
          f"{os.path.getsize(path) / 1e6:.1f} MB)", flush=True)

  def _checkpoint(self, host_state) -> None:
    """The Trainer's checkpoint of this boundary, with this rule's state (the expert candidate's
    parameters as `best*` arrays)."""
    from adaptive_q import checkpoint
    arrays, meta = self.trainer.snapshot(host_state)
    if self.best is not None:
      arrays.update(checkpoint.tree_to_arrays("best", self.best[0]))
    state = {"saved": self.saved, "best_any": self.best_any,
             "best_record": None if self.best is None else self.best[1]}
    self.checkpoints.save(self.trainer.iteration, arrays,
                          {**meta, "records": self.written, "wall_time": time.time() - self.start,
                           "snapshot_rule": state})
    self.last_checkpoint = self.trainer.env_steps

  def finish(self, levels: list) -> None:
    """The expert snapshot (with --expert), summary.json; exit status 2 without a medium one.

    An expert snapshot is saved whether or not it reached the expert target (the best one of the
    run), so summary.json's `reached` compares each saved snapshot's tested return with its
    target (_tested_return) and `saved` lists the snapshots."""
    if _EXPERT.value and self.best is not None:
      self.saved["expert"] = self._snapshot("expert", *self.best)
    summary = {"env": self.env_name, "seed": self.seed, "env_steps": self.trainer.env_steps,
               "wall_time_s": round(time.time() - self.start, 1), "targets": self.targets,
               "reached": {lv: lv in self.saved
                           and _tested_return(lv, self.saved[lv]) >= self.targets[lv]
                           for lv in levels},
               "saved": [lv for lv in levels if lv in self.saved],
               "snapshots": {lv: {k: m[k] for k in ("env_steps", "eval_return_mean",
                                                    "eval_return_std",
                                                    "stochastic_eval_return_mean")}
                             for lv, m in self.saved.items()}}
    self.records.write_summary(summary)
    print(json.dumps(summary, indent=2), flush=True)
    if "medium" not in self.saved:
      print(f"medium target {self.targets['medium']:.0f} not reached in {self.trainer.env_steps} "
            "steps", flush=True)
      sys.exit(2)


def _tested_return(level: str, meta: dict) -> float:
  """The return of a saved snapshot that the rule compares with its level's target: the
  stochastic policy's for a medium snapshot taken under --medium_rule=stochastic, else (expert,
  or a medium one under the deterministic rule or from before --medium_rule, which tested
  tanh(mean)) the deterministic evaluation's."""
  if level == "medium" and meta.get("medium_rule", "deterministic") == "stochastic":
    return meta["stochastic_eval_return_mean"]
  return meta["eval_return_mean"]


def _one_seed(params):
  """Seed 0's parameters of a seed-stacked (S = 1) pytree, as NumPy."""
  import jax
  return jax.tree.map(lambda x: np.asarray(x[0]), params)


def _policy_dir() -> str:
  from adaptive_q.data import behavior
  return _POLICY_DIR.value or str(behavior.POLICY_DIR)


def main(argv):
  del argv
  from adaptive_q import data, envs
  from adaptive_q.checkpoint import Checkpointer
  from adaptive_q.config import to_dict
  from adaptive_q.data import behavior
  from adaptive_q.loop import Trainer
  from adaptive_q.records import RunRecords
  from adaptive_q.runner import git_commit

  env_name, seed = _ENV.value, _SEED.value
  if (_EVAL_EVERY.value % T_ONLINE or _EXPERT_EVAL_EVERY.value % T_ONLINE
      or _MAX_STEPS.value % T_ONLINE):
    raise app.UsageError(f"--eval_every, --expert_eval_every and --max_steps must be multiples "
                         f"of {T_ONLINE}.")
  workdir = _WORKDIR.value or os.path.join("experiments", "results", "behavior", f"{env_name}_s{seed}")
  levels = ["medium"] + (["expert"] if _EXPERT.value else [])
  existing = [p for lv in levels for p in behavior.policy_paths(env_name, lv, _policy_dir())
              if p.exists()] + [p for p in [behavior.replay_path(env_name, _policy_dir())]
                                if p.exists()]
  if existing and not (_OVERWRITE.value or _RESUME.value):
    raise app.UsageError(f"{', '.join(map(str, existing))} exist; pass --overwrite to replace.")
  checkpoint_dir = _CHECKPOINT_DIR.value or os.path.join("runs", "behavior", f"{env_name}_s{seed}")
  checkpoints = _checkpoints(Checkpointer(checkpoint_dir))

  hidden = tuple(int(h) for h in _HIDDEN.value)
  config = behaviour_config(env_name, seed, _MAX_STEPS.value, hidden, _EVAL_EPISODES.value)
  ref = data.reference_scores(env_name)[1]
  targets = {"medium": _MEDIUM_FRACTION.value * ref, "expert": _EXPERT_FRACTION.value * ref}
  command = "python -m experiments.train_behavior " + " ".join(shlex.quote(a) for a in sys.argv[1:])
  records = RunRecords(workdir)
  commit = git_commit()  # once: HEAD may move while a run of hours trains
  records.write_config({"config": to_dict(config), "targets": targets, "command": command,
                        "commit": commit, **_versions()})

  backend = RecordingBackend(envs.make(env_name, backend="gymnasium"))
  spec = backend.spec
  empty = {"observations": np.zeros((0, spec.obs_dim), np.float32),
           "actions": np.zeros((0, spec.act_dim), np.float32),
           "rewards": np.zeros((0,), np.float32),
           "next_observations": np.zeros((0, spec.obs_dim), np.float32),
           "terminals": np.zeros((0,), np.float32)}
  trainer = Trainer(config, backend, empty, lambda r: data.normalized_score(env_name, r))
  rule = SnapshotRule(trainer, backend, records, checkpoints, targets, command, commit)
  if _RESUME.value:
    rule.restore(checkpoints.load_latest(warn=lambda msg: print(msg, file=sys.stderr, flush=True)))
    records.start_metrics(rule.written)
    print(f"resumed from {checkpoint_dir} at {trainer.env_steps} env steps", flush=True)
  else:
    records.start_metrics()
  try:
    trainer.run(None, rule)  # no evaluation per iteration: the rule evaluates when it is due
  except StopRun:
    pass
  rule.finish(levels)


def _checkpoints(checkpoints):
  """`checkpoints`, checked against --resume / --overwrite (and cleared to start over)."""
  directory, found = checkpoints.directory, checkpoints.iterations()
  if _RESUME.value and not found:
    if os.path.exists(os.path.join(directory, "checkpoint.pkl")):
      raise app.UsageError(f"--resume: {directory}/checkpoint.pkl is the pickle checkpoint of "
                           "train_behavior before issue 17, which this version does not read; "
                           "resume it with the commit that wrote it (its run's config.json names "
                           "it), or start over without --resume.")
    raise app.UsageError(f"--resume: no checkpoint in {directory}.")
  if found and not _RESUME.value:
    if not _OVERWRITE.value:
      raise app.UsageError(f"{directory} holds checkpoints of a behaviour run; pass --resume to "
                           "continue it or --overwrite to start over.")
    checkpoints.clear()
  return checkpoints


class _Stochastic:
  """The actor's stochastic actions in a deterministic-evaluation call."""

  def __init__(self, actor):
    self.actor = actor

  def act_numpy(self, params, obs, rng, deterministic):
    return self.actor.act_numpy(params, obs, rng, False)

  def act_jax(self, params, obs, key, deterministic):
    return self.actor.act_jax(params, obs, key, False)


if __name__ == "__main__":
  flags.mark_flag_as_required("env")
  app.run(main)
