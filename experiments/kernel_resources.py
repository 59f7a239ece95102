r"""Shared memory, registers and spills of the fused critic kernels on an H100, without a GPU.

    python -m experiments.kernel_resources lower --out_dir=/tmp/kr [--tiles=default,bwd_cols=64]
    TRITON_PY -m experiments.kernel_resources compile --out_dir=/tmp/kr

`lower` (this project's environment) lowers the gradient of `fused_critic_q` for CUDA at the
paper's shapes (N = 5 critics of 256 x 2, R = 7,680 rows) for obs + act widths 14 (hopper) and
23 (halfcheetah), float32 and bfloat16, and each `--tiles` spec (`Tiles.from_spec`), and writes
each kernel's Triton IR (`<case>_{fwd,bwd}.ttir`) with `cases.json` (its warps and stages).
`compile` runs in any Python that has `pip install triton` (it imports neither JAX nor absl, so
a separate virtual environment will do; hence argparse): it compiles each IR for sm_90a with
Triton and reads ptxas -v, printing one line per kernel and writing `resources.json`.

An approximation: on the GPU, XLA compiles the same IR with its own bundled Triton, whose
layouts and pipelining may differ from the pip release's. The H100 allows 227 KiB of shared
memory per block (232,448 bytes) and 255 registers per thread.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import subprocess

WIDTHS = (14, 23)                      # hopper 11 + 3, halfcheetah 17 + 6
H100_SHARED = 232_448


def lower(out_dir: str, specs: list[str]) -> None:
  """Writes the Triton IR of every (width, dtype, tiles) case and cases.json."""
  import jax
  import jax.numpy as jnp
  from jax._src.pallas.triton import pallas_call_registration as registration

  from adaptive_q.kernels import fused_mlp
  from adaptive_q.networks import Critic

  modules, lower_module = [], registration.lowering.lower_jaxpr_to_triton_module

  def keep(*args, **kwargs):  # the module jax serializes into the custom call, as text
    result = lower_module(*args, **kwargs)
    modules.append(result.module.operation.get_asm(print_generic_op_form=True))
    return result

  cases = {}
  registration.lowering.lower_jaxpr_to_triton_module = keep
  try:
    for width in WIDTHS:
      params = Critic((256, 256)).init(jax.random.PRNGKey(0), 5, width - 3, 3)
      for dtype in ("float32", "bfloat16"):
        for spec in specs:
          modules.clear()
          tiles = fused_mlp.Tiles.from_spec(spec)
          loss = lambda p, x: jnp.sum(fused_mlp.fused_critic_q(p, x, getattr(jnp, dtype),
                                                               interpret=False, tiles=tiles))
          jax.jit(jax.grad(loss)).trace(params, jnp.zeros((7680, width))).lower(
              lowering_platforms=("cuda",))
          cases.update(_write(out_dir, f"w{width}_{dtype}_{spec.replace('/', '_')}", modules,
                              tiles, dict(width=width, dtype=dtype, tiles=spec)))
  finally:
    registration.lowering.lower_jaxpr_to_triton_module = lower_module
  with open(os.path.join(out_dir, "cases.json"), "w") as f:
    json.dump(cases, f, indent=1)
  print(f"{len(cases)} kernels in {out_dir}")


def _write(out_dir: str, name: str, modules: list[str], tiles, case: dict) -> dict:
  """The forward and backward IR of one case as files; their cases.json entries."""
  from adaptive_q.kernels import fused_mlp
  out = {}
  for kernel, text, warps in zip(("fwd", "bwd"), modules, (tiles.fwd_warps, tiles.bwd_warps)):
    with open(os.path.join(out_dir, f"{name}_{kernel}.ttir"), "w") as f:
      f.write(text)
    out[f"{name}_{kernel}"] = {**case, "kernel": kernel, "warps": warps,
                               "stages": fused_mlp.NUM_STAGES}
  return out


def compile_all(out_dir: str) -> None:
  """Compiles every case of cases.json for sm_90a; prints and writes its resources."""
  import triton
  from triton.backends.compiler import GPUTarget

  ptxas = sorted(glob.glob(os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia",
                                        "bin", "ptxas*")))[-1]  # ptxas-blackwell reads newer PTX
  cases = json.load(open(os.path.join(out_dir, "cases.json")))
  for name, case in cases.items():
    path = os.path.join(out_dir, f"{name}.ttir")
    kernel = triton.compile(path, target=GPUTarget("cuda", 90, 32),
                            options={"num_warps": case["warps"], "num_stages": case["stages"]})
    with open(path + ".ptx", "w") as f:
      f.write(kernel.asm["ptx"])
    log = subprocess.run([ptxas, "-v", "--gpu-name", "sm_90a", path + ".ptx", "-o", os.devnull],
                         capture_output=True, text=True).stderr
    case.update(shared_bytes=kernel.metadata.shared,
                registers=int(re.search(r"Used (\d+) registers", log).group(1)),
                spill_bytes=int(re.search(r"(\d+) bytes spill stores", log).group(1)),
                wgmma=kernel.asm["ptx"].count("wgmma.mma_async"),
                mma_sync=kernel.asm["ptx"].count("mma.sync"))
    fits = "fits" if case["shared_bytes"] <= H100_SHARED else "OVER the H100's shared memory"
    print(f"{name:45s} shared {case['shared_bytes'] / 1024:6.1f} KiB ({fits}), registers "
          f"{case['registers']}, spills {case['spill_bytes']} B, wgmma {case['wgmma']}, "
          f"mma.sync {case['mma_sync']}", flush=True)
  with open(os.path.join(out_dir, "resources.json"), "w") as f:
    json.dump({"triton": triton.__version__, "ptxas": os.path.basename(ptxas), "cases": cases}, f,
              indent=1)


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("step", choices=("lower", "compile"))
  parser.add_argument("--out_dir", required=True)
  parser.add_argument("--tiles", default="default",
                      help="comma-separated Tiles specs, e.g. default,bwd_cols=64/splits=16")
  args = parser.parse_args()
  os.makedirs(args.out_dir, exist_ok=True)
  if args.step == "lower":
    lower(args.out_dir, args.tiles.split(","))
  else:
    compile_all(args.out_dir)


if __name__ == "__main__":
  main()
