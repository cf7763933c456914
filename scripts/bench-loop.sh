#!/usr/bin/env bash
# The whole distributed loop on this machine: `pmp local` (replay, learner and two actors as
# processes on 127.0.0.1) on the embedded excerpt, RUNS times per setting; prints the median
# environment steps/s collected and updates/s learned together, over the training interval
# (first environment step to the end of the curriculum), as the launcher's summary.json
# reports them.
#
#   scripts/bench-loop.sh            (RUNS=3 ACTORS=2 ENVS=16 UPDATES=3000 by default)
#
# Two settings: the replay's samples-per-insert limiter at 16 (the default of `pmp local`),
# and free running (no ratio: each side as fast as it goes).
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-3}
ACTORS=${ACTORS:-2}
ENVS=${ENVS:-16}
UPDATES=${UPDATES:-3000}
OUT=${OUT:-bench-data/loop}
PMP=${PMP:-target/release/pmp}
mkdir -p "$OUT"
median() { sort -n | awk '{a[NR]=$1} END {print (NR % 2) ? a[(NR+1)/2] : (a[NR/2] + a[NR/2+1]) / 2}'; }
printf '| samples per insert | runs | env steps/s (median) | updates/s (median) | load average before |\n|---|---:|---:|---:|---|\n' > "$OUT/table.md"
for spi in 16 0; do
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
  printf '| %s | %s | %.0f | %.0f | %s |\n' "$spi" "$RUNS" "$(median < "$OUT/steps-$spi")" "$(median < "$OUT/updates-$spi")" "$load" >> "$OUT/table.md"
done
echo
echo "$ACTORS actors × $ENVS environments, learner batch 256, real US-101 excerpt, random encoder, $(nproc) cores"
cat "$OUT/table.md"
