//! Criterion benchmark of the state encoder's forward pass on ONE core, in states per second
//! (criterion's element throughput), at batch 1, 64 and 256, for the default
//! `EncoderConfig`. The actors run the encoder on every step; the target is at least 5,000
//! states/s per core at batch 64 and above.
//!
//! `cargo bench -p pmp-model --bench encoder` (registered with `harness = false`). The same
//! figures, without criterion: `cargo test -p pmp-model --release --lib
//! imitation::tests::encoder_throughput_on_one_core -- --ignored --nocapture`.

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use pmp_common::grid::{CHANNELS, COLS, ROWS};
use pmp_model::encoder::{Encoder, EncoderConfig, NativeEncoder};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

fn encoder_forward(c: &mut Criterion) {
    // libtorch's thread count is per calling thread; criterion runs on this one.
    tch::set_num_threads(1);
    let cfg = EncoderConfig::default();
    let vs = nn::VarStore::new(Device::Cpu);
    let enc = Encoder::new(&(vs.root() / "encoder"), &cfg);
    let mut group = c.benchmark_group("encoder_forward_1_core");
    for batch in [1i64, 64, 256] {
        // Occupancy-like input: about 5 % of the cells set.
        let x = Tensor::rand(
            [batch, CHANNELS as i64, ROWS as i64, COLS as i64],
            (Kind::Float, Device::Cpu),
        )
        .lt(0.05)
        .to_kind(Kind::Float);
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_with_input(BenchmarkId::from_parameter(batch), &x, |b, x| {
            b.iter(|| tch::no_grad(|| black_box(enc.forward(black_box(x)))));
        });
    }
    group.finish();

    // The same weights and grids through the native forward pass (what actors and
    // evaluation run), on this one thread.
    let native = NativeEncoder::of(&enc).expect("weights").expect("default widths");
    let mut group = c.benchmark_group("encoder_forward_native_1_core");
    for batch in [1usize, 64, 256] {
        let x = Tensor::rand(
            [batch as i64, CHANNELS as i64, ROWS as i64, COLS as i64],
            (Kind::Float, Device::Cpu),
        )
        .lt(0.05)
        .to_kind(Kind::Float);
        let mut grids = vec![0f32; x.numel()];
        x.copy_data(&mut grids, x.numel());
        let mut out = vec![0f32; batch * native.embedding()];
        let mut scratch = Vec::new();
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_with_input(BenchmarkId::from_parameter(batch), &grids, |b, g| {
            b.iter(|| native.forward(black_box(g), batch, &mut out, &mut scratch));
        });
    }
    group.finish();
}

criterion_group!(benches, encoder_forward);
criterion_main!(benches);
