//! Facts about the linked libtorch, and a check that it computes.

use tch::{Device, Kind, Tensor};

/// What the linked libtorch reports about itself.
#[derive(Debug, Clone, PartialEq)]
pub struct TorchRuntime {
    /// Number of intra-op CPU threads libtorch will use.
    pub threads: i32,
    /// Whether a CUDA device is usable (never required: everything runs on CPU).
    pub cuda: bool,
    /// `trace(A · Aᵀ)` for a fixed 3×3 matrix, computed by libtorch; 204 (the sum of squares of 0..9) when it is healthy.
    pub check_value: f64,
}

/// The values of `t` as `f32`, in row-major order (detached, converted, made contiguous).
pub(crate) fn f32_values(t: &Tensor) -> Result<Vec<f32>, tch::TchError> {
    let t = t.detach().f_to_kind(Kind::Float)?.f_contiguous()?;
    let n = t.numel();
    let mut out = vec![0f32; n];
    t.f_copy_data(&mut out, n)?;
    Ok(out)
}

/// Runs a small real libtorch computation and reports the runtime.
pub fn runtime() -> TorchRuntime {
    let a = Tensor::arange(9, (Kind::Float, Device::Cpu)).view([3, 3]);
    let check_value = a.matmul(&a.tr()).trace().double_value(&[]);
    TorchRuntime { threads: tch::get_num_threads(), cuda: tch::Cuda::is_available(), check_value }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libtorch_computes_a_matrix_product() {
        let rt = runtime();
        assert_eq!(rt.check_value, 204.0);
        assert!(rt.threads >= 1);
    }
}
