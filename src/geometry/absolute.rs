//! The absolute pose of a camera from 2D-3D correspondences by LO-RANSAC, as PoseLib's
//! `estimate_absolute_pose` and COLMAP's `EstimateAbsolutePose` do it:
//!
//! - the 2-D points (pixels, COLMAP's convention) are undistorted through the camera
//!   ([`Camera::undistort`]) once; minimal samples of 3 go to Lambda Twist ([`super::p3p`]),
//!   drawn uniformly or by PROSAC from the seed;
//! - MSAC scoring of each pose, `sum min(e^2, t^2)`, where `e` is the reprojection error in the
//!   pixels of the undistorted image (the normalized error times the focal lengths; for the
//!   models without distortion exactly the pixel error) and a point behind the camera is an
//!   outlier;
//! - local optimization whenever a minimal model has more inliers or a lower cost than every
//!   minimal model before it: Levenberg-Marquardt (25 iterations) of R (a rotation vector) and
//!   t on the truncated cost of the correspondences within `sqrt(5) t`, kept when its MSAC cost
//!   is the lowest so far; again on the best model at the end;
//! - adaptive stopping from the best inlier ratio (`log(1 - confidence) / log(1 - w^3)` times a
//!   multiplier), within `[min_iterations, max_iterations]`;
//! - a final refinement ([`AbsolutePoseOptions::refine`]): LM of R, t on the inliers'
//!   reprojection errors, least squares (those that leave the threshold dropping out). A
//!   Cauchy loss of scale 1 px measured worse: on 1,500 synthetic problems (0-80 % outliers,
//!   0.5-2 px noise, `scripts/absolute_pose_versus.py --problems 100`) it put 65.9 % of the
//!   poses within (0.005 units, 0.05 deg), least squares 73.3 %, PoseLib 2.0.5 72.8 %
//!   (docs/localization.md).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::camera::Camera;
use super::lo_ransac::rodrigues;
use super::msac::{HLoss, Sampler, damped_step, samples_needed, truncated_cost};
use super::{LoRansacOptions, Mat3, Pose, mat_mul, mat_vec};
use crate::error::{Error, Result};

/// Settings of [`absolute_pose`].
#[derive(Debug, Clone)]
pub struct AbsolutePoseOptions {
    /// Inlier threshold on the reprojection error, in pixels (hloc's 12 by default).
    pub threshold: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    /// Probability of having drawn one all-inlier sample, for the adaptive stop.
    pub confidence: f64,
    /// The adaptive stop's sample count is multiplied by this (PoseLib's 3).
    pub trials_multiplier: f64,
    /// Levenberg-Marquardt iterations of each local optimization (PoseLib's 25).
    pub lo_iterations: usize,
    /// The final least-squares refinement on the inliers (on by default, as PoseLib and
    /// COLMAP refine).
    pub refine: bool,
    /// The correspondences come most confident first: PROSAC sampling.
    pub prosac: bool,
    pub seed: u64,
    /// A wall-time limit on the sampling; none by default (it would make the result depend
    /// on the machine).
    pub max_time: Option<std::time::Duration>,
}

impl Default for AbsolutePoseOptions {
    fn default() -> Self {
        Self {
            threshold: 12.0,
            min_iterations: 1000,
            max_iterations: 100_000,
            confidence: 0.9999,
            trials_multiplier: 3.0,
            lo_iterations: 25,
            refine: true,
            prosac: false,
            seed: 0,
            max_time: None,
        }
    }
}

impl AbsolutePoseOptions {
    fn sampling(&self) -> LoRansacOptions {
        LoRansacOptions {
            threshold: self.threshold,
            min_iterations: self.min_iterations,
            max_iterations: self.max_iterations,
            confidence: self.confidence,
            trials_multiplier: self.trials_multiplier,
            prosac: self.prosac,
            seed: self.seed,
            ..LoRansacOptions::default()
        }
    }
}

/// What [`absolute_pose`] found: the pose (world to camera, `x_cam = R X + t`), which
/// correspondences are its inliers, and how the search went.
#[derive(Debug, Clone)]
pub struct AbsolutePose {
    pub pose: Pose,
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// Minimal samples drawn.
    pub iterations: usize,
    /// Mean reprojection error of the inliers, in pixels (undistorted image).
    pub mean_error: f64,
}

/// The correspondences with their undistorted normalized 2-D points (None: unusable).
struct Problem<'a> {
    n: Vec<Option<[f64; 2]>>,
    x: &'a [[f64; 3]],
    fx: f64,
    fy: f64,
    t2: f64,
}

impl Problem<'_> {
    fn len(&self) -> usize {
        self.x.len()
    }

    /// The residual (pixels) of correspondence `i` under `p`; None behind the camera or for an
    /// unusable correspondence.
    #[inline]
    fn residual(&self, p: &Pose, i: usize) -> Option<[f64; 2]> {
        let n = self.n[i]?;
        let c = transform(p, self.x[i]);
        if c[2].is_nan() || c[2] <= 0.0 {
            return None;
        }
        let r = [
            self.fx * (c[0] / c[2] - n[0]),
            self.fy * (c[1] / c[2] - n[1]),
        ];
        (r[0].is_finite() && r[1].is_finite()).then_some(r)
    }

    #[inline]
    fn error2(&self, p: &Pose, i: usize) -> f64 {
        self.residual(p, i)
            .map_or(f64::INFINITY, |r| r[0] * r[0] + r[1] * r[1])
    }

    fn score_against(&self, p: &Pose, bound: Option<(f64, usize)>) -> Option<(f64, usize)> {
        truncated_cost(self.len(), self.t2, bound, |i| self.error2(p, i))
    }

    fn score(&self, p: &Pose) -> (f64, usize) {
        self.score_against(p, None).unwrap_or((f64::INFINITY, 0))
    }

    fn inliers_within(&self, p: &Pose, t2: f64) -> Vec<usize> {
        (0..self.len())
            .filter(|&i| self.error2(p, i) < t2)
            .collect()
    }

    /// Local optimization: LM on the truncated cost over the correspondences within
    /// `sqrt(5) t`; `p` itself with 3 of them or fewer.
    fn optimize(&self, p: Pose, iterations: usize) -> Pose {
        let idx = self.inliers_within(&p, 5.0 * self.t2);
        if idx.len() <= 3 {
            return p;
        }
        self.refine_with(p, &idx, HLoss::Truncated(self.t2), iterations)
    }

    /// Levenberg-Marquardt of R (rotation vector on the left) and t over the correspondences
    /// `idx` on the sum of `loss` of their squared reprojection errors, with the analytic
    /// Jacobian; at most `iterations` accepted steps.
    fn refine_with(&self, pose: Pose, idx: &[usize], loss: HLoss, iterations: usize) -> Pose {
        let cost = |p: &Pose| -> f64 {
            idx.iter()
                .map(|&i| loss.cost(self.error2(p, i).min(f64::MAX)))
                .sum()
        };
        let mut p = pose;
        let mut c = cost(&p);
        if !c.is_finite() {
            return pose;
        }
        let mut lambda = 1e-3;
        for _ in 0..iterations {
            let mut jtj = [[0.0f64; 6]; 6];
            let mut jtr = [0.0f64; 6];
            let mut active = 0;
            for &i in idx {
                let Some(r) = self.residual(&p, i) else {
                    continue;
                };
                let w = loss.weight(r[0] * r[0] + r[1] * r[1]);
                if w <= 0.0 {
                    continue;
                }
                active += 1;
                let rx = mat_vec(&p.r, self.x[i]);
                let c3 = [rx[0] + p.t[0], rx[1] + p.t[1], rx[2] + p.t[2]];
                let iz = 1.0 / c3[2];
                // d(pixel)/d(camera point).
                let du = [self.fx * iz, 0.0, -self.fx * c3[0] * iz * iz];
                let dv = [0.0, self.fy * iz, -self.fy * c3[1] * iz * iz];
                // d(camera point)/d(w) = -[R X]x, d/dt = I.
                let col = |d: &[f64; 3]| -> [f64; 6] {
                    // d . ([w] x RX) = w . (RX x d)
                    let g = [
                        rx[1] * d[2] - rx[2] * d[1],
                        rx[2] * d[0] - rx[0] * d[2],
                        rx[0] * d[1] - rx[1] * d[0],
                    ];
                    [g[0], g[1], g[2], d[0], d[1], d[2]]
                };
                for (row, res) in [(col(&du), r[0]), (col(&dv), r[1])] {
                    for a in 0..6 {
                        jtr[a] += w * row[a] * res;
                        for b in 0..6 {
                            jtj[a][b] += w * row[a] * row[b];
                        }
                    }
                }
            }
            if active < 3 {
                break;
            }
            let Some((q, cq)) = damped_step(&jtj, &jtr, &mut lambda, c, |d| {
                let q = Pose {
                    r: mat_mul(&rodrigues([d[0], d[1], d[2]]), &p.r),
                    t: [p.t[0] + d[3], p.t[1] + d[4], p.t[2] + d[5]],
                };
                let cq = cost(&q);
                (q, cq)
            }) else {
                break;
            };
            let improved = c - cq > 1e-10 * c.max(1e-30);
            (p, c) = (q, cq);
            if !improved {
                break;
            }
        }
        p
    }
}

/// `R x + t`.
#[inline]
fn transform(p: &Pose, x: [f64; 3]) -> [f64; 3] {
    let c = mat_vec(&p.r, x);
    [c[0] + p.t[0], c[1] + p.t[1], c[2] + p.t[2]]
}

/// The pose of a camera from pixels `points2d` (COLMAP's convention: the top-left pixel's
/// centre at (0.5, 0.5)) and their world points `points3d`, by LO-RANSAC (see the module).
///
/// An error for input that cannot mean anything: lengths that differ, a camera model the
/// solver does not support or with invalid parameters, a threshold that is not positive and
/// finite, `min_iterations` above `max_iterations`. Ok(None) when there is no pose to give:
/// fewer than 4 usable correspondences (finite, undistortable), or no pose with 4 inliers.
/// (Front ends that refuse non-finite input call [`super::check_finite`] first.)
pub fn absolute_pose(
    points2d: &[[f64; 2]],
    points3d: &[[f64; 3]],
    camera: &Camera,
    o: &AbsolutePoseOptions,
) -> Result<Option<AbsolutePose>> {
    if points2d.len() != points3d.len() {
        return Err(Error::InvalidInput(format!(
            "{} 2-D points but {} 3-D points",
            points2d.len(),
            points3d.len()
        )));
    }
    camera.require_perspective()?;
    if o.min_iterations > o.max_iterations {
        return Err(Error::InvalidInput(format!(
            "min_iterations {} is above max_iterations {}",
            o.min_iterations, o.max_iterations
        )));
    }
    if !(o.threshold.is_finite() && o.threshold > 0.0) {
        return Err(Error::InvalidInput(format!(
            "the reprojection threshold must be a positive number of pixels, not {}",
            o.threshold
        )));
    }
    let (fx, fy) = camera.focals();
    let normalized: Vec<Option<[f64; 2]>> = points2d
        .iter()
        .zip(points3d)
        .map(|(p, x)| {
            if x.iter().all(|v| v.is_finite()) {
                camera.undistort(*p)
            } else {
                None
            }
        })
        .collect();
    let usable: Vec<usize> = (0..normalized.len())
        .filter(|&i| normalized[i].is_some())
        .collect();
    if usable.len() < 4 {
        return Ok(None);
    }
    let problem = Problem {
        n: normalized,
        x: points3d,
        fx,
        fy,
        t2: o.threshold * o.threshold,
    };
    let lo = o.sampling();
    let n = usable.len();
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let mut best: Option<(f64, usize, Pose)> = None;
    let (mut minimal_cost, mut minimal_count) = (f64::INFINITY, 0);
    let mut needed = lo.max_iterations;
    let mut it = 0;
    let start = std::time::Instant::now();
    let mut s = Vec::with_capacity(3);
    let mut sampler = Sampler::new(n, 3, &lo);
    let beats = |best: &Option<(f64, usize, Pose)>, cost: f64| {
        best.as_ref().is_none_or(|(c, _, _)| cost < *c)
    };
    while it < needed.clamp(lo.min_iterations, lo.max_iterations) {
        if o.max_time.is_some_and(|limit| start.elapsed() > limit) {
            break;
        }
        it += 1;
        sampler.draw(&mut rng, &mut s);
        let idx = [usable[s[0]], usable[s[1]], usable[s[2]]];
        let rays = idx.map(|i| {
            let q = problem.n[i].unwrap_or([0.0, 0.0]);
            [q[0], q[1], 1.0]
        });
        let world = idx.map(|i| points3d[i]);
        let mut chosen = None;
        for pose in super::p3p::p3p(&rays, &world) {
            let Some((cost, count)) =
                problem.score_against(&pose, Some((minimal_cost, minimal_count)))
            else {
                continue;
            };
            // A Some beat the minimal models before it (see score_against's bound).
            chosen = Some(pose);
            minimal_cost = minimal_cost.min(cost);
            minimal_count = minimal_count.max(count);
            if count >= 4 && beats(&best, cost) {
                best = Some((cost, count, pose));
            }
        }
        let Some(pose) = chosen else {
            continue;
        };
        let refined = problem.optimize(pose, o.lo_iterations);
        let (cost, count) = problem.score(&refined);
        if count >= 4 && beats(&best, cost) {
            best = Some((cost, count, refined));
        }
        if let Some((_, count, _)) = &best {
            needed = samples_needed(*count as f64 / n as f64, 3, &lo);
        }
    }
    let Some((cost, _, pose)) = best else {
        return Ok(None);
    };
    let refined = problem.optimize(pose, o.lo_iterations);
    let mut pose = if problem.score(&refined).0 < cost {
        refined
    } else {
        pose
    };
    if o.refine {
        let idx = problem.inliers_within(&pose, problem.t2);
        // Kept as PoseLib keeps it, whatever the count of inliers at the threshold (an outlier
        // near the threshold may cross it either way).
        pose = problem.refine_with(pose, &idx, HLoss::Truncated(problem.t2), 100);
    }
    let inlier_idx = problem.inliers_within(&pose, problem.t2);
    if inlier_idx.len() < 4 {
        return Ok(None);
    }
    let mut inliers = vec![false; points2d.len()];
    let mut total = 0.0;
    for &i in &inlier_idx {
        inliers[i] = true;
        total += problem.error2(&pose, i).sqrt();
    }
    Ok(Some(AbsolutePose {
        pose,
        num_inliers: inlier_idx.len(),
        inliers,
        iterations: it,
        mean_error: total / inlier_idx.len() as f64,
    }))
}

/// The camera centre `-R^T t` of a world-to-camera pose.
pub fn camera_center(p: &Pose) -> [f64; 3] {
    let rt = super::transpose(&p.r);
    let c = mat_vec(&rt, p.t);
    [-c[0], -c[1], -c[2]]
}

/// The unit quaternion `(w, x, y, z)` of a rotation matrix (w >= 0), COLMAP's and hloc's
/// order.
pub fn rotation_to_quaternion(r: &Mat3) -> [f64; 4] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
        ]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        [
            (r[2][1] - r[1][2]) / s,
            0.25 * s,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
        ]
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        [
            (r[0][2] - r[2][0]) / s,
            (r[0][1] + r[1][0]) / s,
            0.25 * s,
            (r[1][2] + r[2][1]) / s,
        ]
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        [
            (r[1][0] - r[0][1]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            0.25 * s,
        ]
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / n)
}

/// The rotation of a quaternion `(w, x, y, z)` (normalized here).
pub fn quaternion_to_rotation(q: [f64; 4]) -> Mat3 {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::camera::CameraModel;
    use crate::geometry::rotation_error_deg;
    use rand::Rng;
    use rand_distr::{Distribution, Normal};

    /// Pixels, world points, the true pose, which correspondences are inliers.
    pub(crate) type Scene = (Vec<[f64; 2]>, Vec<[f64; 3]>, Pose, Vec<bool>);

    /// A random localization problem: a camera looking at points 3-10 units away, their pixels
    /// with `noise` px of Gaussian noise, a share `outliers` of them replaced by random pixels.
    pub(crate) fn scene(seed: u64, n: usize, outliers: f64, noise: f64, camera: &Camera) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let r = rodrigues([
            rng.gen_range(-3.0..3.0),
            rng.gen_range(-3.0..3.0),
            rng.gen_range(-3.0..3.0),
        ]);
        let t = [
            rng.gen_range(-5.0..5.0),
            rng.gen_range(-5.0..5.0),
            rng.gen_range(-5.0..5.0),
        ];
        let pose = Pose { r, t };
        let rt = super::super::transpose(&r);
        let gauss = Normal::new(0.0, noise.max(1e-300)).unwrap();
        let (w, h) = (camera.width as f64, camera.height as f64);
        let (mut p2, mut p3, mut truth) = (Vec::new(), Vec::new(), Vec::new());
        while p2.len() < n {
            let px = [rng.gen_range(0.0..w), rng.gen_range(0.0..h)];
            let Some(ray) = camera.undistort(px) else {
                continue;
            };
            let depth = rng.gen_range(3.0..10.0);
            let c = [ray[0] * depth, ray[1] * depth, depth];
            let world = mat_vec(&rt, [c[0] - t[0], c[1] - t[1], c[2] - t[2]]);
            let outlier = rng.gen_bool(outliers);
            let q = if outlier {
                [rng.gen_range(0.0..w), rng.gen_range(0.0..h)]
            } else {
                let q = camera.project(c).unwrap();
                if noise > 0.0 {
                    [q[0] + gauss.sample(&mut rng), q[1] + gauss.sample(&mut rng)]
                } else {
                    q
                }
            };
            p2.push(q);
            p3.push(world);
            truth.push(!outlier);
        }
        (p2, p3, pose, truth)
    }

    fn errors(p: &Pose, truth: &Pose) -> (f64, f64) {
        let (c, ct) = (camera_center(p), camera_center(truth));
        let d = ((c[0] - ct[0]).powi(2) + (c[1] - ct[1]).powi(2) + (c[2] - ct[2]).powi(2)).sqrt();
        (rotation_error_deg(&p.r, &truth.r), d)
    }

    fn cam(model: &str) -> Camera {
        let model = CameraModel::from_name(model).unwrap();
        let params = match model.name() {
            "SIMPLE_PINHOLE" => vec![800.0, 320.0, 240.0],
            "PINHOLE" => vec![800.0, 780.0, 322.0, 238.0],
            "SIMPLE_RADIAL" => vec![800.0, 320.0, 240.0, -0.08],
            "RADIAL" => vec![800.0, 320.0, 240.0, -0.1, 0.02],
            _ => vec![800.0, 790.0, 320.0, 240.0, -0.15, 0.03, 0.001, -0.001],
        };
        Camera::new(model, 640, 480, params).unwrap()
    }

    /// 0-80 % outliers, 1 px noise, every supported camera model: the pose within 0.5 degrees
    /// and 0.05 units, and the inliers found are the true ones but for a few.
    #[test]
    fn localizes_with_outliers_and_every_camera_model() {
        let models = [
            "SIMPLE_PINHOLE",
            "PINHOLE",
            "SIMPLE_RADIAL",
            "RADIAL",
            "OPENCV",
        ];
        for (k, model) in models.iter().enumerate() {
            let camera = cam(model);
            for (j, outliers) in [0.0, 0.3, 0.6, 0.8].into_iter().enumerate() {
                let seed = (k * 10 + j) as u64;
                let (p2, p3, truth, is_inlier) = scene(seed, 300, outliers, 1.0, &camera);
                let o = AbsolutePoseOptions {
                    seed,
                    ..Default::default()
                };
                let est = absolute_pose(&p2, &p3, &camera, &o).unwrap().unwrap();
                let (rot, pos) = errors(&est.pose, &truth);
                assert!(
                    rot < 0.5 && pos < 0.05,
                    "{model} {outliers}: {rot} deg, {pos}"
                );
                let wrong = (0..p2.len())
                    .filter(|&i| est.inliers[i] != is_inlier[i])
                    .count();
                // Outliers that land within 12 px of their point's projection are inliers.
                assert!(wrong <= 15, "{model} {outliers}: {wrong} misclassified");
                assert!(est.mean_error < 2.0);
            }
        }
    }

    /// The local optimization and the final refinement make the pose better than the minimal
    /// solution's: on noisy scenes the refined pose is more accurate than LO-RANSAC without
    /// refinement or local optimization would be, on average over 20 scenes.
    #[test]
    fn refinement_improves_on_minimal_samples() {
        let camera = cam("SIMPLE_PINHOLE");
        let (mut with, mut without) = (0.0, 0.0);
        for seed in 0..20 {
            let (p2, p3, truth, _) = scene(100 + seed, 100, 0.3, 2.0, &camera);
            let full = AbsolutePoseOptions {
                seed,
                ..Default::default()
            };
            let bare = AbsolutePoseOptions {
                seed,
                refine: false,
                lo_iterations: 0,
                ..Default::default()
            };
            let a = absolute_pose(&p2, &p3, &camera, &full).unwrap().unwrap();
            let b = absolute_pose(&p2, &p3, &camera, &bare).unwrap().unwrap();
            with += errors(&a.pose, &truth).1;
            without += errors(&b.pose, &truth).1;
        }
        assert!(with < 0.8 * without, "refined {with}, minimal {without}");
    }

    #[test]
    fn no_made_up_poses() {
        let camera = cam("PINHOLE");
        let (p2, p3, _, _) = scene(7, 50, 0.0, 0.5, &camera);
        let o = AbsolutePoseOptions::default();
        // Fewer than 4 correspondences: none.
        assert!(
            absolute_pose(&p2[..3], &p3[..3], &camera, &o)
                .unwrap()
                .is_none()
        );
        // Pure noise: no pose with consensus (or one supported by at most a handful).
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let noise2: Vec<[f64; 2]> = (0..50)
            .map(|_| [rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)])
            .collect();
        let o_tight = AbsolutePoseOptions {
            threshold: 1.0,
            ..Default::default()
        };
        if let Some(e) = absolute_pose(&noise2, &p3, &camera, &o_tight).unwrap() {
            assert!(e.num_inliers < 10, "{} inliers of noise", e.num_inliers);
        }
        // Non-finite points are unusable, not poison.
        let mut bad3 = p3.clone();
        bad3[0] = [f64::NAN, 0.0, 0.0];
        bad3[1] = [f64::INFINITY, 0.0, 0.0];
        let e = absolute_pose(&p2, &bad3, &camera, &o).unwrap().unwrap();
        assert!(!e.inliers[0] && !e.inliers[1] && e.num_inliers >= 45);
        // Lengths that differ, bad thresholds, iteration bounds, unsupported models: errors.
        assert!(absolute_pose(&p2[..4], &p3[..5], &camera, &o).is_err());
        let inverted = AbsolutePoseOptions {
            min_iterations: 10,
            max_iterations: 9,
            ..Default::default()
        };
        let e = absolute_pose(&p2, &p3, &camera, &inverted)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("min_iterations 10 is above max_iterations 9"),
            "{e}"
        );
        for t in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let o = AbsolutePoseOptions {
                threshold: t,
                ..Default::default()
            };
            assert!(absolute_pose(&p2, &p3, &camera, &o).is_err());
        }
        let fisheye =
            Camera::new(CameraModel::from_id(5).unwrap(), 640, 480, vec![1.0; 8]).unwrap();
        let e = absolute_pose(&p2, &p3, &fisheye, &o)
            .unwrap_err()
            .to_string();
        assert!(e.contains("OPENCV_FISHEYE"), "{e}");
    }

    #[test]
    fn same_seed_same_pose() {
        let camera = cam("OPENCV");
        let (p2, p3, _, _) = scene(9, 200, 0.5, 1.0, &camera);
        let o = AbsolutePoseOptions {
            seed: 4,
            ..Default::default()
        };
        let a = absolute_pose(&p2, &p3, &camera, &o).unwrap().unwrap();
        let b = absolute_pose(&p2, &p3, &camera, &o).unwrap().unwrap();
        assert_eq!(a.pose, b.pose);
        assert_eq!(a.inliers, b.inliers);
    }

    #[test]
    fn quaternions_round_trip() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..200 {
            let r = rodrigues([
                rng.gen_range(-3.1..3.1),
                rng.gen_range(-3.1..3.1),
                rng.gen_range(-3.1..3.1),
            ]);
            let q = rotation_to_quaternion(&r);
            assert!(q[0] >= 0.0);
            let back = quaternion_to_rotation(q);
            for i in 0..3 {
                for j in 0..3 {
                    assert!((r[i][j] - back[i][j]).abs() < 1e-12);
                }
            }
        }
        // The identity and a half turn about x.
        let q = rotation_to_quaternion(&[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]);
        assert!((q[1].abs() - 1.0).abs() < 1e-12);
    }
}
