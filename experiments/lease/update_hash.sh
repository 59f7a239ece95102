#!/usr/bin/env bash
# The update code's hash: sha256 over the files the profiled steps are built from (GCQL's and
# CQL's agents, networks, losses, the loop and the kernels), in this order. A lease profiles the
# step only when it differs from the one recorded beside the last committed profile
# (experiments/results/profile_<card>_<date>/update_code.sha256; the chain writes it into prof/).
#   bash experiments/lease/update_hash.sh        the hash of this tree
#   bash experiments/lease/update_hash.sh last   the last committed profile's folder (by date)
set -euo pipefail
cd "$(dirname "$0")/../.."
if [ "${1:-}" = last ]; then
  { ls -d experiments/results/profile_*/ 2>/dev/null | sed -E 's/.*_([0-9-]+)\/$/\1 &/' | sort | tail -1 | cut -d' ' -f2; } || true
  exit 0
fi
cat adaptive_q/agents/gcql.py adaptive_q/agents/cql.py adaptive_q/networks.py adaptive_q/losses.py adaptive_q/loop.py \
  $(find adaptive_q/kernels -name '*.py' | LC_ALL=C sort) | sha256sum | cut -d' ' -f1
