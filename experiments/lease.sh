#!/usr/bin/env bash
# A whole lease in one chain (issues 13, 14, 30): experiments/lease/chain.sh runs, in the
# background, smoke (every program at toy size, a minute or two) -> the campaign's datasets on
# the CPU, one process each, while the GPU benches -> the campaign's jobs, each as soon as its
# dataset exists -> the step profile when the update code changed (chain.sh says more).
#   bash experiments/lease.sh wheels [PY [DIR]]  download experiments/lease/wheels.txt's wheels
#                                                for Python PY (3.12, the device's) into DIR (.whl)
#   bash experiments/lease.sh start SECONDS      install the wheels, write the machine's packages
#                                                into env/, start the GPU sampler and the chain,
#                                                then poll SECONDS
#   bash experiments/lease.sh poll SECONDS       wait up to SECONDS (less once the chain ended),
#                                                print each stage and the GPU-busy share, then copy
#                                                everything finished to $OUT: measured.tgz (env,
#                                                smoke logs, bench JSONs, profiles, HLO, logs),
#                                                traces.tgz, <campaign>.tgz (`campaign collect`)
#   bash experiments/lease.sh rehearse           the whole chain at toy size on this CPU, in an
#                                                environment like a lent machine's
#                                                (experiments/lease/rehearse.sh)
# Carry .whl and build (experiments/baseline.sh). The runs live in $J/results, outside the repo
# copy each call re-sends (the committed experiments/results/<campaign> is copied there first).
# AQ_JOBS (default /tmp/aq) and AQ_SITE (/tmp/site) move them (the rehearsal).
set -u
cd "$(dirname "$0")/.."
J=${AQ_JOBS:-/tmp/aq}
[ -z "${ADAPTIVE_Q_COMMIT:-}" ] && [ -s "$J/env/commit" ] && ! grep -q "^unknown" "$J/env/commit" &&
  ADAPTIVE_Q_COMMIT=$(cat "$J/env/commit")
export ADAPTIVE_Q_COMMIT=${ADAPTIVE_Q_COMMIT:-}
export AQ_JOBS=$J PYTHONPATH=${AQ_SITE:-/tmp/site}:${PYTHONPATH:-} PYTHONUNBUFFERED=1 \
  XLA_PYTHON_CLIENT_PREALLOCATE=false ADAPTIVE_Q_DATA=$J/datasets \
  JAX_COMPILATION_CACHE_DIR=${AQ_JAX_CACHE:-$J/jax_cache}

# The share of the seconds since `start` that the GPU was busy, from nvidia-smi's utilization
# sampled once a second in the background (GPU-seconds = the mean utilization x seconds held).
gpu_busy() {
  local t0 held
  t0=$(cat "$J/env/t0" 2>/dev/null) || { echo "GPU busy: unknown (no start)"; return; }
  held=$(( $(date +%s) - t0 ))
  [ -s "$J/env/gpu_util.csv" ] || { echo "GPU busy: n/a (no nvidia-smi samples) in $held s held"; return; }
  awk -F, -v held="$held" '$1 ~ /^ *[0-9]+ *$/ { s += $1; n++ }
    END { m = n ? s / n / 100 : 0; printf "GPU busy: %.0f%% of %d s held (%.0f GPU-s; %d samples)\n", 100 * m, held, m * held, n }' \
    "$J/env/gpu_util.csv"
}

case "$1" in
  wheels)
    py=${2:-3.12}; dir=${3:-.whl}; mkdir -p "$dir"
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$py" \
      --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
      --platform manylinux2014_x86_64 --platform any -d "$dir" \
      $(cat ${LEASE_WHEELS:-experiments/lease/wheels.txt} | grep -v '^#') || exit 1
    [ "$dir" = .whl ] || exit 0
    # what a call carries: the tracked files, .whl and build, at most 64 MiB
    total=$(du -cb $(git ls-files) .whl/* $(find build -type f 2>/dev/null) 2>/dev/null | tail -1 | cut -f1)
    echo "a call carries $total bytes (tracked files, .whl, build) of 67108864 (64 MiB)"
    [ "$total" -le 67108864 ] || { echo "over 64 MiB: remove wheels from .whl that wheels.txt does not list" >&2; exit 1; }
    exit 0 ;;
  rehearse)
    exec bash experiments/lease/rehearse.sh ;;
  start)
    if [ -f "$J/chain/log" ] && [ ! -f "$J/chain/rc" ]; then
      echo "the chain is running already (since $(cat "$J/env/t0")); polling"
    else
      bash experiments/device.sh setup || exit 1
      mkdir -p "$J/env" && date +%s > "$J/env/t0"
      # the copy's .git is not the sent tree's commit: the caller names it (runner.git_commit)
      echo "${ADAPTIVE_Q_COMMIT:-unknown: start with ADAPTIVE_Q_COMMIT=<the hash git rev-parse HEAD prints before the call, on a clean tree>}" > "$J/env/commit"
      { python3 --version; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; } \
        > "$J/env/machine.txt" 2>&1
      env -u PYTHONPATH python3 -m pip list > "$J/env/pip_list.txt" 2>&1  # the machine's own
      cat "$J/env/machine.txt"
      command -v nvidia-smi > /dev/null && setsid nvidia-smi --query-gpu=utilization.gpu \
        --format=csv,noheader,nounits -l 1 > "$J/env/gpu_util.csv" 2>/dev/null < /dev/null &
      # from a copy: bash reads a script as it runs, and each call may re-send the repo's
      cp experiments/lease/chain.sh "$J/chain.sh"
      bash experiments/device.sh start chain bash "$J/chain.sh"
    fi ;;
  poll) ;;
  *) echo "usage: bash experiments/lease.sh wheels|start SECONDS|poll SECONDS|rehearse" >&2; exit 2 ;;
esac
end=$(( $(date +%s) + $2 ))
while [ "$(date +%s)" -lt "$end" ] && [ ! -f "$J/chain/rc" ]; do sleep 2; done
for d in "$J"/*/; do
  [ -f "$d/log" ] && { echo "== $(basename "$d") rc=$(cat "$d/rc" 2>/dev/null || echo running)"; tail -n 2 "$d/log" | cut -c1-300; }
done
gpu_busy
grep -h "wall\|upd/s" "$J/profile/log" 2>/dev/null | tail -20
members=$(cd "$J" && ls -d env smoke_* prof bench bench_xla bench_loop chain data_* campaign profile bench_envs 2>/dev/null)
tar -C "$J" -czf "$OUT/measured.tgz" --exclude='*.xplane.pb.gz' --exclude='*.hdf5' --exclude='checkpoints' $members
tar -C "$J" -czf "$OUT/traces.tgz" $(cd "$J" && find prof -name '*.xplane.pb.gz' 2>/dev/null) 2>/dev/null
C=$(cat "$J/campaign_name" 2>/dev/null)
CN=$(basename "${C:-none}" .py)
# an unfinished run's checkpoint up to --max_checkpoint_mib (grid.MAX_CHECKPOINT_MIB, 14), the
# same default the chain's plan and run split jobs by: what the planner lets span leases travels
[ -n "$C" ] && [ -d "$J/results/$CN" ] && python3 -m experiments.campaign pack \
  --campaign="$C" --results_root="$J/results" --logs="$J" --out="$OUT/$CN.tgz"
ls -la "$OUT"
