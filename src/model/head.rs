//! Matching module (paper section 3.3.3): dot-product scores, a learned dustbin, dual-softmax
//! (or SuperGlue's Sinkhorn), and mutual-argmax match extraction.

use candle_core::{Result, Tensor};

use super::fused;
use super::ops::{lean, log_softmax, log_sum_exp_keepdim, with_cpu_slice};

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
            let r = fused::row_lse(z, n1, m1, &vec![0.0; m1]);
            let c = fused::col_lse(z, n1, m1, &vec![0.0; n1]);
            let neg = |v: Vec<f32>| v.into_iter().map(|x| -x).collect::<Vec<_>>();
            fused::affine_rows_cols(z, n1, m1, 2.0, &neg(r), &neg(c))
        })?;
        return Tensor::from_vec(out, (n1, m1), augmented.device());
    }
    log_softmax(augmented, 1)? + log_softmax(augmented, 0)?
}

/// Log-space Sinkhorn of SuperGlue on the augmented matrix (n + 1, m + 1). The marginals are 1
/// for every keypoint, m for the dustbin row and n for the dustbin column (normalized by n + m
/// inside the iterations); the result is returned in the units where each keypoint's row or
/// column sums to 1, so `exp` of it is a (partial) assignment.
pub fn log_sinkhorn(augmented: &Tensor, iterations: usize) -> Result<Tensor> {
    let (n1, m1) = augmented.dims2()?;
    let (n, m) = (n1 - 1, m1 - 1);
    let dev = augmented.device();
    let norm = -((n + m) as f64).ln();
    let mut mu = vec![norm as f32; n1];
    mu[n] = ((m as f64).max(1e-9).ln() + norm) as f32;
    let mut nu = vec![norm as f32; m1];
    nu[m] = ((n as f64).max(1e-9).ln() + norm) as f32;
    if lean(augmented) {
        // Inference: the streaming kernel, same iterations, no temporaries of the matrix size.
        let out = with_cpu_slice(augmented, |z| {
            let (u, v) = fused::log_sinkhorn_potentials(z, n1, m1, &mu, &nu, iterations);
            let u: Vec<f32> = u.iter().map(|x| x - norm as f32).collect();
            fused::affine_rows_cols(z, n1, m1, 1.0, &u, &v)
        })?;
        return Tensor::from_vec(out, (n1, m1), dev);
    }
    let log_mu = Tensor::from_vec(mu, (n1, 1), dev)?.to_dtype(augmented.dtype())?;
    let log_nu = Tensor::from_vec(nu, (1, m1), dev)?.to_dtype(augmented.dtype())?;
    let mut u = Tensor::zeros((n1, 1), augmented.dtype(), dev)?;
    let mut v = Tensor::zeros((1, m1), augmented.dtype(), dev)?;
    for _ in 0..iterations {
        u = (&log_mu - log_sum_exp_keepdim(&augmented.broadcast_add(&v)?, 1)?)?;
        v = (&log_nu - log_sum_exp_keepdim(&augmented.broadcast_add(&u)?, 0)?)?;
    }
    augmented.broadcast_add(&u)?.broadcast_add(&v)? - norm
}

/// Matches extracted from a log-assignment matrix, from both images' sides.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Matches {
    /// For each keypoint of image 0, its match in image 1.
    pub matches0: Vec<Option<usize>>,
    /// Confidence of each image-0 keypoint's match (0 where unmatched).
    pub scores0: Vec<f32>,
    /// For each keypoint of image 1, its match in image 0.
    pub matches1: Vec<Option<usize>>,
    /// Confidence of each image-1 keypoint's match (0 where unmatched).
    pub scores1: Vec<f32>,
}

impl Matches {
    /// No matches between `n` and `m` keypoints.
    pub fn empty(n: usize, m: usize) -> Self {
        Self {
            matches0: vec![None; n],
            scores0: vec![0.0; n],
            matches1: vec![None; m],
            scores1: vec![0.0; m],
        }
    }

    /// The matches as (index in image 0, index in image 1, confidence).
    pub fn pairs(&self) -> Vec<(usize, usize, f32)> {
        self.matches0
            .iter()
            .enumerate()
            .filter_map(|(i, m)| m.map(|j| (i, j, self.scores0[i])))
            .collect()
    }

    /// Number of matches.
    pub fn len(&self) -> usize {
        self.matches0.iter().filter(|m| m.is_some()).count()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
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
            out.matches0[i] = Some(j);
            out.scores0[i] = conf;
            out.matches1[j] = Some(i);
            out.scores1[j] = conf;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ops::max_abs_diff;
    use candle_core::Device;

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
        let s = Tensor::randn(0f32, 2., (5, 7), &dev).unwrap();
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
    fn streaming_dual_softmax_and_dustbin_equal_the_tensor_ones() {
        let dev = Device::Cpu;
        let s = Tensor::randn(0f32, 2., (45, 700), &dev).unwrap();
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
        let s = Tensor::randn(0f32, 2., (37, 1100), &dev).unwrap();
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
        let s = Tensor::randn(0f32, 1., (n, m), &dev).unwrap();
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
