//! Learner updates per second: one Double DQN update (online forward on s, online and target
//! forwards on s′, Huber loss, backward, gradient clip, Adam) on a batch of 256 embeddings, on
//! 2 threads, by both head backends (native, libtorch autograd), for the default head and a few
//! other widths; and the actor's
//! batched forward pass (frozen encoder + head over 16 grids), which bounds env steps/s.
//!
//! `cargo bench -p pmp-model --bench ddqn` (target: ≥ 3,000 updates/s at batch 256, docs/performance.md).
//! `PMP_BENCH_THREADS` overrides the libtorch thread count (default 2).

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};

use pmp_common::grid::{ContextGrid, LEN};
use pmp_model::ddqn::{Batch, Ddqn, DdqnConfig, HeadBackend};
use pmp_model::encoder::EncoderConfig;

fn threads() -> i32 {
    std::env::var("PMP_BENCH_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(2)
}

fn random_batch(dim: usize, n: usize, seed: u64) -> Batch {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut batch = Batch::new(dim);
    for _ in 0..n {
        // Embeddings are ReLU outputs: non-negative, many zeros.
        let mut emb =
            || -> Vec<f32> { (0..dim).map(|_| rng.random::<f32>().max(0.5) - 0.5).collect() };
        let (s, s2) = (emb(), emb());
        let a = rng.random_range(0..20u8);
        let r = rng.random_range(-5.0f32..5.0);
        let done = rng.random_bool(0.02);
        batch.push_parts(&s, a, r, &s2, done).expect("valid transition");
    }
    batch
}

fn updates(c: &mut Criterion) {
    tch::set_num_threads(threads());
    let enc = EncoderConfig::default();
    let default_hidden = DdqnConfig::default().hidden;
    let mut group = c.benchmark_group(format!("ddqn_update_b256_t{}", tch::get_num_threads()));
    group.throughput(Throughput::Elements(1));
    for backend in [HeadBackend::Native, HeadBackend::Libtorch] {
        for hidden in [default_hidden, [64, 64], [128, 128], [256, 256]] {
            let cfg = DdqnConfig { hidden, batch_size: 256, backend, ..DdqnConfig::default() };
            let mut d = Ddqn::new(&cfg, &enc, 0).expect("ddqn");
            // The head's input: the embedding and, with the ego state, its features.
            let batch = random_batch(d.embedding_dim(), 256, 1);
            let name = match backend {
                HeadBackend::Native => "native",
                HeadBackend::Libtorch => "libtorch",
            };
            let id = BenchmarkId::new(name, format!("{}x{}", hidden[0], hidden[1]));
            group.bench_function(id, |b| b.iter(|| black_box(d.update(&batch).expect("update"))));
        }
    }
    group.finish();
}

fn actor_forward(c: &mut Criterion) {
    tch::set_num_threads(1);
    let cfg = DdqnConfig::default();
    let d = Ddqn::new(&cfg, &EncoderConfig::default(), 0).expect("ddqn");
    let mut net = d.inference_network().expect("network");
    let mut rng = rand::rngs::StdRng::seed_from_u64(2);
    let grids: Vec<ContextGrid> = (0..16)
        .map(|_| {
            let mut g = ContextGrid::new();
            for v in g.values_mut().iter_mut().take(LEN) {
                *v = if rng.random_bool(0.05) { 1.0 } else { 0.0 };
            }
            g
        })
        .collect();
    let (mut emb, mut greedy) = (Vec::new(), Vec::new());
    let mut group = c.benchmark_group("actor_forward_t1");
    group.throughput(Throughput::Elements(grids.len() as u64));
    group.bench_function("encoder_and_head_16_grids", |b| {
        b.iter(|| {
            net.embed_and_act(grids.iter(), &mut emb, &mut greedy);
            black_box(greedy[0])
        })
    });
    group.finish();
}

criterion_group!(benches, updates, actor_forward);
criterion_main!(benches);
