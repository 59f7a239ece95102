#!/usr/bin/env bash
# One lease's profile and benchmark of the update step (issue 13), started on the device by
#   bash experiments/device.sh start prof bash experiments/lease_profile.sh
# and polled with `bash experiments/device.sh wait SECONDS`. Each step writes its own
# profile.json as soon as a case finishes, so a machine taken back keeps what was polled.
# Needs build/baseline (experiments/baseline.sh) carried for the acbed50 reference step.
# LEASE_PROFILE_ARGS: one run with these profile_step flags instead of the four (the rehearsal).
set -u
out=${AQ_JOBS:-/tmp/aq}/prof
mkdir -p "$out"
run() { name=$1; shift; python3 -m experiments.profile_step --out_dir="$out/$name" "$@"; }
if [ -n "${LEASE_PROFILE_ARGS:-}" ]; then run toy $LEASE_PROFILE_ARGS; exit; fi
# first the shapes the Table 1 campaign runs (experiments.campaign plan: cql x2 is most of its
# GPU-minutes, then gcql x2-3 and redq x5), traced
run campaign --keep_trace --cases=cql:2,gcql:2,redq:5 --updates=200
run f32 --keep_trace --cases=gcql:1,gcql:20 --updates=200
run pallas --cases=gcql:1,gcql:1:pallas,gcql:20:pallas,gcql:20 --updates=200
run f32_more --cases=gcql:1:base,gcql:20:base,gcql:20:always,redq:1 --updates=200
run bf16 --dtype=bfloat16 --cases=gcql:20,gcql:1,gcql:20:pallas --updates=200
