"""The device backend: MJX envs stepped under one jitted `lax.scan` (collection) or
`lax.while_loop` (evaluation), with the policy's `act_jax` inside the loop.

Collection runs all seeds' envs for T steps in one program, auto-resetting finished envs from
their own PRNG key (the stored next_observation is the true final observation). Evaluation runs
all S*E episodes in parallel and stops counting an episode's reward once it is done; the loop
exits when every episode is done. Results come back as NumPy arrays per base.py.

`rollout` is the same auto-resetting loop for dataset generation at large batch: N envs,
T steps, D4RL-style arrays including qpos / qvel before each step.

Compiled programs are cached by jax.jit on (env, policy, num_steps): the policy must be
hashable (e.g. a frozen dataclass) and equal across calls for the cache to hit.
"""
from __future__ import annotations

import functools
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from adaptive_q import checkpoint
from adaptive_q.envs.base import Policy
from adaptive_q.envs.mjx_env import EnvState, MJXEnv

# act_fn(obs [N, obs_dim], key) -> actions [N, act_dim]
ActFn = Callable[[jax.Array, jax.Array], jax.Array]


@flax.struct.dataclass
class DeviceCollectors:
  """Collector state: one live env per seed, its running episode return, the policy key."""
  env: EnvState  # batched [S]
  episode_return: jax.Array  # [S]
  key: jax.Array


def seed_key(seed: int) -> jax.Array:
  """A raw PRNG key from any (possibly > 32-bit) integer seed."""
  return jnp.asarray(np.random.SeedSequence(seed).generate_state(2), jnp.uint32)


def _select(mask: jax.Array, on_true, on_false):
  """Pytree `where` with `mask` [N] broadcast over each leaf's trailing axes."""
  def pick(a, b):
    return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim)), a, b)
  return jax.tree.map(pick, on_true, on_false)


def autoreset_step(env: MJXEnv, state: EnvState, action: jax.Array
                   ) -> tuple[EnvState, EnvState]:
  """Steps a batch [N] of envs; returns (the stepped states, the states to continue from, in
  which finished episodes are replaced by fresh resets drawn from each env's own key)."""
  stepped = jax.vmap(env.step)(state, action)
  fresh = jax.vmap(env.reset)(stepped.rng)
  return stepped, _select(stepped.terminated | stepped.truncated, fresh, stepped)


def scan_steps(env: MJXEnv, act_fn: ActFn, state: EnvState, episode_return: jax.Array,
               key: jax.Array, num_steps: int):
  """`num_steps` of act / step / auto-reset for a batch [N]. Returns the final
  (state, episode_return, key) and per-step records [N, T, ...]."""
  def body(carry, _):
    state, ret, key = carry
    key, k_act = jax.random.split(key)
    action = act_fn(state.obs, k_act)
    stepped, state_next = autoreset_step(env, state, action)
    done = stepped.terminated | stepped.truncated
    ret = ret + stepped.reward
    record = {"observations": state.obs, "actions": action, "rewards": stepped.reward,
              "next_observations": stepped.obs, "terminals": stepped.terminated,
              "timeouts": stepped.truncated & ~stepped.terminated,
              "infos/qpos": state.data.qpos, "infos/qvel": state.data.qvel,
              "episode_done": done, "episode_return": ret}
    return (state_next, jnp.where(done, 0.0, ret), key), record
  carry, records = jax.lax.scan(body, (state, episode_return, key), None, length=num_steps)
  return carry, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), records)


@functools.partial(jax.jit, static_argnums=(0, 1))
def reset_batch(env: MJXEnv, num_envs: int, key: jax.Array) -> EnvState:
  """`num_envs` fresh episodes (batched EnvState [N])."""
  return jax.vmap(env.reset)(jax.random.split(key, num_envs))


@functools.partial(jax.jit, static_argnums=(0, 1, 4))
def _rollout(env, act_fn, state, key, num_steps):
  (state, _, _), records = scan_steps(env, act_fn, state, jnp.zeros(state.t.shape), key,
                                      num_steps)
  del records["episode_done"], records["episode_return"]
  return records, state


def rollout(env: MJXEnv, act_fn: ActFn, state: EnvState, key: jax.Array, num_steps: int
            ) -> tuple[dict[str, np.ndarray], EnvState]:
  """Dataset generation: `num_steps` steps of N parallel auto-resetting envs from `state`
  (e.g. `reset_batch(env, N, key)`; pass the returned state back to continue in chunks).

  Returns NumPy arrays [N, T, ...] in time order per env, with D4RL's keys: observations,
  actions, rewards, next_observations (the true s'), terminals and timeouts (bool; timeouts
  only where the time limit hit without a fall, as base.py), infos/qpos and infos/qvel (the
  state before each step). Flatten env-major to get D4RL's episode-contiguous rows; each
  env's stream ends inside an unfinished episode. Reuse the same `act_fn` object to reuse
  the compiled program."""
  records, state = _rollout(env, act_fn, state, key, num_steps)
  return {k: np.asarray(v) for k, v in records.items()}, state


def uniform_act_fn(act_dim: int) -> ActFn:
  """Uniform random actions in [-1, 1] (D4RL's random datasets)."""
  return lambda obs, key: jax.random.uniform(key, obs.shape[:-1] + (act_dim,), minval=-1.0,
                                             maxval=1.0)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _collect(env, policy, num_steps, params, collectors):
  act_fn = lambda obs, key: policy.act_jax(params, obs[:, None], key, False)[:, 0]
  (state, ret, key), records = scan_steps(env, act_fn, collectors.env,
                                          collectors.episode_return, collectors.key, num_steps)
  del records["infos/qpos"], records["infos/qvel"]
  return records, DeviceCollectors(state, ret, key)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _evaluate(env, policy, num_episodes, params, key):
  num_seeds = jax.tree.leaves(params)[0].shape[0]
  n = num_seeds * num_episodes

  def cond(carry):
    _, _, done, t, _ = carry
    return (t < env.spec.max_episode_steps) & ~jnp.all(done)

  def body(carry):
    state, returns, done, t, key = carry
    key, k_act = jax.random.split(key)
    obs = state.obs.reshape(num_seeds, num_episodes, -1)
    action = policy.act_jax(params, obs, k_act, True).reshape(n, -1)
    state = jax.vmap(env.step)(state, action)
    returns = returns + jnp.where(done, 0.0, state.reward)
    return state, returns, done | state.terminated | state.truncated, t + 1, key

  carry = (jax.vmap(env.reset)(jax.random.split(key, n)), jnp.zeros(n), jnp.zeros(n, bool),
           jnp.array(0), key)
  return jax.lax.while_loop(cond, body, carry)[1].reshape(num_seeds, num_episodes)


class MJXBackend:
  """EnvBackend over `MJXEnv` (any JAX device; float32 physics)."""
  kind = "mjx"

  def __init__(self, name: str, iterations: int = 4, ls_iterations: int = 8,
               d4rl_v2: bool = False, reset_noise_scale: float | None = None):
    self.env = MJXEnv(name, iterations, ls_iterations, d4rl_v2, reset_noise_scale)
    self.spec = self.env.spec

  def init_collectors(self, num_seeds: int, seed: int) -> DeviceCollectors:
    """One fresh env per seed; keys derived from `seed`."""
    k_env, k_policy = jax.random.split(seed_key(seed))
    return DeviceCollectors(reset_batch(self.env, num_seeds, k_env), jnp.zeros(num_seeds),
                            k_policy)

  def save_collectors(self, collectors: DeviceCollectors):
    """The collector pytree as named arrays (no meta)."""
    return checkpoint.tree_to_arrays("collectors", collectors), {}

  def restore_collectors(self, template: DeviceCollectors, arrays, meta, source: str):
    """`template`'s pytree filled from `save_collectors`' arrays (fresh device buffers)."""
    return jax.tree.map(jnp.array, checkpoint.tree_from_arrays("collectors", template, arrays,
                                                               source))

  def collect(self, policy: Policy, params: Any, collectors: DeviceCollectors, num_steps: int
              ) -> tuple[dict[str, np.ndarray], DeviceCollectors, dict[str, Any]]:
    """Steps every seed's env `num_steps` times with stochastic actions (see base.py)."""
    records, collectors = _collect(self.env, policy, num_steps, params, collectors)
    records = {k: np.asarray(v) for k, v in records.items()}
    done, returns = records.pop("episode_done"), records.pop("episode_return")
    transitions = {k: v.astype(np.float32) for k, v in records.items()}
    episode_returns = [r[d].tolist() for r, d in zip(returns, done)]
    return transitions, collectors, {"episode_returns": episode_returns}

  def evaluate(self, policy: Policy, params: Any, num_episodes: int, seed: int) -> np.ndarray:
    """`num_episodes` deterministic episodes per seed, all in parallel -> returns [S, E]."""
    return np.asarray(_evaluate(self.env, policy, num_episodes, params, seed_key(seed)),
                      np.float64)
