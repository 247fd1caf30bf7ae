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

/// Query rows per work item.
pub const TILE_Q: usize = 128;
/// Keys per score block.
pub const TILE_K: usize = 512;

/// `fn name / portable(args) -> ret { body }` defines `portable`, the body as an
/// `#[inline(always)]` function, and `name`, which runs copies of it compiled for AVX-512 or
/// for AVX2 + FMA when the CPU has them (detected at run time), else the portable one.
macro_rules! dispatched {
    ($(#[$m:meta])* $vis:vis fn $name:ident / $portable:ident($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty $body:block) => {
        #[inline(always)]
        fn $portable($($arg: $ty),*) -> $ret $body

        $(#[$m])*
        $vis fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) -> $ret {
                    $portable($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) -> $ret {
                    $portable($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports the features the copy is compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $portable($($arg),*)
        }
    };
}

/// Queries `q_start..q_start + q_len` attend to keys `k_start..k_start + k_len`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    pub q_start: usize,
    pub q_len: usize,
    pub k_start: usize,
    pub k_len: usize,
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// A method (not the field) so that closures capture the whole `Sync` wrapper.
    fn get(&self) -> *mut f32 {
        self.0
    }
}

/// Fused attention over `segments`. `q` is (nq, heads * dh), `k` and `v` are (nk, heads * dh),
/// row-major; returns (nq, heads * dh). Rows of `q` that no segment covers are zero.
///
/// # Panics
/// If the slices are shorter than the shapes say or a segment is out of range.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    nq: usize,
    nk: usize,
    heads: usize,
    dh: usize,
    segments: &[Segment],
) -> Vec<f32> {
    attention_with_lse(q, k, v, nq, nk, heads, dh, segments).0
}

/// As [`attention`], also returning the log-sum-exp of each (query, head) row of scaled scores,
/// (nq, heads) row-major (minus infinity for queries without keys): what the backward needs.
#[allow(clippy::too_many_arguments)]
pub fn attention_with_lse(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    nq: usize,
    nk: usize,
    heads: usize,
    dh: usize,
    segments: &[Segment],
) -> (Vec<f32>, Vec<f32>) {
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
    nq: usize,
    nk: usize,
    heads: usize,
    dh: usize,
    segments: &[Segment],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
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

#[inline(always)]
fn max_of(x: &[f32]) -> f32 {
    // Eight lanes so that the compiler vectorizes the reduction.
    let mut m = [f32::NEG_INFINITY; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            m[i] = m[i].max(c[i]);
        }
    }
    let mut r = m.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for &v in rest {
        r = r.max(v);
    }
    r
}

dispatched! {
    /// `x[i] = exp(x[i] - shift)` in place; returns the sum. Dispatches at run time to AVX-512
    /// or AVX2 code, with a portable fallback.
    pub fn exp_shift_sum / exp_shift_sum_generic(x: &mut [f32], shift: f32) -> f32 {
        let mut acc = [0f32; 16];
        let mut chunks = x.chunks_exact_mut(16);
        for c in &mut chunks {
            for i in 0..16 {
                let e = fast_exp(c[i] - shift);
                c[i] = e;
                acc[i] += e;
            }
        }
        let mut total: f32 = acc.iter().sum();
        for v in chunks.into_remainder() {
            let e = fast_exp(*v - shift);
            *v = e;
            total += e;
        }
        total
    }
}

/// `x[i] = exp(x[i])` in place, with the same run-time dispatch as [`exp_shift_sum`].
pub fn exp_inplace(x: &mut [f32]) {
    exp_shift_sum(x, 0.0);
}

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
/// `log_nu` (m1): returns the potentials (u, v) after `iterations` row-then-column updates,
/// `u_i = log_mu_i - lse_j(z_ij + v_j)`, `v_j = log_nu_j - lse_i(z_ij + u_i)`.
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
) -> (Vec<f32>, Vec<f32>) {
    assert!(z.len() >= n1 * m1 && log_mu.len() == n1 && log_nu.len() == m1);
    let mut u = vec![0f32; n1];
    let mut v = vec![0f32; m1];
    let mut col_prev: Option<Vec<f32>> = None;
    for _ in 0..iterations {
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
        for (vj, (nu, l)) in v.iter_mut().zip(log_nu.iter().zip(&cl)) {
            *vj = nu - l;
        }
        col_prev = Some(cl);
    }
    (u, v)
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

/// exp(x) for x <= 0 (and moderate positive x), relative error below 2e-7; exp(-inf) = 0.
/// Branch-free so that it vectorizes: x = n ln2 + r, exp(r) by a degree-6 polynomial, 2^n
/// from the exponent bits.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let underflow = if x < -87.0 { 0.0 } else { 1.0 };
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest by the 1.5 * 2^23 trick: vectorizes, unlike f32::round.
    const MAGIC: f32 = 12_582_912.0;
    let shifted = x * LOG2E + MAGIC;
    let n = shifted - MAGIC;
    // The integer n sits in the low mantissa bits of `shifted` (no saturating float cast).
    let n_int = shifted.to_bits().wrapping_sub(0x4B40_0000);
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67
                    + r * (0.041_666_668 + r * (0.008_333_334 + r * 0.001_388_889)))));
    let bits = n_int.wrapping_add(127) << 23;
    p * f32::from_bits(bits) * underflow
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
    fn fast_exp_is_accurate() {
        for i in 0..20000 {
            let x = -87.0 + i as f32 * 0.0044;
            let want = (x as f64).exp();
            let got = fast_exp(x) as f64;
            assert!(
                ((got - want) / want).abs() < 5e-7,
                "exp({x}) = {got}, want {want}"
            );
        }
        assert_eq!(fast_exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(fast_exp(-200.0), 0.0);
    }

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
            let got = attention(&q, &k, &v, nq, nk, heads, dh, &segs);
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
        let got = attention(&q, &k, &v, n, n, heads, dh, &segs);
        let want = reference(&q, &k, &v, heads, dh, &segs, n);
        let err = got
            .iter()
            .zip(&want)
            .fold(0f32, |a, (x, y)| a.max((x - y).abs()));
        assert!(err < 1e-4);
        assert!(got[30 * d..50 * d].iter().all(|&x| x == 0.0));
    }
}
