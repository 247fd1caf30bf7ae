//! DKD, ALIKED's keypoint detection on the score map: non-maximum suppression, the choice of the
//! strongest maxima, and their sub-pixel refinement.

use rayon::prelude::*;

use super::layers::grid_sample;

/// Max over a `(2 r + 1)` window (stride 1, -inf padding), separably.
pub(super) fn max_pool(x: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut rows = vec![0f32; w * h];
    rows.par_chunks_mut(w)
        .zip(x.par_chunks(w))
        .for_each(|(out, src)| row_max(src, r, out));
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, o)| {
        let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
        o.copy_from_slice(&rows[a * w..(a + 1) * w]);
        for yy in a + 1..=b {
            for (v, s) in o.iter_mut().zip(&rows[yy * w..(yy + 1) * w]) {
                *v = v.max(*s);
            }
        }
    });
    out
}

crate::kernels::dispatched! {
    /// `out[x]` = the max of `src` over `x - r ..= x + r` (inside the row), as shifted
    /// element-wise maxima (vectorized; the max of the same values in any order).
    fn row_max / row_max_generic(src: &[f32], r: usize, out: &mut [f32]) -> () {
        let w = src.len();
        out.copy_from_slice(src);
        for d in 1..=r.min(w.saturating_sub(1)) {
            for (o, &v) in out[d..].iter_mut().zip(&src[..w - d]) {
                *o = o.max(v);
            }
            for (o, &v) in out[..w - d].iter_mut().zip(&src[d..]) {
                *o = o.max(v);
            }
        }
    }
}

/// DKD's keypoint choice: `simple_nms` (maxima, then two rounds of suppressing their windows
/// and admitting the maxima of what is left), the border of width `r` cleared, scores above
/// `threshold` (above the map's mean when none is), and at most `limit`: raster order, or the
/// `limit` highest (descending) when there are more. Flat pixel indices.
pub(super) fn dkd_select(
    score: &[f32],
    w: usize,
    h: usize,
    r: usize,
    threshold: f32,
    limit: usize,
) -> Vec<usize> {
    let pooled = max_pool(score, w, h, r);
    let mut max_mask: Vec<bool> = score.iter().zip(&pooled).map(|(s, p)| s == p).collect();
    for _ in 0..2 {
        let as_f: Vec<f32> = max_mask.iter().map(|&m| m as u8 as f32).collect();
        let supp: Vec<bool> = max_pool(&as_f, w, h, r).iter().map(|&v| v > 0.0).collect();
        let supp_scores: Vec<f32> = score
            .iter()
            .zip(&supp)
            .map(|(&s, &m)| if m { 0.0 } else { s })
            .collect();
        let pooled = max_pool(&supp_scores, w, h, r);
        for i in 0..w * h {
            let new_max = supp_scores[i] == pooled[i];
            max_mask[i] |= new_max && !supp[i];
        }
    }
    let mut nms: Vec<f32> = score
        .iter()
        .zip(&max_mask)
        .map(|(&s, &m)| if m { s } else { 0.0 })
        .collect();
    for y in 0..h {
        for x in 0..w {
            if y < r || x < r || y + r >= h || x + r >= w {
                nms[y * w + x] = 0.0;
            }
        }
    }
    let mut picked: Vec<usize> = (0..w * h).filter(|&i| nms[i] > threshold).collect();
    if picked.is_empty() {
        let mean = (score.iter().map(|&v| v as f64).sum::<f64>() / score.len() as f64) as f32;
        picked = (0..w * h).filter(|&i| nms[i] > mean).collect();
    }
    if picked.len() > limit {
        picked.sort_by(|&a, &b| score[b].total_cmp(&score[a]).then(a.cmp(&b)));
        picked.truncate(limit);
    }
    picked
}

/// DKD's sub-pixel refinement: the soft argmax (temperature 0.1) of each keypoint's
/// `(2 r + 1)^2` window (zeros outside the map), the keypoint normalized to -1..1 over the
/// pixel centers, and the score sampled bilinearly there.
pub(super) fn dkd_refine(
    score: &[f32],
    w: usize,
    h: usize,
    r: usize,
    picked: &[usize],
) -> (Vec<[f32; 2]>, Vec<f32>) {
    let k = 2 * r + 1;
    let (fw, fh) = ((w - 1) as f32, (h - 1) as f32);
    picked
        .par_iter()
        .map(|&i| {
            let (x, y) = (i % w, i / w);
            let mut patch = vec![0f32; k * k];
            for dy in 0..k {
                for dx in 0..k {
                    let (yy, xx) = (
                        y as isize + dy as isize - r as isize,
                        x as isize + dx as isize - r as isize,
                    );
                    if yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < w {
                        patch[dy * k + dx] = score[yy as usize * w + xx as usize];
                    }
                }
            }
            let max = patch.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let e: Vec<f32> = patch.iter().map(|&v| ((v - max) / 0.1).exp()).collect();
            let sum: f32 = e.iter().sum();
            let (mut rx, mut ry) = (0f32, 0f32);
            for dy in 0..k {
                for dx in 0..k {
                    let v = e[dy * k + dx];
                    rx += v * (dx as f32 - r as f32);
                    ry += v * (dy as f32 - r as f32);
                }
            }
            let (kx, ky) = (x as f32 + rx / sum, y as f32 + ry / sum);
            let (nx, ny) = (kx / fw * 2.0 - 1.0, ky / fh * 2.0 - 1.0);
            let s = grid_sample(score, h, w, (nx + 1.0) / 2.0 * fw, (ny + 1.0) / 2.0 * fh);
            ([nx, ny], s)
        })
        .unzip()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn max_pool_is_the_window_max_of_every_pixel() {
        let (w, h) = (23, 9);
        // Few distinct values, so that windows hold ties.
        let x: Vec<f32> = (0..w * h).map(|i| ((i * 37) % 11) as f32 / 3.0).collect();
        for r in [1, 2, 4, 30] {
            let got = max_pool(&x, w, h, r);
            for y in 0..h {
                for xx in 0..w {
                    let mut want = f32::NEG_INFINITY;
                    for yy in y.saturating_sub(r)..=(y + r).min(h - 1) {
                        for xs in xx.saturating_sub(r)..=(xx + r).min(w - 1) {
                            want = want.max(x[yy * w + xs]);
                        }
                    }
                    assert_eq!(got[y * w + xx], want, "r {r} at ({xx}, {y})");
                }
            }
        }
    }
}
