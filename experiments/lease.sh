#!/usr/bin/env bash
# A whole lease in one chain (issues 13 and 14), each stage in order, in the background:
#   1. the step profile (experiments/lease_profile.sh: XLA, pallas, acbed50 base, bf16)
#   2. the update benchmark at 1, 5, 20, 25 learners x float32 / bfloat16 x xla / pallas, then
#      issue 23's variant pack: gcql, gcql_wo, gcql_wg, gcql_wc x 3 seeds as one program against
#      a program per method (its `variant_pack` entry; about 2 more minutes, mostly 5 compiles)
#   3. the env benchmark: sequential host, worker pool and MJX at 5 and 25 learners
#   4. jobs of the queue's next campaign (`python -m experiments.paper next`: table1_random first,
#      then table1, the figures, table1_awac) until the lease's minutes run out
# Every poll copies what has finished into $OUT (at most 8 files), so a machine taken back
# loses only the stage in flight.
#   bash experiments/lease.sh start SECONDS   install the wheels, launch the chain, then poll
#   bash experiments/lease.sh poll SECONDS    wait up to SECONDS, then copy results to $OUT
# Carry build (the acbed50 step, experiments/baseline.sh) and .whl (BUILD.md "Running on a GPU").
# CAMPAIGN_MIN (default 15): minutes the campaign stage may use.
# The campaign's runs live in $J/results (outside the repo copy, which every call re-sends):
# the committed experiments/results/<campaign> of the one `next` names is copied there first
# (carry it to resume its checkpoints); each poll packs that campaign into $OUT/<campaign>.tgz.
set -u
J=/tmp/aq
export PYTHONPATH=/tmp/site:${PYTHONPATH:-} PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false \
  ADAPTIVE_Q_DATA=$J/datasets JAX_COMPILATION_CACHE_DIR=$J/jax_cache
if [ "$1" = start ]; then
  bash experiments/device.sh setup
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
  # the random datasets build on the CPU while the GPU profiles
  for t in hopper_random walker2d_random halfcheetah_random; do
    bash experiments/device.sh start data_$t python3 -m experiments.make_datasets --task=$t
  done
  mkdir -p $J/bench $J/results
  bash experiments/device.sh start chain bash -c "'bash experiments/lease_profile.sh > $J/prof.log 2>&1;
    python3 -m experiments.bench --algos=gcql --seeds=1,5,20,25 --dtypes=float32,bfloat16 \
      --cql_kernels=xla,pallas --capacity_variants=default --updates=500 --repeats=2 \
      --naive_updates=0 --variant_pack=gcql,gcql_wo,gcql_wg,gcql_wc --variant_seeds=3 \
      --out=$J/bench/bench_updates.json > $J/bench/bench_updates.log 2>&1;
    python3 -m experiments.bench_envs --parts=backends --envs=halfcheetah --backend_seeds=5,25 \
      --workers=4,8,15 --out=$J/bench/bench_envs.json > $J/bench/bench_envs.log 2>&1;
    for t in hopper_random walker2d_random halfcheetah_random; do while [ ! -f $J/data_\$t/rc ]; do sleep 2; done; done;
    C=\$(python3 -m experiments.paper next) && echo \$C > $J/campaign_name &&
    { [ ! -d experiments/results/\$C ] || [ -d $J/results/\$C ] ||
      cp -r experiments/results/\$C $J/results/; } &&
    python3 -m experiments.campaign run --campaign=\$C --results_root=$J/results \
      --budget_min=\${CAMPAIGN_MIN:-15} --minutes=\${CAMPAIGN_MIN:-15}'"
fi
end=$(( $(date +%s) + $2 ))
while [ "$(date +%s)" -lt "$end" ] && [ ! -f $J/chain/rc ]; do sleep 5; done
for d in $J/*/; do [ -f "$d/log" ] && { echo "== $(basename $d) rc=$(cat $d/rc 2>/dev/null || echo running)"; tail -n 3 "$d/log" | cut -c1-300; }; done
grep -h "wall\|upd/s" $J/prof.log 2>/dev/null | tail -20
tar -C $J -czf "$OUT/measured.tgz" --exclude='*.xplane.pb.gz' prof prof.log bench 2>/dev/null
tar -C $J -czf "$OUT/traces.tgz" $(cd $J && find prof -name '*.xplane.pb.gz' 2>/dev/null) 2>/dev/null
C=$(cat $J/campaign_name 2>/dev/null)
[ -n "$C" ] && [ -d "$J/results/$C" ] && python3 -m experiments.campaign pack \
  --campaign="$C" --results_root=$J/results --logs=$J --out="$OUT/$C.tgz" --max_checkpoint_mib=14
ls -la "$OUT"
