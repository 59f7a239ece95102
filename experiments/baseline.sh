#!/usr/bin/env bash
# Writes the update step of a reference commit (default acbed50) to build/baseline/adaptive_q_base,
# renamed so that it imports beside the current adaptive_q: experiments.profile_step's `base`
# variant times it in the same process as the current step. Carry `build` to the device.
set -euo pipefail
cd "$(dirname "$0")/.."
ref=${1:-acbed50}
rm -rf build/baseline && mkdir -p build/baseline
git archive "$ref" adaptive_q | tar -x -C build/baseline --exclude='*.hdf5' --exclude='*.npz'
mv build/baseline/adaptive_q build/baseline/adaptive_q_base
grep -rl adaptive_q build/baseline/adaptive_q_base --include='*.py' | xargs sed -i -E 's/\badaptive_q\b/adaptive_q_base/g'
echo "build/baseline/adaptive_q_base = adaptive_q at $(git rev-parse --short "$ref")"
