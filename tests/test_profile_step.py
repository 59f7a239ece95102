"""experiments.profile_step: the trace reduction's arithmetic, and one tiny case on the CPU."""
import gzip
import json
import os
import subprocess
import sys

from experiments.trace_table import kind_of, union_ns

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_union_of_kernel_intervals():
  # [0,10) and [5,12) overlap -> 12; [20,25) apart -> 5; [21,22) inside it -> 0; total 17
  assert union_ns([(20, 25), (0, 10), (5, 12), (21, 22)]) == 17
  assert union_ns([]) == 0


def test_kernel_kinds():
  assert kind_of("sm90_xmma_gemm_f32f32_tf32f32_f32_tn_n_tilesize128x128x32") == "matmul"
  assert kind_of("loop_add_fusion_3") == "xla_fusion"
  assert kind_of("Memcpy DtoH") == "copy"


def test_the_pallas_kernels_have_their_own_kind():
  """Every name the project's pallas_call give (and XLA's __N copies of it), as the 2026-12-24
  H100 trace shows them, is kind pallas, not xla_fusion."""
  import re
  source = open(os.path.join(REPO, "adaptive_q", "kernels", "fused_mlp.py")).read()
  names = re.findall(r'name="(\w+)"\)', source)
  assert names == ["fused_critic_q_fwd", "fused_critic_q_bwd"]
  for name in names + ["fused_critic_q_bwd__1", "fused_critic_q_fwd__2"]:
    assert kind_of(name) == "pallas", name
  assert kind_of("gemm_fusion_dot_43") == "matmul" and kind_of("input_reduce_fusion_6") == "xla_fusion"


def test_one_case_and_its_pallas_and_base_variants_on_the_cpu(tmp_path):
  """cql:1:always fails (a variant of GCQL's CQL block): its row records why, the cases after it
  still run; cql:1 (CQL's own learner) profiles, redq:1 without the CQL block; the base variant runs the copy
  experiments/baseline.sh made (of HEAD here) and names its commit."""
  subprocess.run(["bash", "experiments/baseline.sh", "HEAD", str(tmp_path / "base")], cwd=REPO,
                 check=True, capture_output=True)
  out = subprocess.run([sys.executable, "-m", "experiments.profile_step",
                        "--cases=cql:1:always,cql:1,redq:1,gcql:1,gcql:1:pallas,gcql:1:base", "--updates=2",
                        "--repeats=1", "--dataset_size=500", "--profile=quick",
                        f"--baseline_dir={tmp_path / 'base'}", f"--out_dir={tmp_path}"], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 1, out.stderr[-2000:]
  failed, cql, redq, case, fused, base = json.load(open(tmp_path / "profile.json"))["cases"]
  head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                        check=True).stdout.strip()
  assert (base["code"], base["ref"], case["code"], case["ref"]) == ("base", head, "current", None)
  from adaptive_q.config import make_config
  from experiments.bench import model_flops
  config = make_config("hopper_random", "gcql", "quick")  # XLA's count: one update with CQL
  one = model_flops(config.agent, config.replay.batch_size, 11, 3, 1.0)
  assert 1.0 < case["xla_flops_one_update"] / one < 1.15 and case["xla_bytes_one_update"] > 0
  assert failed["case"] == "cql:1:always" and "variant always is GCQL's CQL block" in failed["error"]
  assert "failed: cql:1:always" in out.stdout
  # the cql preset penalises every update (W = 1) and has no CQL block sizes
  assert (cql["algo"], cql["cql_fraction"], cql["capacities"]) == ("cql", 1.0, [])
  assert cql["xla_flops_one_update"] > 0 and cql["wall_us_per_update"] > 0
  # redq never pays the penalty: its program has no CQL block (gcql.NEVER_PENALISED)
  assert (redq["capacities"], redq["cql_fraction"], case["capacities"]) == ([0], 0.0, [0, 1])
  assert (fused["case"], fused["cql_kernel"], case["cql_kernel"]) == ("gcql:1:pallas", "pallas", "xla")
  assert case["case"] == "gcql:1" and case["updates_per_call"] == 2 and case["wall_us_per_update"] > 0
  assert abs(case["updates_per_s_total"] - 1e6 / case["wall_us_per_update"]) < 1  # one learner
  assert any(p["name"].startswith("/host") for p in case["planes"])  # the trace was read
  with gzip.open(tmp_path / "hlo_gcql_1.txt.gz", "rt") as f:
    assert "ENTRY" in f.read()


def test_bench_records_a_failed_case_and_writes_its_json(tmp_path):
  """A case refused before compiling (an unknown cql_kernel) is a row with its error, exit 1."""
  path = tmp_path / "bench.json"
  out = subprocess.run([sys.executable, "-m", "experiments.bench", "--algos=gcql", "--seeds=1",
                        "--cql_kernels=nokernel", "--naive_updates=0", "--profile=quick",
                        "--dataset_size=500", f"--out={path}"], cwd=REPO, capture_output=True,
                       text=True, timeout=300)
  assert out.returncode == 1, out.stderr[-2000:]
  (row,) = json.load(open(path))["fused"]
  assert row["cql_kernel"] == "nokernel" and row["num_seeds"] == 1 and "nokernel" in row["error"]


def test_kernel_resources_writes_each_kernels_triton_ir(tmp_path):
  """experiments.kernel_resources' first step (the second needs the triton package)."""
  from experiments import kernel_resources
  kernel_resources.lower(str(tmp_path), ["default"])
  cases = json.load(open(tmp_path / "cases.json"))
  assert len(cases) == 8 and cases["w23_bfloat16_default_bwd"]["warps"] == 8
  assert all('"tt.dot"' in (tmp_path / f"{name}.ttir").read_text() for name in cases)
