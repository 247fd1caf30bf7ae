//! The scale space (Lowe 2004, section 3, in OpenCV's layout): the base image (doubled by
//! linear interpolation, then blurred to `sigma`), octaves of `layers + 3` Gaussian images, each
//! octave's first image the previous octave's image `layers` taken at every other pixel, and the
//! `layers + 2` differences of adjacent Gaussians. Built one octave at a time: the caller
//! detects in an octave, then keeps only the layers that descriptors read.
//!
//! The blurs are separable (a row pass that accumulates the taps in order, then a column pass
//! that adds symmetric rows before multiplying, as OpenCV's filter engine does), vectorized by
//! the compiler inside run-time dispatched AVX-512 / AVX2 copies, and parallel over rows.

use rayon::prelude::*;

use crate::image::resize::reflect101;

/// One f32 image plane, row-major.
#[derive(Debug, Clone)]
pub(crate) struct Plane {
    pub w: usize,
    pub h: usize,
    pub data: Vec<f32>,
}

impl Plane {
    #[inline(always)]
    pub fn row(&self, y: usize) -> &[f32] {
        &self.data[y * self.w..(y + 1) * self.w]
    }

    #[cfg(test)]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.w + x]
    }
}

/// Rows per parallel task: enough work per task to hide rayon's overhead on small octaves.
const ROWS: usize = 8;

/// `cvRound`: to nearest, ties to even.
#[inline]
pub(crate) fn cv_round(v: f64) -> i64 {
    v.round_ties_even() as i64
}

/// The number of taps OpenCV's `GaussianBlur` gives a float image for `sigma`.
pub(crate) fn kernel_size(sigma: f64) -> usize {
    (cv_round(sigma * 8.0 + 1.0) | 1) as usize
}

/// The normalized Gaussian kernel of [`kernel_size`] taps (computed in f64, stored as f32).
pub(crate) fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let n = kernel_size(sigma);
    let scale = -0.5 / (sigma * sigma);
    let c = (n - 1) as f64 * 0.5;
    let k: Vec<f64> = (0..n)
        .map(|i| {
            let x = i as f64 - c;
            (scale * x * x).exp()
        })
        .collect();
    let inv = 1.0 / k.iter().sum::<f64>();
    k.iter().map(|v| (v * inv) as f32).collect()
}

/// Columns per register block of the passes: 64 f32 accumulators, four AVX-512 registers.
const BLOCK: usize = 64;

/// [`row_pass`] one tap at a time over the whole row: the reference order of the sums, and the
/// kernels' tail.
#[inline(always)]
fn row_pass_by_taps(ext: &[f32], k: &[f32], out: &mut [f32]) {
    let w = out.len();
    let k0 = k[0];
    for (o, &e) in out.iter_mut().zip(&ext[..w]) {
        *o = e * k0;
    }
    for (j, &kj) in k.iter().enumerate().skip(1) {
        for (o, &e) in out.iter_mut().zip(&ext[j..j + w]) {
            *o += e * kj;
        }
    }
}

/// [`col_pass`] one tap at a time over the whole row, as [`row_pass_by_taps`].
#[inline(always)]
fn col_pass_by_taps(rows: &[&[f32]], k: &[f32], out: &mut [f32]) {
    let r = k.len() / 2;
    let kc = k[r];
    for (o, &s) in out.iter_mut().zip(rows[r]) {
        *o = s * kc;
    }
    for j in 1..=r {
        let kj = k[r + j];
        for ((o, &a), &b) in out.iter_mut().zip(rows[r - j]).zip(rows[r + j]) {
            *o += (a + b) * kj;
        }
    }
}

dispatched! {
    /// `out[x] = sum_j k[j] * ext[x + j]`, the taps accumulated in order (a multiply, then an
    /// add, as OpenCV's filter engine). Blocks of [`BLOCK`] columns stay in registers over all
    /// the taps: one tap at a time over the whole row, loading and storing `out` for each tap,
    /// was bound by the L2 cache.
    fn row_pass / row_pass_portable(ext: &[f32], k: &[f32], out: &mut [f32]) -> () {
        let w = out.len();
        let full = w / BLOCK * BLOCK;
        for x0 in (0..full).step_by(BLOCK) {
            let block = |j: usize| -> &[f32; BLOCK] {
                ext[x0 + j..x0 + j + BLOCK].try_into().expect("a block")
            };
            let e = block(0);
            let mut acc = [0f32; BLOCK];
            for t in 0..BLOCK {
                acc[t] = e[t] * k[0];
            }
            for (j, &kj) in k.iter().enumerate().skip(1) {
                let e = block(j);
                for t in 0..BLOCK {
                    acc[t] += e[t] * kj;
                }
            }
            out[x0..x0 + BLOCK].copy_from_slice(&acc);
        }
        row_pass_by_taps(&ext[full..], k, &mut out[full..]);
    }
}

dispatched! {
    /// `out = k[r] rows[r] + sum_j k[r + j] (rows[r - j] + rows[r + j])`, `r` the center, in
    /// register blocks as [`row_pass`].
    fn col_pass / col_pass_portable(rows: &[&[f32]], k: &[f32], out: &mut [f32]) -> () {
        let r = k.len() / 2;
        let kc = k[r];
        let w = out.len();
        let full = w / BLOCK * BLOCK;
        for x0 in (0..full).step_by(BLOCK) {
            let block = |i: usize| -> &[f32; BLOCK] {
                rows[i][x0..x0 + BLOCK].try_into().expect("a block")
            };
            let s = block(r);
            let mut acc = [0f32; BLOCK];
            for t in 0..BLOCK {
                acc[t] = s[t] * kc;
            }
            for j in 1..=r {
                let kj = k[r + j];
                let (a, b) = (block(r - j), block(r + j));
                for t in 0..BLOCK {
                    acc[t] += (a[t] + b[t]) * kj;
                }
            }
            out[x0..x0 + BLOCK].copy_from_slice(&acc);
        }
        if full < w {
            let tail: Vec<&[f32]> = rows.iter().map(|row| &row[full..]).collect();
            col_pass_by_taps(&tail, k, &mut out[full..]);
        }
    }
}

/// Output rows per task of [`blur`]: a task filters its rows' inputs along the rows once (and
/// `r` more on each side), into a ring of `2r + 1` rows that the column pass reads.
const BAND: usize = 96;

/// `src` blurred by a Gaussian of `sigma` (reflect-101 borders), as OpenCV's
/// `GaussianBlur(src, dst, Size(), sigma, sigma)` on a float image. No intermediate image: each
/// task keeps only the `2r + 1` row-filtered rows that its next output row needs.
pub(crate) fn blur(src: &Plane, sigma: f64) -> Plane {
    let k = gaussian_kernel(sigma);
    let n = k.len();
    let r = n / 2;
    let (w, h) = (src.w, src.h);
    let mut data = vec![0f32; w * h];
    data.par_chunks_mut(w * BAND)
        .enumerate()
        .for_each(|(bi, band)| {
            let y0 = bi * BAND;
            let mut ext = vec![0f32; w + 2 * r];
            let mut ring = vec![0f32; n * w];
            // Input row `t` of the band (image row `y0 + t - r`, reflected) goes to slot `t % n`.
            let mut filter_row = |t: usize, ring: &mut [f32]| {
                let row = src.row(reflect101(y0 as isize + t as isize - r as isize, h));
                ext[r..r + w].copy_from_slice(row);
                for i in 0..r {
                    ext[i] = row[reflect101(i as isize - r as isize, w)];
                    ext[r + w + i] = row[reflect101((w + i) as isize, w)];
                }
                row_pass(&ext, &k, &mut ring[(t % n) * w..(t % n + 1) * w]);
            };
            for t in 0..n - 1 {
                filter_row(t, &mut ring);
            }
            for (i, out) in band.chunks_mut(w).enumerate() {
                filter_row(i + n - 1, &mut ring);
                let rows: Vec<&[f32]> = (i..i + n)
                    .map(|t| &ring[(t % n) * w..(t % n + 1) * w])
                    .collect();
                col_pass(&rows, &k, out);
            }
        });
    Plane { w, h, data }
}

/// Source index and weight of the second tap of OpenCV's linear 2x upsampling at output `d`
/// (pixel centers aligned; the borders repeat the edge pixel).
fn upsample_tap(d: usize, n: usize) -> (usize, f32) {
    let f = ((d as f64 + 0.5) * 0.5 - 0.5) as f32;
    let s = f.floor();
    let (s, f) = (s as isize, f - s);
    if s < 0 {
        (0, 0.0)
    } else if s as usize >= n - 1 {
        (n - 1, 0.0)
    } else {
        (s as usize, f)
    }
}

/// `src` at twice the size, by OpenCV's `resize(.., INTER_LINEAR)`: rows interpolated, then
/// columns.
pub(crate) fn upsample2(src: &Plane) -> Plane {
    let (w, h) = (src.w, src.h);
    let (w2, h2) = (2 * w, 2 * h);
    let xs: Vec<(usize, f32)> = (0..w2).map(|d| upsample_tap(d, w)).collect();
    let hrow = |y: usize, out: &mut [f32]| {
        let row = src.row(y);
        for (o, &(s, f)) in out.iter_mut().zip(&xs) {
            let b = row[(s + 1).min(w - 1)];
            *o = row[s] * (1.0 - f) + b * f;
        }
    };
    let mut data = vec![0f32; w2 * h2];
    data.par_chunks_mut(w2 * ROWS)
        .enumerate()
        .for_each(|(ci, chunk)| {
            let (mut a, mut b) = (vec![0f32; w2], vec![0f32; w2]);
            for (ri, out) in chunk.chunks_mut(w2).enumerate() {
                let (s, f) = upsample_tap(ci * ROWS + ri, h);
                hrow(s, &mut a);
                hrow((s + 1).min(h - 1), &mut b);
                for ((o, &p), &q) in out.iter_mut().zip(&a).zip(&b) {
                    *o = p * (1.0 - f) + q * f;
                }
            }
        });
    Plane { w: w2, h: h2, data }
}

/// Every other pixel of `src` (OpenCV's `resize(.., Size(w / 2, h / 2), INTER_NEAREST)`).
pub(crate) fn downsample2(src: &Plane) -> Plane {
    let (w, h) = (src.w / 2, src.h / 2);
    let mut data = Vec::with_capacity(w * h);
    for y in 0..h {
        let row = src.row(2 * y);
        data.extend((0..w).map(|x| row[2 * x]));
    }
    Plane { w, h, data }
}

/// One octave of the scale space: `layers + 3` Gaussian images, layer 0 at blur `sigma`. The
/// `layers + 2` differences of adjacent Gaussians are read from them ([`Octave::dog`]), never
/// stored: at 3200 px with the doubled first octave a stored difference pyramid was 0.8 GB.
pub(crate) struct Octave {
    pub gauss: Vec<Plane>,
}

/// Difference of Gaussians `i` of an octave, `gauss[i + 1] - gauss[i]`, read in place.
#[derive(Clone, Copy)]
pub(crate) struct Dog<'a> {
    lo: &'a [f32],
    hi: &'a [f32],
    pub w: usize,
    pub h: usize,
}

impl Dog<'_> {
    #[inline(always)]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        let i = y * self.w + x;
        self.hi[i] - self.lo[i]
    }
}

impl Octave {
    /// The octave whose layer 0 is `base` (already at blur `sigma`).
    pub fn build(base: Plane, layers: usize, sigma: f64) -> Octave {
        let sig = layer_sigmas(sigma, layers);
        let mut gauss = Vec::with_capacity(layers + 3);
        gauss.push(base);
        for s in &sig[1..] {
            let next = blur(&gauss[gauss.len() - 1], *s);
            gauss.push(next);
        }
        Octave { gauss }
    }

    pub fn dog(&self, i: usize) -> Dog<'_> {
        let (lo, hi) = (&self.gauss[i], &self.gauss[i + 1]);
        Dog {
            lo: &lo.data,
            hi: &hi.data,
            w: lo.w,
            h: lo.h,
        }
    }

    /// The next octave's layer 0: layer `layers` taken at every other pixel.
    pub fn next_base(&self, layers: usize) -> Plane {
        downsample2(&self.gauss[layers])
    }

    /// Layers `1..=layers`, the only ones keypoints are found in (and so described from).
    pub fn into_described(self, layers: usize) -> Vec<Plane> {
        self.gauss.into_iter().skip(1).take(layers).collect()
    }
}

/// The incremental blur from layer `i - 1` to layer `i` of an octave (layer 0: `sigma` itself).
pub(crate) fn layer_sigmas(sigma: f64, layers: usize) -> Vec<f64> {
    let k = 2f64.powf(1.0 / layers as f64);
    let mut s = vec![sigma; layers + 3];
    for (i, v) in s.iter_mut().enumerate().skip(1) {
        let prev = k.powf(i as f64 - 1.0) * sigma;
        let total = prev * k;
        *v = (total * total - prev * prev).sqrt();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_match_opencv_sizes_and_sum_to_one() {
        // OpenCV's float GaussianBlur: cvRound(8 sigma + 1) | 1 taps (13.8 -> 14 -> 15).
        assert_eq!(kernel_size(1.6), 15);
        assert_eq!(kernel_size(1.2489996), 11);
        assert_eq!(kernel_size(3.0), 25);
        let k = gaussian_kernel(1.6);
        let s: f32 = k.iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
        assert_eq!(k[0], k[14]);
        assert!(k[7] > k[6] && k[6] > k[5]);
    }

    #[test]
    fn the_register_blocked_passes_sum_as_the_tap_by_tap_ones() {
        let k = gaussian_kernel(3.09);
        let w = 3 * BLOCK + 11;
        let src: Vec<f32> = (0..w + k.len())
            .map(|i| ((i * 7919) % 251) as f32 * 0.37)
            .collect();
        let (mut blocked, mut by_taps) = (vec![0f32; w], vec![0f32; w]);
        row_pass(&src, &k, &mut blocked);
        row_pass_by_taps(&src, &k, &mut by_taps);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&blocked), bits(&by_taps));
        let rows: Vec<&[f32]> = (0..k.len()).map(|j| &src[j..j + w]).collect();
        col_pass(&rows, &k, &mut blocked);
        col_pass_by_taps(&rows, &k, &mut by_taps);
        assert_eq!(bits(&blocked), bits(&by_taps));
        // Not the same sums as one multiply-add per tap, so the test can tell them apart.
        let fused: Vec<f32> = (0..w)
            .map(|x| {
                k.iter()
                    .enumerate()
                    .fold(0.0f32, |t, (j, &kj)| src[x + j].mul_add(kj, t))
            })
            .collect();
        row_pass(&src, &k, &mut blocked);
        assert_ne!(bits(&blocked), bits(&fused));
    }

    #[test]
    fn reflect101_indices() {
        let v: Vec<usize> = (-3..8).map(|i| reflect101(i, 5)).collect();
        assert_eq!(v, [3, 2, 1, 0, 1, 2, 3, 4, 3, 2, 1]);
        assert_eq!(reflect101(-7, 3), 1);
        assert_eq!(reflect101(5, 1), 0);
    }

    #[test]
    fn blur_matches_a_direct_two_dimensional_sum() {
        // Taller than two bands, so rows at the bands' seams are checked too.
        let (w, h) = (23, 2 * BAND + 7);
        let src = Plane {
            w,
            h,
            data: (0..w * h).map(|i| ((i * 7919) % 251) as f32).collect(),
        };
        let sigma = 1.9;
        let out = blur(&src, sigma);
        let k = gaussian_kernel(sigma);
        let r = k.len() as isize / 2;
        for y in 0..h {
            for x in 0..w {
                let mut s = 0f64;
                for (dy, ky) in k.iter().enumerate() {
                    for (dx, kx) in k.iter().enumerate() {
                        let yy = reflect101(y as isize + dy as isize - r, h);
                        let xx = reflect101(x as isize + dx as isize - r, w);
                        s += (*ky as f64) * (*kx as f64) * src.at(xx, yy) as f64;
                    }
                }
                assert!((out.at(x, y) as f64 - s).abs() < 1e-3, "{x} {y}");
            }
        }
    }

    #[test]
    fn upsampling_interpolates_and_clamps_like_opencv() {
        let src = Plane {
            w: 3,
            h: 2,
            data: vec![0.0, 4.0, 8.0, 16.0, 20.0, 24.0],
        };
        let up = upsample2(&src);
        assert_eq!((up.w, up.h), (6, 4));
        // Row 0 of the output is the first source row resampled: 0, 1, 3, 5, 7, 8.
        assert_eq!(up.row(0), &[0.0, 1.0, 3.0, 5.0, 7.0, 8.0]);
        // Row 1 is 3/4 of row 0 and 1/4 of row 1 (16 further): +4.
        assert_eq!(up.row(1), &[4.0, 5.0, 7.0, 9.0, 11.0, 12.0]);
        assert_eq!(up.row(3), &[16.0, 17.0, 19.0, 21.0, 23.0, 24.0]);
        // Row 2 is 1/4 of row 0 and 3/4 of row 1 (+12); every other pixel of it.
        let down = downsample2(&up);
        assert_eq!(down.row(1), &[12.0, 15.0, 19.0]);
    }
}
