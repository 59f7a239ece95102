"""The fused Pallas critic kernels (Pallas interpret mode on the CPU) against the plain MLP.

Tolerances: float32 results differ from the plain path only by summation order (row tiles, split
and column-block partials summed outside), so each leaf must agree within 1e-5 of its largest
entry (float32 eps is 6e-8; sums of at most a few hundred terms stay near 1e-6). bfloat16 dot
inputs carry 8 bits of mantissa (relative 4e-3 per rounding): q within 1e-2, the gradients
compared with the XLA path's own bfloat16 error.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_q.agents.gcql import GCQLLearner
from adaptive_q.config import make_config
from adaptive_q.kernels import fused_mlp
from adaptive_q.networks import Critic
from tests.test_learner import ACT, CFG, OBS, make_batch


def ensemble(din, hidden, groups, seed=0):
  """Critic params (ACT of the din inputs are the action) with non-zero biases, and rows."""
  critic = Critic(hidden)
  params = critic.init(jax.random.PRNGKey(seed), groups, din - ACT, ACT)
  keys = iter(jax.random.split(jax.random.PRNGKey(seed + 1), 8))
  params = jax.tree.map(lambda p: p + 0.1 * jax.random.normal(next(keys), p.shape), params)
  return critic, params


def value_and_vjp(f, params, weights):
  """(f(params), the gradient of sum(weights * f(params))) in one jitted call."""
  def both(p):
    q, vjp = jax.vjp(f, p)
    return q, vjp(weights)[0]
  return jax.jit(both)(params)


def plain(critic, params, rows, weights):
  """q and its weighted gradient from the plain ensemble (in the critic's compute dtype)."""
  return value_and_vjp(lambda p: critic.apply(p, rows[:, :-ACT], rows[:, -ACT:]), params, weights)


def fused(params, rows, weights, dtype=jnp.float32):
  """The same from the fused kernels."""
  return value_and_vjp(lambda p: fused_mlp.fused_critic_q(p, rows, dtype), params, weights)


def assert_close(got, want, scale):
  """Every leaf within `scale` of its largest entry."""
  for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
    g, w = np.asarray(g), np.asarray(w)
    assert g.shape == w.shape and np.all(np.isfinite(g))
    np.testing.assert_allclose(g, w, rtol=0, atol=scale * np.abs(w).max())


@pytest.mark.parametrize("din,hidden,groups,num_rows", [
    (14, (32, 32), 3, 96), (23, (64, 64), 3, 96), (14, (24, 40), 2, 70), (14, (256, 256), 2, 256)])
def test_q_and_all_six_gradients_equal_the_plain_mlp(din, hidden, groups, num_rows):
  critic, params = ensemble(din, hidden, groups)
  rows = jax.random.normal(jax.random.PRNGKey(2), (num_rows, din))
  weights = jax.random.normal(jax.random.PRNGKey(3), (groups, num_rows))
  (q, grads), (q_fused, grads_fused) = plain(critic, params, rows, weights), fused(params, rows,
                                                                                  weights)
  assert q_fused.shape == (groups, num_rows)
  assert_close(q_fused, q, 1e-5)
  assert_close(grads_fused, grads, 1e-5)
  assert sorted(grads_fused) == ["Dense_0", "Dense_1", "Dense_2"]


def test_bfloat16_dots_are_finite_and_no_worse_than_the_xla_bfloat16_path():
  """q within 1e-2 of its largest entry of the float32 one; each gradient leaf no further from
  the float32 gradient than the XLA path's own bfloat16 gradient is, plus 1e-2 of its largest
  entry (both move ReLU masks near 0 and lose up to ~10% on the first layer's gradient here)."""
  critic, params = ensemble(14, (64, 64), 3)
  rows = jax.random.normal(jax.random.PRNGKey(2), (96, 14))
  weights = jax.random.uniform(jax.random.PRNGKey(3), (3, 96))  # dq >= 0, as a softmax's
  q, grads = plain(critic, params, rows, weights)
  _, grads_xla = plain(dataclasses.replace(critic, dtype=jnp.bfloat16), params, rows, weights)
  q_bf16, grads_bf16 = fused(params, rows, weights, jnp.bfloat16)
  assert q_bf16.dtype == jnp.float32 and grads_bf16["Dense_1"]["kernel"].dtype == jnp.float32
  assert_close(q_bf16, q, 1e-2)
  for got, xla, want in zip(*map(jax.tree.leaves, (grads_bf16, grads_xla, grads))):
    scale = np.abs(want).max()
    assert np.all(np.isfinite(got))
    assert np.abs(got - want).max() <= np.abs(xla - want).max() + 1e-2 * scale


def test_padding_is_inert_whatever_it_holds():
  """Garbage in the padded rows and input columns of the rows changes neither q on the real rows
  nor any gradient entry of the real weights (the padded weights are zero, padded rows get dq = 0)."""
  din, h, groups, num_rows = 14, 32, 2, 40
  _, params = ensemble(din, (h, h), groups)
  tiles = fused_mlp.Tiles(fwd_rows=16, fwd_cols=16, bwd_rows=16, bwd_cols=16, splits=2)
  launches = fused_mlp._plan(num_rows, h, tiles, jnp.float32, True)
  rp, dp = launches[0].splits * launches[0].span, fused_mlp._width(din)
  assert rp > num_rows and dp > din
  (k1, c1), (k2, c2), (k3, _) = ((params[f"Dense_{i}"]["kernel"], params[f"Dense_{i}"]["bias"])
                                 for i in range(3))
  weights = (fused_mlp._pad(k1, (groups, dp, h)), c1, k2, c2, k3[..., 0])
  rows = fused_mlp._pad(jax.random.normal(jax.random.PRNGKey(2), (num_rows, din)), (rp, dp))
  junk = jnp.where(rows == 0, 7.0 * jax.random.normal(jax.random.PRNGKey(4), rows.shape), rows)
  dq = fused_mlp._pad(jax.random.normal(jax.random.PRNGKey(3), (groups, num_rows)), (groups, rp))

  def run(x):
    q, vjp = jax.vjp(lambda *w: fused_mlp._q(launches, *w, x), *weights)
    dw1, *rest = vjp(dq)
    return q[:, :num_rows], [dw1[:, :din], *rest]

  (q, grads), (q_junk, grads_junk) = run(rows), run(junk)
  np.testing.assert_array_equal(q_junk, q)
  for g, g_junk in zip(grads, grads_junk):
    np.testing.assert_allclose(g_junk, g, rtol=0, atol=1e-6 * np.abs(g).max())


def test_seeds_under_vmap_equal_one_call_each():
  critic, params = ensemble(14, (32, 32), 3)
  params = jax.tree.map(lambda p: jnp.stack([p, 0.5 * p]), params)
  rows = jax.random.normal(jax.random.PRNGKey(2), (2, 64, 14))
  loss = lambda p, x: jnp.sum(fused_mlp.fused_critic_q(p, x) ** 2)
  both = jax.vmap(jax.grad(loss))(params, rows)
  for s in range(2):
    one = jax.grad(loss)(jax.tree.map(lambda p: p[s], params), rows[s])
    assert_close(jax.tree.map(lambda p: p[s], both), one, 1e-6)


def cuda_text(dtype=jnp.float32) -> str:
  """The lowering for CUDA (Triton IR inside, no GPU needed) of the kernels' gradient at the
  paper's shapes: 5 critics of 256 x 2, 7,680 rows of 14 inputs, 2 seeds under vmap."""
  critic = Critic((256, 256))
  params = jax.vmap(lambda k: critic.init(k, 5, 11, 3))(jax.random.split(jax.random.PRNGKey(0), 2))
  loss = lambda p, x: jnp.sum(jax.vmap(
      lambda p, x: fused_mlp.fused_critic_q(p, x, dtype, interpret=False))(p, x))
  rows = jnp.zeros((2, 7680, 14))
  return jax.jit(jax.grad(loss)).trace(params, rows).lower(lowering_platforms=("cuda",)).as_text()


def test_the_kernels_lower_to_triton_for_a_gpu():
  """One forward and one backward kernel, grid (5 critics x 8 column blocks, 8 splits, 2 seeds);
  `using_tiles` sets the blocks of the kernels traced inside it."""
  for dtype in (jnp.float32, jnp.bfloat16):
    text = cuda_text(dtype)
    assert text.count("__gpu$xla.gpu.triton") == 2
    assert text.count("grid_x = 40 : i32, grid_y = 8 : i32, grid_z = 2 : i32") == 2
    assert 'name = "fused_critic_q_fwd"' in text and 'name = "fused_critic_q_bwd"' in text
  tiles = fused_mlp.Tiles.from_spec("bwd_cols=64/splits=4")
  assert tiles == dataclasses.replace(fused_mlp.Tiles(), bwd_cols=64, splits=4)
  with fused_mlp.using_tiles(tiles):
    text = cuda_text()
  assert "grid_x = 40 : i32, grid_y = 4 : i32" in text and "grid_x = 20 : i32, grid_y = 4" in text
  assert "grid_y = 8" in cuda_text()  # the defaults again outside the block


def test_one_gcql_update_with_the_kernels_equals_the_xla_one():
  """Two seeds, one with W = 1 (runs the penalty through the capacity block) and one with W = 0:
  the same new state from cql_kernel=pallas as from xla. Adam's first step is lr g / (|g| + eps),
  insensitive to float32 rounding of g unless |g| is near eps, hence 1e-6 absolute on the
  parameters (lr = 3e-4 steps)."""
  states, metrics = [], []
  for kernel in ("xla", "pallas"):
    learner = GCQLLearner(dataclasses.replace(CFG, cql_kernel=kernel), OBS, ACT, num_seeds=2)
    state = learner.init(jax.random.PRNGKey(0))
    batch = {k: np.stack([v, v[::-1]]) for k, v in make_batch(1).items()}
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    new, m = jax.jit(learner.step)(state, batch, jnp.array([1.0, 0.0]), keys)
    states.append(new)
    metrics.append(m)
  assert float(metrics[1]["cql_penalty"][0]) > 0 and float(metrics[1]["cql_penalty"][1]) == 0
  np.testing.assert_allclose(metrics[1]["cql_penalty"], metrics[0]["cql_penalty"], rtol=1e-5)
  for a, b in zip(jax.tree.leaves(states[1]), jax.tree.leaves(states[0])):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_config_takes_the_knob_and_refuses_what_it_cannot_fuse():
  assert make_config("hopper_random").agent.cql_kernel == "xla"
  assert make_config("hopper_random", overrides={"agent": {"cql_kernel": "pallas"}}).agent.cql_kernel == "pallas"
  with pytest.raises(ValueError, match="cql_kernel='triton' must be xla or pallas"):
    make_config("hopper_random", overrides={"agent": {"cql_kernel": "triton"}})
  with pytest.raises(ValueError, match=r"cql_kernel=pallas fuses critics of two hidden layers; "
                                       r"hidden_dims=\[256, 256, 256\]"):
    make_config("hopper_random", "cql", overrides={"agent": {"cql_kernel": "pallas"}})
