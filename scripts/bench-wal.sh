#!/usr/bin/env bash
# What durability costs: insert throughput of `pmp replay` under each log policy, side by side
# in one run, on loopback.
#
#   scripts/bench-wal.sh [--runs R] [--seconds S] [--clients C] [--dim D] [--batch B]
#   (or RUNS, BENCH_SECONDS, CLIENTS, DIM, BATCH)
#
# Settings, each started fresh on an empty directory and loaded by replay_load's insert phase:
#   no snapshot   nothing on disk (the table dies with the process)
#   off           snapshot only, no log (what was acknowledged since the last snapshot is lost)
#   write         log written before each ack (survives a killed process; the default)
#   fsync         log synced before each ack, group-committed (survives a power loss)
# Prints a Markdown table with the median of R runs and the range, and the ratio to
# "no snapshot". Rounds are interleaved (every setting once, then again) so that the machine's
# load drifts over all settings alike.
set -euo pipefail
cd "$(dirname "$0")/.."

RUNS=${RUNS:-3}
SECONDS_PER_RUN=${BENCH_SECONDS:-5}
CLIENTS=${CLIENTS:-2}
DIM=${DIM:-72}
BATCH=${BATCH:-64}
while [ $# -gt 0 ]; do
  case "$1" in
    --runs) RUNS=$2; shift 2 ;;
    --seconds) SECONDS_PER_RUN=$2; shift 2 ;;
    --clients) CLIENTS=$2; shift 2 ;;
    --dim) DIM=$2; shift 2 ;;
    --batch) BATCH=$2; shift 2 ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "bench-wal: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
PYTHON=${PYTHON:-python3}
export PATH="$PWD/.venv/bin:$PATH"
[ -e .venv/torch ] || make venv
echo "==> building pmp (release) and the replay_load example"
cargo build --release --quiet -p pmp-drl --bin pmp -p pmp-replay --example replay_load
PMP=${PMP:-./target/release/pmp}
LOAD=./target/release/examples/replay_load
WORK=$(mktemp -d)
SERVER_PID=
stop_server() {
  if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -TERM "$SERVER_PID" 2>/dev/null || true
    for _ in $(seq 100); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
  fi
  SERVER_PID=
}
trap 'stop_server; rm -rf "$WORK"' EXIT

free_port() {
  "$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

SETTINGS=("no-snapshot" "off" "write" "fsync")
RESULTS=$WORK/results.txt
: >"$RESULTS"
for round in $(seq "$RUNS"); do
  for s in "${SETTINGS[@]}"; do
    dir=$WORK/$s-$round
    mkdir -p "$dir"
    args=(replay --listen "127.0.0.1:0" --metrics-listen off --capacity 2000000
      --samples-per-insert 0 --snapshot-every-s 0)
    if [ "$s" != no-snapshot ]; then
      args+=(--snapshot "$dir/snapshot" --wal-sync "$s")
    fi
    "$PMP" "${args[@]}" >"$dir/server.log" 2>&1 &
    SERVER_PID=$!
    addr=
    for _ in $(seq 100); do
      addr=$(sed -n 's/^pmp replay listening on \([^ ]*\).*/\1/p' "$dir/server.log")
      [ -n "$addr" ] && break
      sleep 0.1
    done
    [ -n "$addr" ] || { echo "bench-wal: pmp replay did not start:" >&2; cat "$dir/server.log" >&2; exit 1; }
    out=$("$LOAD" --addr "http://$addr" --clients "$CLIENTS" --dim "$DIM" --batch "$BATCH" \
      --seconds "$SECONDS_PER_RUN" --sample-batch 256 --json | grep '^{.*"system"' | tail -1)
    stop_server
    echo "$s $out" >>"$RESULTS"
    echo "  round $round, $s: $(echo "$out" | "$PYTHON" -c 'import json, sys; print("{:,.0f} inserts/s".format(json.load(sys.stdin)["inserts_per_s"]))')"
    rm -rf "$dir"
  done
done

"$PYTHON" - "$RESULTS" "$CLIENTS" "$DIM" "$BATCH" "$SECONDS_PER_RUN" "$RUNS" <<'PY'
import json, statistics, sys
path, clients, dim, batch, secs, runs = sys.argv[1:]
by = {}
for line in open(path):
    name, js = line.split(" ", 1)
    by.setdefault(name, []).append(json.loads(js)["inserts_per_s"])
base = statistics.median(by["no-snapshot"])
print()
print(f"{clients} insert streams, dim {dim} ({8 * int(dim) + 12} B/item), batches of {batch}, "
      f"{secs} s per run, median (range) of {runs} runs, loopback")
print()
print("| setting | survives | inserts/s | vs no snapshot |")
print("|---|---|---:|---:|")
survives = {"no-snapshot": "nothing", "off": "a clean stop (snapshot)",
            "write": "a killed process", "fsync": "a power loss"}
for name in ("no-snapshot", "off", "write", "fsync"):
    v = by[name]
    m = statistics.median(v)
    print(f"| {name} | {survives[name]} | {m:,.0f} ({min(v):,.0f}–{max(v):,.0f}) | {m / base:.2f}x |")
PY
