use super::*;
use std::sync::Arc;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use pmp_common::action::{Action, Lateral, Longitudinal};
use pmp_common::env::{Env, EnvConfig, Scenario};
use pmp_common::grid::{ContextGrid, GridGeometry, GridMode, LEN, ROWS};
use pmp_common::policy::Policy;

use super::policy::same_geometry;
use super::training::{CruiseSampler, drop_correct, evaluate};
use crate::checkpoint::{self, ModelKind};
use crate::encoder::{Encoder, EncoderConfig};
use std::path::PathBuf;
use std::sync::OnceLock;

use pmp_common::action::ActionConfig;
use pmp_common::grid::{CELLS, PAST, pom, pom_neighbour};
use pmp_common::labels::LabelConfig;
use pmp_common::ngsim::{self, ParseOptions};
use pmp_common::predict::{ConstantVelocity, PredictionCache};

/// One libtorch thread for the calling test thread (libtorch's OpenMP thread count is per
/// thread): the tests run side by side on few cores, and oversubscribed OpenMP threads
/// slow libtorch down many times.
fn one_thread() {
    tch::set_num_threads(1);
}

/// The real US-101 excerpt with constant-velocity predictions, loaded once.
fn excerpt() -> Arc<Scenario> {
    one_thread();
    static SC: OnceLock<Arc<Scenario>> = OnceLock::new();
    Arc::clone(SC.get_or_init(|| {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
        let (ds, _) =
            ngsim::load_one(&[path], &ParseOptions::default()).expect("the excerpt loads");
        let preds = PredictionCache::build(&ds, &ConstantVelocity::default()).expect("predictions");
        Arc::new(
            Scenario::new(ds, preds, &LabelConfig::default(), &ActionConfig::default())
                .expect("scenario"),
        )
    }))
}

/// A learnable synthetic task: the lateral class `l` is a vehicle in the left lane at row
/// `l` over the whole past, the longitudinal class `g` one in the right lane at row `8 + g`
/// (its predicted future too), with random clutter in the ego lane behind; 60 % of the
/// samples are "same lane & cruise". A share `noise` of the samples gets a random label
/// instead (target and rule alike), which no network can predict.
fn synthetic(n: usize, noise: f64, seed: u64) -> SampleSet {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut set = SampleSet::new(GridMode::PMP, LabelSource::Rule);
    let mut grid = ContextGrid::new();
    for i in 0..n {
        let (l, g) = if rng.random_bool(0.6) {
            (2, 1)
        } else {
            (rng.random_range(0..LATERAL_CLASSES), rng.random_range(0..LONGITUDINAL_CLASSES))
        };
        grid.clear();
        let v = grid.values_mut();
        for ch in 0..PAST {
            v[ContextGrid::index(ch, l, 0)] = 1.0;
            v[ContextGrid::index(ch, 8 + g, 2)] = 1.0;
            if rng.random_bool(0.3) {
                v[ContextGrid::index(ch, rng.random_range(8..ROWS), 1)] = 1.0;
            }
        }
        for tau in 1..=30 {
            let ch = PAST + tau - 1;
            v[ContextGrid::index(ch, 8 + g, 2)] = pom(tau);
            v[ContextGrid::index(ch, 8 + g, 1)] = pom_neighbour(tau);
        }
        let label = if rng.random_bool(noise) {
            Action::new(
                Lateral::ALL[rng.random_range(0..LATERAL_CLASSES)],
                Longitudinal::ALL[rng.random_range(0..LONGITUDINAL_CLASSES)],
            )
        } else {
            Action::new(Lateral::ALL[l], Longitudinal::ALL[g])
        };
        // 40 samples per vehicle.
        set.push(&grid, label, label, 0, (i / 40) as u32, i as u32).expect("valid grid");
    }
    set
}

/// The config with its geometry compared to 1e-9 (serde_json may read the last bit back
/// differently).
fn same_config(c: &ImitationConfig) -> ImitationConfig {
    assert!(same_geometry(&c.grid, &GridGeometry::default()), "{:?}", c.grid);
    ImitationConfig { grid: GridGeometry::default(), ..c.clone() }
}

fn quick(epochs: usize) -> ImitationConfig {
    ImitationConfig { epochs, batch_size: 32, lr: 3e-3, seed: 11, ..ImitationConfig::default() }
}

#[test]
fn learns_a_synthetic_task_far_above_the_majority_baseline() {
    one_thread();
    let all = synthetic(1600, 0.0, 1);
    let (tr, va) = all.split_by_vehicle(0.25, 2).unwrap();
    let cfg = ImitationConfig { prune_correct: false, cruise_keep_every: 1, ..quick(3) };
    let mut batches = 0;
    let (model, r) = train(&cfg, &tr, &va, &mut |p| {
        if matches!(p, TrainProgress::Batch { .. }) {
            batches += 1;
        }
    })
    .unwrap();
    assert_eq!(batches, 3 * tr.len().div_ceil(32));
    assert!(r.epochs[2].train_loss < 0.5 * r.epochs[0].train_loss, "{:?}", r.epochs);
    assert!(
        r.epochs[2].val_loss < 0.5 * r.prior_val_loss,
        "{} vs {}",
        r.epochs[2].val_loss,
        r.prior_val_loss
    );
    for h in [&r.lateral, &r.longitudinal] {
        assert!(h.accuracy > 0.95 && h.majority_accuracy < 0.75, "{h:?}");
        assert!(h.balanced_accuracy > 0.9, "{h:?}");
        assert_eq!(h.confusion.iter().flatten().sum::<u64>(), va.len() as u64);
    }
    assert_eq!(r.lateral.majority_class, "same lane");
    assert_eq!(r.longitudinal.majority_class, "cruise");
    // The argmax of `predict` is `act`, and both match the targets on this easy task.
    let mut grid = ContextGrid::new();
    let mut right = 0;
    for s in va.samples() {
        s.grid.decode(&mut grid).unwrap();
        right += usize::from(model.act(&grid) == s.target);
    }
    assert!((right as f64 / va.len() as f64 - r.joint_accuracy).abs() < 1e-9);
    let table = confusion_table(&r);
    assert!(
        table.contains("lateral: ") && table.contains("hard right") && table.contains("precision"),
        "{table}"
    );
}

#[test]
fn cruise_sampler_keeps_one_in_five_cruise_samples_across_epochs() {
    let set = synthetic(400, 0.0, 3);
    let cruise = set.cruise_count();
    assert!(cruise > 150 && cruise < 400 - 80, "{cruise}");
    let order: Vec<usize> = (0..set.len()).collect();
    let mut sampler = CruiseSampler::new(5);
    let first = sampler.select(&set, &order);
    let second = sampler.select(&set, &order);
    for used in [&first, &second] {
        let non_cruise = used.iter().filter(|&&i| !set.samples()[i].is_cruise()).count();
        assert_eq!(non_cruise, set.len() - cruise, "every non-cruise sample is used");
    }
    let c1 = first.iter().filter(|&&i| set.samples()[i].is_cruise()).count();
    let c2 = second.iter().filter(|&&i| set.samples()[i].is_cruise()).count();
    // Cruise samples number 0, 5, 10, … of the stream that runs on across epochs.
    assert_eq!(c1, cruise.div_ceil(5));
    assert_eq!(c1 + c2, (2 * cruise).div_ceil(5));
    // The first cruise sample met is used, the next four are not.
    let cruise_idx: Vec<usize> =
        order.iter().copied().filter(|&i| set.samples()[i].is_cruise()).collect();
    assert!(first.contains(&cruise_idx[0]) && !cruise_idx[1..5].iter().any(|i| first.contains(i)));
    assert!(first.contains(&cruise_idx[5]));
    assert_eq!(CruiseSampler::new(1).select(&set, &order), order, "1 keeps everything");
    assert_eq!(drop_correct(&[4, 7, 9], &[true, false, true]), vec![7]);
}

#[test]
fn pruning_drops_what_epoch_one_predicts_right_and_thins_cruise() {
    one_thread();
    let all = synthetic(1200, 0.25, 5);
    let (tr, va) = all.split_by_vehicle(0.25, 6).unwrap();
    let cfg = quick(3);
    let (_, r) = train(&cfg, &tr, &va, &mut |_| {}).unwrap();
    let p = r.pruning.clone().expect("pruned after epoch 1");
    assert_eq!(p.before, tr.len());
    assert_eq!(p.removed + p.after, p.before);
    assert!(p.removed > tr.len() / 2, "epoch 1 learns the easy samples: {p:?}");
    assert!(p.cruise_after > 0 && p.after < tr.len(), "{p:?}");
    assert_eq!(r.epochs[0].samples, tr.len());
    let (e2, e3) = (&r.epochs[1], &r.epochs[2]);
    assert_eq!(e2.samples, p.after - p.cruise_after + e2.cruise_samples);
    assert_eq!(e3.samples, p.after - p.cruise_after + e3.cruise_samples);
    assert_eq!(e2.cruise_samples + e3.cruise_samples, (2 * p.cruise_after).div_ceil(5));

    // The removed samples are exactly those the epoch-1 weights get right: the same seed
    // trains the same first epoch.
    let (m1, r1) = train(&quick(1), &tr, &va, &mut |_| {}).unwrap();
    assert!(r1.pruning.is_none());
    let idx: Vec<usize> = (0..tr.len()).collect();
    let ev = evaluate(m1.net(), &tr, &idx, Device::Cpu).unwrap();
    assert_eq!(ev.correct.iter().filter(|c| **c).count(), p.removed);
    let secs = |e: &EpochStats| EpochStats { seconds: 0.0, ..e.clone() };
    assert_eq!(secs(&r1.epochs[0]), secs(&r.epochs[0]), "the first epochs agree");
}

#[test]
fn split_by_vehicle_holds_out_whole_vehicles() {
    let sc = excerpt();
    let spec = SampleSpec { stride: 50, ..SampleSpec::default() };
    let tracks: Vec<u32> = (0..sc.ds.tracks.len() as u32).collect();
    let all = SampleSet::from_scenario(&sc, &tracks, &spec).unwrap();
    let vehicles = all.vehicles();
    assert!(vehicles.len() > 250, "{}", vehicles.len());
    let (tr, va) = all.split_by_vehicle(0.25, 3).unwrap();
    let (tv, vv) = (tr.vehicles(), va.vehicles());
    assert!(tv.is_disjoint(&vv));
    assert_eq!(tv.union(&vv).count(), vehicles.len());
    assert_eq!(vv.len(), (vehicles.len() as f64 * 0.25).round() as usize);
    assert_eq!(tr.len() + va.len(), all.len());
    let (_, again) = all.split_by_vehicle(0.25, 3).unwrap();
    assert_eq!(again.vehicles(), vv, "the same seed gives the same split");
    let (_, other) = all.split_by_vehicle(0.25, 4).unwrap();
    assert_ne!(other.vehicles(), vv);
    assert!(all.split_by_vehicle(1.0, 0).is_err());
    // Training refuses sets that share a vehicle.
    let e = train(&quick(1), &all, &va, &mut |_| {}).unwrap_err().to_string();
    assert!(e.contains("in both the training and the validation set"), "{e}");
    // The same vehicle ids in another window are other vehicles.
    let mut elsewhere = va.clone();
    elsewhere.windows[0].data.fingerprint = "0".repeat(16);
    let small = ImitationConfig { max_samples: Some(200), max_val_samples: Some(100), ..quick(1) };
    train(&small, &all, &elsewhere, &mut |_| {}).unwrap();
    // Samples carry their rows: rule decisions and (for a human set) human targets.
    let human = SampleSpec { source: LabelSource::Human, ..spec };
    let h = SampleSet::from_scenario(&sc, &tracks[..20], &human).unwrap();
    assert!(!h.is_empty());
    for s in h.samples() {
        let row = s.row as usize;
        assert_eq!(s.target, sc.labels.human[row]);
        assert_eq!(s.rule, sc.labels.rule[row]);
        assert_eq!(sc.ds.tracks[sc.ds.track_of_row[row] as usize].vehicle, s.vehicle);
    }
    assert_eq!(h.windows()[0].samples, h.len());
    assert_eq!(h.windows()[0].predictor, sc.preds.model_id());
}

#[test]
fn short_training_on_the_excerpt_lowers_the_loss_and_keeps_the_majority_baseline() {
    let sc = excerpt();
    let cfg = ImitationConfig {
        epochs: 2,
        sample_stride: 10,
        max_samples: Some(4000),
        max_val_samples: Some(2000),
        batch_size: 64,
        lr: 3e-3,
        seed: 0,
        // Plain training: the paper's pruning trades accuracy for the rare classes.
        prune_correct: false,
        cruise_keep_every: 1,
        ..ImitationConfig::default()
    };
    let (tr, va) = prepare(&cfg, &[&sc]).unwrap();
    let (_, r) = train(&cfg, &tr, &va, &mut |_| {}).unwrap();
    assert_eq!((r.train_samples, r.val_samples), (4000, 2000));
    assert!(
        r.val_vehicles > 40 && r.train_vehicles > 180,
        "{} / {}",
        r.val_vehicles,
        r.train_vehicles
    );
    assert!(r.epochs[1].train_loss < r.epochs[0].train_loss, "{:?}", r.epochs);
    // On vehicles it never saw, it beats predicting the class shares.
    let best = r.epochs.iter().map(|e| e.val_loss).fold(f64::INFINITY, f64::min);
    assert!(best < r.prior_val_loss, "{best} vs {}", r.prior_val_loss);
    assert!(
        r.lateral.accuracy >= r.lateral.majority_accuracy
            || r.longitudinal.accuracy >= r.longitudinal.majority_accuracy,
        "{}",
        confusion_table(&r)
    );
    assert!(r.lateral.majority_accuracy > 0.8 && r.longitudinal.majority_accuracy > 0.7);
}

#[test]
fn trains_in_every_grid_mode_from_one_config_field() {
    let sc = excerpt();
    for mode in GridMode::ALL {
        let cfg = ImitationConfig {
            grid_mode: mode,
            epochs: 2,
            sample_stride: 25,
            max_samples: Some(1200),
            max_val_samples: Some(600),
            batch_size: 64,
            ..ImitationConfig::default()
        };
        let (tr, va) = prepare(&cfg, &[&sc]).unwrap();
        assert_eq!(tr.mode(), mode);
        let mut grid = ContextGrid::new();
        let (mut past, mut future) = (0usize, 0usize);
        for s in tr.samples() {
            s.grid.decode(&mut grid).unwrap();
            let v = grid.values();
            let nz = |r: std::ops::Range<usize>| v[r].iter().filter(|x| **x != 0.0).count();
            past += nz(0..(PAST - 1) * CELLS);
            future += nz(PAST * CELLS..LEN);
        }
        match mode {
            GridMode::P => assert_eq!((past, future), (0, 0)),
            GridMode::PP => assert!(past > 0 && future == 0),
            GridMode::PMP => assert!(past > 0 && future > 0),
        }
        let (model, r) = train(&cfg, &tr, &va, &mut |_| {}).unwrap();
        assert_eq!(model.config().grid_mode, mode);
        assert_eq!(r.epochs.len(), 2);
        assert!(r.epochs.iter().all(|e| e.train_loss.is_finite() && e.val_loss.is_finite()));
        assert!(r.pruning.as_ref().is_some_and(|p| p.removed > 0), "{:?}", r.pruning);
        let other = GridMode::ALL[(GridMode::ALL.iter().position(|m| *m == mode).unwrap() + 1) % 3];
        let wrong = ImitationConfig { grid_mode: other, ..cfg.clone() };
        let e = train(&wrong, &tr, &va, &mut |_| {}).unwrap_err().to_string();
        assert!(e.contains(&format!("holds {mode} grids")), "{e}");
    }
}

#[test]
fn save_and_load_give_identical_outputs_and_the_ddqn_can_take_the_encoder() {
    one_thread();
    let all = synthetic(400, 0.1, 8);
    let (tr, va) = all.split_by_vehicle(0.25, 1).unwrap();
    let cfg = ImitationConfig { head_hidden: 16, ..quick(2) };
    let (model, report) = train(&cfg, &tr, &va, &mut |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = model.save(&dir.path().join("imitation"), &report).unwrap();
    let back = ImitationModel::load(&path).unwrap();
    assert_eq!(same_config(back.config()), same_config(model.config()));
    assert_eq!(back.epochs(), 2);
    let x = va.batch_tensor(&(0..va.len()).collect::<Vec<_>>()).unwrap();
    let (a, b) = model.predict(&x).unwrap();
    let (a2, b2) = back.predict(&x).unwrap();
    assert!(a.allclose(&a2, 0.0, 0.0, false) && b.allclose(&b2, 0.0, 0.0, false));
    assert_eq!(a.size(), vec![va.len() as i64, 5]);
    assert_eq!(b.size(), vec![va.len() as i64, 4]);
    let one = back.predict(&x.get(0)).unwrap();
    assert_eq!(one.0.size(), vec![1, 5]);
    assert!(back.predict(&Tensor::zeros([2, 60, 13], (Kind::Float, Device::Cpu))).is_err());

    let manifest = checkpoint::load_manifest(&path).unwrap();
    assert_eq!(manifest.kind, ModelKind::Imitation);
    let names: Vec<&str> = manifest.tensors.iter().map(|t| t.name.as_str()).collect();
    for n in [
        "encoder.conv1.weight",
        "encoder.conv2.bias",
        "encoder.fc.weight",
        "lateral.fc2.bias",
        "longitudinal.fc1.weight",
    ] {
        assert!(names.contains(&n), "{n} in {names:?}");
    }
    assert_eq!(manifest.config["grid_mode"], "pmp");
    assert_eq!(manifest.metrics["lateral_accuracy"], serde_json::json!(report.lateral.accuracy));
    let (cfg_back, _) = checkpoint_config(&path).unwrap();
    assert_eq!(cfg_back.encoder, cfg.encoder);
    let saved = ImitationModel::load_report(&path).unwrap();
    assert_eq!(saved.lateral.confusion, report.lateral.confusion);
    assert_eq!(saved.epochs.len(), report.epochs.len());

    // What the DDQN does: an encoder alone under `encoder`, loaded partially.
    let mut vs = nn::VarStore::new(Device::Cpu);
    let enc = Encoder::new(&(vs.root() / "encoder"), &cfg_back.encoder);
    checkpoint::load_partial(&path, ModelKind::Imitation, &mut vs).unwrap();
    let z = tch::no_grad(|| enc.forward(&x));
    let z0 = tch::no_grad(|| model.net().encoder.forward(&x));
    assert!(z.allclose(&z0, 0.0, 0.0, false));
    // A checkpoint of another kind is refused.
    let e = checkpoint_config(dir.path()).unwrap_err().to_string();
    assert!(e.contains("not a checkpoint directory"), "{e}");
}

#[test]
fn the_policy_plays_the_network_on_the_environments_observation() {
    let sc = excerpt();
    let model = Arc::new(
        ImitationModel::new(&ImitationConfig { seed: 4, ..ImitationConfig::default() }).unwrap(),
    );
    let mut policy = ImitationPolicy::new(Arc::clone(&model));
    assert_eq!(policy.name(), "imitation-pmp");
    policy.check_env(&EnvConfig::default()).unwrap();
    let e = policy.check_env(&EnvConfig { mode: GridMode::P, ..EnvConfig::default() }).unwrap_err();
    assert!(e.to_string().contains("the model was trained on pmp grids"), "{e}");
    let ep = sc.episodes()[0];
    let mut env = Env::new(Arc::clone(&sc), EnvConfig::default());
    let mut obs = ContextGrid::new();
    env.reset(ep, &mut obs).unwrap();
    for _ in 0..5 {
        let a = policy.act(&env);
        assert_eq!(a, model.act(&obs));
        assert_eq!(model.act_batch(&[obs.clone(), obs.clone()]).unwrap(), vec![a, a]);
        if env.step(a, &mut obs).unwrap().done {
            break;
        }
    }
}

#[test]
fn config_round_trips_and_rejects_bad_values() {
    let cfg = ImitationConfig {
        grid_mode: GridMode::PP,
        label_source: LabelSource::Human,
        max_samples: Some(9),
        ..ImitationConfig::default()
    };
    let json = serde_json::to_string(&cfg).unwrap();
    assert!(
        json.contains("\"grid_mode\":\"pp\"") && json.contains("\"label_source\":\"human\""),
        "{json}"
    );
    assert_eq!(
        same_config(&serde_json::from_str::<ImitationConfig>(&json).unwrap()),
        same_config(&cfg)
    );
    let partial: ImitationConfig = serde_json::from_str(r#"{"epochs": 3}"#).unwrap();
    assert_eq!(partial, ImitationConfig { epochs: 3, ..ImitationConfig::default() });
    assert!(serde_json::from_str::<ImitationConfig>(r#"{"epoch": 3}"#).is_err());
    ImitationConfig::default().validate().unwrap();
    for bad in [
        ImitationConfig { epochs: 0, ..ImitationConfig::default() },
        ImitationConfig { lr: 0.0, ..ImitationConfig::default() },
        ImitationConfig { val_fraction: 1.0, ..ImitationConfig::default() },
        ImitationConfig { cruise_keep_every: 0, ..ImitationConfig::default() },
        ImitationConfig { max_samples: Some(0), ..ImitationConfig::default() },
        ImitationConfig {
            encoder: EncoderConfig { conv1_time: (40, 10), ..EncoderConfig::default() },
            ..ImitationConfig::default()
        },
    ] {
        assert!(bad.validate().is_err(), "{bad:?}");
    }
    assert_eq!("Human".parse::<LabelSource>().unwrap(), LabelSource::Human);
    assert!("expert".parse::<LabelSource>().is_err());
}

/// `cargo test -p pmp-learner --release --lib imitation::tests::encoder_throughput_on_one_core -- --ignored --nocapture`
#[test]
#[ignore]
fn encoder_throughput_on_one_core() {
    tch::set_num_threads(1);
    let cfg = EncoderConfig::default();
    for batch in [1usize, 64, 256] {
        let r = encoder_throughput(&cfg, batch, 1.0).unwrap();
        println!("encoder {cfg:?}: batch {batch:>3}: {r:>8.0} states/s on one core");
    }
}

/// A longer run on the whole excerpt, printing the report:
/// `cargo test -p pmp-learner --release --lib imitation::tests::report_on_the_excerpt -- --ignored --nocapture`
/// (environment: `EPOCHS`, `STRIDE`, `MAX`, `SEED`, `MODE`, `NOPRUNE=1`, `THREADS`).
#[test]
#[ignore]
fn report_on_the_excerpt() {
    let var = |k: &str| std::env::var(k).ok();
    tch::set_num_threads(var("THREADS").and_then(|s| s.parse().ok()).unwrap_or(1));
    let sc = excerpt();
    let prune = var("NOPRUNE").is_none();
    let cfg = ImitationConfig {
        epochs: var("EPOCHS").and_then(|s| s.parse().ok()).unwrap_or(6),
        sample_stride: var("STRIDE").and_then(|s| s.parse().ok()).unwrap_or(5),
        max_samples: var("MAX").and_then(|s| s.parse().ok()),
        seed: var("SEED").and_then(|s| s.parse().ok()).unwrap_or(0),
        grid_mode: var("MODE").and_then(|s| s.parse().ok()).unwrap_or(GridMode::PMP),
        prune_correct: prune,
        cruise_keep_every: if prune { 5 } else { 1 },
        ..ImitationConfig::default()
    };
    let (tr, va) = prepare(&cfg, &[&sc]).unwrap();
    let (_, r) = train(&cfg, &tr, &va, &mut |p| {
        if let TrainProgress::Epoch(e) = p {
            println!("{e:?}");
        }
    })
    .unwrap();
    println!("{}", confusion_table(&r));
}

#[test]
fn the_linear_probe_reports_every_quantity_on_held_out_vehicles() {
    let sc = excerpt();
    let model = ImitationModel::new(&ImitationConfig::default()).unwrap();
    let r = probe(&model, &sc, 3000, 1).unwrap();
    assert_eq!(r.window, "us-101:0750-0805");
    assert_eq!(r.train_samples + r.test_samples, 3000);
    assert!(
        r.test_samples > 300 && r.train_samples > 2000,
        "{} / {}",
        r.train_samples,
        r.test_samples
    );
    let names: Vec<&str> = r.rows.iter().map(|r| r.quantity).collect();
    assert_eq!(names.len(), 5, "{names:?}");
    for row in &r.rows {
        assert!(row.trained.is_finite() && row.untrained.is_finite(), "{row:?}");
        if row.metric == "accuracy" {
            assert!((0.0..=1.0).contains(&row.trained) && row.baseline > 0.3, "{row:?}");
        } else {
            assert!(row.trained <= 1.0 && row.baseline == 0.0, "{row:?}");
        }
    }
    // The gap ahead is drawn in the grid's ego column: even features of untrained weights
    // read some of it.
    let gap = r.rows.iter().find(|r| r.quantity.starts_with("gap")).unwrap();
    assert!(gap.untrained > 0.05, "{gap:?}");
    assert!(r.table().contains("linear probe"));
}

#[test]
fn predictions_through_the_native_encoder_are_libtorchs() {
    let model =
        ImitationModel::new(&ImitationConfig { seed: 9, ..ImitationConfig::default() }).unwrap();
    assert!(model.native.is_some(), "the default widths have the native pass");
    let x = Tensor::rand([6, 60, 13, 3], (Kind::Float, Device::Cpu)).lt(0.05).to_kind(Kind::Float);
    let (a, b) = model.predict(&x).unwrap();
    let (la, lb) = tch::no_grad(|| model.net().logits(&x));
    let (ea, eb) = (la.sigmoid(), lb.sigmoid());
    assert!(a.allclose(&ea, 1e-5, 1e-5, false), "{a} vs {ea}");
    assert!(b.allclose(&eb, 1e-5, 1e-5, false), "{b} vs {eb}");
    // And the actions of a batch are the argmax of those probabilities.
    let grids: Vec<ContextGrid> = (0..6)
        .map(|i| {
            let mut g = ContextGrid::new();
            x.get(i).flatten(0, -1).copy_data(g.values_mut(), LEN);
            g
        })
        .collect();
    let acts = model.act_batch(&grids).unwrap();
    let (pa, pb) = (ea.argmax(1, false), eb.argmax(1, false));
    for (i, act) in acts.iter().enumerate() {
        assert_eq!(act.lateral as i64, pa.int64_value(&[i as i64]));
        assert_eq!(act.longitudinal as i64, pb.int64_value(&[i as i64]));
    }
}
