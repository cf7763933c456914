#!/usr/bin/env bash
# Replay service against DeepMind Reverb on this machine, side by side: the same item
# (two float32[DIM] embeddings + action, reward, done), the same client count, the same insert
# and sample batches, loopback only.
#
#   scripts/bench-replay.sh [--clients C] [--dim D] [--batch B] [--seconds S]
#                           [--sample-batch K] [--capacity N] [--window W]
#   (or the environment variables CLIENTS, DIM, BATCH, BENCH_SECONDS, SAMPLE_BATCH, CAPACITY,
#   WINDOW)
#
# 1. sets up .venv-reverb (dm-reverb + tensorflow-cpu, pinned below) on first use;
# 2. builds the release `pmp` binary and the `replay_load` example of pmp-replay;
# 3. starts `pmp replay --listen 127.0.0.1:PORT`, runs replay_load against it, stops it;
# 4. runs scripts/reverb_bench.py (a reverb.Server process + C client processes);
# 5. prints a Markdown table with inserts/s, samples/s and the ratios pmp / reverb, and what
#    one loopback TCP stream carries on this machine (the ceiling of any replay here).
# Logs of both servers and of Reverb's clients go to $LOG_DIR (default bench-data/replay);
# PMP=path runs another `pmp` binary.
set -euo pipefail
cd "$(dirname "$0")/.."

CLIENTS=${CLIENTS:-2}
DIM=${DIM:-64}
BATCH=${BATCH:-64}
SECONDS_PER_PHASE=${BENCH_SECONDS:-10}
SAMPLE_BATCH=${SAMPLE_BATCH:-256}
CAPACITY=${CAPACITY:-1000000}
WINDOW=${WINDOW:-4}
while [ $# -gt 0 ]; do
  case "$1" in
    --clients) CLIENTS=$2; shift 2 ;;
    --dim) DIM=$2; shift 2 ;;
    --batch) BATCH=$2; shift 2 ;;
    --seconds) SECONDS_PER_PHASE=$2; shift 2 ;;
    --sample-batch) SAMPLE_BATCH=$2; shift 2 ;;
    --capacity) CAPACITY=$2; shift 2 ;;
    --window) WINDOW=$2; shift 2 ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "bench-replay: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

PYTHON=${PYTHON:-python3}
REVERB_VENV=.venv-reverb
# dm-reverb 0.14.0 is the last release; it is built against TensorFlow 2.15 (Python 3.8-3.11).
# tensorflow-cpu is the same TensorFlow without the CUDA libraries.
REVERB_PACKAGES=(dm-reverb==0.14.0 tensorflow-cpu==2.15.1 numpy==1.26.4 dm-tree==0.1.10)
REVERB_STAMP=$REVERB_VENV/.pmp-dm-reverb-0.14.0-tf-2.15.1
LOG_DIR=${LOG_DIR:-bench-data/replay}
mkdir -p "$LOG_DIR"
export PATH="$PWD/.venv/bin:$PATH" # the venv whose torch the pmp build links (see Makefile)

if [ ! -f "$REVERB_STAMP" ]; then
  echo "==> setting up $REVERB_VENV with ${REVERB_PACKAGES[*]} (first use only)"
  "$PYTHON" -m venv "$REVERB_VENV"
  "$REVERB_VENV/bin/pip" install --quiet --disable-pip-version-check "${REVERB_PACKAGES[@]}"
  TF_CPP_MIN_LOG_LEVEL=3 "$REVERB_VENV/bin/python" -c 'import reverb, tensorflow as tf; assert tf.__version__ == "2.15.1", tf.__version__'
  touch "$REVERB_STAMP"
fi

if [ ! -e .venv/torch ]; then
  make venv
fi
echo "==> building pmp (release) and the replay_load example"
cargo build --release --quiet -p pmp-drl --bin pmp -p pmp-replay --example replay_load
PMP=${PMP:-./target/release/pmp}
LOAD=./target/release/examples/replay_load

free_port() {
  "$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

SERVER_PID=
stop_server() {
  if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -INT "$SERVER_PID" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
  fi
  SERVER_PID=
}
trap stop_server EXIT

PORT=$(free_port)
echo "==> pmp replay on 127.0.0.1:$PORT (capacity $CAPACITY, uniform)"
# The same table as Reverb's: uniform sampler, FIFO eviction, MinSize(1), no ratio limiter.
"$PMP" replay --listen "127.0.0.1:$PORT" --capacity "$CAPACITY" --sampler uniform \
  --min-size 1 --samples-per-insert 0 --metrics-listen off >"$LOG_DIR/pmp-replay.log" 2>&1 &
SERVER_PID=$!
for _ in $(seq 100); do
  if (exec 3<>"/dev/tcp/127.0.0.1/$PORT") 2>/dev/null; then break; fi
  if ! kill -0 "$SERVER_PID" 2>/dev/null; then
    echo "bench-replay: pmp replay exited; its log ($LOG_DIR/pmp-replay.log):" >&2
    tail -20 "$LOG_DIR/pmp-replay.log" >&2
    exit 1
  fi
  sleep 0.1
done

COMMON=(--clients "$CLIENTS" --dim "$DIM" --batch "$BATCH" --seconds "$SECONDS_PER_PHASE"
  --sample-batch "$SAMPLE_BATCH" --window "$WINDOW" --json)
echo "==> replay_load ${COMMON[*]}  (load average: $(cut -d' ' -f1-3 /proc/loadavg))"
PMP_OUT=$("$LOAD" --addr "http://127.0.0.1:$PORT" "${COMMON[@]}")
echo "$PMP_OUT" | grep -v '^{'
stop_server

echo "==> reverb_bench.py ${COMMON[*]}  (load average: $(cut -d' ' -f1-3 /proc/loadavg))"
REVERB_OUT=$("$REVERB_VENV/bin/python" scripts/reverb_bench.py --capacity "$CAPACITY" "${COMMON[@]}" \
  2>"$LOG_DIR/reverb.log") || {
  echo "bench-replay: reverb_bench.py failed; its log ($LOG_DIR/reverb.log):" >&2
  grep -v 'alarmingly high' "$LOG_DIR/reverb.log" | tail -20 >&2
  exit 1
}
echo "$REVERB_OUT" | grep -v '^{'

LOOPBACK_JSON=$("$PYTHON" scripts/bench_table.py --loopback)
PMP_JSON=$(echo "$PMP_OUT" | grep '^{.*"system"' | tail -1)
REVERB_JSON=$(echo "$REVERB_OUT" | grep '^{.*"system"' | tail -1)
echo
"$PYTHON" - "$PMP_JSON" "$REVERB_JSON" "$LOOPBACK_JSON" <<'EOF'
import json, sys

p, r, wire = json.loads(sys.argv[1]), json.loads(sys.argv[2]), json.loads(sys.argv[3])["loopback_gb_s"]
assert p["item_bytes"] == r["item_bytes"] and p["clients"] == r["clients"], (p, r)
print(f"{p['clients']} clients, {p['item_bytes']} B/item (dim {p['dim']}), insert batch "
      f"{p['batch']}, sample batch {p['sample_batch']}, {p['seconds']:g} s per phase, loopback; "
      f"Reverb: {r['writer']} writer, {r['sampler']} sampler")
print()
print("| | pmp replay | Reverb 0.14.0 | pmp / Reverb |")
print("|---|---:|---:|---:|")
for key, name in (("inserts_per_s", "inserts/s"), ("samples_per_s", "sampled items/s")):
    ratio = p[key] / r[key] if r[key] else float("inf")
    print(f"| {name} | {p[key]:,.0f} | {r[key]:,.0f} | {ratio:.2f}x |")
ceiling = wire * 1e9 / p["item_bytes"]
print()
print(f"The wire: one loopback TCP stream carries {wire:.2f} GB/s here (scripts/bench_table.py "
      f"--loopback), {ceiling:,.0f} items/s of {p['item_bytes']} B before any framing or copying; "
      f"pmp's samples use {p['samples_per_s'] / ceiling:.0%} of it, 50x Reverb would be "
      f"{50 * r['samples_per_s'] / ceiling:.0%}.")
EOF
# One machine-readable line for scripts/bench-table.sh.
echo "{\"bench\": \"replay\", \"pmp\": $PMP_JSON, \"reverb\": $REVERB_JSON}"
