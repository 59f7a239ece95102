#!/usr/bin/env bash
# One short lease (2026-12-15): the step profile first, then GCQL hopper_random seed 0 of the
# table1_random campaign until --max_minutes (it checkpoints every iteration and resumes later).
#   bash experiments/lease_now.sh start SECONDS   install, launch, then as poll
#   bash experiments/lease_now.sh poll SECONDS    wait, then $OUT/prof.tgz and $OUT/table1_random.tgz
set -u
phase=$1; secs=$2; run_min=${RUN_MIN:-9}
source_env() { export PYTHONPATH=/tmp/site:${PYTHONPATH:-} PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false \
  ADAPTIVE_Q_DATA=/tmp/aq/datasets JAX_COMPILATION_CACHE_DIR=/tmp/aq/jax_cache; }
source_env
if [ "$phase" = start ]; then
  bash experiments/device.sh setup
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
  bash experiments/device.sh start data python3 -c "from adaptive_q.data.registry import get_dataset; print(get_dataset('hopper_random', progress=False))"
  bash experiments/device.sh start prof bash experiments/lease_profile.sh
  bash experiments/device.sh start t1 bash -c "'while [ ! -f /tmp/aq/prof/rc ] || [ ! -f /tmp/aq/data/rc ]; do sleep 2; done; python3 -m experiments.run --config=hopper_random --algo=gcql --profile=paper --num_seeds=1 --seed=0 --workdir=experiments/results/table1_random/hopper_random/gcql/s0 --noprogress --max_minutes=$run_min'"
fi
end=$(( $(date +%s) + secs ))
while [ "$(date +%s)" -lt "$end" ] && [ ! -f /tmp/aq/t1/rc ]; do sleep 5; done
for d in /tmp/aq/*/; do [ -f "$d/log" ] && { echo "== $(basename $d) rc=$(cat $d/rc 2>/dev/null || echo running)"; tail -n 3 "$d/log" | cut -c1-300; }; done
tar -C /tmp/aq -czf "$OUT/prof.tgz" --exclude='*.xplane.pb.gz' prof
tar -C /tmp/aq -czf "$OUT/traces.tgz" $(cd /tmp/aq && find prof -name '*.xplane.pb.gz') 2>/dev/null
[ -d experiments/results/table1_random ] && python3 -m experiments.campaign pack --campaign=table1_random \
  --logs=/tmp/aq --out="$OUT/table1_random.tgz" --max_checkpoint_mib=14
ls -la "$OUT"
