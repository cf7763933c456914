//! The Memory Neuron Network's inference in plain Rust: the predictor of a `pmp` MNN
//! checkpoint without libtorch (the Gymnasium environment's `predictor=DIR`), with the pieces
//! `pmp_model::mnn` shares with it (history inputs, parameter names, model id).
//!
//! The network (docs/design.md, "Predictor: Memory Neuron Network"): every neuron has a
//! memory `m(t) = α m(t−1) + (1 − α) x(t−1)` with its own `α = sigmoid(α_logit)`; a hidden
//! layer computes `tanh(b + x·W + m·V)` from the outputs `x` and memories `m` of the layer
//! below; the output layer adds `β ⊙ m_out` of its own memories. It reads the last
//! `history` normalised position increments of a vehicle, then rolls [`HORIZON`] frames ahead
//! feeding its predictions back; increments are mapped back (`Δ = y · std + mean`) and summed
//! into offsets from the last observed position. `pmp_model::mnn` trains the same network
//! with libtorch and predicts with it in batches (libtorch's vectorised `tanh` makes that
//! several times faster than this row-by-row loop); its tests hold the two to the same
//! predictions and ids.

use std::path::Path;

use crate::ngsim::Dataset;
use crate::predict::{HORIZON, Predictor, check_batch};
use crate::units::DT;
use crate::{Error, Result};

/// A stable 64-bit hash (FNV-1a with a final avalanche), the same on every platform and
/// release, for model ids that key on-disk caches.
pub struct StableHasher(u64);

impl Default for StableHasher {
    fn default() -> Self {
        StableHasher::new()
    }
}

impl StableHasher {
    /// A hasher with nothing written.
    pub fn new() -> Self {
        StableHasher(0xcbf2_9ce4_8422_2325)
    }

    /// Adds `bytes`.
    pub fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    /// The hash of everything written.
    pub fn finish(&self) -> u64 {
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
}

/// The shape of an MNN: neurons per hidden layer, hidden layers, increments of history.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MnnShape {
    /// Neurons per hidden layer.
    pub hidden: usize,
    /// Hidden layers.
    pub hidden_layers: usize,
    /// Position increments the network reads.
    pub history: usize,
}

/// One parameter: name, shape, values (row-major).
pub type Param = (String, Vec<i64>, Vec<f32>);

/// Names and shapes of every parameter of a network of `shape`, in the order the network
/// builds them.
pub fn param_shapes(shape: MnnShape) -> Vec<(String, Vec<i64>)> {
    let h = shape.hidden as i64;
    let mut v = vec![("input.alpha_logit".to_string(), vec![2])];
    for l in 0..shape.hidden_layers {
        let below = if l == 0 { 2 } else { h };
        v.push((format!("hidden{l}.w"), vec![below, h]));
        v.push((format!("hidden{l}.v"), vec![below, h]));
        v.push((format!("hidden{l}.b"), vec![h]));
        v.push((format!("hidden{l}.alpha_logit"), vec![h]));
    }
    v.push(("output.w".into(), vec![h, 2]));
    v.push(("output.v".into(), vec![h, 2]));
    v.push(("output.b".into(), vec![2]));
    v.push(("output.alpha_logit".into(), vec![2]));
    v.push(("output.beta".into(), vec![2]));
    v
}

/// The model id of an MNN (`mnn-l{layers}h{hidden}k{history}-{hash}`): a hash of its shape,
/// normalisation and every parameter in name order. Prediction caches are keyed on it.
pub fn model_id(shape: MnnShape, mean: [f32; 2], std: [f32; 2], params: &[Param]) -> String {
    let mut sorted: Vec<&Param> = params.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(&b.0));
    let mut h = StableHasher::new();
    h.write(b"mnn-v1");
    h.write(&(shape.hidden as u64).to_le_bytes());
    h.write(&(shape.hidden_layers as u64).to_le_bytes());
    h.write(&(shape.history as u64).to_le_bytes());
    for v in mean.iter().chain(&std) {
        h.write(&v.to_bits().to_le_bytes());
    }
    for (name, dims, values) in sorted {
        h.write(name.as_bytes());
        for d in dims {
            h.write(&d.to_le_bytes());
        }
        for v in values {
            h.write(&v.to_bits().to_le_bytes());
        }
    }
    format!("mnn-l{}h{}k{}-{:016x}", shape.hidden_layers, shape.hidden, shape.history, h.finish())
}

/// Writes the `history` normalised increments ending at row `r` to `dst` (`history × 2`,
/// oldest first). Increment `k` is the step from row `k − 1` to row `k`. Near a track's
/// start the history is padded by repeating its earliest recorded increment; a track's first
/// row, which has none, uses its recorded speed straight ahead (`(0, speed · Δt)`).
pub fn fill_history(
    ds: &Dataset,
    r: usize,
    history: usize,
    mean: [f32; 2],
    std: [f32; 2],
    dst: &mut [f32],
) {
    let tr = &ds.tracks[ds.track_of_row[r] as usize];
    let first = tr.offset as usize;
    let inc = |k: usize| -> [f64; 2] {
        if k <= first {
            [0.0, f64::from(ds.speed[first]) * DT]
        } else {
            [
                f64::from(ds.x[k]) - f64::from(ds.x[k - 1]),
                f64::from(ds.y[k]) - f64::from(ds.y[k - 1]),
            ]
        }
    };
    let earliest = (first + 1).min(r);
    for i in 0..history {
        let k = (r + 1 + i).saturating_sub(history).max(earliest);
        let d = inc(k);
        for a in 0..2 {
            dst[2 * i + a] = ((d[a] - f64::from(mean[a])) / f64::from(std[a])) as f32;
        }
    }
}

/// One layer: weights from the outputs (`w`, `[below, n]`) and memories (`v`) of the layer
/// below, bias, and the memory coefficients `α` of its own neurons.
#[derive(Debug, Clone)]
struct Layer {
    below: usize,
    n: usize,
    w: Vec<f32>,
    v: Vec<f32>,
    b: Vec<f32>,
    alpha: Vec<f32>,
}

impl Layer {
    /// `b + x·W + m·V` into `out`.
    fn affine(&self, x: &[f32], m: &[f32], out: &mut [f32]) {
        out.copy_from_slice(&self.b);
        for i in 0..self.below {
            let (xi, mi) = (x[i], m[i]);
            let (w, v) = (&self.w[i * self.n..][..self.n], &self.v[i * self.n..][..self.n]);
            for ((o, &wj), &vj) in out.iter_mut().zip(w).zip(v) {
                *o += xi * wj + mi * vj;
            }
        }
    }
}

/// The memories of a group of neurons: their values and memories at `t − 1`.
#[derive(Debug, Clone, Default)]
struct Memory {
    started: bool,
    value: Vec<f32>,
    mem: Vec<f32>,
}

impl Memory {
    /// The memory at `t` into `out`: `start` at the first step, else
    /// `α m(t−1) + (1 − α) x(t−1)` (libtorch's `lerp(x, m, α)`).
    fn at(&self, alpha: &[f32], start: &[f32], out: &mut [f32]) {
        if !self.started {
            out.copy_from_slice(start);
            return;
        }
        for (((o, &x), &m), &a) in out.iter_mut().zip(&self.value).zip(&self.mem).zip(alpha) {
            *o = x + a * (m - x);
        }
    }

    /// Records `value` and `mem` as the neurons' value and memory at `t`.
    fn set(&mut self, value: &[f32], mem: &[f32]) {
        self.started = true;
        refill(&mut self.value, value);
        refill(&mut self.mem, mem);
    }
}

/// `dst` becomes a copy of `src`, in its own allocation once it is large enough.
fn refill(dst: &mut Vec<f32>, src: &[f32]) {
    dst.clear();
    dst.extend_from_slice(src);
}

/// An MNN's weights as plain `f32` values, predicting without libtorch.
#[derive(Debug, Clone)]
pub struct NativeMnn {
    id: String,
    shape: MnnShape,
    mean: [f32; 2],
    std: [f32; 2],
    in_alpha: Vec<f32>,
    hidden: Vec<Layer>,
    out: Layer,
    out_beta: Vec<f32>,
}

fn sigmoid(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| 1.0 / (1.0 + (-x).exp())).collect()
}

impl NativeMnn {
    /// The network of `shape` with normalisation `mean`/`std` and `params` (every name of
    /// [`param_shapes`] with its shape; extra names are an error too).
    pub fn new(shape: MnnShape, mean: [f32; 2], std: [f32; 2], params: &[Param]) -> Result<Self> {
        let bad = |m: String| Error::invalid("mnn predictor", m);
        if shape.hidden == 0 || shape.hidden_layers == 0 || shape.history == 0 {
            return Err(bad(format!("shape {shape:?}: every size must be at least 1")));
        }
        if !(mean.iter().all(|m| m.is_finite()) && std.iter().all(|s| s.is_finite() && *s > 0.0)) {
            return Err(bad(format!("normalisation mean {mean:?}, std {std:?}: finite, std > 0")));
        }
        let want = param_shapes(shape);
        if params.len() != want.len() {
            let names: Vec<&str> = params.iter().map(|p| p.0.as_str()).collect();
            return Err(bad(format!(
                "{} parameters ({names:?}); a network of {shape:?} has {}",
                params.len(),
                want.len()
            )));
        }
        let get = |name: &str| -> Result<Vec<f32>> {
            let (_, dims) = want.iter().find(|(n, _)| n == name).expect("a known name");
            let (_, got, values) = params
                .iter()
                .find(|p| p.0 == name)
                .ok_or_else(|| bad(format!("parameter `{name}` is missing")))?;
            let n: i64 = dims.iter().product();
            if got != dims || values.len() as i64 != n {
                return Err(bad(format!(
                    "parameter `{name}` has shape {got:?} ({} values); {dims:?} expected",
                    values.len()
                )));
            }
            if let Some(v) = values.iter().find(|v| !v.is_finite()) {
                return Err(bad(format!("parameter `{name}` holds {v}")));
            }
            Ok(values.clone())
        };
        let layer = |p: &str, below: usize, n: usize| -> Result<Layer> {
            Ok(Layer {
                below,
                n,
                w: get(&format!("{p}.w"))?,
                v: get(&format!("{p}.v"))?,
                b: get(&format!("{p}.b"))?,
                alpha: sigmoid(&get(&format!("{p}.alpha_logit"))?),
            })
        };
        let h = shape.hidden;
        let hidden = (0..shape.hidden_layers)
            .map(|l| layer(&format!("hidden{l}"), if l == 0 { 2 } else { h }, h))
            .collect::<Result<Vec<_>>>()?;
        Ok(NativeMnn {
            id: model_id(shape, mean, std, params),
            shape,
            mean,
            std,
            in_alpha: sigmoid(&get("input.alpha_logit")?),
            hidden,
            out: layer("output", h, 2)?,
            out_beta: get("output.beta")?,
        })
    }

    /// The predictor of MNN checkpoint `dir` (`manifest.json` of kind `predictor` and
    /// `weights.safetensors`, as `pmp pipeline` and `pmp reproduce` write them), read without
    /// libtorch. The weights' XXH3 is checked against the manifest's when it has one.
    pub fn load(dir: &Path) -> Result<Self> {
        let manifest_path = dir.join("manifest.json");
        let text = std::fs::read(&manifest_path).map_err(|e| Error::io(&manifest_path, e))?;
        let m: serde_json::Value = serde_json::from_slice(&text).map_err(|e| {
            Error::invalid(manifest_path.display().to_string(), format!("not JSON: {e}"))
        })?;
        let field =
            |what: &str| Error::invalid(manifest_path.display().to_string(), what.to_string());
        if m["kind"] != "predictor" {
            return Err(field(&format!(
                "a checkpoint of kind {}, not an MNN predictor",
                m["kind"]
            )));
        }
        let size = |key: &str| -> Result<usize> {
            m["config"]["mnn"][key]
                .as_u64()
                .map(|v| v as usize)
                .ok_or_else(|| field(&format!("config.mnn.{key}: a positive integer expected")))
        };
        let shape = MnnShape {
            hidden: size("hidden")?,
            hidden_layers: size("hidden_layers")?,
            history: size("history")?,
        };
        let pair = |key: &str| -> Result<[f32; 2]> {
            let v = &m["config"]["normalisation"][key];
            match (v[0].as_f64(), v[1].as_f64(), v.as_array().map(Vec::len)) {
                (Some(a), Some(b), Some(2)) => Ok([a as f32, b as f32]),
                _ => Err(field(&format!("config.normalisation.{key}: two numbers expected"))),
            }
        };
        let (mean, std) = (pair("mean")?, pair("std")?);
        let weights_path = dir.join("weights.safetensors");
        let bytes = std::fs::read(&weights_path).map_err(|e| Error::io(&weights_path, e))?;
        if let Some(want) = m["weights_xxh3"].as_str() {
            let got = format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&bytes));
            if got != want {
                return Err(Error::invalid(
                    weights_path.display().to_string(),
                    format!("XXH3 {got}, the manifest says {want}: the file is damaged"),
                ));
            }
        }
        let params = read_safetensors(&bytes)
            .map_err(|e| Error::invalid(weights_path.display().to_string(), e))?;
        NativeMnn::new(shape, mean, std, &params)
            .map_err(|e| Error::invalid(weights_path.display().to_string(), e.to_string()))
    }

    /// Its shape.
    pub fn shape(&self) -> MnnShape {
        self.shape
    }

    /// Offsets in metres from the last observed position for the [`HORIZON`] frames after a
    /// history `hist` (`history × 2` normalised increments, oldest first), into `out`.
    pub fn offsets(&self, hist: &[f32], out: &mut [[f32; 2]]) {
        let k = self.shape.history;
        debug_assert_eq!(hist.len(), 2 * k);
        debug_assert_eq!(out.len(), HORIZON);
        let h = self.shape.hidden;
        let first = [hist[0], hist[1]];
        let mut x = first;
        let mut mem_in = Memory::default();
        let mut mem_hidden = vec![Memory::default(); self.hidden.len()];
        let mut mem_out = Memory::default();
        // The inputs of the layer being computed (outputs and memories of the one below),
        // its outputs and their memories.
        let (mut in_x, mut in_m) = (Vec::with_capacity(h), Vec::with_capacity(h));
        let (mut act, mut m_act) = (vec![0.0f32; h], vec![0.0f32; h]);
        let (mut m_in, mut m_out) = ([0.0f32; 2], [0.0f32; 2]);
        let (mut sum_x, mut sum_y) = (0.0f32, 0.0f32);
        let mut produced = 0;
        for t in 0..k + HORIZON - 1 {
            mem_in.at(&self.in_alpha, &x, &mut m_in);
            mem_in.set(&x, &m_in);
            refill(&mut in_x, &x);
            refill(&mut in_m, &m_in);
            for (layer, mem) in self.hidden.iter().zip(&mut mem_hidden) {
                layer.affine(&in_x, &in_m, &mut act);
                act.iter_mut().for_each(|a| *a = a.tanh());
                mem.at(&layer.alpha, &act, &mut m_act);
                mem.set(&act, &m_act);
                refill(&mut in_x, &act);
                refill(&mut in_m, &m_act);
            }
            mem_out.at(&self.out.alpha, &first, &mut m_out);
            let mut y = [0.0f32; 2];
            self.out.affine(&in_x, &in_m, &mut y);
            for a in 0..2 {
                y[a] += self.out_beta[a] * m_out[a];
            }
            mem_out.set(&y, &m_out);
            if t + 1 >= k {
                sum_x += y[0] * self.std[0] + self.mean[0];
                sum_y += y[1] * self.std[1] + self.mean[1];
                out[produced] = [sum_x, sum_y];
                produced += 1;
            }
            x = if t + 1 < k { [hist[2 * (t + 1)], hist[2 * (t + 1) + 1]] } else { y };
        }
    }
}

impl Predictor for NativeMnn {
    fn id(&self) -> String {
        self.id.clone()
    }

    fn predict(&self, ds: &Dataset, rows: &[u32], out: &mut [[f32; 2]]) -> Result<()> {
        check_batch(ds, rows, out.len())?;
        let mut hist = vec![0.0f32; 2 * self.shape.history];
        for (&r, dst) in rows.iter().zip(out.chunks_exact_mut(HORIZON)) {
            fill_history(ds, r as usize, self.shape.history, self.mean, self.std, &mut hist);
            self.offsets(&hist, dst);
        }
        Ok(())
    }
}

/// The `F32` tensors of a safetensors file (8-byte little-endian header length, JSON header
/// of `name: {dtype, shape, data_offsets}`, then the data); an error says what is wrong.
fn read_safetensors(bytes: &[u8]) -> std::result::Result<Vec<Param>, String> {
    let n = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .ok_or("shorter than its 8-byte header length")?;
    let header =
        bytes.get(8..8usize.saturating_add(n)).ok_or("header beyond the end of the file")?;
    let data = &bytes[8 + n..];
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(header).map_err(|e| format!("header is not a JSON object: {e}"))?;
    let mut params = Vec::new();
    for (name, t) in &header {
        if name == "__metadata__" {
            continue;
        }
        if t["dtype"] != "F32" {
            return Err(format!("tensor `{name}`: dtype {}, F32 expected", t["dtype"]));
        }
        let dims: Vec<i64> = t["shape"]
            .as_array()
            .and_then(|a| a.iter().map(|d| d.as_i64().filter(|&d| d >= 0)).collect())
            .ok_or_else(|| format!("tensor `{name}`: bad shape {}", t["shape"]))?;
        let (a, b) = match (t["data_offsets"][0].as_u64(), t["data_offsets"][1].as_u64()) {
            (Some(a), Some(b)) if a <= b => (a as usize, b as usize),
            _ => return Err(format!("tensor `{name}`: bad data_offsets {}", t["data_offsets"])),
        };
        let raw = data.get(a..b).ok_or_else(|| format!("tensor `{name}`: data beyond the end"))?;
        let count: i64 = dims.iter().product();
        if raw.len() as i64 != 4 * count {
            return Err(format!("tensor `{name}`: {} bytes for shape {dims:?}", raw.len()));
        }
        let values = raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        params.push((name.clone(), dims, values));
    }
    Ok(params)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape() -> MnnShape {
        MnnShape { hidden: 4, hidden_layers: 1, history: 3 }
    }

    /// Parameters of [`shape`] with small deterministic values.
    fn params(s: MnnShape) -> Vec<Param> {
        param_shapes(s)
            .into_iter()
            .enumerate()
            .map(|(k, (name, dims))| {
                let n = dims.iter().product::<i64>() as usize;
                let v = (0..n).map(|i| ((i * 7 + k * 3) % 11) as f32 / 11.0 - 0.45).collect();
                (name, dims, v)
            })
            .collect()
    }

    #[test]
    fn a_zero_network_predicts_the_mean_increment_every_frame() {
        // All weights zero: y = 0 at every step, so each increment is the mean.
        let s = shape();
        let zero: Vec<Param> = param_shapes(s)
            .into_iter()
            .map(|(n, d)| {
                let len = d.iter().product::<i64>() as usize;
                (n, d, vec![0.0; len])
            })
            .collect();
        let net = NativeMnn::new(s, [0.1, 1.0], [1.0, 1.0], &zero).unwrap();
        let mut out = [[0.0; 2]; HORIZON];
        net.offsets(&[0.5; 6], &mut out);
        for (tau, o) in out.iter().enumerate() {
            let n = (tau + 1) as f32;
            assert!((o[0] - 0.1 * n).abs() < 1e-5 && (o[1] - n).abs() < 1e-5, "{tau}: {o:?}");
        }
    }

    #[test]
    fn the_id_hashes_every_weight_and_ignores_their_order() {
        let s = shape();
        let p = params(s);
        let a = NativeMnn::new(s, [0.0, 0.7], [0.1, 0.3], &p).unwrap();
        let mut reversed = p.clone();
        reversed.reverse();
        assert_eq!(a.id(), NativeMnn::new(s, [0.0, 0.7], [0.1, 0.3], &reversed).unwrap().id());
        let mut changed = p.clone();
        changed[3].2[0] += 1e-3;
        assert_ne!(a.id(), NativeMnn::new(s, [0.0, 0.7], [0.1, 0.3], &changed).unwrap().id());
        assert!(a.id().starts_with("mnn-l1h4k3-"), "{}", a.id());
    }

    #[test]
    fn bad_parameters_are_refused_by_name() {
        let s = shape();
        let mut p = params(s);
        p[1].1 = vec![3, 4];
        let e = NativeMnn::new(s, [0.0; 2], [1.0; 2], &p).unwrap_err().to_string();
        assert!(e.contains("hidden0.w") && e.contains("[2, 4]"), "{e}");
        let mut p = params(s);
        p.pop();
        let e = NativeMnn::new(s, [0.0; 2], [1.0; 2], &p).unwrap_err().to_string();
        assert!(e.contains("parameters"), "{e}");
        let mut p = params(s);
        p[0].2[0] = f32::NAN;
        let e = NativeMnn::new(s, [0.0; 2], [1.0; 2], &p).unwrap_err().to_string();
        assert!(e.contains("input.alpha_logit"), "{e}");
        assert!(NativeMnn::new(s, [0.0; 2], [0.0, 1.0], &params(s)).is_err(), "std 0");
    }

    #[test]
    fn safetensors_files_are_read_and_bad_ones_refused() {
        let header = br#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"__metadata__":{}}"#;
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header);
        bytes.extend(1.5f32.to_le_bytes());
        bytes.extend((-2.0f32).to_le_bytes());
        let p = read_safetensors(&bytes).unwrap();
        assert_eq!(p, vec![("a".to_string(), vec![2], vec![1.5, -2.0])]);
        let e = read_safetensors(&bytes[..bytes.len() - 1]).unwrap_err();
        assert!(e.contains("beyond the end"), "{e}");
        assert!(read_safetensors(&bytes[..5]).unwrap_err().contains("8-byte"));
        let f16 = String::from_utf8_lossy(&bytes).replace("F32", "F16");
        assert!(read_safetensors(f16.as_bytes()).unwrap_err().contains("F16"));
    }
}
