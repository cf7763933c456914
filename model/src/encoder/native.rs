//! The encoder's forward pass in plain Rust, for inference (actors, evaluation).
//!
//! libtorch runs the two 3-D convolutions at a fifth of a core's FMA peak: one input
//! channel and eight output channels are not GEMM-shaped (docs/performance.md, "What the
//! numbers are made of"). Here each output position keeps its eight output channels in one
//! vector register and the kernel's taps stream through it, the three lanes of a row and
//! the three kernel rows in nine independent accumulators; the first convolution skips the
//! grid's empty cells (most of an occupancy grid). The linear layer is one matrix product
//! over the batch (matrixmultiply's kernels, as the native Q head), or for one grid a loop
//! that keeps the embedding in vector registers. On x86-64 with AVX2 and FMA the loops are
//! compiled for them and chosen at run time.
//!
//! It computes what [`Encoder`](super::Encoder)'s `forward` computes, to float rounding (the
//! sums run in another order): the unit tests hold every embedding to libtorch's within 1e-4.
//! Only the default widths (8 and 8 channels) have this path; [`NativeEncoder::of`] returns
//! `None` for others, which stay on libtorch.

use ndarray::{ArrayView2, ArrayViewMut2, linalg::general_mat_mul};
use tch::Tensor;

use pmp_common::grid::{CHANNELS, COLS, ROWS};

use super::{Encoder, EncoderConfig};
use crate::torch::f32_values;
use crate::{Error, Result};

/// Output channels of both convolutions on this path.
const C: usize = 8;
/// Kernel width over rows and over lanes (padding 1 keeps 13 × 3).
const K: usize = 3;
/// Cells of one time slice of a grid.
const SLICE: usize = ROWS * COLS;

/// An encoder's weights laid out for the loops below.
#[derive(Debug, Clone)]
pub struct NativeEncoder {
    /// Time kernel and stride of each convolution, and the time steps after each.
    k1: usize,
    s1: usize,
    t1: usize,
    k2: usize,
    s2: usize,
    t2: usize,
    /// conv1 as `[k1][3][3][C]` (output channel last), and its bias.
    w1: Vec<f32>,
    b1: [f32; C],
    /// conv2 as `[k2][3][3][C in][C out]`, and its bias.
    w2: Vec<f32>,
    b2: [f32; C],
    /// The linear layer as `[flat][embedding]`, its rows in this module's `(time, row, lane,
    /// channel)` order of conv2's output; and its bias.
    fc: Vec<f32>,
    fc_b: Vec<f32>,
    embedding: usize,
}

/// A convolution's weights from libtorch's `[C][c_in][k][3][3]` to `[k][3][3][c_in][C]`
/// (output channel last, as [`conv`] reads them).
fn taps_last(wt: &[f32], c_in: usize, k: usize) -> Vec<f32> {
    let mut w = vec![0f32; k * K * K * c_in * C];
    for o in 0..C {
        for i in 0..c_in {
            for kt in 0..k {
                for kh in 0..K {
                    for kw in 0..K {
                        w[(((kt * K + kh) * K + kw) * c_in + i) * C + o] =
                            wt[(((o * c_in + i) * k + kt) * K + kh) * K + kw];
                    }
                }
            }
        }
    }
    w
}

fn bias(b: &Option<Tensor>, n: usize) -> Result<Vec<f32>> {
    match b {
        Some(b) => Ok(f32_values(b)?),
        None => Ok(vec![0.0; n]),
    }
}

impl NativeEncoder {
    /// The native form of `enc`'s current weights, or `None` when its widths are not the
    /// ones this path is written for (8 and 8 channels).
    pub fn of(enc: &Encoder) -> Result<Option<NativeEncoder>> {
        let cfg: &EncoderConfig = &enc.cfg;
        if cfg.conv1_channels != C as i64 || cfg.conv2_channels != C as i64 {
            return Ok(None);
        }
        let (k1, s1) = (cfg.conv1_time.0 as usize, cfg.conv1_time.1 as usize);
        let (k2, s2) = (cfg.conv2_time.0 as usize, cfg.conv2_time.1 as usize);
        let t1 = cfg.time_mid() as usize;
        let t2 = cfg.time_out() as usize;
        let embedding = cfg.embedding as usize;
        let flat = cfg.flat() as usize;
        let shape = |t: &Tensor, want: &[i64], what: &str| -> Result<()> {
            if t.size() != want {
                return Err(Error::invalid(
                    "encoder",
                    format!("{what} has shape {:?}, expected {want:?}", t.size()),
                ));
            }
            Ok(())
        };
        shape(&enc.conv1.ws, &[C as i64, 1, k1 as i64, 3, 3], "conv1.weight")?;
        shape(&enc.conv2.ws, &[C as i64, C as i64, k2 as i64, 3, 3], "conv2.weight")?;
        shape(&enc.fc.ws, &[embedding as i64, flat as i64], "fc.weight")?;
        // libtorch's linear layout: [out][in] with `in` as (channel, time, row, lane).
        let w1 = taps_last(&f32_values(&enc.conv1.ws)?, 1, k1);
        let w2 = taps_last(&f32_values(&enc.conv2.ws)?, C, k2);
        let fct = f32_values(&enc.fc.ws)?;
        let mut fc = vec![0f32; flat * embedding];
        for e in 0..embedding {
            for c in 0..C {
                for t in 0..t2 {
                    for cell in 0..SLICE {
                        let theirs = (c * t2 + t) * SLICE + cell;
                        let ours = (t * SLICE + cell) * C + c;
                        fc[ours * embedding + e] = fct[e * flat + theirs];
                    }
                }
            }
        }
        let arr = |v: Vec<f32>| -> [f32; C] {
            let mut a = [0f32; C];
            a.copy_from_slice(&v[..C]);
            a
        };
        Ok(Some(NativeEncoder {
            k1,
            s1,
            t1,
            k2,
            s2,
            t2,
            w1,
            b1: arr(bias(&enc.conv1.bs, C)?),
            w2,
            b2: arr(bias(&enc.conv2.bs, C)?),
            fc,
            fc_b: bias(&enc.fc.bs, embedding)?,
            embedding,
        }))
    }

    /// Size of an embedding.
    pub fn embedding(&self) -> usize {
        self.embedding
    }

    /// Embeddings of `n` grids (`grids`: `n × 60 × 13 × 3` values in `ContextGrid` order)
    /// into `out` (`n × embedding`), with `scratch` as working room between calls.
    pub fn forward(&self, grids: &[f32], n: usize, out: &mut [f32], scratch: &mut Vec<f32>) {
        assert_eq!(grids.len(), n * CHANNELS * SLICE, "grids of {n} states");
        assert_eq!(out.len(), n * self.embedding, "room for {n} embeddings");
        let flat = self.t2 * SLICE * C;
        let y1_len = self.t1 * SLICE * C;
        if n == 1 {
            scratch.resize(y1_len + flat, 0.0);
            let (y1, z) = scratch.split_at_mut(y1_len);
            self.encode(grids, y1, z, Some(out));
            return;
        }
        // The convolutions grid by grid, then the linear layer as one matrix product over a
        // block of grids: its weights (640 KB at the default sizes) are read once per block,
        // where grid by grid they would stream from the cache for every grid; blocks of
        // BLOCK keep the convolutions' outputs (10 KB a grid) in the cache too.
        const BLOCK: usize = 32;
        scratch.resize(y1_len + n.min(BLOCK) * flat, 0.0);
        let (y1, z) = scratch.split_at_mut(y1_len);
        let per_grid = CHANNELS * SLICE;
        for (xs, es) in grids.chunks(BLOCK * per_grid).zip(out.chunks_mut(BLOCK * self.embedding)) {
            let m = xs.len() / per_grid;
            let z = &mut z[..m * flat];
            for (x, zi) in xs.chunks_exact(per_grid).zip(z.chunks_exact_mut(flat)) {
                self.encode(x, y1, zi, None);
            }
            for row in es.chunks_exact_mut(self.embedding) {
                row.copy_from_slice(&self.fc_b);
            }
            let a = ArrayView2::from_shape((m, flat), &*z).expect("block × flat");
            let b =
                ArrayView2::from_shape((flat, self.embedding), &self.fc).expect("flat × embedding");
            let mut c =
                ArrayViewMut2::from_shape((m, self.embedding), es).expect("block × embedding");
            general_mat_mul(1.0, &a, &b, 1.0, &mut c);
            for v in es.iter_mut() {
                *v = v.max(0.0);
            }
        }
    }

    /// [`NativeEncoder::forward`] on rayon's pool, in blocks of 64 grids.
    pub fn forward_par(&self, grids: &[f32], n: usize, out: &mut [f32]) {
        use rayon::prelude::*;
        const BLOCK: usize = 64;
        assert_eq!(grids.len(), n * CHANNELS * SLICE, "grids of {n} states");
        assert_eq!(out.len(), n * self.embedding, "room for {n} embeddings");
        out.par_chunks_mut(BLOCK * self.embedding)
            .zip(grids.par_chunks(BLOCK * CHANNELS * SLICE))
            .for_each_init(Vec::new, |scratch, (o, g)| {
                self.forward(g, o.len() / self.embedding, o, scratch)
            });
    }

    /// One grid `x` through both convolutions into `z` (`y1` for the first one's output),
    /// and with `e` through the linear layer into that embedding.
    fn encode(&self, x: &[f32], y1: &mut [f32], z: &mut [f32], e: Option<&mut [f32]>) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA, checked just above.
            #[allow(unsafe_code)]
            unsafe {
                return self.encode_fma(x, y1, z, e);
            }
        }
        self.encode_with::<Separate>(x, y1, z, e)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn encode_fma(&self, x: &[f32], y1: &mut [f32], z: &mut [f32], e: Option<&mut [f32]>) {
        self.encode_with::<Fused>(x, y1, z, e)
    }

    #[inline(always)]
    fn encode_with<M: MulAdd>(
        &self,
        x: &[f32],
        y1: &mut [f32],
        z: &mut [f32],
        e: Option<&mut [f32]>,
    ) {
        conv::<M, 1, true>(x, self.k1, self.s1, self.t1, &self.w1, &self.b1, y1);
        conv::<M, C, false>(y1, self.k2, self.s2, self.t2, &self.w2, &self.b2, z);
        let Some(e) = e else {
            return;
        };
        // The linear layer for one grid: the embedding's values side by side in vector
        // registers (8 of them for 64 values: independent chains), each input broadcast.
        e.copy_from_slice(&self.fc_b);
        for (j, &v) in z.iter().enumerate() {
            let wrow = &self.fc[j * self.embedding..][..self.embedding];
            for (a, &wv) in e.iter_mut().zip(wrow) {
                *a = M::mul_add(*a, v, wv);
            }
        }
        for v in e.iter_mut() {
            *v = v.max(0.0);
        }
    }
}

/// How a product is added to an accumulator: fused where the CPU has FMA.
trait MulAdd {
    fn mul_add(acc: f32, x: f32, w: f32) -> f32;
}

struct Separate;
impl MulAdd for Separate {
    #[inline(always)]
    fn mul_add(acc: f32, x: f32, w: f32) -> f32 {
        acc + x * w
    }
}

struct Fused;
impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(acc: f32, x: f32, w: f32) -> f32 {
        x.mul_add(w, acc)
    }
}

/// One convolution and its ReLU: input `x` as `[time][row][lane][CI]`, kernel `k` and stride
/// `s` over time, 3 × 3 over rows and lanes with padding 1, weights `w` as
/// `[k][3][3][CI][C]`, output `y` as `[t_out][row][lane][C]`. With `SKIP_ZEROS` inputs equal
/// to zero are skipped: worth it on a grid (nearly all cells empty, so the branch is
/// predictable), not after a ReLU (about half zero, a branch mispredicted as often as taken
/// costs more than the products it saves). `CI` is a constant so that the loops over a
/// row's three lanes and their taps unroll into straight runs of vector FMAs.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn conv<M: MulAdd, const CI: usize, const SKIP_ZEROS: bool>(
    x: &[f32],
    k: usize,
    s: usize,
    t_out: usize,
    w: &[f32],
    b: &[f32; C],
    y: &mut [f32],
) {
    for t in 0..t_out {
        for h in 0..ROWS {
            // The three lanes of a row together (each input value feeds up to three of them),
            // with a partial sum per kernel row: nine independent chains of FMAs, enough to
            // hide their latency (one chain per lane ran at a third of the FMA throughput).
            let mut parts = [[[0f32; C]; COLS]; K];
            for kt in 0..k {
                let tt = t * s + kt;
                for (kh, acc) in parts.iter_mut().enumerate() {
                    let Some(hh) = (h + kh).checked_sub(1).filter(|&r| r < ROWS) else {
                        continue;
                    };
                    let row = &x[(tt * ROWS + hh) * COLS * CI..][..COLS * CI];
                    let taps = &w[(kt * K + kh) * K * CI * C..][..K * CI * C];
                    taps_into::<M, CI, SKIP_ZEROS>(row, taps, acc);
                }
            }
            let out = &mut y[(t * ROWS + h) * COLS * C..][..COLS * C];
            for lane in 0..COLS {
                for o in 0..C {
                    let v = b[o] + parts[0][lane][o] + parts[1][lane][o] + parts[2][lane][o];
                    out[lane * C + o] = v.max(0.0);
                }
            }
        }
    }
}

/// One kernel row's taps: the input row's three lanes (`row`, `[lane][CI]`) through `taps`
/// (`[kw][CI][C]`) into the three output lanes' accumulators. Output lane `lane` reads input
/// lane `ww` through kernel column `ww + 1 − lane`.
#[inline(always)]
fn taps_into<M: MulAdd, const CI: usize, const SKIP_ZEROS: bool>(
    row: &[f32],
    taps: &[f32],
    acc: &mut [[f32; C]; COLS],
) {
    let row = &row[..COLS * CI];
    let taps = &taps[..K * CI * C];
    for ww in 0..COLS {
        for ci in 0..CI {
            let v = row[ww * CI + ci];
            if SKIP_ZEROS && v == 0.0 {
                continue;
            }
            for lane in ww.saturating_sub(1)..(ww + 2).min(COLS) {
                let kw = ww + 1 - lane;
                let wv = &taps[(kw * CI + ci) * C..][..C];
                let a = &mut acc[lane];
                for o in 0..C {
                    a[o] = M::mul_add(a[o], v, wv[o]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, Module};
    use tch::{Device, Kind};

    /// An encoder of `cfg` with random weights and biases (libtorch's own initialisation
    /// leaves the convolutions' biases at 0).
    fn random_encoder(cfg: &EncoderConfig, seed: i64) -> (nn::VarStore, Encoder) {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(Device::Cpu);
        let enc = Encoder::new(&(vs.root() / "encoder"), cfg);
        tch::no_grad(|| {
            for (name, mut t) in vs.variables() {
                if name.ends_with("bias") {
                    t.copy_(&(Tensor::rand(t.size(), (Kind::Float, Device::Cpu)) - 0.5));
                }
            }
        });
        (vs, enc)
    }

    /// Grids as the environment makes them (a few occupied cells and some probabilities),
    /// and beyond two of them one empty and one dense.
    fn grids(n: usize) -> Tensor {
        let dims = [n as i64, CHANNELS as i64, ROWS as i64, COLS as i64];
        let opts = (Kind::Float, Device::Cpu);
        let sparse = Tensor::rand(dims, opts).lt(0.05).to_kind(Kind::Float);
        let probs = Tensor::rand(dims, opts) * Tensor::rand(dims, opts).lt(0.03);
        let g = (sparse + probs).clamp(0.0, 1.0);
        if n > 2 {
            let _ = g.get(1).fill_(0.0);
            g.get(2).copy_(&Tensor::rand(&dims[1..], opts));
        }
        g
    }

    fn values_of(t: &Tensor) -> Vec<f32> {
        f32_values(t).unwrap()
    }

    #[test]
    fn the_native_encoder_computes_libtorchs_embeddings() {
        for (seed, n) in [(1, 1), (2, 2), (3, 7), (4, 33)] {
            let cfg = EncoderConfig::default();
            let (_vs, enc) = random_encoder(&cfg, seed);
            let native = NativeEncoder::of(&enc).unwrap().expect("default widths");
            let x = grids(n);
            let want = values_of(&tch::no_grad(|| enc.forward(&x)));
            let mut got = vec![f32::NAN; n * native.embedding()];
            let mut scratch = Vec::new();
            native.forward(&values_of(&x), n, &mut got, &mut scratch);
            let worst = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(scale > 0.1, "embeddings of some size: {scale}");
            assert!(worst <= 1e-4 * scale.max(1.0), "seed {seed}: off by {worst} (scale {scale})");
            // Zeros where libtorch's ReLU gives zeros.
            assert_eq!(
                want.iter().map(|v| *v == 0.0).collect::<Vec<_>>(),
                got.iter().map(|v| *v <= 1e-6).collect::<Vec<_>>(),
                "seed {seed}"
            );
        }
    }

    #[test]
    fn other_time_kernels_and_embedding_sizes_are_native_too() {
        let cfg = EncoderConfig {
            conv1_time: (3, 3),
            conv2_time: (3, 1),
            embedding: 24,
            ..EncoderConfig::default()
        };
        let (_vs, enc) = random_encoder(&cfg, 4);
        let native = NativeEncoder::of(&enc).unwrap().expect("8 and 8 channels");
        let x = grids(5);
        let want = values_of(&tch::no_grad(|| enc.forward(&x)));
        let mut got = vec![0f32; 5 * 24];
        native.forward(&values_of(&x), 5, &mut got, &mut Vec::new());
        let worst = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(worst <= 1e-4, "off by {worst}");
    }

    #[test]
    fn other_channel_widths_stay_on_libtorch() {
        let cfg = EncoderConfig { conv2_channels: 4, ..EncoderConfig::default() };
        let (_vs, enc) = random_encoder(&cfg, 5);
        assert!(NativeEncoder::of(&enc).unwrap().is_none());
    }
}
