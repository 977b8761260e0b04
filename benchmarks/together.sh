#!/usr/bin/env bash
# Runs several benchmark commands at once: they compile side by side on the host's cores and
# take turns on the device for their timed parts (BENCH_LOCK, benchmarks/common.py), so that
# several programs are measured in about one compile time.
#
#   bash benchmarks/together.sh LOGDIR 'python benchmarks/update.py --configs baseline' \
#       'python benchmarks/update.py --configs baseline --set impl.observe_unroll=8'
#
# Timing starts only when every command has compiled (BENCH_BARRIER, common.compile_barrier):
# compiles running beside a timed command load the host and bias launch-bound timings.
# Each command's output goes to LOGDIR/N.log; at the end the JSON result lines and the tail of
# every failed command are printed. XLA_PYTHON_CLIENT_MEM_FRACTION defaults to 0.9 / the
# number of commands so that they all fit on the device; set it to override.
set -u
logdir=$1
shift
mkdir -p "$logdir"
export BENCH_LOCK=${BENCH_LOCK:-$logdir/device.lock}
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-$(python3 -c "print(round(0.9 / $#, 3))")}
export BENCH_BARRIER=$# BENCH_BARRIER_DIR=$logdir
rm -f "$logdir"/ready.*
pids=()
i=0
for cmd in "$@"; do
  # ready.N also on exit, so that a command that fails before timing does not hold the others.
  (BENCH_TOKEN=$i bash -c "$cmd" > "$logdir/$i.log" 2>&1; rc=$?; touch "$logdir/ready.$i"; exit $rc) &
  pids+=($!)
  i=$((i + 1))
done
status=0
for n in "${!pids[@]}"; do
  if ! wait "${pids[$n]}"; then
    status=1
    echo "== command $n failed: ${@:$((n + 1)):1}"
    tail -c 800 "$logdir/$n.log"
  fi
done
grep -h '^{' "$logdir"/*.log | cut -c1-600
exit $status
