//! Linear layers and LayerNorm + ReLU as single autograd nodes for training.
//!
//! candle records `x W^T + b` as a transpose, a matmul, a broadcast and an add, and
//! `layer_norm_slow` (its only LayerNorm with a backward) as about ten element-wise nodes. Its
//! backward pass zero-fills and adds one gradient tensor per edge of that graph, and sums a
//! bias gradient with a strided reduction. Here each layer is one node whose backward writes
//! its gradients directly: `dx = dy W`, `dW = dy^T x` and `db = colsum(dy)` for the linear
//! layer; `dx = rstd (g dy - mean(g dy) - x^ mean(g dy x^))` for the normalization. The data is
//! f32 or f64 on the CPU (the f64 whole-network gradient check runs through these ops);
//! anything else takes candle's composition. At inference (no gradient tracked) candle's
//! kernels run unchanged, so the shipped model's outputs do not depend on this file.
//!
//! Row-parallel reductions use fixed chunks of [`ROWS_PER_CHUNK`] rows summed in order, so the
//! gradients are the same whatever the thread count.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, DType, Layout, Module, Result, Shape, Tensor, WithDType};
use candle_nn::Linear;
use rayon::prelude::*;

use crate::kernels::gemm::matmul;

/// Rows per work item of the row-parallel loops and reductions.
pub const ROWS_PER_CHUNK: usize = 64;

const LAYER_NORM_EPS: f64 = 1e-5;

/// `x W^T + b` for a 2-D `x` (n, in) and a linear layer with bias; one autograd node when a
/// gradient is tracked.
pub fn linear(l: &Linear, x: &Tensor) -> Result<Tensor> {
    let w = l.weight();
    let Some(b) = l.bias() else {
        return l.forward(x);
    };
    let tracked = x.track_op() || w.track_op() || b.track_op();
    if !tracked || x.rank() != 2 || !own_kernel(&[x, w, b]) {
        return l.forward(x);
    }
    let op = LinearOp {
        input_grad: x.track_op(),
    };
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, op)
}

/// `relu(layer_norm(x) * gain + bias)` over the last dimension of a 2-D `x` (eps 1e-5); one
/// autograd node when a gradient is tracked.
pub fn layer_norm_relu(x: &Tensor, gain: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let tracked = x.track_op() || gain.track_op() || bias.track_op();
    if !tracked {
        return super::ops::layer_norm(x, gain, bias)?.relu();
    }
    if x.rank() != 2 || !own_kernel(&[x, gain, bias]) {
        return candle_nn::ops::layer_norm_slow(x, gain, bias, LAYER_NORM_EPS as f32)?.relu();
    }
    let op = LayerNormRelu {
        input_grad: x.track_op(),
    };
    x.contiguous()?
        .apply_op3(&gain.contiguous()?, &bias.contiguous()?, op)
}

/// CPU tensors of one dtype, f32 or f64.
fn own_kernel(ts: &[&Tensor]) -> bool {
    let dt = ts[0].dtype();
    matches!(dt, DType::F32 | DType::F64)
        && ts.iter().all(|t| t.device().is_cpu() && t.dtype() == dt)
}

/// The data of a contiguous CPU input of a custom op.
fn data<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    super::ops::contiguous_slice(s, l, "dense op")
}

/// The data of a CPU tensor, copied only when not contiguous.
fn with_data<T: WithDType, R>(t: &Tensor, f: impl FnOnce(&[T]) -> R) -> Result<R> {
    super::ops::with_cpu_data(t, f)
}

/// Column sums of a row-major (rows, cols) matrix: fixed row chunks in parallel, partial sums
/// added in chunk order.
fn column_sums<T: WithDType>(x: &[T], cols: usize) -> Vec<T> {
    let partials: Vec<Vec<T>> = x
        .par_chunks(ROWS_PER_CHUNK * cols)
        .map(|chunk| {
            let mut s = vec![T::zero(); cols];
            for row in chunk.chunks_exact(cols) {
                for (a, &v) in s.iter_mut().zip(row) {
                    *a += v;
                }
            }
            s
        })
        .collect();
    sum_in_order(partials, cols)
}

fn sum_in_order<T: WithDType>(partials: Vec<Vec<T>>, cols: usize) -> Vec<T> {
    let mut total = vec![T::zero(); cols];
    for p in partials {
        for (a, v) in total.iter_mut().zip(p) {
            *a += v;
        }
    }
    total
}

fn storage<T: WithDType>(v: Vec<T>) -> CpuStorage {
    T::to_cpu_storage_owned(v)
}

/// Evaluates `$body` with the type `$t` standing for f32 or f64, as `$dtype` says; other dtypes
/// are an error naming `$op`.
macro_rules! with_float {
    ($dtype:expr, $op:literal, |$t:ident| $body:expr) => {
        match $dtype {
            DType::F32 => {
                type $t = f32;
                $body
            }
            DType::F64 => {
                type $t = f64;
                $body
            }
            dt => candle_core::bail!("{}: f32 or f64 only, not {dt:?}", $op),
        }
    };
}

/// The gradients of a three-input op as tensors shaped like its inputs (the first one absent
/// when its input needs none).
fn gradient_tensors<T: WithDType>(
    (d1, d2, d3): Grads3<T>,
    [a1, a2, a3]: [&Tensor; 3],
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let dev = a1.device();
    Ok((
        d1.map(|v| Tensor::from_vec(v, a1.shape(), dev))
            .transpose()?,
        Some(Tensor::from_vec(d2, a2.shape(), dev)?),
        Some(Tensor::from_vec(d3, a3.shape(), dev)?),
    ))
}

/// The custom op behind [`linear`]: inputs x (n, in), W (out, in), b (out).
struct LinearOp {
    /// Whether `x` needs its gradient (not for the first layer fed by data).
    input_grad: bool,
}

fn linear_forward<T: WithDType>(x: &[T], w: &[T], b: &[T], n: usize, inp: usize) -> Vec<T> {
    let out = b.len();
    let mut y = Vec::with_capacity(n * out);
    for _ in 0..n {
        y.extend_from_slice(b);
    }
    // SAFETY: y is n x out, x is n x inp, w is out x inp (W^T read with swapped strides).
    unsafe {
        matmul(
            (n, out, inp),
            y.as_mut_ptr(),
            out,
            true,
            (x.as_ptr(), inp, 1),
            (w.as_ptr(), 1, inp),
        );
    }
    y
}

type Grads3<T> = (Option<Vec<T>>, Vec<T>, Vec<T>);

fn linear_backward<T: WithDType>(
    x: &[T],
    w: &[T],
    dy: &[T],
    n: usize,
    inp: usize,
    out: usize,
    input_grad: bool,
) -> Grads3<T> {
    let dx = input_grad.then(|| {
        let mut dx = vec![T::zero(); n * inp];
        // SAFETY: dx (n x inp) = dy (n x out) . W (out x inp).
        unsafe {
            matmul(
                (n, inp, out),
                dx.as_mut_ptr(),
                inp,
                false,
                (dy.as_ptr(), out, 1),
                (w.as_ptr(), inp, 1),
            );
        }
        dx
    });
    let mut dw = vec![T::zero(); out * inp];
    // SAFETY: dW (out x inp) = dy^T (out x n) . x (n x inp).
    unsafe {
        matmul(
            (out, inp, n),
            dw.as_mut_ptr(),
            inp,
            false,
            (dy.as_ptr(), 1, out),
            (x.as_ptr(), inp, 1),
        );
    }
    (dx, dw, column_sums(dy, out))
}

impl candle_core::CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "dense-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, inp) = l1.shape().dims2()?;
        let (out, inp_w) = l2.shape().dims2()?;
        if inp_w != inp || l3.shape().elem_count() != out {
            candle_core::bail!(
                "linear: x {:?}, W {:?}, b {:?}",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let y = with_float!(s1.dtype(), "linear", |T| storage(linear_forward::<T>(
            data(s1, l1)?,
            data(s2, l2)?,
            data(s3, l3)?,
            n,
            inp,
        )));
        Ok((y, (n, out).into()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, inp) = x.dims2()?;
        let out = w.dim(0)?;
        with_float!(x.dtype(), "linear", |T| {
            let grads = with_data::<T, _>(x, |xs| {
                with_data::<T, _>(w, |ws| {
                    with_data::<T, _>(dy, |dys| {
                        linear_backward(xs, ws, dys, n, inp, out, self.input_grad)
                    })
                })
            })???;
            gradient_tensors(grads, [x, w, b])
        })
    }
}

/// The custom op behind [`layer_norm_relu`]: inputs x (n, c), gain (c), bias (c).
struct LayerNormRelu {
    input_grad: bool,
}

/// Mean and reciprocal standard deviation of a row.
fn row_stats<T: WithDType>(row: &[T]) -> (T, T) {
    let c = T::from_f64(row.len() as f64);
    let mut s = T::zero();
    for &v in row {
        s += v;
    }
    let mean = s / c;
    let mut q = T::zero();
    for &v in row {
        let d = v - mean;
        q += d * d;
    }
    let var = (q / c).to_f64();
    (mean, T::from_f64(1.0 / (var + LAYER_NORM_EPS).sqrt()))
}

fn layer_norm_relu_forward<T: WithDType>(x: &[T], g: &[T], b: &[T]) -> Vec<T> {
    let c = g.len();
    let mut y = vec![T::zero(); x.len()];
    y.par_chunks_mut(ROWS_PER_CHUNK * c)
        .zip(x.par_chunks(ROWS_PER_CHUNK * c))
        .for_each(|(yc, xc)| {
            for (yr, xr) in yc.chunks_exact_mut(c).zip(xc.chunks_exact(c)) {
                let (mean, rstd) = row_stats(xr);
                for (((o, &v), &gj), &bj) in yr.iter_mut().zip(xr).zip(g).zip(b) {
                    let z = (v - mean) * rstd * gj + bj;
                    *o = if z > T::zero() { z } else { T::zero() };
                }
            }
        });
    y
}

fn layer_norm_relu_backward<T: WithDType>(
    x: &[T],
    g: &[T],
    y: &[T],
    dy: &[T],
    input_grad: bool,
) -> Grads3<T> {
    let c = g.len();
    let chunk = ROWS_PER_CHUNK * c;
    let mut dx = vec![T::zero(); if input_grad { x.len() } else { 0 }];
    let work = |xc: &[T], yc: &[T], dyc: &[T], mut dxc: Option<&mut [T]>| -> (Vec<T>, Vec<T>) {
        let (mut dg, mut db) = (vec![T::zero(); c], vec![T::zero(); c]);
        let mut dz = vec![T::zero(); c];
        let mut xh = vec![T::zero(); c];
        let cf = T::from_f64(c as f64);
        for (r, ((xr, yr), dyr)) in xc
            .chunks_exact(c)
            .zip(yc.chunks_exact(c))
            .zip(dyc.chunks_exact(c))
            .enumerate()
        {
            let (mean, rstd) = row_stats(xr);
            let (mut a, mut bb) = (T::zero(), T::zero());
            for j in 0..c {
                // ReLU passes the gradient where its output is positive.
                let d = if yr[j] > T::zero() { dyr[j] } else { T::zero() };
                let h = (xr[j] - mean) * rstd;
                xh[j] = h;
                dg[j] += d * h;
                db[j] += d;
                let dzh = d * g[j];
                dz[j] = dzh;
                a += dzh;
                bb += dzh * h;
            }
            if let Some(dxc) = dxc.as_deref_mut() {
                let (a, bb) = (a / cf, bb / cf);
                for (j, o) in dxc[r * c..(r + 1) * c].iter_mut().enumerate() {
                    *o = rstd * (dz[j] - a - xh[j] * bb);
                }
            }
        }
        (dg, db)
    };
    let partials: Vec<(Vec<T>, Vec<T>)> = if input_grad {
        dx.par_chunks_mut(chunk)
            .zip(x.par_chunks(chunk))
            .zip(y.par_chunks(chunk))
            .zip(dy.par_chunks(chunk))
            .map(|(((dxc, xc), yc), dyc)| work(xc, yc, dyc, Some(dxc)))
            .collect()
    } else {
        x.par_chunks(chunk)
            .zip(y.par_chunks(chunk))
            .zip(dy.par_chunks(chunk))
            .map(|((xc, yc), dyc)| work(xc, yc, dyc, None))
            .collect()
    };
    let (dgs, dbs): (Vec<_>, Vec<_>) = partials.into_iter().unzip();
    (
        input_grad.then_some(dx),
        sum_in_order(dgs, c),
        sum_in_order(dbs, c),
    )
}

impl candle_core::CustomOp3 for LayerNormRelu {
    fn name(&self) -> &'static str {
        "dense-layer-norm-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c) = l1.shape().dims2()?;
        if l2.shape().elem_count() != c || l3.shape().elem_count() != c {
            candle_core::bail!("layer norm: x {:?}, gain {:?}", l1.shape(), l2.shape());
        }
        let y = with_float!(s1.dtype(), "layer norm", |T| storage(
            layer_norm_relu_forward::<T>(data(s1, l1)?, data(s2, l2)?, data(s3, l3)?)
        ));
        Ok((y, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        b: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        with_float!(x.dtype(), "layer norm", |T| {
            let grads = with_data::<T, _>(x, |xs| {
                with_data::<T, _>(g, |gs| {
                    with_data::<T, _>(y, |ys| {
                        with_data::<T, _>(dy, |dys| {
                            layer_norm_relu_backward(xs, gs, ys, dys, self.input_grad)
                        })
                    })
                })
            })????;
            gradient_tensors(grads, [x, g, b])
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn seeded(shape: (usize, usize), seed: u64, mean: f64, std: f64) -> Tensor {
        let dev = Device::Cpu;
        crate::model::params::seeded_randn(seed, mean, std, shape, DType::F32, &dev).unwrap()
    }

    fn rel(a: &Tensor, b: &Tensor) -> f32 {
        let scale = super::super::ops::max_abs(b).unwrap();
        super::super::ops::max_abs_diff(a, b).unwrap() / scale.max(1e-6)
    }

    /// Forward and all gradients of the one-node ops equal candle's autograd through the
    /// composition (matmul + broadcast add; layer_norm_slow + relu), f32, awkward sizes (one
    /// row, fewer rows than a chunk, several chunks with a remainder).
    #[test]
    fn one_node_layers_equal_candle_autograd_of_the_composition() {
        for (i, &n) in [1usize, 7, 3 * ROWS_PER_CHUNK + 5].iter().enumerate() {
            let (inp, out) = (13, 9);
            let s = 10 * i as u64;
            let x = Var::from_tensor(&seeded((n, inp), s, 0.0, 1.0)).unwrap();
            let w = Var::from_tensor(&seeded((out, inp), s + 1, 0.0, 0.5)).unwrap();
            let b = Var::from_tensor(&seeded((1, out), s + 2, 0.0, 0.5).flatten_all().unwrap())
                .unwrap();
            let g = Var::from_tensor(&seeded((1, out), s + 3, 1.0, 0.3).flatten_all().unwrap())
                .unwrap();
            let beta = Var::from_tensor(&seeded((1, out), s + 4, 0.0, 0.3).flatten_all().unwrap())
                .unwrap();
            let weights = seeded((n, out), s + 5, 0.0, 1.0);
            let lin = Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
            let ours = layer_norm_relu(
                &linear(&lin, x.as_tensor()).unwrap(),
                g.as_tensor(),
                beta.as_tensor(),
            )
            .unwrap();
            let reference = candle_nn::ops::layer_norm_slow(
                &x.as_tensor()
                    .matmul(&w.as_tensor().t().unwrap())
                    .unwrap()
                    .broadcast_add(b.as_tensor())
                    .unwrap(),
                g.as_tensor(),
                beta.as_tensor(),
                1e-5,
            )
            .unwrap()
            .relu()
            .unwrap();
            assert!(rel(&ours, &reference) < 1e-5, "n = {n}");
            let go = (ours * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let gr = (reference * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (name, v) in [
                ("x", &x),
                ("W", &w),
                ("b", &b),
                ("gain", &g),
                ("bias", &beta),
            ] {
                let a = go.get(v.as_tensor()).unwrap();
                let r = gr.get(v.as_tensor()).unwrap();
                assert!(rel(a, r) < 1e-4, "n = {n}, d{name}: {}", rel(a, r));
            }
        }
    }

    /// An input that tracks no gradient gets none, and the others are unchanged by that.
    #[test]
    fn untracked_input_gets_no_gradient() {
        let x = seeded((5, 4), 1, 0.0, 1.0);
        let w = Var::from_tensor(&seeded((3, 4), 2, 0.0, 1.0)).unwrap();
        let b = Var::zeros(3, DType::F32, &Device::Cpu).unwrap();
        let lin = Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
        let y = linear(&lin, &x).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(&x).is_none());
        // dW of a sum is the column sums of x, repeated for every output.
        let dw = g.get(w.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        let xs = x.sum(0).unwrap().to_vec1::<f32>().unwrap();
        for row in dw {
            for (a, b) in row.iter().zip(&xs) {
                assert!((a - b).abs() < 1e-5);
            }
        }
        let db = g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(db, vec![5.0; 3]);
    }

    /// Gradients do not depend on the thread count (fixed chunks summed in order; `gemm` splits
    /// its output, not its inner dimension), for sizes where the products run in parallel.
    #[test]
    fn gradients_do_not_depend_on_the_thread_count() {
        let n = 5 * ROWS_PER_CHUNK + 3;
        let x = Var::from_tensor(&seeded((n, 96), 7, 0.0, 1.0)).unwrap();
        let w = Var::from_tensor(&seeded((32, 96), 11, 0.0, 0.2)).unwrap();
        let lb = Var::from_tensor(&seeded((1, 32), 12, 0.0, 0.2).flatten_all().unwrap()).unwrap();
        let g = Var::from_tensor(&seeded((1, 32), 8, 1.0, 0.2).flatten_all().unwrap()).unwrap();
        let b = Var::from_tensor(&seeded((1, 32), 9, 0.0, 0.2).flatten_all().unwrap()).unwrap();
        let weights = seeded((n, 32), 10, 0.0, 1.0);
        let lin = Linear::new(w.as_tensor().clone(), Some(lb.as_tensor().clone()));
        let grads = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let h = linear(&lin, x.as_tensor()).unwrap();
                let y = layer_norm_relu(&h, g.as_tensor(), b.as_tensor()).unwrap();
                let gs = (y * &weights)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                [&x, &w, &lb, &g, &b].map(|v| {
                    let t = gs.get(v.as_tensor()).unwrap();
                    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
                })
            })
        };
        assert!(
            (n * 32 * 96) >= 1 << 18,
            "the products must take the parallel path"
        );
        assert_eq!(grads(1), grads(3));
    }
}
