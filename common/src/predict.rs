//! Trajectory predictors and the on-disk prediction cache.
//!
//! Other vehicles replay their logs and never react to the ego, so the prediction of a
//! (vehicle, frame) is the same in every episode. [`PredictionCache::build`] therefore predicts
//! every row of a [`Dataset`] once, in large parallel batches, and stores the [`HORIZON`]
//! future offsets of each row compactly (`i16` centimetres). Actors read predictions from the
//! cache instead of running a network per step.
//!
//! - [`Predictor`]: the interface of a trajectory predictor (the MNN of the paper, or the
//!   [`ConstantVelocity`] baseline).
//! - [`PredictionCache`]: all rows of one dataset, keyed on disk by the data fingerprint and
//!   the model id ([`PredictionCache::load_or_build`]).
//! - [`rmse_by_horizon`]: displacement RMSE against the recorded future, per horizon.
//!
//! Offsets are relative to the vehicle's position at the predicted row, in metres, on the
//! dataset's axes (`x` lateral growing to the right, `y` longitudinal in the direction of
//! travel); offset `τ` is the displacement at frame `t + τ` (`τ` in `1..=HORIZON`).

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;

use crate::ngsim::Dataset;
use crate::units::DT;
use crate::{Error, Result};

pub mod mnn;

/// Prediction horizon in frames (3 s at 10 Hz).
pub const HORIZON: usize = 30;

/// Rows per batch handed to [`Predictor::predict`] by [`PredictionCache::build`].
pub const BATCH_ROWS: usize = 4096;

/// Centimetres per metre: the cache stores offsets as `i16` centimetres, so an offset must lie
/// within ±327.67 m and is rounded to the nearest centimetre (error ≤ 5 mm).
pub const CM_PER_M: f64 = 100.0;

/// Largest offset magnitude the cache can hold, metres (`i16::MAX` centimetres).
pub const MAX_OFFSET_M: f64 = i16::MAX as f64 / CM_PER_M;

/// A trajectory predictor: from a vehicle's history up to a row, its next [`HORIZON`] offsets.
pub trait Predictor: Send + Sync {
    /// Stable identity of the model and its weights (e.g. `cv-h5`, or an MNN name with a hash
    /// of its weights). It is part of the prediction cache's key, so it must change whenever
    /// the predictions would.
    fn id(&self) -> String;

    /// For each row index `r` of `rows` (one (vehicle, frame) of the dataset arrays), writes
    /// [`HORIZON`] offsets `[dx, dy]` in metres relative to the vehicle's position at `r`, for
    /// frames `t + 1 ..= t + HORIZON`, to `out[i * HORIZON .. (i + 1) * HORIZON]` where `i` is
    /// the position of `r` in `rows`. `out.len()` must be `rows.len() * HORIZON`. A predictor
    /// may use the vehicle's history up to and including row `r`, never its future.
    fn predict(&self, ds: &Dataset, rows: &[u32], out: &mut [[f32; 2]]) -> Result<()>;
}

/// Checks the arguments of [`Predictor::predict`]: every row inside the dataset and
/// `out_len == rows.len() * HORIZON`. For predictor implementations.
pub fn check_batch(ds: &Dataset, rows: &[u32], out_len: usize) -> Result<()> {
    if out_len != rows.len() * HORIZON {
        return Err(Error::invalid(
            "prediction batch",
            format!(
                "output holds {out_len} offsets, expected {} rows × {HORIZON} = {}",
                rows.len(),
                rows.len() * HORIZON
            ),
        ));
    }
    if let Some(&r) = rows.iter().find(|&&r| r as usize >= ds.rows()) {
        return Err(Error::invalid(
            "prediction batch",
            format!("row {r} is outside dataset `{}` ({} rows)", ds.name, ds.rows()),
        ));
    }
    Ok(())
}

/// Constant-velocity baseline: the mean displacement per frame over the last `history` frames
/// of the track (fewer at a track's start), extrapolated. A vehicle's first row has no
/// displacement yet and uses its recorded speed straight ahead: `(0, v_Vel · Δt)` per frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConstantVelocity {
    /// Frames of history the velocity is averaged over (at least 1; default 5).
    pub history: usize,
}

impl Default for ConstantVelocity {
    fn default() -> Self {
        ConstantVelocity { history: 5 }
    }
}

impl ConstantVelocity {
    /// The velocity estimate at `row` in metres per frame, `(dx, dy)`.
    ///
    /// # Panics
    /// If `row >= ds.rows()`.
    pub fn velocity(&self, ds: &Dataset, row: usize) -> (f64, f64) {
        let track = &ds.tracks[ds.track_of_row[row] as usize];
        let back = (row - track.offset as usize).min(self.history);
        if back == 0 {
            (0.0, f64::from(ds.speed[row]) * DT)
        } else {
            let n = back as f64;
            (
                (f64::from(ds.x[row]) - f64::from(ds.x[row - back])) / n,
                (f64::from(ds.y[row]) - f64::from(ds.y[row - back])) / n,
            )
        }
    }
}

impl Predictor for ConstantVelocity {
    fn id(&self) -> String {
        format!("cv-h{}", self.history)
    }

    fn predict(&self, ds: &Dataset, rows: &[u32], out: &mut [[f32; 2]]) -> Result<()> {
        if self.history == 0 {
            return Err(Error::invalid("constant velocity history", "must be at least 1 frame"));
        }
        check_batch(ds, rows, out.len())?;
        for (&r, chunk) in rows.iter().zip(out.chunks_exact_mut(HORIZON)) {
            let (vx, vy) = self.velocity(ds, r as usize);
            for (k, o) in chunk.iter_mut().enumerate() {
                let tau = (k + 1) as f64;
                *o = [(vx * tau) as f32, (vy * tau) as f32];
            }
        }
        Ok(())
    }
}

/// Converts one offset in metres to centimetres, or says why it cannot be stored.
#[inline]
fn to_cm(v: f32) -> Option<i16> {
    let c = (f64::from(v) * CM_PER_M).round();
    (c.is_finite() && c >= f64::from(i16::MIN) && c <= f64::from(i16::MAX)).then_some(c as i16)
}

/// Centimetres back to metres: the f32 nearest to `c / 100` (the one formula every reader of
/// the public accessors uses).
#[inline]
fn from_cm(c: i16) -> f32 {
    f32::from(c) / 100.0
}

/// Magic bytes opening a prediction cache file.
const MAGIC: [u8; 8] = *b"PMPPRED\0";
/// Version of the on-disk format.
const FORMAT_VERSION: u32 = 1;
/// Bytes of the fixed part of the header.
const HEADER_LEN: usize = 8 + 4 + 8 + 8 + 4 + 8 + 4;
/// Longest model id a file may carry.
const MAX_MODEL_ID: usize = 4096;

/// Every row of one dataset predicted by one model: [`HORIZON`] offsets per row, stored as
/// `i16` centimetres (range ±327.67 m, rounding error ≤ 5 mm).
///
/// On disk (all little endian): magic `PMPPRED\0`, format version `u32`, data fingerprint
/// `u64` ([`Dataset::fingerprint`]), rows `u64`, horizon `u32`, xxh3-64 of the payload `u64`,
/// model id length `u32` and the model id (UTF-8), then the payload: for each row, for
/// `τ = 1..=HORIZON`, `dx` and `dy` as `i16` centimetres.
#[derive(Clone, PartialEq, Eq)]
pub struct PredictionCache {
    fingerprint: u64,
    model_id: String,
    rows: usize,
    /// `rows * HORIZON` offsets `[dx, dy]` in centimetres, row-major.
    data: Vec<[i16; 2]>,
    /// Per row, derived from `data`: its chord (see [`Chord`]), 12 bytes per row kept apart
    /// from the offsets so that the grid can reject the many vehicles that never come near the
    /// ego while reading little memory.
    chord: Vec<Chord>,
}

/// The chord of one row's predicted offsets: the straight line from the offset at `τ = 1` to
/// the offset at `τ = HORIZON`, and how far (per axis) the offsets stray from it. Every offset
/// lies within `deviation` of the chord, so a trajectory is bounded by the chord's box widened
/// by `deviation`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct Chord {
    /// Offset at `τ = 1`, centimetres.
    pub(crate) first: [i16; 2],
    /// Offset at `τ = HORIZON`, centimetres.
    pub(crate) last: [i16; 2],
    /// Largest distance of an offset from the chord per axis, centimetres rounded up plus one.
    pub(crate) deviation: [u16; 2],
}

impl Chord {
    fn of(o: &[[i16; 2]; HORIZON]) -> Chord {
        let mut deviation = [0u16; 2];
        for (axis, slot) in deviation.iter_mut().enumerate() {
            let (a, b) = (f64::from(o[0][axis]), f64::from(o[HORIZON - 1][axis]));
            let mut d = 0.0f64;
            for (k, q) in o.iter().enumerate() {
                let s = k as f64 / (HORIZON - 1) as f64;
                d = d.max((f64::from(q[axis]) - (a + (b - a) * s)).abs());
            }
            *slot = (d.ceil() + 1.0).min(f64::from(u16::MAX)) as u16;
        }
        Chord { first: o[0], last: o[HORIZON - 1], deviation }
    }
}

impl std::fmt::Debug for PredictionCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PredictionCache")
            .field("fingerprint", &format_args!("{:016x}", self.fingerprint))
            .field("model_id", &self.model_id)
            .field("rows", &self.rows)
            .finish_non_exhaustive()
    }
}

impl PredictionCache {
    /// Predicts every row of `ds` with `p`, in parallel batches of [`BATCH_ROWS`] rows.
    /// Fails if the predictor fails or returns an offset that is not finite or beyond
    /// ±[`MAX_OFFSET_M`] (never clamped).
    pub fn build(ds: &Dataset, p: &dyn Predictor) -> Result<Self> {
        let rows = ds.rows();
        let model_id = p.id();
        let mut data = vec![[0i16; 2]; rows * HORIZON];
        data.par_chunks_mut(BATCH_ROWS * HORIZON).enumerate().try_for_each_init(
            || (Vec::<u32>::with_capacity(BATCH_ROWS), Vec::<[f32; 2]>::new()),
            |(batch, buf), (b, chunk)| -> Result<()> {
                let first = b * BATCH_ROWS;
                let n = chunk.len() / HORIZON;
                batch.clear();
                batch.extend((first..first + n).map(|r| r as u32));
                buf.clear();
                buf.resize(n * HORIZON, [0.0; 2]);
                p.predict(ds, batch, buf)?;
                for (i, (src, dst)) in buf.iter().zip(chunk.iter_mut()).enumerate() {
                    match (to_cm(src[0]), to_cm(src[1])) {
                        (Some(cx), Some(cy)) => *dst = [cx, cy],
                        _ => {
                            let row = first + i / HORIZON;
                            let track = &ds.tracks[ds.track_of_row[row] as usize];
                            return Err(Error::invalid(
                                format!("prediction of model `{model_id}`"),
                                format!(
                                    "dataset `{}` row {row} (vehicle {}, frame {}), τ = {}: \
                                     offset ({}, {}) m is not finite or beyond ±{MAX_OFFSET_M} m",
                                    ds.name,
                                    track.vehicle,
                                    track.first_frame as usize + row - track.offset as usize,
                                    i % HORIZON + 1,
                                    src[0],
                                    src[1]
                                ),
                            ));
                        }
                    }
                }
                Ok(())
            },
        )?;
        Ok(Self::from_parts(ds.fingerprint(), model_id, rows, data))
    }

    fn from_parts(fingerprint: u64, model_id: String, rows: usize, data: Vec<[i16; 2]>) -> Self {
        let chord = data.as_chunks::<HORIZON>().0.par_iter().map(Chord::of).collect();
        PredictionCache { fingerprint, model_id, rows, data, chord }
    }

    /// Offset `(dx, dy)` in metres of `row` at `tau` frames ahead (`tau` in `1..=HORIZON`).
    ///
    /// # Panics
    /// If `row >= self.len()` or `tau` is outside `1..=HORIZON`.
    #[inline]
    pub fn offset(&self, row: usize, tau: usize) -> (f32, f32) {
        assert!((1..=HORIZON).contains(&tau), "prediction horizon τ = {tau} outside 1..={HORIZON}");
        let [cx, cy] = self.data[row * HORIZON + tau - 1];
        (from_cm(cx), from_cm(cy))
    }

    /// All [`HORIZON`] offsets of `row` in metres, `τ = 1` first.
    ///
    /// # Panics
    /// If `row >= self.len()`.
    pub fn future(&self, row: usize) -> [(f32, f32); HORIZON] {
        let src = self.offsets_cm(row);
        std::array::from_fn(|k| (from_cm(src[k][0]), from_cm(src[k][1])))
    }

    /// The raw offsets of `row` in centimetres (`[dx, dy]`, `τ = 1` first); metres are
    /// `cm / 100` ([`PredictionCache::offset`] returns the nearest `f32`).
    ///
    /// # Panics
    /// If `row >= self.len()`.
    #[inline]
    pub fn offsets_cm(&self, row: usize) -> &[[i16; 2]; HORIZON] {
        &self.data.as_chunks::<HORIZON>().0[row]
    }

    /// The chord of the offsets of `row` ([`Chord`]).
    #[inline]
    pub(crate) fn chord(&self, row: usize) -> &Chord {
        &self.chord[row]
    }

    /// Fingerprint of the dataset the cache was built for ([`Dataset::fingerprint`]).
    pub fn data_fingerprint(&self) -> u64 {
        self.fingerprint
    }

    /// Id of the model that made the predictions ([`Predictor::id`]).
    pub fn model_id(&self) -> &str {
        &self.model_id
    }

    /// Number of rows (equal to the dataset's [`Dataset::rows`]).
    pub fn len(&self) -> usize {
        self.rows
    }

    /// Whether the cache holds no rows.
    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }

    /// The payload in its on-disk byte order, in pieces of at most `piece` offsets.
    fn payload_chunks(&self, piece: usize) -> impl Iterator<Item = Vec<u8>> + '_ {
        self.data.chunks(piece).map(|c| {
            let mut bytes = Vec::with_capacity(c.len() * 4);
            for [x, y] in c {
                bytes.extend_from_slice(&x.to_le_bytes());
                bytes.extend_from_slice(&y.to_le_bytes());
            }
            bytes
        })
    }

    /// Writes the cache to `path` atomically: a temporary file in the same directory, flushed
    /// and synced, then renamed over `path`.
    pub fn save(&self, path: &Path) -> Result<()> {
        const PIECE: usize = 1 << 14;
        let mut hasher = xxhash_rust::xxh3::Xxh3::new();
        for bytes in self.payload_chunks(PIECE) {
            hasher.update(&bytes);
        }
        let checksum = hasher.digest();
        let id = self.model_id.as_bytes();

        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).ok_or_else(|| {
            Error::invalid(
                "prediction cache path",
                format!("`{}` has no file name", path.display()),
            )
        })?;
        // Unique per process and call, so that concurrent writers of one cache never share a
        // temporary file (the last rename wins; every version is complete).
        static SAVES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = SAVES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let tmp = dir.join(format!(".{name}.tmp-{}-{n}", std::process::id()));
        let write = || -> std::io::Result<()> {
            let file = File::create(&tmp)?;
            let mut w = BufWriter::with_capacity(1 << 16, file);
            w.write_all(&MAGIC)?;
            w.write_all(&FORMAT_VERSION.to_le_bytes())?;
            w.write_all(&self.fingerprint.to_le_bytes())?;
            w.write_all(&(self.rows as u64).to_le_bytes())?;
            w.write_all(&(HORIZON as u32).to_le_bytes())?;
            w.write_all(&checksum.to_le_bytes())?;
            w.write_all(&(id.len() as u32).to_le_bytes())?;
            w.write_all(id)?;
            for bytes in self.payload_chunks(PIECE) {
                w.write_all(&bytes)?;
            }
            let file = w.into_inner().map_err(|e| e.into_error())?;
            file.sync_all()
        };
        if let Err(e) = write() {
            let _ = std::fs::remove_file(&tmp);
            return Err(Error::io(&tmp, e));
        }
        if let Err(e) = std::fs::rename(&tmp, path) {
            let _ = std::fs::remove_file(&tmp);
            return Err(Error::io(path, e));
        }
        // Make the rename durable; not every platform can sync a directory.
        if let Ok(d) = File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(())
    }

    /// Reads a cache written by [`PredictionCache::save`] and checks that it belongs to `ds`
    /// and to the model `model_id`. Errors ([`Error::Format`]) name the file and what did not
    /// match: magic, version, horizon, model id, data fingerprint, rows, length (truncated or
    /// trailing bytes) or checksum.
    pub fn load(path: &Path, ds: &Dataset, model_id: &str) -> Result<Self> {
        Self::load_with(path, ds.fingerprint(), ds, model_id)
    }

    fn load_with(path: &Path, fingerprint: u64, ds: &Dataset, model_id: &str) -> Result<Self> {
        let bad = |message: String| Error::Format { path: path.to_path_buf(), message };
        let io = |e: std::io::Error| Error::io(path, e);
        let file = File::open(path).map_err(io)?;
        let file_len = file.metadata().map_err(io)?.len();
        let mut r = BufReader::with_capacity(1 << 16, file);
        let mut head = [0u8; HEADER_LEN];
        if file_len < HEADER_LEN as u64 {
            return Err(bad(format!(
                "truncated: {file_len} bytes, shorter than the {HEADER_LEN}-byte header"
            )));
        }
        r.read_exact(&mut head).map_err(io)?;
        let u32_at =
            |o: usize| u32::from_le_bytes([head[o], head[o + 1], head[o + 2], head[o + 3]]);
        let u64_at = |o: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&head[o..o + 8]);
            u64::from_le_bytes(b)
        };
        if head[..8] != MAGIC {
            return Err(bad(format!(
                "not a prediction cache: magic bytes {:02x?}, expected {:02x?}",
                &head[..8],
                MAGIC
            )));
        }
        let version = u32_at(8);
        if version != FORMAT_VERSION {
            return Err(bad(format!(
                "format version {version}, this build reads version {FORMAT_VERSION}"
            )));
        }
        let (file_fp, rows, horizon, checksum, id_len) =
            (u64_at(12), u64_at(20), u32_at(28), u64_at(32), u32_at(40) as usize);
        if horizon as usize != HORIZON {
            return Err(bad(format!("horizon {horizon} frames, expected {HORIZON}")));
        }
        if id_len > MAX_MODEL_ID {
            return Err(bad(format!("model id length {id_len} exceeds {MAX_MODEL_ID} bytes")));
        }
        if file_len < (HEADER_LEN + id_len) as u64 {
            return Err(bad(format!(
                "truncated: {file_len} bytes, the header and model id need {}",
                HEADER_LEN + id_len
            )));
        }
        let mut id = vec![0u8; id_len];
        r.read_exact(&mut id).map_err(io)?;
        let id = String::from_utf8(id).map_err(|_| bad("model id is not UTF-8".into()))?;
        if id != model_id {
            return Err(bad(format!("made by model `{id}`, expected model `{model_id}`")));
        }
        if file_fp != fingerprint {
            return Err(bad(format!(
                "made for data fingerprint {file_fp:016x}, but dataset `{}` has fingerprint \
                 {fingerprint:016x} (a different dataset or a changed file)",
                ds.name
            )));
        }
        if rows != ds.rows() as u64 {
            return Err(bad(format!(
                "holds {rows} rows, dataset `{}` has {} rows",
                ds.name,
                ds.rows()
            )));
        }
        let payload = rows * HORIZON as u64 * 4;
        let expected = (HEADER_LEN + id_len) as u64 + payload;
        if file_len < expected {
            return Err(bad(format!(
                "truncated: {file_len} bytes, expected {expected} ({rows} rows × {HORIZON} \
                 offsets)"
            )));
        }
        if file_len > expected {
            return Err(bad(format!(
                "{} trailing bytes after the payload (expected {expected} bytes in all)",
                file_len - expected
            )));
        }
        let n = rows as usize * HORIZON;
        let mut data = Vec::with_capacity(n);
        let mut hasher = xxhash_rust::xxh3::Xxh3::new();
        let mut buf = vec![0u8; 1 << 16];
        while data.len() < n {
            let take = ((n - data.len()) * 4).min(buf.len());
            let piece = &mut buf[..take];
            r.read_exact(piece).map_err(|e| {
                if e.kind() == std::io::ErrorKind::UnexpectedEof {
                    bad(format!("truncated while reading the payload (expected {expected} bytes)"))
                } else {
                    io(e)
                }
            })?;
            hasher.update(piece);
            data.extend(
                piece
                    .chunks_exact(4)
                    .map(|b| [i16::from_le_bytes([b[0], b[1]]), i16::from_le_bytes([b[2], b[3]])]),
            );
        }
        let actual = hasher.digest();
        if actual != checksum {
            return Err(bad(format!(
                "payload checksum {actual:016x} does not match the header's {checksum:016x} \
                 (corrupt file)"
            )));
        }
        Ok(Self::from_parts(fingerprint, id, rows as usize, data))
    }

    /// The cache of `ds` by `p` from `dir` if present and valid, else built and saved there.
    /// The file is `pred-{fingerprint:016x}-{model id}.bin` ([`cache_file_name`]). A file that
    /// exists but does not load (corrupt, truncated, another version) is rebuilt and
    /// overwritten, with a warning.
    pub fn load_or_build(dir: &Path, ds: &Dataset, p: &dyn Predictor) -> Result<Self> {
        let id = p.id();
        let fingerprint = ds.fingerprint();
        let path = dir.join(cache_file_name(fingerprint, &id));
        if path.exists() {
            match Self::load_with(&path, fingerprint, ds, &id) {
                Ok(c) => {
                    tracing::info!(
                        path = %path.display(), dataset = %ds.name, model = %id, rows = c.rows,
                        "prediction cache hit"
                    );
                    return Ok(c);
                }
                Err(e) => tracing::warn!(error = %e, "prediction cache unusable; rebuilding"),
            }
        }
        let started = Instant::now();
        let cache = Self::build(ds, p)?;
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        cache.save(&path)?;
        tracing::info!(
            path = %path.display(), dataset = %ds.name, model = %id, rows = cache.rows,
            seconds = started.elapsed().as_secs_f64(), "prediction cache built"
        );
        Ok(cache)
    }
}

/// File name of the cache of data `fingerprint` by model `model_id`:
/// `pred-{fingerprint:016x}-{model id}.bin`, the id reduced to `[A-Za-z0-9._-]` (other
/// characters become `_`). When that changes the id or it is longer than 64 characters, the
/// name keeps a prefix and adds a hash of the full id, so distinct ids never share a file.
pub fn cache_file_name(fingerprint: u64, model_id: &str) -> String {
    let clean: String = model_id
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') { c } else { '_' })
        .collect();
    let id = if clean == model_id && !clean.is_empty() && clean.len() <= 64 {
        clean
    } else {
        let prefix: String = clean.chars().take(48).collect();
        format!("{prefix}-{:08x}", xxhash_rust::xxh3::xxh3_64(model_id.as_bytes()) as u32)
    };
    format!("pred-{fingerprint:016x}-{id}.bin")
}

/// Displacement RMSE in metres, `sqrt(mean(|predicted − recorded|²))`, of `cache` against the
/// recorded positions of `ds`, for each horizon of `horizons` (in frames, `1..=HORIZON`; 10,
/// 20, 30 are 1, 2, 3 s). Only rows whose track is still recorded `τ` frames later count.
/// A horizon outside `1..=HORIZON`, one without any such row, or a cache of a different
/// number of rows than `ds` gives `NaN`.
pub fn rmse_by_horizon(ds: &Dataset, cache: &PredictionCache, horizons: &[usize]) -> Vec<f64> {
    if cache.len() != ds.rows() {
        tracing::error!(
            cache_rows = cache.len(), dataset_rows = ds.rows(), dataset = %ds.name,
            "rmse_by_horizon: cache does not belong to the dataset"
        );
        return vec![f64::NAN; horizons.len()];
    }
    let zero = || (vec![0.0f64; horizons.len()], vec![0u64; horizons.len()]);
    let (sums, counts) = ds
        .tracks
        .par_iter()
        .fold(zero, |(mut sums, mut counts), t| {
            for (h, &tau) in horizons.iter().enumerate() {
                if !(1..=HORIZON).contains(&tau) {
                    continue;
                }
                let rows = t.rows();
                if rows.len() <= tau {
                    continue;
                }
                for r in rows.start..rows.end - tau {
                    let (dx, dy) = cache.offset(r, tau);
                    let ex = f64::from(ds.x[r]) + f64::from(dx) - f64::from(ds.x[r + tau]);
                    let ey = f64::from(ds.y[r]) + f64::from(dy) - f64::from(ds.y[r + tau]);
                    sums[h] += ex * ex + ey * ey;
                    counts[h] += 1;
                }
            }
            (sums, counts)
        })
        .reduce(zero, |(mut s1, mut c1), (s2, c2)| {
            s1.iter_mut().zip(&s2).for_each(|(a, b)| *a += b);
            c1.iter_mut().zip(&c2).for_each(|(a, b)| *a += b);
            (s1, c1)
        });
    sums.iter()
        .zip(&counts)
        .map(|(&s, &c)| if c == 0 { f64::NAN } else { (s / c as f64).sqrt() })
        .collect()
}

#[cfg(test)]
mod tests;
