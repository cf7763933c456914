#!/usr/bin/env bash
# Coverage-guided fuzzing of the readers of untrusted bytes (`make fuzz`): libFuzzer through
# cargo-fuzz on the targets of fuzz/ (the NGSIM parsers, the compact grid decoder, the
# replay's snapshot and log readers, raw and with the records re-framed, the checkpoint
# files' checks).
#
#  1. checks for a nightly toolchain (cargo-fuzz builds with sanitizers, which need it) and
#     installs cargo-fuzz (crates.io, pinned) when it is missing;
#  2. writes the seed corpora with the stable harnesses (`PMP_FUZZ_SEEDS_OUT`, the `fuzz_*`
#     tests of pmp-common and pmp-replay): the valid inputs they start from;
#  3. runs each target for FUZZ_SECONDS (default 60) from its corpus (fuzz/corpus/TARGET, kept
#     between runs) and its seeds, and prints runs, coverage and corpus size per target.
#
# A crash fails the script; libFuzzer leaves the input under fuzz/artifacts/TARGET/ and
# `cargo +nightly fuzz run TARGET fuzz/artifacts/TARGET/crash-…` replays it.
# Environment: FUZZ_SECONDS, FUZZ_TARGETS (space-separated subset).
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
seconds=${FUZZ_SECONDS:-60}
targets=${FUZZ_TARGETS:-ngsim_parse compact_grid replay_snapshot replay_log replay_log_records checkpoint}
CARGO_FUZZ_VERSION=0.13.2

if ! rustup toolchain list 2>/dev/null | grep -q '^nightly'; then
    echo "make fuzz needs a nightly Rust toolchain for the sanitizer build (rustup toolchain install nightly);" >&2
    echo "the stable mutation fuzzers run in make test (the fuzz_* tests)." >&2
    exit 1
fi
if ! cargo fuzz --version 2>/dev/null | grep -q "$CARGO_FUZZ_VERSION"; then
    cargo install cargo-fuzz --version "$CARGO_FUZZ_VERSION" --locked
fi

seeds=$root/fuzz/seeds
rm -rf "$seeds"
seed_log=$(mktemp)
if ! PMP_FUZZ_SEEDS_OUT=$seeds PMP_FUZZ_ITERS=300 \
    cargo test --release -p pmp-common -p pmp-replay --lib fuzz_ >"$seed_log" 2>&1; then
    cat "$seed_log" >&2
    echo "the stable harnesses failed while writing the seeds" >&2
    exit 1
fi
rm -f "$seed_log"

# The seed directories of each target (the harnesses' corpus names).
seeds_of() {
    case $1 in
    ngsim_parse) echo "$seeds/trajectories-export.csv $seeds/trajectories-0750am-0805am.txt" ;;
    compact_grid) echo "$seeds/compact-grid" ;;
    replay_snapshot) echo "$seeds/replay-snapshot" ;;
    replay_log) echo "$seeds/replay-log-raw" ;;
    replay_log_records) echo "$seeds/replay-log-records" ;;
    checkpoint) echo "$seeds/checkpoint-files" ;;
    *) echo "unknown target $1" >&2; exit 1 ;;
    esac
}

cd fuzz
cargo +nightly fuzz build -O
summary=()
for t in $targets; do
    mkdir -p "corpus/$t"
    log=$(mktemp)
    # shellcheck disable=SC2046
    if ! cargo +nightly fuzz run -O "$t" "corpus/$t" $(seeds_of "$t") -- \
        -max_total_time="$seconds" -rss_limit_mb=4096 -print_final_stats=1 >"$log" 2>&1; then
        tail -40 "$log" >&2
        echo "fuzz target $t crashed: the input is under fuzz/artifacts/$t/" >&2
        exit 1
    fi
    runs=$(awk '/stat::number_of_executed_units/ {print $2}' "$log")
    cov=$(grep -oE 'DONE +cov: [0-9]+' "$log" | grep -oE '[0-9]+$' | tail -1)
    corpus=$(find "corpus/$t" -type f | wc -l)
    summary+=("$(printf '%-16s %10s runs in %ss, coverage %s edges, corpus %s inputs, 0 crashes' "$t" "$runs" "$seconds" "${cov:-?}" "$corpus")")
    rm -f "$log"
done
printf '%s\n' "${summary[@]}"
