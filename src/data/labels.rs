//! Ground-truth labels of a pair related by a homography (the paper's rule): a keypoint pair
//! matches when each is the other's nearest reprojection (under H and H^-1) within 3 px; a
//! keypoint whose nearest reprojection is farther than 5 px is unmatched (dustbin); keypoints in
//! between are ignored by the loss.

use crate::geometry::{Mat3, apply_h, invert};

/// Distance thresholds of the labelling rule.
pub const MATCH_PX: f64 = 3.0;
pub const UNMATCHED_PX: f64 = 5.0;

/// Labels of one pair.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Labels {
    /// (i, j) ground-truth matches.
    pub matches: Vec<(usize, usize)>,
    /// Keypoints of image 0 that go to the dustbin.
    pub unmatched0: Vec<usize>,
    /// Keypoints of image 1 that go to the dustbin.
    pub unmatched1: Vec<usize>,
}

fn nearest(p: [f64; 2], pts: &[[f32; 2]]) -> (usize, f64) {
    let mut best = (0, f64::INFINITY);
    for (j, q) in pts.iter().enumerate() {
        let d = (p[0] - q[0] as f64).powi(2) + (p[1] - q[1] as f64).powi(2);
        if d < best.1 {
            best = (j, d);
        }
    }
    (best.0, best.1.sqrt())
}

/// Labels for keypoints `k0` of view 0 and `k1` of view 1, with `h` mapping view 0 to view 1.
pub fn label(k0: &[[f32; 2]], k1: &[[f32; 2]], h: &Mat3) -> Labels {
    let hi = invert(h).unwrap_or([[f64::NAN; 3]; 3]);
    let p = |k: [f32; 2]| [k[0] as f64, k[1] as f64];
    let fw: Vec<(usize, f64)> = k0.iter().map(|&k| nearest(apply_h(h, p(k)), k1)).collect();
    let bw: Vec<(usize, f64)> = k1
        .iter()
        .map(|&k| nearest(apply_h(&hi, p(k)), k0))
        .collect();
    let mut out = Labels::default();
    for (i, &(j, d)) in fw.iter().enumerate() {
        if d <= MATCH_PX && !k1.is_empty() && bw[j].0 == i && bw[j].1 <= MATCH_PX {
            out.matches.push((i, j));
        } else if d > UNMATCHED_PX || !d.is_finite() {
            out.unmatched0.push(i);
        }
    }
    for (j, &(_, d)) in bw.iter().enumerate() {
        let matched = out.matches.iter().any(|&(_, mj)| mj == j);
        if !matched && (d > UNMATCHED_PX || !d.is_finite()) {
            out.unmatched1.push(j);
        }
    }
    out
}
