//! Criterion benchmark of a DDQN evaluation (the greedy policy over whole episodes of the real
//! excerpt, default encoder, decisions held 5 steps, road guard on): episodes run one at a
//! time against groups of [`EVAL_LANES`] stepped in lockstep, whose decisions go through the
//! network in one call ([`pmp_common::evaluate::evaluate_in_groups`]). Both give the same
//! metrics; the throughput is episodes per second on this machine's threads.
//!
//! `cargo bench -p pmp-model --bench evaluate` (registered with `harness = false`).

use std::hint::black_box;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use pmp_common::env::{EnvConfig, Scenario};
use pmp_common::evaluate::{EVAL_LANES, evaluate_in_groups};
use pmp_common::ngsim::ParseOptions;
use pmp_model::ddqn::{Ddqn, DdqnConfig, GreedyBatch};
use pmp_model::encoder::EncoderConfig;

fn evaluate(c: &mut Criterion) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
    let (mut sets, _) = pmp_common::ngsim::load(&[path], &ParseOptions::default()).unwrap();
    let sc = Arc::new(Scenario::constant_velocity(sets.remove(0)).unwrap());
    let cfg = DdqnConfig::default();
    let net = Ddqn::new(&cfg, &EncoderConfig::default(), 1).unwrap().inference_network().unwrap();
    let net = Arc::new(Mutex::new(net));
    let env = EnvConfig::default();
    let episodes: Vec<u32> = sc.episodes().into_iter().step_by(9).take(32).collect();
    let mut group = c.benchmark_group("evaluate_ddqn");
    group.sample_size(10);
    group.throughput(Throughput::Elements(episodes.len() as u64));
    for lanes in [1, EVAL_LANES] {
        group.bench_with_input(BenchmarkId::new("lanes", lanes), &lanes, |b, &lanes| {
            b.iter(|| {
                let make = |k| GreedyBatch::for_config(&net, &cfg, k);
                black_box(evaluate_in_groups(&sc, &env, &episodes, lanes, make, &|| {}).unwrap())
            });
        });
    }
    group.finish();
}

criterion_group!(benches, evaluate);
criterion_main!(benches);
