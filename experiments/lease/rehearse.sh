#!/usr/bin/env bash
# `bash experiments/lease.sh rehearse`: the lease chain's device side on this CPU (issue 30).
# 1. An environment like a lent machine's: a fresh venv holding only the device's own packages
#    (device_packages.txt's rehearsal column: CPU builds at the versions this registry has), then
#    the carried wheels (wheels.txt, or $LEASE_WHEELS) for this Python, installed by
#    `experiments/device.sh setup` as on the device (--no-deps --target); nothing of the
#    project's .venv. Venv, wheels and JAX compilation cache are kept in $AQ_LEASE_CACHE
#    (~/.cache/adaptive_q_lease), so a second run installs nothing.
# 2. `lease.sh start`, then `lease.sh poll`, with toy sizes: the smoke stage, the quick-size
#    datasets of the queue's next campaign, one bench case, one profile case, the campaign
#    experiments/lease/rehearsal_campaign.py (a job that finishes, one stopped by --max_minutes).
# 3. `campaign collect` of the poll's archive in the project's own environment ($PROJECT_PYTHON,
#    default .venv/bin/python).
# Exit 0 when every stage did what a lease needs, else 1 with one line naming the first stage
# that did not and its log's last line (the missing piece); its folder is kept.
set -uo pipefail
cd "$(dirname "$0")/../.."
t_begin=$(date +%s)
cache=${AQ_LEASE_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/adaptive_q_lease}
py=${REHEARSE_PYTHON:-python3}
project_python=${PROJECT_PYTHON:-.venv/bin/python}
list=$(realpath "${LEASE_WHEELS:-experiments/lease/wheels.txt}")
J=$(mktemp -d -t aq_lease_rehearsal.XXXXXX)
export ADAPTIVE_Q_COMMIT=$(git rev-parse HEAD 2>/dev/null)  # as a lease names it (BUILD.md)
fail() { echo "lease rehearsal FAILED at stage $1: $2 (logs in $J)" >&2; exit 1; }
last_line() { grep -v '^\s*$' "$1" 2>/dev/null | grep -v -i "warning" | tail -n 1 | cut -c1-300; }
mkdir -p "$cache" "$J/out"
[ -x "$project_python" ] || fail setup "no project environment at $project_python (pip install -e '.[test]' into .venv, or set PROJECT_PYTHON)"

# 1. the lent machine's own packages, CPU builds
pyver=$($py -c 'import sys; print("%d.%d" % sys.version_info[:2])')
pins=$(grep -v '^#' experiments/lease/device_packages.txt | awk 'NF && $1 != "python" && $3 != "-" {print $1 "==" $3}')
venv=$cache/venv-$(echo "$pyver $pins" | sha256sum | cut -c1-12)
if [ ! -f "$venv/.done" ]; then
  rm -rf "$venv"
  { $py -m venv "$venv" && "$venv/bin/python" -m pip install -q $pins > "$J/venv.log" 2>&1 && touch "$venv/.done"; } ||
    fail setup "the device's packages did not install: $(last_line "$J/venv.log")"
fi
# 2. the carried wheels for this Python, installed as device.sh setup does
whl=$cache/whl-$pyver
export AQ_JOBS=$J AQ_SITE=$J/site LEASE_WHL=$whl LEASE_WHEELS=$list AQ_JAX_CACHE=$cache/jax_cache OUT=$J/out
bash experiments/device.sh setup 2> /dev/null || bash experiments/lease.sh wheels "$pyver" "$whl" 2> "$J/wheels.log" ||
  fail wheels "pip download: $(last_line "$J/wheels.log")"
[ -d build/baseline ] || bash experiments/baseline.sh > "$J/baseline.log" 2>&1 ||
  fail baseline "experiments/baseline.sh: $(last_line "$J/baseline.log")"
export PATH=$venv/bin:$PATH PYTHONNOUSERSITE=1 PYTHONPATH=
unset VIRTUAL_ENV
python3 -c "import sys; assert sys.prefix == '$venv', sys.prefix" 2> "$J/env.log" ||
  fail setup "the rehearsal's python3 is not its venv's: $(last_line "$J/env.log")"

# 2. the chain at toy size, through the lease's own scripts
export CAMPAIGN=experiments/lease/rehearsal_campaign.py CAMPAIGN_MIN=${REHEARSE_MIN:-2} \
  CAMPAIGN_ARGS="--startup_s=5 --dataset_s=0 --efficiency=1" DATA_PROFILE=quick \
  DATA_CAMPAIGN=$(PYTHONPATH=$AQ_SITE python3 -m experiments.paper next 2>/dev/null || echo table1_random) \
  BENCH_ARGS="--algos=cql,gcql,redq --base_algos=cql,redq --baseline_dir=build/baseline_6ba0c90 --seeds=2 \
--dtypes=float32,bfloat16 --cql_kernels=xla --capacity_variants=default --updates=20 --repeats=1 --naive_updates=0 --profile=quick --dataset_size=10000" \
  SMOKE_PROFILE_ARGS="--cases=gcql:1,gcql:1:base --updates=10 --profile=quick --dataset_size=10000" \
  ENV_BENCH_ARGS="--parts=backends --envs=hopper --backends=gymnasium,pool --backend_seeds=1 --workers=2" \
  BENCH_LOOP_ARGS="--profile=quick --env=hopper --iterations=3 --t_start=100 --modes=serial,overlap --dataset_size=500" \
  ENV_WORKERS=2 CAMPAIGN_XLA=1 PROFILE=1 LEASE_PROFILE_ARGS="--cases=gcql:1 --updates=20 --profile=quick --dataset_size=10000 --keep_trace"
echo "lease rehearsal in $J: python $pyver, $(grep -c -v '^#' "$list") wheels of $list, campaign $CAMPAIGN, datasets of $DATA_CAMPAIGN at quick size"
bash experiments/lease.sh start 1200 > "$J/start.txt" 2>&1 || fail start "$(last_line "$J/start.txt")"
bash experiments/lease.sh poll 0 > "$J/poll.txt" 2>&1 || fail poll "$(last_line "$J/poll.txt")"
cat "$J/poll.txt"

# every stage, in the chain's order, did its part
[ -f "$J/chain/rc" ] || fail chain "still running after 1200 s"
for stage in smoke_jax smoke_datasets smoke_bench smoke_bench_xla smoke_profile smoke_runs smoke_plan \
    smoke_bench_envs smoke_bench_loop $(cd "$J" && ls -d data_* 2>/dev/null) bench bench_xla bench_loop \
    campaign profile bench_envs; do
  [ -f "$J/$stage/rc" ] || fail "$stage" "it did not run"
  rc=$(cat "$J/$stage/rc")
  [ "$rc" = 0 ] || { [ "$stage" = campaign ] && [ "$rc" = 75 ]; } ||
    fail "$stage" "rc=$rc: $(last_line "$J/$stage/log")"
done
ls "$J"/data_* > /dev/null 2>&1 || fail datasets "no dataset stage ran"
rcs=$(grep -o '"rc": [0-9]*' "$J/results/rehearsal_campaign/campaign_log.jsonl" | cut -d' ' -f2 | tr '\n' ' ')
[ "$rcs" = "0 75 " ] || fail campaign "its jobs' exit statuses are [$rcs], not [0 75] (one finished, one stopped by --max_minutes)"
[ -s "$J/bench/bench_updates.json" ] || fail bench "no bench_updates.json"
grep -q -- '"xla_flags": "--xla_gpu_enable_command_buffer=+WHILE' "$J/bench/bench_xla.json" ||
  fail bench_xla "bench_xla.json does not record the XLA flags it ran with"
{ grep -q -- '"xla_flags"' "$J/bench/bench_xla_off.json" && ! grep -q -- '+WHILE' "$J/bench/bench_xla_off.json"; } ||
  fail bench_xla "bench_xla_off.json does not record the environment's own XLA flags"
[ -s "$J/bench/bench_envs.json" ] || fail bench_envs "no bench_envs.json"
[ -s "$J/bench/bench_loop.json" ] || fail bench_loop "no bench_loop.json"
[ -s "$J/prof/toy/profile.json" ] || fail profile "no profile.json"
for f in measured.tgz traces.tgz rehearsal_campaign.tgz; do
  [ -s "$J/out/$f" ] || fail poll "no $f in \$OUT"
done
tar -tzf "$J/out/measured.tgz" > "$J/measured.list"  # (grep -q in a pipe: SIGPIPE, pipefail)
grep -q "^env/pip_list.txt$" "$J/measured.list" || fail poll "measured.tgz lacks env/pip_list.txt"
grep -q "^bench/bench_loop.json$" "$J/measured.list" || fail poll "measured.tgz lacks bench/bench_loop.json"
grep -q "^bench_xla/log$" "$J/measured.list" || fail poll "measured.tgz lacks bench_xla/log"

# 3. collect, in the project's environment
PATH=${PATH#"$venv/bin:"} "$project_python" -m experiments.campaign collect \
  --archive="$J/out/rehearsal_campaign.tgz" --results_root="$J/collected" > "$J/collect.txt" 2>&1 ||
  fail collect "$(last_line "$J/collect.txt")"
cat "$J/collect.txt"
[ -f "$J/collected/rehearsal_campaign/hopper_random/gcql/s0/summary.json" ] ||
  fail collect "the finished run's summary.json is not in $J/collected"
grep -q '"env_workers": 2' "$J/collected/rehearsal_campaign/hopper_random/gcql/s0/config.json" ||
  fail campaign "its jobs did not evaluate in ENV_WORKERS=2 env worker processes"
grep -q '"xla_flags": "--xla_gpu_enable_command_buffer=+WHILE' \
  "$J/collected/rehearsal_campaign/hopper_random/gcql/s0/config.json" ||
  fail campaign "its jobs did not run with BENCH_XLA_FLAGS (CAMPAIGN_XLA=1)"
ls "$J"/collected/rehearsal_campaign/hopper_random/gcql_long/s0/checkpoints > /dev/null 2>&1 ||
  fail collect "the stopped run's checkpoint did not travel"
echo "lease rehearsal passed in $(( $(date +%s) - t_begin )) s"
rm -rf "$J"
