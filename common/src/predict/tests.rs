use super::*;
use crate::ngsim::{Location, ParseOptions, ParseReport, RawRow};
use std::sync::LazyLock;

fn track(vehicle: u32, first: u32, pos: impl Fn(u32) -> (f32, f32), n: u32) -> Vec<RawRow> {
    RawRow::track(vehicle, first, n, 12.5, pos)
}

fn dataset(rows: Vec<RawRow>) -> Dataset {
    Dataset::from_rows(Location::Us101, 0, rows, &mut ParseReport::default(), false).unwrap()
}

static REAL: LazyLock<Dataset> = LazyLock::new(|| {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../data/ngsim/us101-0750-0805-subset.csv.gz");
    let (mut sets, _) = crate::ngsim::load(&[path], &ParseOptions::default()).unwrap();
    assert_eq!(sets.len(), 1);
    sets.remove(0)
});

#[test]
fn predict_cv_straight_track_is_exact() {
    let ds = dataset(track(7, 10, |k| (3.0 + 0.25 * k as f32, 100.0 + 2.0 * k as f32), 40));
    let cv = ConstantVelocity::default();
    let rows: Vec<u32> = (5..40).collect();
    let mut out = vec![[0.0f32; 2]; rows.len() * HORIZON];
    cv.predict(&ds, &rows, &mut out).unwrap();
    for (i, _) in rows.iter().enumerate() {
        for k in 0..HORIZON {
            let tau = (k + 1) as f32;
            let [dx, dy] = out[i * HORIZON + k];
            assert!((dx - 0.25 * tau).abs() < 1e-4, "dx {dx} at τ {tau}");
            assert!((dy - 2.0 * tau).abs() < 1e-4, "dy {dy} at τ {tau}");
        }
    }
    // And through the cache (centimetre rounding).
    let cache = PredictionCache::build(&ds, &cv).unwrap();
    assert_eq!(cache.len(), 40);
    assert_eq!(cache.offset(20, 30), (7.5, 60.0));
    assert_eq!(cache.future(20)[9], (2.5, 20.0));
    assert_eq!(cache.model_id(), "cv-h5");
    assert_eq!(cache.data_fingerprint(), ds.fingerprint());
}

#[test]
fn predict_cv_history_at_track_start() {
    // y = k², so the mean displacement over the last n frames at row k is (k² − (k−n)²)/n.
    let ds = dataset(track(3, 1, |k| (5.0, (k * k) as f32), 12));
    let cv = ConstantVelocity::default();
    let mut out = vec![[0.0f32; 2]; 4 * HORIZON];
    cv.predict(&ds, &[0, 1, 2, 8], &mut out).unwrap();
    // Row 0: no history, recorded speed 12.5 m/s → 1.25 m per frame straight ahead.
    assert_eq!(out[0], [0.0, 1.25]);
    assert_eq!(out[HORIZON - 1], [0.0, 37.5]);
    // Row 1: one frame of history: 1 m per frame.
    assert_eq!(out[HORIZON], [0.0, 1.0]);
    // Row 2: two frames: (4 − 0) / 2 = 2 m per frame.
    assert_eq!(out[2 * HORIZON + 1], [0.0, 4.0]);
    // Row 8: five frames: (64 − 9) / 5 = 11 m per frame.
    assert_eq!(out[3 * HORIZON], [0.0, 11.0]);
    // Two tracks: the second track's first row must not use the first track's rows.
    let mut rows = track(1, 1, |k| (1.0, k as f32), 5);
    rows.extend(track(2, 1, |k| (9.0, 50.0 + 3.0 * k as f32), 5));
    let ds = dataset(rows);
    let mut out = vec![[0.0f32; 2]; 2 * HORIZON];
    cv.predict(&ds, &[5, 6], &mut out).unwrap();
    assert_eq!(out[0], [0.0, 1.25]);
    assert_eq!(out[HORIZON], [0.0, 3.0]);
    // Bad arguments are errors.
    let err = cv.predict(&ds, &[5], &mut out).unwrap_err().to_string();
    assert!(err.contains("expected 1 rows"), "{err}");
    let err = cv.predict(&ds, &[99, 1], &mut out).unwrap_err().to_string();
    assert!(err.contains("row 99"), "{err}");
    let err = ConstantVelocity { history: 0 }.predict(&ds, &[5, 6], &mut out).unwrap_err();
    assert!(err.to_string().contains("history"), "{err}");
}

struct Fixed(f32);
impl Predictor for Fixed {
    fn id(&self) -> String {
        format!("fixed {}", self.0)
    }
    fn predict(&self, ds: &Dataset, rows: &[u32], out: &mut [[f32; 2]]) -> Result<()> {
        check_batch(ds, rows, out.len())?;
        out.fill([0.0, self.0]);
        Ok(())
    }
}

#[test]
fn predict_cache_rejects_unrepresentable_offsets() {
    let ds = dataset(track(4, 1, |k| (1.0, k as f32), 8));
    let err = PredictionCache::build(&ds, &Fixed(400.0)).unwrap_err().to_string();
    assert!(err.contains("vehicle 4") && err.contains("327.67"), "{err}");
    let err = PredictionCache::build(&ds, &Fixed(f32::NAN)).unwrap_err().to_string();
    assert!(err.contains("not finite"), "{err}");
    let c = PredictionCache::build(&ds, &Fixed(-327.674)).unwrap();
    assert_eq!(c.offset(0, 1), (0.0, -327.67));
}

#[test]
fn predict_cache_batches_cover_every_row() {
    // More rows than one batch, so several parallel batches (and a partial last one).
    let mut rows = Vec::new();
    for v in 0..3u32 {
        rows.extend(track(v + 1, 1, |k| (v as f32 * 3.7, (k as f32) * (1.0 + v as f32)), 2000));
    }
    let ds = dataset(rows);
    let cache = PredictionCache::build(&ds, &ConstantVelocity::default()).unwrap();
    assert_eq!(cache.len(), 6000);
    for r in [0usize, 4095, 4096, 5999] {
        let v = ds.track_of_row[r] as f32 + 1.0;
        let first = ds.tracks[ds.track_of_row[r] as usize].offset as usize == r;
        let expected = if first { 1.25 } else { v };
        assert_eq!(cache.offset(r, 1), (0.0, expected), "row {r}");
    }
}

#[test]
fn predict_cache_save_load_round_trip_and_rejections() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dataset(track(7, 10, |k| (3.0 + 0.01 * k as f32, 100.0 + 1.7 * k as f32), 50));
    let cv = ConstantVelocity::default();
    let cache = PredictionCache::build(&ds, &cv).unwrap();
    let path = dir.path().join(cache_file_name(ds.fingerprint(), &cv.id()));
    cache.save(&path).unwrap();
    let back = PredictionCache::load(&path, &ds, "cv-h5").unwrap();
    assert_eq!(back, cache);
    // No temporary file left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);

    let err = PredictionCache::load(&path, &ds, "cv-h3").unwrap_err().to_string();
    assert!(err.contains("made by model `cv-h5`, expected model `cv-h3`"), "{err}");
    assert!(err.contains(&path.display().to_string()), "{err}");

    let other = dataset(track(8, 10, |k| (3.0, 100.0 + 1.7 * k as f32), 50));
    let err = PredictionCache::load(&path, &other, "cv-h5").unwrap_err().to_string();
    assert!(err.contains("fingerprint") && err.contains("different dataset"), "{err}");

    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.bin");
    std::fs::write(&cut, &bytes[..bytes.len() - 10]).unwrap();
    let err = PredictionCache::load(&cut, &ds, "cv-h5").unwrap_err().to_string();
    assert!(err.contains("truncated") && err.contains("cut.bin"), "{err}");
    std::fs::write(&cut, &bytes[..20]).unwrap();
    let err = PredictionCache::load(&cut, &ds, "cv-h5").unwrap_err().to_string();
    assert!(err.contains("truncated"), "{err}");

    let mut junk = bytes.clone();
    junk[0] = b'X';
    std::fs::write(&cut, &junk).unwrap();
    let err = PredictionCache::load(&cut, &ds, "cv-h5").unwrap_err().to_string();
    assert!(err.contains("magic"), "{err}");

    let mut junk = bytes.clone();
    junk[8] = 9;
    std::fs::write(&cut, &junk).unwrap();
    let err = PredictionCache::load(&cut, &ds, "cv-h5").unwrap_err().to_string();
    assert!(err.contains("version 9"), "{err}");

    let mut junk = bytes.clone();
    let last = junk.len() - 1;
    junk[last] ^= 1;
    std::fs::write(&cut, &junk).unwrap();
    let err = PredictionCache::load(&cut, &ds, "cv-h5").unwrap_err().to_string();
    assert!(err.contains("checksum"), "{err}");

    let mut junk = bytes;
    junk.push(0);
    std::fs::write(&cut, &junk).unwrap();
    let err = PredictionCache::load(&cut, &ds, "cv-h5").unwrap_err().to_string();
    assert!(err.contains("trailing"), "{err}");
}

#[test]
fn predict_load_or_build_hits_and_rebuilds() {
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("cache");
    let ds = dataset(track(7, 10, |k| (3.0, 100.0 + 1.7 * k as f32), 50));
    let cv = ConstantVelocity::default();
    let built = PredictionCache::load_or_build(&sub, &ds, &cv).unwrap();
    let path = sub.join(format!("pred-{:016x}-cv-h5.bin", ds.fingerprint()));
    assert!(path.exists());
    let hit = PredictionCache::load_or_build(&sub, &ds, &cv).unwrap();
    assert_eq!(hit, built);
    // A corrupt file is rebuilt.
    std::fs::write(&path, b"garbage").unwrap();
    let again = PredictionCache::load_or_build(&sub, &ds, &cv).unwrap();
    assert_eq!(again, built);
    assert_eq!(PredictionCache::load(&path, &ds, "cv-h5").unwrap(), built);
}

#[test]
fn predict_cache_file_names() {
    assert_eq!(cache_file_name(0xab, "cv-h5"), "pred-00000000000000ab-cv-h5.bin");
    let a = cache_file_name(1, "mnn/a b");
    let b = cache_file_name(1, "mnn/a_b");
    assert!(a.starts_with("pred-0000000000000001-mnn_a_b-") && a.ends_with(".bin"), "{a}");
    assert_ne!(a, b);
    assert!(cache_file_name(1, &"x".repeat(500)).len() < 100);
}

#[test]
fn predict_rmse_of_cv_on_real_excerpt() {
    let ds = &*REAL;
    let cache = PredictionCache::build(ds, &ConstantVelocity::default()).unwrap();
    let rmse = rmse_by_horizon(ds, &cache, &[10, 20, 30, 0, 31]);
    eprintln!(
        "CV RMSE on {}: 1 s {:.3} m, 2 s {:.3} m, 3 s {:.3} m",
        ds.name, rmse[0], rmse[1], rmse[2]
    );
    assert!(rmse[..3].iter().all(|r| r.is_finite()), "{rmse:?}");
    assert!(rmse[0] < rmse[1] && rmse[1] < rmse[2], "{rmse:?}");
    assert!(rmse[0] > 0.05 && rmse[0] < 1.5, "{rmse:?}");
    assert!(rmse[2] < 6.0, "{rmse:?}");
    assert!(rmse[3].is_nan() && rmse[4].is_nan());
    // A perfect predictor (the recorded future) has zero error.
    // (The first row predicts the recorded speed, 12.5 m/s = 1.25 m per frame.)
    let small = dataset(track(7, 10, |k| (3.0, 100.0 + 1.25 * k as f32), 50));
    let c = PredictionCache::build(&small, &ConstantVelocity::default()).unwrap();
    let r = rmse_by_horizon(&small, &c, &[1, 30, 49, 50]);
    assert!(r[0] < 1e-5 && r[1] < 1e-4 && r[2].is_nan() && r[3].is_nan(), "{r:?}");
}
