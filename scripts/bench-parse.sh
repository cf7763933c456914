#!/usr/bin/env bash
# Parse + index throughput of `pmp data inspect` against `pandas.read_csv` on the same
# full-density 15-minute window (export CSV), whole process against whole process.
# Prints the median wall and CPU time of RUNS runs each (alternating), MB/s, and the ratio.
#
#   scripts/bench-parse.sh [FILE]     (default: a synthetic high-congestion US-101 window)
set -euo pipefail
cd "$(dirname "$0")/.."
PMP=${PMP:-./target/release/pmp}
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:-9}
FILE=${1:-bench-data/us101-high-15min.csv}

if [ ! -f "$FILE" ]; then
  mkdir -p "$(dirname "$FILE")"
  echo "generating $FILE (synthetic, us-101, high congestion, 15 minutes)"
  "$PMP" data synth --location us-101 --congestion high --minutes 15 --seed 1 --out "$FILE"
fi
bytes=$(stat -c %s "$FILE")
rows=$(($(wc -l < "$FILE") - 1))
echo "file: $FILE  ($((bytes / 1000000)) MB, $rows rows)"

# One timed run of "$@": prints "wall cpu" in seconds.
once() {
  local out w u s
  out=$( { TIMEFORMAT='%R %U %S'; time "$@" >/dev/null 2>&1; } 2>&1 )
  read -r w u s <<<"$out"
  echo "$w $(echo "$u + $s" | bc -l)"
}
median() { sort -g | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}'; }

# The two sides alternate run by run, so that a burst of load on this shared machine hits
# both alike; each side's median of RUNS runs is compared.
pmp_w=() pmp_c=() pd_w=() pd_c=()
for _ in $(seq "$RUNS"); do
  read -r w c < <(once "$PMP" data inspect "$FILE")
  pmp_w+=("$w") pmp_c+=("$c")
  read -r w c < <(once "$PY" -c 'import sys, pandas; pandas.read_csv(sys.argv[1])' "$FILE")
  pd_w+=("$w") pd_c+=("$c")
done
pw=$(printf '%s\n' "${pmp_w[@]}" | median) pc=$(printf '%s\n' "${pmp_c[@]}" | median)
dw=$(printf '%s\n' "${pd_w[@]}" | median) dc=$(printf '%s\n' "${pd_c[@]}" | median)
mbs() { echo "scale=1; $bytes / 1000000 / $1" | bc -l; }
printf '%-28s %10s %10s %12s %14s\n' "" "wall s" "cpu s" "MB/s (wall)" "MB/s per core"
printf '%-28s %10s %10s %12s %14s\n' "pmp data inspect" "$pw" "$pc" "$(mbs "$pw")" "$(mbs "$pc")"
printf '%-28s %10s %10s %12s %14s\n' "pandas.read_csv" "$dw" "$dc" "$(mbs "$dw")" "$(mbs "$dc")"
echo "speed-up (wall, median of $RUNS): $(echo "scale=2; $dw / $pw" | bc -l)x"
paired=$(for i in "${!pmp_w[@]}"; do echo "scale=3; ${pd_w[$i]} / ${pmp_w[$i]}" | bc -l; done | median)
echo "speed-up (median of the $RUNS paired runs' ratios): ${paired}x"
