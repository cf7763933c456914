#!/usr/bin/env bash
# The whole distributed loop on this machine: `pmp local` (replay, learner and ACTORS actors as
# processes on 127.0.0.1) on the embedded excerpt, RUNS times per setting; prints the median
# environment steps/s collected and updates/s learned together, over the training interval
# (first environment step to the end of the curriculum), as the launcher's summary.json
# reports them.
#
#   scripts/bench-loop.sh            (RUNS=3 ACTORS=2 ENVS=16 UPDATES=3000 SETTINGS="80 0")
#
# Settings (SETTINGS): the replay's samples-per-insert limiter at 80 (the default of `pmp
# local` at the default decision period of 5 steps), and 0, free running (each side as fast
# as it goes). Each run's summary.json also gives every process's peak resident memory and CPU
# time and the replay's bytes per stored transition: the last run's are printed, then one JSON
# line per setting (scripts/bench-table.sh reads them).
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-3}
ACTORS=${ACTORS:-2}
ENVS=${ENVS:-16}
UPDATES=${UPDATES:-3000}
SETTINGS=${SETTINGS:-80 0}
OUT=${OUT:-bench-data/loop}
PMP=${PMP:-target/release/pmp}
mkdir -p "$OUT"
median() { sort -n | awk '{a[NR]=$1} END {print (NR % 2) ? a[(NR+1)/2] : (a[NR/2] + a[NR/2+1]) / 2}'; }
printf '| samples per insert | runs | env steps/s (median) | updates/s (median) | load average before |\n|---|---:|---:|---:|---|\n' > "$OUT/table.md"
: > "$OUT/json"
for spi in $SETTINGS; do
  : > "$OUT/steps-$spi" ; : > "$OUT/updates-$spi"
  load=$(cut -d' ' -f1-3 /proc/loadavg)
  for i in $(seq 1 "$RUNS"); do
    dir="$OUT/run-$spi-$i"
    rm -rf "$dir"
    "$PMP" local --out "$dir" --actors "$ACTORS" --envs "$ENVS" --updates-per-phase "$UPDATES" \
      --samples-per-insert "$spi" --progress-every 1000 > "$dir.log" 2>&1 || { echo "run failed: see $dir.log" >&2; exit 1; }
    python3 -c "import json,sys; s=json.load(open('$dir/summary.json')); print(s['train_env_steps_per_s']); print(s['train_updates_per_s'], file=sys.stderr)" \
      >> "$OUT/steps-$spi" 2>> "$OUT/updates-$spi"
    echo "spi $spi run $i: $(tail -1 "$OUT/steps-$spi") env steps/s, $(tail -1 "$OUT/updates-$spi") updates/s"
  done
  steps=$(median < "$OUT/steps-$spi") updates=$(median < "$OUT/updates-$spi")
  printf '| %s | %s | %.0f | %.0f | %s |\n' "$spi" "$RUNS" "$steps" "$updates" "$load" >> "$OUT/table.md"
  python3 - "$dir/summary.json" "$spi" "$steps" "$updates" "$ACTORS" "$ENVS" "$RUNS" >> "$OUT/json" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
print(json.dumps({"bench": "loop", "samples_per_insert": int(sys.argv[2]),
                  "env_steps_per_s": float(sys.argv[3]), "updates_per_s": float(sys.argv[4]),
                  "actors": int(sys.argv[5]), "envs": int(sys.argv[6]), "runs": int(sys.argv[7]),
                  "train_seconds": s.get("train_seconds"), "env_steps": s.get("env_steps"), "updates": s.get("updates"),
                  "bytes_per_item": s.get("replay_bytes_per_item"),
                  "processes": s.get("processes", [])}))
EOF
done
echo
echo "$ACTORS actors × $ENVS environments, learner batch 256, real US-101 excerpt, random encoder, $(nproc) cores"
cat "$OUT/table.md"
echo
python3 - "$OUT/json" <<'EOF'
import json, sys
for line in open(sys.argv[1]):
    r = json.loads(line)
    procs = ", ".join(f"{p['name']} {p['peak_rss_mb']:.0f} MB / {p['cpu_s']:.1f} CPU-s" for p in r["processes"])
    print(f"samples per insert {r['samples_per_insert']}, last run: {r['bytes_per_item'] or 0:.0f} B per stored transition; {procs}")
EOF
cat "$OUT/json"
