#!/usr/bin/env bash
# Parse + index throughput of `pmp data inspect` against `pandas.read_csv` on the same
# full-density 15-minute window (export CSV), whole process against whole process.
# Prints the median wall and CPU time of RUNS runs each, MB/s, and the ratio.
#
#   scripts/bench-parse.sh [FILE]     (default: a synthetic high-congestion US-101 window)
set -euo pipefail
cd "$(dirname "$0")/.."
PMP=${PMP:-./target/release/pmp}
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:-5}
FILE=${1:-bench-data/us101-high-15min.csv}

if [ ! -f "$FILE" ]; then
  mkdir -p "$(dirname "$FILE")"
  echo "generating $FILE (synthetic, us-101, high congestion, 15 minutes)"
  "$PMP" data synth --location us-101 --congestion high --minutes 15 --seed 1 --out "$FILE"
fi
bytes=$(stat -c %s "$FILE")
rows=$(($(wc -l < "$FILE") - 1))
echo "file: $FILE  ($((bytes / 1000000)) MB, $rows rows)"

# Runs "$@" RUNS times; prints "median_wall median_cpu" in seconds.
measure() {
  local walls=() cpus=()
  for _ in $(seq "$RUNS"); do
    local out
    out=$( { TIMEFORMAT='%R %U %S'; time "$@" >/dev/null 2>&1; } 2>&1 )
    read -r w u s <<<"$out"
    walls+=("$w")
    cpus+=("$(echo "$u + $s" | bc -l)")
  done
  local mw mc
  mw=$(printf '%s\n' "${walls[@]}" | sort -g | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}')
  mc=$(printf '%s\n' "${cpus[@]}" | sort -g | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}')
  echo "$mw $mc"
}

read -r pw pc < <(measure "$PMP" data inspect "$FILE")
read -r dw dc < <(measure "$PY" -c 'import sys, pandas; pandas.read_csv(sys.argv[1])' "$FILE")
mbs() { echo "scale=1; $bytes / 1000000 / $1" | bc -l; }
printf '%-28s %10s %10s %12s %14s\n' "" "wall s" "cpu s" "MB/s (wall)" "MB/s per core"
printf '%-28s %10s %10s %12s %14s\n' "pmp data inspect" "$pw" "$pc" "$(mbs "$pw")" "$(mbs "$pc")"
printf '%-28s %10s %10s %12s %14s\n' "pandas.read_csv" "$dw" "$dc" "$(mbs "$dw")" "$(mbs "$dc")"
echo "speed-up (wall, median of $RUNS): $(echo "scale=2; $dw / $pw" | bc -l)x"
