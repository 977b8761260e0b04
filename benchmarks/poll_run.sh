#!/usr/bin/env bash
# On the GPU machine: follow a background train.py run for up to SECONDS, so that device calls
# (10 minutes each) can chain while the run goes on between them. Every 15 s it copies
# LOGDIR/metrics.jsonl and the run's stdout/stderr log to $OUT (so a call cut short still
# returns the latest lines) and prints each new metric line in brief. It returns early when
# the process in LOGDIR/../train.pid has ended.
# Usage: bash benchmarks/poll_run.sh LOGDIR LOGFILE SECONDS
set -u
logdir=$1 logfile=$2 seconds=$3
pidfile=$(dirname "$logdir")/train.pid
end=$(( $(date +%s) + seconds ))
seen=0
while :; do
  if [ -f "$logdir/metrics.jsonl" ]; then
    cp "$logdir/metrics.jsonl" "$OUT/metrics.jsonl"
    seen=$(python3 - "$logdir/metrics.jsonl" "$seen" <<'EOF'
import json, sys
lines = open(sys.argv[1]).read().splitlines()
start = int(sys.argv[2])
for line in lines[start:]:
  m = json.loads(line)
  f = lambda k, fmt='{:.1f}': fmt.format(m[k]) if m.get(k) is not None else '-'
  print(f"frames {m['env_frames']:>7} wall {f('perf/wall_s', '{:.0f}')}s eval {f('eval/return')} "
        f"train {f('train/return')} fps {f('perf/fps_policy')} upd/s {f('perf/updates_per_s')} "
        f"image {f('loss/image')} reward {f('loss/reward')}", file=sys.stderr, flush=True)
print(len(lines))
EOF
)
    seen=$(echo "$seen" | tail -n 1)
  fi
  [ -f "$logfile" ] && tail -c 200000 "$logfile" > "$OUT/train.log"
  if [ -f "$pidfile" ] && ! kill -0 "$(cat "$pidfile")" 2>/dev/null; then
    echo "poll_run: the run has ended"; tail -c 2000 "$logfile"; break
  fi
  [ "$(date +%s)" -ge "$end" ] && break
  sleep 15
done
