//! Resizing and the resampling blocks it is made of (also DISK's upsampling).

use rayon::prelude::*;

use super::{GrayImage, RgbImage};

impl GrayImage {
    /// Resized so that the longer side is at most `long_side` (never enlarged), with the scale
    /// factors (original / resized) for x and y.
    pub fn resized_to(&self, long_side: u32) -> (GrayImage, f64, f64) {
        let long = self.width.max(self.height);
        if long <= long_side || long_side == 0 {
            return (self.clone(), 1.0, 1.0);
        }
        let s = long_side as f64 / long as f64;
        let w = ((self.width as f64 * s).round() as u32).max(1);
        let h = ((self.height as f64 * s).round() as u32).max(1);
        // The image crate clamps f32 pixels to 0..1 when resizing.
        let buf = image::ImageBuffer::<image::Luma<f32>, Vec<f32>>::from_raw(
            self.width,
            self.height,
            self.data.iter().map(|v| v / 255.0).collect(),
        )
        .expect("buffer matches the size");
        let r = image::imageops::resize(&buf, w, h, image::imageops::FilterType::Triangle);
        (
            GrayImage {
                width: w,
                height: h,
                data: r.into_raw().into_iter().map(|v| v * 255.0).collect(),
            },
            self.width as f64 / w as f64,
            self.height as f64 / h as f64,
        )
    }
}

impl RgbImage {
    /// Resized so that the longer side is `long`, as the original package does (kornia's
    /// `resize(side="long", antialias=True)`): the shorter side is `int(long / aspect)`, a
    /// shrinking axis is first blurred by a Gaussian of sigma `(factor - 1) / 2` (kernel
    /// `max(4 sigma, 3)` rounded up to odd, reflected borders), then bilinear sampling with
    /// PyTorch's `align_corners = false` convention. Returns the image and the scale factors
    /// (resized / original) for x and y.
    pub fn resized_long(&self, long: u32) -> (RgbImage, f32, f32) {
        let (w, h) = (self.width as usize, self.height as usize);
        let aspect = w as f64 / h as f64;
        let (nw, nh) = if aspect < 1.0 {
            ((long as f64 * aspect) as usize, long as usize)
        } else {
            (long as usize, (long as f64 / aspect) as usize)
        };
        let (nw, nh) = (nw.max(1), nh.max(1));
        if (nw, nh) == (w, h) {
            return (self.clone(), 1.0, 1.0);
        }
        let (fy, fx) = (h as f64 / nh as f64, w as f64 / nw as f64);
        let plane = w * h;
        let mut data = Vec::with_capacity(nw * nh * 3);
        for c in 0..3 {
            let mut p = self.data[c * plane..(c + 1) * plane].to_vec();
            if fy.max(fx) > 1.0 {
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
                p = blur_separable(&p, w, h, &gaussian_kernel(kx, sx), &gaussian_kernel(ky, sy));
            }
            data.extend(bilinear(&p, w, h, nw, nh));
        }
        (
            RgbImage {
                width: nw as u32,
                height: nh as u32,
                data,
            },
            nw as f32 / w as f32,
            nh as f32 / h as f32,
        )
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

/// Separable filtering of a (h x w) plane with reflected borders (`abcd|cba`): rows by `kx`,
/// then columns by `ky`.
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

/// Bilinear resampling of a (h x w) plane to (nh x nw), PyTorch's `align_corners = false`:
/// source `max((dst + 0.5) in / out - 0.5, 0)`, the next sample clamped to the last pixel.
pub(crate) fn bilinear(p: &[f32], w: usize, h: usize, nw: usize, nh: usize) -> Vec<f32> {
    let taps = |n_in: usize, n_out: usize| -> Vec<(usize, usize, f32)> {
        let scale = n_in as f32 / n_out as f32;
        (0..n_out)
            .map(|d| {
                let s = (scale * (d as f32 + 0.5) - 0.5).max(0.0);
                let i0 = (s as usize).min(n_in - 1);
                let i1 = (i0 + 1).min(n_in - 1);
                (i0, i1, s - i0 as f32)
            })
            .collect()
    };
    let (ty, tx) = (taps(h, nh), taps(w, nw));
    let mut out = vec![0f32; nw * nh];
    out.par_chunks_mut(nw).enumerate().for_each(|(y, row)| {
        let (y0, y1, ly) = ty[y];
        for (x, o) in row.iter_mut().enumerate() {
            let (x0, x1, lx) = tx[x];
            let top = p[y0 * w + x0] * (1.0 - lx) + p[y0 * w + x1] * lx;
            let bot = p[y1 * w + x0] * (1.0 - lx) + p[y1 * w + x1] * lx;
            *o = top * (1.0 - ly) + bot * ly;
        }
    });
    out
}
