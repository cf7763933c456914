#!/usr/bin/env bash
# Parse + index throughput of `pmp data inspect` against `pandas.read_csv` on the same
# full-density 15-minute window (export CSV): whole process against whole process, and each
# timed inside its own process (parse alone, interpreter and libraries already loaded).
# Prints the median wall and CPU time of RUNS runs each (alternating), MB/s, and the ratios.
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

# One timed run of "$@": prints "wall cpu inproc" in seconds, where inproc is the parse time
# the process measured itself (the last number on its stdout line starting with "parse").
once() {
  local out w u s tmp inproc
  tmp=$(mktemp)
  out=$( { TIMEFORMAT='%R %U %S'; time "$@" >"$tmp" 2>/dev/null; } 2>&1 )
  read -r w u s <<<"$out"
  inproc=$(grep -m1 '^parse' "$tmp" | grep -oE '[0-9]+\.[0-9]+ s' | head -1 | cut -d' ' -f1)
  rm -f "$tmp"
  echo "$w $(echo "$u + $s" | bc -l) ${inproc:-nan}"
}
median() { sort -g | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}'; }

# pandas timed the same way inside its process: read_csv alone, after the interpreter and
# pandas are loaded.
PANDAS='import sys, time, pandas
t = time.perf_counter(); pandas.read_csv(sys.argv[1]); print(f"parse {time.perf_counter() - t:.3f} s")'

# The two sides alternate run by run, so that a burst of load on this shared machine hits
# both alike; each side's median of RUNS runs is compared.
pmp_w=() pmp_c=() pmp_i=() pd_w=() pd_c=() pd_i=()
for _ in $(seq "$RUNS"); do
  read -r w c i < <(once "$PMP" data inspect "$FILE")
  pmp_w+=("$w") pmp_c+=("$c") pmp_i+=("$i")
  read -r w c i < <(once "$PY" -c "$PANDAS" "$FILE")
  pd_w+=("$w") pd_c+=("$c") pd_i+=("$i")
done
pw=$(printf '%s\n' "${pmp_w[@]}" | median) pc=$(printf '%s\n' "${pmp_c[@]}" | median)
dw=$(printf '%s\n' "${pd_w[@]}" | median) dc=$(printf '%s\n' "${pd_c[@]}" | median)
pi=$(printf '%s\n' "${pmp_i[@]}" | median) di=$(printf '%s\n' "${pd_i[@]}" | median)
mbs() { echo "scale=1; $bytes / 1000000 / $1" | bc -l; }
printf '%-28s %10s %10s %12s %14s %12s %14s\n' "" "wall s" "cpu s" "MB/s (wall)" "MB/s per core" "in-process s" "MB/s (in-proc)"
printf '%-28s %10s %10s %12s %14s %12s %14s\n' "pmp data inspect" "$pw" "$pc" "$(mbs "$pw")" "$(mbs "$pc")" "$pi" "$(mbs "$pi")"
printf '%-28s %10s %10s %12s %14s %12s %14s\n' "pandas.read_csv" "$dw" "$dc" "$(mbs "$dw")" "$(mbs "$dc")" "$di" "$(mbs "$di")"
echo "speed-up (wall, median of $RUNS): $(echo "scale=2; $dw / $pw" | bc -l)x"
paired=$(for i in "${!pmp_w[@]}"; do echo "scale=3; ${pd_w[$i]} / ${pmp_w[$i]}" | bc -l; done | median)
echo "speed-up (median of the $RUNS paired runs' ratios): ${paired}x"
inproc=$(for i in "${!pmp_i[@]}"; do echo "scale=3; ${pd_i[$i]} / ${pmp_i[$i]}" | bc -l; done | median)
echo "speed-up in-process (median of the paired ratios): ${inproc}x"
# One machine-readable line for scripts/bench-table.sh.
echo "{\"bench\": \"parse\", \"bytes\": $bytes, \"rows\": $rows, \"pmp_wall_s\": $pw, \"pmp_inproc_s\": $pi, \"pandas_wall_s\": $dw, \"pandas_inproc_s\": $di, \"ratio_wall\": $paired, \"ratio_inproc\": $inproc}"
