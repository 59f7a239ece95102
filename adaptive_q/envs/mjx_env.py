"""Functional MJX ports of Gymnasium's Hopper-v5, Walker2d-v5 and HalfCheetah-v5.

The physics is Gymnasium's own XML (loaded from the installed gymnasium package) with its
integrator (RK4 for hopper/walker, Euler for the cheetah); the only edit is the constraint
solver's `iterations` / `ls_iterations`. Observation, reward, healthy ranges, termination,
reset noise and frame skip follow gymnasium/envs/mujoco/{hopper,walker2d,half_cheetah}_v5.py
line by line, computed in JAX's default float32 (Gymnasium uses float64). As in Gymnasium the
action is not clipped (MuJoCo clamps ctrl to ctrlrange) but the ctrl cost sees the raw action.

`d4rl_v2=True` gives the v2 semantics of the envs D4RL was generated with: the alive bonus is
also paid on the terminal step, walker2d uses Gymnasium's v2-v4 `walker2d.xml` (right foot
friction 0.9 instead of 1.9) and actions are clipped to [-1, 1] before the env.

Every method is a pure function of its arguments (jit / vmap them freely). `reset` and
`reset_to` only set qpos / qvel (like `mj_resetData` + `set_state`) and skip `mjx.forward`:
the observation depends on qpos / qvel alone and `mjx.step` starts with a full forward pass,
so stepping is unaffected; derived fields of `state.data` (xpos, contacts, ...) are stale
until the first step.
"""
from __future__ import annotations

import contextlib
import io
import os
import sys

import flax.struct
import jax
import jax.numpy as jnp
import mujoco

from adaptive_q.envs.base import EnvSpec
from adaptive_q.envs.local_envs import ASSET_DIR
from adaptive_q.envs.tasks import env_task


def _import_mjx():
  """`mujoco.mjx` without the 'Failed to import warp' lines it prints on every import when the
  optional NVIDIA Warp backend is absent (the JAX backend used here does not need it)."""
  out = io.StringIO()
  with contextlib.redirect_stdout(out):
    from mujoco import mjx
  sys.stdout.write("".join(line for line in out.getvalue().splitlines(True)
                           if not line.startswith(("Failed to import warp",
                                                   "Failed to import mujoco_warp"))))
  return mjx


mjx = _import_mjx()


def load_model(name: str, iterations: int = 4, ls_iterations: int = 8,
               d4rl_v2: bool = False) -> mujoco.MjModel:
  """Gymnasium's MjModel for `name` with only the solver iteration counts changed."""
  cfg = env_task(name)
  model = mujoco.MjModel.from_xml_path(os.path.join(ASSET_DIR, cfg.xml_v2 if d4rl_v2 else cfg.xml))
  model.opt.iterations = iterations
  model.opt.ls_iterations = ls_iterations
  return model


@flax.struct.dataclass
class EnvState:
  """One env's state; every field gains leading axes under vmap."""
  data: mjx.Data
  obs: jax.Array  # [obs_dim], float32 (the env's dtype)
  reward: jax.Array  # [], reward of the step that produced this state
  terminated: jax.Array  # bool []
  truncated: jax.Array  # bool [], the 1000-step time limit (as Gymnasium's TimeLimit)
  t: jax.Array  # int32 [], steps taken in the current episode
  rng: jax.Array  # PRNG key consumed by the next reset
  info: dict[str, jax.Array]  # reward terms etc., Gymnasium's info keys


class MJXEnv:
  """A Gymnasium v5 locomotion task as pure JAX functions of an `EnvState`."""

  def __init__(self, name: str, iterations: int = 4, ls_iterations: int = 8,
               d4rl_v2: bool = False, reset_noise_scale: float | None = None):
    self.cfg = env_task(name)
    self.d4rl_v2 = d4rl_v2
    self.mj_model = load_model(name, iterations, ls_iterations, d4rl_v2)
    self.model = mjx.put_model(self.mj_model, impl="jax")
    self._data0 = mjx.make_data(self.model)
    self.dtype = self._data0.qpos.dtype  # float32 unless jax_enable_x64
    self.init_qpos = jnp.asarray(self.mj_model.qpos0, self.dtype)
    self.reset_noise_scale = (self.cfg.reset_noise_scale if reset_noise_scale is None
                              else reset_noise_scale)
    self.dt = float(self.mj_model.opt.timestep) * self.cfg.frame_skip
    nq, nv = self.mj_model.nq, self.mj_model.nv
    self.spec = EnvSpec(name, obs_dim=nq - 1 + nv, act_dim=self.mj_model.nu,
                        max_episode_steps=self.cfg.max_episode_steps)
    self._key = (name, iterations, ls_iterations, d4rl_v2, self.reset_noise_scale)

  def __eq__(self, other) -> bool:
    """Envs built with the same arguments are equal, so jitted programs taking the env as a
    static argument are shared between them."""
    return isinstance(other, MJXEnv) and self._key == other._key

  def __hash__(self) -> int:
    return hash(self._key)

  def sample_init(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(qpos, qvel) drawn as in the v5 `reset_model` (init_qvel is zero)."""
    k_pos, k_vel = jax.random.split(key)
    nq, nv, s = self.mj_model.nq, self.mj_model.nv, self.reset_noise_scale
    qpos = self.init_qpos + jax.random.uniform(k_pos, (nq,), minval=-s, maxval=s)
    if self.cfg.gaussian_qvel_noise:
      qvel = s * jax.random.normal(k_vel, (nv,))
    else:
      qvel = jax.random.uniform(k_vel, (nv,), minval=-s, maxval=s)
    return qpos, qvel

  def reset(self, key: jax.Array) -> EnvState:
    """A fresh episode with v5 reset noise; `key` also seeds later auto-resets."""
    key, k_init = jax.random.split(key)
    qpos, qvel = self.sample_init(k_init)
    return self.reset_to(qpos, qvel, key)

  def reset_to(self, qpos: jax.Array, qvel: jax.Array, key: jax.Array | None = None) -> EnvState:
    """A fresh episode (t = 0) starting from the given qpos / qvel."""
    qpos = jnp.asarray(qpos, self.dtype)
    qvel = jnp.asarray(qvel, self.dtype)
    data = self._data0.replace(qpos=qpos, qvel=qvel)
    zero = jnp.zeros((), self.dtype)
    return EnvState(data=data, obs=self._obs(qpos, qvel), reward=zero,
                    terminated=jnp.array(False), truncated=jnp.array(False),
                    t=jnp.array(0, jnp.int32),
                    rng=jax.random.PRNGKey(0) if key is None else key,
                    info=self._info(qpos, zero, zero, zero, zero))

  def step(self, state: EnvState, action: jax.Array) -> EnvState:
    """One env step: `frame_skip` physics steps, then v5 reward, termination and time limit."""
    action = jnp.asarray(action, self.dtype)
    if self.d4rl_v2:
      action = jnp.clip(action, -1.0, 1.0)
    data = state.data.replace(ctrl=action)
    x_before = data.qpos[0]
    data = jax.lax.fori_loop(0, self.cfg.frame_skip, lambda _, d: mjx.step(self.model, d), data)
    x_velocity = (data.qpos[0] - x_before) / self.dt
    healthy = self._is_healthy(data.qpos, data.qvel)
    forward = self.cfg.forward_reward_weight * x_velocity
    survive = self.cfg.healthy_reward * (1.0 if self.d4rl_v2 else healthy.astype(self.dtype))
    ctrl_cost = self.cfg.ctrl_cost_weight * jnp.sum(jnp.square(action))
    t = state.t + 1
    return state.replace(
        data=data, obs=self._obs(data.qpos, data.qvel), reward=forward + survive - ctrl_cost,
        terminated=~healthy, truncated=t >= self.cfg.max_episode_steps, t=t,
        info=self._info(data.qpos, x_velocity, forward, -ctrl_cost, survive))

  def _obs(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """v5 `_get_obs`: qpos without rootx, then qvel (clipped to [-10, 10] for hopper/walker)."""
    if self.cfg.qvel_clip is not None:
      qvel = jnp.clip(qvel, -self.cfg.qvel_clip, self.cfg.qvel_clip)
    return jnp.concatenate([qpos[1:], qvel])

  def _is_healthy(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """v5 `is_healthy` (strict inequalities); always True for the cheetah."""
    cfg = self.cfg
    if cfg.healthy_z_range is None:
      return jnp.array(True)
    z, angle = qpos[1], qpos[2]
    healthy = ((cfg.healthy_z_range[0] < z) & (z < cfg.healthy_z_range[1])
               & (cfg.healthy_angle_range[0] < angle) & (angle < cfg.healthy_angle_range[1]))
    if cfg.healthy_state_range is not None:
      state = jnp.concatenate([qpos, qvel])[2:]
      lo, hi = cfg.healthy_state_range
      healthy &= jnp.all((lo < state) & (state < hi))
    return healthy

  def _info(self, qpos, x_velocity, forward, ctrl, survive) -> dict[str, jax.Array]:
    """Gymnasium's step info keys (x_position is after the step)."""
    info = {"x_position": qpos[0], "x_velocity": x_velocity, "reward_forward": forward,
            "reward_ctrl": ctrl}
    if self.cfg.healthy_z_range is not None:
      info["reward_survive"] = survive
      info["z_distance_from_origin"] = qpos[1] - self.init_qpos[1]
    return jax.tree.map(lambda x: jnp.asarray(x, self.dtype), info)
