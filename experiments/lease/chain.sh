#!/usr/bin/env bash
# The lease's chain, started in the background by `bash experiments/lease.sh start` (which
# installs the wheels first). Stages, each with its output in $J/<stage>/log and its exit
# status in $J/<stage>/rc (`skip` when not run, the log says why):
#   smoke_*     every program below at toy size on the device's own JAX, side by side, about a
#               minute or two: jax, the datasets (ROWS rows), the bench, the profile (when it
#               runs), one toy experiments.run per campaign column, `campaign plan`. A stage
#               whose smoke failed is skipped, so no long stage starts that would fail.
#   data_<task> the datasets of the campaign, one process per task, all at once on the CPU
#               (adaptive_q.data builds a file once: a job that needs it waits for its builder)
#   bench       the update benchmark on the GPU meanwhile (BENCH_ARGS); the campaign's time model
#               reads its table beside the committed ones
#   bench_xla   then the bench's float32 programs (BENCH_XLA_ARGS) in a process with
#               BENCH_XLA_FLAGS added to XLA_FLAGS (default: while loops and conditionals inside
#               CUDA graphs, so that no update reads a predicate back to the host), then in one
#               without, right after it (a flag cannot change within one process; the two share
#               the machine's load): bench_xla.json, bench_xla_off.json
#   bench_loop  then the loop benchmark (BENCH_LOOP_ARGS): online iterations with the training
#               dispatched from the loop's thread and from a worker thread, side by side
#   campaign    the campaign's jobs, each starting as soon as its own dataset exists, with
#               BENCH_XLA_FLAGS when bench_xla was faster for every program (CAMPAIGN_XLA)
#   profile     the step profile (experiments/lease_profile.sh), only when the update code
#               changed since the last committed profile (experiments/lease/update_hash.sh)
#   bench_envs  the env benchmark on the CPU cores (ENV_BENCH=1, the default): the host Gymnasium
#               envs in this process and in worker pools, the evaluation of S x 10 episodes
#               that holds back a many-seed run of a fast method
# Environment (defaults in brackets; the rehearsal sets them to toy sizes):
#   CAMPAIGN [python3 -m experiments.paper next]  CAMPAIGN_MIN [15]  CAMPAIGN_ARGS []
#   DATA_CAMPAIGN [$CAMPAIGN]  DATA_PROFILE [each campaign's own]
#   BENCH_ARGS [below]  BENCH_BASE_REF [6ba0c90]  SMOKE_BENCH_ARGS [1 seed, 10 updates, quick shapes]
#   PROFILE [auto; 1 always, 0 never]
#   BENCH_XLA [1]  BENCH_XLA_ARGS [BENCH_ARGS in float32, no base]  BENCH_XLA_FLAGS [below]
#   CAMPAIGN_XLA [auto; 1 always, 0 never]
#   BENCH_LOOP [1]  BENCH_LOOP_ARGS [below]  SMOKE_BENCH_LOOP_ARGS [quick profile, 3 iterations]
#   SMOKE_PROFILE_ARGS [gcql:1 and its d9295fe base, 10 updates]
#   LEASE_PROFILE_ARGS [lease_profile.sh's five runs]  ENV_BENCH [1]  ENV_BENCH_ARGS [below]
#   SMOKE_ROWS [2000]  SMOKE_TIMEOUT [300 s per program]
#   ENV_WORKERS [8: each campaign job's --env_workers, the processes that step its evaluation
#               envs while the GPU trains; of the 16 cores, the rest for the job, the datasets
#               and the bench; 0: none]
set -u
J=${AQ_JOBS:-/tmp/aq}
here=experiments/lease
# the bench times the campaign's programs at 2 learners: cql (most of table1_random's
# GPU-minutes), gcql and redq, cql and redq beside the step of BENCH_BASE_REF (their per-update
# branch dropped since: cql.py's actor loss, gcql.py NEVER_PENALISED), in float32, the campaign's
# dtype, whose rows join the planner's tables, and in bfloat16, what that dtype would buy at
# these shapes (the planner keys rates by dtype): ten programs, while the datasets build
base_dir=build/baseline_${BENCH_BASE_REF:-6ba0c90}
BENCH_ARGS=${BENCH_ARGS:-"--algos=cql,gcql,redq --base_algos=cql,redq --baseline_dir=$base_dir --seeds=2 \
--dtypes=float32,bfloat16 --cql_kernels=xla --capacity_variants=default --updates=300 --repeats=1 \
--naive_updates=0 --variant_pack="}
BENCH_XLA_ARGS=${BENCH_XLA_ARGS:-"$BENCH_ARGS --dtypes=float32 --base_algos="}  # the last flag wins
BENCH_XLA_FLAGS=${BENCH_XLA_FLAGS:-"--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1"}
xla_flags="${XLA_FLAGS:+$XLA_FLAGS }$BENCH_XLA_FLAGS"
SMOKE_BENCH_ARGS=${SMOKE_BENCH_ARGS:-"--seeds=1 --updates=10 --repeats=1 --variant_pack= \
--profile=quick --dataset_size=10000"}
SMOKE_PROFILE_ARGS=${SMOKE_PROFILE_ARGS:-"--cases=gcql:1,gcql:1:base --updates=10"}
# halfcheetah's episodes always run 1000 steps, as a trained policy's evaluation does (the bench's
# random-weight policy ends hopper's within tens of steps: lease_h100_2026-12-25_0ffd3be/)
ENV_BENCH_ARGS=${ENV_BENCH_ARGS:-"--parts=backends --envs=halfcheetah --backends=gymnasium,pool \
--backend_seeds=5,25 --workers=8,15"}
# halfcheetah gcql x2 (its default), paper profile: 6 iterations each way, about 2 minutes,
# within the datasets' build
BENCH_LOOP_ARGS=${BENCH_LOOP_ARGS:-"--iterations=6 --modes=serial,overlap"}
SMOKE_BENCH_LOOP_ARGS=${SMOKE_BENCH_LOOP_ARGS:-"--profile=quick --env=hopper --iterations=3 --t_start=100 \
--modes=serial,overlap --dataset_size=500"}
ROWS=${SMOKE_ROWS:-2000}
log() { echo "$(date -u +%H:%M:%S) $*"; }

# stage NAME CMD...: CMD's output into $J/NAME/log, its exit status into $J/NAME/rc.
stage() {
  local name=$1; shift
  mkdir -p "$J/$name"; rm -f "$J/$name/rc"
  log "$name: $*"
  "$@" > "$J/$name/log" 2>&1
  local rc=$?; echo $rc > "$J/$name/rc"; log "$name rc=$rc"; return $rc
}
skip() { mkdir -p "$J/$1"; echo "skipped: $2" > "$J/$1/log"; echo skip > "$J/$1/rc"; log "$1 skipped: $2"; }
ok() { [ "$(cat "$J/$1/rc" 2>/dev/null)" = 0 ]; }
smoke() { local name=$1; shift; stage "smoke_$name" timeout "${SMOKE_TIMEOUT:-300}" "$@"; }

C=${CAMPAIGN:-$(python3 -m experiments.paper next)} || { log "no campaign: paper next failed"; exit 1; }
CN=$(basename "$C" .py)
echo "$C" > "$J/campaign_name"
mkdir -p "$J/results" "$J/bench"
# the bench's reference step, unless carried (build/); a failure costs only the bench's base rows
[ -d "$base_dir" ] || bash experiments/baseline.sh "${BENCH_BASE_REF:-6ba0c90}" "$base_dir" \
  > "$J/bench/baseline.log" 2>&1 || log "baseline: $(tail -1 "$J/bench/baseline.log")"
# the committed runs of the campaign, so that its finished cells are not planned again
[ ! -d "experiments/results/$CN" ] || [ -d "$J/results/$CN" ] || cp -r "experiments/results/$CN" "$J/results/"
data_tasks=$(python3 -m experiments.lease.chain_args tasks "${DATA_CAMPAIGN:-$C}") || exit 1
run_args=(--campaign="$C" --results_root="$J/results" --budget_min="${CAMPAIGN_MIN:-15}" ${CAMPAIGN_ARGS:-})

want_profile=${PROFILE:-auto}
if [ "$want_profile" = auto ]; then
  last=$(bash $here/update_hash.sh last)
  if [ "$(bash $here/update_hash.sh)" = "$(cat "$last/update_code.sha256" 2>/dev/null)" ]; then
    want_profile=0; why="the update code is as profiled in $last"
  else
    want_profile=1
  fi
fi

# 1. smoke: everything at toy size, side by side
pids=()
smoke jax python3 -c "import jax; print(jax.__version__, jax.devices())" & pids+=($!)
smoke_tasks=$( { echo "$data_tasks"; python3 -m experiments.lease.chain_args tasks "$C"; } | cut -d' ' -f1 | sort -u)
{ smoke datasets bash -c "set -e; for t in $(echo $smoke_tasks); do
    python3 -m experiments.make_datasets --task=\$t --num_transitions=$ROWS; done" &&
  python3 -m experiments.lease.chain_args smoke_runs "$C" "$J/smoke_runs/out" "$ROWS" > "$J/smoke_commands" &&
  smoke runs bash -c "pids=(); while read -r c; do eval \"\$c\" & pids+=(\$!); done < $J/smoke_commands;
    rc=0; for p in \${pids[@]}; do wait \$p || rc=1; done; exit \$rc"; } & pids+=($!)
smoke bench python3 -m experiments.bench $BENCH_ARGS $SMOKE_BENCH_ARGS --out="$J/smoke_bench/bench.json" & pids+=($!)
[ "${BENCH_XLA:-1}" = 1 ] && { smoke bench_xla env XLA_FLAGS="$xla_flags" python3 -m experiments.bench \
  $BENCH_XLA_ARGS $SMOKE_BENCH_ARGS --algos=gcql --out="$J/smoke_bench_xla/bench.json" & pids+=($!); }
[ "$want_profile" = 1 ] && { smoke profile python3 -m experiments.profile_step ${SMOKE_PROFILE_ARGS:-} \
  --out_dir="$J/smoke_profile/out" & pids+=($!); }
[ "${ENV_BENCH:-1}" = 1 ] && { smoke bench_envs python3 -m experiments.bench_envs $ENV_BENCH_ARGS \
  --envs=hopper --backend_seeds=1 --workers=2 --out="$J/smoke_bench_envs/bench_envs.json" & pids+=($!); }
[ "${BENCH_LOOP:-1}" = 1 ] && { smoke bench_loop python3 -m experiments.bench_loop $SMOKE_BENCH_LOOP_ARGS \
  --out="$J/smoke_bench_loop/bench_loop.json" & pids+=($!); }
smoke plan python3 -m experiments.campaign plan "${run_args[@]}" & pids+=($!)
for p in "${pids[@]}"; do wait "$p"; done
failed=$(for d in "$J"/smoke_*/; do [ -f "$d/rc" ] && ! ok "$(basename "$d")" && basename "$d"; done)
[ -z "$failed" ] || log "smoke FAILED: $(echo $failed)"

# 2. the datasets on the CPU, each in its own process, while the GPU benches
if ok smoke_datasets && ok smoke_runs && ok smoke_plan; then
  while read -r task profile; do
    [ -n "$task" ] || continue  # a campaign that reads no dataset (redq_online)
    stage "data_$task" python3 -m experiments.make_datasets --task="$task" --profile="${DATA_PROFILE:-$profile}" &
  done <<< "$data_tasks"
  go_campaign=1
else
  for t in $(echo "$data_tasks" | cut -d' ' -f1); do skip "data_$t" "its smoke failed"; done
  go_campaign=0
fi
# 3. the update benchmark
if ok smoke_bench; then
  stage bench python3 -m experiments.bench $BENCH_ARGS --out="$J/bench/bench_updates.json"
else
  skip bench "smoke_bench failed"
fi
# 3a. the same programs with BENCH_XLA_FLAGS
if [ "${BENCH_XLA:-1}" = 1 ]; then
  if ok smoke_bench_xla; then
    stage bench_xla bash -c "env XLA_FLAGS='$xla_flags' python3 -m experiments.bench $BENCH_XLA_ARGS \
      --out=$J/bench/bench_xla.json && python3 -m experiments.bench $BENCH_XLA_ARGS \
      --out=$J/bench/bench_xla_off.json"
  else
    skip bench_xla "smoke_bench_xla failed"
  fi
fi
# 3b. the loop benchmark
if [ "${BENCH_LOOP:-1}" = 1 ]; then
  if ok smoke_bench_loop; then
    stage bench_loop python3 -m experiments.bench_loop $BENCH_LOOP_ARGS --out="$J/bench/bench_loop.json"
  else
    skip bench_loop "smoke_bench_loop failed"
  fi
fi
# 4. the campaign's jobs
if [ $go_campaign = 1 ]; then
  [ -s "$J/bench/bench_updates.json" ] && run_args+=(--bench="$(python3 -c \
    'from experiments.campaign.timing import DEFAULT_BENCH; print(DEFAULT_BENCH)'),$J/bench/bench_updates.json")
  # with BENCH_XLA_FLAGS when bench_xla ran every program >= 5 % faster with them than without
  # (CAMPAIGN_XLA=auto), always (1) or never (0); each run's config.json records its XLA_FLAGS
  campaign_env=()
  case "${CAMPAIGN_XLA:-auto}" in
    1) campaign_env=(env XLA_FLAGS="$xla_flags") ;;
    auto) ok bench_xla && python3 -m experiments.lease.chain_args faster "$J/bench/bench_xla_off.json" \
            "$J/bench/bench_xla.json" 1.05 > "$J/bench/xla_faster.txt" 2>&1 &&
            campaign_env=(env XLA_FLAGS="$xla_flags") ;;
  esac
  log "campaign XLA_FLAGS: ${campaign_env[1]:-unchanged}"
  stage campaign "${campaign_env[@]}" python3 -m experiments.campaign run "${run_args[@]}" \
    --minutes="${CAMPAIGN_MIN:-15}" --env_workers="${ENV_WORKERS:-8}"
else
  skip campaign "smoke_datasets, smoke_runs or smoke_plan failed"
fi
# 5. the step profile, when the update code changed
if [ "$want_profile" = 0 ]; then
  skip profile "${why:-PROFILE=0}"
elif ok smoke_profile; then
  mkdir -p "$J/prof" && bash $here/update_hash.sh > "$J/prof/update_code.sha256"
  stage profile bash experiments/lease_profile.sh
else
  skip profile "smoke_profile failed"
fi
# 6. the env benchmark
if [ "${ENV_BENCH:-1}" = 1 ] && ok smoke_bench_envs; then
  stage bench_envs python3 -m experiments.bench_envs $ENV_BENCH_ARGS --out="$J/bench/bench_envs.json"
fi
wait
# a skipped stage is not listed: it was skipped on purpose (PROFILE=0) or for a smoke stage
# that failed, which is listed
bad=$(for d in "$J"/*/; do n=$(basename "$d"); r=$(cat "$d/rc" 2>/dev/null) || continue
  [ "$n" = chain ] && continue
  case "$r" in 0|skip) ;; 75) [ "$n" = campaign ] || echo "$n" ;; *) echo "$n" ;; esac; done)
[ -z "$bad" ] && log "chain done" && exit 0
log "chain done; not ok: $(echo $bad)"; exit 1
