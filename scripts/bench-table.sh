#!/usr/bin/env bash
# One benchmark table (`make bench`): the criterion micro benchmarks, the scripted end-to-end
# runs and their peers, side by side, collected by scripts/bench_table.py into
# bench-data/table/table.md (each row: measurement, peer or physical reference, ratio, target).
#
#   scripts/bench-table.sh           full settings (about 20 minutes on 2 cores)
#   QUICK=1 scripts/bench-table.sh   short criterion runs, fewer repeats (about 8 minutes)
#   SKIP_REPLAY=1 ...                without the Reverb comparison (its first run installs
#                                    dm-reverb and TensorFlow into .venv-reverb)
#
# Peers run in the same script, one after the other, on the same machine: PyTorch in Python
# for the learner, pandas for the parser, Reverb for the replay. The machine probe (sgemm
# GFLOP/s, memory copy GB/s) gives the physical references.
set -euo pipefail
cd "$(dirname "$0")/.."
export PATH="$PWD/.venv/bin:$PATH"
OUT=${OUT:-bench-data/table}
QUICK=${QUICK:-0}
mkdir -p "$OUT"
if [ "$QUICK" = 1 ]; then
  CRIT=(--warm-up-time 1 --measurement-time 2)
  PEER=(--updates 1000 --repeats 3)
  PARSE_RUNS=3 LOOP_RUNS=1 REPLAY_SECONDS=4
else
  CRIT=()
  PEER=(--updates 2000 --repeats 5)
  PARSE_RUNS=9 LOOP_RUNS=3 REPLAY_SECONDS=10
fi
step() { echo; echo "==> $*  (load average: $(cut -d' ' -f1-3 /proc/loadavg))"; }

step "machine probe"
.venv/bin/python scripts/bench_table.py --probe "$OUT"

step "criterion: environment, grids, parser, encoder, replay draw, learner"
cargo build --release --bins
cargo bench -p pmp-common --bench env -- "${CRIT[@]}"
cargo bench -p pmp-common --bench grid -- "${CRIT[@]}" step_mask_and_build_pmp
cargo bench -p pmp-common --bench parse -- "${CRIT[@]}"
cargo bench -p pmp-model --bench encoder -- "${CRIT[@]}" encoder_forward_1_core/64
cargo bench -p pmp-replay --bench sample -- "${CRIT[@]}" draw_uniform/1048576
for t in 1 2; do
  PMP_BENCH_THREADS=$t cargo bench -p pmp-model --bench ddqn -- "${CRIT[@]}" "128x64|actor_forward"
done

step "PyTorch DDQN update (the learner's peer)"
.venv/bin/python scripts/ddqn_torch_bench.py "${PEER[@]}" | tee "$OUT/ddqn-peer.json"

step "parse + index against pandas"
RUNS=$PARSE_RUNS scripts/bench-parse.sh | tee "$OUT/parse.log"
grep '^{' "$OUT/parse.log" > "$OUT/parse.json"

step "the whole loop"
RUNS=$LOOP_RUNS scripts/bench-loop.sh | tee "$OUT/loop.log"
grep '^{' "$OUT/loop.log" > "$OUT/loop.json"

if [ "${SKIP_REPLAY:-0}" != 1 ]; then
  step "replay against Reverb"
  BENCH_SECONDS=$REPLAY_SECONDS scripts/bench-replay.sh | tee "$OUT/replay.log"
  grep '^{"bench": "replay"' "$OUT/replay.log" > "$OUT/replay.json" || true
else
  rm -f "$OUT/replay.json"
fi

step "table"
python3 scripts/bench_table.py "$OUT"
echo "written: $OUT/table.md"
