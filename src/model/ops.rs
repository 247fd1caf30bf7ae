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

/// Log-sum-exp of `z + offset` along `dim` of a 2-D `z`, keeping the dimension; `offset` is
/// (1, m) for `dim` 1 and (n, 1) for `dim` 0. On f32 CPU tensors it is one streaming pass with a
/// backward that recomputes the softmax from `z`, `offset` and the result, so an iteration of
/// Sinkhorn keeps no matrix-size tensor for autograd; other dtypes take
/// [`log_sum_exp_keepdim`] of the broadcast sum.
pub fn offset_lse(z: &Tensor, offset: &Tensor, dim: usize) -> Result<Tensor> {
    let cpu_f32 = z.device().is_cpu()
        && z.dtype() == candle_core::DType::F32
        && offset.dtype() == candle_core::DType::F32;
    if !cpu_f32 {
        return log_sum_exp_keepdim(&z.broadcast_add(offset)?, dim);
    }
    z.contiguous()?
        .apply_op2(&offset.contiguous()?, OffsetLse { dim })
}

/// The custom op behind [`offset_lse`].
struct OffsetLse {
    dim: usize,
}

/// The f32 data of a custom op's contiguous CPU input (`op` names it in the error).
pub(crate) fn contiguous_f32<'a>(
    s: &'a candle_core::CpuStorage,
    l: &candle_core::Layout,
    op: &str,
) -> Result<&'a [f32]> {
    contiguous_slice::<f32>(s, l, op)
}

/// The data (of type `T`) of a custom op's contiguous CPU input (`op` names it in the error).
pub(crate) fn contiguous_slice<'a, T: candle_core::WithDType>(
    s: &'a candle_core::CpuStorage,
    l: &candle_core::Layout,
    op: &str,
) -> Result<&'a [T]> {
    let data = T::cpu_storage_as_slice(s)?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{op} needs contiguous inputs"),
    }
}

impl candle_core::CustomOp2 for OffsetLse {
    fn name(&self) -> &'static str {
        "offset-lse"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (n, m) = l1.shape().dims2()?;
        let (z, off) = (
            contiguous_f32(s1, l1, "offset-lse")?,
            contiguous_f32(s2, l2, "offset-lse")?,
        );
        let (out, shape) = match self.dim {
            1 if off.len() == m => (crate::kernels::lse::row_lse(z, n, m, off), (n, 1)),
            0 if off.len() == n => (crate::kernels::lse::col_lse(z, n, m, off), (1, m)),
            _ => candle_core::bail!("offset-lse: dim {} with offset of {}", self.dim, off.len()),
        };
        Ok((candle_core::CpuStorage::F32(out), shape.into()))
    }

    fn bwd(
        &self,
        z: &Tensor,
        offset: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, m) = z.dims2()?;
        let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
        let (dz, doff) = crate::kernels::lse::lse_backward(
            &flat(z)?,
            n,
            m,
            &flat(offset)?,
            &flat(res)?,
            &flat(grad_res)?,
            self.dim == 1,
        );
        let dev = z.device();
        Ok((
            Some(Tensor::from_vec(dz, (n, m), dev)?),
            Some(Tensor::from_vec(doff, offset.shape(), dev)?),
        ))
    }
}

/// Largest absolute element of `a - b` (both converted to f32): the comparison every reference
/// check of the model makes.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    max_abs(&(a.to_dtype(candle_core::DType::F32)? - b.to_dtype(candle_core::DType::F32)?)?)
}

/// Largest absolute element of `t` (converted to f32): the scale of a relative comparison.
pub fn max_abs(t: &Tensor) -> Result<f32> {
    t.to_dtype(candle_core::DType::F32)?
        .abs()?
        .max_all()?
        .to_scalar::<f32>()
}

/// Whether `t` can take an inference-only CPU kernel: f32 on the CPU, no gradient tracked.
pub fn lean(t: &Tensor) -> bool {
    !t.track_op() && t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// Runs `f` on the f32 data of a CPU tensor, borrowing it when contiguous.
pub fn with_cpu_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    with_cpu_data::<f32, R>(t, f)
}

/// Runs `f` on the data (of type `T`) of a CPU tensor, borrowing it when contiguous and copying
/// it otherwise: the one way the crate's kernels read a tensor.
pub(crate) fn with_cpu_data<T: candle_core::WithDType, R>(
    t: &Tensor,
    f: impl FnOnce(&[T]) -> R,
) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("expected a CPU tensor");
    };
    Ok(f(contiguous_slice::<T>(cpu, layout, "a CPU kernel")?))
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
    use crate::model::params::seeded_randn;
    use candle_core::{DType, Device, Var};

    #[test]
    fn fast_and_differentiable_paths_agree() {
        let dev = Device::Cpu;
        let x = seeded_randn(1, 0.0, 3.0, (5, 9), DType::F32, &dev).unwrap();
        let v = Var::from_tensor(&x).unwrap();
        let a = softmax_last(&x).unwrap();
        let b = softmax_last(v.as_tensor()).unwrap();
        let d = max_abs_diff(&a, &b).unwrap();
        assert!(d < 1e-6);
        let g = seeded_randn(2, 1.0, 0.1, 9, DType::F32, &dev).unwrap();
        let bb = seeded_randn(3, 0.0, 0.1, 9, DType::F32, &dev).unwrap();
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
        let v = Var::from_tensor(&seeded_randn(4, 0.0, 1.0, (3, 4), DType::F32, &dev).unwrap())
            .unwrap();
        let w = seeded_randn(5, 0.0, 1.0, (3, 4), DType::F32, &dev).unwrap();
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
