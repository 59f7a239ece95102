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
per evaluation), summary.json.

Resumable: every --checkpoint_every env steps and when it stops (budget, --max_wall_minutes, or
the medium snapshot without --expert) the run writes runs/behavior/<env>_s<seed>/checkpoint.pkl
(git-ignored; trainer state, exact collector MuJoCo state and RNGs, the whole buffer);
re-running the same command with --resume continues it, e.g. with more --max_wall_minutes, or
with --expert to go on from the medium snapshot to expert level.

Schedule per iteration: collect 1K env steps with the current stochastic policy (the first with
the untrained one, as rlkit's SAC: no uniform warm-up), then 1K updates; every --eval_every
steps, 10 deterministic episodes. The target test uses that evaluation's mean return.
"""
from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import time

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
    "checkpoint_dir", None, "Where the resumable checkpoint goes (default runs/behavior/"
    "<env>_s<seed>, git-ignored: it holds the whole replay buffer uncompressed).")
_CHECKPOINT_EVERY = flags.DEFINE_integer("checkpoint_every", 20_000, "Env steps between "
                                         "checkpoints (one is also written when the run stops).")
_RESUME = flags.DEFINE_bool("resume", False, "Continue the run from its checkpoint (same flags; "
                            "--max_steps / --max_wall_minutes may be raised).")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace existing artifacts of this env.")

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
  state before each step (infos/qpos, infos/qvel) and the action's log prob."""

  def __init__(self, inner):
    import gymnasium
    import numpy as np
    self.inner, self.spec, self._np = inner, inner.spec, np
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
    c.envs = [self._wrapper(e) for e in c.envs]
    return c

  def collect(self, policy, params, collectors, num_steps):
    from adaptive_q.data.behavior import LogProbPolicy
    np = self._np
    recorder = LogProbPolicy(policy)
    transitions, collectors, info = self.inner.collect(recorder, params, collectors, num_steps)
    env = collectors.envs[0]  # seed 0 (the behaviour run has one seed)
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
    return {k: self._np.concatenate([c[k] for c in self.chunks]) for k in self.chunks[0]}


def save_checkpoint(directory: str, trainer, backend, loop_state: dict) -> None:
  """Atomically writes trainer state, collector envs (adaptive_q.checkpoint's exact MuJoCo
  state), the recorded buffer and loop counters, as one pickle."""
  import pickle
  import jax
  import numpy as np
  from adaptive_q import checkpoint
  os.makedirs(directory, exist_ok=True)
  tmp = os.path.join(directory, f"checkpoint.tmp.{os.getpid()}")
  with open(tmp, "wb") as f:
    pickle.dump({"state": jax.device_get(trainer.state), "key": np.asarray(trainer.key),
                 "updates": trainer.updates, "env_steps": trainer.env_steps,
                 "collectors": checkpoint.collector_arrays(backend.inner, trainer.collectors),
                 "buffer": backend.buffer(), "loop": loop_state}, f, protocol=4)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, os.path.join(directory, "checkpoint.pkl"))


def load_checkpoint(directory: str, trainer, backend) -> dict:
  """Restores what save_checkpoint wrote into a freshly built trainer; returns the loop state."""
  import pickle
  import jax
  import jax.numpy as jnp
  from adaptive_q import checkpoint
  with open(os.path.join(directory, "checkpoint.pkl"), "rb") as f:
    ck = pickle.load(f)
  trainer.state = jax.tree.map(jnp.asarray, ck["state"])
  trainer.key = jnp.asarray(ck["key"])
  trainer.updates, trainer.env_steps = ck["updates"], ck["env_steps"]
  arrays, meta = ck["collectors"]
  trainer.collectors = checkpoint.restore_collectors(backend.inner, trainer.collectors, arrays,
                                                       meta, directory)
  buf = ck["buffer"]
  backend.chunks = [buf]
  rows = {"observations": buf["observations"], "actions": buf["actions"], "rewards": buf["rewards"],
          "next_observations": buf["next_observations"],
          "dones": buf["terminals"].astype("float32")}
  rows = {k: v[None] for k, v in rows.items()}  # [S = 1, T, ...]
  layout = getattr(trainer, "layout", None)  # adaptive_q.sharding, where the Trainer has one
  trainer.device_replay = (layout.add_rows(trainer.device_replay, rows) if layout is not None
                           else trainer.device_replay.add(rows))
  return ck["loop"]


def _versions() -> dict:
  import gymnasium
  import jax
  import mujoco
  import numpy
  return {"jax": jax.__version__, "gymnasium": gymnasium.__version__, "mujoco": mujoco.__version__,
          "numpy": numpy.__version__, "python": platform.python_version(),
          "devices": [str(d) for d in jax.devices()], "host": platform.node()}


def main(argv):
  del argv
  import jax
  import numpy as np
  from adaptive_q import data, envs
  from adaptive_q.data import behavior
  from adaptive_q.networks import LOG_STD_MAX
  from adaptive_q.envs.tasks import ENVS
  from adaptive_q.loop import Trainer
  from adaptive_q.records import RunRecords
  from adaptive_q.runner import git_commit

  env_name, seed = _ENV.value, _SEED.value
  if (_EVAL_EVERY.value % T_ONLINE or _EXPERT_EVAL_EVERY.value % T_ONLINE
      or _MAX_STEPS.value % T_ONLINE):
    raise app.UsageError(f"--eval_every, --expert_eval_every and --max_steps must be multiples "
                         f"of {T_ONLINE}.")
  policy_dir = _POLICY_DIR.value or str(behavior.POLICY_DIR)
  workdir = _WORKDIR.value or os.path.join("experiments", "results", "behavior", f"{env_name}_s{seed}")
  levels = ["medium"] + (["expert"] if _EXPERT.value else [])
  existing = [p for lv in levels for p in behavior.policy_paths(env_name, lv, policy_dir)
              if p.exists()] + [p for p in [behavior.replay_path(env_name, policy_dir)] if p.exists()]
  if existing and not (_OVERWRITE.value or _RESUME.value):
    raise app.UsageError(f"{', '.join(map(str, existing))} exist; pass --overwrite to replace.")

  hidden = tuple(int(h) for h in _HIDDEN.value)
  config = behaviour_config(env_name, seed, _MAX_STEPS.value, hidden, _EVAL_EPISODES.value)
  ref = data.reference_scores(env_name)[1]
  targets = {"medium": _MEDIUM_FRACTION.value * ref, "expert": _EXPERT_FRACTION.value * ref}
  command = "python -m experiments.train_behavior " + " ".join(shlex.quote(a) for a in sys.argv[1:])
  checkpoint_dir = _CHECKPOINT_DIR.value or os.path.join("runs", "behavior", f"{env_name}_s{seed}")
  resuming = _RESUME.value and os.path.exists(os.path.join(checkpoint_dir, "checkpoint.pkl"))
  if _RESUME.value and not resuming:
    raise app.UsageError(f"--resume: no checkpoint in {checkpoint_dir}.")
  records = RunRecords(workdir)
  records.write_config({"config": __import__("adaptive_q.config", fromlist=["to_dict"]).to_dict(config),
                        "targets": targets, "command": command, "commit": git_commit(),
                        **_versions()})

  backend = RecordingBackend(envs.make(env_name, backend="gymnasium"))
  spec = backend.spec
  empty = {"observations": np.zeros((0, spec.obs_dim), np.float32),
           "actions": np.zeros((0, spec.act_dim), np.float32),
           "rewards": np.zeros((0,), np.float32),
           "next_observations": np.zeros((0, spec.obs_dim), np.float32),
           "terminals": np.zeros((0,), np.float32)}
  trainer = Trainer(config, backend, empty, lambda r: data.normalized_score(env_name, r))
  actor = trainer.learner.actor

  def eval_stats(params, iteration, deterministic=True):
    if deterministic:
      r = trainer.evaluate(params, iteration)[0]
    else:  # the stochastic policy the datasets are sampled from
      r = backend.inner.evaluate(_Stochastic(actor), params, config.schedule.eval_episodes,
                                 seed * 100_003 + iteration + 7_919)[0]
    return float(np.mean(r)), float(np.std(r)), [float(x) for x in r]

  def snapshot(level, params, record, stochastic=None):
    """Saves `level`'s policy; `stochastic`: its stochastic evaluation if already run."""
    params_one = jax.tree.map(lambda x: np.asarray(x[0]), params)
    mean_s, std_s, _ = stochastic or eval_stats(params, record["iteration"], deterministic=False)
    meta = {"env_id": ENVS[env_name].gym_id, "seed": seed, "env_steps": record["env_steps"],
            "updates": record["updates"], "wall_time_s": record["wall_time"],
            "eval_return_mean": record["eval_return_mean"], "eval_return_std": record["eval_return_std"],
            "eval_returns": record["eval_returns"], "eval_episodes": config.schedule.eval_episodes,
            "eval_policy": "deterministic tanh(mean)",
            "stochastic_eval_return_mean": mean_s, "stochastic_eval_return_std": std_s,
            "normalized_eval_return": float(data.normalized_score(env_name, record["eval_return_mean"])),
            "target_return": targets[level], "hidden_dims": list(hidden),
            **({"medium_rule": _MEDIUM_RULE.value} if level == "medium" else {}),
            "obs_dim": spec.obs_dim, "act_dim": spec.act_dim,
            "log_std_bounds": [actor.log_std_min, LOG_STD_MAX],
            "algorithm": "SAC (adaptive_q Learner: num_critics=2, num_target_critics=2, W=0, UTD 1)",
            "config": records_config["config"], "command": command, "commit": git_commit(),
            "versions": _versions()}
    npz, js = behavior.save_policy(env_name, level, params_one, meta, policy_dir)
    print(f"saved {level}: {npz} ({os.path.getsize(npz) / 1e3:.0f} KB), {js}; "
          f"stochastic eval {mean_s:.1f} +- {std_s:.1f}", flush=True)
    return meta

  records_config = json.load(open(os.path.join(workdir, "config.json")))
  saved, best, best_any, iteration, elapsed = {}, None, None, 0, 0.0
  if resuming:
    loop = load_checkpoint(checkpoint_dir, trainer, backend)
    saved, best_any, iteration, elapsed = loop["saved"], loop["best_any"], loop["iteration"], loop["elapsed"]
    best = loop["best"]
    records.start_metrics(records.read_metrics()[:loop["num_records"]])
    print(f"resumed from {checkpoint_dir} at {trainer.env_steps} env steps", flush=True)
  else:
    records.start_metrics()
  start = time.time() - elapsed  # wall_time counts the earlier part of a resumed run
  session_start = last_eval_time = time.time()
  last_eval_steps = trainer.env_steps
  last_checkpoint = trainer.env_steps

  def checkpoint():
    save_checkpoint(checkpoint_dir, trainer, backend, {
        "saved": saved, "best": best, "best_any": best_any, "iteration": iteration,
        "elapsed": time.time() - start, "num_records": len(records.read_metrics())})

  while trainer.env_steps < config.schedule.online_steps:
    actor_host = jax.device_get(trainer.state.actor)  # waits for the previous chunk
    info = trainer.collect(actor_host)
    chunks = trainer.train(config.schedule.t_offline)
    iteration += 1
    every = _EXPERT_EVAL_EVERY.value if "medium" in saved else _EVAL_EVERY.value
    if trainer.env_steps % every and trainer.env_steps < config.schedule.online_steps:
      continue
    # Evaluate the actor that just collected (it has seen env_steps - 1000 steps); the buffer
    # dumped with it holds those steps plus its own 1000.
    mean, std, returns = eval_stats(actor_host, iteration)
    stochastic = None  # the data-collecting policy's evaluation, where the medium rule needs it
    if "medium" not in saved and _MEDIUM_RULE.value == "stochastic":
      stochastic = eval_stats(actor_host, iteration, deterministic=False)
    medium_test = mean if stochastic is None else stochastic[0]  # what the rule compares
    metrics = jax.device_get(chunks[-1])
    if not bool(np.all(metrics["finite"])):
      raise RuntimeError(f"non-finite losses at {trainer.env_steps} env steps")
    now = time.time()
    record = {"iteration": iteration, "env_steps": trainer.env_steps,
              "updates": trainer.updates - config.schedule.t_offline,
              "wall_time": round(now - start, 2),
              "sec_per_10k_steps": round((now - last_eval_time) / (trainer.env_steps - last_eval_steps) * 1e4, 1),
              "eval_return_mean": mean, "eval_return_std": std, "eval_returns": returns,
              **({} if stochastic is None else {"stochastic_eval_return_mean": stochastic[0]}),
              "normalized_score": float(data.normalized_score(env_name, mean)),
              "train_episode_returns": info["episode_returns"][0],
              **{k: float(np.asarray(v).mean()) for k, v in metrics.items()
                 if k in ("critic_loss", "actor_loss", "alpha", "q_mean", "entropy")}}
    last_eval_time, last_eval_steps = now, trainer.env_steps
    records.append(record)
    print(f"{env_name} steps {trainer.env_steps:>7d}  eval {mean:7.1f} +- {std:6.1f}  "
          f"alpha {record['alpha']:.3f}  q {record['q_mean']:.1f}  "
          f"{record['sec_per_10k_steps']:.0f} s/10K  ({record['wall_time']:.0f} s)", flush=True)
    if best_any is None or mean > best_any:
      best_any = mean
      behavior.save_policy(env_name, "best", jax.tree.map(lambda x: np.asarray(x[0]), actor_host),
                           {"env_steps": trainer.env_steps, "eval_return_mean": mean,
                            "eval_return_std": std, "command": command}, workdir)
    out_of_time = _MAX_MINUTES.value is not None and now - session_start > 60 * _MAX_MINUTES.value
    if "medium" not in saved and medium_test >= targets["medium"]:
      saved["medium"] = snapshot("medium", actor_host, record, stochastic)
      buf = backend.buffer()
      path = behavior.write_replay_buffer(
          behavior.replay_path(env_name, policy_dir), env_name, buf,
          {"env_id": ENVS[env_name].gym_id, "seed": seed, "env_steps": trainer.env_steps,
           "policy_env_steps": record["env_steps"], "command": command,
           "note": "the SAC replay buffer at the medium snapshot (D4RL convert_buffer.py)"})
      print(f"saved medium_replay: {path} ({len(buf['rewards'])} rows, "
            f"{os.path.getsize(path) / 1e6:.1f} MB)", flush=True)
      if not _EXPERT.value:
        break
    if _EXPERT.value and "medium" in saved:
      if best is None or mean > best[1]["eval_return_mean"]:
        best = (actor_host, record)
      if mean >= targets["expert"]:
        break
    if out_of_time:
      print(f"stopping: --max_wall_minutes={_MAX_MINUTES.value} reached", flush=True)
      break
    if trainer.env_steps - last_checkpoint >= _CHECKPOINT_EVERY.value:
      checkpoint()
      last_checkpoint = trainer.env_steps
  checkpoint()  # the run can go on with --resume (e.g. a larger --max_steps or on to --expert)
  if _EXPERT.value and best is not None:
    saved["expert"] = snapshot("expert", best[0], best[1])
  summary = {"env": env_name, "seed": seed, "env_steps": trainer.env_steps,
             "wall_time_s": round(time.time() - start, 1), "targets": targets,
             "reached": {lv: lv in saved for lv in levels},
             "snapshots": {lv: {k: m[k] for k in ("env_steps", "eval_return_mean", "eval_return_std",
                                                  "stochastic_eval_return_mean")}
                           for lv, m in saved.items()}}
  records.write_summary(summary)
  print(json.dumps(summary, indent=2), flush=True)
  if "medium" not in saved:
    print(f"medium target {targets['medium']:.0f} not reached in {trainer.env_steps} steps",
          flush=True)
    sys.exit(2)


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
