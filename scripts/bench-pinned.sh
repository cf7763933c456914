#!/usr/bin/env bash
# The N-machine model of docs/performance.md ("Whole loop and scaling") checked on one machine:
# `pmp local` with its actor processes pinned to ACTOR_CPUS and the replay and the learner to
# SERVER_CPUS (taskset), so that the actors stand for an actor machine of that many cores and
# the learner for a learner machine of the rest. For each actor count in ACTOR_COUNTS, RUNS
# runs; prints env steps/s collected and updates/s learned (the launcher's summary.json, over
# the training interval) and every process's CPU seconds.
#
# Each run's pinned processes and their allowed CPUs are listed in OUT/run-N-I.pins.
#
#   scripts/bench-pinned.sh    (RUNS=2 ACTOR_COUNTS="1 2" ENVS=16 UPDATES=6000 SPI=0
#                               ACTOR_CPUS=0 SERVER_CPUS=1)
#
# SPI is the replay's samples-per-insert limiter (0: each side runs at its own pace).
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-2}
ACTOR_COUNTS=${ACTOR_COUNTS:-1 2}
ENVS=${ENVS:-16}
UPDATES=${UPDATES:-6000}
SPI=${SPI:-0}
ACTOR_CPUS=${ACTOR_CPUS:-0}
SERVER_CPUS=${SERVER_CPUS:-1}
OUT=${OUT:-bench-data/pinned}
PMP=${PMP:-target/release/pmp}
command -v taskset >/dev/null || { echo "bench-pinned: taskset (util-linux) is required" >&2; exit 1; }
mkdir -p "$OUT"

# Pins every child of $1 as it appears, until $1 exits: actors to ACTOR_CPUS, the rest to
# SERVER_CPUS (-a: every thread of the process).
pin_children() {
  local parent=$1 log=$2 pid
  declare -A done=()
  while kill -0 "$parent" 2>/dev/null; do
    for pid in $(pgrep -P "$parent" || true); do
      [ -n "${done[$pid]:-}" ] && continue
      if tr '\0' ' ' < "/proc/$pid/cmdline" 2>/dev/null | grep -q ' actor '; then
        taskset -a -p -c "$ACTOR_CPUS" "$pid" >/dev/null 2>&1 && done[$pid]=actor
      else
        taskset -a -p -c "$SERVER_CPUS" "$pid" >/dev/null 2>&1 && done[$pid]=server
      fi
      [ -n "${done[$pid]:-}" ] && echo "$pid ${done[$pid]} $(grep Cpus_allowed_list "/proc/$pid/status" 2>/dev/null) $(tr '\0' ' ' < "/proc/$pid/cmdline" | cut -c1-60)" >> "$log"
    done
    sleep 0.2
  done
}

printf '| actor processes (cores %s) | learner + replay (cores %s) | run | env steps/s | updates/s | CPU-s: actors, learner, replay | train s |\n|---:|---|---:|---:|---:|---|---:|\n' \
  "$ACTOR_CPUS" "$SERVER_CPUS" > "$OUT/table.md"
for n in $ACTOR_COUNTS; do
  for i in $(seq 1 "$RUNS"); do
    dir="$OUT/run-$n-$i"
    rm -rf "$dir"
    "$PMP" local --out "$dir" --actors "$n" --envs "$ENVS" --updates-per-phase "$UPDATES" \
      --samples-per-insert "$SPI" --progress-every 1000 > "$dir.log" 2>&1 &
    local_pid=$!
    pin_children "$local_pid" "$dir.pins" &
    pinner=$!
    wait "$local_pid" || { echo "run failed: see $dir.log" >&2; exit 1; }
    wait "$pinner" || true
    python3 - "$dir/summary.json" "$n" "$i" "$SERVER_CPUS" >> "$OUT/table.md" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
cpu = {}
for p in s.get("processes", []):
    key = "actors" if p["name"].startswith("actor") else p["name"]
    cpu[key] = cpu.get(key, 0.0) + p["cpu_s"]
print(f"| {sys.argv[2]} | cores {sys.argv[4]} | {sys.argv[3]} | {s['train_env_steps_per_s']:,.0f} | "
      f"{s['train_updates_per_s']:,.0f} | {cpu.get('actors', 0):.1f}, {cpu.get('learner', 0):.1f}, "
      f"{cpu.get('replay', 0):.1f} | {s.get('train_seconds', 0):.1f} |")
PY
    tail -1 "$OUT/table.md"
  done
done
echo
echo "$ENVS environments per actor, samples per insert $SPI, real US-101 excerpt, random encoder"
cat "$OUT/table.md"
