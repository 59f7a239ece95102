#!/usr/bin/env bash
# The 4-device quick run with the progress bar, N times (issue 30 item 4: "exits 0 in 40 of 40").
# Usage: bash quick_runs.sh N REPO OUT   (REPO: a checkout of the commit under test)
# Each run gets a fresh workdir; prints one line per run (index, exit status, seconds) and a count.
set -u
n=$1 repo=$2 out=$3
cd "$repo"
ok=0
for i in $(seq 1 "$n"); do
  w=$(mktemp -d)
  start=$(date +%s)
  XLA_FLAGS=--xla_force_host_platform_device_count=4 nice -n 10 /work/main/.venv/bin/python \
    -m experiments.run --config=hopper_random --profile=quick --num_seeds=4 --workdir="$w/W" \
    >"$w/stdout" 2>"$w/stderr"
  rc=$?
  echo "run $i rc=$rc $(( $(date +%s) - start )) s"
  [ "$rc" = 0 ] && ok=$((ok + 1))
  [ "$rc" = 0 ] || cp "$w/stderr" "$out.run$i.stderr"
  rm -rf "$w"
done
echo "exit 0 in $ok of $n"
