//! The matching heads' reductions on a row-major (n1 x m1) matrix: row and column
//! log-sum-exps with offsets, log-domain Sinkhorn, and their backward; rows in parallel, no
//! matrix-size temporary.

use rayon::prelude::*;

use super::{exp_inplace, exp_shift_sum, exp_shift_sum_generic, fast_exp, max_of};

/// An element of a matrix that the log-sum-exp reductions read: `f32`, or `f16` where a large
/// matrix is kept at half the memory (the reductions still compute in f32).
pub trait Entry: Copy + Send + Sync {
    /// `src` as f32: `src` itself for f32, otherwise converted into `buf` (same length).
    fn as_f32<'a>(src: &'a [Self], buf: &'a mut [f32]) -> &'a [f32];
}

impl Entry for f32 {
    #[inline]
    fn as_f32<'a>(src: &'a [f32], _buf: &'a mut [f32]) -> &'a [f32] {
        src
    }
}

impl Entry for half::f16 {
    #[inline]
    fn as_f32<'a>(src: &'a [half::f16], buf: &'a mut [f32]) -> &'a [f32] {
        use half::slice::HalfFloatSliceExt;
        // F16C conversion where the CPU has it (detected at run time by `half`).
        src.convert_to_f32_slice(&mut buf[..src.len()]);
        &buf[..src.len()]
    }
}

/// Row log-sum-exps of a row-major (n1 x m1) matrix `z` with a per-column offset:
/// `lse_j(z_ij + col_offset_j)` for each row i. Rows in parallel, no matrix-size temporary.
pub fn row_lse<T: Entry>(z: &[T], n1: usize, m1: usize, col_offset: &[f32]) -> Vec<f32> {
    assert!(z.len() >= n1 * m1 && col_offset.len() == m1);
    let mut out = vec![0f32; n1];
    out.par_iter_mut().enumerate().for_each_init(
        || (vec![0f32; m1], vec![0f32; m1]),
        |(tmp, buf), (i, o)| {
            let row = T::as_f32(&z[i * m1..(i + 1) * m1], buf);
            for ((t, &a), &b) in tmp.iter_mut().zip(row).zip(col_offset) {
                *t = a + b;
            }
            let mx = max_of(tmp);
            *o = mx + exp_shift_sum(tmp, mx).ln();
        },
    );
    out
}

/// Column log-sum-exps of a row-major (n1 x m1) matrix `z` with a per-row offset:
/// `lse_i(z_ij + row_offset_i)` for each column j. Blocks of columns in parallel.
pub fn col_lse<T: Entry>(z: &[T], n1: usize, m1: usize, row_offset: &[f32]) -> Vec<f32> {
    assert!(z.len() >= n1 * m1 && row_offset.len() == n1);
    const COLS: usize = 512;
    let mut out = vec![0f32; m1];
    out.par_chunks_mut(COLS).enumerate().for_each(|(b, ob)| {
        let j0 = b * COLS;
        let w = ob.len();
        let mut buf = vec![0f32; w];
        let mut mx = vec![f32::NEG_INFINITY; w];
        for (i, &ui) in row_offset.iter().enumerate() {
            let row = T::as_f32(&z[i * m1 + j0..i * m1 + j0 + w], &mut buf);
            for (m, &a) in mx.iter_mut().zip(row) {
                *m = m.max(a + ui);
            }
        }
        let mut sum = vec![0f32; w];
        let mut tmp = vec![0f32; w];
        for (i, &ui) in row_offset.iter().enumerate() {
            let row = T::as_f32(&z[i * m1 + j0..i * m1 + j0 + w], &mut buf);
            for ((t, &a), &m) in tmp.iter_mut().zip(row).zip(&mx) {
                *t = a + ui - m;
            }
            exp_inplace(&mut tmp);
            for (s, &t) in sum.iter_mut().zip(&tmp) {
                *s += t;
            }
        }
        for (k, o) in ob.iter_mut().enumerate() {
            *o = mx[k] + sum[k].ln();
        }
    });
    out
}

/// Column sums in this range are accepted by [`sinkhorn_sweep`]; outside it (a shift far from
/// the true maximum: overflow, or underflow of the terms that matter) the exact two-pass
/// reduction is redone.
const SHIFTED_SUM_RANGE: std::ops::Range<f32> = 1e-20..1e20;

/// Rows per work item of [`sinkhorn_sweep`].
const SWEEP_ROWS: usize = 64;

/// One Sinkhorn iteration in a single read of the matrix. Each row is read once: its exact
/// log-sum-exp with `v` gives `u_i` (kept in cache), and the same row then adds
/// `exp(z_ij + u_i - shift_j)` to the column sums, with `shift` the previous iteration's column
/// log-sum-exps. Returns (u, column log-sum-exps); columns whose sum leaves
/// [`SHIFTED_SUM_RANGE`] are reduced exactly by [`col_lse`].
fn sinkhorn_sweep<T: Entry>(
    z: &[T],
    n1: usize,
    m1: usize,
    log_mu: &[f32],
    v: &[f32],
    shift: &[f32],
) -> (Vec<f32>, Vec<f32>) {
    let mut u = vec![0f32; n1];
    // Per work item: its rows' u and its partial column sums.
    let partial: Vec<Vec<f32>> = u
        .par_chunks_mut(SWEEP_ROWS)
        .enumerate()
        .map(|(c, uc)| {
            let (mut buf, mut tmp, mut sum) = (vec![0f32; m1], vec![0f32; m1], vec![0f32; m1]);
            for (r, ui) in uc.iter_mut().enumerate() {
                let i = c * SWEEP_ROWS + r;
                let row = T::as_f32(&z[i * m1..(i + 1) * m1], &mut buf);
                *ui = sweep_row(row, v, shift, log_mu[i], &mut tmp, &mut sum);
            }
            sum
        })
        .collect();
    let mut sum = vec![0f32; m1];
    for p in &partial {
        for (s, &x) in sum.iter_mut().zip(p) {
            *s += x;
        }
    }
    let lse = if sum.iter().all(|s| SHIFTED_SUM_RANGE.contains(s)) {
        sum.iter().zip(shift).map(|(s, c)| c + s.ln()).collect()
    } else {
        col_lse(z, n1, m1, &u)
    };
    (u, lse)
}

dispatched! {
    /// One row of [`sinkhorn_sweep`]: returns `u = log_mu - lse_j(row_j + v_j)` and adds
    /// `exp(row_j + u - shift_j)` to `sum`. Dispatches to AVX-512 or AVX2 code at run time.
    fn sweep_row / sweep_row_generic(
        row: &[f32],
        v: &[f32],
        shift: &[f32],
        mu: f32,
        tmp: &mut [f32],
        sum: &mut [f32],
    ) -> f32 {
        for ((t, &a), &b) in tmp.iter_mut().zip(row).zip(v) {
            *t = a + b;
        }
        let mx = max_of(tmp);
        let u = mu - (mx + exp_shift_sum_generic(tmp, mx).ln());
        for ((s, &a), &c) in sum.iter_mut().zip(row).zip(shift) {
            *s += fast_exp(a + u - c);
        }
        u
    }
}

/// Log-space Sinkhorn on a row-major (n1 x m1) matrix `z` with log-marginals `log_mu` (n1) and
/// `log_nu` (m1): returns the potentials (u, v) after at most `iterations` row-then-column
/// updates, `u_i = log_mu_i - lse_j(z_ij + v_j)`, `v_j = log_nu_j - lse_i(z_ij + u_i)`, and the
/// number of iterations run.
///
/// It stops early once an iteration changes no column potential by more than `tolerance`: the
/// change of `v_j` is the log-ratio of column j's sum to its marginal before the update, so
/// the columns were then within a factor `exp(tolerance)` of their marginals, and a `v` that no
/// longer moves gives the same `u` again (the fixed point). A `tolerance` of 0 runs every
/// iteration (training's fixed unrolled count).
///
/// The first iteration reduces rows and columns exactly ([`row_lse`], [`col_lse`]); the others
/// read the matrix once each ([`sinkhorn_sweep`]).
pub fn log_sinkhorn_potentials<T: Entry>(
    z: &[T],
    n1: usize,
    m1: usize,
    log_mu: &[f32],
    log_nu: &[f32],
    iterations: usize,
    tolerance: f32,
) -> (Vec<f32>, Vec<f32>, usize) {
    assert!(z.len() >= n1 * m1 && log_mu.len() == n1 && log_nu.len() == m1);
    let mut u = vec![0f32; n1];
    let mut v = vec![0f32; m1];
    let mut col_prev: Option<Vec<f32>> = None;
    for it in 0..iterations {
        let cl = match &col_prev {
            None => {
                for (ui, (mu, l)) in u.iter_mut().zip(log_mu.iter().zip(row_lse(z, n1, m1, &v))) {
                    *ui = mu - l;
                }
                col_lse(z, n1, m1, &u)
            }
            Some(shift) => {
                let (nu_, cl) = sinkhorn_sweep(z, n1, m1, log_mu, &v, shift);
                u = nu_;
                cl
            }
        };
        let mut change = 0f32;
        for (vj, (nu, l)) in v.iter_mut().zip(log_nu.iter().zip(&cl)) {
            let new = nu - l;
            change = change.max((new - *vj).abs());
            *vj = new;
        }
        col_prev = Some(cl);
        // The first iteration moves v from 0 and is never the last but by count.
        if it > 0 && change < tolerance {
            return (u, v, it + 1);
        }
    }
    (u, v, iterations)
}

/// `out_ij = a z_ij + r_i + c_j` in one pass (rows in parallel).
pub fn affine_rows_cols(z: &[f32], n1: usize, m1: usize, a: f32, r: &[f32], c: &[f32]) -> Vec<f32> {
    let mut out = vec![0f32; n1 * m1];
    out.par_chunks_mut(m1.max(1))
        .enumerate()
        .for_each(|(i, row)| {
            let zi = &z[i * m1..(i + 1) * m1];
            for ((o, &x), &cj) in row.iter_mut().zip(zi).zip(c) {
                *o = a * x + r[i] + cj;
            }
        });
    out
}

/// Backward of [`row_lse`] (`rows`) or [`col_lse`]: with `y` the log-sum-exps and `g` their
/// gradient, `dz_ij = g_k exp(z_ij + off_l - y_k)` (k the reduced index's complement, l the
/// offset's), and the offset's gradient is `dz` summed along the reduced dimension.
pub fn lse_backward(
    z: &[f32],
    n: usize,
    m: usize,
    off: &[f32],
    y: &[f32],
    g: &[f32],
    rows: bool,
) -> (Vec<f32>, Vec<f32>) {
    assert!(z.len() >= n * m);
    let mut dz = vec![0f32; n * m];
    dz.par_chunks_mut(m.max(1))
        .enumerate()
        .for_each(|(i, out)| {
            let zi = &z[i * m..(i + 1) * m];
            if rows {
                for ((o, &x), &c) in out.iter_mut().zip(zi).zip(off) {
                    *o = x + c - y[i];
                }
                exp_inplace(out);
                out.iter_mut().for_each(|o| *o *= g[i]);
            } else {
                for ((o, &x), &yj) in out.iter_mut().zip(zi).zip(y) {
                    *o = x + off[i] - yj;
                }
                exp_inplace(out);
                out.iter_mut().zip(g).for_each(|(o, &gj)| *o *= gj);
            }
        });
    let doff = if rows {
        let mut d = vec![0f32; m];
        for row in dz.chunks_exact(m.max(1)) {
            d.iter_mut().zip(row).for_each(|(a, &b)| *a += b);
        }
        d
    } else {
        dz.chunks_exact(m.max(1)).map(|r| r.iter().sum()).collect()
    };
    (dz, doff)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn a_sinkhorn_sweep_equals_exact_reductions_whatever_its_shift() {
        // (u, column lse) of one sweep against row_lse then col_lse, with a good shift (the
        // single pass), shifts that overflow or underflow the sums (the exact fallback), and
        // f16 storage, at sizes around the work items' row count.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for (n1, m1) in [(1, 1), (65, 3), (130, 517)] {
            let z: Vec<f32> = (0..n1 * m1).map(|_| rng.gen_range(-8.0..8.0)).collect();
            let mu: Vec<f32> = (0..n1).map(|_| rng.gen_range(-3.0..0.0)).collect();
            let v: Vec<f32> = (0..m1).map(|_| rng.gen_range(-2.0..2.0)).collect();
            let u: Vec<f32> = row_lse(&z, n1, m1, &v)
                .iter()
                .zip(&mu)
                .map(|(l, m)| m - l)
                .collect();
            let want = col_lse(&z, n1, m1, &u);
            for shift in [want.clone(), vec![90.0; m1], vec![-90.0; m1]] {
                let (gu, gl) = sinkhorn_sweep(&z, n1, m1, &mu, &v, &shift);
                for (a, b) in gu.iter().zip(&u).chain(gl.iter().zip(&want)) {
                    assert!((a - b).abs() < 1e-4, "{n1}x{m1}: {a} vs {b}");
                }
            }
            let zh: Vec<half::f16> = z.iter().map(|&x| half::f16::from_f32(x)).collect();
            let (_, gl) = sinkhorn_sweep(&zh, n1, m1, &mu, &v, &want);
            for (a, b) in gl.iter().zip(&want) {
                assert!((a - b).abs() < 1e-2, "f16 {n1}x{m1}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn sinkhorn_stops_at_its_tolerance_near_the_fixed_point() {
        // A matrix with dustbins' marginals (n, m, 1 for each keypoint), as the heads use.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (n1, m1) = (97, 81);
        let z: Vec<f32> = (0..n1 * m1).map(|_| rng.gen_range(-6.0..6.0)).collect();
        let norm = ((n1 + m1 - 2) as f32).ln();
        let mut mu = vec![-norm; n1];
        let mut nu = vec![-norm; m1];
        mu[n1 - 1] = ((m1 - 1) as f32).ln() - norm;
        nu[m1 - 1] = ((n1 - 1) as f32).ln() - norm;
        let (u_all, v_all, all) = log_sinkhorn_potentials(&z, n1, m1, &mu, &nu, 500, 0.0);
        assert_eq!(all, 500, "tolerance 0 runs every iteration");
        let (u, v, done) = log_sinkhorn_potentials(&z, n1, m1, &mu, &nu, 500, 1e-3);
        assert!(done > 2 && done < 500, "stopped after {done}");
        // Stopped where columns were within exp(1e-3) of their marginals: the potentials are
        // near the converged ones, and one more iteration moves v by less than the tolerance.
        let gap = u.iter().zip(&u_all).chain(v.iter().zip(&v_all));
        let gap = gap.map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(gap < 0.05, "{gap}");
        let (_, v_next, _) = log_sinkhorn_potentials(&z, n1, m1, &mu, &nu, done + 1, 0.0);
        let step = v
            .iter()
            .zip(&v_next)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(step < 1e-3, "{step}");
        // A count below the stopping point is kept.
        assert_eq!(log_sinkhorn_potentials(&z, n1, m1, &mu, &nu, 2, 1e-3).2, 2);
    }
}
