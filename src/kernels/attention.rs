//! Fused multi-head attention on the CPU: `softmax(Q K^T / sqrt(d_head)) V` without writing the
//! score matrix to memory.
//!
//! Queries are cut into tiles of [`TILE_Q`] rows and keys into blocks of [`TILE_K`]; for each
//! (head, segment, query tile) one worker computes a score block with `gemm`'s micro-kernels,
//! updates a running row maximum and sum (online softmax) with a vectorized exponential, and
//! accumulates the weighted values with a second `gemm` call. Scratch per worker is
//! `TILE_Q x (TILE_K + d_head)` floats whatever n and m are, so memory grows linearly in n.
//!
//! Segments generalize complete attention: segment `s` lets queries `q_start..q_start+q_len`
//! attend to keys `k_start..k_start+k_len` only. Complete attention is one segment; cluster
//! attention, after sorting tokens by cluster, is one segment per cluster, with no padding. A
//! segment without keys gives zero messages.
//!
//! Inputs and output are (tokens, heads x d_head) row-major, the layout of the projections, so
//! heads are never transposed.
use rayon::prelude::*;

use super::{SendPtr, fast_exp};

/// Query rows per work item.
pub const TILE_Q: usize = 128;
/// Keys per score block.
pub const TILE_K: usize = 512;

/// Queries `q_start..q_start + q_len` attend to keys `k_start..k_start + k_len`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    pub q_start: usize,
    pub q_len: usize,
    pub k_start: usize,
    pub k_len: usize,
}

/// The sizes of one attention call: `nq` queries and `nk` keys of `heads` heads of `dh`
/// dimensions each.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    pub nq: usize,
    pub nk: usize,
    pub heads: usize,
    pub dh: usize,
}

/// Fused attention over `segments`. `q` is (nq, heads * dh), `k` and `v` are (nk, heads * dh),
/// row-major; returns (nq, heads * dh). Rows of `q` that no segment covers are zero.
///
/// # Panics
/// If the slices are shorter than the shapes say or a segment is out of range.
pub fn attention(q: &[f32], k: &[f32], v: &[f32], shape: Shape, segments: &[Segment]) -> Vec<f32> {
    attention_with_lse(q, k, v, shape, segments).0
}

/// As [`attention`], also returning the log-sum-exp of each (query, head) row of scaled scores,
/// (nq, heads) row-major (minus infinity for queries without keys): what the backward needs.
pub fn attention_with_lse(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    shape: Shape,
    segments: &[Segment],
) -> (Vec<f32>, Vec<f32>) {
    let Shape { nq, nk, heads, dh } = shape;
    let d = heads * dh;
    assert!(q.len() >= nq * d && k.len() >= nk * d && v.len() >= nk * d);
    for s in segments {
        assert!(
            s.q_start + s.q_len <= nq && s.k_start + s.k_len <= nk,
            "segment {s:?}"
        );
    }
    let mut out = vec![0f32; nq * d];
    let mut lse = vec![f32::NEG_INFINITY; nq * heads];
    let lse_ptr = SendPtr(lse.as_mut_ptr());
    let items: Vec<(usize, Segment, usize)> = segments
        .iter()
        .filter(|s| s.k_len > 0)
        .flat_map(|s| {
            (0..heads).flat_map(move |h| {
                (0..s.q_len.div_ceil(TILE_Q)).map(move |t| (h, *s, s.q_start + t * TILE_Q))
            })
        })
        .collect();
    let out_ptr = SendPtr(out.as_mut_ptr());
    let scale = 1.0 / (dh as f32).sqrt();
    let work = |&(h, s, row0): &(usize, Segment, usize)| {
        let rows = TILE_Q.min(s.q_start + s.q_len - row0);
        let mut scratch = Scratch::new(dh);
        // SAFETY: the pointers cover the asserted ranges; each work item writes the rows
        // row0..row0+rows of head h only, which no other item writes.
        unsafe {
            tile(
                q.as_ptr().add(row0 * d + h * dh),
                k.as_ptr().add(s.k_start * d + h * dh),
                v.as_ptr().add(s.k_start * d + h * dh),
                d,
                rows,
                s.k_len,
                dh,
                scale,
                &mut scratch,
                out_ptr.get().add(row0 * d + h * dh),
            );
            for r in 0..rows {
                *lse_ptr.get().add((row0 + r) * heads + h) = scratch.max[r] + scratch.sum[r].ln();
            }
        }
    };
    if items.len() > 1 && rayon::current_num_threads() > 1 {
        items.par_iter().for_each(work);
    } else {
        items.iter().for_each(work);
    }
    (out, lse)
}

/// Gradients of [`attention_with_lse`] with respect to q, k and v, recomputed tile by tile
/// from the saved row log-sum-exps (the FlashAttention backward): for each query tile and key
/// block, `P = exp(S - lse)`, `dV += P^T dO`, `dS = P o (dO V^T - rowsum(dO o O))`,
/// `dQ += scale dS K`, `dK += scale dS^T Q`. Work items are (head, segment); they run in
/// parallel when the segments' query ranges and key ranges are disjoint (as in complete and
/// cluster attention), sequentially otherwise.
#[allow(clippy::too_many_arguments)]
#[allow(clippy::needless_range_loop)]
pub fn attention_backward(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    out: &[f32],
    dout: &[f32],
    lse: &[f32],
    shape: Shape,
    segments: &[Segment],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let Shape { nq, nk, heads, dh } = shape;
    let d = heads * dh;
    assert!(q.len() >= nq * d && k.len() >= nk * d && v.len() >= nk * d);
    assert!(out.len() >= nq * d && dout.len() >= nq * d && lse.len() >= nq * heads);
    let active: Vec<Segment> = segments
        .iter()
        .filter(|s| s.k_len > 0 && s.q_len > 0)
        .copied()
        .collect();
    for s in &active {
        assert!(
            s.q_start + s.q_len <= nq && s.k_start + s.k_len <= nk,
            "segment {s:?}"
        );
    }
    let disjoint = |range: fn(&Segment) -> (usize, usize)| {
        let mut r: Vec<(usize, usize)> = active.iter().map(range).collect();
        r.sort();
        r.windows(2).all(|w| w[0].1 <= w[1].0)
    };
    let parallel = disjoint(|s| (s.q_start, s.q_start + s.q_len))
        && disjoint(|s| (s.k_start, s.k_start + s.k_len));
    let (mut dq, mut dk, mut dv) = (vec![0f32; nq * d], vec![0f32; nk * d], vec![0f32; nk * d]);
    let ptrs = (
        SendPtr(dq.as_mut_ptr()),
        SendPtr(dk.as_mut_ptr()),
        SendPtr(dv.as_mut_ptr()),
    );
    let scale = 1.0 / (dh as f32).sqrt();
    let items: Vec<(usize, Segment)> = active
        .iter()
        .flat_map(|s| (0..heads).map(move |h| (h, *s)))
        .collect();
    let work = |&(h, s): &(usize, Segment)| {
        // P and dP (then dS) blocks, column-major as in [`tile`].
        let mut p = vec![0f32; TILE_Q * TILE_K];
        let mut dp = vec![0f32; TILE_Q * TILE_K];
        let mut dsum = vec![0f32; TILE_Q];
        let mut row_lse = vec![0f32; TILE_Q];
        let rs = d as isize;
        let tq = TILE_Q as isize;
        let (dq, dk, dv) = (ptrs.0.get(), ptrs.1.get(), ptrs.2.get());
        let mut row0 = s.q_start;
        while row0 < s.q_start + s.q_len {
            let rows = TILE_Q.min(s.q_start + s.q_len - row0);
            for r in 0..rows {
                let i = (row0 + r) * d + h * dh;
                dsum[r] = (0..dh).map(|c| dout[i + c] * out[i + c]).sum();
                row_lse[r] = lse[(row0 + r) * heads + h];
            }
            let qp = unsafe { q.as_ptr().add(row0 * d + h * dh) };
            let dop = unsafe { dout.as_ptr().add(row0 * d + h * dh) };
            let mut kb = s.k_start;
            while kb < s.k_start + s.k_len {
                let bk = TILE_K.min(s.k_start + s.k_len - kb);
                let kp = unsafe { k.as_ptr().add(kb * d + h * dh) };
                let vp = unsafe { v.as_ptr().add(kb * d + h * dh) };
                // SAFETY (all gemm calls): pointers and strides stay inside the asserted
                // ranges; writes go to rows of this item's segment and columns of head h.
                unsafe {
                    // P = exp(scale Q K^T - lse)
                    gemm::gemm(
                        rows,
                        bk,
                        dh,
                        p.as_mut_ptr(),
                        tq,
                        1,
                        false,
                        qp,
                        1,
                        rs,
                        kp,
                        rs,
                        1,
                        0.0f32,
                        scale,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                cols_exp_sub(&mut p, rows, bk, TILE_Q, &row_lse, None);
                unsafe {
                    // dV_b += P^T dO
                    gemm::gemm(
                        bk,
                        dh,
                        rows,
                        dv.add(kb * d + h * dh),
                        1,
                        rs,
                        true,
                        p.as_ptr(),
                        1,
                        tq,
                        dop,
                        1,
                        rs,
                        1.0f32,
                        1.0f32,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                    // dP = dO V^T
                    gemm::gemm(
                        rows,
                        bk,
                        dh,
                        dp.as_mut_ptr(),
                        tq,
                        1,
                        false,
                        dop,
                        1,
                        rs,
                        vp,
                        rs,
                        1,
                        0.0f32,
                        1.0f32,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                cols_softmax_grad(&mut dp, &p, rows, bk, TILE_Q, &dsum);
                unsafe {
                    // dQ += scale dS K ; dK_b += scale dS^T Q
                    gemm::gemm(
                        rows,
                        dh,
                        bk,
                        dq.add(row0 * d + h * dh),
                        1,
                        rs,
                        true,
                        dp.as_ptr(),
                        tq,
                        1,
                        kp,
                        1,
                        rs,
                        1.0f32,
                        scale,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                    gemm::gemm(
                        bk,
                        dh,
                        rows,
                        dk.add(kb * d + h * dh),
                        1,
                        rs,
                        true,
                        dp.as_ptr(),
                        1,
                        tq,
                        qp,
                        1,
                        rs,
                        1.0f32,
                        scale,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                kb += bk;
            }
            row0 += rows;
        }
    };
    if parallel && items.len() > 1 && rayon::current_num_threads() > 1 {
        items.par_iter().for_each(work);
    } else {
        items.iter().for_each(work);
    }
    (dq, dk, dv)
}

struct Scratch {
    /// Score block, column-major: entry (row r, key j) at `j * TILE_Q + r`.
    scores: Vec<f32>,
    acc: Vec<f32>,
    max: Vec<f32>,
    sum: Vec<f32>,
    block_max: Vec<f32>,
    corr: Vec<f32>,
}

impl Scratch {
    fn new(dh: usize) -> Self {
        Self {
            scores: vec![0.0; TILE_Q * TILE_K],
            acc: vec![0.0; TILE_Q * dh],
            max: vec![f32::NEG_INFINITY; TILE_Q],
            sum: vec![0.0; TILE_Q],
            block_max: vec![0.0; TILE_Q],
            corr: vec![0.0; TILE_Q],
        }
    }
}

/// One query tile of one head against all keys of its segment. `rs` is the row stride of q, k,
/// v and out.
///
/// The score block is written column-major (a query's scores for one key are `TILE_Q` apart,
/// the queries of one key contiguous): `gemm` writes such a block about a quarter faster than
/// a row-major one when the inner dimension is `d_head`, the block feeds the product with V
/// without being repacked, and the softmax's per-row max and sum vectorize across rows.
#[allow(clippy::too_many_arguments)]
unsafe fn tile(
    q: *const f32,
    k: *const f32,
    v: *const f32,
    rs: usize,
    rows: usize,
    keys: usize,
    dh: usize,
    scale: f32,
    s: &mut Scratch,
    out: *mut f32,
) {
    let rs_i = rs as isize;
    let tq = TILE_Q as isize;
    let mut kb = 0;
    while kb < keys {
        let bk = TILE_K.min(keys - kb);
        // scores (rows x bk) = scale * Q (rows x dh) . K_block^T (dh x bk)
        unsafe {
            gemm::gemm(
                rows,
                bk,
                dh,
                s.scores.as_mut_ptr(),
                tq,
                1,
                false,
                q,
                1,
                rs_i,
                k.add(kb * rs),
                rs_i,
                1,
                0.0f32,
                scale,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        s.block_max[..rows].copy_from_slice(&s.max[..rows]);
        cols_max(&s.scores, rows, bk, TILE_Q, &mut s.block_max);
        for r in 0..rows {
            let (m_old, m_new) = (s.max[r], s.block_max[r]);
            s.corr[r] = if m_old == f32::NEG_INFINITY {
                0.0
            } else {
                (m_old - m_new).exp()
            };
            s.sum[r] *= s.corr[r];
            s.max[r] = m_new;
        }
        cols_exp_sub(&mut s.scores, rows, bk, TILE_Q, &s.max, Some(&mut s.sum));
        if kb > 0 {
            for r in 0..rows {
                if s.corr[r] != 1.0 {
                    for a in &mut s.acc[r * dh..(r + 1) * dh] {
                        *a *= s.corr[r];
                    }
                }
            }
        }
        // acc (rows x dh) += P (rows x bk) . V_block (bk x dh)
        unsafe {
            gemm::gemm(
                rows,
                dh,
                bk,
                s.acc.as_mut_ptr(),
                1,
                dh as isize,
                kb > 0,
                s.scores.as_ptr(),
                tq,
                1,
                v.add(kb * rs),
                1,
                rs_i,
                1.0f32,
                1.0f32,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        kb += bk;
    }
    for r in 0..rows {
        let inv = 1.0 / s.sum[r];
        let dst = unsafe { std::slice::from_raw_parts_mut(out.add(r * rs), dh) };
        for (o, a) in dst.iter_mut().zip(&s.acc[r * dh..(r + 1) * dh]) {
            *o = a * inv;
        }
    }
}

dispatched! {
    /// Folds the row maxima of a column-major block (`rows` valid rows per column, columns
    /// `stride` apart) into `max`.
    fn cols_max / cols_max_generic(
        s: &[f32],
        rows: usize,
        cols: usize,
        stride: usize,
        max: &mut [f32],
    ) -> () {
        let max = &mut max[..rows];
        for j in 0..cols {
            for (m, &x) in max.iter_mut().zip(&s[j * stride..j * stride + rows]) {
                *m = if x > *m { x } else { *m };
            }
        }
    }
}

dispatched! {
    /// `s[r, j] = exp(s[r, j] - shift[r])` on a column-major block (as [`cols_max`]), adding
    /// each row's new entries to `sums[r]` when given.
    fn cols_exp_sub / cols_exp_sub_generic(
        s: &mut [f32],
        rows: usize,
        cols: usize,
        stride: usize,
        shift: &[f32],
        sums: Option<&mut [f32]>,
    ) -> () {
        let shift = &shift[..rows];
        match sums {
            Some(sums) => {
                let sums = &mut sums[..rows];
                for j in 0..cols {
                    let col = &mut s[j * stride..j * stride + rows];
                    for ((x, &sh), acc) in col.iter_mut().zip(shift).zip(sums.iter_mut()) {
                        let e = fast_exp(*x - sh);
                        *x = e;
                        *acc += e;
                    }
                }
            }
            None => {
                for j in 0..cols {
                    let col = &mut s[j * stride..j * stride + rows];
                    for (x, &sh) in col.iter_mut().zip(shift) {
                        *x = fast_exp(*x - sh);
                    }
                }
            }
        }
    }
}

dispatched! {
    /// `ds[r, j] = p[r, j] (ds[r, j] - dsum[r])` on column-major blocks (as [`cols_max`]): the
    /// softmax backward of a block.
    fn cols_softmax_grad / cols_softmax_grad_generic(
        ds: &mut [f32],
        p: &[f32],
        rows: usize,
        cols: usize,
        stride: usize,
        dsum: &[f32],
    ) -> () {
        let dsum = &dsum[..rows];
        for j in 0..cols {
            let at = j * stride..j * stride + rows;
            for ((d, &pv), &ds0) in ds[at.clone()].iter_mut().zip(&p[at]).zip(dsum) {
                *d = pv * (*d - ds0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn reference(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        heads: usize,
        dh: usize,
        segs: &[Segment],
        nq: usize,
    ) -> Vec<f32> {
        let d = heads * dh;
        let mut out = vec![0f32; nq * d];
        for s in segs {
            for h in 0..heads {
                for i in s.q_start..s.q_start + s.q_len {
                    let sc: Vec<f64> = (s.k_start..s.k_start + s.k_len)
                        .map(|j| {
                            (0..dh)
                                .map(|c| (q[i * d + h * dh + c] * k[j * d + h * dh + c]) as f64)
                                .sum::<f64>()
                                / (dh as f64).sqrt()
                        })
                        .collect();
                    let m = sc.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let z: f64 = sc.iter().map(|x| (x - m).exp()).sum();
                    for (jj, x) in sc.iter().enumerate() {
                        let w = (x - m).exp() / z;
                        let j = s.k_start + jj;
                        for c in 0..dh {
                            out[i * d + h * dh + c] += (w * v[j * d + h * dh + c] as f64) as f32;
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn fused_equals_reference_on_awkward_sizes() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (heads, dh) = (2, 8);
        let d = heads * dh;
        for (nq, nk) in [(1, 1), (7, 7), (63, 300), (1000, 63), (130, 513)] {
            let q: Vec<f32> = (0..nq * d).map(|_| rng.gen_range(-2.0..2.0)).collect();
            let k: Vec<f32> = (0..nk * d).map(|_| rng.gen_range(-2.0..2.0)).collect();
            let v: Vec<f32> = (0..nk * d).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let segs = [Segment {
                q_start: 0,
                q_len: nq,
                k_start: 0,
                k_len: nk,
            }];
            let got = attention(&q, &k, &v, Shape { nq, nk, heads, dh }, &segs);
            let want = reference(&q, &k, &v, heads, dh, &segs, nq);
            let scale = want.iter().fold(0f32, |a, b| a.max(b.abs()));
            let err = got
                .iter()
                .zip(&want)
                .fold(0f32, |a, (x, y)| a.max((x - y).abs()));
            assert!(err / scale < 1e-4, "{nq}x{nk}: {err}");
        }
    }

    #[test]
    fn segments_restrict_keys_and_empty_ones_give_zero() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let (heads, dh, n) = (4, 4, 90);
        let d = heads * dh;
        let q: Vec<f32> = (0..n * d).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let k: Vec<f32> = (0..n * d).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let v: Vec<f32> = (0..n * d).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let segs = [
            Segment {
                q_start: 0,
                q_len: 30,
                k_start: 0,
                k_len: 10,
            },
            Segment {
                q_start: 30,
                q_len: 20,
                k_start: 10,
                k_len: 0,
            },
            Segment {
                q_start: 50,
                q_len: 40,
                k_start: 10,
                k_len: 80,
            },
        ];
        let got = attention(
            &q,
            &k,
            &v,
            Shape {
                nq: n,
                nk: n,
                heads,
                dh,
            },
            &segs,
        );
        let want = reference(&q, &k, &v, heads, dh, &segs, n);
        let err = got
            .iter()
            .zip(&want)
            .fold(0f32, |a, (x, y)| a.max((x - y).abs()));
        assert!(err < 1e-4);
        assert!(got[30 * d..50 * d].iter().all(|&x| x == 0.0));
    }
}
