//! Resizing and the resampling blocks it is made of (also DISK's upsampling).

use rayon::prelude::*;

use super::{GrayImage, RgbImage};

impl GrayImage {
    /// Resized so that the longer side is at most `long_side` (never enlarged), with the scale
    /// factors (original / resized) for x and y. The filter is the `image` crate's `Triangle`
    /// (on values scaled to 0..1, clamped there), which earlier versions called; computed
    /// here in parallel, with the same sums in the same order, so the pixels are the same.
    pub fn resized_to(&self, long_side: u32) -> (GrayImage, f64, f64) {
        let long = self.width.max(self.height);
        if long <= long_side || long_side == 0 {
            return (self.clone(), 1.0, 1.0);
        }
        let s = long_side as f64 / long as f64;
        let w = ((self.width as f64 * s).round() as u32).max(1);
        let h = ((self.height as f64 * s).round() as u32).max(1);
        let data = triangle_resize(&self.data, self.width as usize, self.height as usize, w, h);
        (
            GrayImage {
                width: w,
                height: h,
                data,
            },
            self.width as f64 / w as f64,
            self.height as f64 / h as f64,
        )
    }
}

/// The `image` crate's (0.25) triangle-filter taps from `n` samples to `m`: for each output
/// sample, the first input and the normalized weights, computed in f32 as it computes them.
fn triangle_taps(n: usize, m: usize) -> Vec<(usize, Vec<f32>)> {
    let ratio = n as f32 / m as f32;
    let sratio = if ratio < 1.0 { 1.0 } else { ratio };
    let support = sratio;
    (0..m)
        .map(|o| {
            let input = (o as f32 + 0.5) * ratio;
            let left = ((input - support).floor() as i64).clamp(0, n as i64 - 1);
            let right = ((input + support).ceil() as i64).clamp(left + 1, n as i64);
            let centre = input - 0.5;
            let mut ws: Vec<f32> = (left..right)
                .map(|i| {
                    let x = ((i as f32 - centre) / sratio).abs();
                    if x < 1.0 { 1.0 - x } else { 0.0 }
                })
                .collect();
            let mut sum = 0.0f32;
            for &w in &ws {
                sum += w;
            }
            for w in &mut ws {
                *w /= sum;
            }
            (left as usize, ws)
        })
        .collect()
}

/// `image::imageops::resize(.., FilterType::Triangle)` of a gray image of values 0..255 (as
/// f32 `Luma` of values divided by 255): rows first, then columns, each sum from 0 in tap
/// order, the result clamped to 0..1 and scaled back by 255.
fn triangle_resize(src: &[f32], w: usize, h: usize, nw: u32, nh: u32) -> Vec<f32> {
    let (nw, nh) = (nw as usize, nh as usize);
    let scaled: Vec<f32> = src.par_iter().map(|v| v / 255.0).collect();
    let rows = triangle_taps(h, nh);
    let mut tmp = vec![0f32; w * nh];
    tmp.par_chunks_mut(w)
        .zip(&rows)
        .for_each(|(out, (top, ws))| {
            out.fill(0.0);
            for (i, &wt) in ws.iter().enumerate() {
                let row = &scaled[(top + i) * w..(top + i + 1) * w];
                for (o, &p) in out.iter_mut().zip(row) {
                    *o += p * wt;
                }
            }
        });
    drop(scaled);
    let cols = triangle_taps(w, nw);
    let mut out = vec![0f32; nw * nh];
    out.par_chunks_mut(nw)
        .zip(tmp.par_chunks(w))
        .for_each(|(o, row)| {
            for (v, (left, ws)) in o.iter_mut().zip(&cols) {
                let mut t = 0.0f32;
                for (&p, &wt) in row[*left..].iter().zip(ws) {
                    t += p * wt;
                }
                *v = t.clamp(0.0, 1.0) * 255.0;
            }
        });
    out
}

impl RgbImage {
    /// Resized so that the longer side is `long`, as the original package does (kornia's
    /// `resize(side="long", antialias=True)`): the shorter side is `int(long / aspect)`, a
    /// shrinking axis is first blurred by a Gaussian of sigma `(factor - 1) / 2` (kernel
    /// `max(4 sigma, 3)` rounded up to odd, reflected borders), then bilinear sampling with
    /// PyTorch's `align_corners = false` convention. Returns the image and the scale factors
    /// (resized / original) for x and y.
    pub fn resized_long(&self, long: u32) -> (RgbImage, f32, f32) {
        let (w, plane) = (self.width as usize, (self.width * self.height) as usize);
        resized_long_of(self.width, self.height, long, |c, y, out| {
            out.copy_from_slice(&self.data[c * plane + y * w..c * plane + (y + 1) * w])
        })
        .unwrap_or_else(|| (self.clone(), 1.0, 1.0))
    }

    /// A gray image (values 0..255) as RGB with three equal channels.
    pub fn from_gray(g: &GrayImage) -> Self {
        let plane: Vec<f32> = g.data.iter().map(|v| v / 255.0).collect();
        let mut data = Vec::with_capacity(plane.len() * 3);
        for _ in 0..3 {
            data.extend_from_slice(&plane);
        }
        Self {
            width: g.width,
            height: g.height,
            data,
        }
    }
}

/// [`RgbImage::resized_long`] of a `w x h` image whose channel `c`'s row `y` is written into
/// `out` (`w` values) by `row(c, y, out)`; None when the size does not change.
pub(crate) fn resized_long_of(
    width: u32,
    height: u32,
    long: u32,
    row: impl Fn(usize, usize, &mut [f32]) + Sync,
) -> Option<(RgbImage, f32, f32)> {
    let (w, h) = (width as usize, height as usize);
    let aspect = w as f64 / h as f64;
    let (nw, nh) = if aspect < 1.0 {
        ((long as f64 * aspect) as usize, long as usize)
    } else {
        (long as usize, (long as f64 / aspect) as usize)
    };
    let (nw, nh) = (nw.max(1), nh.max(1));
    if (nw, nh) == (w, h) {
        return None;
    }
    let (fy, fx) = (h as f64 / nh as f64, w as f64 / nw as f64);
    let blur = (fy.max(fx) > 1.0).then(|| {
        let sig = |f: f64| ((f - 1.0) / 2.0).max(0.001);
        let ks = |s: f64| {
            let k = (4.0 * s).max(3.0) as usize;
            if k.is_multiple_of(2) { k + 1 } else { k }
        };
        let (sy, sx) = (sig(fy), sig(fx));
        let (ky, kx) = (
            if h == 1 { 1 } else { ks(sy) },
            if w == 1 { 1 } else { ks(sx) },
        );
        (gaussian_kernel(kx, sx), gaussian_kernel(ky, sy))
    });
    let data = (0..3usize)
        .into_par_iter()
        .flat_map_iter(|c| {
            let p = |y: usize, out: &mut [f32]| row(c, y, out);
            match &blur {
                Some((kx, ky)) => blurred_bilinear(p, w, h, kx, ky, nw, nh),
                None => bilinear_of(p, w, h, nw, nh),
            }
        })
        .collect();
    Some((
        RgbImage {
            width: nw as u32,
            height: nh as u32,
            data,
        },
        nw as f32 / w as f32,
        nh as f32 / h as f32,
    ))
}

/// Reflect-101 border index (`2 1 | 0 1 2 .. n-1 | n-2`, the edge not repeated; OpenCV's
/// default border, PyTorch's "reflect"), for any distance outside.
pub(crate) fn reflect101(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let period = 2 * (n - 1);
    let mut i = i.rem_euclid(period);
    if i >= n {
        i = period - i;
    }
    i as usize
}

/// Normalized Gaussian taps `exp(-x^2 / (2 sigma^2))`, x centered on the middle tap (f32, as
/// kornia computes them).
fn gaussian_kernel(k: usize, sigma: f64) -> Vec<f32> {
    let s = sigma as f32;
    let g: Vec<f32> = (0..k)
        .map(|i| {
            let x = i as f32 - (k / 2) as f32 + if k.is_multiple_of(2) { 0.5 } else { 0.0 };
            (-(x * x) / (2.0 * s * s)).exp()
        })
        .collect();
    let sum: f32 = g.iter().sum();
    g.iter().map(|v| v / sum).collect()
}

/// [`bilinear`] of the plane blurred by [`blur_separable`], the same values, with the blur
/// computed only at the rows and columns the bilinear taps read (about a third of the pixels
/// when shrinking by 3).
fn blurred_bilinear(
    row: impl Fn(usize, &mut [f32]) + Sync,
    w: usize,
    h: usize,
    kx: &[f32],
    ky: &[f32],
    nw: usize,
    nh: usize,
) -> Vec<f32> {
    let (ty, tx) = (bilinear_taps(h, nh), bilinear_taps(w, nw));
    // The source columns and rows read, each once, and where each tap finds its own.
    let used = |taps: &[(usize, usize, f32)], n: usize| -> (Vec<usize>, Vec<usize>) {
        let mut slot = vec![usize::MAX; n];
        let mut list = Vec::new();
        for &(i0, i1, _) in taps {
            for i in [i0, i1] {
                if slot[i] == usize::MAX {
                    slot[i] = list.len();
                    list.push(i);
                }
            }
        }
        (list, slot)
    };
    let (cols, col_slot) = used(&tx, w);
    let (rows, row_slot) = used(&ty, h);
    let (rx, ry) = (kx.len() / 2, (ky.len() / 2) as isize);
    let nc = cols.len();
    // Rows filtered by `kx` (every row: the column pass reads neighbours), along the whole
    // row (vectorized: the used columns are most of them when shrinking by less than 4), then
    // kept at the used columns. Each row is read into the middle of a buffer whose `rx`
    // samples either side are its reflected border.
    let mut tmp = vec![0f32; h * nc];
    tmp.par_chunks_mut(nc.max(1)).enumerate().for_each_init(
        || (vec![0f32; w + 2 * rx], vec![0f32; w]),
        |(padded, full), (y, out)| {
            row(y, &mut padded[rx..rx + w]);
            for j in (0..rx).chain(rx + w..w + 2 * rx) {
                padded[j] = padded[rx + reflect101(j as isize - rx as isize, w)];
            }
            blur_row(padded, kx, full);
            for (o, &x) in out.iter_mut().zip(&cols) {
                *o = full[x];
            }
        },
    );
    // Then columns by `ky`, at the used rows only.
    let mut blurred = vec![0f32; rows.len() * nc];
    blurred
        .par_chunks_mut(nc.max(1))
        .zip(rows.par_iter())
        .for_each(|(row, &y)| {
            for (t, &g) in ky.iter().enumerate() {
                let sy = reflect101(y as isize + t as isize - ry, h);
                for (o, v) in row.iter_mut().zip(&tmp[sy * nc..(sy + 1) * nc]) {
                    *o += g * v;
                }
            }
        });
    let mut out = vec![0f32; nw * nh];
    out.par_chunks_mut(nw).enumerate().for_each(|(y, row)| {
        let (y0, y1, ly) = ty[y];
        let (r0, r1) = (row_slot[y0] * nc, row_slot[y1] * nc);
        for (x, o) in row.iter_mut().enumerate() {
            let (x0, x1, lx) = tx[x];
            let (c0, c1) = (col_slot[x0], col_slot[x1]);
            let top = blurred[r0 + c0] * (1.0 - lx) + blurred[r0 + c1] * lx;
            let bot = blurred[r1 + c0] * (1.0 - lx) + blurred[r1 + c1] * lx;
            *o = top * (1.0 - ly) + bot * ly;
        }
    });
    out
}

crate::kernels::dispatched! {
    /// `out[x] = 0 + g0 padded[x] + g1 padded[x + 1] + ...` (the taps' order of
    /// [`blur_separable`]'s sum, so the same values), `out` being `padded` less the kernel's
    /// width plus one.
    fn blur_row / blur_row_generic(padded: &[f32], g: &[f32], out: &mut [f32]) -> () {
        out.fill(0.0);
        for (t, &gt) in g.iter().enumerate() {
            for (o, &v) in out.iter_mut().zip(&padded[t..]) {
                *o += gt * v;
            }
        }
    }
}

/// Separable filtering of a (h x w) plane with reflected borders (`abcd|cba`): rows by `kx`,
/// then columns by `ky`.
#[cfg(test)]
fn blur_separable(p: &[f32], w: usize, h: usize, kx: &[f32], ky: &[f32]) -> Vec<f32> {
    let reflect = reflect101;
    let (rx, ry) = ((kx.len() / 2) as isize, (ky.len() / 2) as isize);
    let mut tmp = vec![0f32; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let src = &p[y * w..(y + 1) * w];
        for (x, o) in row.iter_mut().enumerate() {
            *o = kx
                .iter()
                .enumerate()
                .map(|(t, &g)| g * src[reflect(x as isize + t as isize - rx, w)])
                .sum();
        }
    });
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (t, &g) in ky.iter().enumerate() {
            let sy = reflect(y as isize + t as isize - ry, h);
            for (o, v) in row.iter_mut().zip(&tmp[sy * w..(sy + 1) * w]) {
                *o += g * v;
            }
        }
    });
    out
}

/// The two source indices of each of `n_out` samples from `n_in` and the second one's weight,
/// PyTorch's `align_corners = false`.
fn bilinear_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let scale = n_in as f32 / n_out as f32;
    (0..n_out)
        .map(|d| {
            let s = (scale * (d as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (s as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, s - i0 as f32)
        })
        .collect()
}

/// Bilinear resampling of a (h x w) plane to (nh x nw), PyTorch's `align_corners = false`:
/// source `max((dst + 0.5) in / out - 0.5, 0)`, the next sample clamped to the last pixel.
pub(crate) fn bilinear(p: &[f32], w: usize, h: usize, nw: usize, nh: usize) -> Vec<f32> {
    bilinear_of(
        |y, out| out.copy_from_slice(&p[y * w..(y + 1) * w]),
        w,
        h,
        nw,
        nh,
    )
}

/// [`bilinear`] of the plane whose row `y` is written into `out` (`w` values) by `row(y, out)`.
fn bilinear_of(
    row: impl Fn(usize, &mut [f32]) + Sync,
    w: usize,
    h: usize,
    nw: usize,
    nh: usize,
) -> Vec<f32> {
    let (ty, tx) = (bilinear_taps(h, nh), bilinear_taps(w, nw));
    let mut out = vec![0f32; nw * nh];
    out.par_chunks_mut(nw).enumerate().for_each_init(
        || (vec![0f32; w], vec![0f32; w]),
        |(r0, r1), (y, dst)| {
            let (y0, y1, ly) = ty[y];
            row(y0, r0);
            row(y1, r1);
            for (x, o) in dst.iter_mut().enumerate() {
                let (x0, x1, lx) = tx[x];
                let top = r0[x0] * (1.0 - lx) + r0[x1] * lx;
                let bot = r1[x0] * (1.0 - lx) + r1[x1] * lx;
                *o = top * (1.0 - ly) + bot * ly;
            }
        },
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_triangle_resize_gives_the_image_crate_s_pixels_exactly() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for (w, h, nw, nh) in [
            (131, 77, 128, 75),
            (97, 61, 30, 19),
            (40, 33, 41, 70),
            (5, 300, 2, 7),
        ] {
            let data: Vec<f32> = (0..w * h)
                .map(|_| rng.gen_range(0..2560) as f32 / 10.0)
                .collect();
            let buf = image::ImageBuffer::<image::Luma<f32>, Vec<f32>>::from_raw(
                w as u32,
                h as u32,
                data.iter().map(|v| v / 255.0).collect(),
            )
            .unwrap();
            let theirs: Vec<f32> =
                image::imageops::resize(&buf, nw, nh, image::imageops::FilterType::Triangle)
                    .into_raw()
                    .into_iter()
                    .map(|v| v * 255.0)
                    .collect();
            let ours = triangle_resize(&data, w, h, nw, nh);
            assert_eq!(ours.len(), theirs.len());
            let differ = ours
                .iter()
                .zip(&theirs)
                .filter(|(a, b)| a.to_bits() != b.to_bits());
            assert_eq!(differ.count(), 0, "{w}x{h} -> {nw}x{nh}");
        }
    }

    #[test]
    fn the_restricted_blur_gives_the_full_blurs_samples_exactly() {
        let (w, h) = (97, 61);
        let p: Vec<f32> = (0..w * h)
            .map(|i| ((i * 7919) % 1013) as f32 / 1013.0)
            .collect();
        for (nw, nh, kx, ky) in [(31, 20, 5, 5), (40, 61, 7, 1), (97, 13, 1, 9), (1, 1, 3, 3)] {
            let (gx, gy) = (gaussian_kernel(kx, 1.3), gaussian_kernel(ky, 0.8));
            let full = bilinear(&blur_separable(&p, w, h, &gx, &gy), w, h, nw, nh);
            let fast = blurred_bilinear(
                |y, out| out.copy_from_slice(&p[y * w..(y + 1) * w]),
                w,
                h,
                &gx,
                &gy,
                nw,
                nh,
            );
            assert_eq!(full.len(), fast.len());
            for (a, b) in full.iter().zip(&fast) {
                assert_eq!(a.to_bits(), b.to_bits(), "{nw}x{nh}");
            }
        }
    }
}
