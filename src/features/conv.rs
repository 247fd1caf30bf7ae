//! Convolutions of channel-major feature maps for the CNN extractors (DISK, ALIKED): "same"
//! convolutions as `k x k` GEMMs of shifted views of the zero-padded input (no im2col), a
//! banded im2col path for inputs of few channels, outputs at chosen pixels only, and pooling.

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use crate::error::Result;
use crate::kernels::gemm::matmul_on;

/// A feature map: channels x height x width.
#[derive(Debug, Clone)]
pub(crate) struct Map {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

/// A channel's mean and 1 / sqrt(biased variance + 1e-5), accumulated in f64.
pub(crate) fn channel_stats(ch: &[f32]) -> (f32, f32) {
    let n = ch.len() as f64;
    let mean = ch.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = ch.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean as f32, (1.0 / (var + 1e-5).sqrt()) as f32)
}

#[inline(always)]
pub(crate) fn norm_prelu(v: f32, mean: f32, inv: f32, slope: f32) -> f32 {
    let y = (v - mean) * inv;
    if y > 0.0 { y } else { slope * y }
}

/// `k x k` average pooling with stride `k` (the sum in row-major order, times `1 / k^2`: for
/// k = 2 and 4, exactly PyTorch's `avg_pool2d`); trailing rows and columns that do not fill a
/// window are dropped, as PyTorch does.
pub(crate) fn avg_pool(x: &Map, k: usize) -> Map {
    let (h, w) = (x.h / k, x.w / k);
    let inv = 1.0 / (k * k) as f32;
    let mut data = vec![0f32; x.c * h * w];
    data.par_chunks_mut((h * w).max(1))
        .enumerate()
        .for_each(|(c, out)| {
            let src = &x.data[c * x.h * x.w..(c + 1) * x.h * x.w];
            for y in 0..h {
                for xx in 0..w {
                    let mut s = 0f32;
                    for dy in 0..k {
                        for dx in 0..k {
                            s += src[(k * y + dy) * x.w + k * xx + dx];
                        }
                    }
                    if let Some(o) = out.get_mut(y * w + xx) {
                        *o = s * inv;
                    }
                }
            }
        });
    Map { c: x.c, h, w, data }
}

/// Same-padded k x k convolution (stride 1): bands of rows are unfolded into
/// (cin k k) x (rows w) columns and multiplied by the (cout x cin k k) weight.
/// Below this many input channels a layer is convolved by [`conv_same`] (one GEMM with
/// `K = cin k k`): the shifted GEMMs of [`conv_shifted`] would each have a tiny `K`.
pub(crate) const SHIFTED_MIN_CIN: usize = 8;

/// Output columns per task of [`conv_shifted`] (measured on DISK's last layer, 80 -> 129
/// channels at 1024 x 576, one thread: 256 5.2 s, 1024 5.4 s, 4096 4.2 s, 16384 4.7 s).
pub(crate) const SHIFTED_COLUMNS: usize = 4096;

/// "Same" convolution (zero padding k / 2) plus bias, as `k x k` GEMMs of shifted views of
/// the zero-padded input, with no im2col buffer: on the padded grid (width `w + 2r`) the input
/// of tap (ky, kx) for output pixel p is the padded sample at `p + ky (w + 2r) + kx`, so each
/// tap is `out += W[:, :, ky, kx] (cout x cin) * X[:, shifted]` with the channel stride as row
/// stride. Outputs are computed on the padded width (2r extra columns per row, dropped) in
/// tasks of [`SHIFTED_COLUMNS`] columns, parallel over tasks.
pub(crate) fn conv_shifted(
    parts: &[&Map],
    prelu: Option<&[f32]>,
    weight: &[f32],
    bias: &[f32],
    cout: usize,
    k: usize,
) -> Map {
    conv_padded(&Padded::new(parts, prelu, k), weight, bias, cout)
}

/// A block's input on the zero-padded grid (`c` channels of `(h + 2r) x (w + 2r)`, plus one
/// spare row that keeps the garbage columns of the last rows inside the buffer), normalized
/// and activated when the block has PReLU slopes.
pub(crate) struct Padded {
    xp: Vec<f32>,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub k: usize,
}

impl Padded {
    pub(crate) fn new(parts: &[&Map], prelu: Option<&[f32]>, k: usize) -> Self {
        let (h, w) = (parts[0].h, parts[0].w);
        let c: usize = parts.iter().map(|p| p.c).sum();
        let r = k / 2;
        let (wp, hp) = (w + 2 * r, h + 2 * r);
        let cs = wp * hp;
        let channels: Vec<&[f32]> = parts
            .iter()
            .flat_map(|p| p.data.chunks_exact(h * w))
            .collect();
        let mut xp = vec![0f32; c * cs + wp];
        xp[..c * cs]
            .par_chunks_mut(cs)
            .zip(channels.par_iter())
            .enumerate()
            .for_each(|(ci, (dst, src))| {
                let act = prelu.map(|a| {
                    let (mean, inv) = channel_stats(src);
                    (mean, inv, a[ci])
                });
                for y in 0..h {
                    let d = &mut dst[(y + r) * wp + r..(y + r) * wp + r + w];
                    let s = &src[y * w..(y + 1) * w];
                    match act {
                        Some((mean, inv, a)) => {
                            for (d, &v) in d.iter_mut().zip(s) {
                                *d = norm_prelu(v, mean, inv, a);
                            }
                        }
                        None => d.copy_from_slice(s),
                    }
                }
            });
        Padded { xp, c, h, w, k }
    }

    /// The padded width and the channel stride.
    fn strides(&self) -> (usize, usize) {
        let wp = self.w + 2 * (self.k / 2);
        (wp, wp * (self.h + 2 * (self.k / 2)))
    }

    /// The convolution's outputs (bias included) at the pixels `at` (flat indices of the
    /// unpadded h x w grid) only, `at.len() x cout` row-major: the k x k patch of each pixel
    /// gathered (c k k values, in the weights' order) and one GEMM with the weights.
    pub(crate) fn conv_at(
        &self,
        at: &[usize],
        weight: &[f32],
        bias: &[f32],
        cout: usize,
    ) -> Vec<f32> {
        let (k, c) = (self.k, self.c);
        let kk = c * k * k;
        let (wp, cs) = self.strides();
        let mut patches = vec![0f32; at.len() * kk];
        patches
            .par_chunks_mut(kk)
            .zip(at.par_iter())
            .for_each(|(dst, &p)| {
                let (y, x) = (p / self.w, p % self.w);
                for ci in 0..c {
                    for ky in 0..k {
                        let src = ci * cs + (y + ky) * wp + x;
                        dst[(ci * k + ky) * k..(ci * k + ky + 1) * k]
                            .copy_from_slice(&self.xp[src..src + k]);
                    }
                }
            });
        let mut out: Vec<f32> = (0..at.len())
            .flat_map(|_| bias[..cout].iter().copied())
            .collect();
        if !at.is_empty() {
            // SAFETY: dst is at.len() x cout row-major (rs cout, cs 1); lhs the at.len() x kk
            // patches (rs kk, cs 1); rhs element (q, co) = weight[co * kk + q] for q < kk,
            // co < cout, inside the cout x kk weights.
            unsafe {
                matmul_on(
                    (at.len(), cout, kk),
                    out.as_mut_ptr(),
                    cout,
                    true,
                    (patches.as_ptr(), kk, 1),
                    (weight.as_ptr(), 1, kk),
                    true,
                );
            }
        }
        out
    }
}

/// Whether [`RowConv`] has its vector kernel on this CPU (AVX-512); without it the other paths
/// are faster.
pub(crate) fn blocked_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Output channels per group of [`RowConv`] and pixels per tile (three 16-lane vectors): the
/// 24 vectors of sums stay in registers across all taps.
const ROW_GROUP: usize = 8;
const ROW_TILE: usize = 48;

/// A k x k convolution's weights laid out for computing one output row at a time from rows
/// already in cache ([`RowConv::row`]): groups of 8 output channels, each tap's 8 weights
/// together, `cout` padded to a multiple of 8 with zero weights. For a tile of 48 pixels of a
/// row and a group, every tap (input channel, ky, kx) is three loads of shifted inputs and 24
/// multiply-adds by broadcast weights; bias first, then the taps in the weights' order, each a
/// fused multiply-add, on every path. Unlike [`conv_padded`]'s GEMMs it needs no whole padded
/// input: callers convolve bands of rows (ALIKED's blocks, `Block::forward`), so that a layer's
/// input and output stay in cache.
pub(crate) struct RowConv {
    wt: Vec<f32>,
    bias: Vec<f32>,
    taps: usize,
    cout: usize,
    k: usize,
}

impl RowConv {
    /// From `cout x (cin k k)` row-major weights and `cout` biases.
    pub(crate) fn new(weight: &[f32], bias: &[f32], cin: usize, cout: usize, k: usize) -> Self {
        let taps = cin * k * k;
        assert_eq!(weight.len(), cout * taps, "a {cout} x {taps} weight");
        assert_eq!(bias.len(), cout, "{cout} biases");
        let groups = cout.div_ceil(ROW_GROUP);
        // Group g's weights tap-major: wt[g][t][j] = weight[(8 g + j) taps + t].
        let mut wt = vec![0f32; groups * taps * ROW_GROUP];
        for co in 0..cout {
            let (g, j) = (co / ROW_GROUP, co % ROW_GROUP);
            for t in 0..taps {
                wt[(g * taps + t) * ROW_GROUP + j] = weight[co * taps + t];
            }
        }
        let mut b = bias.to_vec();
        b.resize(groups * ROW_GROUP, 0.0);
        RowConv {
            wt,
            bias: b,
            taps,
            cout,
            k,
        }
    }

    /// The taps' offsets in a source of row stride `wp` and channel stride `cs`: tap
    /// (ci, ky, kx) of output pixel x of the row based at `base` reads `src[base + off + x]`.
    pub(crate) fn offsets(&self, wp: usize, cs: usize) -> Vec<usize> {
        let k = self.k;
        (0..self.taps)
            .map(|t| {
                let (ci, ky, kx) = (t / (k * k), (t / k) % k, t % k);
                ci * cs + ky * wp + kx
            })
            .collect()
    }

    /// One output row of `w` pixels: channel `co`'s goes to `dst[co * dst_cs..][..w]`, the input
    /// of tap `t` at pixel `x` is `src[base + offsets[t] + x]`.
    pub(crate) fn row(
        &self,
        src: &[f32],
        offsets: &[usize],
        base: usize,
        w: usize,
        dst: &mut [f32],
        dst_cs: usize,
    ) {
        assert_eq!(offsets.len(), self.taps, "one offset per tap");
        if w == 0 || self.cout == 0 {
            return;
        }
        assert!(
            offsets.iter().all(|&o| base + o + w <= src.len()),
            "taps inside the source"
        );
        assert!(
            dst_cs >= w && (self.cout - 1) * dst_cs + w <= dst.len(),
            "rows inside the destination"
        );
        for g in 0..self.cout.div_ceil(ROW_GROUP) {
            let wt = &self.wt[g * self.taps * ROW_GROUP..(g + 1) * self.taps * ROW_GROUP];
            let bias: &[f32; ROW_GROUP] = self.bias[g * ROW_GROUP..(g + 1) * ROW_GROUP]
                .try_into()
                .expect("a group's biases");
            let n_out = ROW_GROUP.min(self.cout - g * ROW_GROUP);
            let dst = &mut dst[g * ROW_GROUP * dst_cs..];
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F; the asserts above keep every read inside `src`
                // (pixels below `w`) and every write inside `dst` (its n_out rows of `w`).
                unsafe {
                    row_conv_tiles_avx512(src, offsets, wt, bias, base, w, dst, dst_cs, n_out)
                };
                continue;
            }
            for x in 0..w {
                let mut acc = *bias;
                for (t, &off) in offsets.iter().enumerate() {
                    let v = src[base + off + x];
                    for (a, &g) in acc.iter_mut().zip(&wt[t * ROW_GROUP..(t + 1) * ROW_GROUP]) {
                        *a = g.mul_add(v, *a);
                    }
                }
                for (j, &v) in acc.iter().enumerate().take(n_out) {
                    dst[j * dst_cs + x] = v;
                }
            }
        }
    }
}

/// The tiles of [`RowConv::row`] for one group (a last, partial tile masked).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn row_conv_tiles_avx512(
    src: &[f32],
    offsets: &[usize],
    wt: &[f32],
    bias: &[f32; ROW_GROUP],
    base: usize,
    w: usize,
    dst: &mut [f32],
    dst_cs: usize,
    n_out: usize,
) {
    use std::arch::x86_64::*;
    let mask = |n: usize| -> __mmask16 {
        match n {
            0 => 0,
            1..16 => ((1u32 << n) - 1) as __mmask16,
            _ => !0,
        }
    };
    for x0 in (0..w).step_by(ROW_TILE) {
        let n = w - x0;
        let (m0, m1, m2) = (
            mask(n),
            mask(n.saturating_sub(16)),
            mask(n.saturating_sub(32)),
        );
        let mut a0: [__m512; ROW_GROUP] = std::array::from_fn(|j| _mm512_set1_ps(bias[j]));
        let (mut a1, mut a2) = (a0, a0);
        for (t, &off) in offsets.iter().enumerate() {
            // SAFETY: the lanes the masks keep are pixels x0 + p < w, whose inputs
            // src[base + off + x0 + p] lie inside `src` (the caller's assert; masked lanes are
            // not read); wt holds offsets.len() x 8 weights.
            let (v0, v1, v2, g) = unsafe {
                let q = src.as_ptr().add(base + off + x0);
                (
                    _mm512_maskz_loadu_ps(m0, q),
                    _mm512_maskz_loadu_ps(m1, q.add(16)),
                    _mm512_maskz_loadu_ps(m2, q.add(32)),
                    wt.as_ptr().add(t * ROW_GROUP),
                )
            };
            for j in 0..ROW_GROUP {
                // SAFETY: j < 8 weights of tap t.
                let wj = _mm512_set1_ps(unsafe { *g.add(j) });
                a0[j] = _mm512_fmadd_ps(wj, v0, a0[j]);
                a1[j] = _mm512_fmadd_ps(wj, v1, a1[j]);
                a2[j] = _mm512_fmadd_ps(wj, v2, a2[j]);
            }
        }
        for j in 0..n_out {
            // SAFETY: row j of the group's destination holds w floats from j dst_cs (the
            // caller's assert); the masks keep x0 + p < w.
            unsafe {
                let o = dst.as_mut_ptr().add(j * dst_cs + x0);
                _mm512_mask_storeu_ps(o, m0, a0[j]);
                _mm512_mask_storeu_ps(o.add(16), m1, a1[j]);
                _mm512_mask_storeu_ps(o.add(32), m2, a2[j]);
            }
        }
    }
}

/// The convolution of a padded input (see [`conv_shifted`]), `cout` output channels.
pub(crate) fn conv_padded(input: &Padded, weight: &[f32], bias: &[f32], cout: usize) -> Map {
    let (c, h, w, k) = (input.c, input.h, input.w, input.k);
    let (wp, cs) = input.strides();
    let xp = &input.xp;
    let wide = h * wp;
    let tasks = wide.div_ceil(SHIFTED_COLUMNS);
    let mut out = vec![0f32; cout * h * w];
    let out_ptr = crate::kernels::SendPtr(out.as_mut_ptr());
    let kk = c * k * k;
    (0..tasks)
        .into_par_iter()
        .for_each_init(Vec::new, |acc: &mut Vec<f32>, t| {
            let n0 = t * SHIFTED_COLUMNS;
            let len = SHIFTED_COLUMNS.min(wide - n0);
            acc.clear();
            acc.resize(cout * len, 0.0);
            for tap in 0..k * k {
                let (ky, kx) = (tap / k, tap % k);
                // SAFETY: lhs reads weight[co * kk + ci * k * k + tap] for co < cout, ci < c, inside
                // `weight` (cout x kk); rhs reads xp[ci * cs + ky * wp + kx + n0 + n] for n < len,
                // at most (c - 1) cs + (k - 1)(wp + 1) + wide - 1 < c cs + wp = xp.len(); dst is
                // this task's own cout x len buffer.
                unsafe {
                    matmul_on(
                        (cout, len, c),
                        acc.as_mut_ptr(),
                        len,
                        tap > 0,
                        (weight.as_ptr().add(tap), kk, k * k),
                        (xp.as_ptr().add(ky * wp + kx + n0), cs, 1),
                        false,
                    );
                }
            }
            // Scatter the valid columns of the padded grid (x < w) into the output, plus bias.
            for (co, &b) in bias.iter().enumerate().take(cout) {
                let row = &acc[co * len..(co + 1) * len];
                let mut n = n0;
                while n < n0 + len {
                    let (y, xw) = (n / wp, n % wp);
                    let run = (wp - xw).min(n0 + len - n);
                    if xw < w {
                        let valid = (w - xw).min(run);
                        let src = &row[n - n0..n - n0 + valid];
                        // SAFETY: output pixels (co, y, xw..xw + valid) belong to this task alone
                        // (its columns n0..n0 + len of the padded grid), inside `out`.
                        let dst = unsafe {
                            std::slice::from_raw_parts_mut(
                                out_ptr.get().add((co * h + y) * w + xw),
                                valid,
                            )
                        };
                        for (d, v) in dst.iter_mut().zip(src) {
                            *d = v + b;
                        }
                    }
                    n += run;
                }
            }
        });
    Map {
        c: cout,
        h,
        w,
        data: out,
    }
}

/// Below this many output channels a convolution is computed directly ([`conv_direct`]): the
/// GEMMs of the other paths would have a tiny M.
pub(crate) const DIRECT_MAX_COUT: usize = 4;

/// "Same" convolution (zero padding k / 2, stride 1) plus bias, computed directly: each output
/// row of each channel accumulates `cin k k` shifted input rows times their weight (vectorized
/// along the row), rows in parallel. For layers with few output channels.
pub(crate) fn conv_direct(x: &Map, weight: &[f32], bias: &[f32], cout: usize, k: usize) -> Map {
    let (c, h, w) = (x.c, x.h, x.w);
    let r = k / 2;
    let wp = w + 2 * r;
    let mut out = vec![0f32; cout * h * w];
    let out_ptr = crate::kernels::SendPtr(out.as_mut_ptr());
    (0..h).into_par_iter().for_each_init(
        || vec![0f32; c * k * wp],
        |rows, y| {
            // The k input rows of every channel around row y, zero-padded by r on both sides
            // (rows outside the image all zeros).
            for ci in 0..c {
                for ky in 0..k {
                    let dst = &mut rows[(ci * k + ky) * wp..(ci * k + ky + 1) * wp];
                    let sy = (y + ky) as isize - r as isize;
                    if sy < 0 || sy >= h as isize {
                        dst.fill(0.0);
                        continue;
                    }
                    let sy = sy as usize;
                    dst[..r].fill(0.0);
                    dst[r + w..].fill(0.0);
                    dst[r..r + w]
                        .copy_from_slice(&x.data[(ci * h + sy) * w..(ci * h + sy + 1) * w]);
                }
            }
            let per_out = c * k * k;
            for co in 0..cout {
                // SAFETY: output row (co, y) belongs to this task alone, inside `out`.
                let acc = unsafe {
                    std::slice::from_raw_parts_mut(out_ptr.get().add((co * h + y) * w), w)
                };
                conv_direct_row(
                    rows,
                    &weight[co * per_out..(co + 1) * per_out],
                    bias[co],
                    k,
                    acc,
                );
            }
        },
    );
    Map {
        c: cout,
        h,
        w,
        data: out,
    }
}

/// Pixels per block of [`conv_direct_row`], whose sums stay in registers (4 AVX-512 vectors).
const DIRECT_BLOCK: usize = 64;

crate::kernels::dispatched! {
    /// One output row of one channel of [`conv_direct`]: `rows` holds the `k` zero-padded
    /// input rows (`w + k - 1` wide) of each input channel, `weight` the channel's `cin k k`
    /// weights. Each block of pixels starts from the bias and adds the taps in the weights'
    /// order (input channel, ky, kx); a tap outside the image adds zero.
    fn conv_direct_row / conv_direct_row_generic(
        rows: &[f32],
        weight: &[f32],
        bias: f32,
        k: usize,
        acc: &mut [f32],
    ) -> () {
        let w = acc.len();
        let wp = w + k - 1;
        let mut x0 = 0;
        while x0 + DIRECT_BLOCK <= w {
            let mut a = [bias; DIRECT_BLOCK];
            for (t, &g) in weight.iter().enumerate() {
                let (row, kx) = (t / k, t % k);
                let src = &rows[row * wp + x0 + kx..row * wp + x0 + kx + DIRECT_BLOCK];
                for (a, &v) in a.iter_mut().zip(src) {
                    *a += g * v;
                }
            }
            acc[x0..x0 + DIRECT_BLOCK].copy_from_slice(&a);
            x0 += DIRECT_BLOCK;
        }
        let rest = &mut acc[x0..];
        rest.fill(bias);
        for (t, &g) in weight.iter().enumerate() {
            let (row, kx) = (t / k, t % k);
            let src = &rows[row * wp + x0 + kx..];
            for (a, &v) in rest.iter_mut().zip(src) {
                *a += g * v;
            }
        }
    }
}

pub(crate) fn conv_same(
    x: &Map,
    weight: &Tensor,
    bias: &[f32],
    cout: usize,
    k: usize,
) -> Result<Map> {
    let (c, h, w) = (x.c, x.h, x.w);
    let r = k / 2;
    let kk = c * k * k;
    // About 32 MB of columns per band.
    let band = ((8 << 20) / (kk * w).max(1)).clamp(1, h);
    let mut out = vec![0f32; cout * h * w];
    let dev = Device::Cpu;
    for y0 in (0..h).step_by(band) {
        let rows = band.min(h - y0);
        let n = rows * w;
        let mut cols = vec![0f32; kk * n];
        cols.par_chunks_mut(n).enumerate().for_each(|(row, dst)| {
            let (ci, ky, kx) = (row / (k * k), (row / k) % k, row % k);
            let src = &x.data[ci * h * w..(ci + 1) * h * w];
            for yy in 0..rows {
                let sy = (y0 + yy + ky) as isize - r as isize;
                let d = &mut dst[yy * w..(yy + 1) * w];
                if sy < 0 || sy >= h as isize {
                    continue;
                }
                let s = &src[sy as usize * w..(sy as usize + 1) * w];
                // d[x] = s[x + kx - r] where in range.
                let shift = kx as isize - r as isize;
                let (lo, hi) = (
                    (-shift).max(0) as usize,
                    (w as isize - shift).min(w as isize) as usize,
                );
                if lo < hi {
                    d[lo..hi].copy_from_slice(
                        &s[(lo as isize + shift) as usize..(hi as isize + shift) as usize],
                    );
                }
            }
        });
        let cols = Tensor::from_vec(cols, (kk, n), &dev)?;
        let y: Vec<f32> = weight.matmul(&cols)?.flatten_all()?.to_vec1()?;
        for (o, b) in bias.iter().enumerate().take(cout) {
            let dst = &mut out[o * h * w + y0 * w..o * h * w + y0 * w + n];
            for (d, v) in dst.iter_mut().zip(&y[o * n..(o + 1) * n]) {
                *d = v + b;
            }
        }
    }
    Ok(Map {
        c: cout,
        h,
        w,
        data: out,
    })
}

/// `out (m x n) [+]= a (m x k) . b (k x n)`, all row-major and contiguous; parallel over the
/// current rayon pool when `parallel` and the product is large enough to pay for it.
pub(crate) fn gemm(
    out: &mut [f32],
    a: &[f32],
    b: &[f32],
    (m, n, k): (usize, usize, usize),
    accumulate: bool,
    parallel: bool,
) {
    assert!(out.len() >= m * n && a.len() >= m * k && b.len() >= k * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            out[..m * n].fill(0.0);
        }
        return;
    }
    // SAFETY: the asserts above: out holds m x n (row stride n), a m x k (rs k, cs 1), b k x n
    // (rs n, cs 1).
    unsafe {
        matmul_on(
            (m, n, k),
            out.as_mut_ptr(),
            n,
            accumulate,
            (a.as_ptr(), k, 1),
            (b.as_ptr(), n, 1),
            parallel && m * n * k >= 1 << 18,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The banded convolution equals a direct sum, including at the borders.
    #[test]
    fn conv_matches_direct_sum() {
        // Small and odd sizes; a row of two full 16-pixel tiles and a tail, two channel groups.
        for (c, h, w, cout, k) in [(3, 7, 9, 2, 5), (5, 4, 37, 20, 3)] {
            let x = Map {
                c,
                h,
                w,
                data: (0..c * h * w)
                    .map(|i| ((i * 37 % 11) as f32) - 5.0)
                    .collect(),
            };
            let wv: Vec<f32> = (0..cout * c * k * k)
                .map(|i| ((i * 13 % 7) as f32) * 0.1 - 0.3)
                .collect();
            let bias: Vec<f32> = (0..cout).map(|o| 0.5 - 1.5 * o as f32).collect();
            let wt = Tensor::from_vec(wv.clone(), (cout, c * k * k), &Device::Cpu).unwrap();
            let r = (k / 2) as isize;
            let paths = [
                ("same", conv_same(&x, &wt, &bias, cout, k).unwrap()),
                ("shifted", conv_shifted(&[&x], None, &wv, &bias, cout, k)),
                ("direct", conv_direct(&x, &wv, &bias, cout, k)),
            ];
            for o in 0..cout {
                for yy in 0..h {
                    for xx in 0..w {
                        let mut s = bias[o];
                        for ci in 0..c {
                            for ky in 0..k {
                                for kx in 0..k {
                                    let (sy, sx) = (
                                        yy as isize + ky as isize - r,
                                        xx as isize + kx as isize - r,
                                    );
                                    if sy >= 0 && sy < h as isize && sx >= 0 && sx < w as isize {
                                        s += wv[((o * c + ci) * k + ky) * k + kx]
                                            * x.data[(ci * h + sy as usize) * w + sx as usize];
                                    }
                                }
                            }
                        }
                        for (name, y) in &paths {
                            let got = y.data[(o * h + yy) * w + xx];
                            assert!((got - s).abs() < 1e-4, "{name} {o} {yy} {xx}: {got} vs {s}");
                        }
                    }
                }
            }
        }
    }

    /// [`RowConv::row`] is the direct sum (bias, then the taps in order, fused), on every
    /// path; with channels beyond a multiple of 8, widths ending in a partial tile, and a
    /// destination with its own channel stride.
    #[test]
    fn row_convolution_is_the_fused_sum_of_its_taps() {
        for (c, cout, k, w) in [(3, 16, 3, 53), (2, 11, 3, 7), (4, 8, 1, 96), (6, 5, 5, 49)] {
            let (wp, rows) = (w + k - 1, k + 2);
            let cs = rows * wp + 3;
            let src: Vec<f32> = (0..c * cs).map(|i| (i as f32 * 0.21).sin()).collect();
            let weight: Vec<f32> = (0..cout * c * k * k)
                .map(|i| (i as f32 * 0.13).cos() * 0.4)
                .collect();
            let bias: Vec<f32> = (0..cout).map(|o| o as f32 * 0.1 - 0.5).collect();
            let conv = RowConv::new(&weight, &bias, c, cout, k);
            let offsets = conv.offsets(wp, cs);
            let dst_cs = w + 5;
            let base = wp + 1;
            let mut dst = vec![f32::NAN; cout * dst_cs];
            conv.row(&src, &offsets, base, w, &mut dst, dst_cs);
            for co in 0..cout {
                for x in 0..w {
                    let mut s = bias[co];
                    for ci in 0..c {
                        for ky in 0..k {
                            for kx in 0..k {
                                let v = src[base + ci * cs + ky * wp + kx + x];
                                s = weight[((co * c + ci) * k + ky) * k + kx].mul_add(v, s);
                            }
                        }
                    }
                    assert_eq!(dst[co * dst_cs + x].to_bits(), s.to_bits(), "{co} {x}");
                }
                assert!(
                    dst[co * dst_cs + w..(co + 1) * dst_cs]
                        .iter()
                        .all(|v| v.is_nan())
                );
            }
        }
    }

    /// Across task boundaries (several tasks, rows split between them) the shifted GEMMs equal
    /// the im2col path.
    #[test]
    fn shifted_conv_equals_im2col_conv_across_tasks() {
        let (c, h, w, cout, k) = (9, 80, 120, 5, 5);
        assert!(h * (w + 4) > 2 * SHIFTED_COLUMNS);
        let x = Map {
            c,
            h,
            w,
            data: (0..c * h * w)
                .map(|i| ((i * 7919 % 101) as f32) * 0.02 - 1.0)
                .collect(),
        };
        let wv: Vec<f32> = (0..cout * c * k * k)
            .map(|i| ((i * 31 % 17) as f32) * 0.05 - 0.4)
            .collect();
        let bias = [0.1, -0.2, 0.3, 0.0, 1.0];
        let wt = Tensor::from_vec(wv.clone(), (cout, c * k * k), &Device::Cpu).unwrap();
        let a = conv_same(&x, &wt, &bias, cout, k).unwrap();
        let b = conv_shifted(&[&x], None, &wv, &bias, cout, k);
        let worst = a
            .data
            .iter()
            .zip(&b.data)
            .map(|(p, q)| (p - q).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-4, "max difference {worst}");
    }

    /// Outputs computed only at chosen pixels (the descriptors' path) equal the dense
    /// convolution there, with two input parts, PReLU, and pixels at the borders.
    #[test]
    fn convolution_at_pixels_equals_the_dense_one() {
        let (h, w, cout, k) = (13, 21, 6, 5);
        let part = |c: usize, seed: usize| Map {
            c,
            h,
            w,
            data: (0..c * h * w)
                .map(|i| (((i + seed) * 7919 % 97) as f32) * 0.03 - 1.2)
                .collect(),
        };
        let (a, b) = (part(5, 1), part(4, 2));
        let slopes: Vec<f32> = (0..9).map(|i| 0.1 * i as f32 - 0.3).collect();
        let kk = 9 * k * k;
        let wv: Vec<f32> = (0..cout * kk)
            .map(|i| ((i * 31 % 23) as f32) * 0.02 - 0.2)
            .collect();
        let bias: Vec<f32> = (0..cout).map(|i| i as f32 * 0.1).collect();
        let input = Padded::new(&[&a, &b], Some(&slopes), k);
        let dense = conv_padded(&input, &wv, &bias, cout);
        let at = [0, w - 1, 5 * w + 7, (h - 1) * w, h * w - 1, 6 * w + 10];
        let sparse = input.conv_at(&at, &wv, &bias, cout);
        for (i, &p) in at.iter().enumerate() {
            for co in 0..cout {
                let (want, got) = (dense.data[co * h * w + p], sparse[i * cout + co]);
                assert!(
                    (want - got).abs() < 1e-4,
                    "pixel {p} channel {co}: {got} vs {want}"
                );
            }
        }
        assert!(input.conv_at(&[], &wv, &bias, cout).is_empty());
    }

    #[test]
    fn average_pooling_matches_a_direct_mean() {
        let x = Map {
            c: 2,
            h: 9,
            w: 8,
            data: (0..144).map(|i| (i * 7 % 13) as f32).collect(),
        };
        for k in [2, 4] {
            let y = avg_pool(&x, k);
            assert_eq!((y.c, y.h, y.w), (2, 9 / k, 8 / k));
            for c in 0..2 {
                for yy in 0..y.h {
                    for xx in 0..y.w {
                        let mut s = 0.0;
                        for dy in 0..k {
                            for dx in 0..k {
                                s += x.data[(c * 9 + k * yy + dy) * 8 + k * xx + dx];
                            }
                        }
                        assert_eq!(y.data[(c * y.h + yy) * y.w + xx], s / (k * k) as f32);
                    }
                }
            }
        }
    }
}
