//! The essential matrices of five correspondences (Nistér, PAMI 2004, with the Gauss-Jordan
//! elimination of Stewénius et al., ISPRS 2006), written for LO-RANSAC's inner loop:
//!
//! 1. `E = x X + y Y + z Z + W` over the null space of the 5 x 9 epipolar constraints
//!    `x1^T E x0 = 0` (Householder QR of their transpose);
//! 2. the ten cubic constraints `det E = 0` and `2 E E^T E - tr(E E^T) E = 0` as a 10 x 20
//!    matrix over the monomials of degree at most 3 in `x, y, z` (Nistér's order), reduced on
//!    its first ten columns (Gaussian elimination, then back-substitution of the six rows step
//!    3 uses);
//! 3. three pairs of its rows, each pair differing by a factor `z` in the leading monomial,
//!    give `B(z) [x, y, 1]^T = 0` with `B` a 3 x 3 matrix of polynomials in `z`, and
//!    `det B(z)` is of degree 10;
//! 4. its real roots by Sturm sequences and bisection, each polished by Newton's method kept
//!    inside its bracket, then `x, y` from `B(z)`'s null vector.
//!
//! Up to 10 solutions, each scaled to unit Frobenius norm, with no allocation.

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

/// A polynomial in `z` of degree at most 10: ascending coefficients, the first `len` in use
/// (the rest zero).
#[derive(Clone, Copy)]
struct Poly {
    c: [f64; 11],
    len: usize,
}

impl Poly {
    fn new(c: &[f64]) -> Self {
        let mut p = Poly {
            c: [0.0; 11],
            len: c.len(),
        };
        p.c[..c.len()].copy_from_slice(c);
        p
    }

    fn coeffs(&self) -> &[f64] {
        &self.c[..self.len]
    }

    /// The product (degrees summing to at most 10).
    fn mul(&self, o: &Poly) -> Poly {
        let mut p = Poly {
            c: [0.0; 11],
            len: self.len + o.len - 1,
        };
        for (i, x) in self.coeffs().iter().enumerate() {
            for (j, y) in o.coeffs().iter().enumerate() {
                p.c[i + j] += x * y;
            }
        }
        p
    }

    /// `op` of the two, coefficient by coefficient.
    fn zip(&self, o: &Poly, op: impl Fn(f64, f64) -> f64) -> Poly {
        Poly {
            c: std::array::from_fn(|k| op(self.c[k], o.c[k])),
            len: self.len.max(o.len),
        }
    }

    fn sub(&self, o: &Poly) -> Poly {
        self.zip(o, |a, b| a - b)
    }

    fn add(&self, o: &Poly) -> Poly {
        self.zip(o, |a, b| a + b)
    }

    fn eval(&self, z: f64) -> f64 {
        horner(self.coeffs(), z)
    }

    /// Drops leading coefficients that are negligible against `scale`.
    fn trim(mut self, scale: f64) -> Poly {
        while self.len > 1 && self.c[self.len - 1].abs() <= 1e-14 * scale {
            self.len -= 1;
            self.c[self.len] = 0.0;
        }
        self
    }

    /// The remainder of the division by `b` (whose leading coefficient is nonzero).
    fn rem(mut self, b: &Poly) -> Poly {
        let db = b.len - 1;
        while self.len > db {
            let lead = self.c[self.len - 1] / b.c[db];
            let shift = self.len - 1 - db;
            for (i, bi) in b.coeffs().iter().enumerate() {
                self.c[shift + i] -= lead * bi;
            }
            self.len -= 1;
            self.c[self.len] = 0.0;
        }
        self
    }
}

fn horner(p: &[f64], z: f64) -> f64 {
    p.iter().rev().fold(0.0, |acc, c| acc * z + c)
}

/// A Sturm sequence `p, p', -rem(p, p'), ...`, its coefficients stored by degree so that one
/// Horner pass evaluates all of its polynomials at once.
struct Sturm {
    /// `by_degree[k][s]`: the coefficient of `z^k` in the `s`-th polynomial (zero past the end).
    by_degree: [[f64; 12]; 11],
}

impl Sturm {
    fn new(p: &Poly) -> Self {
        let mut seq = [Poly::new(&[]); 11];
        seq[0] = *p;
        seq[1] = Poly {
            c: std::array::from_fn(|i| {
                if i + 1 < p.len {
                    (i + 1) as f64 * p.c[i + 1]
                } else {
                    0.0
                }
            }),
            len: p.len - 1,
        };
        let mut n = 2;
        while n < 11 && seq[n - 1].len > 1 {
            let r = seq[n - 2].rem(&seq[n - 1]);
            let s = r.coeffs().iter().fold(0.0f64, |m, c| m.max(c.abs()));
            let mut neg = r;
            for c in neg.c.iter_mut() {
                *c = -*c;
            }
            let r = neg.trim(1.0);
            if s <= 1e-14 || (r.len == 1 && r.c[0].abs() <= 1e-14) {
                break;
            }
            seq[n] = r;
            n += 1;
        }
        let mut by_degree = [[0.0; 12]; 11];
        for (s, q) in seq[..n].iter().enumerate() {
            for k in 0..q.len {
                by_degree[k][s] = q.c[k];
            }
        }
        Sturm { by_degree }
    }

    /// The number of sign changes along the sequence at `z` (zeros skipped).
    fn changes(&self, z: f64) -> usize {
        let mut v = [0.0f64; 12];
        for row in self.by_degree.iter().rev() {
            for (x, c) in v.iter_mut().zip(row) {
                *x = *x * z + c;
            }
        }
        let mut count = 0usize;
        let mut last = 0.0f64;
        for &x in &v {
            if x != 0.0 {
                if last != 0.0 && (x > 0.0) != (last > 0.0) {
                    count += 1;
                }
                last = x;
            }
        }
        count
    }
}

/// The distinct real roots of `p` by Sturm sequences and bisection, into `roots`; how many.
fn real_roots(p: &Poly, roots: &mut [f64; 10]) -> usize {
    let scale = p.coeffs().iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if !(scale.is_finite() && scale > 0.0) {
        return 0;
    }
    let mut q = *p;
    for c in q.c[..q.len].iter_mut() {
        *c /= scale;
    }
    let mut q = q.trim(1.0);
    if q.len < 2 {
        return 0;
    }
    let lead = q.c[q.len - 1];
    for c in q.c[..q.len].iter_mut() {
        *c /= lead;
    }
    let sturm = Sturm::new(&q);
    // Cauchy's bound on the roots of a monic polynomial.
    let bound = 1.0 + q.c[..q.len - 1].iter().fold(0.0f64, |m, c| m.max(c.abs()));
    let mut found = 0;
    // Intervals still holding more than one root: at most one per level of bisection that
    // has split, so 64 entries are never exceeded at depth <= 60.
    let mut stack = [(0.0f64, 0.0f64, 0usize, 0usize, 0u32); 64];
    stack[0] = (
        -bound,
        bound,
        sturm.changes(-bound),
        sturm.changes(bound),
        0,
    );
    let mut top = 1;
    while top > 0 {
        top -= 1;
        let (lo, hi, clo, chi, depth) = stack[top];
        let count = clo.saturating_sub(chi);
        if count == 0 {
            continue;
        }
        if count == 1 || depth > 60 {
            if found < roots.len() {
                roots[found] = bisect(q.coeffs(), lo, hi);
                found += 1;
            }
            continue;
        }
        let mid = 0.5 * (lo + hi);
        let cm = sturm.changes(mid);
        stack[top] = (lo, mid, clo, cm, depth + 1);
        stack[top + 1] = (mid, hi, cm, chi, depth + 1);
        top += 2;
    }
    found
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
    // p and p' by Estrin's scheme (a quarter of Horner's chain of dependent operations).
    let mut c = [0.0; 11];
    c[..p.len()].copy_from_slice(p);
    let dc: [f64; 10] = std::array::from_fn(|k| (k + 1) as f64 * c[k + 1]);
    let eval = |z: f64| {
        let z2 = z * z;
        let z4 = z2 * z2;
        let z8 = z4 * z4;
        let f = (((c[0] + c[1] * z) + (c[2] + c[3] * z) * z2)
            + ((c[4] + c[5] * z) + (c[6] + c[7] * z) * z2) * z4)
            + ((c[8] + c[9] * z) + c[10] * z2) * z8;
        let df = (((dc[0] + dc[1] * z) + (dc[2] + dc[3] * z) * z2)
            + ((dc[4] + dc[5] * z) + (dc[6] + dc[7] * z) * z2) * z4)
            + (dc[8] + dc[9] * z) * z8;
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
            // Newton's step converges quadratically: after one this small, `z` is the root
            // to rounding.
            if dx.abs() <= 1e-10 * z.abs().max(1.0) {
                break;
            }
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
pub fn essential_5pt(x0: &[[f64; 2]; 5], x1: &[[f64; 2]; 5]) -> Essentials {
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
        return Essentials::NONE;
    }
    let Some(basis) = null_space(&a) else {
        return Essentials::NONE;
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
    // 2 E E^T E - tr(E E^T) E = (2 E E^T - tr(E E^T) I) E, E E^T symmetric.
    let mut eet = [[[0.0; 10]; 3]; 3];
    for i in 0..3 {
        for k in i..3 {
            let mut s = [0.0; 10];
            for j in 0..3 {
                let p = mul_ll(&e[i][j], &e[k][j]);
                for (a, b) in s.iter_mut().zip(p) {
                    *a += b;
                }
            }
            eet[i][k] = s;
            eet[k][i] = s;
        }
    }
    let trace: Quad = std::array::from_fn(|k| eet[0][0][k] + eet[1][1][k] + eet[2][2][k]);
    for (i, row) in eet.iter_mut().enumerate() {
        for (k, q) in row.iter_mut().enumerate() {
            for (a, t) in q.iter_mut().zip(&trace) {
                *a = 2.0 * *a - if i == k { *t } else { 0.0 };
            }
        }
    }
    for i in 0..3 {
        for l in 0..3 {
            let row = &mut m[1 + 3 * i + l];
            for k in 0..3 {
                let p = mul_ql(&eet[i][k], &e[k][l]);
                for (a, b) in row.iter_mut().zip(p) {
                    *a += b;
                }
            }
        }
    }
    // Gaussian elimination on the first ten columns (partial pivoting; `order[c]` is the row
    // of pivot `c`), each pivot row scaled to a leading 1.
    let mut order: [usize; 10] = std::array::from_fn(|r| r);
    for c in 0..10 {
        let p = (c..10)
            .max_by(|&i, &j| m[order[i]][c].abs().total_cmp(&m[order[j]][c].abs()))
            .expect("rows");
        if !(m[order[p]][c].is_finite() && m[order[p]][c].abs() > 1e-300) {
            return Essentials::NONE;
        }
        order.swap(c, p);
        let pivot_row = order[c];
        let inv = 1.0 / m[pivot_row][c];
        for v in m[pivot_row][c..].iter_mut() {
            *v *= inv;
        }
        let pivot = m[pivot_row];
        for &r in &order[c + 1..] {
            let f = m[r][c];
            if f == 0.0 {
                continue;
            }
            for (x, p) in m[r][c..].iter_mut().zip(&pivot[c..]) {
                *x -= f * p;
            }
        }
    }
    // Back-substitution of the rows used below (pivots 4 to 9): with the pivot rows after
    // them reduced (a 1 at their pivot, zeros elsewhere among the first ten columns), only
    // the last ten columns change.
    for c in (4..9).rev() {
        for d in c + 1..10 {
            let f = m[order[c]][d];
            let below = m[order[d]];
            for (x, p) in m[order[c]][10..].iter_mut().zip(&below[10..]) {
                *x -= f * p;
            }
        }
    }
    // Rows (4, 5), (6, 7), (8, 9) lead with x^2 z, x^2; y^2 z, y^2; x y z, x y: each first
    // row minus z times the second leaves x, y linearly, polynomials in z as coefficients.
    let b: [[Poly; 3]; 3] = std::array::from_fn(|k| {
        let (r, s) = (&m[order[4 + 2 * k]], &m[order[5 + 2 * k]]);
        [
            Poly::new(&[r[12], r[11] - s[12], r[10] - s[11], -s[10]]),
            Poly::new(&[r[15], r[14] - s[15], r[13] - s[14], -s[13]]),
            Poly::new(&[r[19], r[18] - s[19], r[17] - s[18], r[16] - s[17], -s[16]]),
        ]
    });
    let cof = |r0: usize, c0: usize, r1: usize, c1: usize| {
        b[r0][c0].mul(&b[r1][c1]).sub(&b[r0][c1].mul(&b[r1][c0]))
    };
    let det = b[0][0]
        .mul(&cof(1, 1, 2, 2))
        .sub(&b[0][1].mul(&cof(1, 0, 2, 2)))
        .add(&b[0][2].mul(&cof(1, 0, 2, 1)));
    let mut out = Essentials::NONE;
    let mut roots = [0.0; 10];
    let found = real_roots(&det, &mut roots);
    for &z in &roots[..found] {
        let rows: [[f64; 3]; 3] = std::array::from_fn(|k| std::array::from_fn(|c| b[k][c].eval(z)));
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
            out.e[out.n] = em.map(|r| r.map(|v| v / norm));
            out.n += 1;
        }
    }
    out
}

/// Up to ten essential matrices, without an allocation: a slice through `Deref`.
#[derive(Clone, Copy)]
pub struct Essentials {
    e: [Mat3; 10],
    n: usize,
}

impl Essentials {
    const NONE: Essentials = Essentials {
        e: [[[0.0; 3]; 3]; 10],
        n: 0,
    };
}

impl std::ops::Deref for Essentials {
    type Target = [Mat3];

    fn deref(&self) -> &[Mat3] {
        &self.e[..self.n]
    }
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
            for s in sols.iter() {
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
    fn the_root_finder_finds_every_real_root_of_known_polynomials() {
        // Degree 10: k real roots (some 1e-3 apart) times complex pairs, scaled and with
        // a leading coefficient far from 1.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for case in 0..500 {
            let pairs = rng.gen_range(0..=5);
            let k = 10 - 2 * pairs;
            let mut real: Vec<f64> = (0..k).map(|_| rng.gen_range(-20.0..20.0)).collect();
            if k >= 2 && case % 3 == 0 {
                real[1] = real[0] + 1e-3;
            }
            let mut p =
                Poly::new(&[rng.gen_range(0.5..1e4) * if case % 2 == 0 { 1.0 } else { -1.0 }]);
            for &r in &real {
                p = p.mul(&Poly::new(&[-r, 1.0]));
            }
            for _ in 0..pairs {
                let (a, b) = (rng.gen_range(-3.0..3.0), rng.gen_range(0.01f64..3.0));
                p = p.mul(&Poly::new(&[a * a + b * b, -2.0 * a, 1.0]));
            }
            let mut roots = [0.0; 10];
            let n = real_roots(&p, &mut roots);
            let mut found = roots[..n].to_vec();
            found.sort_by(f64::total_cmp);
            real.sort_by(f64::total_cmp);
            assert_eq!(
                found.len(),
                real.len(),
                "{case}: {found:?} against {real:?}"
            );
            // To within a few hundred roundings of each root's condition number (the relative
            // change of the root for relative changes of the coefficients): the close pairs
            // are ill-conditioned, the coefficients' rounding alone moves them.
            for (f, r) in found.iter().zip(&real) {
                let size: f64 = p
                    .coeffs()
                    .iter()
                    .rev()
                    .fold(0.0, |a, c| a * r.abs() + c.abs());
                let slope: f64 = (1..p.len).rev().fold(0.0, |a, i| a * r + i as f64 * p.c[i]);
                let cond = size / (slope.abs() * r.abs().max(1.0));
                let e = (f - r).abs() / r.abs().max(1.0);
                assert!(
                    e <= 500.0 * f64::EPSILON * cond,
                    "{case}: {f} against {r} ({e:e})"
                );
            }
        }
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
        for s in essential_5pt(&line, &line).iter() {
            assert!(s.iter().flatten().all(|v| v.is_finite()));
        }
    }
}
