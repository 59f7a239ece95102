"""adaptive_q.envs: MJX vs Gymnasium v5 parity, reset noise, and both EnvBackends.

MJX programs take 10-40 s each to compile on CPU, so the file compiles few of them: one
parity program per env, and the MJX backend's collect / evaluate for hopper only (the env
with falls, i.e. auto-resets and early episode ends; the backend code is env-agnostic).
"""
import dataclasses

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_q import envs
from adaptive_q.envs import mjx_env, tasks
from adaptive_q.envs.gymnasium_backend import GymnasiumBackend, env_seeds

NAMES = ("hopper", "walker2d", "halfcheetah")


@dataclasses.dataclass(frozen=True)
class LinearTanhPolicy:
  """a = tanh(obs W_s + b_s) for seed s; deterministic, the same map in NumPy and JAX."""

  def act_numpy(self, params, obs, rng, deterministic):
    return np.tanh(np.einsum("snd,sda->sna", obs, params["w"]) + params["b"][:, None])

  def act_jax(self, params, obs, key, deterministic):
    return jnp.tanh(jnp.einsum("snd,sda->sna", obs, params["w"]) + params["b"][:, None])


def linear_params(spec, num_seeds, seed, w_scale=0.3, b_scale=0.5):
  """Random float32 policy params with a leading seed axis."""
  rng = np.random.default_rng(seed)
  return {"w": rng.normal(0, w_scale, (num_seeds, spec.obs_dim, spec.act_dim)).astype(np.float32),
          "b": rng.normal(0, b_scale, (num_seeds, spec.act_dim)).astype(np.float32)}


def test_make_and_specs():
  for name in NAMES:
    spec = envs.ENV_SPECS[name]
    backend = envs.make(name)
    assert backend.spec == spec
    assert mjx_env.MJXEnv(name).spec == spec
  with pytest.raises(ValueError, match="valid names"):
    envs.make("ant")
  with pytest.raises(ValueError, match="valid backends"):
    envs.make("hopper", backend="brax")


# ---------------------------------------------------------------------------------------------
# Parity with Gymnasium from the same states and actions.

PARITY_STEPS = 400  # the last 400 steps of an episode: contacts, falls, the time limit
START_T = 1000 - PARITY_STEPS
OPEN_LOOP_STEPS = 20  # open-loop agreement before chaos amplifies float32 rounding (see below)


def gym_reference(name, actions, seed):
  """Steps gymnasium.make(v5) through `actions` (past termination) from reset(seed), with its
  TimeLimit counter set to START_T."""
  env = gymnasium.make(tasks.ENVS[name].gym_id)
  env.reset(seed=seed)
  env._elapsed_steps = START_T  # the TimeLimit wrapper is the outermost one
  data = env.unwrapped.data
  out = {k: [] for k in ("qpos", "qvel", "obs", "reward", "terminated", "truncated")}
  for action in actions:
    out["qpos"].append(data.qpos.copy())
    out["qvel"].append(data.qvel.copy())
    obs, reward, terminated, truncated, _ = env.step(action)
    for k, v in zip(("obs", "reward", "terminated", "truncated"),
                    (obs, reward, terminated, truncated)):
      out[k].append(v)
  return {k: np.array(v) for k, v in out.items()}


def health_margin(cfg, obs):
  """Distance of each post-step state to the nearest healthy-range bound (inf: no bound)."""
  if cfg.healthy_z_range is None:
    return np.full(len(obs), np.inf)
  z, angle = obs[:, 0], obs[:, 1]
  margins = [z - cfg.healthy_z_range[0], cfg.healthy_z_range[1] - z,
             angle - cfg.healthy_angle_range[0], cfg.healthy_angle_range[1] - angle]
  return np.min(margins, axis=0)


def mjx_parity_run(env, actions, ref_qpos, ref_qvel, resync):
  """Batched MJX runs from Gymnasium's first state, at t = START_T. Where `resync`, qpos/qvel
  are overwritten with Gymnasium's pre-step state before every step; else open loop."""
  def one(actions, ref_qpos, ref_qvel, resync):
    def body(state, x):
      action, qpos, qvel = x
      data = state.data
      data = data.replace(qpos=jnp.where(resync, qpos, data.qpos),
                          qvel=jnp.where(resync, qvel, data.qvel))
      state = env.step(state.replace(data=data), action)
      return state, (state.obs, state.reward, state.terminated, state.truncated)
    state = env.reset_to(ref_qpos[0], ref_qvel[0]).replace(t=jnp.array(START_T, jnp.int32))
    return jax.lax.scan(body, state, (actions, ref_qpos, ref_qvel))[1]
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  out = jax.jit(jax.vmap(one))(f32(actions), f32(ref_qpos), f32(ref_qvel), jnp.asarray(resync))
  return [np.asarray(x) for x in out]


# Solver (iterations, ls_iterations) per env, chosen so that float32 rounding is all that
# separates MJX from Gymnasium: the 4 / 8 default for hopper and cheetah, where C MuJoCo at 4 / 8
# is bit-identical to Gymnasium's 100 / 50 (the solver converges earlier); Gymnasium's 100 / 50
# for walker, where 4 / 8 changes C MuJoCo itself (one-step |d obs| up to ~0.13 at some
# impacts, reproduced exactly by MJX at 4 / 8).
PARITY_SOLVER = {"hopper": (4, 8), "walker2d": (100, 50), "halfcheetah": (4, 8)}

# Tolerances, on |MJX - Gymnasium| / (1 + |Gymnasium|) (float32 MJX vs float64 C MuJoCo).
# Measured on 2 sequences x 1000 steps per env (CPU):
# - resynced one-step errors: p99 <= 4.4e-4 (obs), 3e-5 (reward) over all envs; the max is
#   1.2e-2 at one hopper step whose contact solve is float32-sensitive (MJX in float64 gives
#   6e-5 there). So >= 99% of steps within ONE_STEP_TOL, every step within ONE_STEP_MAX.
# - open loop: the trajectories separate chaotically (a 1e-7 qpos perturbation of C MuJoCo
#   itself grows to O(1) qvel error in ~40 random-action cheetah steps), so we compare the first
#   OPEN_LOOP_STEPS steps only: measured <= 9e-4 (cheetah), 7e-5 (walker), 6e-6 (hopper).
ONE_STEP_TOL = 1e-3
ONE_STEP_MAX = 5e-2
OPEN_LOOP_TOL = 1e-2
BACKEND_TOL = 1e-4  # MJXBackend vs GymnasiumBackend, hopper episodes of <= 15 steps: [3e-6]


def rel_err(x, ref):
  """Per-step max of |x - ref| / (1 + |ref|) over trailing axes."""
  err = np.abs(x - ref) / (1 + np.abs(ref))
  return err.reshape(len(err), -1).max(1)


@pytest.mark.parametrize("name", NAMES)
def test_parity_with_gymnasium(name):
  cfg = tasks.ENVS[name]
  env = mjx_env.MJXEnv(name, *PARITY_SOLVER[name])
  act_dim = env.spec.act_dim
  rng = np.random.default_rng(1)
  sequences = [rng.uniform(-1, 1, (PARITY_STEPS, act_dim)),  # random actions
               np.tile(rng.uniform(-1, 1, act_dim), (PARITY_STEPS, 1))]  # a steady push: falls
  refs = [gym_reference(name, acts, seed) for seed, acts in enumerate(sequences)]
  rows = (0, 0, 1, 1)  # each sequence twice: open loop, then resynced
  obs, reward, terminated, truncated = mjx_parity_run(
      env, np.array([sequences[i] for i in rows]), np.array([refs[i]["qpos"] for i in rows]),
      np.array([refs[i]["qvel"] for i in rows]), np.array([False, True] * 2))
  for b, i in enumerate(rows):
    ref = refs[i]
    if b % 2 == 0:  # open loop
      n = OPEN_LOOP_STEPS
      assert rel_err(obs[b, :n], ref["obs"][:n]).max() <= OPEN_LOOP_TOL
      assert rel_err(reward[b, :n], ref["reward"][:n]).max() <= OPEN_LOOP_TOL
    else:  # resynced to Gymnasium's state before every step
      n = PARITY_STEPS
      for err in (rel_err(obs[b], ref["obs"]), rel_err(reward[b], ref["reward"])):
        assert np.quantile(err, 0.99) <= ONE_STEP_TOL and err.max() <= ONE_STEP_MAX
    clear = health_margin(cfg, ref["obs"][:n]) > 1e-4  # flags may flip only at a bound
    np.testing.assert_array_equal(terminated[b, :n][clear], ref["terminated"][:n][clear])
    np.testing.assert_array_equal(truncated[b, :n], ref["truncated"][:n])
  assert refs[0]["truncated"][-1] and not refs[0]["truncated"][:-1].any()
  if cfg.healthy_z_range is not None:  # the falls were covered, in both modes
    assert refs[1]["terminated"].any() and terminated[1].any() and terminated[3].any()
    first = np.argmax(refs[0]["terminated"])
    assert np.argmax(terminated[0]) == first < OPEN_LOOP_STEPS


# ---------------------------------------------------------------------------------------------
# Reset distribution.

@pytest.mark.parametrize("name", NAMES)
def test_reset_distribution(name):
  cfg = tasks.ENVS[name]
  env = mjx_env.MJXEnv(name)
  n = 4000
  states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), n))
  qpos, qvel = np.asarray(states.data.qpos), np.asarray(states.data.qvel)
  s = cfg.reset_noise_scale
  init_qpos = env.mj_model.qpos0
  uniform_std = s / np.sqrt(3)
  qvel_std = s if cfg.gaussian_qvel_noise else uniform_std
  se = 5 / np.sqrt(n)  # 5 standard errors of a mean (in units of the std)
  np.testing.assert_allclose(qpos.mean(0), init_qpos, atol=se * uniform_std)
  np.testing.assert_allclose(qpos.std(0), uniform_std, rtol=0.05)
  np.testing.assert_allclose(qvel.mean(0), 0, atol=se * qvel_std)
  np.testing.assert_allclose(qvel.std(0), qvel_std, rtol=0.05)
  assert np.abs(qpos - init_qpos).max() <= s * (1 + 1e-5)
  if not cfg.gaussian_qvel_noise:
    assert np.abs(qvel).max() <= s * (1 + 1e-5)
  assert (np.asarray(states.t) == 0).all() and not np.asarray(states.terminated).any()
  # The reset observation is Gymnasium's for the same qpos / qvel.
  gym_env = gymnasium.make(cfg.gym_id)
  gym_obs, _ = gym_env.reset(seed=0)
  data = gym_env.unwrapped.data
  np.testing.assert_allclose(env.reset_to(data.qpos, data.qvel).obs, gym_obs, atol=1e-6)


def test_d4rl_v2_flavour():
  walker = mjx_env.MJXEnv("walker2d", d4rl_v2=True).mj_model
  friction = lambda m, geom: m.geom_friction[m.geom(geom).id][0]
  assert friction(walker, "foot_geom") == pytest.approx(0.9)
  assert friction(walker, "foot_left_geom") == pytest.approx(1.9)
  assert friction(mjx_env.MJXEnv("walker2d").mj_model, "foot_geom") == pytest.approx(1.9)
  # Host env: clipped actions and the alive bonus on the terminal step.
  v5, v2 = GymnasiumBackend("hopper")._make(), GymnasiumBackend("hopper", d4rl_v2=True)._make()
  v5.reset(seed=0)
  v2.reset(seed=0)
  for _ in range(100):
    _, r5, term5, _, _ = v5.step(np.clip(np.full(3, 3.0), -1, 1))
    _, r2, term2, _, _ = v2.step(np.full(3, 3.0))
    assert term5 == term2
    assert r2 == pytest.approx(r5 + (1.0 if term5 else 0.0), abs=1e-12)
    if term5:
      break
  assert term5


# ---------------------------------------------------------------------------------------------
# GymnasiumBackend against independent Gymnasium rollouts.

def hand_rollout(name, seed, policy, params, num_steps, **kwargs):
  """One env, reset(seed), `num_steps` policy steps with auto-reset; params [1, ...]."""
  env = gymnasium.make(tasks.ENVS[name].gym_id, **kwargs)
  obs, _ = env.reset(seed=seed)
  out = {k: [] for k in ("observations", "next_observations", "rewards", "terminals",
                         "timeouts")}
  for _ in range(num_steps):
    action = policy.act_numpy(params, obs[None, None].astype(np.float32), None, False)[0, 0]
    next_obs, reward, terminated, truncated, _ = env.step(action)
    for k, v in zip(out, (obs, next_obs, reward, terminated, truncated and not terminated)):
      out[k].append(v)
    obs = env.reset()[0] if terminated or truncated else next_obs
  return {k: np.array(v, np.float32) for k, v in out.items()}


def episode_sums(rewards, done):
  """Returns of the episodes that end (done) within one stream."""
  ends = np.flatnonzero(done)
  return [rewards[a + 1:b + 1].sum() for a, b in zip(np.r_[-1, ends[:-1]], ends)]


def test_gymnasium_collect_matches_hand_rollout():
  policy, num_seeds, seed = LinearTanhPolicy(), 2, 7
  backend = GymnasiumBackend("hopper")
  params = linear_params(backend.spec, num_seeds, seed=0)
  collectors = backend.init_collectors(num_seeds, seed)
  first, collectors, info1 = backend.collect(policy, params, collectors, 60)
  second, collectors, info2 = backend.collect(policy, params, collectors, 60)  # continues
  got = {k: np.concatenate([first[k], second[k]], axis=1) for k in envs.TRANSITION_KEYS}
  assert got["observations"].shape == (num_seeds, 120, 11) and got["actions"].shape[-1] == 3
  assert all(v.dtype == np.float32 for v in got.values())
  seeds = env_seeds(seed, num_seeds + 1)
  for s in range(num_seeds):
    ref = hand_rollout("hopper", seeds[s], policy, {k: v[s:s + 1] for k, v in params.items()}, 120)
    for k, v in ref.items():
      np.testing.assert_allclose(got[k][s], v, rtol=1e-6, atol=1e-6, err_msg=k)
    done = ref["terminals"] > 0
    assert done.sum() >= 3 and not ref["timeouts"].any()
    # At a fall, next_observation is the fallen state, not the next episode's reset state.
    ends = np.flatnonzero(done[:-1])
    fallen = ref["next_observations"][ends]
    assert ((fallen[:, 0] <= 0.7) | (np.abs(fallen[:, 1]) >= 0.2)).all()
    assert (np.abs(got["observations"][s, ends + 1, :5] - [1.25, 0, 0, 0, 0]) <= 5e-3).all()
    assert not np.allclose(got["next_observations"][s, ends], got["observations"][s, ends + 1])
    returns = info1["episode_returns"][s] + info2["episode_returns"][s]
    np.testing.assert_allclose(returns, episode_sums(ref["rewards"], done), rtol=1e-5)


def test_gymnasium_collect_timeouts():
  backend = GymnasiumBackend("halfcheetah")
  params = linear_params(backend.spec, 1, seed=0)
  collectors = backend.init_collectors(1, 3)
  tr, _, info = backend.collect(LinearTanhPolicy(), params, collectors, 1003)
  assert tr["terminals"].sum() == 0 and tr["timeouts"][0, 999] == 1 and tr["timeouts"].sum() == 1
  # The time-limit transition keeps the true final observation; the next row is a reset.
  final, after = tr["next_observations"][0, 999], tr["observations"][0, 1000]
  np.testing.assert_array_equal(tr["observations"][0, 1:1000], tr["next_observations"][0, :999])
  assert np.abs(after[:8]).max() <= 0.1 + 1e-6 and np.abs(final - after).max() > 0.1
  assert info["episode_returns"][0] == pytest.approx([tr["rewards"][0, :1000].sum()], rel=1e-5)


def test_gymnasium_evaluate_matches_hand_rollout():
  policy, num_seeds, num_episodes, seed = LinearTanhPolicy(), 2, 3, 11
  backend = GymnasiumBackend("hopper")
  params = linear_params(backend.spec, num_seeds, seed=1)
  returns = backend.evaluate(policy, params, num_episodes, seed)
  assert returns.shape == (num_seeds, num_episodes)
  seeds = env_seeds(seed, num_seeds * num_episodes)
  for s in range(num_seeds):
    for e in range(num_episodes):
      ref = hand_rollout("hopper", seeds[s * num_episodes + e], policy,
                         {k: v[s:s + 1] for k, v in params.items()}, 1000)
      done = (ref["terminals"] + ref["timeouts"]) > 0
      assert returns[s, e] == pytest.approx(episode_sums(ref["rewards"], done)[0], rel=1e-5)
  np.testing.assert_array_equal(backend.evaluate(policy, params, num_episodes, seed), returns)


# ---------------------------------------------------------------------------------------------
# MJXBackend against GymnasiumBackend (hopper, default 4 / 8 solver). Without reset noise both
# backends start every episode from init_qpos, so their episodes are comparable; each lasts
# ~5-15 steps, well inside the open-loop agreement horizon.

@pytest.fixture(scope="module")
def hopper_backends():
  return (envs.make("hopper", backend="mjx", reset_noise_scale=0.0),
          envs.make("hopper", backend="gymnasium", reset_noise_scale=0.0))


def test_mjx_collect_matches_gymnasium(hopper_backends):
  mjx_b, gym_b = hopper_backends
  policy, num_seeds = LinearTanhPolicy(), 2
  params = linear_params(mjx_b.spec, num_seeds, seed=0)
  mjx_c, gym_c = mjx_b.init_collectors(num_seeds, 0), gym_b.init_collectors(num_seeds, 0)
  for _ in range(2):  # the second call continues the episodes of the first
    got, mjx_c, mjx_info = mjx_b.collect(policy, params, mjx_c, 50)
    ref, gym_c, gym_info = gym_b.collect(policy, params, gym_c, 50)
    assert {k: (v.shape, v.dtype) for k, v in got.items()} == {
        k: (v.shape, v.dtype) for k, v in ref.items()}
    for k in ("terminals", "timeouts"):
      np.testing.assert_array_equal(got[k], ref[k])
    for k in ("observations", "next_observations", "actions", "rewards"):
      assert rel_err(got[k].reshape(-1, 1), ref[k].reshape(-1, 1)).max() <= BACKEND_TOL, k
    for a, b in zip(mjx_info["episode_returns"], gym_info["episode_returns"]):
      np.testing.assert_allclose(a, b, rtol=BACKEND_TOL)
  # Auto-reset: after each fall the next row starts from init_qpos (no noise), while
  # next_observations holds the fallen state.
  s, t = np.nonzero(got["terminals"][:, :-1])
  assert len(t) >= 2
  init_obs = np.r_[mjx_b.env.mj_model.qpos0[1:], np.zeros(6)]
  np.testing.assert_allclose(got["observations"][s, t + 1], np.tile(init_obs, (len(t), 1)))
  assert (np.abs(got["next_observations"][s, t] - init_obs).max(1) > 1e-2).all()


def test_mjx_evaluate_matches_gymnasium(hopper_backends):
  mjx_b, gym_b = hopper_backends
  params = linear_params(mjx_b.spec, 2, seed=1)
  got = mjx_b.evaluate(LinearTanhPolicy(), params, 3, seed=5)
  ref = gym_b.evaluate(LinearTanhPolicy(), params, 3, seed=5)
  assert got.shape == ref.shape == (2, 3)
  np.testing.assert_allclose(got, ref, rtol=BACKEND_TOL)
