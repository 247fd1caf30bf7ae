//! Keypoints (Lowe 2004, sections 4-5, as OpenCV 4 computes them): extrema of the difference of
//! Gaussians over their 26 neighbors, refined to sub-pixel and sub-scale position by the
//! quadratic fit (Lowe's equation 3), rejected at low contrast (equation 3's value) or on edges
//! (the Hessian's trace / determinant ratio, equation 4), then one keypoint per dominant
//! gradient orientation (a 36-bin histogram, peaks at 80 % of the highest, parabola fitted).

use rayon::prelude::*;

use super::SiftParams;
use super::gradient::weighted_gradients;
use super::pyramid::{Dog, Octave, Plane, cv_round};

/// Pixels this close to an octave's border are not searched.
pub(crate) const IMG_BORDER: usize = 5;
const MAX_INTERP_STEPS: usize = 5;
const ORI_HIST_BINS: usize = 36;
const ORI_SIG_FCTR: f32 = 1.5;
const ORI_RADIUS: f32 = 3.0 * ORI_SIG_FCTR;
const ORI_PEAK_RATIO: f32 = 0.8;

/// A keypoint in OpenCV's terms: `x, y` in pixels of the octave-0 image (the doubled image
/// while detecting), `size` its diameter, `angle` in degrees (OpenCV's convention, 360 minus
/// the gradient angle), `octave` packed as OpenCV packs it (octave | layer << 8 | sub-layer
/// << 16).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SiftKeypoint {
    pub x: f32,
    pub y: f32,
    pub size: f32,
    pub angle: f32,
    pub response: f32,
    pub octave: i32,
}

impl SiftKeypoint {
    /// The octave (as stored: -1 is the doubled image), the layer, and the factor from
    /// keypoint pixels to that octave's pixels.
    pub fn unpack_octave(&self) -> (i32, usize, f32) {
        let o = self.octave & 255;
        let o = if o < 128 { o } else { -128 | o };
        let layer = ((self.octave >> 8) & 255) as usize;
        let scale = if o >= 0 {
            1.0 / (1 << o) as f32
        } else {
            (1 << -o) as f32
        };
        (o, layer, scale)
    }
}

/// Every keypoint of octave `o`, one per orientation, in the order of (layer, row, column,
/// orientation bin).
pub(crate) fn keypoints(oct: &Octave, o: usize, p: &SiftParams) -> Vec<SiftKeypoint> {
    let threshold = (0.5 * p.contrast_threshold / p.layers as f64 * 255.0).floor() as f32;
    let mut out = Vec::new();
    for layer in 1..=p.layers {
        let img = oct.dog(layer);
        if img.w <= 2 * IMG_BORDER || img.h <= 2 * IMG_BORDER {
            continue;
        }
        let rows: Vec<Vec<SiftKeypoint>> = (IMG_BORDER..img.h - IMG_BORDER)
            .into_par_iter()
            .with_min_len(4)
            .map_init(OriScratch::default, |s, r| {
                row_keypoints(oct, p, o, layer, r, threshold, s)
            })
            .collect();
        out.extend(rows.into_iter().flatten());
    }
    out
}

dispatched! {
    /// `mask[k]` = 1 where the difference of Gaussians at column `k + 1` of the middle row
    /// passes the in-plane half of the extremum test: above `thr` and >= its 8 neighbors, or
    /// below `-thr` and <= them. The differences are taken here, `hi[i] - lo[i]` for the rows
    /// above, at and below, as [`Dog::at`] takes them.
    fn plane_candidates / plane_candidates_portable(
        lo: [&[f32]; 3],
        hi: [&[f32]; 3],
        thr: f32,
        mask: &mut [u8],
    ) -> () {
        let n = lo[1].len() - 2;
        let d = |r: usize, o: usize| {
            let (l, h) = (&lo[r][o..o + n], &hi[r][o..o + n]);
            move |k: usize| h[k] - l[k]
        };
        let (a0, a1, a2) = (d(0, 0), d(0, 1), d(0, 2));
        let (h0, h1, h2) = (d(1, 0), d(1, 1), d(1, 2));
        let (b0, b1, b2) = (d(2, 0), d(2, 1), d(2, 2));
        let mask = &mut mask[..n];
        let mx = |a: f32, b: f32| if a > b { a } else { b };
        let mn = |a: f32, b: f32| if a < b { a } else { b };
        for (k, m) in mask.iter_mut().enumerate() {
            let (a0, a1, a2, h0, h2, b0, b1, b2) =
                (a0(k), a1(k), a2(k), h0(k), h2(k), b0(k), b1(k), b2(k));
            let hi = mx(mx(mx(a0, a1), mx(a2, h0)), mx(mx(h2, b0), mx(b1, b2)));
            let lo = mn(mn(mn(a0, a1), mn(a2, h0)), mn(mn(h2, b0), mn(b1, b2)));
            let v = h1(k);
            *m = (((v > thr) & (v >= hi)) | ((v < -thr) & (v <= lo))) as u8;
        }
    }
}

/// The other half of the test: `v` against the 9 samples around (`r`, `c`) in the layers
/// below and above.
#[inline]
fn beats_neighbor_layers(prev: Dog, next: Dog, r: usize, c: usize, v: f32) -> bool {
    for y in r - 1..=r + 1 {
        for x in c - 1..=c + 1 {
            let (p, q) = (prev.at(x, y), next.at(x, y));
            let beaten = if v > 0.0 {
                v >= p && v >= q
            } else {
                v <= p && v <= q
            };
            if !beaten {
                return false;
            }
        }
    }
    true
}

fn row_keypoints(
    oct: &Octave,
    p: &SiftParams,
    o: usize,
    layer: usize,
    r: usize,
    threshold: f32,
    scratch: &mut OriScratch,
) -> Vec<SiftKeypoint> {
    let (prev, cur, next) = (oct.dog(layer - 1), oct.dog(layer), oct.dog(layer + 1));
    fn rows(g: &Plane, r: usize) -> [&[f32]; 3] {
        [g.row(r - 1), g.row(r), g.row(r + 1)]
    }
    let mut out = Vec::new();
    let mut hist = [0f32; ORI_HIST_BINS];
    scratch.mask.resize(cur.w, 0);
    plane_candidates(
        rows(&oct.gauss[layer], r),
        rows(&oct.gauss[layer + 1], r),
        threshold,
        &mut scratch.mask,
    );
    // Candidates are rare: skip the mask eight columns at a time.
    scratch.columns.clear();
    let mask = &scratch.mask[IMG_BORDER - 1..cur.w - IMG_BORDER - 1];
    for (wi, word) in mask.chunks(8).enumerate() {
        if word.iter().any(|&m| m != 0) {
            let c0 = IMG_BORDER + wi * 8;
            scratch
                .columns
                .extend((0..word.len()).filter(|&k| word[k] != 0).map(|k| c0 + k));
        }
    }
    let columns = std::mem::take(&mut scratch.columns);
    for &c in &columns {
        let v = cur.at(c, r);
        if !beats_neighbor_layers(prev, next, r, c, v) {
            continue;
        }
        let Some((kpt, layer1, r1, c1)) = refine(oct, p, o, layer, r, c) else {
            continue;
        };
        let scl_octv = kpt.size * 0.5 / (1 << o) as f32;
        let omax = orientation_histogram(
            &oct.gauss[layer1],
            c1,
            r1,
            cv_round((ORI_RADIUS * scl_octv) as f64),
            ORI_SIG_FCTR * scl_octv,
            scratch,
            &mut hist,
        );
        let mag_thr = omax * ORI_PEAK_RATIO;
        let n = ORI_HIST_BINS;
        for j in 0..n {
            let l = if j > 0 { j - 1 } else { n - 1 };
            let r2 = if j < n - 1 { j + 1 } else { 0 };
            if hist[j] > hist[l] && hist[j] > hist[r2] && hist[j] >= mag_thr {
                let mut bin =
                    j as f32 + 0.5 * (hist[l] - hist[r2]) / (hist[l] - 2.0 * hist[j] + hist[r2]);
                bin = if bin < 0.0 {
                    n as f32 + bin
                } else if bin >= n as f32 {
                    bin - n as f32
                } else {
                    bin
                };
                let mut angle = 360.0 - (360.0 / n as f32) * bin;
                if (angle - 360.0).abs() < f32::EPSILON {
                    angle = 0.0;
                }
                out.push(SiftKeypoint { angle, ..kpt });
            }
        }
    }
    scratch.columns = columns;
    out
}

/// The quadratic fit around the extremum at (`layer`, `r`, `c`) of octave `o`, moved to the
/// neighbor pixel while the offset exceeds half a pixel (at most 5 times); None when it leaves
/// the octave, does not converge, has low contrast or lies on an edge. Returns the keypoint
/// (without angle) and the final integer layer, row and column.
fn refine(
    oct: &Octave,
    p: &SiftParams,
    o: usize,
    mut layer: usize,
    r: usize,
    c: usize,
) -> Option<(SiftKeypoint, usize, usize, usize)> {
    let layers = p.layers;
    let (mut r, mut c) = (r as i64, c as i64);
    let (mut xi, mut xr, mut xc) = (0f32, 0f32, 0f32);
    let mut converged = false;
    for _ in 0..MAX_INTERP_STEPS {
        let g = Derivatives::at(oct, layer, r as usize, c as usize);
        let h = [
            [g.dxx, g.dxy, g.dxs],
            [g.dxy, g.dyy, g.dys],
            [g.dxs, g.dys, g.dss],
        ];
        let x = solve3(&h, &g.d);
        (xi, xr, xc) = (-x[2], -x[1], -x[0]);
        if xi.abs() < 0.5 && xr.abs() < 0.5 && xc.abs() < 0.5 {
            converged = true;
            break;
        }
        let big = (i32::MAX / 3) as f32;
        if xi.abs() > big || xr.abs() > big || xc.abs() > big {
            return None;
        }
        c += cv_round(xc as f64);
        r += cv_round(xr as f64);
        let l = layer as i64 + cv_round(xi as f64);
        let b = IMG_BORDER as i64;
        let img = oct.dog(layer);
        if l < 1
            || l > layers as i64
            || c < b
            || c >= img.w as i64 - b
            || r < b
            || r >= img.h as i64 - b
        {
            return None;
        }
        layer = l as usize;
    }
    if !converged {
        return None;
    }
    let (ru, cu) = (r as usize, c as usize);
    let g = Derivatives::at(oct, layer, ru, cu);
    let t = g.d[0] * xc + g.d[1] * xr + g.d[2] * xi;
    let contr = g.v * IMG_SCALE + t * 0.5;
    if contr.abs() * (layers as f32) < p.contrast_threshold as f32 {
        return None;
    }
    let (dxx, dyy, dxy) = (g.dxx, g.dyy, g.dxy);
    let (tr, det) = (dxx + dyy, dxx * dyy - dxy * dxy);
    let e = p.edge_threshold as f32;
    if det <= 0.0 || tr * tr * e >= (e + 1.0) * (e + 1.0) * det {
        return None;
    }
    let scale = (1 << o) as f32;
    let kpt = SiftKeypoint {
        x: (c as f32 + xc) * scale,
        y: (r as f32 + xr) * scale,
        size: p.sigma as f32 * 2f32.powf((layer as f32 + xi) / layers as f32) * scale * 2.0,
        angle: 0.0,
        response: contr.abs(),
        octave: o as i32
            + ((layer as i32) << 8)
            + ((cv_round(((xi + 0.5) * 255.0) as f64) as i32) << 16),
    };
    Some((kpt, layer, ru, cu))
}

const IMG_SCALE: f32 = 1.0 / 255.0;

/// The value, gradient and Hessian of the difference of Gaussians at a sample (central
/// differences, scaled to intensities in 0..1, as OpenCV's `adjustLocalExtrema`).
struct Derivatives {
    v: f32,
    d: [f32; 3],
    dxx: f32,
    dyy: f32,
    dss: f32,
    dxy: f32,
    dxs: f32,
    dys: f32,
}

impl Derivatives {
    fn at(oct: &Octave, layer: usize, r: usize, c: usize) -> Self {
        const DERIV: f32 = IMG_SCALE * 0.5;
        const SECOND: f32 = IMG_SCALE;
        const CROSS: f32 = IMG_SCALE * 0.25;
        let (img, prev, next) = (oct.dog(layer), oct.dog(layer - 1), oct.dog(layer + 1));
        let at = |p: Dog, dy: isize, dx: isize| {
            p.at((c as isize + dx) as usize, (r as isize + dy) as usize)
        };
        let v = img.at(c, r);
        let v2 = v * 2.0;
        Derivatives {
            v,
            d: [
                (at(img, 0, 1) - at(img, 0, -1)) * DERIV,
                (at(img, 1, 0) - at(img, -1, 0)) * DERIV,
                (next.at(c, r) - prev.at(c, r)) * DERIV,
            ],
            dxx: (at(img, 0, 1) + at(img, 0, -1) - v2) * SECOND,
            dyy: (at(img, 1, 0) + at(img, -1, 0) - v2) * SECOND,
            dss: (next.at(c, r) + prev.at(c, r) - v2) * SECOND,
            dxy: (at(img, 1, 1) - at(img, 1, -1) - at(img, -1, 1) + at(img, -1, -1)) * CROSS,
            dxs: (at(next, 0, 1) - at(next, 0, -1) - at(prev, 0, 1) + at(prev, 0, -1)) * CROSS,
            dys: (at(next, 1, 0) - at(next, -1, 0) - at(prev, 1, 0) + at(prev, -1, 0)) * CROSS,
        }
    }
}

/// `h x = d` by Cramer's rule (OpenCV's 3x3 `solve`), zero when `h` is singular.
fn solve3(h: &[[f32; 3]; 3], d: &[f32; 3]) -> [f32; 3] {
    let det = |m: &[[f32; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let dd = det(h) as f64;
    if dd == 0.0 {
        return [0.0; 3];
    }
    let inv = (1.0 / dd) as f32;
    let mut x = [0f32; 3];
    for (k, xk) in x.iter_mut().enumerate() {
        let mut m = *h;
        for row in 0..3 {
            m[row][k] = d[row];
        }
        *xk = det(&m) * inv;
    }
    x
}

dispatched! {
    /// Adds each sample's weighted magnitude to its nearest of the 36 orientation bins
    /// (`temp[2..38]`, two guard bins each side).
    fn bin_orientations / bin_orientations_portable(ori: &[f32], mag: &[f32], temp: &mut [f32]) -> () {
        let n = ORI_HIST_BINS as f32;
        for (&o, &m) in ori.iter().zip(mag) {
            let mut bin = ((n / 360.0) * o).round_ties_even();
            if bin >= n {
                bin -= n;
            }
            if bin < 0.0 {
                bin += n;
            }
            temp[bin as usize + 2] += m;
        }
    }
}

/// Per-task buffers: a row's extremum mask and candidate columns; for the orientation
/// histograms, the disc's samples as columns.
#[derive(Default)]
pub(crate) struct OriScratch {
    mask: Vec<u8>,
    columns: Vec<usize>,
    dx: Vec<f32>,
    dy: Vec<f32>,
    w: Vec<f32>,
    ori: Vec<f32>,
}

/// The smoothed 36-bin histogram of gradient orientations (weighted by magnitude and a
/// Gaussian of `sigma`) in the square of `radius` around (`x`, `y`); returns its maximum.
fn orientation_histogram(
    img: &Plane,
    x: usize,
    y: usize,
    radius: i64,
    sigma: f32,
    s: &mut OriScratch,
    hist: &mut [f32; ORI_HIST_BINS],
) -> f32 {
    let n = ORI_HIST_BINS;
    let expf_scale = -1.0 / (2.0 * sigma * sigma);
    let (rows, cols) = (img.h as i64, img.w as i64);
    let (x, y) = (x as i64, y as i64);
    s.dx.clear();
    s.dy.clear();
    s.w.clear();
    // OpenCV's window: rows and columns 1..size-2 of the image.
    let (i0, i1) = ((1 - y).max(-radius), (rows - 2 - y).min(radius));
    let (j0, j1) = ((1 - x).max(-radius), (cols - 2 - x).min(radius));
    if j0 <= j1 {
        let (a, b) = ((x + j0) as usize, (x + j1) as usize + 1);
        for i in i0..=i1 {
            let yu = (y + i) as usize;
            let (above, here, below) = (img.row(yu - 1), img.row(yu), img.row(yu + 1));
            s.dx.extend(
                here[a + 1..b + 1]
                    .iter()
                    .zip(&here[a - 1..b - 1])
                    .map(|(p, q)| p - q),
            );
            s.dy.extend(above[a..b].iter().zip(&below[a..b]).map(|(p, q)| p - q));
            s.w.extend((j0..=j1).map(|j| ((i * i + j * j) as f32) * expf_scale));
        }
    }
    s.ori.resize(s.dx.len(), 0.0);
    weighted_gradients(&s.dx, &s.dy, &mut s.w, &mut s.ori);
    let mut temp = [0f32; ORI_HIST_BINS + 4];
    bin_orientations(&s.ori, &s.w, &mut temp);
    temp[1] = temp[n + 1];
    temp[0] = temp[n];
    temp[n + 2] = temp[2];
    temp[n + 3] = temp[3];
    let mut maxval = f32::NEG_INFINITY;
    for (i, h) in hist.iter_mut().enumerate() {
        let t = |k: usize| temp[k];
        *h = (t(i) + t(i + 4)) * (1.0 / 16.0)
            + (t(i + 1) + t(i + 3)) * (4.0 / 16.0)
            + t(i + 2) * (6.0 / 16.0);
        maxval = maxval.max(*h);
    }
    maxval
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cramer_solves_and_singular_gives_zero() {
        let h = [[2.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 4.0]];
        let x = solve3(&h, &[1.0, 2.0, 3.0]);
        for r in 0..3 {
            let v: f32 = (0..3).map(|k| h[r][k] * x[k]).sum();
            assert!((v - [1.0, 2.0, 3.0][r]).abs() < 1e-5);
        }
        assert_eq!(
            solve3(
                &[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]],
                &[1.0; 3]
            ),
            [0.0; 3]
        );
    }

    #[test]
    fn octaves_unpack_as_packed() {
        let k = SiftKeypoint {
            x: 0.0,
            y: 0.0,
            size: 1.0,
            angle: 0.0,
            response: 0.0,
            octave: 255 | (2 << 8) | (77 << 16),
        };
        assert_eq!(k.unpack_octave(), (-1, 2, 2.0));
        let k = SiftKeypoint {
            octave: 3 | (1 << 8),
            ..k
        };
        assert_eq!(k.unpack_octave(), (3, 1, 0.125));
    }
}
