"""Algorithm 1 for S learners at once: pre-train, then {collect T_on, update T_off} to the budget.

The learners are one run's seeds, or the seeds of several runs of one env and update rule packed
into one compiled program (each run with its own dataset, keys, envs and records, and its own p,
W rule and CQL weight: `Trainer`).
The data path runs one way:
  datasets --> DeviceReplay (on the device once each, shared by the seeds of a run)
  per iteration: env.collect(actor) -> transitions -> DeviceReplay.add
                 (uniform actions instead while env_steps < random_steps; an iteration trains
                 only once more than random_steps online steps are stored: REDQ's warm-up)
                 train_chunk(state, DeviceReplay) : T_off updates in compiled scans, batches
                                                    sampled on the device
                 env.evaluate(actor) -> returns -> records
The evaluation of iteration i runs on the host while the device trains iteration i + 1.
So does the write of the checkpoint captured at the boundary. The training is dispatched from a
worker thread: on a GPU, a call of a program with device-side control flow (the scan's loop, the
CQL `lax.switch`) returns only when the device has run it, so a call from the loop's own thread
would leave the host and the device taking turns (lease_h200_2026-12-25_4581492's timing).
`Trainer.phase_s` says where the host's time went at the boundary reported last (`run` fills
it before each `report`; the runner writes it to timing.jsonl): wait_s blocked on the device's
training, boundary_s in the hook (a checkpoint's snapshot, the stop checks), collect_s the T_on
env steps and dispatch_s (the device idles in between), then checkpoint_s the hook's deferred
work (the checkpoint's write) and evaluate_s the evaluation (the device trains meanwhile: a
wait_s near 0 means the host, not the device, sets the pace).

Between the two sits an iteration boundary: iteration i is trained, its record not yet written
(its training metrics are summarised into `pending`, its evaluation is still to run). This is the
point `snapshot` captures and `restore` continues from (adaptive_q/checkpoint.py): resuming
there re-runs iteration i's evaluation and then exactly what an uninterrupted run does.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from typing import Any, Callable, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from adaptive_q.config import (LEARNER_VALUES, Config, ReplayConfig, check_packable,
                               learner_values)
from adaptive_q.agents import Learner, make_learner, seed_keys
from adaptive_q.replay import FIELDS, DeviceReplay, dataset_to_rows, transitions_to_rows
from adaptive_q.sharding import AXIS, SeedLayout


class TrainingDiverged(RuntimeError):
  """A loss or parameter became NaN/Inf."""


def learner_keys(keys, run_of, index_in_run):
  """Per-learner keys [S] of runs packed into one program: learner s gets
  fold_in(keys[run_of[s]], index_in_run[s]), the key `seed_keys` gives seed index_in_run[s] of
  run run_of[s] when that run is alone. keys [R, 2], one per run."""
  return jax.vmap(lambda r, i: jax.random.fold_in(keys[r], i))(run_of, index_in_run)


def with_learner_values(learner: Learner, replay_config: ReplayConfig, values: Mapping):
  """(learner, replay config) whose LEARNER_VALUES fields named in `values` hold those [S]
  arrays, one value per learner, instead of the program's constant (the samplers and updates
  read them per learner: replay.per_learner, GCQL's and CQL's W * cql_alpha * gap)."""
  def replaced(section, fields):
    own = {k: v for k, v in values.items() if LEARNER_VALUES[k] == section}
    return dataclasses.replace(fields, **own) if own else fields
  agent = replaced("agent", learner.config)
  learner = learner if agent is learner.config else dataclasses.replace(learner, config=agent)
  return learner, replaced("replay", replay_config)


def compiled_learner(learner: Learner, replay_config: ReplayConfig,
                     values: Optional[Mapping[str, np.ndarray]] = None) -> Learner:
  """The learner `make_train_chunk` compiles for a program of `replay_config` and per-learner
  `values`: `learner.for_program(...)` where the learner has that optional method (GCQL's drops
  its CQL block where no learner can ever pay the penalty: agents/gcql.py), else `learner`."""
  specialise = getattr(learner, "for_program", None)
  return learner if specialise is None else specialise(replay_config, values)


def make_train_chunk(learner: Learner, replay_config: ReplayConfig, num_updates: int,
                     layout: Optional[SeedLayout] = None, runs: Optional[Sequence[int]] = None,
                     values: Optional[Mapping[str, np.ndarray]] = None):
  """jit(state, replay, key) -> (state, per-seed means of the metrics over `num_updates`).

  The whole chunk is one compiled `lax.scan`: `learner.sampler` draws the batches of
  `replay_config.batch_size` rows on the device (OORB's rule, or e.g. Off2On's prioritised one),
  then `learner.step` updates, per step, of `compiled_learner(learner, replay_config, values)`.

  `runs`: the learners of each run packed into the program (Trainer), in order on the learner
  axis; the chunk then takes one key per run [R, 2], and learner k of run r draws from run r's key
  what seed k of run r draws when the run is alone. None: the learners are one run's seeds and
  the chunk takes that run's key.

  `values` (config.learner_values): {field: [S]} of the LEARNER_VALUES in which the packed runs
  differ, per learner of the whole program; the chunk holds them as a constant array and each
  learner (on its device) reads its own. None or {}: every learner has the configs' values.

  With a sharded `layout` (adaptive_q/sharding.py), `learner` holds ONE device's learners (S / D)
  and the chunk runs under shard_map: device d updates learners [d S/D, (d+1) S/D) with their own
  keys, so each one draws what it draws unsharded (its floats agree up to rounding:
  tests/test_sharding.py).
  """
  sharded = layout is not None and layout.sharded
  learner = compiled_learner(learner, replay_config, values)
  sizes = tuple(runs) if runs is not None else (
      learner.num_seeds * (layout.num_devices if sharded else 1),)
  run_of = np.repeat(np.arange(len(sizes)), sizes).astype(np.int32)
  index_in_run = np.concatenate([np.arange(n) for n in sizes]).astype(np.int32)

  def chunk(state, replay: DeviceReplay, keys):
    first = jax.lax.axis_index(AXIS) * learner.num_seeds if sharded else 0
    local = first + jnp.arange(learner.num_seeds)
    run, index = jnp.asarray(run_of)[local], jnp.asarray(index_in_run)[local]
    own_learner, own_replay = with_learner_values(
        learner, replay_config, {k: jnp.asarray(v)[local] for k, v in (values or {}).items()})

    def body(state, step_keys):  # [R, 2]: each run's key of this step
      k_sample, k_update = (learner_keys(k, run, index)
                            for k in jnp.swapaxes(jax.vmap(jax.random.split)(step_keys), 0, 1))
      batch, weights, from_online = own_learner.sampler(state, replay, k_sample, own_replay)
      state, metrics = own_learner.step(state, batch, weights, k_update)
      metrics["online_fraction"] = from_online.astype(jnp.float32)
      return state, metrics
    steps = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, num_updates))(keys), 0, 1)
    state, metrics = jax.lax.scan(body, state, steps)
    means = {k: v.mean(0) for k, v in metrics.items()}
    means["finite"] = jnp.all(jnp.stack([jnp.isfinite(v).all(0) for v in metrics.values()]), 0)
    return state, means

  def one_run(state, replay: DeviceReplay, key):
    return chunk(state, replay, key[None])

  fn = one_run if runs is None else chunk
  return jax.jit(layout.shard_chunk(fn) if sharded else fn, donate_argnums=0)


@dataclasses.dataclass(frozen=True)
class UniformPolicy:
  """The Policy (adaptive_q.envs.base) of REDQ's start_steps warm-up: uniform actions in
  [-1, 1]^act_dim whatever the params, as env.action_space.sample() on these envs' boxes."""
  act_dim: int

  def act_numpy(self, params, obs: np.ndarray, rng: np.random.Generator,
                deterministic: bool) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, np.shape(obs)[:-1] + (self.act_dim,)).astype(np.float32)

  def act_jax(self, params, obs, key, deterministic: bool):
    return jax.random.uniform(key, obs.shape[:-1] + (self.act_dim,), minval=-1.0, maxval=1.0)


def non_finite_leaves(tree) -> list[str]:
  """Key paths of the floating-point leaves of a host pytree that hold NaN/Inf."""
  leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
  return [jax.tree_util.keystr(path) for path, x in leaves
          if np.issubdtype(np.asarray(x).dtype, np.inexact) and not np.isfinite(x).all()]


def take(tree, rows: slice):
  """The learners `rows` of a host pytree with a leading learner axis."""
  return jax.tree.map(lambda x: x[rows], tree)


def _concat(trees):
  """Host pytrees of consecutive learners as one pytree (their learner axes end to end)."""
  return jax.tree.map(lambda *x: np.concatenate(x), *trees)


def split_record(record: dict, slices: Sequence[slice]) -> list[dict]:
  """A record of all packed learners (per-learner fields are lists) as one record per run."""
  return [{k: v[rows] if isinstance(v, list) else v for k, v in record.items()} for rows in slices]


def merge_records(records: Sequence[dict]) -> dict:
  """The inverse of split_record: the runs' records (of one iteration) as one record."""
  return {k: sum((r[k] for r in records), []) if isinstance(v, list) else v
          for k, v in records[0].items()}


class Trainer:
  """Holds everything Algorithm 1 needs; `run` drives it and reports each iteration.

  One run (S seeds of one config), or several runs packed into one program: configs of one env
  and update rule (config.check_packable: they differ in task, seed, num_seeds, the preset's name
  and the LEARNER_VALUES only), each with its own dataset. Run r's learners are `slices[r]` of
  the learner axis; each has its own keys (run r's from PRNGKey(its seed), as when it runs
  alone), p, W rule and CQL weight (config.learner_values), W draws, dataset and online rows,
  collector envs and evaluation episodes."""

  def __init__(self, config, env, dataset, normalize: Callable[[np.ndarray], np.ndarray],
               layout: Optional[SeedLayout] = None, overlap: bool = True):
    """`config`: a Config, or the Configs of the runs to pack; `dataset`: its dataset dict, or one
    per run (a dict passed for several runs is stored once). `layout`
    (adaptive_q/sharding.py): how the learners of all runs spread over devices and processes;
    default one device. The host side (collectors, evaluation) holds this process's learners.
    `overlap`: dispatch the training from a worker thread, so that the evaluation and the
    checkpoint write run while the device trains (see the module doc); False: from the calling
    thread, host and device in turn (the same results: experiments/bench_loop.py times both)."""
    self.configs = (config,) if isinstance(config, Config) else tuple(config)
    datasets = [dataset] * len(self.configs) if isinstance(dataset, Mapping) else list(dataset)
    check_packable(self.configs)
    self.config = config = self.configs[0]  # every run's agent, replay, ... but LEARNER_VALUES
    self.env, self.normalize = env, normalize
    sizes = [c.num_seeds for c in self.configs]
    self.layout = layout = layout or SeedLayout(sum(sizes))
    if layout.num_seeds != sum(sizes):
      raise ValueError(f"layout of {layout.num_seeds} seeds for {sum(sizes)} learners")
    if len(sizes) > 1 and layout.process_count > 1:
      raise ValueError("runs are packed into one process; a multi-process run holds one run")
    local = [n // layout.process_count for n in sizes]
    self.slices = tuple(slice(a - n, a) for a, n in zip(np.cumsum(local).tolist(), local))
    spec, s = env.spec, config.schedule
    self.learner = make_learner(config.agent, spec.obs_dim, spec.act_dim, sum(sizes))
    distinct = {id(d): d for d in datasets}  # by identity: a dict given for several runs once
    order = list(distinct)
    self.device_replay = layout.device_replay(
        [dataset_to_rows(d) for d in distinct.values()],
        np.repeat([order.index(id(d)) for d in datasets], sizes), s.online_steps)
    keys = [jax.random.split(jax.random.PRNGKey(c.seed)) for c in self.configs]
    self.keys = jnp.stack([k[0] for k in keys])  # [R, 2]: each run's loop key
    self.state = self._init_state([k[1] for k in keys])
    self.collectors = [env.init_collectors(n, layout.host_seed(c.seed))
                       for c, n in zip(self.configs, local)]
    device_learner = (make_learner(config.agent, spec.obs_dim, spec.act_dim, layout.seeds_per_device)
                      if layout.sharded else self.learner)
    self._chunk = make_train_chunk(device_learner, config.replay, s.updates_per_call, layout,
                                   runs=sizes, values=learner_values(self.configs))
    self.updates, self.env_steps = 0, 0
    self.iteration = 0  # the iteration whose training was dispatched last
    self.pending = None  # its (chunks, info) as dispatched, then its training record
    self.online_rows: list[dict[str, np.ndarray]] = []  # add_online_rows' host copy
    self.overlap = overlap
    self._dispatcher = None  # run's dispatch thread while it runs (overlap)
    self.phase_s: dict = {}  # host seconds per phase of the boundary reported last (run)

  def _init_state(self, init_keys):
    """Every run's learners initialised from its key (seed s of a run from fold_in(key, s), as
    alone), end to end on the learner axis."""
    if len(init_keys) == 1:
      return self.layout.init(self.learner, init_keys[0])
    spec = self.env.spec
    states = [make_learner(self.config.agent, spec.obs_dim, spec.act_dim, c.num_seeds).init(k)
              for c, k in zip(self.configs, init_keys)]
    return self.layout.put_seeds(_concat(jax.device_get(states)))

  @property
  def num_iterations(self) -> int:
    return self.config.schedule.online_steps // self.config.schedule.t_online

  @property
  def training_record(self) -> dict[str, Any]:
    """At an iteration boundary: the iteration trained last, its counters, mean training
    metrics ([S] each) and training episodes (`train_episode_returns`, per seed)."""
    if not isinstance(self.pending, dict):
      raise RuntimeError("training_record is read at an iteration boundary (Trainer.run's "
                         "`boundary` hook), once the iteration's training has settled")
    return self.pending

  def train(self, num_updates: int, dispatched: Optional[Callable] = None):
    """Dispatches `num_updates` updates (asynchronously); returns device metrics.
    `dispatched(metrics, updates)` follows each chunk (updates: the count once it is done)."""
    chunks, per_call = [], self.config.schedule.updates_per_call
    for _ in range(num_updates // per_call):
      self.keys, k = jnp.swapaxes(_split_each(self.keys), 0, 1)
      self.state, metrics = self._chunk(self.state, self.device_replay, self.layout.replicate(k))
      chunks.append(metrics)
      if dispatched is not None:
        dispatched(metrics, self.updates + len(chunks) * per_call)
    self.updates += num_updates
    return chunks

  def host_online_rows(self) -> dict[str, np.ndarray]:
    """This process's online rows [S_local, rows so far, ...] from the host's copy."""
    if not self.online_rows:
      return {k: np.zeros((self.slices[-1].stop, 0) + v.shape[2:], np.float32)
              for k, v in self.device_replay.online.items()}
    return {k: np.concatenate([r[k] for r in self.online_rows], axis=1) for k in FIELDS}

  def add_online_rows(self, rows: Mapping[str, np.ndarray]) -> None:
    """Appends this process's online rows [S_local, T, ...] (replay FIELDS, float32) to the
    device's buffer and to the host's copy, which the checkpoint writes (never fetched back)."""
    self.device_replay = self.layout.add_rows(self.device_replay, rows)
    self.online_rows.append({k: np.asarray(rows[k], np.float32) for k in FIELDS})

  def collect(self, actor_host):
    """T_on env steps of every learner, each run in its own collector envs."""
    warm_up = self.env_steps < self.config.schedule.random_steps
    policy = UniformPolicy(self.env.spec.act_dim) if warm_up else self.learner.actor
    rows, returns = [], []
    for r, rows_r in enumerate(self.slices):
      transitions, self.collectors[r], info = self.env.collect(
          policy, take(actor_host, rows_r), self.collectors[r], self.config.schedule.t_online)
      rows.append(transitions_to_rows(transitions))
      returns.append(info.get("episode_returns"))
    self.add_online_rows(_concat(rows))
    self.env_steps += self.config.schedule.t_online
    return {"episode_returns": None if None in returns else sum(returns, [])}

  def evaluate(self, actor_host, iteration: int) -> np.ndarray:
    """Returns [S, E] of every learner's evaluation episodes; run r's seeded by its seed."""
    returns = []
    for c, rows in zip(self.configs, self.slices):
      seed = self.layout.host_seed(c.seed * 100_003 + iteration)
      returns.append(self.env.evaluate(self.learner.actor, take(actor_host, rows),
                                       self.config.schedule.eval_episodes, seed))
    return np.concatenate(returns)

  def run(self, report: Optional[Callable[[dict], None]], boundary: Optional[Callable] = None,
          start_time: Optional[float] = None, dispatched: Optional[Callable] = None):
    """Algorithm 1, from the start or from a restored boundary. `report(record)` gets one record
    per evaluation (iteration 0 = after pre-training); None: no evaluation per iteration (the
    `boundary` hook evaluates when it wants, as experiments/train_behavior's snapshot rule).
    `boundary(trainer, host_state, elapsed)` runs at every iteration boundary (see the module
    doc), e.g. to checkpoint; it may stop the run by raising. What it returns, when callable,
    is called once the next iteration's training is dispatched, before the evaluation (so the
    device trains meanwhile: a checkpoint's write). `dispatched`: see `train` (e.g. a progress
    bar)."""
    self._dispatcher = (concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="dispatch")
                        if self.overlap else None)
    try:
      return self._run(report, boundary, time.time() if start_time is None else start_time,
                       dispatched)
    finally:  # after the training in flight, if any: no thread outlives the run
      if self._dispatcher is not None:
        self._dispatcher.shutdown(wait=True)
        self._dispatcher = None

  def _run(self, report, boundary, start: float, dispatched):
    if self.pending is None:
      self.pending = (self._dispatch(self.config.schedule.t_initial, dispatched), {})
    while True:
      clock = [time.perf_counter()]

      def lap() -> float:  # seconds since the previous lap
        clock.append(time.perf_counter())
        return round(clock[-1] - clock[-2], 4)
      host_state = self._settle()
      phase = {"wait_s": lap()}
      actor_host = self.learner.policy_params(host_state)
      deferred = boundary(self, host_state, time.time() - start) if boundary is not None else None
      phase["boundary_s"] = lap()
      done = self.pending
      if self.iteration < self.num_iterations:
        info = self.collect(actor_host)
        phase["collect_s"] = lap()
        self.iteration += 1
        s = self.config.schedule
        self.pending = (self._dispatch(s.t_offline if self.env_steps > s.random_steps else 0,
                                       dispatched), info)
        phase["dispatch_s"] = lap()
      if callable(deferred):
        deferred()
        phase["checkpoint_s"] = lap()
      if report is not None:
        returns = self.evaluate(actor_host, done["iteration"])  # overlaps with the training
        phase["evaluate_s"] = lap()
        self.phase_s = {"iteration": done["iteration"], **phase}
        report(self._record(done, returns, time.time() - start))
      if done["iteration"] == self.num_iterations:
        return self.state

  def _dispatch(self, num_updates: int, dispatched: Optional[Callable]):
    """`train` on the dispatch thread (a future of its chunks), or here without one."""
    if self._dispatcher is None:
      return self.train(num_updates, dispatched)
    return self._dispatcher.submit(self.train, num_updates, dispatched)

  def _settle(self):
    """Waits for the dispatched training, turns `pending` into its training record and checks
    that losses and parameters are finite. Returns the state on the host."""
    if isinstance(self.pending, tuple):
      chunks, info = self.pending
      if isinstance(chunks, concurrent.futures.Future):
        chunks = chunks.result()  # re-raises what the dispatch thread raised
      self.pending = (chunks, info)
    host_state = self.layout.fetch(self.state)
    if isinstance(self.pending, tuple):
      self.pending = self._train_record(*self.pending)
    bad = non_finite_leaves(host_state)
    if bad:
      raise TrainingDiverged(
          f"non-finite parameters ({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''}) after "
          f"iteration {self.iteration} (updates up to {self.updates}); {_DIVERGED_FIX}")
    return host_state

  def _train_record(self, chunks, info) -> dict[str, Any]:
    """Iteration `self.iteration`'s counters, mean training metrics and training episodes."""
    record = {"iteration": self.iteration, "updates": self.updates, "env_steps": self.env_steps}
    if chunks:
      metrics = self.layout.fetch(chunks)
      names = [k for k in metrics[0] if k != "finite"]
      if not all(bool(np.all(m["finite"])) for m in metrics):
        bad = [k for k in names if not all(np.isfinite(m[k]).all() for m in metrics)]
        raise TrainingDiverged(
            f"non-finite {', '.join(bad) or 'metrics'} during iteration {self.iteration} "
            f"(updates up to {self.updates}); {_DIVERGED_FIX}")
      for k in names:
        record[k] = np.mean([m[k] for m in metrics], axis=0).tolist()
    if info.get("episode_returns") is not None:
      record["train_episode_returns"] = [list(map(float, r)) for r in info["episode_returns"]]
    return record

  def _record(self, train_record, returns, wall_time) -> dict[str, Any]:
    head = {k: train_record[k] for k in ("iteration", "updates", "env_steps")}
    return {**head, "wall_time": round(wall_time, 3), "eval_return": returns.mean(1).tolist(),
            "normalized_score": self.normalize(returns).mean(1).tolist(), **train_record}

  # ---- checkpoints (adaptive_q/checkpoint.py) -------------------------------------------------
  def snapshots(self, host_state) -> list[tuple[dict[str, np.ndarray], dict[str, Any]]]:
    """Per run, (arrays, JSON-able meta) holding everything that run needs to continue from this
    boundary, except its offline dataset (its config.json has the sha256): the checkpoint it
    would write alone, so it resumes packed or alone."""
    from adaptive_q import checkpoint  # needs the env packages, which training alone does not
    online = self.host_online_rows()
    pending = split_record(self.pending, self.slices)
    out = []
    for r, rows in enumerate(self.slices):
      arrays, collectors = checkpoint.collector_arrays(self.env, self.collectors[r])
      arrays.update(checkpoint.tree_to_arrays("state", take(host_state, rows)))
      arrays.update({f"online/{k}": v[rows] for k, v in online.items()})
      arrays["key"] = np.asarray(self.keys[r])
      out.append((arrays, {"updates": self.updates, "env_steps": self.env_steps,
                           "pending": pending[r], "collectors": collectors}))
    return out

  def snapshot(self, host_state) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """`snapshots` of a trainer of one run."""
    (arrays, meta), = self.snapshots(host_state)
    return arrays, meta

  def restore(self, *ckpts) -> None:
    """Continues from one checkpoint.Checkpoint per run (of `snapshots`' arrays and meta, all of
    one iteration) instead of the freshly built state."""
    from adaptive_q import checkpoint
    if len(ckpts) != len(self.configs) or len({c.iteration for c in ckpts}) > 1:
      raise ValueError(f"restore takes one checkpoint per run ({len(self.configs)}) of one "
                       f"iteration; got iterations {[c.iteration for c in ckpts]}")
    states = []
    for ckpt, rows in zip(ckpts, self.slices):
      local = lambda x: jax.ShapeDtypeStruct((rows.stop - rows.start,) + x.shape[1:], x.dtype)
      states.append(checkpoint.tree_from_arrays("state", jax.tree.map(local, self.state),
                                                ckpt.arrays, ckpt.path))
    self.state = self.layout.put_seeds(_concat(states))  # copies: the train chunk donates its input
    self.keys = jnp.stack([jnp.array(c.arrays["key"]) for c in ckpts])
    online = _concat([{k: c.arrays[f"online/{k}"] for k in FIELDS} for c in ckpts])
    self.online_rows = []
    if online["rewards"].shape[1]:
      self.add_online_rows(online)
    self.collectors = [checkpoint.restore_collectors(self.env, collectors, c.arrays,
                                                     c.meta["collectors"], c.path)
                       for c, collectors in zip(ckpts, self.collectors)]
    meta = ckpts[0].meta
    self.iteration, self.updates = ckpts[0].iteration, meta["updates"]
    self.env_steps = meta["env_steps"]
    self.pending = merge_records([c.meta["pending"] for c in ckpts])


_split_each = jax.jit(jax.vmap(jax.random.split))  # [R, 2] keys -> [R, 2, 2]: each key split in two


_DIVERGED_FIX = ("lower the learning rates or cql_alpha and start a fresh run (resuming repeats "
                 "the same updates exactly)")
