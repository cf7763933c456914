//! The state encoder: a small 3-D convolutional network over the context grid.
//!
//! Input: grids `[N, 60, 13, 3]` (time channels, rows, lanes; `ContextGrid` layout), seen as a
//! one-channel volume `[N, 1, 60, 13, 3]`. Two 3-D convolutions (the paper's DST-CAN style
//! encoder) stride over time, keep rows × lanes, and a linear layer gives the embedding. It is
//! sized for speed: the actors run it on every step (about 1.2 M multiply-adds per state).

use serde::{Deserialize, Serialize};
use tch::Tensor;
use tch::nn::{self, Module};

use pmp_common::grid::{CHANNELS, COLS, ROWS};

pub mod native;
pub use native::NativeEncoder;

/// Architecture of the encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderConfig {
    /// Output channels of the first convolution. Default 8.
    pub conv1_channels: i64,
    /// Time kernel and stride of the first convolution. Default (6, 3).
    pub conv1_time: (i64, i64),
    /// Output channels of the second convolution. Default 8.
    pub conv2_channels: i64,
    /// Time kernel and stride of the second convolution. Default (4, 2).
    pub conv2_time: (i64, i64),
    /// Size of the state embedding. Default 64.
    pub embedding: i64,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig {
            conv1_channels: 8,
            conv1_time: (6, 3),
            conv2_channels: 8,
            conv2_time: (4, 2),
            embedding: 64,
        }
    }
}

impl EncoderConfig {
    /// Time steps left after the first convolution.
    pub fn time_mid(&self) -> i64 {
        (CHANNELS as i64 - self.conv1_time.0) / self.conv1_time.1 + 1
    }

    /// Time steps left after both convolutions.
    pub fn time_out(&self) -> i64 {
        (self.time_mid() - self.conv2_time.0) / self.conv2_time.1 + 1
    }

    /// Size of the flattened convolution output.
    pub fn flat(&self) -> i64 {
        self.conv2_channels * self.time_out() * (ROWS * COLS) as i64
    }
}

/// The encoder network.
#[derive(Debug)]
pub struct Encoder {
    conv1: nn::Conv3D,
    conv2: nn::Conv3D,
    fc: nn::Linear,
    /// Its configuration.
    pub cfg: EncoderConfig,
}

impl Encoder {
    /// Creates the encoder's variables under `p` (names `conv1`, `conv2`, `fc`).
    pub fn new(p: &nn::Path, cfg: &EncoderConfig) -> Encoder {
        // Kernels (time, 3, 3): stride over time only, rows and lanes padded to keep 13 × 3.
        let conv = |p: nn::Path, c_in, c_out, (k, s): (i64, i64)| {
            let c = nn::ConvConfigND::<[i64; 3]> {
                stride: [s, 1, 1],
                padding: [0, 1, 1],
                dilation: [1, 1, 1],
                groups: 1,
                bias: true,
                ws_init: nn::init::DEFAULT_KAIMING_UNIFORM,
                bs_init: nn::Init::Const(0.),
                padding_mode: nn::PaddingMode::Zeros,
            };
            nn::conv(p, c_in, c_out, [k, 3, 3], c)
        };
        Encoder {
            conv1: conv(p / "conv1", 1, cfg.conv1_channels, cfg.conv1_time),
            conv2: conv(p / "conv2", cfg.conv1_channels, cfg.conv2_channels, cfg.conv2_time),
            fc: nn::linear(p / "fc", cfg.flat(), cfg.embedding, Default::default()),
            cfg: cfg.clone(),
        }
    }
}

impl Module for Encoder {
    /// `[N, 60, 13, 3]` grids → `[N, embedding]` (ReLU).
    fn forward(&self, grids: &Tensor) -> Tensor {
        let n = grids.size()[0];
        grids
            .view([n, 1, CHANNELS as i64, ROWS as i64, COLS as i64])
            .apply(&self.conv1)
            .relu()
            .apply(&self.conv2)
            .relu()
            .view([n, self.cfg.flat()])
            .apply(&self.fc)
            .relu()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn encodes_a_batch_of_grids_to_embeddings() {
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = EncoderConfig::default();
        let enc = Encoder::new(&vs.root(), &cfg);
        assert_eq!(cfg.time_out(), 8);
        let x = Tensor::rand([5, 60, 13, 3], (Kind::Float, Device::Cpu));
        let y = enc.forward(&x);
        assert_eq!(y.size(), vec![5, 64]);
    }
}
