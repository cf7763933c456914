//! Environment steps per second on one core: cached constant-velocity predictions, the full
//! PMP grid built every step, reward and metrics included, no neural network.
//!
//! `cargo bench -p pmp-common --bench env` (the README quotes its median).

use std::path::PathBuf;
use std::sync::Arc;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use pmp_common::action::{Action, ActionConfig};
use pmp_common::env::{EnvConfig, Scenario, VecEnv};
use pmp_common::labels::LabelConfig;
use pmp_common::ngsim::{self, ParseOptions};
use pmp_common::predict::{ConstantVelocity, PredictionCache};

/// The real excerpt (about 22 vehicles per frame).
fn excerpt() -> Arc<Scenario> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
    scenario(&path)
}

/// Full-density synthetic traffic: 3 minutes of high-congestion US-101 (about 170 vehicles
/// on the section at once, as in a full NGSIM window).
fn dense() -> Arc<Scenario> {
    use pmp_common::synth::{Congestion, SynthConfig, SynthFormat, write_file};
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("dense.csv");
    let cfg = SynthConfig {
        congestion: Some(Congestion::High),
        minutes: 3.0,
        seed: 3,
        ..SynthConfig::default()
    };
    write_file(&cfg, SynthFormat::Export, &path).expect("synthetic data");
    scenario(&path)
}

fn scenario(path: &std::path::Path) -> Arc<Scenario> {
    let (ds, _) = ngsim::load_one(&[path.to_path_buf()], &ParseOptions::default()).expect("data");
    let preds = PredictionCache::build(&ds, &ConstantVelocity::default()).expect("cache");
    Arc::new(
        Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default())
            .expect("scenario"),
    )
}

fn bench_env(c: &mut Criterion) {
    bench_scenario(c, "excerpt", excerpt());
    bench_scenario(c, "dense_synthetic", dense());
}

fn bench_scenario(c: &mut Criterion, name: &str, sc: Arc<Scenario>) {
    let n = 64;
    let mut venv = VecEnv::new(Arc::clone(&sc), EnvConfig::default(), n, 7).expect("envs");
    // A fixed, varied action sequence: cruise mostly, some steering and speed changes.
    let actions: Vec<Vec<Action>> = (0..16)
        .map(|k| {
            (0..n)
                .map(|i| {
                    let lon = if (i + k) % 5 == 0 { 0 } else { 1 };
                    let lat = if (i * 7 + k) % 11 == 0 {
                        1
                    } else if (i * 3 + k) % 13 == 0 {
                        3
                    } else {
                        2
                    };
                    Action::from_index(lat * 4 + lon).unwrap_or(Action::CRUISE)
                })
                .collect()
        })
        .collect();
    let mut out = Vec::with_capacity(n);
    let mut group = c.benchmark_group("env");
    group.throughput(Throughput::Elements(n as u64));
    let mut k = 0;
    group.bench_function(format!("{name}/vec_env_step_pmp_64"), |b| {
        b.iter(|| {
            venv.step(&actions[k % actions.len()], &mut out).expect("step");
            k += 1;
        })
    });
    group.finish();
}

criterion_group!(benches, bench_env);
criterion_main!(benches);
