//! Checkpoint files without libtorch: the manifest, and the checks a weights file passes
//! before any tensor is made from it.
//!
//! A checkpoint is a directory `NAME/` holding `weights.safetensors` and `manifest.json`
//! (`pmp_model::checkpoint` writes and loads them into a model). Everything that reads the
//! bytes of those two files lives here, so that it can be fuzzed without linking libtorch
//! (`fuzz/fuzz_targets/checkpoint.rs`): the manifest's JSON and version, the weights file's
//! XXH3-64 against the manifest's, and the safetensors header (its length, JSON, every
//! tensor's dtype, shape and byte range, the ranges tiling the data exactly), cross-checked
//! with the manifest's list of tensors. A file that passes is one the safetensors reader
//! accepts with the tensors the manifest names; a file that does not is an error naming the
//! checkpoint and what is wrong, never a tensor.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Version of the checkpoint layout.
pub const FORMAT_VERSION: u32 = 1;
/// File name of the weights inside a checkpoint directory.
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// File name of the manifest inside a checkpoint directory.
pub const MANIFEST_FILE: &str = "manifest.json";
/// Largest safetensors header read (the safetensors reader's own limit).
pub const MAX_HEADER_BYTES: u64 = 100_000_000;

/// What a checkpoint holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// Memory Neuron Network trajectory predictor.
    Predictor,
    /// Imitation network (encoder and decision heads).
    Imitation,
    /// Double DQN Q network (frozen encoder and Q head).
    Ddqn,
}

impl std::fmt::Display for ModelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ModelKind::Predictor => "predictor",
            ModelKind::Imitation => "imitation",
            ModelKind::Ddqn => "ddqn",
        })
    }
}

/// Name, shape and dtype of one stored tensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TensorSpec {
    /// Variable name in the store (e.g. `encoder.conv1.weight`).
    pub name: String,
    /// Shape.
    pub shape: Vec<i64>,
    /// Element type (always `f32` today).
    pub dtype: String,
}

/// A dataset a model was trained on, identified by content.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataFingerprint {
    /// Window name, e.g. `us-101:0750-0805`.
    pub window: String,
    /// `Dataset::fingerprint()` in hex.
    pub fingerprint: String,
    /// Rows of the window.
    pub rows: usize,
}

impl DataFingerprint {
    /// The fingerprint of a dataset.
    pub fn of(ds: &crate::ngsim::Dataset) -> Self {
        DataFingerprint {
            window: ds.name.clone(),
            fingerprint: format!("{:016x}", ds.fingerprint()),
            rows: ds.rows(),
        }
    }
}

/// The JSON manifest of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Layout version ([`FORMAT_VERSION`]).
    pub format: u32,
    /// Model kind.
    pub kind: ModelKind,
    /// Training step (updates or epochs) that produced the weights; the weights version.
    pub step: u64,
    /// Creation time, Unix milliseconds.
    pub created_unix_ms: u64,
    /// The model's configuration (architecture and training settings).
    pub config: serde_json::Value,
    /// Data the model was trained on.
    pub data: Vec<DataFingerprint>,
    /// Evaluation metrics at save time.
    pub metrics: serde_json::Value,
    /// Every stored tensor.
    pub tensors: Vec<TensorSpec>,
    /// XXH3-64 of `weights.safetensors` (16 hex digits), checked when the checkpoint loads: a
    /// damaged or truncated weights file is an error, never garbage weights. Checkpoints
    /// written before the field load unchecked (the header checks still apply).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights_xxh3: Option<String>,
}

impl Manifest {
    /// A manifest for `kind` at `step`; tensors are filled in when the checkpoint is saved.
    pub fn new(kind: ModelKind, step: u64, config: serde_json::Value) -> Manifest {
        let created_unix_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as u64)
            .unwrap_or(0);
        Manifest {
            format: FORMAT_VERSION,
            kind,
            step,
            created_unix_ms,
            config,
            data: Vec::new(),
            metrics: serde_json::Value::Null,
            tensors: Vec::new(),
            weights_xxh3: None,
        }
    }
}

/// One tensor of a weights file, as its header describes it (checked).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredTensor {
    /// Name.
    pub name: String,
    /// safetensors dtype (`F32`).
    pub dtype: String,
    /// Shape.
    pub shape: Vec<u64>,
    /// Byte range in the data section (after the header).
    pub offsets: (u64, u64),
}

/// A checkpoint directory whose files passed [`open`]'s checks.
#[derive(Debug, Clone)]
pub struct Checked {
    /// The manifest.
    pub manifest: Manifest,
    /// The weights file.
    pub weights: PathBuf,
    /// Its bytes, as checked: what a loader makes the tensors from (the file is read once, so
    /// what was checked is what is loaded).
    pub bytes: Vec<u8>,
    /// The weights file's tensors, in the order of their bytes.
    pub tensors: Vec<StoredTensor>,
}

fn error(dir: &Path, message: impl Into<String>) -> Error {
    Error::Checkpoint { path: dir.to_path_buf(), message: message.into() }
}

/// Reads the manifest of checkpoint `dir`.
pub fn load_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let bytes = std::fs::read(&path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            error(dir, format!("no {MANIFEST_FILE}: not a checkpoint directory"))
        } else {
            Error::io(&path, e)
        }
    })?;
    parse_manifest(dir, &bytes)
}

/// Parses manifest bytes of checkpoint `dir` (named in errors).
pub fn parse_manifest(dir: &Path, bytes: &[u8]) -> Result<Manifest> {
    let m: Manifest =
        serde_json::from_slice(bytes).map_err(|e| error(dir, format!("{MANIFEST_FILE}: {e}")))?;
    if m.format != FORMAT_VERSION {
        return Err(error(
            dir,
            format!("format version {} (this build reads {FORMAT_VERSION})", m.format),
        ));
    }
    Ok(m)
}

/// Reads and checks checkpoint `dir`, which must hold a `kind` model: the manifest, and the
/// weights file against it ([`check_weights`]). Nothing here makes a tensor.
pub fn open(dir: &Path, kind: ModelKind) -> Result<Checked> {
    let manifest = load_manifest(dir)?;
    if manifest.kind != kind {
        return Err(error(
            dir,
            format!("holds a {} model, expected a {kind} model", manifest.kind),
        ));
    }
    let weights = dir.join(WEIGHTS_FILE);
    let bytes = match std::fs::read(&weights) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(error(dir, format!("no {WEIGHTS_FILE}")));
        }
        Err(e) => return Err(Error::io(&weights, e)),
    };
    let tensors = check_weights(dir, &manifest, &bytes)?;
    Ok(Checked { manifest, weights, bytes, tensors })
}

/// Checkpoint directories under `root` (those holding a manifest), sorted by name.
pub fn list(root: &Path) -> Result<Vec<(PathBuf, Manifest)>> {
    let mut out = Vec::new();
    let entries = match std::fs::read_dir(root) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(Error::io(root, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(root, e))?;
        let path = entry.path();
        let hidden = entry.file_name().to_string_lossy().starts_with('.');
        if path.is_dir() && !hidden && path.join(MANIFEST_FILE).exists() {
            out.push((path.clone(), load_manifest(&path)?));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// Bytes per element of a safetensors dtype, `None` for a name the format does not have.
fn dtype_size(dtype: &str) -> Option<u64> {
    Some(match dtype {
        "BOOL" | "U8" | "I8" => 1,
        "I16" | "U16" | "F16" | "BF16" => 2,
        "I32" | "U32" | "F32" => 4,
        "I64" | "U64" | "F64" => 8,
        _ => return None,
    })
}

/// The safetensors dtype a manifest's dtype is stored as.
fn stored_dtype(manifest_dtype: &str) -> Option<&'static str> {
    Some(match manifest_dtype {
        "f32" => "F32",
        "f16" => "F16",
        "bf16" => "BF16",
        "f64" => "F64",
        "i64" => "I64",
        _ => return None,
    })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct HeaderEntry {
    dtype: String,
    shape: Vec<u64>,
    data_offsets: [u64; 2],
}

/// Checks weights file `bytes` of checkpoint `dir` against its `manifest`: the checksum when
/// the manifest has one, then the safetensors layout (an 8-byte little-endian header length
/// of at most [`MAX_HEADER_BYTES`], a UTF-8 JSON object of tensors and an optional
/// `__metadata__` object of strings, each tensor's `dtype` known and its byte range the size
/// of its shape, the ranges tiling the data section from its start to the file's end), and
/// last that the file holds exactly the manifest's tensors with their shapes and dtypes.
/// Returns the tensors in the order of their bytes.
pub fn check_weights(dir: &Path, manifest: &Manifest, bytes: &[u8]) -> Result<Vec<StoredTensor>> {
    if let Some(want) = &manifest.weights_xxh3 {
        let got = format!("{:016x}", xxhash_rust::xxh3::xxh3_64(bytes));
        if &got != want {
            return Err(error(
                dir,
                format!(
                    "{WEIGHTS_FILE}: checksum {got} is not the manifest's {want} (a damaged or truncated file)"
                ),
            ));
        }
    }
    let tensors = parse_header(bytes).map_err(|m| error(dir, format!("{WEIGHTS_FILE}: {m}")))?;
    cross_check(manifest, &tensors).map_err(|m| error(dir, format!("{WEIGHTS_FILE}: {m}")))?;
    Ok(tensors)
}

/// The safetensors header of `bytes`, checked; an error says what is wrong.
fn parse_header(bytes: &[u8]) -> std::result::Result<Vec<StoredTensor>, String> {
    let Some(len) = bytes.get(..8) else {
        return Err(format!("{} bytes, shorter than the 8-byte header length", bytes.len()));
    };
    let n = u64::from_le_bytes(len.try_into().map_err(|_| "header length".to_string())?);
    if n > MAX_HEADER_BYTES {
        return Err(format!("header length {n} exceeds the limit of {MAX_HEADER_BYTES} bytes"));
    }
    let data_start = 8 + n as usize;
    let Some(header) = bytes.get(8..data_start) else {
        return Err(format!(
            "header length {n} runs past the end of the file ({} bytes)",
            bytes.len()
        ));
    };
    let text = std::str::from_utf8(header)
        .map_err(|e| format!("header is not UTF-8 (at byte {})", 8 + e.valid_up_to()))?;
    let map: BTreeMap<String, serde_json::Value> =
        serde_json::from_str(text).map_err(|e| format!("header: {e}"))?;
    let mut tensors = Vec::with_capacity(map.len());
    for (name, value) in map {
        if name == "__metadata__" {
            let ok = value.as_object().is_some_and(|m| m.values().all(|v| v.is_string()));
            if !ok {
                return Err("header: `__metadata__` is not an object of strings".into());
            }
            continue;
        }
        let entry: HeaderEntry =
            serde_json::from_value(value).map_err(|e| format!("tensor `{name}`: {e}"))?;
        let Some(size) = dtype_size(&entry.dtype) else {
            return Err(format!("tensor `{name}`: unknown dtype `{}`", entry.dtype));
        };
        let nbytes = entry
            .shape
            .iter()
            .try_fold(size, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| format!("tensor `{name}`: shape {:?} overflows", entry.shape))?;
        let [begin, end] = entry.data_offsets;
        if end < begin || end - begin != nbytes {
            return Err(format!(
                "tensor `{name}`: bytes {begin}..{end} do not hold shape {:?} of {}",
                entry.shape, entry.dtype
            ));
        }
        tensors.push(StoredTensor {
            name,
            dtype: entry.dtype,
            shape: entry.shape,
            offsets: (begin, end),
        });
    }
    tensors.sort_by_key(|t| t.offsets);
    let data_len = (bytes.len() - data_start) as u64;
    let mut at = 0u64;
    for t in &tensors {
        if t.offsets.0 != at {
            return Err(format!(
                "tensor `{}` starts at byte {} of the data, expected {at} (a gap or an overlap)",
                t.name, t.offsets.0
            ));
        }
        at = t.offsets.1;
    }
    if at != data_len {
        return Err(format!("the tensors cover {at} bytes of data, the file holds {data_len}"));
    }
    Ok(tensors)
}

/// The manifest's tensors against the file's: the same names, shapes and dtypes.
fn cross_check(manifest: &Manifest, tensors: &[StoredTensor]) -> std::result::Result<(), String> {
    let stored: BTreeMap<&str, &StoredTensor> =
        tensors.iter().map(|t| (t.name.as_str(), t)).collect();
    for spec in &manifest.tensors {
        let Some(t) = stored.get(spec.name.as_str()) else {
            return Err(format!("tensor `{}` of the manifest is missing", spec.name));
        };
        let shape_matches = spec.shape.len() == t.shape.len()
            && spec.shape.iter().zip(&t.shape).all(|(&a, &b)| u64::try_from(a) == Ok(b));
        if !shape_matches {
            return Err(format!(
                "tensor `{}` has shape {:?}, the manifest says {:?}",
                spec.name, t.shape, spec.shape
            ));
        }
        if stored_dtype(&spec.dtype) != Some(t.dtype.as_str()) {
            return Err(format!(
                "tensor `{}` is {}, the manifest says {}",
                spec.name, t.dtype, spec.dtype
            ));
        }
    }
    if tensors.len() != manifest.tensors.len() {
        let listed: std::collections::BTreeSet<&str> =
            manifest.tensors.iter().map(|s| s.name.as_str()).collect();
        let extra = tensors.iter().find(|t| !listed.contains(t.name.as_str()));
        return Err(match extra {
            Some(t) => format!("tensor `{}` is not in the manifest", t.name),
            None => "the manifest lists a tensor twice".into(),
        });
    }
    Ok(())
}

/// A safetensors file of `tensors` (name, shape, f32 values), with `metadata`: the layout
/// libtorch's writer gives, for tests and fuzz seeds that must not link libtorch.
pub fn write_safetensors_f32(tensors: &[(&str, Vec<u64>, Vec<f32>)]) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    let mut data = Vec::new();
    for (name, shape, values) in tensors {
        let begin = data.len();
        data.extend(values.iter().flat_map(|v| v.to_le_bytes()));
        header.insert(
            (*name).to_string(),
            serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [begin, data.len()]}),
        );
    }
    let mut text = serde_json::to_vec(&header).unwrap_or_default();
    // safetensors pads the header with spaces to a multiple of 8 bytes.
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    out.extend_from_slice(&data);
    out
}

/// Splits a fuzz case of the checkpoint files (`fuzz/fuzz_targets/checkpoint.rs` and the
/// stable harness share the framing): a mode byte (0: the manifest as given; 1: its
/// `weights_xxh3` replaced by the weights' checksum, when the manifest is a JSON object, so
/// that mutated weights reach the header checks), the manifest's length as a little-endian
/// u32, the manifest, then the weights. `None` when the case is too short for its framing.
pub fn unframe(bytes: &[u8]) -> Option<(Vec<u8>, Vec<u8>)> {
    let (&mode, rest) = bytes.split_first()?;
    let len = u32::from_le_bytes(rest.get(..4)?.try_into().ok()?) as usize;
    let manifest = rest.get(4..4usize.checked_add(len)?)?;
    let weights = &rest[4 + len..];
    let mut manifest = manifest.to_vec();
    if mode % 2 == 1
        && let Ok(serde_json::Value::Object(mut m)) = serde_json::from_slice(&manifest)
    {
        let sum = format!("{:016x}", xxhash_rust::xxh3::xxh3_64(weights));
        m.insert("weights_xxh3".into(), serde_json::Value::String(sum));
        manifest = serde_json::to_vec(&m).unwrap_or_default();
    }
    Some((manifest, weights.to_vec()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A checkpoint directory of two tensors (fc.weight 2×3, fc.bias 2) with its checksum.
    fn checkpoint(dir: &Path) -> (Vec<u8>, Vec<u8>) {
        let weights = write_safetensors_f32(&[
            ("fc.bias", vec![2], vec![0.5, -0.5]),
            ("fc.weight", vec![2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
        ]);
        let mut m = Manifest::new(ModelKind::Ddqn, 7, serde_json::json!({"hidden": 2}));
        m.tensors = vec![
            TensorSpec { name: "fc.bias".into(), shape: vec![2], dtype: "f32".into() },
            TensorSpec { name: "fc.weight".into(), shape: vec![2, 3], dtype: "f32".into() },
        ];
        m.weights_xxh3 = Some(format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&weights)));
        let manifest = serde_json::to_vec_pretty(&m).unwrap();
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(MANIFEST_FILE), &manifest).unwrap();
        std::fs::write(dir.join(WEIGHTS_FILE), &weights).unwrap();
        (manifest, weights)
    }

    fn refusal(dir: &Path, manifest: &[u8], weights: &[u8]) -> String {
        std::fs::write(dir.join(MANIFEST_FILE), manifest).unwrap();
        std::fs::write(dir.join(WEIGHTS_FILE), weights).unwrap();
        open(dir, ModelKind::Ddqn).unwrap_err().to_string()
    }

    /// The manifest without its checksum, so that the header checks are what stands.
    fn unchecked(manifest: &[u8]) -> Vec<u8> {
        let mut v: serde_json::Value = serde_json::from_slice(manifest).unwrap();
        v.as_object_mut().unwrap().remove("weights_xxh3");
        serde_json::to_vec(&v).unwrap()
    }

    #[test]
    fn a_valid_checkpoint_opens_with_its_tensors_in_byte_order() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("ck");
        checkpoint(&ck);
        let c = open(&ck, ModelKind::Ddqn).unwrap();
        assert_eq!(c.manifest.step, 7);
        let names: Vec<&str> = c.tensors.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["fc.bias", "fc.weight"]);
        assert_eq!(c.tensors[1].offsets, (8, 32));
        assert_eq!(list(dir.path()).unwrap().len(), 1);
        let e = open(&ck, ModelKind::Predictor).unwrap_err().to_string();
        assert!(e.contains("holds a ddqn model, expected a predictor model"), "{e}");
        let e = open(dir.path(), ModelKind::Ddqn).unwrap_err().to_string();
        assert!(e.contains("not a checkpoint directory"), "{e}");
    }

    #[test]
    fn every_layout_defect_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("ck");
        let (manifest, weights) = checkpoint(&ck);
        let shown = ck.display().to_string();
        let plain = unchecked(&manifest);

        let mut changed = weights.clone();
        *changed.last_mut().unwrap() ^= 1;
        let e = refusal(&ck, &manifest, &changed);
        assert!(e.contains(&shown) && e.contains("checksum"), "{e}");

        let with_header = |header: &str, data: usize| {
            let mut out = (header.len() as u64).to_le_bytes().to_vec();
            out.extend_from_slice(header.as_bytes());
            out.extend(std::iter::repeat_n(0u8, data));
            out
        };
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (weights[..5].to_vec(), "shorter than the 8-byte header length"),
            (u64::MAX.to_le_bytes().to_vec(), "exceeds the limit"),
            (1000u64.to_le_bytes().to_vec(), "runs past the end of the file"),
            (with_header("[1,2]", 0), "header:"),
            (
                with_header(r#"{"fc.bias":{"dtype":"Q7","shape":[2],"data_offsets":[0,8]}}"#, 8),
                "unknown dtype `Q7`",
            ),
            (
                with_header(r#"{"fc.bias":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}}"#, 8),
                "do not hold shape [3]",
            ),
            (
                with_header(
                    r#"{"fc.bias":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"fc.weight":{"dtype":"F32","shape":[2,3],"data_offsets":[4,28]}}"#,
                    28,
                ),
                "a gap or an overlap",
            ),
            (
                with_header(r#"{"fc.bias":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#, 9),
                "cover 8 bytes of data, the file holds 9",
            ),
            (
                with_header(
                    r#"{"fc.bias":{"dtype":"F32","shape":[4611686018427387904,4],"data_offsets":[0,8]}}"#,
                    8,
                ),
                "overflows",
            ),
            (
                with_header(
                    r#"{"__metadata__":{"a":1},"fc.bias":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#,
                    8,
                ),
                "`__metadata__` is not an object of strings",
            ),
            (
                with_header(
                    r#"{"fc.bias":{"dtype":"F32","shape":[2],"data_offsets":[0,8],"x":1}}"#,
                    8,
                ),
                "unknown field `x`",
            ),
            (
                with_header(r#"{"fc.bias":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#, 8),
                "tensor `fc.weight` of the manifest is missing",
            ),
            (
                write_safetensors_f32(&[
                    ("fc.bias", vec![1, 2], vec![0.0; 2]),
                    ("fc.weight", vec![2, 3], vec![0.0; 6]),
                ]),
                "has shape [1, 2], the manifest says [2]",
            ),
            (
                write_safetensors_f32(&[
                    ("fc.bias", vec![2], vec![0.0; 2]),
                    ("fc.extra", vec![1], vec![0.0]),
                    ("fc.weight", vec![2, 3], vec![0.0; 6]),
                ]),
                "tensor `fc.extra` is not in the manifest",
            ),
        ];
        for (bytes, want) in cases {
            let e = refusal(&ck, &plain, &bytes);
            assert!(e.contains(&shown) && e.contains(want), "want `{want}`: {e}");
        }
        // The same tensors in another byte order are the same checkpoint.
        let swapped = write_safetensors_f32(&[
            ("fc.weight", vec![2, 3], vec![0.0; 6]),
            ("fc.bias", vec![2], vec![0.0; 2]),
        ]);
        std::fs::write(ck.join(MANIFEST_FILE), &plain).unwrap();
        std::fs::write(ck.join(WEIGHTS_FILE), &swapped).unwrap();
        let c = open(&ck, ModelKind::Ddqn).unwrap();
        assert_eq!(c.tensors[0].name, "fc.weight");
    }

    /// Fuzz harness of the checkpoint files (crate::fuzz), without libtorch: a manifest and a
    /// weights file, mutated (one or the other, with the checksum recomputed in half the cases
    /// so that mutations reach the header checks), are refused naming the checkpoint or open
    /// with tensors that tile the file. Its corpus (`checkpoint-files`) is the seed of the
    /// coverage-guided `checkpoint` target, in that target's framing.
    #[test]
    fn fuzz_the_checkpoint_files() {
        use crate::fuzz;
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("ck");
        let (manifest, weights) = checkpoint(&ck);
        let shown = ck.display().to_string();
        let seed = frame(0, &manifest, &weights);
        let seed_rechecked = frame(1, &manifest, &weights);
        let iters = fuzz::iterations(2_000);
        let stats = fuzz::run("checkpoint-files", &[seed, seed_rechecked], iters, 41, |b| {
            match open_framed(&ck, b) {
                None => Err("unframed".into()),
                Some((Ok(c), weights)) => {
                    // What passes is what the safetensors reader takes, with those tensors.
                    let st = safetensors::SafeTensors::deserialize(&weights).unwrap_or_else(|e| {
                        panic!("passed the checks, refused by safetensors: {e:?}")
                    });
                    assert_eq!(st.len(), c.tensors.len());
                    for t in &c.tensors {
                        let view = st.tensor(&t.name).expect("a checked tensor");
                        let shape: Vec<u64> = view.shape().iter().map(|&d| d as u64).collect();
                        assert_eq!(shape, t.shape, "{}", t.name);
                    }
                    assert_eq!(c.tensors.len(), c.manifest.tensors.len());
                    Ok(())
                }
                Some((Err(e), _)) => {
                    let msg = e.to_string();
                    assert!(msg.contains(&shown), "the error must name the checkpoint: {msg}");
                    Err(msg)
                }
            }
        });
        assert!(stats.refused > 0 && stats.refused < iters, "{stats}");
    }

    /// Test framing of a checkpoint case: mode (0 raw, 1 checksum recomputed), the manifest's
    /// length (u32 LE), the manifest, the weights.
    pub(crate) fn frame(mode: u8, manifest: &[u8], weights: &[u8]) -> Vec<u8> {
        let mut out = vec![mode];
        out.extend_from_slice(&(manifest.len() as u32).to_le_bytes());
        out.extend_from_slice(manifest);
        out.extend_from_slice(weights);
        out
    }

    fn open_framed(dir: &Path, bytes: &[u8]) -> Option<(Result<Checked>, Vec<u8>)> {
        let (manifest, weights) = crate::checkpoint::unframe(bytes)?;
        std::fs::write(dir.join(MANIFEST_FILE), manifest).unwrap();
        std::fs::write(dir.join(WEIGHTS_FILE), &weights).unwrap();
        Some((open(dir, ModelKind::Ddqn), weights))
    }
}
