//! Learner updates per second: one Double DQN update (online forward on s, online and target
//! forwards on s′, Huber loss, backward, gradient clip, Adam) on a batch of 256 embeddings, on
//! 2 threads, by both head backends (native, libtorch autograd), for the default head and a few
//! other widths; and the actor's
//! batched forward pass (frozen encoder + head over 16 grids), which bounds env steps/s; and
//! the update's matrix products alone on one thread (ndarray / matrixmultiply, the native
//! head's kernels), in FLOP/s, the ceiling the native update's rate is measured against.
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

/// The default native update as the learner meets it: each update on another batch (64 of them
/// in turn, 9 MB, beyond the caches, as the prefetcher hands the learner a new batch each time)
/// instead of the same batch, whose 145 KB stay in the caches between iterations.
fn updates_fresh_batches(c: &mut Criterion) {
    tch::set_num_threads(threads());
    let cfg = DdqnConfig { batch_size: 256, ..DdqnConfig::default() };
    let mut d = Ddqn::new(&cfg, &EncoderConfig::default(), 0).expect("ddqn");
    let batches: Vec<Batch> =
        (0..64).map(|i| random_batch(d.embedding_dim(), 256, 100 + i)).collect();
    let mut group = c.benchmark_group(format!("ddqn_update_b256_t{}", tch::get_num_threads()));
    group.throughput(Throughput::Elements(1));
    let mut next = 0;
    let id = format!("native_fresh_batches/{}x{}", cfg.hidden[0], cfg.hidden[1]);
    group.bench_function(id, |b| {
        b.iter(|| {
            next = (next + 1) % batches.len();
            black_box(d.update(&batches[next]).expect("update"))
        })
    });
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

/// The native update's matrix products at the default sizes (batch 256, the ego state's 71
/// inputs, head 128×64), one thread: `out[n, o] = x[n, i] · w[o, i]ᵀ` for the online forward on
/// `[s; s′]` (512 rows) and, for the backward pass, `dW1 = dZ1ᵀ · x`. Throughput is in FLOPs
/// (2·n·i·o), so criterion's elements/s are FLOP/s.
fn gemm_shapes(c: &mut Criterion) {
    use ndarray::Array2;
    use ndarray::linalg::general_mat_mul;
    let fill = |r: usize, c: usize| {
        Array2::<f32>::from_shape_fn((r, c), |(a, b)| ((a * 7 + b * 3) % 13) as f32 * 0.1 - 0.6)
    };
    let mut group = c.benchmark_group("head_gemm_t1");
    for (n, i, o) in [(512, 71, 128), (512, 128, 64), (512, 64, 20)] {
        let (x, w) = (fill(n, i), fill(o, i));
        let mut out = Array2::<f32>::zeros((n, o));
        group.throughput(Throughput::Elements((2 * n * i * o) as u64));
        group.bench_function(format!("forward_{n}x{i}x{o}"), |b| {
            b.iter(|| general_mat_mul(1.0, black_box(&x), &w.t(), 0.0, &mut out))
        });
    }
    // dW1 [128, 71] = dZ1ᵀ [128, 256] · x [256, 71].
    let (dz, x) = (fill(256, 128), fill(256, 71));
    let mut dw = Array2::<f32>::zeros((128, 71));
    group.throughput(Throughput::Elements((2 * 256 * 128 * 71) as u64));
    group.bench_function("backward_dw1_128x256x71", |b| {
        b.iter(|| general_mat_mul(1.0, &black_box(&dz).t(), &x, 0.0, &mut dw))
    });
    group.finish();
}

criterion_group!(benches, updates, updates_fresh_batches, actor_forward, gemm_shapes);
criterion_main!(benches);
