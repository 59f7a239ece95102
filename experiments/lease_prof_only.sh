#!/usr/bin/env bash
# A lease too short for a campaign job: only the step profile (experiments/lease_profile.sh),
# each finished set's profile.json copied into $OUT as soon as it exists (a call cut short by
# the device budget still returns what finished).
#   bash experiments/lease_prof_only.sh SECONDS
set -u
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_COMPILATION_CACHE_DIR=/tmp/aq/jax_cache
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
[ -f /tmp/aq/prof/log ] || bash experiments/device.sh start prof bash experiments/lease_profile.sh
end=$(( $(date +%s) + $1 ))
while [ "$(date +%s)" -lt "$end" ] && [ ! -f /tmp/aq/prof/rc ]; do
  for f in /tmp/aq/prof/*/profile.json; do [ -f "$f" ] && cp "$f" "$OUT/$(basename $(dirname $f)).json"; done
  cp /tmp/aq/prof/log "$OUT/prof.log" 2>/dev/null; sleep 5
done
for f in /tmp/aq/prof/*/profile.json; do [ -f "$f" ] && cp "$f" "$OUT/$(basename $(dirname $f)).json"; done
cp /tmp/aq/prof/log "$OUT/prof.log"
tar -C /tmp/aq -czf "$OUT/hlo_traces.tgz" prof
ls -la "$OUT"; cat /tmp/aq/prof/log | grep wall
