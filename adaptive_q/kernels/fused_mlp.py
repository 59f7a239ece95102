r"""Q of the CQL rows for the critic ensemble as fused Pallas (Triton) kernels.

`fused_critic_q(params, rows)` is `Critic.apply` of a two-hidden-layer ensemble on rows [R, Din]
shared by its N critics (the CQL(H) rows: each state with each of its sampled actions), with a
`jax.custom_vjp` whose forward and backward kernels never write the [R, H] activations to HBM:
the backward recomputes them from the rows. Gradients go to the six parameter leaves only; the
rows get a zero cotangent (they are sampled actions under stop_gradient, and observations).

Names: G groups (critics; `vmap` over seeds adds a grid axis, as the Pallas batching rule does),
x the rows zero-padded to Dp columns, the layers
    z1 = x W1 + b1,  h1 = relu(z1)   [R, H1]      z2 = h1 W2 + b2,  h2 = relu(z2)   [R, H2]
    q = h2 w3 + b3                   [R]
and, for the backward given dq [R], dz2 = dq w3 * (z2 > 0), dh1 = dz2 W2^T, dz1 = dh1 * (z1 > 0).

Both kernels run on the grid (G, H2 / C column blocks of layer 2, S row splits); each program
loops (`fori_loop`) over its split's rows in tiles of T, holding its W2[:, block] [H1, C] (and
W1, the biases, w3[block]) on chip for the whole loop:
  forward   z1 and h1 (full width), z2[:, block]; writes its partial q_block = h2[:, block] w3[block]
            [R]; the column blocks' partials are summed outside.
  backward  recomputes z1, h1, z2[:, block] and accumulates over its rows
              dW2[:, block] += h1^T dz2[:, block]           db2[block], dw3[block] (row sums)
              dW1 += x^T (dz2[:, block] W2[:, block]^T * (z1 > 0)),  db1 likewise
            The dW1 / db1 parts of the column blocks add up to the true ones because dz1 is linear
            in dz2 for a fixed mask (z1 > 0). It writes per-(split, block) partials, summed outside.
  b3 is added, and db3 = sum dq taken, by XLA outside the kernels.
A 256 x 256 float32 dW2 never sits in one program: each holds [H1, C] of it (32 KB at C = 32).
Defaults (`Tiles`): forward T = 64, C = 32, 4 warps; backward T = 32, C = 32, 8 warps; S = 8.

Cost per row and critic, H1 = H2 = H, with Bf = H / C_fwd and Bb = H / C_bwd column blocks (the
first layer, 2 Dp H, is recomputed per block; its dW1 part, 2 Dp H, is accumulated per block):
  plain XLA path  6 H^2 + 4 Din H              (3 layer-2 GEMM equivalents: forward, dW2, dh1)
  these kernels   8 H^2 + (2 Bf + 4 Bb) Dp H   (4: forward, recomputed z2, dW2, dh1; + layer 1)
At H = 256, Bf = Bb = 8: 0.72 MFLOP (Dp = 16, hopper) / 0.92 (Dp = 32, halfcheetah) against
0.41 / 0.42, i.e. 1.8x / 2.2x the FLOPs: 28 GFLOP instead of 16 per penalised update of one seed
(N = 5, R = 7,680). Recomputing the first layer per block is the price of small blocks (shared
memory, registers); the alternative, one h1 per row tile looping over all of W2, re-reads W2
(256 KB) from L2 for every 64 rows (~150 MB per seed and kernel).
HBM bytes per critic (float32, R = 7,680, H = 256, S = 8): the plain path moves each [R, H]
tensor (7.9 MB) about 12 times (~94 MB, an estimate the first GPU profile checks); here the rows (R Dp 4 B
= 0.5 MB per seed, shared by the critics), dq and q (31 KB; q as Bf partials, 0.25 MB), and the
backward's partials (S H^2 4 B = 2.1 MB for dW2, S Bb Dp H 4 B = 1 MB for dW1) written once and
read once by the sums: ~7 MB. Weights come from L2 once per program (G x blocks x S programs).
So where the plain path is memory-bound (~160 us of HBM per seed at 3 TB/s), this one is
compute-bound (~70 us of TF32 at 400 TFLOP/s, half that in bf16): a win only if the Triton dots
reach a fair fraction of the matmul peak. Not yet measured on a GPU.

f32 dots run as TF32 (Triton's default, like XLA's) unless jax_default_matmul_precision asks for
full float32; with dtype bfloat16 the dot inputs are bf16 and every dot accumulates in f32. All
elementwise work and every accumulator is float32.

Padding is inert: Din, H1 and H2 are padded with zeros to powers of two >= 16 (Triton's block
rule), so padded inputs meet zero weight rows and padded hidden units stay at relu(0) = 0 with
zero outgoing weights; padded rows get dq = 0, so they add nothing to any gradient, whatever
they hold. On the CPU (`jax.default_backend() == "cpu"`) the kernels run in Pallas interpret mode.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
from typing import Any, Optional

import chex
import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu


@dataclasses.dataclass(frozen=True)
class Tiles:
  """Block sizes (powers of two) and warps of the two kernels; tuning points for a GPU lease.

  The defaults fit an H100 with margin as Triton 3.9 compiles them for sm_90a
  (experiments.kernel_resources; XLA's bundled Triton may differ): forward 52 / 72 KiB of shared
  memory at Dp = 16 / 32 in float32 (28 / 40 KiB bf16), backward 116 / 132 KiB (58 / 66 KiB), no
  register spills but 112 bytes in the float32 backward at Dp = 32. A backward of 64 rows x 64
  columns would need 224 / 240 KiB, over the H100's 227 KiB at Dp = 32.
  """
  fwd_rows: int = 64   # T, rows per loop step of the forward (M of its dots: a Hopper warpgroup)
  fwd_cols: int = 32   # C, layer-2 columns per forward program (its W2 block, [H1, C])
  bwd_rows: int = 32
  bwd_cols: int = 32   # the backward's C: its W2 block and dW2 block
  splits: int = 8      # S, row ranges per (group, block): the grid's parallelism beyond G x H2 / C
  fwd_warps: int = 4
  bwd_warps: int = 8

  @classmethod
  def from_spec(cls, spec: str) -> "Tiles":
    """'default', or fields to change from the defaults as name=value pairs joined by '/'
    (e.g. 'bwd_cols=64/splits=16')."""
    pairs = [] if spec == "default" else [p.split("=") for p in spec.split("/")]
    return cls(**{name: int(value) for name, value in pairs})


# Software pipelining depth of both kernels' row loops, whose only loads are a tile of rows and
# of dq (the weights are loaded before the loop). 1 compiles without spills at the defaults;
# 2 spills ~200-350 bytes in the bf16 forward, 3 adds ~8-16 KiB of shared memory (Triton 3.9).
NUM_STAGES = 1

_tiles_in_use = [Tiles()]  # the innermost `using_tiles` block's, last


@contextlib.contextmanager
def using_tiles(tiles: Tiles):
  """`tiles` for the kernels traced inside the block (experiments.bench --pallas_tiles)."""
  _tiles_in_use.append(tiles)
  try:
    yield
  finally:
    _tiles_in_use.pop()


@dataclasses.dataclass(frozen=True)
class _Launch:
  """One kernel's static plan: `splits` ranges of `span` rows, looped over in tiles of `rows`."""
  span: int
  splits: int
  rows: int
  cols: int
  warps: int
  dtype: Any
  precision: Any
  interpret: bool

  @property
  def tiles(self) -> int:
    """Loop steps per split."""
    return self.span // self.rows


def _width(d: int) -> int:
  """A dimension padded for Triton: a power of two, at least 16 (the smallest dot operand)."""
  return max(16, pl.next_power_of_2(d))


def _plan(num_rows: int, width: int, tiles: Tiles, dtype, interpret: bool):
  """(forward, backward) launches over the same splits of whole tiles of both kernels covering
  `num_rows` (no empty split); `width` is the padded H2 (a block is at most that wide)."""
  unit = max(tiles.fwd_rows, tiles.bwd_rows)
  total = pl.cdiv(num_rows, unit)
  per_split = pl.cdiv(total, tiles.splits)
  full = jax.config.jax_default_matmul_precision in ("highest", "float32")
  common = dict(span=per_split * unit, splits=pl.cdiv(total, per_split), dtype=dtype,
                precision=lax.Precision.HIGHEST if full else None, interpret=interpret)
  return (_Launch(rows=tiles.fwd_rows, cols=min(tiles.fwd_cols, width), warps=tiles.fwd_warps,
                  **common),
          _Launch(rows=tiles.bwd_rows, cols=min(tiles.bwd_cols, width), warps=tiles.bwd_warps,
                  **common))


def _dot(a, b, launch: _Launch, trans_a: bool = False, trans_b: bool = False):
  """a @ b (optionally transposed) with inputs in the compute dtype, accumulated in float32."""
  return plgpu.dot(a.astype(launch.dtype), b.astype(launch.dtype), trans_a, trans_b,
                   precision=launch.precision)


def _layers(x, w1, b1, w2, b2, launch: _Launch):
  """z1 [T, H1] and the block's z2 [T, C] of one row tile (pre-activations, float32)."""
  z1 = _dot(x, w1, launch) + b1[None, :]
  z2 = _dot(jnp.maximum(z1, 0.0), w2, launch) + b2[None, :]
  return z1, z2


def _tile(t, launch: _Launch):
  """The rows of loop step t inside a split's span."""
  return pl.ds(pl.multiple_of(t * launch.rows, launch.rows), launch.rows)


def _forward_kernel(x_ref, w1_ref, b1_ref, w2_ref, b2_ref, w3_ref, q_ref, *, launch: _Launch):
  """One (group, block, split): q_ref[r] = h2[r, block] . w3[block] for the split's rows."""
  w1, b1, w2, b2, w3 = w1_ref[...], b1_ref[...], w2_ref[...], b2_ref[...], w3_ref[...]

  def step(t, carry):
    r = _tile(t, launch)
    _, z2 = _layers(x_ref[r, :], w1, b1, w2, b2, launch)
    q_ref[r] = jnp.sum(jnp.maximum(z2, 0.0) * w3[None, :], axis=1)
    return carry

  lax.fori_loop(0, launch.tiles, step, 0)


def _backward_kernel(x_ref, w1_ref, b1_ref, w2_ref, b2_ref, w3_ref, dq_ref,
                     dw1_ref, db1_ref, dw2_ref, db2_ref, dw3_ref, *, launch: _Launch):
  """One (group, block, split): this block's share of every gradient over the split's rows."""
  w1, b1, w2, b2, w3 = w1_ref[...], b1_ref[...], w2_ref[...], b2_ref[...], w3_ref[...]

  def step(t, acc):
    dw1, db1, dw2, db2, dw3 = acc
    r = _tile(t, launch)
    x, dq = x_ref[r, :], dq_ref[r]
    z1, z2 = _layers(x, w1, b1, w2, b2, launch)
    dz2 = jnp.where(z2 > 0.0, dq[:, None] * w3[None, :], 0.0)
    dz1 = jnp.where(z1 > 0.0, _dot(dz2, w2, launch, trans_b=True), 0.0)
    return (dw1 + _dot(x, dz1, launch, trans_a=True), db1 + jnp.sum(dz1, axis=0),
            dw2 + _dot(jnp.maximum(z1, 0.0), dz2, launch, trans_a=True),
            db2 + jnp.sum(dz2, axis=0), dw3 + jnp.sum(jnp.maximum(z2, 0.0) * dq[:, None], axis=0))

  zeros = tuple(jnp.zeros(ref.shape, jnp.float32)
                for ref in (dw1_ref, db1_ref, dw2_ref, db2_ref, dw3_ref))
  out = lax.fori_loop(0, launch.tiles, step, zeros)
  for ref, value in zip((dw1_ref, db1_ref, dw2_ref, db2_ref, dw3_ref), out):
    ref[...] = value


def _weight_specs(dp: int, h1: int, cols: int):
  """BlockSpecs of W1, b1 (whole), W2[:, block], b2[block], w3[block] on grid (g, j, s)."""
  return [pl.BlockSpec((None, dp, h1), lambda g, j, s: (g, 0, 0)),
          pl.BlockSpec((None, h1), lambda g, j, s: (g, 0)),
          pl.BlockSpec((None, h1, cols), lambda g, j, s: (g, 0, j)),
          pl.BlockSpec((None, cols), lambda g, j, s: (g, j)),
          pl.BlockSpec((None, cols), lambda g, j, s: (g, j))]


def _forward(launch: _Launch, w1, b1, w2, b2, w3, x):
  """q [G, Rp] without b3: the kernel's per-block partials summed."""
  (g, dp, h1), h2, cols = w1.shape, w2.shape[2], launch.cols
  blocks = h2 // cols
  partial = pl.pallas_call(
      functools.partial(_forward_kernel, launch=launch),
      grid=(g, blocks, launch.splits),
      in_specs=[pl.BlockSpec((launch.span, dp), lambda g, j, s: (s, 0)),
                *_weight_specs(dp, h1, cols)],
      out_specs=pl.BlockSpec((None, None, launch.span), lambda g, j, s: (g, j, s)),
      out_shape=jax.ShapeDtypeStruct((g, blocks, x.shape[0]), jnp.float32),
      compiler_params=plgpu.CompilerParams(num_warps=launch.warps, num_stages=NUM_STAGES),
      interpret=launch.interpret, name="fused_critic_q_fwd")(x, w1, b1, w2, b2, w3)
  return partial.sum(axis=1)


def _backward(launch: _Launch, w1, b1, w2, b2, w3, x, dq):
  """(dW1, db1, dW2, db2, dw3) from dq [G, Rp]: the kernel's partials summed."""
  (g, dp, h1), h2, cols, splits = w1.shape, w2.shape[2], launch.cols, launch.splits
  blocks = h2 // cols
  f32 = functools.partial(jax.ShapeDtypeStruct, dtype=jnp.float32)
  parts = pl.pallas_call(
      functools.partial(_backward_kernel, launch=launch),
      grid=(g, blocks, splits),
      in_specs=[pl.BlockSpec((launch.span, dp), lambda g, j, s: (s, 0)),
                *_weight_specs(dp, h1, cols),
                pl.BlockSpec((None, launch.span), lambda g, j, s: (g, s))],
      out_specs=[pl.BlockSpec((None, None, None, dp, h1), lambda g, j, s: (g, s, j, 0, 0)),
                 pl.BlockSpec((None, None, None, h1), lambda g, j, s: (g, s, j, 0)),
                 pl.BlockSpec((None, None, h1, cols), lambda g, j, s: (g, s, 0, j)),
                 pl.BlockSpec((None, None, cols), lambda g, j, s: (g, s, j)),
                 pl.BlockSpec((None, None, cols), lambda g, j, s: (g, s, j))],
      out_shape=[f32((g, splits, blocks, dp, h1)), f32((g, splits, blocks, h1)),
                 f32((g, splits, h1, h2)), f32((g, splits, h2)), f32((g, splits, h2))],
      compiler_params=plgpu.CompilerParams(num_warps=launch.warps, num_stages=NUM_STAGES),
      interpret=launch.interpret, name="fused_critic_q_bwd")(x, w1, b1, w2, b2, w3, dq)
  dw1, db1, dw2, db2, dw3 = parts
  return dw1.sum((1, 2)), db1.sum((1, 2)), dw2.sum(1), db2.sum(1), dw3.sum(1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _q(launches, w1, b1, w2, b2, w3, x):
  """q [G, Rp] (no b3) of padded weights and rows; launches: (forward, backward) `_plan`."""
  return _forward(launches[0], w1, b1, w2, b2, w3, x)


def _q_fwd(launches, w1, b1, w2, b2, w3, x):
  return _forward(launches[0], w1, b1, w2, b2, w3, x), (w1, b1, w2, b2, w3, x)


def _q_bwd(launches, residuals, dq):
  return (*_backward(launches[1], *residuals, dq), None)  # None: the rows' cotangent is zero


_q.defvjp(_q_fwd, _q_bwd)


def _pad(x, shape):
  """x zero-padded at the end of each axis to `shape`."""
  return jnp.pad(x, [(0, s - d) for d, s in zip(x.shape, shape)])


def fused_critic_q(params, rows, dtype=jnp.float32, interpret: Optional[bool] = None,
                   tiles: Optional[Tiles] = None):
  """Q of every critic on every row: `params` of an MLP with two hidden layers, stacked on a
  critic axis (Dense_0..2 {kernel, bias} as `Critic.init` makes them), rows [R, Din] -> [N, R].

  `dtype` is the dot input dtype (float32 or bfloat16); `interpret` defaults to True on the CPU;
  `tiles` to those of `using_tiles`, else `Tiles()`.
  """
  chex.assert_equal(sorted(params), ["Dense_0", "Dense_1", "Dense_2"])
  (k1, c1), (k2, c2), (k3, c3) = ((params[f"Dense_{i}"]["kernel"], params[f"Dense_{i}"]["bias"])
                                  for i in range(3))
  (n, din, h1), h2, r = k1.shape, k2.shape[2], rows.shape[0]
  chex.assert_shape([rows, k1, c1, k2, c2, k3, c3],
                    [(r, din), (n, din, h1), (n, h1), (n, h1, h2), (n, h2), (n, h2, 1), (n, 1)])
  dp, h1p, h2p = _width(din), _width(h1), _width(h2)
  interpret = jax.default_backend() == "cpu" if interpret is None else interpret
  launches = _plan(r, h2p, tiles or _tiles_in_use[-1], dtype, interpret)
  rp = launches[0].splits * launches[0].span
  q = _q(launches, _pad(k1, (n, dp, h1p)), _pad(c1, (n, h1p)), _pad(k2, (n, h1p, h2p)),
         _pad(c2, (n, h2p)), _pad(k3[..., 0], (n, h2p)), _pad(rows.astype(jnp.float32), (rp, dp)))
  return q[:, :r] + c3
