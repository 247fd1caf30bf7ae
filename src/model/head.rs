//! Matching module (paper section 3.3.3): dot-product scores, a learned dustbin, dual-softmax
//! (or SuperGlue's Sinkhorn), and mutual-argmax match extraction.

use candle_core::{Result, Tensor};

use super::config::HeadKind;
use super::ops::{lean, log_softmax, offset_lse, with_cpu_slice};
use crate::kernels::lse as kernels;
use crate::types::Matches;

/// Score matrix (n, m) of final descriptors: `<f0_i, f1_j> / sqrt(d)`.
pub fn scores(desc0: &Tensor, desc1: &Tensor) -> Result<Tensor> {
    let d = desc0.dim(1)? as f64;
    (desc0 / d.sqrt())?.matmul(&desc1.t()?)?.contiguous()
}

/// Appends a dustbin row and column filled with the learned `bin` score: (n + 1, m + 1).
pub fn with_dustbin(scores: &Tensor, bin: &Tensor) -> Result<Tensor> {
    let (n, m) = scores.dims2()?;
    if lean(scores) && lean(bin) {
        // Inference: one copy into the augmented matrix.
        let b = bin.to_scalar::<f32>()?;
        let out = with_cpu_slice(scores, |s| {
            let mut out = vec![b; (n + 1) * (m + 1)];
            for (i, row) in s.chunks_exact(m.max(1)).take(n).enumerate() {
                out[i * (m + 1)..i * (m + 1) + m].copy_from_slice(row);
            }
            out
        })?;
        return Tensor::from_vec(out, (n + 1, m + 1), scores.device());
    }
    let bin = bin.reshape((1, 1))?;
    let col = bin.broadcast_as((n, 1))?;
    let row = bin.broadcast_as((1, m + 1))?;
    Tensor::cat(&[&Tensor::cat(&[scores, &col], 1)?, &row], 0)
}

/// Dual-softmax of the augmented matrix: `P_ij = logsoftmax(C_i.)_j + logsoftmax(C_.j)_i`.
pub fn dual_softmax(augmented: &Tensor) -> Result<Tensor> {
    if lean(augmented) {
        // Inference: streaming row and column log-sum-exps, one output allocation.
        let (n1, m1) = augmented.dims2()?;
        let out = with_cpu_slice(augmented, |z| {
            let r = kernels::row_lse(z, n1, m1, &vec![0.0; m1]);
            let c = kernels::col_lse(z, n1, m1, &vec![0.0; n1]);
            let neg = |v: Vec<f32>| v.into_iter().map(|x| -x).collect::<Vec<_>>();
            kernels::affine_rows_cols(z, n1, m1, 2.0, &neg(r), &neg(c))
        })?;
        return Tensor::from_vec(out, (n1, m1), augmented.device());
    }
    log_softmax(augmented, 1)? + log_softmax(augmented, 0)?
}

/// Log marginals of SuperGlue's Sinkhorn for n and m keypoints (each keypoint 1, the dustbins m
/// and n, all divided by n + m) and the log normalization `-ln(n + m)`.
fn sinkhorn_marginals(n: usize, m: usize) -> (Vec<f32>, Vec<f32>, f32) {
    let norm = -((n + m) as f64).ln();
    let mut mu = vec![norm as f32; n + 1];
    mu[n] = ((m as f64).max(1e-9).ln() + norm) as f32;
    let mut nu = vec![norm as f32; m + 1];
    nu[m] = ((n as f64).max(1e-9).ln() + norm) as f32;
    (mu, nu, norm as f32)
}

/// Log-space Sinkhorn of SuperGlue on the augmented matrix (n + 1, m + 1). The marginals are 1
/// for every keypoint, m for the dustbin row and n for the dustbin column (normalized by n + m
/// inside the iterations); the result is returned in the units where each keypoint's row or
/// column sums to 1, so `exp` of it is a (partial) assignment.
pub fn log_sinkhorn(augmented: &Tensor, iterations: usize) -> Result<Tensor> {
    let (n1, m1) = augmented.dims2()?;
    let (n, m) = (n1 - 1, m1 - 1);
    let dev = augmented.device();
    let (mu, nu, norm) = sinkhorn_marginals(n, m);
    let norm = norm as f64;
    if lean(augmented) {
        // Inference: the streaming kernel, same iterations, no temporaries of the matrix size.
        let out = with_cpu_slice(augmented, |z| {
            let (u, v, _) = kernels::log_sinkhorn_potentials(z, n1, m1, &mu, &nu, iterations, 0.0);
            let u: Vec<f32> = u.iter().map(|x| x - norm as f32).collect();
            kernels::affine_rows_cols(z, n1, m1, 1.0, &u, &v)
        })?;
        return Tensor::from_vec(out, (n1, m1), dev);
    }
    let log_mu = Tensor::from_vec(mu, (n1, 1), dev)?.to_dtype(augmented.dtype())?;
    let log_nu = Tensor::from_vec(nu, (1, m1), dev)?.to_dtype(augmented.dtype())?;
    let mut u = Tensor::zeros((n1, 1), augmented.dtype(), dev)?;
    let mut v = Tensor::zeros((1, m1), augmented.dtype(), dev)?;
    for _ in 0..iterations {
        u = (&log_mu - offset_lse(augmented, &v, 1)?)?;
        v = (&log_nu - offset_lse(augmented, &u, 0)?)?;
    }
    augmented.broadcast_add(&u)?.broadcast_add(&v)? - norm
}

/// Mutual argmax over the keypoint part of `log_assignment` (n + 1, m + 1): i and j match when
/// each is the other's best, and `exp(P_ij)` exceeds `threshold`.
pub fn mutual_matches(log_assignment: &Tensor, threshold: f32) -> Result<Matches> {
    let (n1, m1) = log_assignment.dims2()?;
    let (n, m) = (n1 - 1, m1 - 1);
    if n == 0 || m == 0 {
        return Ok(Matches::empty(n, m));
    }
    let inner = log_assignment
        .narrow(0, 0, n)?
        .narrow(1, 0, m)?
        .contiguous()?;
    let max0: Vec<f32> = inner.max(1)?.to_vec1()?;
    let idx0: Vec<u32> = inner.argmax(1)?.to_vec1()?;
    let idx1: Vec<u32> = inner.argmax(0)?.to_vec1()?;
    Ok(mutual_from_argmax(&max0, &idx0, &idx1, threshold))
}

/// The mutual check on precomputed row maxima (`max0`, log-probabilities), row argmax `idx0`
/// and column argmax `idx1`.
pub fn mutual_from_argmax(max0: &[f32], idx0: &[u32], idx1: &[u32], threshold: f32) -> Matches {
    let mut out = Matches::empty(idx0.len(), idx1.len());
    for (i, &j) in idx0.iter().enumerate() {
        let j = j as usize;
        let conf = max0[i].exp();
        if idx1[j] as usize == i && conf > threshold && conf.is_finite() {
            out.insert(i, j, conf);
        }
    }
    out
}

/// Rows of the score matrix computed at a time by [`stream_matches`].
const STREAM_ROWS: usize = 256;

/// Score rows `[i0, i0 + b)` of final descriptors, as a CPU vector `b x m`.
fn score_rows(md0: &Tensor, md1t: &Tensor, i0: usize, b: usize, scale: f64) -> Result<Vec<f32>> {
    (md0.narrow(0, i0, b)? * scale)?
        .matmul(md1t)?
        .flatten_all()?
        .to_vec1::<f32>()
}

/// `log(exp(a) + exp(b))`, exact for infinities.
fn log_add_exp(a: f32, b: f32) -> f32 {
    let m = a.max(b);
    if m == f32::NEG_INFINITY {
        return m;
    }
    m + ((a - m).exp() + (b - m).exp()).ln()
}

/// Entries of the augmented Sinkhorn matrix that [`stream_matches`] keeps in f32 (128 MB, about
/// 5800 x 5800 keypoints). A larger matrix is kept in f16 with each row shifted by its maximum:
/// the log-assignment `z_ij + u_i + v_j` does not change when a row is shifted (its potential
/// `u_i` absorbs the shift), the entries that decide the matches are then those near 0, and
/// f16's relative error (2^-11) is an absolute error below 5e-4 for entries above -1.
pub const SINKHORN_F32_ENTRIES: usize = 1 << 25;

/// Inference's Sinkhorn stops once an iteration moves no column potential by more than this
/// (log units: the change of a column's potential is the log-ratio of its sum to its marginal,
/// so every column is then within 1 % of its marginal); the configured iterations are then a
/// maximum.
/// Training keeps its fixed unrolled count. Measured on `clustergnn-sift` (docs/speed.md): on 80
/// warped pairs the same 42540 matches as 100 iterations, scores within 0.007, after 47
/// iterations on average.
pub const SINKHORN_TOLERANCE: f32 = 1e-2;

/// Row argmax of `a z_ij + col_j` (j < m) and column argmax of `a z_ij + row_i` (i < n) over the
/// row blocks that `block(i0, rows)` produces (`rows x m`, row-major), with the row maxima
/// returned as log-assignment values (`row_i` added).
fn argmaxes(
    n: usize,
    m: usize,
    a: f32,
    row: &[f32],
    col: &[f32],
    block: &mut dyn FnMut(usize, usize) -> Result<Vec<f32>>,
) -> Result<(Vec<f32>, Vec<u32>, Vec<u32>)> {
    let mut max0 = vec![f32::NEG_INFINITY; n];
    let mut idx0 = vec![0u32; n];
    let mut max1 = vec![f32::NEG_INFINITY; m];
    let mut idx1 = vec![0u32; m];
    for i0 in (0..n).step_by(STREAM_ROWS) {
        let b = STREAM_ROWS.min(n - i0);
        let z = block(i0, b)?;
        for (r, zr) in z.chunks_exact(m).enumerate() {
            let i = i0 + r;
            for (j, &x) in zr.iter().enumerate() {
                let v = a * x;
                let rv = v + col[j];
                if rv > max0[i] {
                    (max0[i], idx0[i]) = (rv, j as u32);
                }
                let cv = v + row[i];
                if cv > max1[j] {
                    (max1[j], idx1[j]) = (cv, i as u32);
                }
            }
        }
    }
    for (mx, r) in max0.iter_mut().zip(row) {
        *mx += r;
    }
    Ok((max0, idx0, idx1))
}

/// Sinkhorn's row and column argmaxes with the augmented matrix `[[z, bin], [bin, bin]]` kept in
/// `T`; `shift` subtracts each row's maximum before storing (see [`SINKHORN_F32_ENTRIES`]).
fn sinkhorn_argmaxes<T: kernels::Entry>(
    score_block: &dyn Fn(usize, usize) -> Result<Vec<f32>>,
    n: usize,
    m: usize,
    bin: f32,
    (iterations, tolerance): (usize, f32),
    shift: bool,
    store: impl Fn(f32) -> T,
) -> Result<(Vec<f32>, Vec<u32>, Vec<u32>)> {
    let (n1, m1) = (n + 1, m + 1);
    // The network's freed buffers go back to the system before the matrix is allocated.
    crate::alloc::release_free_memory();
    let mut z: Vec<T> = Vec::with_capacity(n1 * m1);
    for i0 in (0..n).step_by(STREAM_ROWS) {
        let b = STREAM_ROWS.min(n - i0);
        let s = score_block(i0, b)?;
        for sr in s.chunks_exact(m) {
            let off = if shift {
                sr.iter().copied().fold(bin, f32::max)
            } else {
                0.0
            };
            z.extend(sr.iter().map(|&x| store(x - off)));
            z.push(store(bin - off));
        }
    }
    let off = if shift { bin } else { 0.0 };
    z.extend((0..m1).map(|_| store(bin - off)));
    let (mu, nu, norm) = sinkhorn_marginals(n, m);
    let (u, v, _) = kernels::log_sinkhorn_potentials(&z, n1, m1, &mu, &nu, iterations, tolerance);
    let u: Vec<f32> = u[..n].iter().map(|x| x - norm).collect();
    let mut buf = vec![0f32; m];
    argmaxes(n, m, 1.0, &u, &v[..m], &mut |i0, b| {
        let mut out = Vec::with_capacity(b * m);
        for r in i0..i0 + b {
            out.extend_from_slice(T::as_f32(&z[r * m1..r * m1 + m], &mut buf));
        }
        Ok(out)
    })
}

/// Inference without the log-assignment matrix: the matches that [`mutual_matches`] finds on the
/// output of [`with_dustbin`] + [`dual_softmax`] or [`log_sinkhorn`], from the final descriptors
/// `md0` (n, d) and `md1` (m, d) and the dustbin score `bin`.
///
/// Dual-softmax needs only the row and column log-sum-exps of the augmented matrix: they are
/// accumulated over blocks of score rows, and a second pass over the recomputed blocks takes the
/// row and column argmax of `2 z_ij - r_i - c_j`, so memory is O((n + m) x block) and the cost
/// is two n x m x d products. Sinkhorn iterates over the whole matrix, so it keeps one copy of
/// it, filled block by block: f32 up to [`SINKHORN_F32_ENTRIES`], f16 beyond.
pub fn stream_matches(
    md0: &Tensor,
    md1: &Tensor,
    bin: f32,
    head: HeadKind,
    threshold: f32,
) -> Result<Matches> {
    let budget = (SINKHORN_F32_ENTRIES, SINKHORN_TOLERANCE);
    stream_matches_within(md0, md1, bin, head, threshold, budget)
}

/// [`stream_matches`] with the f32 budget of Sinkhorn's matrix (entries) and its stopping
/// tolerance given (0: every iteration).
pub(crate) fn stream_matches_within(
    md0: &Tensor,
    md1: &Tensor,
    bin: f32,
    head: HeadKind,
    threshold: f32,
    (f32_entries, tolerance): (usize, f32),
) -> Result<Matches> {
    let (n, d) = md0.dims2()?;
    let m = md1.dim(0)?;
    if n == 0 || m == 0 {
        return Ok(Matches::empty(n, m));
    }
    let scale = 1.0 / (d as f64).sqrt();
    let md1t = md1.t()?.contiguous()?;
    let score_block = |i0: usize, b: usize| score_rows(md0, &md1t, i0, b, scale);
    let (max0, idx0, idx1) = match head {
        HeadKind::DualSoftmax => {
            let mut r = vec![0f32; n];
            let mut c = vec![f32::NEG_INFINITY; m];
            let (no_col_offset, no_row_offset) = (vec![0.0; m], vec![0.0; STREAM_ROWS]);
            for i0 in (0..n).step_by(STREAM_ROWS) {
                let b = STREAM_ROWS.min(n - i0);
                let z = score_block(i0, b)?;
                for (ri, l) in
                    r[i0..i0 + b]
                        .iter_mut()
                        .zip(kernels::row_lse(&z, b, m, &no_col_offset))
                {
                    *ri = log_add_exp(l, bin);
                }
                for (cj, l) in c
                    .iter_mut()
                    .zip(kernels::col_lse(&z, b, m, &no_row_offset[..b]))
                {
                    *cj = log_add_exp(*cj, l);
                }
            }
            // The dustbin row adds `bin` to every column's sum.
            let neg_r: Vec<f32> = r.iter().map(|x| -x).collect();
            let neg_c: Vec<f32> = c.iter().map(|x| -log_add_exp(*x, bin)).collect();
            argmaxes(n, m, 2.0, &neg_r, &neg_c, &mut |i0, b| score_block(i0, b))?
        }
        HeadKind::Sinkhorn { iterations } if (n + 1) * (m + 1) <= f32_entries => sinkhorn_argmaxes(
            &score_block,
            n,
            m,
            bin,
            (iterations, tolerance),
            false,
            |x| x,
        )?,
        HeadKind::Sinkhorn { iterations } => sinkhorn_argmaxes(
            &score_block,
            n,
            m,
            bin,
            (iterations, tolerance),
            true,
            half::f16::from_f32,
        )?,
    };
    Ok(mutual_from_argmax(&max0, &idx0, &idx1, threshold))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::max_abs_diff;
    use crate::model::params::seeded_randn;
    use candle_core::{DType, Device};

    #[test]
    fn mutual_check_on_hand_built_scores() {
        // Row 0 and column 1 prefer each other; row 1 prefers column 1 but column 1 prefers
        // row 0 (not mutual); row 2 and column 0 are mutual but below the threshold.
        let p = [
            [0.1f32, 0.8, 0.05, 0.05],
            [0.05, 0.6, 0.1, 0.25],
            [0.15, 0.05, 0.7, 0.1],
            [0.1, 0.1, 0.1, 0.0],
        ];
        let dev = Device::Cpu;
        let t = Tensor::new(&p, &dev).unwrap().log().unwrap();
        let m = mutual_matches(&t, 0.2).unwrap();
        // The tensor path (a tracked variable) agrees with the inference path.
        let var = candle_core::Var::from_tensor(&t).unwrap();
        assert_eq!(mutual_matches(var.as_tensor(), 0.2).unwrap(), m);
        assert_eq!(m.matches0, vec![Some(1), None, Some(2)]);
        assert_eq!(m.matches1, vec![None, Some(0), Some(2)]);
        assert!((m.scores0[0] - 0.8).abs() < 1e-6);
        let strict = mutual_matches(&t, 0.75).unwrap();
        assert_eq!(strict.pairs().len(), 1);
    }

    #[test]
    fn dual_softmax_rows_are_log_probabilities() {
        let dev = Device::Cpu;
        let s = seeded_randn(1, 0.0, 2.0, (5, 7), DType::F32, &dev).unwrap();
        let bin = Tensor::new(1.0f32, &dev).unwrap();
        let aug = with_dustbin(&s, &bin).unwrap();
        assert_eq!(aug.dims(), &[6, 8]);
        let row = log_softmax(&aug, 1).unwrap().exp().unwrap().sum(1).unwrap();
        for v in row.to_vec1::<f32>().unwrap() {
            assert!((v - 1.0).abs() < 1e-5);
        }
        let p = dual_softmax(&aug).unwrap().exp().unwrap();
        // The product of two probabilities is a probability and each row sums to at most 1.
        for r in p.to_vec2::<f32>().unwrap() {
            assert!(r.iter().all(|&x| (0.0..=1.0).contains(&x)));
            assert!(r.iter().sum::<f32>() <= 1.0 + 1e-5);
        }
    }

    #[test]
    fn sinkhorn_gradient_through_the_offset_lse_op_equals_autograd_of_the_formula() {
        use crate::model::ops::log_sum_exp_keepdim;
        let dev = Device::Cpu;
        let (n1, m1) = (38, 51);
        let z = candle_core::Var::from_tensor(
            &(seeded_randn(2, 0.0, 1.0, (n1, m1), DType::F32, &dev).unwrap() * 2.0).unwrap(),
        )
        .unwrap();
        let w = seeded_randn(3, 0.0, 1.0, (n1, m1), DType::F32, &dev).unwrap();
        let grad_of = |la: Tensor| {
            let g = (la.clone() * &w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            (la, g.get(z.as_tensor()).unwrap().clone())
        };
        let (fast, g_fast) = grad_of(log_sinkhorn(z.as_tensor(), 15).unwrap());
        // The same iterations written with tensor operations only.
        let (n, m) = (n1 - 1, m1 - 1);
        let (mu, nu, norm) = sinkhorn_marginals(n, m);
        let log_mu = Tensor::from_vec(mu, (n1, 1), &dev).unwrap();
        let log_nu = Tensor::from_vec(nu, (1, m1), &dev).unwrap();
        let zt = z.as_tensor();
        let mut u = Tensor::zeros((n1, 1), DType::F32, &dev).unwrap();
        let mut v = Tensor::zeros((1, m1), DType::F32, &dev).unwrap();
        for _ in 0..15 {
            let lse = log_sum_exp_keepdim(&zt.broadcast_add(&v).unwrap(), 1).unwrap();
            u = (&log_mu - lse).unwrap();
            let lse = log_sum_exp_keepdim(&zt.broadcast_add(&u).unwrap(), 0).unwrap();
            v = (&log_nu - lse).unwrap();
        }
        let reference =
            (zt.broadcast_add(&u).unwrap().broadcast_add(&v).unwrap() - norm as f64).unwrap();
        let (slow, g_slow) = grad_of(reference);
        assert!(max_abs_diff(&fast, &slow).unwrap() < 1e-4);
        let scale = crate::model::ops::max_abs(&g_slow).unwrap();
        let d = max_abs_diff(&g_fast, &g_slow).unwrap();
        assert!(scale > 1e-3 && d < 1e-3 * scale, "{d} of {scale}");
    }

    #[test]
    fn streamed_matches_equal_those_of_the_log_assignment_matrix() {
        let dev = Device::Cpu;
        let d = 16;
        // Sizes around the row block (256), including single keypoints.
        for (n, m) in [(1, 1), (1, 9), (7, 1), (300, 333), (520, 260)] {
            // Image 1 holds noisy copies of some of image 0's descriptors, so there are
            // confident matches as well as ambiguous ones.
            let md0 = (seeded_randn(4, 0.0, 1.0, (n, d), DType::F32, &dev).unwrap() * 3.0).unwrap();
            let copies = n.min(m) / 2;
            let noise = seeded_randn(5, 0.0, 0.3, (m, d), DType::F32, &dev).unwrap();
            let mut rows = vec![];
            if copies > 0 {
                rows.push(md0.narrow(0, n - copies, copies).unwrap());
            }
            if m > copies {
                rows.push(
                    (seeded_randn(6, 0.0, 1.0, (m - copies, d), DType::F32, &dev).unwrap() * 3.0)
                        .unwrap(),
                );
            }
            let md1 = (Tensor::cat(&rows, 0).unwrap() + noise).unwrap();
            let bin = Tensor::new(0.5f32, &dev).unwrap();
            let aug = with_dustbin(&scores(&md0, &md1).unwrap(), &bin).unwrap();
            for head in [HeadKind::DualSoftmax, HeadKind::Sinkhorn { iterations: 20 }] {
                let la = match head {
                    HeadKind::DualSoftmax => dual_softmax(&aug).unwrap(),
                    HeadKind::Sinkhorn { iterations } => log_sinkhorn(&aug, iterations).unwrap(),
                };
                for threshold in [0.0, 0.2] {
                    let want = mutual_matches(&la, threshold).unwrap();
                    // Every iteration, as the matrix's Sinkhorn.
                    let all = (SINKHORN_F32_ENTRIES, 0.0);
                    let got = stream_matches_within(&md0, &md1, 0.5, head, threshold, all).unwrap();
                    assert_eq!(got.matches0, want.matches0, "{n}x{m} {head:?} {threshold}");
                    assert_eq!(got.matches1, want.matches1, "{n}x{m} {head:?} {threshold}");
                    for (a, b) in got.scores0.iter().zip(&want.scores0) {
                        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
                    }
                    if copies > 2 && threshold > 0.0 {
                        assert!(got.len() >= copies / 2, "{} matches", got.len());
                    }
                    // Inference's early stop: scores near those of every iteration, and the
                    // same matches away from the threshold.
                    let early = stream_matches(&md0, &md1, 0.5, head, threshold).unwrap();
                    for i in 0..n {
                        let (a, b) = (early.scores0[i], want.scores0[i]);
                        assert!((a - b).abs() < 0.02, "{n}x{m} {head:?}: {a} vs {b}");
                        if (b - threshold).abs() > 0.05 {
                            assert_eq!(early.matches0[i], want.matches0[i], "{n}x{m} {head:?}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn sinkhorn_on_the_half_precision_matrix_finds_the_same_matches() {
        // The f16 matrix (with its rows shifted) of a large pair, forced here by a zero f32
        // budget, against the f32 log-assignment matrix, on seeded inputs.
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let dev = Device::Cpu;
        let (n, m, d) = (400, 300, 32);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut normal = |rows: usize, sd: f32| {
            let v: Vec<f32> = (0..rows * d)
                .map(|_| Normal::new(0.0, sd).unwrap().sample(&mut rng))
                .collect();
            Tensor::from_vec(v, (rows, d), &dev).unwrap()
        };
        let md0 = normal(n, 3.0);
        let md1 = Tensor::cat(&[md0.narrow(0, 0, 200).unwrap(), normal(m - 200, 3.0)], 0).unwrap();
        let md1 = (md1 + normal(m, 0.5)).unwrap();
        let bin = Tensor::new(1.0f32, &dev).unwrap();
        let la = log_sinkhorn(
            &with_dustbin(&scores(&md0, &md1).unwrap(), &bin).unwrap(),
            50,
        )
        .unwrap();
        let head = HeadKind::Sinkhorn { iterations: 50 };
        // Every mutual pair, with its confidence.
        let want = mutual_matches(&la, 0.0).unwrap();
        let got = stream_matches_within(&md0, &md1, 1.0, head, 0.0, (0, 0.0)).unwrap();
        assert!(want.len() > 150, "{} matches", want.len());
        assert_eq!(got.matches0, want.matches0);
        assert_eq!(got.matches1, want.matches1);
        let worst = got
            .scores0
            .iter()
            .zip(&want.scores0)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst < 2e-3, "confidence off by {worst}");
        assert!(worst > 0.0, "the f16 path was not taken");
        // At a threshold, only pairs whose confidence is that close to it may differ.
        let (t, want_t) = (0.2, mutual_matches(&la, 0.2).unwrap());
        let got_t = stream_matches_within(&md0, &md1, 1.0, head, t, (0, 0.0)).unwrap();
        for i in 0..n {
            if got_t.matches0[i] != want_t.matches0[i] {
                let c = want.scores0[i];
                assert!(
                    (c - t).abs() < 2e-3,
                    "keypoint {i}: confidence {c} vs threshold {t}"
                );
            }
        }
    }

    #[test]
    fn streaming_dual_softmax_and_dustbin_equal_the_tensor_ones() {
        let dev = Device::Cpu;
        let s = seeded_randn(7, 0.0, 2.0, (45, 700), DType::F32, &dev).unwrap();
        let bin = Tensor::new(0.7f32, &dev).unwrap();
        let sv = candle_core::Var::from_tensor(&s).unwrap();
        let aug_fast = with_dustbin(&s, &bin).unwrap();
        let aug_slow = with_dustbin(sv.as_tensor(), &bin).unwrap();
        assert_eq!(max_abs_diff(&aug_fast, &aug_slow).unwrap(), 0.0);
        let fast = dual_softmax(&aug_fast).unwrap();
        let slow = dual_softmax(&aug_slow).unwrap();
        let d = max_abs_diff(&fast, &slow).unwrap();
        assert!(d < 1e-4, "{d}");
    }

    #[test]
    fn streaming_sinkhorn_equals_the_tensor_one() {
        let dev = Device::Cpu;
        let s = seeded_randn(8, 0.0, 2.0, (37, 1100), DType::F32, &dev).unwrap();
        let aug = with_dustbin(&s, &Tensor::new(0.3f32, &dev).unwrap()).unwrap();
        let fast = log_sinkhorn(&aug, 20).unwrap();
        // A variable takes the differentiable tensor path.
        let var = candle_core::Var::from_tensor(&aug).unwrap();
        let slow = log_sinkhorn(var.as_tensor(), 20).unwrap();
        let d = max_abs_diff(&fast, &slow).unwrap();
        assert!(d < 1e-3, "{d}");
    }

    #[test]
    fn sinkhorn_meets_its_marginals() {
        let dev = Device::Cpu;
        let (n, m) = (6, 9);
        let s = seeded_randn(9, 0.0, 1.0, (n, m), DType::F32, &dev).unwrap();
        let aug = with_dustbin(&s, &Tensor::new(0.5f32, &dev).unwrap()).unwrap();
        let p = log_sinkhorn(&aug, 200).unwrap().exp().unwrap();
        let rows: Vec<f32> = p.sum(1).unwrap().to_vec1().unwrap();
        let cols: Vec<f32> = p.sum(0).unwrap().to_vec1().unwrap();
        for r in &rows[..n] {
            assert!((r - 1.0).abs() < 1e-3, "row {r}");
        }
        assert!((rows[n] - m as f32).abs() < 1e-2, "dustbin row {}", rows[n]);
        for c in &cols[..m] {
            assert!((c - 1.0).abs() < 1e-4, "col {c}");
        }
        assert!((cols[m] - n as f32).abs() < 1e-3);
    }
}
