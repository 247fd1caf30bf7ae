//! The essential matrices of five correspondences (Nistér, PAMI 2004, with the Gauss-Jordan
//! elimination of Stewénius et al., ISPRS 2006), written for LO-RANSAC's inner loop:
//!
//! 1. `E = x X + y Y + z Z + W` over the null space of the 5 x 9 epipolar constraints
//!    `x1^T E x0 = 0` (Householder QR of their transpose);
//! 2. the ten cubic constraints `det E = 0` and `2 E E^T E - tr(E E^T) E = 0` as a 10 x 20
//!    matrix over the monomials of degree at most 3 in `x, y, z` (Nistér's order), reduced by
//!    Gauss-Jordan on its first ten columns;
//! 3. three pairs of its rows, each pair differing by a factor `z` in the leading monomial,
//!    give `B(z) [x, y, 1]^T = 0` with `B` a 3 x 3 matrix of polynomials in `z`, and
//!    `det B(z)` is of degree 10;
//! 4. its real roots by Sturm sequences and bisection, then `x, y` from `B(z)`'s null vector.
//!
//! Up to 10 solutions, each scaled to unit Frobenius norm.

// Index loops read as the matrix algebra they are.
#![allow(clippy::needless_range_loop)]

use super::Mat3;

/// Exponents `(x, y, z)` of the 20 monomials of degree at most 3, in Nistér's order: the ten
/// eliminated ones, then `x {z^2, z, 1}`, `y {z^2, z, 1}`, `{z^3, z^2, z, 1}`.
const CUBIC: [(u8, u8, u8); 20] = [
    (3, 0, 0),
    (0, 3, 0),
    (2, 1, 0),
    (1, 2, 0),
    (2, 0, 1),
    (2, 0, 0),
    (0, 2, 1),
    (0, 2, 0),
    (1, 1, 1),
    (1, 1, 0),
    (1, 0, 2),
    (1, 0, 1),
    (1, 0, 0),
    (0, 1, 2),
    (0, 1, 1),
    (0, 1, 0),
    (0, 0, 3),
    (0, 0, 2),
    (0, 0, 1),
    (0, 0, 0),
];

/// The monomials of degree at most 2 (any order).
const QUAD: [(u8, u8, u8); 10] = [
    (2, 0, 0),
    (0, 2, 0),
    (0, 0, 2),
    (1, 1, 0),
    (1, 0, 1),
    (0, 1, 1),
    (1, 0, 0),
    (0, 1, 0),
    (0, 0, 1),
    (0, 0, 0),
];

/// The monomials of degree at most 1: `x, y, z, 1`.
const LIN: [(u8, u8, u8); 4] = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)];

const fn position(table: &[(u8, u8, u8)], e: (u8, u8, u8)) -> usize {
    let mut i = 0;
    while i < table.len() {
        if table[i].0 == e.0 && table[i].1 == e.1 && table[i].2 == e.2 {
            return i;
        }
        i += 1;
    }
    panic!("no such monomial");
}

const fn add(a: (u8, u8, u8), b: (u8, u8, u8)) -> (u8, u8, u8) {
    (a.0 + b.0, a.1 + b.1, a.2 + b.2)
}

/// `t[i][j]`: the monomial of `into` that is `a[i] * b[j]`.
const fn products<const A: usize, const B: usize>(
    a: &[(u8, u8, u8); A],
    b: &[(u8, u8, u8); B],
    into: &[(u8, u8, u8)],
) -> [[usize; B]; A] {
    let mut t = [[0; B]; A];
    let mut i = 0;
    while i < A {
        let mut j = 0;
        while j < B {
            t[i][j] = position(into, add(a[i], b[j]));
            j += 1;
        }
        i += 1;
    }
    t
}

/// `QL[i][j]`: the quadratic monomial of `LIN[i] * LIN[j]`.
const QL: [[usize; 4]; 4] = products(&LIN, &LIN, &QUAD);

/// `CQ[i][j]`: the cubic monomial of `QUAD[i] * LIN[j]`.
const CQ: [[usize; 4]; 10] = products(&QUAD, &LIN, &CUBIC);

type Lin = [f64; 4];
type Quad = [f64; 10];
type Cubic = [f64; 20];

/// The product of two polynomials whose monomials multiply by `table` ([`products`]).
fn mul<const A: usize, const B: usize, const C: usize>(
    a: &[f64; A],
    b: &[f64; B],
    table: &[[usize; B]; A],
) -> [f64; C] {
    let mut o = [0.0; C];
    for i in 0..A {
        for j in 0..B {
            o[table[i][j]] += a[i] * b[j];
        }
    }
    o
}

fn mul_ll(a: &Lin, b: &Lin) -> Quad {
    mul(a, b, &QL)
}

fn mul_ql(q: &Quad, l: &Lin) -> Cubic {
    mul(q, l, &CQ)
}

/// The null space of the 5 x 9 constraint matrix `a` (rows), as four 9-vectors: the last four
/// columns of `Q` in the Householder QR of `a^T`. None if the constraints are degenerate.
fn null_space(a: &[[f64; 9]; 5]) -> Option<[[f64; 9]; 4]> {
    // Columns of a^T are the rows of a.
    let mut m = *a;
    let mut vs = [[0.0f64; 9]; 5];
    for k in 0..5 {
        let norm = m[k][k..].iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(norm.is_finite() && norm > 1e-300) {
            return None;
        }
        let alpha = if m[k][k] > 0.0 { -norm } else { norm };
        let mut v = [0.0; 9];
        v[k..].copy_from_slice(&m[k][k..]);
        v[k] -= alpha;
        let vv = v.iter().map(|x| x * x).sum::<f64>();
        if vv.is_nan() || vv <= 1e-300 {
            return None;
        }
        for c in m.iter_mut().skip(k) {
            let d = (k..9).map(|i| v[i] * c[i]).sum::<f64>() * 2.0 / vv;
            for i in k..9 {
                c[i] -= d * v[i];
            }
        }
        for x in v.iter_mut() {
            *x /= vv.sqrt();
        }
        vs[k] = v;
    }
    // Rank 5: the diagonal of R must not vanish against its largest entry.
    let rmax = (0..5).map(|k| m[k][k].abs()).fold(0.0, f64::max);
    if (0..5).any(|k| m[k][k].abs() <= 1e-12 * rmax) {
        return None;
    }
    let mut out = [[0.0; 9]; 4];
    for (o, col) in out.iter_mut().zip(5..9) {
        o[col] = 1.0;
        for v in vs.iter().rev() {
            let d = 2.0 * v.iter().zip(o.iter()).map(|(a, b)| a * b).sum::<f64>();
            for (x, vi) in o.iter_mut().zip(v) {
                *x -= d * vi;
            }
        }
    }
    Some(out)
}

/// Polynomials in `z` with ascending coefficients.
fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut o = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            o[i + j] += x * y;
        }
    }
    o
}

fn poly_sub(a: &[f64], b: &[f64]) -> Vec<f64> {
    let n = a.len().max(b.len());
    (0..n)
        .map(|i| a.get(i).copied().unwrap_or(0.0) - b.get(i).copied().unwrap_or(0.0))
        .collect()
}

fn horner(p: &[f64], z: f64) -> f64 {
    p.iter().rev().fold(0.0, |acc, c| acc * z + c)
}

/// The remainder of `a` divided by `b` (ascending coefficients, `b`'s leading one nonzero).
fn poly_rem(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut r = a.to_vec();
    let db = b.len() - 1;
    while r.len() > db {
        let lead = *r.last().expect("nonempty") / b[db];
        let shift = r.len() - 1 - db;
        for (i, bi) in b.iter().enumerate() {
            r[shift + i] -= lead * bi;
        }
        r.pop();
    }
    r
}

/// Drops leading coefficients that are negligible against the polynomial's largest.
fn trim(mut p: Vec<f64>, scale: f64) -> Vec<f64> {
    while p.len() > 1 && p.last().is_some_and(|c| c.abs() <= 1e-14 * scale) {
        p.pop();
    }
    p
}

/// The distinct real roots of `p` (ascending coefficients) by Sturm sequences and bisection.
fn real_roots(p: &[f64]) -> Vec<f64> {
    let scale = p.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if !(scale.is_finite() && scale > 0.0) {
        return Vec::new();
    }
    let p = trim(p.iter().map(|c| c / scale).collect(), 1.0);
    if p.len() < 2 {
        return Vec::new();
    }
    let lead = *p.last().expect("nonempty");
    let p: Vec<f64> = p.iter().map(|c| c / lead).collect();
    // The Sturm sequence p, p', -rem(...), ...
    let dp: Vec<f64> = (1..p.len()).map(|i| i as f64 * p[i]).collect();
    let mut seq = vec![p.clone(), dp];
    while seq.last().is_some_and(|s| s.len() > 1) {
        let n = seq.len();
        let r = poly_rem(&seq[n - 2], &seq[n - 1]);
        let s = r.iter().fold(0.0f64, |m, c| m.max(c.abs()));
        let r = trim(r.iter().map(|c| -c).collect(), 1.0);
        if s <= 1e-14 || (r.len() == 1 && r[0].abs() <= 1e-14) {
            break;
        }
        seq.push(r);
    }
    let changes = |z: f64| {
        let mut count = 0usize;
        let mut last = 0.0f64;
        for s in &seq {
            let v = horner(s, z);
            if v != 0.0 {
                if last != 0.0 && (v > 0.0) != (last > 0.0) {
                    count += 1;
                }
                last = v;
            }
        }
        count
    };
    // Cauchy's bound on the roots of a monic polynomial.
    let bound = 1.0 + p[..p.len() - 1].iter().fold(0.0f64, |m, c| m.max(c.abs()));
    let mut roots = Vec::new();
    let mut stack = vec![(-bound, bound, changes(-bound), changes(bound), 0)];
    while let Some((lo, hi, clo, chi, depth)) = stack.pop() {
        let count = clo.saturating_sub(chi);
        if count == 0 {
            continue;
        }
        if count == 1 || depth > 60 {
            roots.push(bisect(&p, lo, hi));
            continue;
        }
        let mid = 0.5 * (lo + hi);
        let cm = changes(mid);
        stack.push((lo, mid, clo, cm, depth + 1));
        stack.push((mid, hi, cm, chi, depth + 1));
    }
    roots
}

/// The root of `p` in `(lo, hi]` where it is the only one: Newton's method kept inside the
/// sign-change bracket, bisection where a step would leave it or would not halve the
/// previous one (Numerical Recipes' `rtsafe`); the midpoint where there is no sign change (a
/// root of even multiplicity).
fn bisect(p: &[f64], mut lo: f64, mut hi: f64) -> f64 {
    let flo = horner(p, lo);
    let fhi = horner(p, hi);
    if fhi == 0.0 {
        return hi;
    }
    if flo != 0.0 && (flo > 0.0) == (fhi > 0.0) {
        return 0.5 * (lo + hi);
    }
    let rising = fhi > 0.0;
    let eval = |z: f64| {
        let (mut f, mut df) = (0.0, 0.0);
        for c in p.iter().rev() {
            df = df * z + f;
            f = f * z + c;
        }
        (f, df)
    };
    let mut z = 0.5 * (lo + hi);
    let (mut dx_old, mut dx) = (hi - lo, hi - lo);
    let (mut f, mut df) = eval(z);
    for _ in 0..200 {
        if f == 0.0 {
            return z;
        }
        if (f > 0.0) == rising {
            hi = z;
        } else {
            lo = z;
        }
        let newton = z - f / df;
        if !(newton > lo && newton < hi) || (2.0 * f).abs() > (dx_old * df).abs() {
            dx_old = dx;
            dx = 0.5 * (hi - lo);
            z = lo + dx;
        } else {
            dx_old = dx;
            dx = z - newton;
            z = newton;
        }
        if dx.abs() <= 1e-15 * z.abs().max(1.0) || hi - lo <= 1e-15 * hi.abs().max(1.0) {
            break;
        }
        (f, df) = eval(z);
    }
    z
}

/// The essential matrices `E` with `x1^T E x0 = 0` for five correspondences of normalized
/// (calibrated) image points `x0[i] -> x1[i]`; empty for degenerate input.
pub fn essential_5pt(x0: &[[f64; 2]; 5], x1: &[[f64; 2]; 5]) -> Vec<Mat3> {
    let mut a = [[0.0; 9]; 5];
    for (row, (p, q)) in a.iter_mut().zip(x0.iter().zip(x1)) {
        let (p, q) = ([p[0], p[1], 1.0], [q[0], q[1], 1.0]);
        for i in 0..3 {
            for j in 0..3 {
                row[3 * i + j] = q[i] * p[j];
            }
        }
    }
    if !a.iter().flatten().all(|v| v.is_finite()) {
        return Vec::new();
    }
    let Some(basis) = null_space(&a) else {
        return Vec::new();
    };
    // E's entries as linear polynomials [x, y, z, 1] over the basis X, Y, Z, W.
    let e: [[Lin; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|j| std::array::from_fn(|b| basis[b][3 * i + j]))
    });
    let mut m = [[0.0f64; 20]; 10];
    // det E.
    let minor = |r0: usize, c0: usize, r1: usize, c1: usize| {
        let p = mul_ll(&e[r0][c0], &e[r1][c1]);
        let q = mul_ll(&e[r0][c1], &e[r1][c0]);
        std::array::from_fn::<f64, 10, _>(|k| p[k] - q[k])
    };
    let d0 = mul_ql(&minor(1, 1, 2, 2), &e[0][0]);
    let d1 = mul_ql(&minor(1, 0, 2, 2), &e[0][1]);
    let d2 = mul_ql(&minor(1, 0, 2, 1), &e[0][2]);
    for k in 0..20 {
        m[0][k] = d0[k] - d1[k] + d2[k];
    }
    // 2 E E^T E - tr(E E^T) E.
    let eet: [[Quad; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|k| {
            let mut s = [0.0; 10];
            for j in 0..3 {
                let p = mul_ll(&e[i][j], &e[k][j]);
                for (a, b) in s.iter_mut().zip(p) {
                    *a += b;
                }
            }
            s
        })
    });
    let trace: Quad = std::array::from_fn(|k| eet[0][0][k] + eet[1][1][k] + eet[2][2][k]);
    for i in 0..3 {
        for l in 0..3 {
            let row = &mut m[1 + 3 * i + l];
            for k in 0..3 {
                let p = mul_ql(&eet[i][k], &e[k][l]);
                for (a, b) in row.iter_mut().zip(p) {
                    *a += 2.0 * b;
                }
            }
            let t = mul_ql(&trace, &e[i][l]);
            for (a, b) in row.iter_mut().zip(t) {
                *a -= b;
            }
        }
    }
    // Gauss-Jordan on the first ten columns (partial pivoting).
    for c in 0..10 {
        let p = (c..10)
            .max_by(|&i, &j| m[i][c].abs().total_cmp(&m[j][c].abs()))
            .expect("rows");
        if !(m[p][c].is_finite() && m[p][c].abs() > 1e-300) {
            return Vec::new();
        }
        m.swap(c, p);
        let inv = 1.0 / m[c][c];
        for v in m[c][c..].iter_mut() {
            *v *= inv;
        }
        let pivot = m[c];
        for (r, row) in m.iter_mut().enumerate() {
            if r == c || row[c] == 0.0 {
                continue;
            }
            let f = row[c];
            for (x, p) in row[c..].iter_mut().zip(&pivot[c..]) {
                *x -= f * p;
            }
        }
    }
    // Rows (4, 5), (6, 7), (8, 9) lead with x^2 z, x^2; y^2 z, y^2; x y z, x y: each first
    // row minus z times the second leaves x, y linearly, polynomials in z as coefficients.
    let b: [[Vec<f64>; 3]; 3] = std::array::from_fn(|k| {
        let (r, s) = (&m[4 + 2 * k], &m[5 + 2 * k]);
        [
            vec![r[12], r[11] - s[12], r[10] - s[11], -s[10]],
            vec![r[15], r[14] - s[15], r[13] - s[14], -s[13]],
            vec![r[19], r[18] - s[19], r[17] - s[18], r[16] - s[17], -s[16]],
        ]
    });
    let cof = |r0: usize, c0: usize, r1: usize, c1: usize| {
        poly_sub(
            &poly_mul(&b[r0][c0], &b[r1][c1]),
            &poly_mul(&b[r0][c1], &b[r1][c0]),
        )
    };
    let det = poly_sub(
        &poly_sub(
            &poly_mul(&b[0][0], &cof(1, 1, 2, 2)),
            &poly_mul(&b[0][1], &cof(1, 0, 2, 2)),
        ),
        &poly_mul(&b[0][2], &cof(1, 0, 2, 1))
            .iter()
            .map(|v| -v)
            .collect::<Vec<_>>(),
    );
    let mut out = Vec::new();
    for z in real_roots(&det) {
        let rows: [[f64; 3]; 3] =
            std::array::from_fn(|k| std::array::from_fn(|c| horner(&b[k][c], z)));
        // B(z)'s null vector: the largest cross product of two of its rows.
        let cross = |a: &[f64; 3], b: &[f64; 3]| {
            [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ]
        };
        let v = [
            cross(&rows[0], &rows[1]),
            cross(&rows[0], &rows[2]),
            cross(&rows[1], &rows[2]),
        ]
        .into_iter()
        .max_by(|a, b| {
            let n = |v: &[f64; 3]| v.iter().map(|x| x * x).sum::<f64>();
            n(a).total_cmp(&n(b))
        })
        .expect("three");
        if v[2].is_nan() || v[2].abs() <= 1e-300 {
            continue;
        }
        let (x, y) = (v[0] / v[2], v[1] / v[2]);
        let mut em = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                let k = 3 * i + j;
                em[i][j] = x * basis[0][k] + y * basis[1][k] + z * basis[2][k] + basis[3][k];
            }
        }
        let norm = em.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
        if norm > 0.0 && norm.is_finite() {
            out.push(em.map(|r| r.map(|v| v / norm)));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{mat_mul, skew};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rotation(rng: &mut ChaCha8Rng) -> Mat3 {
        // Rodrigues of a random axis-angle within 30 degrees.
        let w: [f64; 3] = std::array::from_fn(|_| rng.gen_range(-0.3..0.3));
        let th = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        let k = skew(&w.map(|v| v / th));
        let k2 = mat_mul(&k, &k);
        std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                f64::from(u8::from(i == j)) + th.sin() * k[i][j] + (1.0 - th.cos()) * k2[i][j]
            })
        })
    }

    /// Five points in front of two cameras: normalized points and the true E = [t]x R.
    fn scene(seed: u64) -> ([[f64; 2]; 5], [[f64; 2]; 5], Mat3) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let r = rotation(&mut rng);
        let t: [f64; 3] = std::array::from_fn(|_| rng.gen_range(-1.0..1.0));
        let mut x0 = [[0.0; 2]; 5];
        let mut x1 = [[0.0; 2]; 5];
        for k in 0..5 {
            let p = [
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(3.0..8.0),
            ];
            let q: [f64; 3] =
                std::array::from_fn(|i| (0..3).map(|j| r[i][j] * p[j]).sum::<f64>() + t[i]);
            x0[k] = [p[0] / p[2], p[1] / p[2]];
            x1[k] = [q[0] / q[2], q[1] / q[2]];
        }
        let e = mat_mul(&skew(&t), &r);
        let n = e.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
        (x0, x1, e.map(|r| r.map(|v| v / n)))
    }

    fn det3(s: &Mat3) -> f64 {
        s[0][0] * (s[1][1] * s[2][2] - s[1][2] * s[2][1])
            - s[0][1] * (s[1][0] * s[2][2] - s[1][2] * s[2][0])
            + s[0][2] * (s[1][0] * s[2][1] - s[1][1] * s[2][0])
    }

    fn distance_up_to_sign(a: &Mat3, b: &Mat3) -> f64 {
        let d = |s: f64| {
            a.iter()
                .flatten()
                .zip(b.iter().flatten())
                .map(|(x, y)| (x - s * y).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        d(1.0).min(d(-1.0))
    }

    #[test]
    fn the_true_essential_matrix_is_among_the_solutions() {
        let mut worst: f64 = 0.0;
        for seed in 0..200 {
            let (x0, x1, e) = scene(seed);
            let sols = essential_5pt(&x0, &x1);
            assert!(
                !sols.is_empty() && sols.len() <= 10,
                "{seed}: {}",
                sols.len()
            );
            let best = sols
                .iter()
                .map(|s| distance_up_to_sign(s, &e))
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(best);
            // Every solution is an essential matrix through the five points.
            for s in &sols {
                for k in 0..5 {
                    let p = [x0[k][0], x0[k][1], 1.0];
                    let q = [x1[k][0], x1[k][1], 1.0];
                    let r: f64 = (0..3)
                        .map(|i| q[i] * (0..3).map(|j| s[i][j] * p[j]).sum::<f64>())
                        .sum();
                    assert!(r.abs() < 1e-8, "{seed}: epipolar residual {r}");
                }
                let d = det3(s);
                // (Two nearly equal roots of det B(z) are found to about 1e-8.)
                assert!(d.abs() < 1e-6, "{seed}: det {d}");
            }
        }
        assert!(worst < 1e-6, "worst distance to the truth {worst}");
    }

    #[test]
    fn the_solutions_are_kornia_s() {
        // The same real solutions as kornia-3d's solver (an action-matrix eigen method),
        // where its solutions are accurate (one of seed 534's has det E = 1.4e-4; ours 1e-15).
        let mut compared = 0;
        for seed in 500..600 {
            let (x0, x1, _) = scene(seed);
            let ours = essential_5pt(&x0, &x1);
            let a = x0.map(|p| kornia_algebra::Vec2F64::new(p[0], p[1]));
            let b = x1.map(|p| kornia_algebra::Vec2F64::new(p[0], p[1]));
            for k in kornia_3d::pose::essential_5pt(&a, &b) {
                let k = crate::geometry::from_k(&k);
                let n = k.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
                let k = k.map(|r| r.map(|v| v / n));
                if det3(&k).abs() > 1e-9 {
                    continue;
                }
                let d = ours
                    .iter()
                    .map(|s| distance_up_to_sign(s, &k))
                    .fold(f64::INFINITY, f64::min);
                assert!(d < 1e-5, "{seed}: kornia's solution not among ours ({d})");
                compared += 1;
            }
        }
        assert!(compared >= 100, "{compared}");
    }

    #[test]
    fn degenerate_input_gives_no_solution_not_a_panic() {
        let same = [[0.1, 0.2]; 5];
        assert!(essential_5pt(&same, &same).is_empty());
        let nan = [[f64::NAN, 0.0]; 5];
        assert!(essential_5pt(&nan, &same).is_empty());
        let zeros = [[0.0; 2]; 5];
        assert!(essential_5pt(&zeros, &zeros).is_empty());
        // Points on a line in both images: any output is finite.
        let line: [[f64; 2]; 5] = std::array::from_fn(|k| [k as f64 * 0.1, k as f64 * 0.2]);
        for s in essential_5pt(&line, &line) {
            assert!(s.iter().flatten().all(|v| v.is_finite()));
        }
    }
}
