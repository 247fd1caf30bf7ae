//! LO-RANSAC for the relative pose (Chum, Matas and Kittler, DAGM 2003; Lebeda, Matas and Chum,
//! BMVC 2012), as PoseLib estimates it:
//!
//! - minimal samples of 5 correspondences, Nistér's solver ([`super::five_point`]) on
//!   normalized coordinates, drawn uniformly or by PROSAC ([`LoRansacOptions::prosac`]); each
//!   essential matrix gives the one of its four decompositions that puts the most of the
//!   sample's points in front of both cameras, if at least 4 of the 5
//!   ([`LoRansacOptions::sample_in_front`]; PoseLib 2 asks all five);
//! - MSAC scoring of each pose, `sum min(e^2, t^2)`, of the Sampson error `e` measured in pixels
//!   (through the fundamental matrix `K1^-T E K0^-1`, so the threshold means the same as in plain
//!   RANSAC), where a correspondence under the threshold counts as an inlier only if it
//!   triangulates in front of both cameras (PoseLib's `compute_sampson_msac_score` of a pose);
//! - local optimization whenever a minimal model has more inliers or a lower cost than every
//!   minimal model before it: Levenberg-Marquardt (25 iterations) over R (3 parameters, a
//!   rotation vector) and t on the unit sphere (2 parameters in its tangent plane) on the
//!   truncated Sampson cost of the correspondences within `sqrt(5) t` of the model (in front of
//!   both cameras), kept when its MSAC cost is the lowest so far; once more on the best model at
//!   the end;
//! - adaptive stopping: `log(1 - confidence) / log(1 - w^5)` samples (times
//!   [`LoRansacOptions::trials_multiplier`]) for the best model's inlier ratio `w`, within
//!   `[min_iterations, max_iterations]`; every random choice from the seed.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::msac::{HLoss, Sampler, damped_step, samples_needed, truncated_cost};

use super::{Estimate, Mat3, Pose, in_front, invert, mat_mul, normalize_points, skew};
use super::{from_k, transpose, unit};

/// Settings of [`lo_ransac_pose`].
#[derive(Debug, Clone)]
pub struct LoRansacOptions {
    /// Inlier threshold on the Sampson error, in pixels.
    pub threshold: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    /// Probability of having drawn one all-inlier sample, for the adaptive stop.
    pub confidence: f64,
    /// The adaptive stop's sample count is multiplied by this (PoseLib's and COLMAP's
    /// `dyn_num_trials_mult`, 3 in both).
    pub trials_multiplier: f64,
    /// Levenberg-Marquardt iterations of each local optimization (PoseLib's 25).
    pub lo_iterations: usize,
    pub seed: u64,
    /// A wall-time limit on the sampling (the best model so far is returned when it passes);
    /// none by default, since a time limit makes the result depend on the machine.
    pub max_time: Option<std::time::Duration>,
    /// Homographies: each local optimization also runs Levenberg-Marquardt (`lo_iterations`)
    /// on the truncated transfer error over every correspondence (PoseLib's local
    /// optimization), from the least-squares chain's best model and from the sample's own
    /// model, keeping whichever has the lowest MSAC cost. On by default: the least squares on
    /// inliers within up to `3 t` are pulled by matches a few pixels off the plane (a nearby
    /// surface, the background), which the truncated LM from the sample is not; on synthetic
    /// pairs with such a second surface (`scripts/homography_versus.py synthetic --parallax`,
    /// 10 seeds x 100 pairs) AUC@3 px went from 0.7 +- 0.2 below PoseLib to 0.2 +- 0.3 above
    /// it (docs/geometry.md).
    pub homography_lm: bool,
    /// Homographies: after the sampling, Levenberg-Marquardt of `H` on the final inliers'
    /// Sampson errors (noise in both images) with a Cauchy loss, in conditioned coordinates
    /// (PoseLib's `refine_homography` after its RANSAC, on the Sampson error instead of its
    /// one-sided transfer error). On by default: on the dev homography set (20 seeds)
    /// AUC@1/3/5 px went from 8.2 / 33.1 / 41.3 to 10.6 / 35.1 / 42.9 with LightGlue-DISK's
    /// matches; on the one-sided transfer error it measured worse on synthetic pairs (AUC@5 px
    /// 0.7 +- 0.2 lower, 10 seeds x 200 pairs) and on the dev set, better on one real-warp set
    /// (docs/geometry.md).
    pub homography_refine: bool,
    /// The scale of that Cauchy loss, in pixels; None (the default): the inliers' own noise,
    /// their median transfer error / 1.1774 (the median norm of a 2-D Gaussian's error is
    /// 1.1774 sigma), at least 0.25 px. PoseLib's fixed 1 px gives a sub-pixel matcher's
    /// inliers too wide a kernel and a noisy one's too narrow: on warped training photos
    /// (SIFT + clustergnn-sift, 80 pairs) AUC@1 px went from 0.4 below PoseLib to 3.5 above
    /// it, on synthetic pairs with 0.5-2 px of noise AUC@5 px from 1.8 to 2.4 above it
    /// (docs/geometry.md).
    pub homography_refine_scale: Option<f64>,
    /// The correspondences come most confident first: draw the samples by PROSAC (Chum and
    /// Matas, CVPR 2005), from the most confident ones first, growing to all of them by
    /// about `max_iterations` samples (uniform from there).
    pub prosac: bool,
    /// Relative pose: after the sampling, Levenberg-Marquardt of R and t on the final inliers'
    /// Sampson errors with a Cauchy loss of scale 1 px (PoseLib's `refine_relpose`). Off by
    /// default: on the dev pose set (20 seeds) it moved no AUC by more than 0.1 (nn's,
    /// the shipped model's and LightGlue-DISK's matches), nor on 300 hard synthetic pairs
    /// (`scripts/pose_synthetic.py --hard`, 3 seeds: 51.8 / 65.4 / 77.0 against 51.7 / 65.5 /
    /// 77.1), at the cost of one more LM.
    pub pose_refine: bool,
    /// Relative pose: how many of a minimal sample's 5 correspondences the decomposition of
    /// each of its essential matrices (the one that puts the most of them in front of both
    /// cameras) must triangulate in front of both cameras to be scored; clamped to 1..=5.
    /// PoseLib 2's `relpose_5pt` asks 5, which rejects an all-inlier sample when noise puts a
    /// low-parallax point behind. 4 by default: as accurate as choosing the decomposition by
    /// the sample's first point alone (the rule before 2026-12-18) on the dev pose set (100
    /// seeds: nn's matches 29.9 / 33.7 / 38.4 against 29.9 / 33.7 / 38.5, where 5 gave 29.1 /
    /// 33.4 / 38.4; LightGlue-DISK's and the shipped model's unchanged) and on 300 hard
    /// synthetic pairs (3 seeds, 51.7 / 65.4 / 77.1 against 51.7 / 65.5 / 77.1), and faster:
    /// fewer poses are scored.
    pub sample_in_front: usize,
}

impl Default for LoRansacOptions {
    fn default() -> Self {
        Self {
            threshold: 1.0,
            min_iterations: 1000,
            // PoseLib's cap. A hopeless pair (50 random matches) takes about 0.8 s here (2.9 s
            // on kornia-3d's 5-point solver); 10,000 (COLMAP's two-view cap) cost 1.8 points of
            // pose AUC@10 on the dev set with the shipped model's matches (20 seeds).
            max_iterations: 100_000,
            confidence: 0.9999,
            trials_multiplier: 3.0,
            lo_iterations: 25,
            seed: 0,
            max_time: None,
            homography_lm: true,
            homography_refine: true,
            homography_refine_scale: None,
            prosac: false,
            pose_refine: false,
            sample_in_front: 4,
        }
    }
}

/// The correspondences in both frames: pixels (homogeneous) for the errors, normalized camera
/// coordinates for the solver and cheirality.
struct Problem<'a> {
    p0: &'a [[f64; 2]],
    p1: &'a [[f64; 2]],
    n0: Vec<[f64; 2]>,
    n1: Vec<[f64; 2]>,
    k0_inv: Mat3,
    k1_inv_t: Mat3,
    t2: f64,
    /// [`LoRansacOptions::sample_in_front`], in 1..=5.
    sample_in_front: usize,
}

impl Problem<'_> {
    /// The fundamental matrix of an essential matrix.
    fn fundamental(&self, e: &Mat3) -> Mat3 {
        mat_mul(&mat_mul(&self.k1_inv_t, e), &self.k0_inv)
    }

    /// The signed Sampson error (pixels) of correspondence `i` under `f`.
    #[inline]
    fn sampson(&self, f: &Mat3, i: usize) -> f64 {
        let (num, den) = self.sampson_parts(f, i);
        if den > 0.0 && den.is_finite() {
            num / den.sqrt()
        } else {
            f64::INFINITY
        }
    }

    /// The squared Sampson error, infinite where it is undefined.
    #[inline]
    fn sampson2(&self, f: &Mat3, i: usize) -> f64 {
        let (num, den) = self.sampson_parts(f, i);
        if den > 0.0 && den.is_finite() {
            num * num / den
        } else {
            f64::INFINITY
        }
    }

    /// The epipolar constraint `x1^T F x0` of correspondence `i` and the squared norm of its
    /// gradient (written out: the scoring is most of the sampling's time).
    #[inline]
    fn sampson_parts(&self, f: &Mat3, i: usize) -> (f64, f64) {
        let ([x0, y0], [x1, y1]) = (self.p0[i], self.p1[i]);
        let fx0 = [
            f[0][0] * x0 + f[0][1] * y0 + f[0][2],
            f[1][0] * x0 + f[1][1] * y0 + f[1][2],
            f[2][0] * x0 + f[2][1] * y0 + f[2][2],
        ];
        let ftx1 = [
            f[0][0] * x1 + f[1][0] * y1 + f[2][0],
            f[0][1] * x1 + f[1][1] * y1 + f[2][1],
        ];
        let num = x1 * fx0[0] + y1 * fx0[1] + fx0[2];
        let den = fx0[0] * fx0[0] + fx0[1] * fx0[1] + ftx1[0] * ftx1[0] + ftx1[1] * ftx1[1];
        (num, den)
    }

    /// Whether correspondence `i` triangulates in front of both cameras of `pose`.
    fn in_front(&self, pose: &Pose, i: usize) -> bool {
        in_front(pose, self.n0[i], self.n1[i])
    }

    /// MSAC cost `sum min(e^2, t^2)` and inlier count of a pose, where a correspondence under
    /// the threshold behind either camera counts as an outlier. With a `bound` (a cost and a
    /// count), None as soon as the pose can beat neither (its cost has reached the bound's and
    /// the correspondences left cannot pass the count): the same decisions, far fewer errors
    /// computed.
    fn score_against(&self, pose: &Pose, bound: Option<(f64, usize)>) -> Option<(f64, usize)> {
        let f = self.fundamental(&essential(pose));
        truncated_cost(self.p0.len(), self.t2, bound, |i| {
            let e2 = self.sampson2(&f, i);
            if e2 < self.t2 && !self.in_front(pose, i) {
                f64::INFINITY
            } else {
                e2
            }
        })
    }

    /// [`Self::score_against`] with nothing to beat.
    fn score(&self, pose: &Pose) -> (f64, usize) {
        self.score_against(pose, None).unwrap_or((f64::INFINITY, 0))
    }

    /// The correspondences under squared error `t2` in front of both cameras.
    fn inliers_within(&self, pose: &Pose, t2: f64) -> Vec<usize> {
        let f = self.fundamental(&essential(pose));
        (0..self.p0.len())
            .filter(|&i| self.sampson2(&f, i) < t2 && self.in_front(pose, i))
            .collect()
    }

    /// The decomposition of essential matrix `e` that puts the most correspondences of
    /// `sample` in front of both cameras (the first of equals), if it puts at least
    /// `sample_in_front` of them there.
    fn pose_of(&self, e: &Mat3, sample: &[usize]) -> Option<Pose> {
        let four = decompose(e).map(|c| c.map(Some)).unwrap_or_else(|| {
            // Not an essential matrix to rounding: the SVD's nearest one.
            kornia_3d::pose::decompose_essential(&super::to_k(e))
                .map(|c| {
                    c.map(|(rk, tk)| {
                        Some(Pose {
                            r: from_k(&rk),
                            t: unit([tk.x, tk.y, tk.z]),
                        })
                    })
                })
                .unwrap_or([None; 4])
        });
        let mut best: Option<(usize, Pose)> = None;
        for pose in four.into_iter().flatten() {
            let count = sample.iter().filter(|&&i| self.in_front(&pose, i)).count();
            if best.is_none_or(|(c, _)| count > c) {
                best = Some((count, pose));
            }
        }
        let need = self.sample_in_front.min(sample.len());
        best.filter(|&(count, _)| count >= need)
            .map(|(_, pose)| pose)
    }

    /// The local optimization (PoseLib's `refine_model`): Levenberg-Marquardt on the truncated
    /// Sampson cost over the correspondences within `sqrt(5) t` of `pose` in front of both
    /// cameras; `pose` itself with 5 of them or fewer.
    fn optimize(&self, pose: Pose, iterations: usize) -> Pose {
        let idx = self.inliers_within(&pose, 5.0 * self.t2);
        if idx.len() <= 5 {
            return pose;
        }
        self.refine_with(pose, &idx, HLoss::Truncated(self.t2), iterations)
    }

    /// Levenberg-Marquardt of R and t over the correspondences `idx` on the sum of `loss` of
    /// their squared Sampson errors (those with weight re-selected at every step), at most
    /// `iterations` accepted steps.
    fn refine_with(&self, pose: Pose, idx: &[usize], loss: HLoss, iterations: usize) -> Pose {
        let residuals = |p: &Pose| -> Vec<f64> {
            let f = self.fundamental(&essential(p));
            idx.iter().map(|&i| self.sampson(&f, i)).collect()
        };
        let cost = |r: &[f64]| {
            r.iter()
                .map(|v| {
                    if v.is_finite() {
                        loss.cost(v * v)
                    } else {
                        loss.cost(f64::MAX)
                    }
                })
                .sum::<f64>()
        };
        let mut p = pose;
        let mut r = residuals(&p);
        let mut c = cost(&r);
        let mut lambda = 1e-3;
        for _ in 0..iterations {
            // (position in idx, weight)
            let active: Vec<(usize, f64)> = (0..idx.len())
                .map(|k| (k, loss.weight(r[k] * r[k])))
                .filter(|&(_, w)| w > 0.0)
                .collect();
            if active.len() < 6 {
                break;
            }
            // Numerical Jacobian (central differences) of the active residuals in the 5 local
            // parameters.
            let h = 1e-7;
            let mut jac = vec![[0.0f64; 5]; active.len()];
            for k in 0..5 {
                let mut d = [0.0; 5];
                d[k] = h;
                let fp = self.fundamental(&essential(&perturb(&p, &d)));
                d[k] = -h;
                let fm = self.fundamental(&essential(&perturb(&p, &d)));
                for (row, &(j, _)) in jac.iter_mut().zip(&active) {
                    let i = idx[j];
                    row[k] = (self.sampson(&fp, i) - self.sampson(&fm, i)) / (2.0 * h);
                }
            }
            let mut jtj = [[0.0f64; 5]; 5];
            let mut jtr = [0.0f64; 5];
            for (row, &(j, w)) in jac.iter().zip(&active) {
                if row.iter().any(|v| !v.is_finite()) {
                    continue;
                }
                for a in 0..5 {
                    jtr[a] += w * row[a] * r[j];
                    for b in 0..5 {
                        jtj[a][b] += w * row[a] * row[b];
                    }
                }
            }
            let Some(((q, rq), cq)) = damped_step(&jtj, &jtr, &mut lambda, c, |step| {
                let q = perturb(&p, step);
                let rq = residuals(&q);
                let cq = cost(&rq);
                ((q, rq), cq)
            }) else {
                break;
            };
            let improved = c - cq > 1e-10 * c.max(1e-30);
            (p, r, c) = (q, rq, cq);
            if !improved {
                break;
            }
        }
        p
    }
}

/// `E = [t]x R`.
fn essential(p: &Pose) -> Mat3 {
    mat_mul(&skew(&p.t), &p.r)
}

/// The four poses `(R, t)` with `[t]x R = E` up to scale, without an SVD: `t` spans the left
/// null space of `E` (the largest cross product of two of its columns), and with `E` scaled to
/// `[t]x R` (Frobenius norm sqrt(2)), `R = cof(E) - [t]x E` (since `cof([t]x R) = t t^T R` and
/// `-[t]x [t]x = I - t t^T`); `-E` gives the twisted pair's rotation `cof(E) + [t]x E`; each
/// rotation goes with `t` and `-t`. None when `E` is not an essential matrix to 1e-9 (the
/// rotations would not be orthonormal).
fn decompose(e: &Mat3) -> Option<[Pose; 4]> {
    let norm = e.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
    if !(norm.is_finite() && norm > 0.0) {
        return None;
    }
    let e = e.map(|row| row.map(|v| v * std::f64::consts::SQRT_2 / norm));
    let col = |j: usize| [e[0][j], e[1][j], e[2][j]];
    let t = [(0, 1), (0, 2), (1, 2)]
        .map(|(a, b)| cross(col(a), col(b)))
        .into_iter()
        .max_by(|a, b| {
            let n = |v: &[f64; 3]| v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
            n(a).total_cmp(&n(b))
        })?;
    let t = unit(t);
    if t.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let cof = [0, 1, 2].map(|i| {
        let (r1, r2) = (e[(i + 1) % 3], e[(i + 2) % 3]);
        cross(r1, r2)
    });
    let tx_e = mat_mul(&skew(&t), &e);
    let mut r1 = [[0.0; 3]; 3];
    let mut r2 = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r1[i][j] = cof[i][j] - tx_e[i][j];
            r2[i][j] = cof[i][j] + tx_e[i][j];
        }
    }
    for r in [&r1, &r2] {
        let rtr = mat_mul(&transpose(r), r);
        for (i, row) in rtr.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                if (v - f64::from(u8::from(i == j))).abs() > 1e-9 {
                    return None;
                }
            }
        }
    }
    let minus = t.map(|v| -v);
    Some([
        Pose { r: r1, t },
        Pose { r: r1, t: minus },
        Pose { r: r2, t },
        Pose { r: r2, t: minus },
    ])
}

/// The pose moved by local parameters: a rotation vector `d[0..3]` applied on the left of R,
/// and `d[3..5]` along an orthonormal basis of t's tangent plane (t stays a unit vector).
fn perturb(p: &Pose, d: &[f64; 5]) -> Pose {
    let r = mat_mul(&rodrigues([d[0], d[1], d[2]]), &p.r);
    let (b1, b2) = tangent_basis(&p.t);
    let t = unit([
        p.t[0] + d[3] * b1[0] + d[4] * b2[0],
        p.t[1] + d[3] * b1[1] + d[4] * b2[1],
        p.t[2] + d[3] * b1[2] + d[4] * b2[2],
    ]);
    Pose { r, t }
}

pub(super) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn tangent_basis(t: &[f64; 3]) -> ([f64; 3], [f64; 3]) {
    // The axis least aligned with t gives a well-conditioned first tangent.
    let a = if t[0].abs() < 0.6 {
        [1.0, 0.0, 0.0]
    } else if t[1].abs() < 0.6 {
        [0.0, 1.0, 0.0]
    } else {
        [0.0, 0.0, 1.0]
    };
    let b1 = unit(cross(*t, a));
    let b2 = unit(cross(*t, b1));
    (b1, b2)
}

/// The rotation of rotation vector `w` (Rodrigues' formula).
pub(crate) fn rodrigues(w: [f64; 3]) -> Mat3 {
    let th = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    let k = skew(&w);
    let k2 = mat_mul(&k, &k);
    let (a, b) = if th < 1e-12 {
        (1.0, 0.5)
    } else {
        (th.sin() / th, (1.0 - th.cos()) / (th * th))
    };
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = if i == j { 1.0 } else { 0.0 } + a * k[i][j] + b * k2[i][j];
        }
    }
    r
}

/// The relative pose of pixel correspondences `p0 -> p1` with intrinsics `k0`, `k1` by
/// LO-RANSAC (see the module). None with fewer than 5 correspondences, non-invertible
/// intrinsics, a threshold that is not positive and finite, or no model with 5 inliers.
pub fn lo_ransac_pose(
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    k0: &Mat3,
    k1: &Mat3,
    o: &LoRansacOptions,
) -> Option<Estimate<Pose>> {
    let n = p0.len();
    if n < 5 || p1.len() != n || !(o.threshold.is_finite() && o.threshold > 0.0) {
        return None;
    }
    let k0_inv = invert(k0)?;
    let k1_inv = invert(k1)?;
    let problem = Problem {
        p0,
        p1,
        n0: normalize_points(p0, k0),
        n1: normalize_points(p1, k1),
        k0_inv,
        k1_inv_t: transpose(&k1_inv),
        t2: o.threshold * o.threshold,
        sample_in_front: o.sample_in_front.clamp(1, 5),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    // The best model (cost, inlier count, pose), and the best cost and count of the minimal
    // models, which decide when to optimize.
    let mut best: Option<(f64, usize, Pose)> = None;
    let (mut minimal_cost, mut minimal_count) = (f64::INFINITY, 0);
    let mut needed = o.max_iterations;
    let mut it = 0;
    let start = std::time::Instant::now();
    let mut s = Vec::with_capacity(5);
    let mut sampler = Sampler::new(n, 5, o);
    let beats = |best: &Option<(f64, usize, Pose)>, cost: f64| {
        best.as_ref().is_none_or(|(c, _, _)| cost < *c)
    };
    while it < needed.clamp(o.min_iterations, o.max_iterations) {
        if o.max_time.is_some_and(|limit| start.elapsed() > limit) {
            break;
        }
        it += 1;
        sampler.draw(&mut rng, &mut s);
        let a: [[f64; 2]; 5] = [0, 1, 2, 3, 4].map(|k| problem.n0[s[k]]);
        let b: [[f64; 2]; 5] = [0, 1, 2, 3, 4].map(|k| problem.n1[s[k]]);
        // The sample's last model with more inliers or a lower cost than the minimal models
        // before it.
        let mut chosen = None;
        for e in super::five_point::essential_5pt(&a, &b).iter() {
            let Some(pose) = problem.pose_of(e, &s) else {
                continue;
            };
            let Some((cost, count)) =
                problem.score_against(&pose, Some((minimal_cost, minimal_count)))
            else {
                continue;
            };
            minimal_cost = minimal_cost.min(cost);
            minimal_count = minimal_count.max(count);
            if count >= 5 && beats(&best, cost) {
                best = Some((cost, count, pose));
            }
            chosen = Some(pose);
        }
        let Some(pose) = chosen else {
            continue;
        };
        let refined = problem.optimize(pose, o.lo_iterations);
        let (cost, count) = problem.score(&refined);
        if count >= 5 && beats(&best, cost) {
            best = Some((cost, count, refined));
        }
        if let Some((_, count, _)) = &best {
            needed = samples_needed(*count as f64 / n as f64, 5, o);
        }
    }
    let (cost, _, pose) = best?;
    // A last local optimization from the best model.
    let refined = problem.optimize(pose, o.lo_iterations);
    let pose = if problem.score(&refined).0 < cost {
        refined
    } else {
        pose
    };
    // PoseLib's last step: the inliers' Sampson errors under a Cauchy loss of scale 1 px.
    let pose = if o.pose_refine {
        let idx = problem.inliers_within(&pose, problem.t2);
        problem.refine_with(pose, &idx, HLoss::Cauchy(1.0), 100)
    } else {
        pose
    };
    let mut inliers = vec![false; n];
    for i in problem.inliers_within(&pose, problem.t2) {
        inliers[i] = true;
    }
    Some(Estimate {
        model: pose,
        inliers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{mat_vec, pose_error_deg};
    use rand::Rng;

    /// A random scene: points in front of both cameras, projected with `k`, 0.5 px noise, and
    /// a share of outliers replaced by random pixels.
    fn scene(seed: u64, n: usize, outliers: f64) -> (Vec<[f64; 2]>, Vec<[f64; 2]>, Mat3, Pose) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let k = [[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]];
        let r = rodrigues([
            rng.gen_range(-0.2..0.2),
            rng.gen_range(-0.3..0.3),
            rng.gen_range(-0.1..0.1),
        ]);
        let t = unit([
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-0.3..0.3),
            rng.gen_range(-0.2..0.2),
        ]);
        let project = |x: [f64; 3]| [600.0 * x[0] / x[2] + 320.0, 600.0 * x[1] / x[2] + 240.0];
        let (mut p0, mut p1) = (Vec::new(), Vec::new());
        while p0.len() < n {
            let x = [
                rng.gen_range(-2.0..2.0),
                rng.gen_range(-1.5..1.5),
                rng.gen_range(3.0..8.0),
            ];
            let y = mat_vec(&r, x);
            let y = [y[0] + t[0], y[1] + t[1], y[2] + t[2]];
            if y[2] < 0.5 {
                continue;
            }
            // Roughly Gaussian (a sum of four uniforms), sigma 0.5 px.
            let noise = |rng: &mut ChaCha8Rng| {
                (0..4).map(|_| rng.gen_range(-0.866..0.866)).sum::<f64>() / 2.0
            };
            let a = project(x);
            let b = project(y);
            p0.push([a[0] + noise(&mut rng), a[1] + noise(&mut rng)]);
            p1.push([b[0] + noise(&mut rng), b[1] + noise(&mut rng)]);
        }
        let bad = (outliers * n as f64) as usize;
        for q in p1.iter_mut().take(bad) {
            *q = [rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)];
        }
        (p0, p1, k, Pose { r, t })
    }

    #[test]
    fn recovers_the_pose_under_noise_and_outliers() {
        for (seed, outliers) in [(1, 0.0), (2, 0.3), (3, 0.6), (4, 0.8)] {
            let (p0, p1, k, truth) = scene(seed, 300, outliers);
            let o = LoRansacOptions {
                seed,
                ..LoRansacOptions::default()
            };
            let est = lo_ransac_pose(&p0, &p1, &k, &k, &o).expect("a model");
            let err = pose_error_deg(&est.model, &truth.r, &truth.t);
            assert!(err < 0.5, "{outliers} outliers: {err} degrees");
            // With the final Cauchy refinement too.
            let refined = LoRansacOptions {
                pose_refine: true,
                ..o.clone()
            };
            let r = lo_ransac_pose(&p0, &p1, &k, &k, &refined).expect("a model");
            let err = pose_error_deg(&r.model, &truth.r, &truth.t);
            assert!(err < 0.5, "{outliers} outliers, refined: {err} degrees");
            // The outliers are not inliers (a few may fall near their epipolar line).
            let bad = (outliers * 300.0) as usize;
            let wrong = est.inliers[..bad].iter().filter(|&&b| b).count();
            assert!(wrong * 10 <= bad.max(10), "{wrong} of {bad} outliers kept");
            // The same seed gives the same model.
            let again = lo_ransac_pose(&p0, &p1, &k, &k, &o).unwrap();
            assert_eq!(again.model, est.model);
        }
    }

    #[test]
    fn local_optimization_beats_the_minimal_solution() {
        let (p0, p1, k, truth) = scene(7, 200, 0.2);
        let plain = crate::geometry::estimate_pose(&p0, &p1, &k, &k, 1.0, 7).unwrap();
        let lo = lo_ransac_pose(&p0, &p1, &k, &k, &LoRansacOptions::default()).unwrap();
        let (e_plain, e_lo) = (
            pose_error_deg(&plain.model, &truth.r, &truth.t),
            pose_error_deg(&lo.model, &truth.r, &truth.t),
        );
        assert!(e_lo <= e_plain + 1e-9, "LO {e_lo} vs plain {e_plain}");
    }

    #[test]
    fn points_behind_a_camera_are_not_inliers() {
        // The true pose and its twisted pair (t's sign flipped, R turned by 180 degrees about
        // the baseline) share one essential matrix, hence every Sampson error; only
        // cheirality tells them apart.
        let (p0, p1, k, truth) = scene(11, 100, 0.0);
        let problem = problem_of(&p0, &p1, &k, 4);
        let t = truth.t;
        let half_turn = rodrigues(t.map(|v| v * std::f64::consts::PI));
        let twisted = Pose {
            r: mat_mul(&half_turn, &truth.r),
            t: t.map(|v| -v),
        };
        let (e, f) = (essential(&truth), essential(&twisted));
        let scale = e[0][0] / f[0][0];
        for (a, b) in e.iter().flatten().zip(f.iter().flatten()) {
            assert!(
                (a - scale * b).abs() < 1e-9,
                "not the same essential matrix"
            );
        }
        let (cost, count) = problem.score(&truth);
        assert!(count >= 95, "{count} of 100 inliers for the true pose");
        let (twisted_cost, twisted_count) = problem.score(&twisted);
        assert_eq!(
            twisted_count, 0,
            "points behind a camera counted as inliers"
        );
        assert!(twisted_cost > cost);
        // The decomposition kept for a sample puts its points in front.
        let pose = problem.pose_of(&e, &[0, 1, 2, 3, 4]).expect("a pose");
        assert!((0..5).all(|i| problem.in_front(&pose, i)));
        assert!(pose_error_deg(&pose, &truth.r, &truth.t) < 1e-6);
    }

    /// The problem of correspondences `p0 -> p1` under intrinsics `k` (both cameras), a 1 px
    /// threshold.
    fn problem_of<'a>(
        p0: &'a [[f64; 2]],
        p1: &'a [[f64; 2]],
        k: &Mat3,
        sample_in_front: usize,
    ) -> Problem<'a> {
        let k_inv = invert(k).unwrap();
        Problem {
            p0,
            p1,
            n0: normalize_points(p0, k),
            n1: normalize_points(p1, k),
            k0_inv: k_inv,
            k1_inv_t: transpose(&k_inv),
            t2: 1.0,
            sample_in_front,
        }
    }

    #[test]
    fn a_sample_point_behind_the_cameras_does_not_decide_the_decomposition() {
        // Four points in front of both cameras and one, the sample's first, behind both,
        // exactly on their epipolar lines (as noise can put a far point): the decomposition
        // that puts that one in front is the true pose with t reversed, which puts the other
        // four behind.
        let (_, _, k, truth) = scene(11, 5, 0.0);
        let project = |x: [f64; 3]| {
            let y = mat_vec(&truth.r, x);
            let y = [y[0] + truth.t[0], y[1] + truth.t[1], y[2] + truth.t[2]];
            let px = |v: [f64; 3]| [600.0 * v[0] / v[2] + 320.0, 600.0 * v[1] / v[2] + 240.0];
            (
                px(x),
                px(y),
                x[2] > 0.0 && y[2] > 0.0,
                x[2] < 0.0 && y[2] < 0.0,
            )
        };
        let points = [
            [0.3, -0.2, -6.0],
            [-1.0, 0.5, 4.0],
            [1.2, 0.8, 5.0],
            [0.4, -1.1, 6.5],
            [-0.6, -0.4, 3.5],
        ];
        let (mut p0, mut p1) = (Vec::new(), Vec::new());
        for (i, x) in points.into_iter().enumerate() {
            let (a, b, front, behind) = project(x);
            assert!(if i == 0 { behind } else { front }, "point {i}");
            p0.push(a);
            p1.push(b);
        }
        let e = essential(&truth);
        let sample = [0, 1, 2, 3, 4];
        // The rule before: the decomposition that puts the sample's first point in front.
        let plain = problem_of(&p0, &p1, &k, 1);
        let four = decompose(&e).expect("an essential matrix");
        let first_in_front: Vec<&Pose> = four.iter().filter(|p| plain.in_front(p, 0)).collect();
        assert_eq!(first_in_front.len(), 1);
        let wrong = first_in_front[0];
        let dot: f64 = (0..3).map(|i| wrong.t[i] * truth.t[i]).sum();
        assert!(dot < -0.999, "t not reversed: {dot}");
        assert!((1..5).all(|i| !plain.in_front(wrong, i)));
        for need in [1, 4] {
            let pose = problem_of(&p0, &p1, &k, need).pose_of(&e, &sample);
            let pose = pose.unwrap_or_else(|| panic!("no pose with {need} in front"));
            assert!(
                pose_error_deg(&pose, &truth.r, &truth.t) < 1e-6,
                "{need} in front"
            );
        }
        // PoseLib's rule, all five: none.
        assert!(problem_of(&p0, &p1, &k, 5).pose_of(&e, &sample).is_none());
    }

    #[test]
    fn decomposition_without_an_svd_gives_kornia_s_four_poses() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..200 {
            let r = rodrigues([0, 1, 2].map(|_| rng.gen_range(-3.0..3.0)));
            let t = unit([0, 1, 2].map(|_| rng.gen_range(-1.0..1.0)));
            let scale = rng.gen_range(-5.0..5.0);
            let e = essential(&Pose { r, t }).map(|row| row.map(|v| v * scale));
            let ours = decompose(&e).expect("an essential matrix");
            let theirs = kornia_3d::pose::decompose_essential(&crate::geometry::to_k(&e)).unwrap();
            let close = |a: &Pose, b: &Pose| {
                let d = |x: &[[f64; 3]; 3], y: &[[f64; 3]; 3]| {
                    x.iter()
                        .flatten()
                        .zip(y.iter().flatten())
                        .map(|(p, q)| (p - q).abs())
                        .fold(0.0, f64::max)
                };
                d(&a.r, &b.r) < 1e-8 && a.t.iter().zip(&b.t).all(|(p, q)| (p - q).abs() < 1e-8)
            };
            for (rk, tk) in theirs.iter() {
                let k = Pose {
                    r: from_k(rk),
                    t: unit([tk.x, tk.y, tk.z]),
                };
                assert!(
                    ours.iter().any(|p| close(p, &k)),
                    "kornia's {k:?} not among {ours:?}"
                );
            }
            assert!(ours.iter().any(|p| close(p, &Pose { r, t })));
        }
        // Not an essential matrix: refused, not four wrong rotations.
        assert!(decompose(&[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]]).is_none());
        assert!(decompose(&[[0.0; 3]; 3]).is_none());
        assert!(decompose(&[[f64::NAN; 3]; 3]).is_none());
    }

    #[test]
    fn degenerate_inputs_give_no_model_not_a_panic() {
        let k = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]];
        let o = LoRansacOptions::default();
        let four = vec![[1.0, 2.0]; 4];
        assert!(lo_ransac_pose(&four, &four, &k, &k, &o).is_none());
        let same = vec![[100.0, 100.0]; 50];
        if let Some(e) = lo_ransac_pose(&same, &same, &k, &k, &o) {
            assert!(e.model.t.iter().all(|v| v.is_finite()));
        }
        let line: Vec<[f64; 2]> = (0..50).map(|i| [i as f64 * 5.0, 100.0]).collect();
        if let Some(e) = lo_ransac_pose(&line, &line, &k, &k, &o) {
            assert!(e.model.r.iter().flatten().all(|v| v.is_finite()));
        }
        let singular = [[0.0; 3]; 3];
        assert!(lo_ransac_pose(&line, &line, &singular, &k, &o).is_none());
        for threshold in [f64::NAN, f64::INFINITY, 0.0, -1.0] {
            let bad = LoRansacOptions {
                threshold,
                ..o.clone()
            };
            assert!(lo_ransac_pose(&line, &line, &k, &k, &bad).is_none());
        }
        // A threshold so large that the costs overflow: a model or none, never a panic.
        let (p0, p1, k, _) = scene(3, 40, 0.5);
        let huge = LoRansacOptions {
            threshold: 1e300,
            ..o
        };
        if let Some(e) = lo_ransac_pose(&p0, &p1, &k, &k, &huge) {
            assert!(e.model.r.iter().flatten().all(|v| v.is_finite()));
        }
    }
}
