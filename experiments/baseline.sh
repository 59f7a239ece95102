#!/usr/bin/env bash
# bash experiments/baseline.sh [REF] [DIR]: writes adaptive_q at commit REF (default d9295fe) to
# DIR/adaptive_q_base (default build/baseline), renamed so that it imports beside the current
# adaptive_q, and REF's full hash to DIR/REF. experiments.bench --base_algos and
# experiments.profile_step's `base` variant time it in the same process as the current step
# (experiments/baseline.py reads it; REF needs d9295fe's API). Carry `build` to the device.
set -euo pipefail
cd "$(dirname "$0")/.."
ref=${1:-d9295fe}
dir=${2:-build/baseline}
hash=$(git rev-parse --verify "$ref^{commit}")
rm -rf "$dir" && mkdir -p "$dir"
git archive "$hash" adaptive_q | tar -x -C "$dir" --exclude='*.hdf5' --exclude='*.npz'
mv "$dir/adaptive_q" "$dir/adaptive_q_base"
grep -rl adaptive_q "$dir/adaptive_q_base" --include='*.py' | xargs sed -i -E 's/\badaptive_q\b/adaptive_q_base/g'
echo "$hash" > "$dir/REF"
echo "$dir/adaptive_q_base = adaptive_q at $hash"
