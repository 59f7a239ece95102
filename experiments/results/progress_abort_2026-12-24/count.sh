#!/usr/bin/env bash
# Counts aborts (exit 134) of repro.py over N runs per case, with 4 host devices:
#   bash count.sh N OLD_PROGRESS_PY NEW_PROGRESS_PY
# OLD: `git show d9295fe:adaptive_q/progress.py > old_progress.py`; NEW: adaptive_q/progress.py.
set -u
n=$1 old=$2 new=$3
here=$(dirname "$0")
export XLA_FLAGS=--xla_force_host_platform_device_count=4
for case in "daemon" "joined" "bar $old" "bar $new"; do
  aborts=0 other=0
  for i in $(seq 1 "$n"); do
    ( exec /work/main/.venv/bin/python "$here/repro.py" $case >/dev/null 2>&1 )
    rc=$?
    [ "$rc" = 134 ] && aborts=$((aborts + 1))
    [ "$rc" != 134 ] && [ "$rc" != 0 ] && other=$((other + 1))
  done
  echo "$case: aborted (exit 134) in $aborts of $n runs; other non-zero exits: $other"
done
