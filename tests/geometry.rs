//! Geometry on synthetic data: DLT, RANSAC homography, 5-point pose.

use clustergnn::geometry::{self, Mat3, apply_h};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn h_true() -> Mat3 {
    [
        [0.9, -0.2, 30.0],
        [0.15, 1.1, -12.0],
        [0.0002, -0.0001, 1.0],
    ]
}

#[test]
fn dlt_recovers_a_known_homography_from_exact_points() {
    let h = h_true();
    let p0: Vec<[f64; 2]> = (0..12)
        .map(|i| [(i * 53 % 640) as f64, (i * 97 % 480) as f64])
        .collect();
    let p1: Vec<[f64; 2]> = p0.iter().map(|&p| apply_h(&h, p)).collect();
    let est = geometry::homography_dlt(&p0, &p1).unwrap();
    for i in 0..3 {
        for j in 0..3 {
            assert!(
                (est[i][j] - h[i][j]).abs() < 1e-6 * (1.0 + h[i][j].abs()),
                "{est:?}"
            );
        }
    }
    assert!(geometry::corner_error(&est, &h, (640, 480)) < 1e-6);
}

#[test]
fn ransac_recovers_homography_with_half_outliers_and_noise() {
    let h = h_true();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut p0 = Vec::new();
    let mut p1 = Vec::new();
    for i in 0..400 {
        let p = [rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)];
        p0.push(p);
        if i % 2 == 0 {
            let q = apply_h(&h, p);
            // Noise of 1 px standard deviation (sum of uniforms).
            let n = |r: &mut ChaCha8Rng| (0..3).map(|_| r.gen_range(-1.0..1.0)).sum::<f64>();
            p1.push([q[0] + n(&mut rng), q[1] + n(&mut rng)]);
        } else {
            p1.push([rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)]);
        }
    }
    let est = geometry::ransac_homography(&p0, &p1, 3.0, 0).unwrap();
    let err = geometry::corner_error(&est.model, &h, (640, 480));
    assert!(err < 0.5, "corner error {err}");
    let inl = est.inliers.iter().filter(|&&b| b).count();
    assert!((180..=230).contains(&inl), "{inl} inliers");
    // Seeded: the same run gives the same model.
    let again = geometry::ransac_homography(&p0, &p1, 3.0, 0).unwrap();
    assert_eq!(again.model, est.model);
    assert!(geometry::ransac_homography(&p0[..3], &p1[..3], 3.0, 0).is_none());
}

fn rot(ax: f64, ay: f64, az: f64) -> Mat3 {
    let (cx, sx, cy, sy, cz, sz) = (ax.cos(), ax.sin(), ay.cos(), ay.sin(), az.cos(), az.sin());
    let rx = [[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]];
    let ry = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
    let rz = [[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]];
    geometry::mat_mul(&rz, &geometry::mat_mul(&ry, &rx))
}

#[test]
fn five_point_ransac_recovers_a_known_pose() {
    let r = rot(0.05, -0.12, 0.03);
    let t = [0.8, 0.1, 0.2];
    let k: Mat3 = [[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]];
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (mut p0, mut p1) = (Vec::new(), Vec::new());
    while p0.len() < 300 {
        let x = [
            rng.gen_range(-3.0..3.0),
            rng.gen_range(-2.0..2.0),
            rng.gen_range(4.0..10.0),
        ];
        let x1 = geometry::mat_vec(&r, x);
        let x1 = [x1[0] + t[0], x1[1] + t[1], x1[2] + t[2]];
        let proj = |v: [f64; 3]| [600.0 * v[0] / v[2] + 320.0, 600.0 * v[1] / v[2] + 240.0];
        let (a, b) = (proj(x), proj(x1));
        if x1[2] <= 0.0 || !(0.0..640.0).contains(&b[0]) || !(0.0..480.0).contains(&b[1]) {
            continue;
        }
        let noise = |r: &mut ChaCha8Rng| r.gen_range(-0.5..0.5);
        p0.push([a[0] + noise(&mut rng), a[1] + noise(&mut rng)]);
        if p0.len() % 5 == 0 {
            p1.push([rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)]);
        } else {
            p1.push([b[0] + noise(&mut rng), b[1] + noise(&mut rng)]);
        }
    }
    let est = geometry::estimate_pose(&p0, &p1, &k, &k, 1.0, 0).unwrap();
    let err = geometry::pose_error_deg(&est.model, &r, &t);
    assert!(err < 1.0, "pose error {err} degrees");
    // The translation sign is resolved by cheirality, not only its direction.
    let dot: f64 = est.model.t.iter().zip(&t).map(|(a, b)| a * b).sum();
    assert!(dot > 0.0);
}

#[test]
fn epipolar_distance_is_zero_for_true_correspondences() {
    let r = rot(0.0, 0.1, 0.0);
    let t = [1.0, 0.0, 0.0];
    let e = geometry::mat_mul(&geometry::skew(&t), &r);
    let x = [0.3, -0.2, 5.0];
    let y = geometry::mat_vec(&r, x);
    let y = [y[0] + t[0], y[1] + t[1], y[2] + t[2]];
    let d = geometry::symmetric_epipolar_distance(
        [x[0] / x[2], x[1] / x[2]],
        [y[0] / y[2], y[1] / y[2]],
        &e,
    );
    assert!(d < 1e-12);
    let d = geometry::symmetric_epipolar_distance(
        [x[0] / x[2], x[1] / x[2] + 0.05],
        [y[0] / y[2], y[1] / y[2]],
        &e,
    );
    assert!(d > 5e-4);
}
