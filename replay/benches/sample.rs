//! Criterion benchmark of the replay's sample path, split into its parts: drawing a batch
//! from the store (the work done under the table's lock: random draws, reading the items,
//! copying them into the wire form), encoding the `SampledBatch` response with prost (what
//! tonic does after the lock is released), and decoding it again (the client's side).
//!
//! The main store holds 2^20 items of two 64-value embeddings, as `make bench-replay`'s table
//! does once full: far beyond the caches, so every drawn item is a read from main memory.
//! A second, cache-resident store shows what the memory latency costs.
//!
//! `cargo bench -p pmp-replay --bench sample` (registered with `harness = false`).

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use pmp_proto::v1::{SampledBatch, Transition};
use pmp_replay::store::{SamplerKind, TransitionStore};
use prost::Message;
use prost::bytes::Bytes;

const DIM: usize = 64;
const BATCH: usize = 256;

fn filled(items: usize, sampler: SamplerKind) -> TransitionStore {
    let mut store = TransitionStore::new(items, DIM, sampler, 0.6, 7).unwrap();
    let mut s = vec![0.0f32; DIM];
    let mut s2 = vec![0.0f32; DIM];
    for i in 0..items {
        s.iter_mut().enumerate().for_each(|(j, v)| *v = (i + j) as f32 * 1e-3);
        s2.iter_mut().enumerate().for_each(|(j, v)| *v = (i * 3 + j) as f32 * 1e-3);
        store.push_values(&s, &s2, (i % 20) as u8, i as f32 * 1e-4, i % 97 == 0, 0.0);
    }
    store
}

fn sample(c: &mut Criterion) {
    let mut group = c.benchmark_group("replay_sample");
    group.throughput(Throughput::Elements(BATCH as u64));
    for (name, items, sampler) in [
        ("draw_uniform", 1 << 20, SamplerKind::Uniform),
        ("draw_uniform", 1 << 12, SamplerKind::Uniform),
        ("draw_prioritized", 1 << 20, SamplerKind::Prioritized),
    ] {
        let mut store = filled(items, sampler);
        group.bench_with_input(BenchmarkId::new(name, items), &items, |b, _| {
            b.iter(|| black_box(store.sample(BATCH).unwrap()))
        });
    }
    let mut store = filled(1 << 12, SamplerKind::Uniform);
    let response = store.sample(BATCH).unwrap().into_batch(store.len() as u64, 0);
    let mut buf = Vec::with_capacity(response.encoded_len());
    group.bench_function("encode", |b| {
        b.iter(|| {
            buf.clear();
            response.encode(&mut buf).unwrap();
            black_box(buf.len())
        })
    });
    let wire = response.encode_to_vec();
    // tonic decodes from the `BytesMut` its frames arrive in: the embeddings become views
    // of that buffer. From a plain slice each one is a copy.
    let frame = Bytes::from(wire.clone());
    group.bench_function("decode", |b| {
        b.iter(|| black_box(SampledBatch::decode(frame.clone()).unwrap()))
    });
    group.bench_function("decode_copying", |b| {
        b.iter(|| black_box(SampledBatch::decode(wire.as_slice()).unwrap()))
    });
    group.bench_function("drop", |b| {
        b.iter_batched(|| response.clone(), drop, criterion::BatchSize::SmallInput)
    });
    group.finish();
    // The bench's own check that the batch is what a client expects.
    let t: &Transition = &response.transitions[0];
    assert_eq!(t.embedding.len(), 4 * DIM);
    assert_eq!(t.next_embedding.len(), 4 * DIM);
}

criterion_group!(benches, sample);
criterion_main!(benches);
