//! Criterion benchmark of the export-line parser's compute alone: the word-at-a-time fast
//! path over the real US-101 excerpt, decompressed into memory first (no file, no page
//! faults, no allocation), in bytes per second on one core. The whole parse and index of a
//! file, page faults and threads included, is `scripts/bench-parse.sh`'s row of the
//! benchmark table.
//!
//! `cargo bench -p pmp-common --bench parse` (registered with `harness = false`).

use std::hint::black_box;
use std::io::Read;
use std::path::PathBuf;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};

fn excerpt_text() -> Vec<u8> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
    let file = std::fs::File::open(&path).expect("the real NGSIM excerpt is in the repository");
    let mut text = Vec::new();
    flate2::read::MultiGzDecoder::new(file)
        .read_to_end(&mut text)
        .expect("the real NGSIM excerpt decompresses");
    text
}

fn bench_parse(c: &mut Criterion) {
    let text = excerpt_text();
    // The header and the lines the fast path leaves to the checked parser are skipped.
    let (parsed, left, _) = pmp_common::ngsim::fast_export_lines(&text);
    assert!(parsed > 100_000 && left < 10, "the fast path takes the excerpt: {parsed} / {left}");
    let mut g = c.benchmark_group("parse");
    g.throughput(Throughput::Bytes(text.len() as u64));
    g.bench_function("fast_export_lines/us101-excerpt", |b| {
        b.iter(|| black_box(pmp_common::ngsim::fast_export_lines(black_box(&text))))
    });
    g.finish();
}

criterion_group!(benches, bench_parse);
criterion_main!(benches);
