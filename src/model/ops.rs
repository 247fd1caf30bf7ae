//! Numerical building blocks that pick candle's fused kernels at inference and differentiable
//! compositions in training.
//!
//! candle's `softmax_last_dim` and `layer_norm` kernels have no backward pass: gradients through
//! them vanish silently. Whether a tensor takes part in autograd is known from
//! `Tensor::track_op`, so each function here uses the fast kernel only when no gradient can flow.

use candle_core::{D, Result, Tensor};

/// Softmax over the last dimension.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

/// Layer normalization over the last dimension, with gain and bias.
pub fn layer_norm(x: &Tensor, gain: &Tensor, bias: &Tensor) -> Result<Tensor> {
    const EPS: f32 = 1e-5;
    if x.track_op() || gain.track_op() {
        candle_nn::ops::layer_norm_slow(x, gain, bias, EPS)
    } else {
        candle_nn::ops::layer_norm(&x.contiguous()?, gain, bias, EPS)
    }
}

/// Log-softmax along `dim`, differentiable (max-shifted log-sum-exp).
pub fn log_softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    let m = x.max_keepdim(dim)?.detach();
    let shifted = x.broadcast_sub(&m)?;
    let lse = shifted.exp()?.sum_keepdim(dim)?.log()?;
    shifted.broadcast_sub(&lse)
}

/// Log-sum-exp along `dim`, keeping the dimension, differentiable and stable.
pub fn log_sum_exp_keepdim(x: &Tensor, dim: usize) -> Result<Tensor> {
    let m = x.max_keepdim(dim)?.detach();
    let s = x.broadcast_sub(&m)?.exp()?.sum_keepdim(dim)?.log()?;
    s.broadcast_add(&m)
}

/// Largest absolute element of `a - b` (both converted to f32): the comparison every reference
/// check of the model makes.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    let d = (a.to_dtype(candle_core::DType::F32)? - b.to_dtype(candle_core::DType::F32)?)?;
    d.abs()?.max_all()?.to_scalar::<f32>()
}

/// Whether `t` can take an inference-only CPU kernel: f32 on the CPU, no gradient tracked.
pub fn lean(t: &Tensor) -> bool {
    !t.track_op() && t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// Runs `f` on the f32 data of a CPU tensor, borrowing it when contiguous.
pub fn with_cpu_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("expected a CPU tensor");
    };
    let data = cpu.as_slice::<f32>()?;
    let start = layout.start_offset();
    Ok(f(&data[start..start + t.elem_count()]))
}

/// Rows scaled to unit L2 norm (zero rows stay zero).
pub fn l2_normalize_rows(x: &Tensor) -> Result<Tensor> {
    let n = x
        .sqr()?
        .sum_keepdim(1)?
        .sqrt()?
        .clamp(1e-12, f64::INFINITY)?;
    x.broadcast_div(&n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn fast_and_differentiable_paths_agree() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 3., (5, 9), &dev).unwrap();
        let v = Var::from_tensor(&x).unwrap();
        let a = softmax_last(&x).unwrap();
        let b = softmax_last(v.as_tensor()).unwrap();
        let d = max_abs_diff(&a, &b).unwrap();
        assert!(d < 1e-6);
        let g = Tensor::randn(1f32, 0.1, 9, &dev).unwrap();
        let bb = Tensor::randn(0f32, 0.1, 9, &dev).unwrap();
        let a = layer_norm(&x, &g, &bb).unwrap();
        let b = layer_norm(v.as_tensor(), &g, &bb).unwrap();
        let d = max_abs_diff(&a, &b).unwrap();
        assert!(d < 1e-4, "{d}");
        // log_softmax rows are log-probabilities.
        let l = log_softmax(&x, 1).unwrap().exp().unwrap().sum(1).unwrap();
        for s in l.to_vec1::<f32>().unwrap() {
            assert!((s - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn softmax_gradient_flows() {
        let dev = Device::Cpu;
        let v = Var::from_tensor(&Tensor::randn(0f32, 1., (3, 4), &dev).unwrap()).unwrap();
        let w = Tensor::randn(0f32, 1., (3, 4), &dev).unwrap();
        let loss = (softmax_last(v.as_tensor()).unwrap() * w)
            .unwrap()
            .sum_all()
            .unwrap();
        let g = loss.backward().unwrap();
        let gv = g.get(v.as_tensor()).unwrap();
        assert!(
            gv.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 1e-4
        );
    }
}
