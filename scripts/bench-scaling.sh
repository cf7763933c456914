#!/usr/bin/env bash
# Scaling of the whole loop on this machine: `pmp local` free running (no samples-per-insert
# limiter) with 1, 2, 4 and 8 actor processes and the learner on 1 or 2 threads; env steps/s,
# updates/s and each process kind's CPU per unit of work (from summary.json), RUNS runs each
# (median). docs/performance.md, "Scaling", builds its model of N machines from these figures.
#
#   scripts/bench-scaling.sh          (ACTOR_COUNTS="1 2 4 8" THREADS="1 2" RUNS=1 UPDATES=3000)
set -euo pipefail
cd "$(dirname "$0")/.."
ACTOR_COUNTS=${ACTOR_COUNTS:-1 2 4 8}
THREADS=${THREADS:-1 2}
RUNS=${RUNS:-1}
UPDATES=${UPDATES:-3000}
ENVS=${ENVS:-16}
OUT=${OUT:-bench-data/scaling}
PMP=${PMP:-target/release/pmp}
mkdir -p "$OUT"
: > "$OUT/json"
for t in $THREADS; do
  for n in $ACTOR_COUNTS; do
    for i in $(seq 1 "$RUNS"); do
      dir="$OUT/a$n-t$t-$i"
      rm -rf "$dir"
      "$PMP" local --out "$dir" --actors "$n" --envs "$ENVS" --updates-per-phase "$UPDATES" \
        --samples-per-insert 0 --learner-threads "$t" --progress-every 1000 > "$dir.log" 2>&1 \
        || { echo "run failed: see $dir.log" >&2; exit 1; }
      python3 - "$dir/summary.json" "$n" "$t" "$(cut -d' ' -f1 /proc/loadavg)" >> "$OUT/json" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
procs = s.get("processes", [])
actor_cpu = sum(p["cpu_s"] for p in procs if p["name"].startswith("actor"))
learner_cpu = sum(p["cpu_s"] for p in procs if p["name"] == "learner")
replay_cpu = sum(p["cpu_s"] for p in procs if p["name"] == "replay")
print(json.dumps({"actors": int(sys.argv[2]), "learner_threads": int(sys.argv[3]), "load": float(sys.argv[4]),
                  "env_steps_per_s": s["train_env_steps_per_s"], "updates_per_s": s["train_updates_per_s"],
                  "env_steps": s["env_steps"], "updates": s["updates"],
                  "actor_cpu_us_per_step": 1e6 * actor_cpu / max(s["env_steps"], 1),
                  "learner_cpu_ms_per_update": 1e3 * learner_cpu / max(s["updates"], 1),
                  "replay_cpu_s": replay_cpu, "seconds": s["seconds"]}))
EOF
      tail -1 "$OUT/json"
    done
  done
done
python3 - "$OUT/json" <<'EOF'
import json, statistics, sys
from collections import defaultdict
runs = defaultdict(list)
for line in open(sys.argv[1]):
    r = json.loads(line)
    runs[(r["learner_threads"], r["actors"])].append(r)
print()
print("| learner threads | actor processes | env steps/s | updates/s | actor CPU µs / env step | learner CPU ms / update | runs |")
print("|---:|---:|---:|---:|---:|---:|---:|")
for (t, n), rs in sorted(runs.items()):
    med = lambda k: statistics.median(r[k] for r in rs)
    print(f"| {t} | {n} | {med('env_steps_per_s'):,.0f} | {med('updates_per_s'):,.0f} | {med('actor_cpu_us_per_step'):.0f} | {med('learner_cpu_ms_per_update'):.2f} | {len(rs)} |")
EOF
