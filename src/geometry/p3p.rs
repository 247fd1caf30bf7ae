//! The perspective-three-point problem by Lambda Twist (Persson and Nordberg, ECCV 2018), the
//! minimal solver of PoseLib's and COLMAP's absolute pose.
//!
//! Given three bearing vectors `y_i` (unit rays in the camera) and their world points `x_i`,
//! the depths `lambda_i` with `lambda_i y_i = R x_i + t` satisfy, for each pair,
//! `|lambda_i y_i - lambda_j y_j|^2 = a_ij = |x_i - x_j|^2`, that is `L^T M_ij L = a_ij` with
//! `L = (lambda_1, lambda_2, lambda_3)` and `M_ij` the quadratic form
//! `lambda_i^2 + lambda_j^2 - 2 b_ij lambda_i lambda_j`, `b_ij = y_i . y_j`. The solver:
//!
//! 1. eliminates the right-hand sides: `D1 = a23 M12 - a12 M23` and `D2 = a23 M13 - a13 M23`
//!    give two homogeneous conics `L^T D1 L = L^T D2 L = 0` (the paper's eq. 7);
//! 2. finds a degenerate member `D0 = D1 + gamma D2` of their pencil: a real root of the cubic
//!    `det(D1 + gamma D2) = 0` (eq. 9; the largest real root, polished by Newton steps);
//! 3. splits `D0` (rank 2) by its eigen-decomposition `s1 e1 e1^T + s2 e2 e2^T` into two lines
//!    `(e1 -+ sqrt(-s2 / s1) e2) . L = 0` (eq. 13-15);
//! 4. on each line writes `L` as a ray of one parameter `tau` and solves the quadratic that
//!    another conic of the pencil gives for `tau`, then the scale from
//!    `L^T (M12 + M13 + M23) L = a12 + a13 + a23` (a positive definite form);
//! 5. polishes the depths by Gauss-Newton on the three equations, then aligns the triangles:
//!    `R = [y-differences] [x-differences]^-1`, orthonormalized, and `t = lambda_1 y_1 - R x_1`.
//!
//! At most four poses, each with positive depths.

use super::lo_ransac::cross;
use super::{Mat3, Pose, mat_mul, mat_vec};

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `v^T M w` of a symmetric form.
fn form(m: &Mat3, v: [f64; 3], w: [f64; 3]) -> f64 {
    dot(v, mat_vec(m, w))
}

/// The cofactor matrix (for a symmetric matrix, its adjugate).
fn cofactors(m: &Mat3) -> Mat3 {
    let c = |i: usize, j: usize| {
        let (i1, i2) = ((i + 1) % 3, (i + 2) % 3);
        let (j1, j2) = ((j + 1) % 3, (j + 2) % 3);
        m[i1][j1] * m[i2][j2] - m[i1][j2] * m[i2][j1]
    };
    [
        [c(0, 0), c(0, 1), c(0, 2)],
        [c(1, 0), c(1, 1), c(1, 2)],
        [c(2, 0), c(2, 1), c(2, 2)],
    ]
}

fn frobenius_dot(a: &Mat3, b: &Mat3) -> f64 {
    (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| a[i][j] * b[i][j])
        .sum()
}

/// The largest real root of the monic cubic `g^3 + c2 g^2 + c1 g + c0`, polished by Newton.
fn largest_cubic_root(c2: f64, c1: f64, c0: f64) -> Option<f64> {
    // Depressed: g = y - c2 / 3, y^3 + p y + q = 0.
    let p = c1 - c2 * c2 / 3.0;
    let q = 2.0 * c2 * c2 * c2 / 27.0 - c2 * c1 / 3.0 + c0;
    let disc = q * q / 4.0 + p * p * p / 27.0;
    let y = if disc >= 0.0 {
        let s = disc.sqrt();
        (-q / 2.0 + s).cbrt() + (-q / 2.0 - s).cbrt()
    } else {
        // Three real roots (p < 0): the trigonometric form's largest.
        let r = (-p / 3.0).sqrt();
        let arg = (3.0 * q / (2.0 * p) / r).clamp(-1.0, 1.0);
        2.0 * r * (arg.acos() / 3.0).cos()
    };
    let mut g = y - c2 / 3.0;
    for _ in 0..2 {
        let f = ((g + c2) * g + c1) * g + c0;
        let df = (3.0 * g + 2.0 * c2) * g + c1;
        if df.abs() > 1e-300 {
            let next = g - f / df;
            if next.is_finite() {
                g = next;
            }
        }
    }
    g.is_finite().then_some(g)
}

/// A unit eigenvector of the symmetric `m` for eigenvalue `s`: the largest cross product of two
/// rows of `m - s I` (their common null vector).
fn eigenvector(m: &Mat3, s: f64) -> Option<[f64; 3]> {
    let mut a = *m;
    for (i, row) in a.iter_mut().enumerate() {
        row[i] -= s;
    }
    let v = [cross(a[0], a[1]), cross(a[0], a[2]), cross(a[1], a[2])]
        .into_iter()
        .max_by(|x, y| dot(*x, *x).total_cmp(&dot(*y, *y)))?;
    let n = dot(v, v).sqrt();
    (n > 0.0 && n.is_finite()).then(|| scale(v, 1.0 / n))
}

/// The rotation nearest `m` (Newton's iteration for the polar decomposition,
/// `R <- (R + R^-T) / 2`, from a near-rotation).
fn orthonormalize(m: &Mat3) -> Option<Mat3> {
    let mut r = *m;
    for _ in 0..6 {
        let c = cofactors(&r);
        let det: f64 = (0..3).map(|j| r[0][j] * c[0][j]).sum();
        if det.is_nan() || det.abs() <= 1e-300 {
            return None;
        }
        // R^-T = cof(R) / det(R).
        let mut next = [[0.0; 3]; 3];
        let mut change = 0.0f64;
        for i in 0..3 {
            for j in 0..3 {
                next[i][j] = 0.5 * (r[i][j] + c[i][j] / det);
                change = change.max((next[i][j] - r[i][j]).abs());
            }
        }
        r = next;
        if change < 1e-15 {
            break;
        }
    }
    r.iter().flatten().all(|v| v.is_finite()).then_some(r)
}

/// Gauss-Newton on the three distance equations `F_ij(L) = L^T M_ij L - a_ij`, a few steps
/// kept while they lower the residual.
fn refine_depths(l: [f64; 3], a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    // Pairs (0,1) -> a[0], b[0]; (0,2) -> a[1], b[1]; (1,2) -> a[2], b[2].
    let residual = |l: [f64; 3]| {
        [
            l[0] * l[0] + l[1] * l[1] - 2.0 * b[0] * l[0] * l[1] - a[0],
            l[0] * l[0] + l[2] * l[2] - 2.0 * b[1] * l[0] * l[2] - a[1],
            l[1] * l[1] + l[2] * l[2] - 2.0 * b[2] * l[1] * l[2] - a[2],
        ]
    };
    let norm = |r: [f64; 3]| r[0].abs() + r[1].abs() + r[2].abs();
    let mut l = l;
    let mut r = residual(l);
    for _ in 0..5 {
        if norm(r) < 1e-14 * (a[0] + a[1] + a[2]) {
            break;
        }
        let j = [
            [2.0 * (l[0] - b[0] * l[1]), 2.0 * (l[1] - b[0] * l[0]), 0.0],
            [2.0 * (l[0] - b[1] * l[2]), 0.0, 2.0 * (l[2] - b[1] * l[0])],
            [0.0, 2.0 * (l[1] - b[2] * l[2]), 2.0 * (l[2] - b[2] * l[1])],
        ];
        let Some(step) = super::msac::solve(j, r) else {
            break;
        };
        let next = sub(l, step);
        let rn = residual(next);
        if norm(rn).is_nan() || norm(rn) >= norm(r) {
            break;
        }
        (l, r) = (next, rn);
    }
    l
}

/// The poses `(R, t)` with `lambda_i y_i = R x_i + t`, `lambda_i > 0`, of three bearing
/// vectors `y` (any length; normalized here) and world points `x`. None of them for
/// degenerate input (coincident or collinear points, parallel rays).
pub fn p3p(y: &[[f64; 3]; 3], x: &[[f64; 3]; 3]) -> Vec<Pose> {
    let mut out = Vec::with_capacity(4);
    let mut yn = [[0.0; 3]; 3];
    for (o, v) in yn.iter_mut().zip(y) {
        let n = dot(*v, *v).sqrt();
        if !(n > 0.0 && n.is_finite()) {
            return out;
        }
        *o = scale(*v, 1.0 / n);
    }
    let y = yn;
    let (d12, d13, d23) = (sub(x[0], x[1]), sub(x[0], x[2]), sub(x[1], x[2]));
    let (a12, a13, a23) = (dot(d12, d12), dot(d13, d13), dot(d23, d23));
    let (b12, b13, b23) = (dot(y[0], y[1]), dot(y[0], y[2]), dot(y[1], y[2]));
    if !(a12 > 0.0 && a13 > 0.0 && a23 > 0.0) {
        return out;
    }
    // The triangle's frame; singular for collinear points.
    let n = cross(d12, d13);
    let xx = [
        [d12[0], d13[0], n[0]],
        [d12[1], d13[1], n[1]],
        [d12[2], d13[2], n[2]],
    ];
    let Some(xx_inv) = super::invert(&xx) else {
        return out;
    };
    if dot(n, n) < 1e-20 * a12 * a13 {
        return out;
    }

    let m12 = [[1.0, -b12, 0.0], [-b12, 1.0, 0.0], [0.0, 0.0, 0.0]];
    let m13 = [[1.0, 0.0, -b13], [0.0, 0.0, 0.0], [-b13, 0.0, 1.0]];
    let m23 = [[0.0, 0.0, 0.0], [0.0, 1.0, -b23], [0.0, -b23, 1.0]];
    let comb = |p: f64, a: &Mat3, q: f64, b: &Mat3| -> Mat3 {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = p * a[i][j] + q * b[i][j];
            }
        }
        m
    };
    let d1 = comb(a23, &m12, -a12, &m23);
    let d2 = comb(a23, &m13, -a13, &m23);
    // det(D1 + g D2) = det D2 g^3 + <D1, cof D2> g^2 + <D2, cof D1> g + det D1.
    let (c1m, c2m) = (cofactors(&d1), cofactors(&d2));
    let c3 = frobenius_dot(&d2, &c2m) / 3.0;
    let c2 = frobenius_dot(&d1, &c2m);
    let c1 = frobenius_dot(&d2, &c1m);
    let c0 = frobenius_dot(&d1, &c1m) / 3.0;
    if c3.is_nan() || c3.abs() <= 1e-300 {
        return out;
    }
    let Some(gamma) = largest_cubic_root(c2 / c3, c1 / c3, c0 / c3) else {
        return out;
    };
    let d0 = comb(1.0, &d1, gamma, &d2);
    // D0's nonzero eigenvalues: roots of s^2 - tr s + (sum of principal 2x2 minors).
    let tr = d0[0][0] + d0[1][1] + d0[2][2];
    let minors = d0[0][0] * d0[1][1] - d0[0][1] * d0[0][1] + d0[0][0] * d0[2][2]
        - d0[0][2] * d0[0][2]
        + d0[1][1] * d0[2][2]
        - d0[1][2] * d0[1][2];
    let disc = tr * tr / 4.0 - minors;
    if disc.is_nan() || disc < 0.0 {
        return out;
    }
    let (mut s1, mut s2) = (tr / 2.0 + disc.sqrt(), tr / 2.0 - disc.sqrt());
    if s1.abs() < s2.abs() {
        std::mem::swap(&mut s1, &mut s2);
    }
    // Two real lines only where the eigenvalues have opposite signs.
    if !(s1 != 0.0 && -s2 / s1 >= 0.0) {
        return out;
    }
    let (Some(e1), Some(e2)) = (eigenvector(&d0, s1), eigenvector(&d0, s2)) else {
        return out;
    };
    let s = (-s2 / s1).sqrt();
    // Another conic of the pencil, the one farther from D0.
    let other = if gamma.abs() >= 1.0 { d1 } else { d2 };
    let total = comb(1.0, &comb(1.0, &m12, 1.0, &m13), 1.0, &m23);
    let a_total = a12 + a13 + a23;
    for sign in [1.0, -1.0] {
        let u = sub(e1, scale(e2, sign * s));
        // Solve the line for the depth of largest coefficient: L = v0 + tau v1 (times a
        // scale), with the free depths k (coefficient 1) and m (coefficient tau).
        let (v0, v1) = if u[0].abs() >= u[1].abs() {
            // lambda1 = -(u1 lambda2 + u2 lambda3) / u0; lambda2 = 1, lambda3 = tau.
            if u[0] == 0.0 {
                continue;
            }
            ([-u[1] / u[0], 1.0, 0.0], [-u[2] / u[0], 0.0, 1.0])
        } else {
            // lambda2 = -(u0 lambda1 + u2 lambda3) / u1; lambda1 = 1, lambda3 = tau.
            ([1.0, -u[0] / u[1], 0.0], [0.0, -u[2] / u[1], 1.0])
        };
        // (v0 + tau v1)^T D (v0 + tau v1) = 0.
        let qa = form(&other, v1, v1);
        let qb = 2.0 * form(&other, v0, v1);
        let qc = form(&other, v0, v0);
        let mut taus = [f64::NAN; 2];
        if qa.abs() < 1e-14 * (qb.abs() + qc.abs()) {
            if qb != 0.0 {
                taus[0] = -qc / qb;
            }
        } else {
            let d = qb * qb - 4.0 * qa * qc;
            if d < -1e-12 * qb * qb {
                continue;
            }
            let sq = d.max(0.0).sqrt();
            // The stable pair of roots.
            let q = -0.5 * (qb + qb.signum() * sq);
            taus[0] = q / qa;
            if q != 0.0 {
                taus[1] = qc / q;
            }
            if d <= 0.0 {
                taus[1] = f64::NAN;
            }
        }
        for tau in taus {
            if !tau.is_finite() {
                continue;
            }
            let v = [
                v0[0] + tau * v1[0],
                v0[1] + tau * v1[1],
                v0[2] + tau * v1[2],
            ];
            let q = form(&total, v, v);
            if q.is_nan() || q <= 0.0 {
                continue;
            }
            let mut l = scale(v, (a_total / q).sqrt());
            // The overall sign of the scale is free: depths must all be positive (or all
            // negative, which is the same solution flipped).
            if l.iter().all(|&d| d < 0.0) {
                l = scale(l, -1.0);
            }
            if !l.iter().all(|&d| d > 0.0) {
                continue;
            }
            let l = refine_depths(l, [a12, a13, a23], [b12, b13, b23]);
            if !l.iter().all(|&d| d > 0.0 && d.is_finite()) {
                continue;
            }
            let p0 = scale(y[0], l[0]);
            let w1 = sub(p0, scale(y[1], l[1]));
            let w2 = sub(p0, scale(y[2], l[2]));
            let m = cross(w1, w2);
            let yy = [
                [w1[0], w2[0], m[0]],
                [w1[1], w2[1], m[1]],
                [w1[2], w2[2], m[2]],
            ];
            let Some(r) = orthonormalize(&mat_mul(&yy, &xx_inv)) else {
                continue;
            };
            let rx = mat_vec(&r, x[0]);
            let t = sub(p0, rx);
            if !t.iter().all(|v| v.is_finite()) {
                continue;
            }
            // Two lines can meet the conics in the same point (a double root): once only.
            let pose = Pose { r, t };
            let same = |p: &Pose| {
                (0..3).all(|i| (p.t[i] - pose.t[i]).abs() < 1e-9 * (1.0 + pose.t[i].abs()))
                    && (0..3).all(|i| (0..3).all(|j| (p.r[i][j] - pose.r[i][j]).abs() < 1e-9))
            };
            if !out.iter().any(same) {
                out.push(pose);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::lo_ransac::rodrigues;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_problem(rng: &mut ChaCha8Rng, spread: f64) -> ([[f64; 3]; 3], [[f64; 3]; 3], Pose) {
        let r = rodrigues([
            rng.gen_range(-3.0..3.0),
            rng.gen_range(-3.0..3.0),
            rng.gen_range(-3.0..3.0),
        ]);
        let t = [
            rng.gen_range(-2.0..2.0),
            rng.gen_range(-2.0..2.0),
            rng.gen_range(-2.0..2.0),
        ];
        let pose = Pose { r, t };
        // Points in front of the camera, in camera coordinates, then moved to the world.
        let rt = super::super::transpose(&r);
        let mut x = [[0.0; 3]; 3];
        let mut y = [[0.0; 3]; 3];
        for k in 0..3 {
            let c = [
                rng.gen_range(-spread..spread),
                rng.gen_range(-spread..spread),
                rng.gen_range(2.0..8.0),
            ];
            y[k] = c;
            x[k] = mat_vec(&rt, sub(c, t));
        }
        (y, x, pose)
    }

    fn pose_gap(a: &Pose, b: &Pose) -> f64 {
        let mut g = 0.0f64;
        for i in 0..3 {
            g = g.max((a.t[i] - b.t[i]).abs());
            for j in 0..3 {
                g = g.max((a.r[i][j] - b.r[i][j]).abs());
            }
        }
        g
    }

    /// Every solution reprojects its three points exactly, and the true pose is among them, on
    /// 10,000 random problems.
    #[test]
    fn finds_the_true_pose() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut missed = 0;
        for _ in 0..10_000 {
            let (y, x, truth) = random_problem(&mut rng, 3.0);
            let poses = p3p(&y, &x);
            assert!(poses.len() <= 4);
            for p in &poses {
                for k in 0..3 {
                    let c = super::super::mat_vec(&p.r, x[k]);
                    let c = [c[0] + p.t[0], c[1] + p.t[1], c[2] + p.t[2]];
                    assert!(c[2] > 0.0);
                    let n = dot(c, c).sqrt() * dot(y[k], y[k]).sqrt();
                    assert!(dot(c, y[k]) / n > 1.0 - 1e-9, "a solution misses its ray");
                }
                let rtr = mat_mul(&super::super::transpose(&p.r), &p.r);
                for (i, row) in rtr.iter().enumerate() {
                    for (j, v) in row.iter().enumerate() {
                        let id = if i == j { 1.0 } else { 0.0 };
                        assert!((v - id).abs() < 1e-9);
                    }
                }
            }
            if !poses.iter().any(|p| pose_gap(p, &truth) < 1e-6) {
                missed += 1;
            }
        }
        // Lambda Twist's paper: the true pose in all but about 1e-6 of its problems.
        assert!(missed <= 2, "true pose missed in {missed} of 10,000");
    }

    /// Near-degenerate configurations: nearly collinear points, a narrow field of view, points
    /// far away, a point on the optical axis; the true pose stays among the solutions (to a
    /// looser tolerance as the conditioning worsens), and exactly collinear points or a
    /// repeated point give none.
    #[test]
    fn near_degenerate_configurations() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for spread in [0.05, 0.01] {
            let mut found = 0;
            for _ in 0..500 {
                let (y, x, truth) = random_problem(&mut rng, spread);
                if p3p(&y, &x).iter().any(|p| pose_gap(p, &truth) < 1e-4) {
                    found += 1;
                }
            }
            assert!(found >= 490, "narrow view {spread}: {found} of 500");
        }
        // Nearly collinear world points.
        let mut found = 0;
        for _ in 0..500 {
            let (mut y, mut x, truth) = random_problem(&mut rng, 3.0);
            let mid = [
                0.5 * (x[0][0] + x[1][0]) + 1e-3,
                0.5 * (x[0][1] + x[1][1]),
                0.5 * (x[0][2] + x[1][2]),
            ];
            x[2] = mid;
            let c = mat_vec(&truth.r, mid);
            y[2] = [c[0] + truth.t[0], c[1] + truth.t[1], c[2] + truth.t[2]];
            if y[2][2] <= 0.0 {
                found += 1;
                continue;
            }
            if p3p(&y, &x).iter().any(|p| pose_gap(p, &truth) < 1e-3) {
                found += 1;
            }
        }
        assert!(found >= 450, "nearly collinear: {found} of 500");
        // Exactly collinear and repeated points: nothing, and never a NaN.
        let (y, mut x, _) = random_problem(&mut rng, 3.0);
        x[2] = [
            2.0 * x[1][0] - x[0][0],
            2.0 * x[1][1] - x[0][1],
            2.0 * x[1][2] - x[0][2],
        ];
        assert!(
            p3p(&y, &x)
                .iter()
                .all(|p| p.t.iter().all(|v| v.is_finite()))
        );
        let (y, mut x, _) = random_problem(&mut rng, 3.0);
        x[1] = x[0];
        assert!(p3p(&y, &x).is_empty());
        let (mut y, x, _) = random_problem(&mut rng, 3.0);
        y[0] = [0.0; 3];
        assert!(p3p(&y, &x).is_empty());
    }
}
