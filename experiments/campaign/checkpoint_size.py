"""How big a run's checkpoint gets: what has to travel when a job spans leases.

A job that does not fit one lease stops at an iteration boundary with a checkpoint and is resumed
by the next lease, which works only if that checkpoint comes back in the lease's archive (`campaign
pack` takes it up to --max_checkpoint_mib). The planner (plan.py) lets a job span leases only when
`checkpoint_bytes` of each of its runs is at most that.
"""
from __future__ import annotations

import io

import jax
import numpy as np

from adaptive_q.agents import make_learner
from adaptive_q.envs.tasks import ENVS
from adaptive_q.replay import FIELDS

# Per learner, float64 (the gymnasium backend's collectors): the last observation, the episode
# return and MuJoCo's full physics state (mj_getState: 58 values for hopper, 91 for walker2d and
# halfcheetah; counted as this bound).
PHYSICS_FLOATS = 128


def checkpoint_bytes(config) -> int:
  """About the bytes of the checkpoint folder a run of `config` (a config.Config, its num_seeds
  learners) writes at its end, arrays.npz as Checkpointer.save writes it (uncompressed npz):
  the learner state (params, targets, optimiser states: the shapes of `make_learner`'s init, by
  jax.eval_shape, nothing computed), every online row of the run's end (schedule.online_steps
  rows of the replay FIELDS per learner, float32), the loop key and the collector state (see
  PHYSICS_FLOATS), each array with its npz and .npy headers. meta.json (counters and the records
  so far, about the size of the run's metrics.jsonl: ~50 KB for one seed of the paper's 91
  records) is not counted."""
  env = ENVS[config.env_name]
  s, n = config.num_seeds, config.schedule.online_steps
  arrays = {name: ((s,) + shape[1:], dtype) for name, (shape, dtype)
            in _state_shapes(config.agent, env.obs_dim, env.act_dim)}
  row = {"observations": (env.obs_dim,), "actions": (env.act_dim,), "rewards": (),
         "next_observations": (env.obs_dim,), "dones": ()}
  assert set(row) == set(FIELDS), f"a replay row's fields changed: {FIELDS}"
  arrays.update({f"online/{k}": ((s, n) + row[k], np.dtype(np.float32)) for k in FIELDS})
  arrays["key"] = ((2,), np.dtype(np.uint32))
  f64 = np.dtype(np.float64)
  arrays.update({"collectors/obs": ((s, env.obs_dim), f64),
                 "collectors/episode_return": ((s,), f64),
                 "collectors/physics": ((s, PHYSICS_FLOATS), f64)})
  return npz_bytes(arrays)


_STATE_SHAPES = {}  # (the agent config's text, obs_dim, act_dim) -> _state_shapes


def _state_shapes(agent, obs_dim: int, act_dim: int) -> tuple:
  """((name, (shape, dtype)), ...) of one learner's state leaves as tree_to_arrays names them in
  a checkpoint (`state` + key path), each with its leading seed axis (every leaf has one:
  SeedLayout shards each on it); cached (the planner asks for the same few configs often)."""
  key = (repr(agent), obs_dim, act_dim)  # by its text: a campaign's hidden_dims may be a list
  if key not in _STATE_SHAPES:
    shapes = jax.eval_shape(make_learner(agent, obs_dim, act_dim, 1).init, jax.random.PRNGKey(0))
    _STATE_SHAPES[key] = tuple(
        ("state" + jax.tree_util.keystr(path), (tuple(leaf.shape), np.dtype(leaf.dtype)))
        for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0])
  return _STATE_SHAPES[key]


def npz_bytes(arrays: dict) -> int:
  """The size of np.savez's file of arrays {name: (shape, dtype)}, none of them allocated: the
  file of empty arrays of the same names, dtypes and ranks (zip entries and .npy headers) plus
  every array's data bytes."""
  buffer = io.BytesIO()
  np.savez(buffer, **{k: np.zeros((0,) * len(shape), dtype)
                      for k, (shape, dtype) in arrays.items()})
  data = sum(int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
             for shape, dtype in arrays.values())
  return len(buffer.getvalue()) + data
