//! The descriptor (Lowe 2004, section 6, as OpenCV 4 computes it): gradients in a window
//! rotated to the keypoint's orientation, weighted by a Gaussian of half the window, spread by
//! trilinear interpolation into 4 x 4 cells of 8 orientation bins, normalized, clipped at 0.2,
//! normalized again and scaled to 0..255 integers (OpenCV's float descriptors are integers).

use super::gradient::weighted_gradients_portable;
use super::pyramid::{Plane, cv_round};

pub const D: usize = 4;
pub const N: usize = 8;
/// Descriptor length: `D * D * N` = 128.
pub const DESCR_LEN: usize = D * D * N;
const SCL_FCTR: f32 = 3.0;
const MAG_THR: f32 = 0.2;
const INT_FCTR: f32 = 512.0;
const HIST_LEN: usize = (D + 2) * (D + 2) * (N + 2);

/// Per-thread buffers, reused from keypoint to keypoint: the window's samples as columns.
#[derive(Default)]
pub(crate) struct Scratch {
    dx: Vec<f32>,
    dy: Vec<f32>,
    rbin: Vec<f32>,
    cbin: Vec<f32>,
    /// The Gaussian weight's exponent, then the weighted magnitude.
    w: Vec<f32>,
    ori: Vec<f32>,
    hist: Vec<f32>,
}

impl Scratch {
    fn clear(&mut self) {
        for v in [
            &mut self.dx,
            &mut self.dy,
            &mut self.rbin,
            &mut self.cbin,
            &mut self.w,
        ] {
            v.clear();
        }
    }
}

/// Spreads each sample into the `(D + 2) x (D + 2) x (N + 2)` histogram by trilinear
/// interpolation.
#[inline(always)]
fn accumulate(rbin: &[f32], cbin: &[f32], ori: &[f32], mag: &[f32], angle: f32, hist: &mut [f32]) {
    let bins_per_rad = N as f32 / 360.0;
    let (row, cell) = ((D + 2) * (N + 2), N + 2);
    for (((&rbin, &cbin), &ori_k), &mag) in rbin.iter().zip(cbin).zip(ori).zip(mag) {
        let obin = (ori_k - angle) * bins_per_rad;
        let (r0, c0, o0) = (rbin.floor(), cbin.floor(), obin.floor());
        let (rbin, cbin, obin) = (rbin - r0, cbin - c0, obin - o0);
        let (r0, c0, mut o0) = (r0 as i64, c0 as i64, o0 as i64);
        if o0 < 0 {
            o0 += N as i64;
        }
        if o0 >= N as i64 {
            o0 -= N as i64;
        }
        // Trilinear weights as OpenCV forms them: each split is (v - v t, v t).
        let split = |v: f32, t: f32| {
            let hi = v * t;
            (v - hi, hi)
        };
        let idx = (((r0 + 1) * (D as i64 + 2) + c0 + 1) * (N as i64 + 2) + o0) as usize;
        let (v_r0, v_r1) = split(mag, rbin);
        for (dr, v_r) in [(0, v_r0), (row, v_r1)] {
            let (v_c0, v_c1) = split(v_r, cbin);
            for (dc, v_rc) in [(0, v_c0), (cell, v_c1)] {
                let (v_o0, v_o1) = split(v_rc, obin);
                hist[idx + dr + dc] += v_o0;
                hist[idx + dr + dc + 1] += v_o1;
            }
        }
    }
}

dispatched! {
/// The descriptor at `pt` (pixels of the octave image `img`) with orientation `ori` (degrees,
/// the gradient's) and scale `scl` (half the keypoint's size in octave pixels), into `dst`.
pub(crate) fn describe / describe_portable(
    img: &Plane,
    pt: [f32; 2],
    ori: f32,
    scl: f32,
    s: &mut Scratch,
    dst: &mut [f32],
) -> () {
    let (px, py) = (cv_round(pt[0] as f64), cv_round(pt[1] as f64));
    let rad = ori * (std::f64::consts::PI / 180.0) as f32;
    let (mut cos_t, mut sin_t) = (rad.cos(), rad.sin());
    let exp_scale = -1.0 / (D as f32 * D as f32 * 0.5);
    let hist_width = SCL_FCTR * scl;
    let radius = cv_round((hist_width * std::f32::consts::SQRT_2 * (D as f32 + 1.0) * 0.5) as f64);
    let (rows, cols) = (img.h as i64, img.w as i64);
    let radius = radius.min(((cols * cols + rows * rows) as f64).sqrt() as i64);
    cos_t /= hist_width;
    sin_t /= hist_width;
    let half = (D / 2) as f32 - 0.5;
    s.clear();
    // Rows and columns outside the image's interior hold no sample.
    let (i0, i1) = ((1 - py).max(-radius), (rows - 2 - py).min(radius));
    let (j0, j1) = ((1 - px).max(-radius), (cols - 2 - px).min(radius));
    let inside = |i: i64, j: i64| {
        let c_rot = j as f32 * cos_t - i as f32 * sin_t;
        let r_rot = j as f32 * sin_t + i as f32 * cos_t;
        let (rbin, cbin) = (r_rot + half, c_rot + half);
        rbin > -1.0 && rbin < D as f32 && cbin > -1.0 && cbin < D as f32
    };
    for i in i0..=i1 {
        // The samples of a row inside the rotated square are one run of columns (the square
        // is convex): find its ends, then take the run whole.
        let Some(lo) = (j0..=j1).find(|&j| inside(i, j)) else {
            continue;
        };
        let hi = (lo..=j1).rev().find(|&j| inside(i, j)).unwrap_or(lo);
        let ru = (py + i) as usize;
        let (a, b) = ((px + lo) as usize, (px + hi) as usize + 1);
        let (above, here, below) = (img.row(ru - 1), img.row(ru), img.row(ru + 1));
        s.dx
            .extend(here[a + 1..b + 1].iter().zip(&here[a - 1..b - 1]).map(|(p, q)| p - q));
        s.dy
            .extend(above[a..b].iter().zip(&below[a..b]).map(|(p, q)| p - q));
        let (ic, is) = (i as f32 * cos_t, i as f32 * sin_t);
        let c_rot = |j: i64| j as f32 * cos_t - is;
        let r_rot = |j: i64| j as f32 * sin_t + ic;
        s.rbin.extend((lo..=hi).map(|j| r_rot(j) + half));
        s.cbin.extend((lo..=hi).map(|j| c_rot(j) + half));
        s.w.extend((lo..=hi).map(|j| {
            let (c, r) = (c_rot(j), r_rot(j));
            (c * c + r * r) * exp_scale
        }));
    }
    s.ori.resize(s.dx.len(), 0.0);
    weighted_gradients_portable(&s.dx, &s.dy, &mut s.w, &mut s.ori);
    s.hist.clear();
    s.hist.resize(HIST_LEN, 0.0);
    accumulate(&s.rbin, &s.cbin, &s.ori, &s.w, ori, &mut s.hist);
    let hist = &mut s.hist;
    for i in 0..D {
        for j in 0..D {
            let idx = ((i + 1) * (D + 2) + (j + 1)) * (N + 2);
            hist[idx] += hist[idx + N];
            hist[idx + 1] += hist[idx + N + 1];
            dst[(i * D + j) * N..(i * D + j + 1) * N].copy_from_slice(&hist[idx..idx + N]);
        }
    }
    let nrm2: f32 = dst.iter().map(|v| v * v).sum();
    let thr = nrm2.sqrt() * MAG_THR;
    let mut nrm2 = 0f32;
    for v in dst.iter_mut() {
        *v = v.min(thr);
        nrm2 += *v * *v;
    }
    let scale = INT_FCTR / nrm2.sqrt().max(f32::EPSILON);
    for v in dst.iter_mut() {
        // saturate_cast<uchar>: round to nearest even, clamp to 0..255.
        *v = (*v * scale).round_ties_even().clamp(0.0, 255.0);
    }
}
}
