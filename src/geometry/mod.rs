//! Two-view geometry: homography (normalized DLT, seeded RANSAC with refit on the inliers),
//! essential matrix (5-point RANSAC) with pose recovery by cheirality, and the error measures of
//! the paper's evaluation. Plain RANSAC's solvers are `kornia-3d`'s; this module adapts them to
//! row-major `[[f64; 3]; 3]` matrices and adds what they lack (pose selection, errors, AUC).
//! The default LO-RANSAC ([`lo_ransac_pose`], [`lo_ransac_homography`],
//! [`lo_ransac_fundamental`]) has its own 5-point solver ([`five_point`]).

mod absolute;
pub mod camera;
pub mod five_point;
mod lo_ransac;
mod msac;
pub mod p3p;

pub use absolute::{
    AbsolutePose, AbsolutePoseOptions, absolute_pose, camera_center, quaternion_to_rotation,
    rotation_to_quaternion,
};
pub use camera::{Camera, CameraModel};
pub use lo_ransac::{LoRansacOptions, lo_ransac_pose};
pub use msac::{lo_ransac_fundamental, lo_ransac_homography};

/// Which robust estimator fits a two-view model (pose, homography, fundamental matrix).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Estimator {
    /// Plain RANSAC (kornia-3d's, 2000 samples): 5-point pose by cheirality, 4-point
    /// homography refit by least squares, 8-point fundamental matrix.
    Ransac,
    /// [`lo_ransac_pose`], [`lo_ransac_homography`], [`lo_ransac_fundamental`]: MSAC
    /// scoring, local optimization (least squares, Levenberg-Marquardt), adaptive stopping.
    /// The default: better than `ransac` on the dev sets over 20 seeds (models/MODEL.md).
    #[default]
    LoRansac,
    /// `lo-ransac` drawing its samples by PROSAC ([`LoRansacOptions::prosac`]): the
    /// correspondences must come most confident first (`eval` and `score` order the matches
    /// by their scores for it).
    Prosac,
}

/// The one grammar of estimator names, for the CLI and Python alike.
impl crate::types::Choice for Estimator {
    const WHAT: &'static str = "estimator";
    const CHOICES: &'static [(Self, &'static str, &'static str)] = &[
        (
            Self::LoRansac,
            "lo-ransac",
            "MSAC, local optimization, adaptive stopping (the default)",
        ),
        (
            Self::Prosac,
            "prosac",
            "lo-ransac drawing its samples most confident first",
        ),
        (
            Self::Ransac,
            "ransac",
            "plain RANSAC (kornia-3d's, 2000 samples)",
        ),
    ];
}

impl Estimator {
    /// The name the CLI's `--estimator` and Python's `estimator=` take.
    pub fn name(self) -> &'static str {
        crate::types::Choice::name(self)
    }
}

impl std::fmt::Display for Estimator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(crate::types::Choice::name(*self))
    }
}

impl std::str::FromStr for Estimator {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> crate::error::Result<Self> {
        crate::types::Choice::from_name(s)
    }
}

/// Refuses what no two-view fit can mean: unequal point counts, a coordinate that is not
/// finite, a threshold that is not a positive number of pixels. The estimators themselves give
/// "no model" on such input; front ends (Python) call this first for a clear error.
pub fn check_correspondences(p0: &[[f64; 2]], p1: &[[f64; 2]], threshold: f64) -> Result<()> {
    if p0.len() != p1.len() {
        return Err(Error::InvalidInput(format!(
            "{} points in image 0 but {} in image 1",
            p0.len(),
            p1.len()
        )));
    }
    check_finite(p0, "the points of image 0")?;
    check_finite(p1, "the points of image 1")?;
    if !(threshold.is_finite() && threshold > 0.0) {
        return Err(Error::InvalidInput(format!(
            "threshold must be a positive number of pixels, got {threshold}"
        )));
    }
    Ok(())
}

/// Refuses points with a coordinate that is NaN or infinite, naming them `what`.
pub fn check_finite<const C: usize>(points: &[[f64; C]], what: &str) -> Result<()> {
    match points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        Some(i) => Err(Error::InvalidInput(format!(
            "{what} hold NaN or infinite values (row {i})"
        ))),
        None => Ok(()),
    }
}

/// Refuses a matrix that is not a camera's intrinsics: finite, positive focal lengths,
/// invertible.
pub fn check_intrinsics(k: &Mat3, what: &str) -> Result<()> {
    if !(k.iter().flatten().all(|v| v.is_finite())
        && k[0][0] > 0.0
        && k[1][1] > 0.0
        && invert(k).is_some())
    {
        return Err(Error::InvalidInput(format!(
            "{what} is not an intrinsics matrix (finite, positive focal lengths, invertible)"
        )));
    }
    Ok(())
}

/// LO-RANSAC's defaults with a threshold, a seed and `estimator`'s sampling (PROSAC or
/// uniform).
pub fn lo_options(threshold: f64, seed: u64, estimator: Estimator) -> LoRansacOptions {
    LoRansacOptions {
        threshold,
        seed,
        prosac: estimator == Estimator::Prosac,
        ..LoRansacOptions::default()
    }
}

/// The relative pose of pixel correspondences by `estimator` (threshold in pixels, seeded).
pub fn estimate_pose_with(
    estimator: Estimator,
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    k0: &Mat3,
    k1: &Mat3,
    threshold: f64,
    seed: u64,
) -> Option<Estimate<Pose>> {
    match estimator {
        Estimator::Ransac => estimate_pose(p0, p1, k0, k1, threshold, seed),
        Estimator::LoRansac | Estimator::Prosac => {
            lo_ransac_pose(p0, p1, k0, k1, &lo_options(threshold, seed, estimator))
        }
    }
}

/// The homography `p1 = H p0` by `estimator` (threshold in pixels on the transfer error, seeded).
pub fn estimate_homography_with(
    estimator: Estimator,
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    threshold: f64,
    seed: u64,
) -> Option<Estimate<Mat3>> {
    match estimator {
        Estimator::Ransac => ransac_homography(p0, p1, threshold, seed),
        Estimator::LoRansac | Estimator::Prosac => {
            lo_ransac_homography(p0, p1, &lo_options(threshold, seed, estimator))
        }
    }
}

/// The fundamental matrix by `estimator` (threshold in pixels on the Sampson error, seeded).
pub fn estimate_fundamental_with(
    estimator: Estimator,
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    threshold: f64,
    seed: u64,
) -> Option<Estimate<Mat3>> {
    match estimator {
        Estimator::Ransac => ransac_fundamental(p0, p1, threshold, seed),
        Estimator::LoRansac | Estimator::Prosac => {
            lo_ransac_fundamental(p0, p1, &lo_options(threshold, seed, estimator))
        }
    }
}

use kornia_3d::pose::{self, RansacParams};

use crate::error::{Error, Result};
use kornia_algebra::{Mat3F64, Vec2F64};

/// Row-major 3 x 3 matrix.
pub type Mat3 = [[f64; 3]; 3];

fn to_k(m: &Mat3) -> Mat3F64 {
    // kornia's matrices are column-major.
    Mat3F64::from_cols_array(&[
        m[0][0], m[1][0], m[2][0], m[0][1], m[1][1], m[2][1], m[0][2], m[1][2], m[2][2],
    ])
}

fn from_k(m: &Mat3F64) -> Mat3 {
    let c = m.0.to_cols_array();
    [[c[0], c[3], c[6]], [c[1], c[4], c[7]], [c[2], c[5], c[8]]]
}

fn pts(p: &[[f64; 2]]) -> Vec<Vec2F64> {
    p.iter().map(|q| Vec2F64::new(q[0], q[1])).collect()
}

pub fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

pub fn transpose(a: &Mat3) -> Mat3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = a[j][i];
        }
    }
    r
}

#[inline]
pub fn mat_vec(a: &Mat3, v: [f64; 3]) -> [f64; 3] {
    let row = |r: &[f64; 3]| r[0] * v[0] + r[1] * v[1] + r[2] * v[2];
    [row(&a[0]), row(&a[1]), row(&a[2])]
}

pub fn invert(a: &Mat3) -> Option<Mat3> {
    let k = to_k(a);
    let det = k.determinant();
    if !det.is_finite() || det.abs() < 1e-300 {
        return None;
    }
    Some(from_k(&k.inverse()))
}

/// Applies homography `h` to a point.
pub fn apply_h(h: &Mat3, p: [f64; 2]) -> [f64; 2] {
    let v = mat_vec(h, [p[0], p[1], 1.0]);
    [v[0] / v[2], v[1] / v[2]]
}

/// Least-squares homography from four or more correspondences (Hartley-normalized DLT), scaled
/// so that h33 = 1.
pub fn homography_dlt(p0: &[[f64; 2]], p1: &[[f64; 2]]) -> Option<Mat3> {
    let h = pose::homography_dlt(&pts(p0), &pts(p1)).ok()?;
    normalize_h(from_k(&h))
}

fn normalize_h(h: Mat3) -> Option<Mat3> {
    let s = h[2][2];
    if s.abs() < 1e-12 || !s.is_finite() {
        return Some(h);
    }
    let r = h.map(|row| row.map(|v| v / s));
    r.iter().flatten().all(|v| v.is_finite()).then_some(r)
}

/// A robust estimate and its inlier mask.
#[derive(Debug, Clone)]
pub struct Estimate<M> {
    pub model: M,
    pub inliers: Vec<bool>,
}

/// Homography by RANSAC (4-point samples, `threshold` in pixels, seeded), refit by least squares
/// on the inliers. None when fewer than 4 correspondences or no consensus.
pub fn ransac_homography(
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    threshold: f64,
    seed: u64,
) -> Option<Estimate<Mat3>> {
    if p0.len() < 4 {
        return None;
    }
    let params = RansacParams {
        max_iterations: 2000,
        threshold,
        min_inliers: 4,
        random_seed: Some(seed),
        refit: true,
    };
    let r = pose::ransac_homography(&pts(p0), &pts(p1), &params).ok()?;
    let mut model = normalize_h(from_k(&r.model))?;
    let mut inliers = r.inliers;
    // Local refinement: least squares on the inliers, re-selecting them, a few rounds.
    for _ in 0..3 {
        let (a, b): (Vec<[f64; 2]>, Vec<[f64; 2]>) = (0..p0.len())
            .filter(|&i| inliers[i])
            .map(|i| (p0[i], p1[i]))
            .unzip();
        let Some(refined) = homography_dlt(&a, &b) else {
            break;
        };
        let new_inliers: Vec<bool> = (0..p0.len())
            .map(|i| {
                let q = apply_h(&refined, p0[i]);
                (q[0] - p1[i][0]).powi(2) + (q[1] - p1[i][1]).powi(2) < threshold * threshold
            })
            .collect();
        if new_inliers.iter().filter(|&&b| b).count() < 4 {
            break;
        }
        let stable = new_inliers == inliers;
        model = refined;
        inliers = new_inliers;
        if stable {
            break;
        }
    }
    Some(Estimate { model, inliers })
}

/// Fundamental matrix by 8-point RANSAC (`threshold` in pixels, Sampson distance, seeded).
pub fn ransac_fundamental(
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    threshold: f64,
    seed: u64,
) -> Option<Estimate<Mat3>> {
    if p0.len() < 8 {
        return None;
    }
    let params = RansacParams {
        max_iterations: 2000,
        threshold,
        min_inliers: 8,
        random_seed: Some(seed),
        refit: false,
    };
    let r = pose::ransac_fundamental(&pts(p0), &pts(p1), &params).ok()?;
    Some(Estimate {
        model: from_k(&r.model),
        inliers: r.inliers,
    })
}

/// Mean distance between the four image corners `(0, 0), (w, 0), (w, h), (0, h)` mapped by the
/// estimated and by the true homography (the HPatches protocol of SuperPoint and the paper).
pub fn corner_error(h_est: &Mat3, h_true: &Mat3, (w, h): (u32, u32)) -> f64 {
    let (w, h) = (w as f64, h as f64);
    let corners = [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]];
    corners
        .iter()
        .map(|&c| {
            let a = apply_h(h_est, c);
            let b = apply_h(h_true, c);
            let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
            if d.is_finite() { d } else { f64::INFINITY }
        })
        .sum::<f64>()
        / 4.0
}

/// Relative pose: X1 = R X0 + t, t of unit length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub r: Mat3,
    pub t: [f64; 3],
}

/// Pixels to normalized camera coordinates.
pub fn normalize_points(p: &[[f64; 2]], k: &Mat3) -> Vec<[f64; 2]> {
    let ki = invert(k).unwrap_or([[0.0; 3]; 3]);
    p.iter()
        .map(|q| {
            let v = mat_vec(&ki, [q[0], q[1], 1.0]);
            [v[0] / v[2], v[1] / v[2]]
        })
        .collect()
}

/// Essential matrix by 5-point RANSAC on pixel correspondences with intrinsics `k0`, `k1`
/// (`threshold` in pixels, Sampson distance), then the pose of the four decompositions that puts
/// most inliers in front of both cameras. None when fewer than 5 correspondences or no
/// consensus.
pub fn estimate_pose(
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    k0: &Mat3,
    k1: &Mat3,
    threshold: f64,
    seed: u64,
) -> Option<Estimate<Pose>> {
    if p0.len() < 5 {
        return None;
    }
    let params = RansacParams {
        max_iterations: 2000,
        threshold,
        min_inliers: 5,
        random_seed: Some(seed),
        refit: false,
    };
    let r = pose::ransac_essential_5pt(&pts(p0), &pts(p1), &to_k(k0), &to_k(k1), &params).ok()?;
    let n0 = normalize_points(p0, k0);
    let n1 = normalize_points(p1, k1);
    let candidates = pose::decompose_essential(&r.model)?;
    let mut best: Option<(usize, Pose)> = None;
    for (rk, tk) in candidates.iter() {
        let pose = Pose {
            r: from_k(rk),
            t: unit([tk.x, tk.y, tk.z]),
        };
        let count = (0..p0.len())
            .filter(|&i| r.inliers[i] && in_front(&pose, n0[i], n1[i]))
            .count();
        if best.as_ref().is_none_or(|(c, _)| count > *c) {
            best = Some((count, pose));
        }
    }
    best.map(|(_, model)| Estimate {
        model,
        inliers: r.inliers,
    })
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-300);
    v.map(|x| x / n)
}

/// Whether the midpoint triangulation of a normalized correspondence has positive depth in both
/// cameras.
pub fn in_front(pose: &Pose, x0: [f64; 2], x1: [f64; 2]) -> bool {
    // Solve d0 R f0 - d1 f1 = -t in least squares for depths d0, d1.
    let f0 = [x0[0], x0[1], 1.0];
    let f1 = [x1[0], x1[1], 1.0];
    let a = mat_vec(&pose.r, f0);
    let b = f1.map(|v| -v);
    let c = pose.t.map(|v| -v);
    let dot = |u: [f64; 3], v: [f64; 3]| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
    let (aa, ab, bb) = (dot(a, a), dot(a, b), dot(b, b));
    let (ac, bc) = (dot(a, c), dot(b, c));
    let det = aa * bb - ab * ab;
    if det.abs() < 1e-12 {
        return false;
    }
    // The depths are these over `det`, which is positive (Cauchy-Schwarz): their signs
    // without the divisions.
    let d0 = (ac * bb - ab * bc) * det.signum();
    let d1 = (aa * bc - ab * ac) * det.signum();
    d0 > 0.0 && d1 > 0.0
}

/// Angle of a rotation matrix's difference from `r_true`, in degrees.
pub fn rotation_error_deg(r: &Mat3, r_true: &Mat3) -> f64 {
    let m = mat_mul(&transpose(r_true), r);
    let c = ((m[0][0] + m[1][1] + m[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
    c.acos().to_degrees()
}

/// Angle between translation directions in degrees, sign-agnostic (0..90), as in SuperGlue.
pub fn translation_error_deg(t: &[f64; 3], t_true: &[f64; 3]) -> f64 {
    let n =
        (t.iter().map(|v| v * v).sum::<f64>() * t_true.iter().map(|v| v * v).sum::<f64>()).sqrt();
    if n < 1e-15 {
        return 90.0;
    }
    let c = (t.iter().zip(t_true).map(|(a, b)| a * b).sum::<f64>() / n).clamp(-1.0, 1.0);
    let e = c.acos().to_degrees();
    e.min(180.0 - e)
}

/// The paper's pose error: max of the rotation and the translation-direction errors (degrees).
pub fn pose_error_deg(p: &Pose, r_true: &Mat3, t_true: &[f64; 3]) -> f64 {
    rotation_error_deg(&p.r, r_true).max(translation_error_deg(&p.t, t_true))
}

/// Skew-symmetric matrix of t.
pub fn skew(t: &[f64; 3]) -> Mat3 {
    [[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]
}

/// Symmetric epipolar distance of normalized correspondences under `E = [t]x R` (SuperGlue's
/// definition, squared-distance form in normalized coordinates).
pub fn symmetric_epipolar_distance(x0: [f64; 2], x1: [f64; 2], e: &Mat3) -> f64 {
    let p0 = [x0[0], x0[1], 1.0];
    let p1 = [x1[0], x1[1], 1.0];
    let ep0 = mat_vec(e, p0);
    let etp1 = mat_vec(&transpose(e), p1);
    let num = (p1[0] * ep0[0] + p1[1] * ep0[1] + p1[2] * ep0[2]).powi(2);
    num * (1.0 / (ep0[0].powi(2) + ep0[1].powi(2)) + 1.0 / (etp1[0].powi(2) + etp1[1].powi(2)))
}

/// Area under the recall-error curve up to each threshold, normalized to [0, 1] (SuperGlue's
/// `pose_auc`). Infinite errors count as failures.
pub fn auc(errors: &[f64], thresholds: &[f64]) -> Vec<f64> {
    let mut e: Vec<f64> = errors.to_vec();
    e.sort_by(f64::total_cmp);
    let n = e.len() as f64;
    thresholds
        .iter()
        .map(|&t| {
            if e.is_empty() {
                return 0.0;
            }
            let mut xs = vec![0.0];
            let mut ys = vec![0.0];
            for (i, &v) in e.iter().enumerate() {
                if v >= t {
                    break;
                }
                xs.push(v);
                ys.push((i + 1) as f64 / n);
            }
            let last = *ys.last().expect("nonempty");
            xs.push(t);
            ys.push(last);
            let area: f64 = (1..xs.len())
                .map(|i| (xs[i] - xs[i - 1]) * (ys[i] + ys[i - 1]) / 2.0)
                .sum();
            area / t
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimator_names_round_trip_and_match_serde() {
        for &(e, name, _) in <Estimator as crate::types::Choice>::CHOICES {
            assert_eq!(name.parse::<Estimator>().unwrap(), e);
            assert_eq!(e.to_string(), name);
            assert_eq!(serde_json::to_string(&e).unwrap(), format!("\"{name}\""));
        }
        let err = "magsac".parse::<Estimator>().unwrap_err().to_string();
        assert!(
            err.contains("unknown estimator `magsac`") && err.contains("lo-ransac"),
            "{err}"
        );
    }

    #[test]
    fn auc_matches_hand_computation() {
        // Errors 1 and 3 of 4 pairs (two failures), threshold 2: the recall is 0 on [0, 1) and
        // 1/4 on [1, 2): the trapezoid from (0, 0) to (1, 0.25) is 0.125, then 0.25 -> 0.375.
        let a = auc(&[1.0, 3.0, f64::INFINITY, f64::INFINITY], &[2.0, 4.0]);
        assert!((a[0] - 0.375 / 2.0).abs() < 1e-12);
        // Threshold 4: 0.125 + (3 - 1) * (0.25 + 0.5) / 2 + (4 - 3) * 0.5 = 0.125 + 0.75 + 0.5.
        assert!((a[1] - 1.375 / 4.0).abs() < 1e-12);
        assert_eq!(auc(&[0.0, 0.0], &[1.0]), vec![1.0]);
        assert_eq!(auc(&[], &[1.0]), vec![0.0]);
    }

    #[test]
    fn rotation_and_translation_errors() {
        let a = 10f64.to_radians();
        let r = [
            [a.cos(), -a.sin(), 0.0],
            [a.sin(), a.cos(), 0.0],
            [0.0, 0.0, 1.0],
        ];
        let i = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!((rotation_error_deg(&r, &i) - 10.0).abs() < 1e-9);
        assert!(translation_error_deg(&[1.0, 0.0, 0.0], &[-2.0, 0.0, 0.0]) < 1e-9);
        assert!((translation_error_deg(&[1.0, 0.0, 0.0], &[1.0, 1.0, 0.0]) - 45.0).abs() < 1e-9);
    }
}
