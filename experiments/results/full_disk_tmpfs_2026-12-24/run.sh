#!/usr/bin/env bash
# A tiny quick run (no progress bar) on tmpfs workdirs of 4, 8 and 16 KiB (as root), then the
# 8 KiB one's leftovers copied to a disk with room and the same command rerun (issue 32 E4/E17).
# Usage, from the repository root: sudo bash experiments/results/full_disk_tmpfs_2026-12-24/run.sh
set -u
A="--config=hopper_random --profile=quick --t_initial=100 --t_online=100 --t_offline=100
   --online_steps=200 --updates_per_call=50 --eval_episodes=1 --online_capacity=150 --t_start=50
   --noprogress"
root=$(mktemp -d)
for k in 4 8 16; do
  mkdir -p "$root/tfs$k" && mount -t tmpfs -o size=${k}k tmpfs "$root/tfs$k"
  echo "== ${k} KiB tmpfs"
  nice /work/main/.venv/bin/python -m experiments.run $A --workdir="$root/tfs$k/w" 2>&1 | tail -4
  echo "exit ${PIPESTATUS[0]}; left in the workdir: $(ls -A "$root/tfs$k/w" 2>/dev/null | tr '\n' ' ')"
done
cp -a "$root/tfs8/w" "$root/room"
echo "== the 8 KiB run's workdir rerun where there is room"
nice /work/main/.venv/bin/python -m experiments.run $A --workdir="$root/room" 2>&1 | tail -2
echo "exit ${PIPESTATUS[0]}"
for k in 4 8 16; do umount "$root/tfs$k"; done
rm -rf "$root"
