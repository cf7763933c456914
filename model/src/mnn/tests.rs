use super::*;
use std::path::PathBuf;
use std::time::Instant;

use tch::Device;
use tch::nn::{self, VarStore};

use pmp_common::ngsim::Dataset;
use pmp_common::predict::{BATCH_ROWS, ConstantVelocity, HORIZON, Predictor};

use super::inputs::fill_history;
use crate::checkpoint::{self, DataFingerprint, Manifest, ModelKind};
use pmp_common::ngsim::{Location, ParseOptions, ParseReport, RawRow};
use pmp_common::predict::{PredictionCache, rmse_by_horizon};
use std::sync::{LazyLock, Mutex};

static REAL: LazyLock<Dataset> = LazyLock::new(|| {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
    pmp_common::ngsim::load_one(&[path], &ParseOptions::default()).unwrap().0
});

/// The configuration of the tests' training run: small enough for about 20 s in the debug
/// profile (libtorch does the math), enough to beat constant velocity clearly.
fn test_config() -> MnnConfig {
    MnnConfig { epochs: 20, max_samples: 40_000, ..MnnConfig::default() }
}

/// One training run on the real excerpt, shared by the tests that need a trained model.
static TRAINED: LazyLock<Mutex<(MnnModel, TrainReport)>> = LazyLock::new(|| {
    // The tensors are small: libtorch's intra-op threads only add synchronisation, which
    // costs many times the work on a busy machine.
    tch::set_num_threads(1);
    let started = Instant::now();
    let mut batches = 0usize;
    let (model, report) =
        train(&test_config(), std::slice::from_ref(&*REAL), &mut |_| batches += 1).unwrap();
    assert_eq!(batches, report.epochs.len() * report.train_samples.div_ceil(512));
    eprintln!("trained in {:.1} s (with evaluation)", started.elapsed().as_secs_f64());
    Mutex::new((model, report))
});

fn raw_track(vehicle: u32, first: u32, n: u32, pos: impl Fn(u32) -> (f32, f32)) -> Vec<RawRow> {
    RawRow::track(vehicle, first, n, 12.5, pos)
}

fn dataset(rows: Vec<RawRow>) -> Dataset {
    Dataset::from_rows(Location::Us101, 0, rows, &mut ParseReport::default(), false).unwrap()
}

#[test]
fn mnn_split_by_vehicle_is_disjoint_and_deterministic() {
    let ds = &*REAL;
    let (train, val) = split_by_vehicle(ds, 0.2, 7);
    assert_eq!(train.len() + val.len(), ds.tracks.len());
    assert_eq!(val.len(), (0.2 * ds.tracks.len() as f64).round() as usize);
    let vehicles = |t: &[u32]| -> std::collections::HashSet<u32> {
        t.iter().map(|&i| ds.tracks[i as usize].vehicle).collect()
    };
    let (tv, vv) = (vehicles(&train), vehicles(&val));
    assert_eq!(tv.len(), train.len());
    assert!(tv.is_disjoint(&vv), "a vehicle is in both splits");
    assert!(train.windows(2).all(|w| w[0] < w[1]) && val.windows(2).all(|w| w[0] < w[1]));
    assert_eq!(split_by_vehicle(ds, 0.2, 7), (train.clone(), val.clone()));
    assert_ne!(split_by_vehicle(ds, 0.2, 8).1, val);
    // Edge cases: no validation, one vehicle, everything but one.
    assert_eq!(split_by_vehicle(ds, 0.0, 7).1, Vec::<u32>::new());
    let one = dataset(raw_track(1, 1, 50, |k| (1.0, k as f32)));
    assert_eq!(split_by_vehicle(&one, 0.5, 7), (vec![0], vec![]));
    assert_eq!(split_by_vehicle(ds, 0.9999, 7).0.len(), 1);
}

#[test]
fn mnn_config_validation_and_serde_defaults() {
    MnnConfig::default().validate().unwrap();
    let c: MnnConfig = serde_json::from_str(r#"{"hidden": 8}"#).unwrap();
    assert_eq!(c, MnnConfig { hidden: 8, ..MnnConfig::default() });
    assert!(serde_json::from_str::<MnnConfig>(r#"{"hiden": 8}"#).is_err());
    for bad in [
        MnnConfig { loss_horizon: 31, ..MnnConfig::default() },
        MnnConfig { loss_horizon: 0, ..MnnConfig::default() },
        MnnConfig { history: 0, ..MnnConfig::default() },
        MnnConfig { val_fraction: 1.0, ..MnnConfig::default() },
        MnnConfig { learning_rate: f64::NAN, ..MnnConfig::default() },
    ] {
        let e = train(&bad, std::slice::from_ref(&*REAL), &mut |_| {}).unwrap_err();
        assert!(e.to_string().starts_with("mnn."), "{e}");
    }
}

/// A model whose every weight is zero outputs the normalised increment 0, i.e. the mean
/// increment, whatever its input: offsets are exactly `τ · mean`, relative to the row.
#[test]
fn mnn_predictor_offsets_are_relative_to_the_row() {
    let cfg = MnnConfig { hidden: 4, history: 5, cv_init: false, ..MnnConfig::default() };
    let norm = Normalisation { mean: [0.1, 1.5], std: [0.2, 0.5] };
    let model = MnnModel::new(&cfg, norm).unwrap();
    tch::no_grad(|| {
        for (_, mut v) in model.vs.variables() {
            let _ = v.zero_();
        }
    });
    let mut rows = raw_track(3, 1, 40, |k| (100.0 + 0.3 * k as f32, 500.0 + (k * k) as f32));
    rows.extend(raw_track(4, 5, 3, |k| (-7.0, 2.0 * k as f32)));
    let ds = dataset(rows);
    let p = model.predictor().unwrap();
    let want: Vec<u32> = vec![0, 1, 2, 39, 40, 41, 42, 17];
    let mut out = vec![[0.0f32; 2]; want.len() * HORIZON];
    p.predict(&ds, &want, &mut out).unwrap();
    for (i, chunk) in out.chunks_exact(HORIZON).enumerate() {
        for (k, o) in chunk.iter().enumerate() {
            let tau = (k + 1) as f32;
            assert!(
                (o[0] - 0.1 * tau).abs() < 1e-4 && (o[1] - 1.5 * tau).abs() < 1e-4,
                "row {i} τ {tau}: {o:?}"
            );
        }
    }
    // Bad arguments are errors of the trait's type.
    let e = p.predict(&ds, &want[..2], &mut out).unwrap_err().to_string();
    assert!(e.contains("expected 2 rows"), "{e}");
    let e = p.predict(&ds, &[43], &mut out[..HORIZON]).unwrap_err().to_string();
    assert!(e.contains("row 43"), "{e}");
    p.predict(&ds, &[], &mut []).unwrap();
    // The id names the shape and changes with the weights.
    let id = p.id();
    assert!(id.starts_with("mnn-l1h4k5-") && id.len() == "mnn-l1h4k5-".len() + 16, "{id}");
    assert_eq!(model.predictor().unwrap().id(), id);
    tch::no_grad(|| {
        let _ = model.net.out.b.get(0).fill_(1e-3);
    });
    assert_ne!(model.predictor().unwrap().id(), id);
}

#[test]
fn mnn_history_is_padded_at_a_track_start() {
    let norm = Normalisation { mean: [0.0, 0.0], std: [1.0, 1.0] };
    let ds = dataset(raw_track(1, 1, 10, |k| (0.5 * k as f32, (k * k) as f32)));
    let mut h = vec![0.0f32; 8];
    fill_history(&ds, 0, 4, &norm, &mut h);
    assert_eq!(h, [0.0, 1.25, 0.0, 1.25, 0.0, 1.25, 0.0, 1.25]);
    fill_history(&ds, 2, 4, &norm, &mut h);
    assert_eq!(h, [0.5, 1.0, 0.5, 1.0, 0.5, 1.0, 0.5, 3.0]);
    fill_history(&ds, 9, 4, &norm, &mut h);
    assert_eq!(h, [0.5, 11.0, 0.5, 13.0, 0.5, 15.0, 0.5, 17.0]);
}

#[test]
fn mnn_beats_constant_velocity_on_held_out_vehicles() {
    let guard = TRAINED.lock().unwrap();
    let report = &guard.1;
    let v = report.validation.as_ref().unwrap();
    eprintln!("{v}");
    eprintln!(
        "train {} vehicles / {} samples, validation {} vehicles; {:.1} s training",
        report.train_vehicles, report.train_samples, report.val_vehicles, report.train_s
    );
    assert_eq!(report.train_vehicles + report.val_vehicles, REAL.tracks.len());
    assert_eq!(v.vehicles, report.val_vehicles);
    assert!(v.counts.iter().all(|&c| c > 10_000), "{v:?}");
    // The baseline is the one of `ConstantVelocity::default()`, near its whole-file value.
    assert!(v.cv_rmse_m.iter().zip([0.86, 2.04, 3.60]).all(|(c, w)| (c - w).abs() < 0.3), "{v:?}");
    for h in 0..3 {
        assert!(
            v.mnn_rmse_m[h] < v.cv_rmse_m[h],
            "at {} s the MNN ({:.3} m) does not beat constant velocity ({:.3} m)",
            v.horizons_s[h],
            v.mnn_rmse_m[h],
            v.cv_rmse_m[h]
        );
    }
    assert!(v.mnn_beats_cv());
}

#[test]
fn mnn_training_loss_falls() {
    let guard = TRAINED.lock().unwrap();
    let e = &guard.1.epochs;
    assert_eq!(e.len(), test_config().epochs);
    let (first, last) = (e[0], e[e.len() - 1]);
    assert!(last.train_rmse_m < first.train_rmse_m, "{e:?}");
    assert!(last.val_rmse_m.unwrap() < first.val_rmse_m.unwrap(), "{e:?}");
    assert!(e.windows(2).all(|w| w[0].elapsed_s <= w[1].elapsed_s));
}

#[test]
fn mnn_save_load_round_trip_gives_identical_predictions() {
    let guard = TRAINED.lock().unwrap();
    let (model, report) = (&guard.0, &guard.1);
    let dir = tempfile::tempdir().unwrap();
    let path = model.save(&dir.path().join("mnn"), report).unwrap();
    let back = MnnModel::load(&path).unwrap();
    assert_eq!(back.config(), model.config());
    assert_eq!(back.normalisation(), model.normalisation());
    assert_eq!(back.data(), model.data());
    assert_eq!(back.epochs_trained(), report.epochs.len() as u64);
    let (p, q) = (model.predictor().unwrap(), back.predictor().unwrap());
    assert_eq!(p.id(), q.id());
    let ds = &*REAL;
    let rows: Vec<u32> = (0..ds.rows() as u32).step_by(37).collect();
    let mut a = vec![[0.0f32; 2]; rows.len() * HORIZON];
    let mut b = a.clone();
    p.predict(ds, &rows, &mut a).unwrap();
    q.predict(ds, &rows, &mut b).unwrap();
    assert!(a == b, "predictions differ after the round trip");
    // The checkpoint read without libtorch (the Gymnasium environment's predictor): the same
    // id, the same predictions to float rounding.
    let native = pmp_common::predict::mnn::NativeMnn::load(&path).unwrap();
    assert_eq!(native.id(), p.id());
    assert_eq!(p.native().unwrap().id(), p.id());
    let mut c = a.clone();
    native.predict(ds, &rows, &mut c).unwrap();
    let worst = a
        .iter()
        .zip(&c)
        .map(|(x, y)| (x[0] - y[0]).abs().max((x[1] - y[1]).abs()))
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-3, "native and libtorch predictions differ by {worst} m");
    let moving = a.iter().filter(|o| o[1].abs() > 1.0).count();
    assert!(
        moving > a.len() / 4,
        "the check must compare real predictions: {moving} of {}",
        a.len()
    );
    // The report and the manifest.
    let r: TrainReport =
        serde_json::from_slice(&std::fs::read(path.join(REPORT_FILE)).unwrap()).unwrap();
    assert_eq!(r.epochs.len(), report.epochs.len());
    let m = checkpoint::load_manifest(&path).unwrap();
    assert_eq!(m.kind, ModelKind::Predictor);
    assert_eq!(m.data, vec![DataFingerprint::of(ds)]);
    assert!(m.metrics["mnn_rmse_m"].is_array(), "{}", m.metrics);

    // Another model kind, and tensors that do not fit the configuration.
    let vs = VarStore::new(Device::Cpu);
    let _l = nn::linear(vs.root() / "fc", 2, 2, Default::default());
    let other = checkpoint::save(
        &dir.path().join("ddqn"),
        Manifest::new(ModelKind::Ddqn, 1, serde_json::Value::Null),
        &vs,
    )
    .unwrap();
    let e = MnnModel::load(&other).unwrap_err().to_string();
    assert!(e.contains("holds a ddqn model, expected a predictor model"), "{e}");
    let mut m = checkpoint::load_manifest(&path).unwrap();
    m.config["mnn"]["hidden"] = serde_json::json!(16);
    std::fs::write(path.join(checkpoint::MANIFEST_FILE), serde_json::to_vec(&m).unwrap()).unwrap();
    let e = MnnModel::load(&path).unwrap_err().to_string();
    assert!(e.contains("has shape") && e.contains("[32]") && e.contains("[16]"), "{e}");
    let e = pmp_common::predict::mnn::NativeMnn::load(&path).unwrap_err().to_string();
    assert!(
        e.contains("weights.safetensors") && e.contains("hidden0.w") && e.contains("[2, 16]"),
        "{e}"
    );
    let e = pmp_common::predict::mnn::NativeMnn::load(&other).unwrap_err().to_string();
    assert!(e.contains("not an MNN predictor"), "{e}");
    m.config = serde_json::json!({"mnn": {"hidden": "wide"}});
    std::fs::write(path.join(checkpoint::MANIFEST_FILE), serde_json::to_vec(&m).unwrap()).unwrap();
    let e = MnnModel::load(&path).unwrap_err().to_string();
    assert!(e.contains("MNN configuration"), "{e}");
}

#[test]
fn mnn_predictor_in_the_prediction_cache() {
    let guard = TRAINED.lock().unwrap();
    let ds = &*REAL;
    let p = guard.0.predictor().unwrap();
    let started = Instant::now();
    let cache = PredictionCache::build(ds, &p).unwrap();
    let secs = started.elapsed().as_secs_f64();
    eprintln!(
        "cache of {} rows in {secs:.2} s: {:.0} predictions/s",
        ds.rows(),
        ds.rows() as f64 / secs
    );
    assert_eq!(cache.model_id(), p.id());
    // The parallel batches of the cache agree with one serial call (centimetre rounding).
    let rows: Vec<u32> = (0..ds.rows() as u32).step_by(101).collect();
    let mut out = vec![[0.0f32; 2]; rows.len() * HORIZON];
    p.predict(ds, &rows, &mut out).unwrap();
    for (&r, o) in rows.iter().zip(out.chunks_exact(HORIZON)) {
        for (k, &[dx, dy]) in o.iter().enumerate() {
            let (cx, cy) = cache.offset(r as usize, k + 1);
            assert!((cx - dx).abs() <= 0.0051 && (cy - dy).abs() <= 0.0051, "row {r} τ {}", k + 1);
        }
    }
    // `evaluate` on every track matches the cache's RMSE.
    let e = evaluate(&guard.0, ds, None).unwrap();
    let r = rmse_by_horizon(ds, &cache, &EVAL_HORIZONS);
    for h in 0..3 {
        assert!((e.mnn_rmse_m[h] - r[h]).abs() < 0.01, "{e:?} vs {r:?}");
    }
    let cv = rmse_by_horizon(
        ds,
        &PredictionCache::build(ds, &ConstantVelocity::default()).unwrap(),
        &EVAL_HORIZONS,
    );
    for h in 0..3 {
        assert!((e.cv_rmse_m[h] - cv[h]).abs() < 0.01, "{e:?} vs {cv:?}");
    }
    assert!(evaluate(&guard.0, ds, Some(&[u32::MAX])).is_err());
}

#[test]
fn mnn_straight_track_is_predicted_close_to_cv() {
    let guard = TRAINED.lock().unwrap();
    let p = guard.0.predictor().unwrap();
    let cv = ConstantVelocity::default();
    // Straight tracks at 5, 10 and 15 m/s, with a slight lateral drift.
    let mut rows = Vec::new();
    for (i, v) in [0.5f32, 1.0, 1.5].into_iter().enumerate() {
        rows.extend(raw_track(i as u32 + 1, 1, 60, |k| {
            (5.0 + 0.01 * k as f32, 50.0 + v * k as f32)
        }));
    }
    let ds = dataset(rows);
    let want: Vec<u32> = vec![30, 90, 150];
    let mut out = vec![[0.0f32; 2]; want.len() * HORIZON];
    let mut base = out.clone();
    p.predict(&ds, &want, &mut out).unwrap();
    cv.predict(&ds, &want, &mut base).unwrap();
    for (i, (o, c)) in out.chunks_exact(HORIZON).zip(base.chunks_exact(HORIZON)).enumerate() {
        eprintln!("track {i}: MNN τ=30 {:?}, CV {:?}", o[HORIZON - 1], c[HORIZON - 1]);
        for tau in EVAL_HORIZONS {
            let (m, c) = (o[tau - 1], c[tau - 1]);
            let dist = ((m[0] - c[0]).powi(2) + (m[1] - c[1]).powi(2)).sqrt();
            assert!(dist < 0.3 + 0.1 * c[1].abs(), "track {i} τ {tau}: MNN {m:?}, CV {c:?}");
        }
        // Forward motion: each predicted position is ahead of the previous one.
        assert!(o.windows(2).all(|w| w[1][1] > w[0][1]), "track {i}: {o:?}");
    }
}

/// Throughput of the predictor: the cache's parallel lock-free calls against the same
/// batches run one after the other (what a predictor behind a `Mutex` would get). Run with
/// `cargo test --release -p pmp-learner --lib mnn_prediction_throughput -- --ignored --nocapture`.
#[test]
#[ignore = "timing"]
fn mnn_prediction_throughput() {
    let ds = &*REAL;
    let cfg = MnnConfig { history: 20, ..MnnConfig::default() };
    let norm = Normalisation { mean: [0.0, 1.0], std: [0.1, 0.5] };
    let p = MnnModel::new(&cfg, norm).unwrap().predictor().unwrap();
    for threads in [1, tch::get_num_threads()] {
        tch::set_num_threads(threads);
        let t = Instant::now();
        let cache = PredictionCache::build(ds, &p).unwrap();
        let parallel = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut out = vec![[0.0f32; 2]; BATCH_ROWS * HORIZON];
        let rows: Vec<u32> = (0..ds.rows() as u32).collect();
        for chunk in rows.chunks(BATCH_ROWS) {
            p.predict(ds, chunk, &mut out[..chunk.len() * HORIZON]).unwrap();
        }
        let serial = t.elapsed().as_secs_f64();
        eprintln!(
            "libtorch threads {threads}, rayon threads {}: {} rows; cache build (parallel) {:.0} rows/s, serial batches {:.0} rows/s",
            rayon::current_num_threads(),
            cache.len(),
            ds.rows() as f64 / parallel,
            ds.rows() as f64 / serial
        );
    }
}

/// Training with the default (production) configuration; prints the report. Run with
/// `cargo test --release -p pmp-learner --lib mnn_default -- --ignored --nocapture`
/// (`MNN_CFG` may hold a JSON configuration instead).
#[test]
#[ignore = "slow: a full training run"]
fn mnn_default_training_report() {
    let cfg: MnnConfig = match std::env::var("MNN_CFG") {
        Ok(json) => serde_json::from_str(&json).unwrap(),
        Err(_) => MnnConfig::default(),
    };
    tch::set_num_threads(1);
    let (model, report) = train(&cfg, std::slice::from_ref(&*REAL), &mut |_| {}).unwrap();
    for e in &report.epochs {
        eprintln!(
            "epoch {:3} train {:.3} val {:.3} {:6.1} s",
            e.epoch,
            e.train_rmse_m,
            e.val_rmse_m.unwrap_or(f64::NAN),
            e.elapsed_s
        );
    }
    eprintln!("{}", report.validation.as_ref().unwrap());
    eprintln!(
        "training {:.1} s, {} samples; id {}",
        report.train_s,
        report.train_samples,
        model.predictor().unwrap().id()
    );
}
