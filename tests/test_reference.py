"""One update of `gcql`, `cql` and `redq_online` against NumPy transliterations of the original code.

Each reference follows the structure of the code it names (which parameters and which temperature
each term sees, the order of the steps, the loss scale, the constants of its D4RL MuJoCo setting),
in float64, and shares nothing with adaptive_q's learners: it gets the same fixed weights and the
same random draws (normal and uniform arrays and REDQ's target subset, drawn from the learner's keys
by `gcql_draws` / `cql_draws`), computes every loss term, and takes each term's gradient by
central finite differences of its NumPy value. The learners run with plain SGD of step LR instead
of Adam (test-only subclasses), so the gradient a learner applied is (old - new) / LR.
  redq_reference  redq/algos/redq_sac.py REDQSACAgent.train, one i_update (watchernyu/REDQ)
  cql_reference   d4rl/rlkit/torch/sac/cql.py CQLTrainer.train_from_torch (aviralkumar2907/CQL)
  gcql_reference  eq. 3-5 with Algorithm 1 lines 23-24: REDQ's critic loss + W alpha times the CQL
                  code's min-Q loss, then the policy step on the updated critics.
Every test also checks that the reference of the other convention (pre- vs post-update critics,
old vs new temperature, log-std floor) would not pass, so each one can fail.
"""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy.special import logsumexp

from adaptive_q.agents.cql import CQLLearner
from adaptive_q.config import make_config
from adaptive_q.agents.gcql import GCQLLearner

OBS, ACT, B, K = 4, 3, 8, 3  # ACT = hopper's, so the presets' per-env values apply
LR = 0.05
LOG_2PI = np.log(2 * np.pi)


# ---- NumPy pieces of rlkit / REDQ's networks ------------------------------------------------
def mlp(p, x):
  n = len(p)
  for i in range(n):
    x = x @ p[f"Dense_{i}"]["kernel"] + p[f"Dense_{i}"]["bias"]
    if i < n - 1:
      x = np.maximum(x, 0.0)
  return x


def q_values(critics, obs, act):
  """Every critic of stacked params (leading critic axis) at (obs, act) -> [N, ...]."""
  x = np.concatenate([obs, act], -1)
  n = critics["Dense_0"]["kernel"].shape[0]
  return np.stack([mlp({k: {j: v[i] for j, v in layer.items()} for k, layer in critics.items()},
                       x)[..., 0] for i in range(n)])


def policy(actor, obs, eps, log_std_min):
  """TanhGaussianPolicy.forward, reparameterised u = mean + std eps: (tanh u, log pi), with
  Normal(mean, std).log_prob(u) - log(1 - tanh(u)^2) in its exact form."""
  mean, log_std = np.split(mlp(actor, obs), 2, -1)
  log_std = np.clip(log_std, log_std_min, 2.0)
  std = np.exp(log_std)
  u = mean + std * eps
  normal = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * LOG_2PI
  return np.tanh(u), (normal - 2 * (np.log(2) - u - np.logaddexp(0, -2 * u))).sum(-1)


def data_log_prob(actor, obs, actions, log_std_min):
  """The CQL repo's TanhGaussianPolicy.log_prob (rlkit/torch/sac/policies.py)."""
  raw = 0.5 * np.log(np.maximum(1 + actions, 1e-6) / np.maximum(1 - actions, 1e-6))
  mean, log_std = np.split(mlp(actor, obs), 2, -1)
  mean, log_std = np.clip(mean, -9.0, 9.0), np.clip(log_std, log_std_min, 2.0)
  normal = -0.5 * ((raw - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * LOG_2PI
  return (normal - np.log(1 - actions * actions + 1e-6)).sum(-1)


def min_q_losses(critics, actor, batch, d, log_std_min, temp=1.0):
  """cql.py min_q_version 3 per critic, over min_q_weight: logsumexp(cat / temp).mean() * temp -
  q_pred.mean(); cat = [q_rand - log 0.5^A, q_next - log pi(s'), q_curr - log pi(s)] -> [N]."""
  obs = np.repeat(batch["observations"][:, None], K, 1)
  next_obs = np.repeat(batch["next_observations"][:, None], K, 1)
  curr, curr_log_pi = policy(actor, obs, d["eps_pi"], log_std_min)
  new_curr, new_log_pi = policy(actor, next_obs, d["eps_pi_next"], log_std_min)
  cat = np.concatenate([q_values(critics, obs, d["rand"]) - np.log(0.5 ** ACT),
                        q_values(critics, obs, new_curr) - new_log_pi,
                        q_values(critics, obs, curr) - curr_log_pi], -1)
  q_pred = q_values(critics, batch["observations"], batch["actions"])
  return (logsumexp(cat / temp, axis=-1) * temp).mean(-1) - q_pred.mean(-1)


def fd_grad(f, tree, h=1e-6):
  """Central differences of the scalar f(tree) for every element of a dict tree of arrays."""
  tree = jax.tree.map(lambda x: np.array(x, np.float64), tree)
  grads = jax.tree.map(np.zeros_like, tree)
  for leaf, grad in zip(jax.tree.leaves(tree), jax.tree.leaves(grads)):
    for i in np.ndindex(leaf.shape):
      x = leaf[i]
      leaf[i] = x + h
      up = f(tree)
      leaf[i] = x - h
      down = f(tree)
      leaf[i] = x
      grad[i] = (up - down) / (2 * h)
  return grads


# ---- the references -------------------------------------------------------------------------
def redq_reference(p, batch, d, due, log_std_min=-20.0, actor_critics=None):
  """REDQSACAgent.train, one i_update (gamma 0.99, polyak 0.995, num_min 2, target entropy
  'mbpo' = -1 for Hopper, LOG_SIG_MIN -20). The policy loss is formed before the Q step, from
  q_net_list as it is then; the Q loss is MSE over the [B, N] predictions times N."""
  alpha = np.exp(p["log_alpha"])
  a_next, log_pi_next = policy(p["actor"], batch["next_observations"], d["eps_next"], log_std_min)
  q_next = q_values(p["target_critic"], batch["next_observations"], a_next)[d["subset"]]
  y = batch["rewards"] + 0.99 * (1 - batch["dones"]) * (q_next.min(0) - alpha * log_pi_next)

  def q_loss(critics):
    q = q_values(critics, batch["observations"], batch["actions"])
    return np.mean((q - y) ** 2) * q.shape[0]

  critics = p["critic"] if actor_critics is None else actor_critics

  def policy_loss(actor):
    a, log_pi = policy(actor, batch["observations"], d["eps_actor"], log_std_min)
    return np.mean(alpha * log_pi - q_values(critics, batch["observations"], a).mean(0))

  log_pi = policy(p["actor"], batch["observations"], d["eps_actor"], log_std_min)[1]
  out = dict(bellman=q_loss(p["critic"]), critic_grad=fd_grad(q_loss, p["critic"]),
             actor_loss=policy_loss(p["actor"]))
  if due:
    out.update(actor_grad=fd_grad(policy_loss, p["actor"]), alpha_grad=-np.mean(log_pi - 1.0))
  return out


def gcql_reference(p, batch, d, w, post_update=True):
  """GCQL: REDQ's Q loss (N = 5, M = 2, entropy in the target) + W cql_alpha sum_i min-Q loss_i
  (cql_alpha 10 in min_q_weight units, CQL(H) as the CQL code's min_q_version 3); then the policy
  (mean over the N critics, the temperature before its step) on the critics after the SGD step."""
  alpha = np.exp(p["log_alpha"])
  a_next, log_pi_next = policy(p["actor"], batch["next_observations"], d["eps_next"], -5.0)
  q_next = q_values(p["target_critic"], batch["next_observations"], a_next)[d["subset"]]
  y = batch["rewards"] + 0.99 * (1 - batch["dones"]) * (q_next.min(0) - alpha * log_pi_next)

  def bellman(critics):
    return np.mean((q_values(critics, batch["observations"], batch["actions"]) - y) ** 2) * 5

  def critic_loss(critics):
    return bellman(critics) + w * 10.0 * min_q_losses(critics, p["actor"], batch, d, -5.0).sum()

  critic_grad = fd_grad(critic_loss, p["critic"])
  critics = (jax.tree.map(lambda c, g: c - LR * g, p["critic"], critic_grad) if post_update
             else p["critic"])

  def policy_loss(actor):
    a, log_pi = policy(actor, batch["observations"], d["eps_actor"], -5.0)
    return np.mean(alpha * log_pi - q_values(critics, batch["observations"], a).mean(0))

  log_pi = policy(p["actor"], batch["observations"], d["eps_actor"], -5.0)[1]
  return dict(bellman=bellman(p["critic"]),
              penalty=w * 10.0 * min_q_losses(p["critic"], p["actor"], batch, d, -5.0).sum(),
              critic_grad=critic_grad, actor_loss=policy_loss(p["actor"]),
              actor_grad=fd_grad(policy_loss, p["actor"]), alpha_grad=-np.mean(log_pi - ACT))


def cql_reference(p, batch, d, step, new_alpha=True, actor_critics=None):
  """train_from_torch with the README's MuJoCo setting (min_q_weight 10, Lagrange off,
  deterministic backup, policy_eval_start 40000, LOG_SIG_MIN -5): the alpha step first and its
  new value in the policy loss; the policy loss's forward on qf1, qf2 before their step;
  q_target = r + (1 - d) 0.99 min(target_qf1, target_qf2)(s', a'); qf_i loss = MSE +
  min_q_weight min-Q loss_i."""
  obs, actions = batch["observations"], batch["actions"]
  _, log_pi = policy(p["actor"], obs, d["eps_actor"], -5.0)
  alpha_grad = -np.mean(log_pi - ACT)
  alpha = np.exp(p["log_alpha"] - LR * alpha_grad) if new_alpha else np.exp(p["log_alpha"])
  critics = p["critic"] if actor_critics is None else actor_critics
  cloning = step + 1 < 40_000  # _current_epoch < policy_eval_start

  def policy_loss(actor):
    a, log_pi = policy(actor, obs, d["eps_actor"], -5.0)
    value = (data_log_prob(actor, obs, actions, -5.0) if cloning
             else q_values(critics, obs, a).min(0))
    return np.mean(alpha * log_pi - value)

  a_next, _ = policy(p["actor"], batch["next_observations"], d["eps_next"], -5.0)
  q_next = q_values(p["target_critic"], batch["next_observations"], a_next).min(0)
  y = batch["rewards"] + (1 - batch["dones"]) * 0.99 * q_next

  def bellman(critics):
    return np.mean((q_values(critics, obs, actions) - y) ** 2, axis=-1).sum()

  def qf_loss(critics):
    return bellman(critics) + 10.0 * min_q_losses(critics, p["actor"], batch, d, -5.0).sum()

  return dict(bellman=bellman(p["critic"]),
              penalty=10.0 * min_q_losses(p["critic"], p["actor"], batch, d, -5.0).sum(),
              critic_grad=fd_grad(qf_loss, p["critic"]), actor_loss=policy_loss(p["actor"]),
              actor_grad=fd_grad(policy_loss, p["actor"]), alpha_grad=alpha_grad, alpha=alpha)


# ---- the learners, their fixed weights and draws --------------------------------------------
class SGDLearner(GCQLLearner):
  def _optimizers(self):
    return optax.sgd(LR), optax.sgd(LR), optax.sgd(LR)


def make_learner(algo, hidden=(8, 8)):
  config = make_config("hopper_random", algo, overrides={"agent": dict(
      hidden_dims=hidden, cql_num_actions=K)}).agent
  if algo != "cql":
    return SGDLearner(config, OBS, ACT)
  learner = CQLLearner(config, OBS, ACT)
  object.__setattr__(learner, "agent", SGDLearner(config, OBS, ACT))
  return learner


def fixed_state(learner, steps, seed=0):
  """Weights N(0, 0.5^2); target critics 0.8 x the critics plus noise; temperature 0.3; the last
  actor bias puts log std's first dimension near -7, below GCQL's and CQL's floor of -5 and above
  REDQ's -20."""
  r = np.random.default_rng(seed)
  state = learner.init(jax.random.PRNGKey(0))
  rand = lambda x: jnp.asarray(r.normal(scale=0.5, size=x.shape), jnp.float32)
  actor, critic = jax.tree.map(rand, state.actor), jax.tree.map(rand, state.critic)
  last = f"Dense_{len(learner.config.hidden_dims)}"
  actor[last]["bias"] = actor[last]["bias"].at[:, ACT].set(-7.0)
  target = jax.tree.map(lambda c: 0.8 * c + rand(c), critic)
  return state.replace(actor=actor, critic=critic, target_critic=target,
                       log_alpha=jnp.full((1,), np.log(0.3), jnp.float32),
                       steps=jnp.full((1,), steps, jnp.int32))


def make_batch(seed=1):
  r = np.random.default_rng(seed)
  actions = r.uniform(-0.9, 0.9, (B, ACT))
  actions[0, 0] = 1.0  # the edge of the box: rlkit's atanh clamp and 1e-6 (BC term)
  return dict(observations=r.normal(size=(B, OBS)), actions=actions, rewards=r.normal(size=B),
              next_observations=r.normal(size=(B, OBS)), dones=(np.arange(B) % 4 == 0) * 1.0)


def cql_sample_draws(key):
  k_rand, k_pi, k_next = jax.random.split(key, 3)
  return dict(rand=jax.random.uniform(k_rand, (B, K, ACT), minval=-1., maxval=1.),
              eps_pi=jax.random.normal(k_pi, (B, K, ACT)),
              eps_pi_next=jax.random.normal(k_next, (B, K, ACT)))


def gcql_draws(key, num_critics):
  """GCQLLearner.step's draws from a seed's key: (target, CQL, actor) keys; subset of M = 2."""
  k_target, k_cql, k_actor = jax.random.split(key, 3)
  k_action, k_subset = jax.random.split(k_target)
  return as_numpy(dict(cql_sample_draws(k_cql), eps_next=jax.random.normal(k_action, (B, ACT)),
                       subset=jax.random.choice(k_subset, num_critics, (2,), replace=False),
                       eps_actor=jax.random.normal(k_actor, (B, ACT))))


def cql_draws(key):
  """CQLLearner.step's draws from a seed's key: (actor, target, CQL) keys."""
  k_actor, k_target, k_cql = jax.random.split(key, 3)
  return as_numpy(dict(cql_sample_draws(k_cql), eps_actor=jax.random.normal(k_actor, (B, ACT)),
                       eps_next=jax.random.normal(k_target, (B, ACT))))


def as_numpy(tree):
  return jax.tree.map(lambda x: np.asarray(x, np.float64 if x.dtype.kind == "f" else x.dtype), tree)


def run_update(learner, state, batch, w, key):
  """One update of the learner; returns its metrics, new state and the applied gradients."""
  f32 = jax.tree.map(lambda x: jnp.asarray(x[None], jnp.float32), batch)
  new, metrics = jax.jit(learner.step)(state, f32, jnp.full((1,), w, jnp.float32), key[None])
  grad = lambda old, upd: (np.asarray(old, np.float64) - np.asarray(upd, np.float64))[0] / LR
  grads = {k: jax.tree.map(grad, getattr(state, k), getattr(new, k))
           for k in ("critic", "actor", "log_alpha")}
  return jax.tree.map(lambda x: np.asarray(x)[0], metrics), new, grads


def params(state):
  return as_numpy({k: jax.tree.map(lambda x: x[0], getattr(state, k))
                   for k in ("actor", "critic", "target_critic", "log_alpha")})


def close(got, want, rtol=1e-4):
  """Every leaf equal within rtol of its largest |element|."""
  for g, e in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
    np.testing.assert_allclose(g, e, rtol=rtol, atol=rtol * np.abs(e).max())


def differs(got, want, rtol=1e-4):
  try:
    close(got, want, rtol)
  except AssertionError:
    return True
  return False


# ---- the tests ------------------------------------------------------------------------------
@pytest.mark.parametrize("w", [0.0, 1.0])
def test_gcql_update_matches_its_reference(w):
  learner, key, batch = make_learner("gcql"), jax.random.PRNGKey(3), make_batch()
  state = fixed_state(learner, steps=0)
  metrics, new, grads = run_update(learner, state, batch, w, key)
  p, d = params(state), gcql_draws(key, 5)
  ref = gcql_reference(p, batch, d, w)
  np.testing.assert_allclose([metrics["bellman_loss"], metrics["cql_penalty"], metrics["actor_loss"]],
                             [ref["bellman"], ref["penalty"], ref["actor_loss"]], rtol=1e-5)
  assert (ref["penalty"] > 1.0) == (w > 0)
  close(grads["critic"], ref["critic_grad"])
  close(grads["actor"], ref["actor_grad"])
  np.testing.assert_allclose(grads["log_alpha"], ref["alpha_grad"], rtol=1e-4)
  close(params(new)["target_critic"], jax.tree.map(lambda t, c: 0.995 * t + 0.005 * c,
                                                   p["target_critic"], params(new)["critic"]))
  assert differs(grads["actor"], gcql_reference(p, batch, d, w, post_update=False)["actor_grad"])


@pytest.mark.parametrize("cloning", [True, False])
def test_cql_update_matches_the_cql_code(cloning):
  learner, key, batch = make_learner("cql", (8, 8, 8)), jax.random.PRNGKey(4), make_batch(2)
  steps = 0 if cloning else 39_999  # update 40,000 is the first one on Q: 40000 < 40000 is false
  state = fixed_state(learner, steps, seed=1)
  metrics, new, grads = run_update(learner, state, batch, 1.0, key)
  p, d = params(state), cql_draws(key)
  ref = cql_reference(p, batch, d, steps)
  np.testing.assert_allclose([metrics["bellman_loss"], metrics["cql_penalty"], metrics["actor_loss"],
                              metrics["alpha"]],
                             [ref["bellman"], ref["penalty"], ref["actor_loss"], ref["alpha"]],
                             rtol=1e-5)
  assert metrics["behavior_cloning"] == float(cloning)
  close(grads["critic"], ref["critic_grad"])
  close(grads["actor"], ref["actor_grad"])
  np.testing.assert_allclose(grads["log_alpha"], ref["alpha_grad"], rtol=1e-4)
  if cloning:  # the cloned log-likelihood (~1e4 at the std floor) would hide the temperature's step
    assert differs(grads["actor"], cql_reference(p, batch, d, 40_000)["actor_grad"])
  else:
    assert differs(grads["actor"], cql_reference(p, batch, d, steps, new_alpha=False)["actor_grad"])
    post = params(new)["critic"]
    assert differs(grads["actor"], cql_reference(p, batch, d, steps, actor_critics=post)["actor_grad"])


@pytest.mark.parametrize("due", [True, False])
def test_redq_online_update_matches_the_redq_code(due):
  """Policy delay 20: update 20 (steps 19 before it) moves the actor and temperature; update 1
  only the critics."""
  learner, key, batch = make_learner("redq_online"), jax.random.PRNGKey(5), make_batch(3)
  state = fixed_state(learner, steps=19 if due else 0, seed=2)
  metrics, new, grads = run_update(learner, state, batch, 0.0, key)
  p, d = params(state), gcql_draws(key, 10)
  ref = redq_reference(p, batch, d, due)
  np.testing.assert_allclose([metrics["bellman_loss"], metrics["cql_penalty"], metrics["actor_loss"]],
                             [ref["bellman"], 0.0, ref["actor_loss"]], rtol=1e-5)
  close(grads["critic"], ref["critic_grad"])
  if not due:
    for k in ("actor", "log_alpha"):
      assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(getattr(new, k)),
                                                      jax.tree.leaves(getattr(state, k))))
    return
  close(grads["actor"], ref["actor_grad"])
  np.testing.assert_allclose(grads["log_alpha"], ref["alpha_grad"], rtol=1e-4)
  post = params(new)["critic"]
  assert differs(grads["actor"], redq_reference(p, batch, d, True, actor_critics=post)["actor_grad"])
  assert differs(grads["actor"], redq_reference(p, batch, d, True, log_std_min=-5.0)["actor_grad"])


def test_policy_update_delay_counts_every_update():
  """Over 40 updates from scratch the actor moves at updates 20 and 40 only (REDQ: once per 20
  Q updates, at the last of them), the critics at every one."""
  learner = make_learner("redq_online")
  state = learner.init(jax.random.PRNGKey(0))
  batch = jax.tree.map(lambda x: jnp.asarray(x[None], jnp.float32), make_batch())
  step, moved = jax.jit(learner.step), []
  for i in range(40):
    new, _ = step(state, batch, jnp.zeros(1), jax.random.PRNGKey(i)[None])
    assert not np.array_equal(new.critic["Dense_0"]["kernel"], state.critic["Dense_0"]["kernel"])
    if not np.array_equal(new.actor["Dense_0"]["kernel"], state.actor["Dense_0"]["kernel"]):
      moved.append(i + 1)
    state = new
  assert moved == [20, 40]
