//! LO-RANSAC for the models fitted in pixels, the homography and the fundamental matrix, on
//! one loop ([`lo_msac`]; the relative pose's, [`super::lo_ransac_pose`], is PoseLib's, which
//! scores poses with cheirality):
//!
//! - minimal samples (4 correspondences for `H`, kornia-3d's `homography_4pt2d`, rejected
//!   when they would mirror the plane, as PoseLib's `homography_4pt` does; 8 for `F`, its
//!   normalized 8-point solver), drawn from the seed;
//! - MSAC scoring, `sum min(e^2, t^2)`: the transfer error `|H x0 - x1|` of a homography, the
//!   Sampson error of a fundamental matrix, both in pixels;
//! - local optimization whenever a sample beats the best sample so far: least squares on the
//!   inliers under a threshold that shrinks from `3 t` to `t` (Lebeda, Matas and Chum, BMVC
//!   2012), then, for `H` ([`LoRansacOptions::homography_lm`], on), Levenberg-Marquardt of its
//!   8 free entries on the truncated transfer error (PoseLib's local optimization) from both
//!   the least squares' best and the sample's own model; the lowest MSAC cost wins;
//! - for `H`, a last Levenberg-Marquardt on the final inliers' Sampson errors under a Cauchy
//!   loss scaled to their own noise ([`LoRansacOptions::homography_refine`],
//!   [`LoRansacOptions::homography_refine_scale`]);
//! - adaptive stopping from the best inlier ratio, within `[min_iterations, max_iterations]`,
//!   and an optional wall-time limit.

use std::time::Instant;

use kornia_algebra::Vec2F64;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Estimate, LoRansacOptions, Mat3, apply_h, from_k, homography_dlt, pts};

/// A model family for [`lo_msac`].
pub(super) trait LoModel {
    type Model: Clone;
    /// Correspondences in a minimal sample.
    const SAMPLE: usize;
    fn len(&self) -> usize;
    /// The models of a minimal sample (indices into the correspondences).
    fn minimal(&self, sample: &[usize]) -> Vec<Self::Model>;
    /// The squared error of correspondence `i` (infinite where undefined).
    fn error2(&self, m: &Self::Model, i: usize) -> f64;
    /// A non-minimal fit of the correspondences `inliers` (at least `SAMPLE` of them).
    fn fit(&self, inliers: &[usize]) -> Option<Self::Model>;
    /// A refinement of `m` on the truncated cost with threshold `t2` (squared); `m` itself by
    /// default.
    fn refine(&self, m: &Self::Model, _t2: f64) -> Self::Model {
        m.clone()
    }
    /// Whether [`LoModel::refine`] also starts from the sample's own model (not only from the
    /// least squares' best).
    fn refine_sample(&self) -> bool {
        false
    }
    /// A last refinement of the final model on its inliers; `m` itself by default.
    fn polish(&self, m: &Self::Model, _inliers: &[usize]) -> Self::Model {
        m.clone()
    }
}

/// MSAC cost and inlier count of `m` at squared threshold `t2`.
fn score<L: LoModel>(l: &L, m: &L::Model, t2: f64) -> (f64, usize) {
    truncated_cost(l.len(), t2, None, |i| l.error2(m, i)).unwrap_or((f64::INFINITY, 0))
}

/// [`score`], or None as soon as the cost reaches `bound` (the same decisions for the samples
/// that cannot be the best, far fewer errors computed).
fn score_below<L: LoModel>(l: &L, m: &L::Model, t2: f64, bound: f64) -> Option<(f64, usize)> {
    truncated_cost(l.len(), t2, Some((bound, usize::MAX)), |i| l.error2(m, i))
}

/// MSAC's `sum min(e_i^2, t2)` over `n` squared errors and the count under `t2`; a NaN error
/// counts as an outlier. With a `bound` `(cost, count)`, None as soon as the model can beat
/// neither: its sum has reached `cost` and the errors left cannot lift its count above `count`
/// (`usize::MAX`: a bound on the cost alone). Without one it is always Some.
pub(super) fn truncated_cost(
    n: usize,
    t2: f64,
    bound: Option<(f64, usize)>,
    error2: impl Fn(usize) -> f64,
) -> Option<(f64, usize)> {
    let mut cost = 0.0;
    let mut inliers = 0;
    for i in 0..n {
        let e = error2(i);
        if e < t2 {
            cost += e;
            inliers += 1;
        } else {
            cost += t2;
        }
        if bound.is_some_and(|(c, k)| cost >= c && inliers + (n - 1 - i) <= k) {
            return None;
        }
    }
    Some((cost, inliers))
}

fn inlier_indices<L: LoModel>(l: &L, m: &L::Model, t2: f64) -> Vec<usize> {
    (0..l.len()).filter(|&i| l.error2(m, i) < t2).collect()
}

/// `k` distinct indices below `n` (`n >= k`).
pub(super) fn draw(rng: &mut ChaCha8Rng, n: usize, k: usize, out: &mut Vec<usize>) {
    out.clear();
    while out.len() < k {
        let c = rng.gen_range(0..n);
        if !out.contains(&c) {
            out.push(c);
        }
    }
}

/// The minimal samples of a LO-RANSAC loop: uniform, or PROSAC's (Chum and Matas, CVPR 2005)
/// when the correspondences come most confident first ([`LoRansacOptions::prosac`]).
pub(super) struct Sampler {
    n: usize,
    k: usize,
    prosac: Option<Prosac>,
}

/// PROSAC's schedule: samples are drawn from the `size` most confident correspondences, always
/// holding the `size`-th one while the schedule `t'_n` (the expected number of uniform samples
/// of the top `size` among `t_max` uniform samples of all) is ahead of the iteration; `size`
/// grows until it reaches every correspondence, where sampling is uniform.
struct Prosac {
    size: usize,
    iteration: usize,
    /// `T_n`: the expected count, among `t_max` samples of all, of samples within the top
    /// `size`.
    t_n: f64,
    /// `T'_n`, its integer schedule.
    t_prime: usize,
}

impl Sampler {
    pub(super) fn new(n: usize, k: usize, o: &LoRansacOptions) -> Self {
        let prosac = (o.prosac && n > k).then(|| {
            // T_k = t_max * C(k, k) / C(n, k).
            let t_max = o.max_iterations.max(1) as f64;
            let t_n = (0..k).fold(t_max, |t, i| t * (k - i) as f64 / (n - i) as f64);
            Prosac {
                size: k,
                iteration: 0,
                t_n,
                t_prime: 1,
            }
        });
        Self { n, k, prosac }
    }

    /// The next sample of `k` distinct indices into `out`.
    pub(super) fn draw(&mut self, rng: &mut ChaCha8Rng, out: &mut Vec<usize>) {
        let (n, k) = (self.n, self.k);
        let Some(p) = self.prosac.as_mut() else {
            return draw(rng, n, k, out);
        };
        p.iteration += 1;
        while p.iteration > p.t_prime && p.size < n {
            let next = p.t_n * (p.size + 1) as f64 / (p.size + 1 - k) as f64;
            p.t_prime += (next - p.t_n).ceil().max(0.0) as usize;
            p.t_n = next;
            p.size += 1;
        }
        if p.iteration > p.t_prime {
            // Past the schedule with every correspondence in: uniform.
            draw(rng, p.size, k, out);
        } else {
            // The newest correspondence with k - 1 from the more confident ones.
            draw(rng, p.size - 1, k - 1, out);
            out.push(p.size - 1);
        }
    }
}

/// Samples needed to have drawn one all-inlier sample of `k` with probability `o.confidence`
/// when a share `w` of the correspondences are inliers, times `o.trials_multiplier`.
pub(super) fn samples_needed(w: f64, k: usize, o: &LoRansacOptions) -> usize {
    let miss = 1.0 - w.powi(k as i32);
    let max = o.max_iterations;
    if miss <= 0.0 {
        0
    } else if miss >= 1.0 {
        max
    } else {
        let n = o.trials_multiplier * (1.0 - o.confidence).ln() / miss.ln();
        if n.is_finite() {
            (n.ceil() as usize).min(max)
        } else {
            max
        }
    }
}

/// The local optimization of a model: least squares on its inliers under thresholds shrinking
/// from `3 t` to `t`, then [`LoModel::refine`]; the best by MSAC cost at `t` (`m` itself if none
/// is better) with its cost and inlier count.
fn local_optimization<L: LoModel>(
    l: &L,
    m: L::Model,
    cost: f64,
    count: usize,
    t2: f64,
) -> (L::Model, f64, usize) {
    let sample = l.refine_sample().then(|| m.clone());
    let (mut best, mut best_cost, mut best_count) = (m, cost, count);
    // Whether the least squares moved off the sample (else both LM starts are one).
    let mut moved = false;
    for scale in [9.0, 4.0, 2.25, 1.0] {
        let inl = inlier_indices(l, &best, t2 * scale);
        if inl.len() <= L::SAMPLE {
            continue;
        }
        let Some(fit) = l.fit(&inl) else {
            continue;
        };
        let (c, k) = score(l, &fit, t2);
        if c < best_cost {
            (best, best_cost, best_count) = (fit, c, k);
            moved = true;
        }
    }
    let from_sample = sample.filter(|_| moved).map(|s| l.refine(&s, t2));
    let refined = l.refine(&best, t2);
    let (c, k) = score(l, &refined, t2);
    if c < best_cost {
        (best, best_cost, best_count) = (refined, c, k);
    }
    if let Some(r) = from_sample {
        let (c, k) = score(l, &r, t2);
        if c < best_cost {
            (best, best_cost, best_count) = (r, c, k);
        }
    }
    (best, best_cost, best_count)
}

/// The LO-RANSAC loop (see the module). None with fewer correspondences than a sample or no
/// model with a sample's worth of inliers.
pub(super) fn lo_msac<L: LoModel>(l: &L, o: &LoRansacOptions) -> Option<Estimate<L::Model>> {
    let n = l.len();
    if n < L::SAMPLE || o.threshold.is_nan() || o.threshold <= 0.0 || o.threshold.is_infinite() {
        return None;
    }
    let t2 = o.threshold * o.threshold;
    let start = Instant::now();
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let mut sample = Vec::with_capacity(L::SAMPLE);
    let mut sampler = Sampler::new(n, L::SAMPLE, o);
    let mut best: Option<(L::Model, f64, usize)> = None;
    let mut best_raw = f64::INFINITY;
    let mut needed = o.max_iterations;
    let mut it = 0;
    while it < needed.clamp(o.min_iterations, o.max_iterations) {
        if o.max_time.is_some_and(|limit| start.elapsed() > limit) {
            break;
        }
        it += 1;
        sampler.draw(&mut rng, &mut sample);
        for m in l.minimal(&sample) {
            // Local optimization on every new best sample, compared with the samples' own
            // scores (an optimized wrong basin must not hide a better raw sample).
            let Some((cost, count)) = score_below(l, &m, t2, best_raw) else {
                continue;
            };
            if count < L::SAMPLE {
                continue;
            }
            best_raw = cost;
            let (m, cost, count) = local_optimization(l, m, cost, count, t2);
            if best.as_ref().is_some_and(|(_, c, _)| cost >= *c) {
                continue;
            }
            needed = samples_needed(count as f64 / n as f64, L::SAMPLE, o);
            best = Some((m, cost, count));
        }
    }
    let (m, cost, count) = best?;
    // A last optimization from the best model.
    let (m, _, _) = local_optimization(l, m, cost, count, t2);
    let m = l.polish(&m, &inlier_indices(l, &m, t2));
    let inliers = (0..n).map(|i| l.error2(&m, i) < t2).collect();
    Some(Estimate { model: m, inliers })
}

/// Homographies `x1 = H x0` scored by the transfer error in image 1.
struct Homography<'a> {
    p0: &'a [[f64; 2]],
    p1: &'a [[f64; 2]],
    /// Levenberg-Marquardt after the least squares and from the sample
    /// ([`LoRansacOptions::homography_lm`]).
    lm: bool,
    /// The final Sampson refinement ([`LoRansacOptions::homography_refine`]) and its Cauchy
    /// scale ([`LoRansacOptions::homography_refine_scale`]).
    polish: bool,
    polish_scale: Option<f64>,
    lo_iterations: usize,
}

impl LoModel for Homography<'_> {
    type Model = Mat3;
    const SAMPLE: usize = 4;

    fn len(&self) -> usize {
        self.p0.len()
    }

    fn minimal(&self, s: &[usize]) -> Vec<Mat3> {
        let a = [s[0], s[1], s[2], s[3]].map(|i| self.p0[i]);
        let b = [s[0], s[1], s[2], s[3]].map(|i| self.p1[i]);
        if !oriented_consistently(&a, &b) {
            return Vec::new();
        }
        let mut h = [[0.0; 3]; 3];
        if kornia_3d::pose::homography_4pt2d(&a, &b, &mut h).is_err()
            || !h.iter().flatten().all(|v| v.is_finite())
        {
            return Vec::new();
        }
        vec![h]
    }

    fn error2(&self, h: &Mat3, i: usize) -> f64 {
        let q = apply_h(h, self.p0[i]);
        let e = (q[0] - self.p1[i][0]).powi(2) + (q[1] - self.p1[i][1]).powi(2);
        if e.is_finite() { e } else { f64::INFINITY }
    }

    fn fit(&self, inl: &[usize]) -> Option<Mat3> {
        let (a, b): (Vec<[f64; 2]>, Vec<[f64; 2]>) =
            inl.iter().map(|&i| (self.p0[i], self.p1[i])).unzip();
        homography_dlt(&a, &b)
    }

    fn refine_sample(&self) -> bool {
        self.lm
    }

    /// Levenberg-Marquardt on the truncated transfer error over every correspondence (those
    /// under the threshold re-selected at every step), if asked.
    fn refine(&self, h: &Mat3, t2: f64) -> Mat3 {
        if !self.lm {
            return *h;
        }
        let all: Vec<usize> = (0..self.len()).collect();
        let (e, loss) = (HError::Transfer, HLoss::Truncated(t2));
        lm_homography(self.p0, self.p1, &all, h, e, loss, self.lo_iterations)
    }

    /// The last step: Levenberg-Marquardt on the final inliers' Sampson errors with a Cauchy
    /// loss of the inliers' own scale ([`LoRansacOptions::homography_refine_scale`]).
    fn polish(&self, h: &Mat3, inliers: &[usize]) -> Mat3 {
        if !self.polish || inliers.len() < 5 {
            return *h;
        }
        let scale = self.polish_scale.unwrap_or_else(|| {
            let mut r: Vec<f64> = inliers.iter().map(|&i| self.error2(h, i).sqrt()).collect();
            r.sort_by(f64::total_cmp);
            (r[r.len() / 2] / 1.1774).max(0.25)
        });
        let e = HError::Sampson;
        lm_homography(
            self.p0,
            self.p1,
            inliers,
            h,
            e,
            HLoss::Cauchy(scale * scale),
            100,
        )
    }
}

/// The robust loss of [`lm_homography`], on squared errors (its scale squared, in pixels).
#[derive(Clone, Copy, Debug)]
pub(super) enum HLoss {
    /// `min(e^2, t^2)`: only the correspondences under `t` pull.
    Truncated(f64),
    /// `c^2 log(1 + e^2 / c^2)`.
    Cauchy(f64),
}

impl HLoss {
    fn scaled(self, f: f64) -> Self {
        match self {
            HLoss::Truncated(t2) => HLoss::Truncated(t2 * f),
            HLoss::Cauchy(c2) => HLoss::Cauchy(c2 * f),
        }
    }
    pub(super) fn cost(self, e2: f64) -> f64 {
        match self {
            HLoss::Truncated(t2) => e2.min(t2),
            HLoss::Cauchy(c2) => c2 * (e2 / c2).ln_1p(),
        }
    }
    /// The weight of a squared error in the normal equations (the loss's derivative).
    pub(super) fn weight(self, e2: f64) -> f64 {
        match self {
            HLoss::Truncated(t2) => f64::from(u8::from(e2 < t2)),
            HLoss::Cauchy(c2) => 1.0 / (1.0 + e2 / c2),
        }
    }
}

/// Moves points to zero mean and mean distance sqrt(2) from it: the transform.
fn conditioning(p: &[[f64; 2]], idx: &[usize]) -> Option<Mat3> {
    let n = idx.len() as f64;
    let (cx, cy) = idx
        .iter()
        .fold((0.0, 0.0), |(x, y), &i| (x + p[i][0], y + p[i][1]));
    let (cx, cy) = (cx / n, cy / n);
    let d = idx
        .iter()
        .map(|&i| (p[i][0] - cx).hypot(p[i][1] - cy))
        .sum::<f64>()
        / n;
    if !(d > 1e-12 && d.is_finite()) {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / d;
    Some([[s, 0.0, -s * cx], [0.0, s, -s * cy], [0.0, 0.0, 1.0]])
}

/// The Sampson error of `x1 ~ H x0` (Hartley and Zisserman's first-order geometric error,
/// with noise in both images) as a whitened 2-vector whose squared norm is the error.
fn sampson_residual(h: &Mat3, x0: [f64; 2], x1: [f64; 2]) -> [f64; 2] {
    let [u, v] = x0;
    let [u1, v1] = x1;
    let a = h[0][0] * u + h[0][1] * v + h[0][2];
    let b = h[1][0] * u + h[1][1] * v + h[1][2];
    let c = h[2][0] * u + h[2][1] * v + h[2][2];
    // Two rows of x1 x (H x0), and their Jacobian in (u, v, u1, v1).
    let r = [v1 * c - b, a - u1 * c];
    let j0 = [v1 * h[2][0] - h[1][0], v1 * h[2][1] - h[1][1], 0.0, c];
    let j1 = [h[0][0] - u1 * h[2][0], h[0][1] - u1 * h[2][1], -c, 0.0];
    let s00: f64 = j0.iter().map(|x| x * x).sum();
    let s01: f64 = j0.iter().zip(&j1).map(|(x, y)| x * y).sum();
    let s11: f64 = j1.iter().map(|x| x * x).sum();
    // r^T (J J^T)^-1 r = |L^-1 r|^2 with J J^T = L L^T.
    let l00 = s00.sqrt();
    let l10 = s01 / l00;
    let l11 = (s11 - l10 * l10).max(0.0).sqrt();
    let w0 = r[0] / l00;
    [w0, (r[1] - l10 * w0) / l11]
}

/// The error [`lm_homography`] minimizes.
#[derive(Clone, Copy, Debug, PartialEq)]
enum HError {
    /// `|H x0 - x1|`, in image 1 (analytic Jacobian).
    Transfer,
    /// [`sampson_residual`] (numeric Jacobian).
    Sampson,
}

/// The transfer residual `H x0 - x1` and its Jacobian in the 8 entries of `H` (`h33` = 1).
fn transfer_with_jacobian(g: &Mat3, x0: [f64; 2], x1: [f64; 2]) -> ([f64; 2], [[f64; 8]; 2]) {
    let [x, y] = x0;
    let w = g[2][0] * x + g[2][1] * y + 1.0;
    let u = (g[0][0] * x + g[0][1] * y + g[0][2]) / w;
    let v = (g[1][0] * x + g[1][1] * y + g[1][2]) / w;
    let ju = [x / w, y / w, 1.0 / w, 0.0, 0.0, 0.0, -u * x / w, -u * y / w];
    let jv = [0.0, 0.0, 0.0, x / w, y / w, 1.0 / w, -v * x / w, -v * y / w];
    ([u - x1[0], v - x1[1]], [ju, jv])
}

/// Levenberg-Marquardt of `H` over the correspondences `idx`, minimizing the sum of `loss` of
/// `error` (8 parameters, `h33` fixed at 1), in coordinates moved to each image's centroid and
/// scaled alike (mean distance sqrt(2)), the loss scaled with them; `h` back if it cannot start
/// or nothing lowers the cost.
fn lm_homography(
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    idx: &[usize],
    h: &Mat3,
    error: HError,
    loss: HLoss,
    iterations: usize,
) -> Mat3 {
    let (Some(c0), Some(c1)) = (conditioning(p0, idx), conditioning(p1, idx)) else {
        return *h;
    };
    // One scale for both images, so that a two-image error keeps one unit.
    let s = 0.5 * (c0[0][0] + c1[0][0]);
    let frame = |c: &Mat3| {
        let k = s / c[0][0];
        [
            [s, 0.0, c[0][2] * k],
            [0.0, s, c[1][2] * k],
            [0.0, 0.0, 1.0],
        ]
    };
    let (t0, t1) = (frame(&c0), frame(&c1));
    let (Some(t0_inv), Some(t1_inv)) = (super::invert(&t0), super::invert(&t1)) else {
        return *h;
    };
    let q0: Vec<[f64; 2]> = idx.iter().map(|&i| apply_h(&t0, p0[i])).collect();
    let q1: Vec<[f64; 2]> = idx.iter().map(|&i| apply_h(&t1, p1[i])).collect();
    let loss = loss.scaled(s * s);
    let mut g = super::mat_mul(&t1, &super::mat_mul(h, &t0_inv));
    if g[2][2].abs() < 1e-12 || !g.iter().flatten().all(|v| v.is_finite()) {
        return *h;
    }
    g = g.map(|r| r.map(|v| v / g[2][2]));
    let residual = |g: &Mat3, k: usize| match error {
        HError::Transfer => transfer_with_jacobian(g, q0[k], q1[k]).0,
        HError::Sampson => sampson_residual(g, q0[k], q1[k]),
    };
    let with_jacobian = |g: &Mat3, k: usize| match error {
        HError::Transfer => transfer_with_jacobian(g, q0[k], q1[k]),
        HError::Sampson => {
            let r = sampson_residual(g, q0[k], q1[k]);
            let mut jac = [[0.0; 8]; 2];
            for a in 0..8 {
                let mut q = *g;
                let step = 1e-7 * q[a / 3][a % 3].abs().max(1e-3);
                q[a / 3][a % 3] += step;
                let rq = sampson_residual(&q, q0[k], q1[k]);
                jac[0][a] = (rq[0] - r[0]) / step;
                jac[1][a] = (rq[1] - r[1]) / step;
            }
            (r, jac)
        }
    };
    let cost = |g: &Mat3| {
        (0..q0.len())
            .map(|k| {
                let [ru, rv] = residual(g, k);
                let e2 = ru * ru + rv * rv;
                if e2.is_finite() {
                    loss.cost(e2)
                } else {
                    f64::INFINITY
                }
            })
            .sum::<f64>()
    };
    let mut c = cost(&g);
    if !c.is_finite() {
        return *h;
    }
    let start = c;
    let mut lambda = 1e-3;
    for _ in 0..iterations {
        let mut jtj = [[0.0f64; 8]; 8];
        let mut jtr = [0.0f64; 8];
        let mut active = 0;
        for k in 0..q0.len() {
            let ([ru, rv], [ju, jv]) = with_jacobian(&g, k);
            let wt = loss.weight(ru * ru + rv * rv);
            if !(wt > 0.0 && ju.iter().chain(&jv).all(|v| v.is_finite())) {
                continue;
            }
            active += 1;
            for a in 0..8 {
                jtr[a] += wt * (ju[a] * ru + jv[a] * rv);
                for b in 0..8 {
                    jtj[a][b] += wt * (ju[a] * ju[b] + jv[a] * jv[b]);
                }
            }
        }
        if active < 5 {
            break;
        }
        let Some((q, cq)) = damped_step(&jtj, &jtr, &mut lambda, c, |step| {
            let mut q = g;
            for k in 0..8 {
                q[k / 3][k % 3] += step[k];
            }
            let cq = cost(&q);
            (q, cq)
        }) else {
            break;
        };
        let improved = c - cq > 1e-10 * c.max(1e-30);
        (g, c) = (q, cq);
        if !improved {
            break;
        }
    }
    if c >= start {
        return *h;
    }
    super::mat_mul(&t1_inv, &super::mat_mul(&g, &t0))
}

/// Whether a homography through four correspondences can keep their orientation: the signs of
/// the triangle areas of each triple agree in both images (else the sample folds the plane, or
/// mirrors it, which no camera seeing the plane's front side in both images can do).
fn oriented_consistently(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> bool {
    let area = |p: &[[f64; 2]; 4], i: usize, j: usize, k: usize| {
        (p[j][0] - p[i][0]) * (p[k][1] - p[i][1]) - (p[j][1] - p[i][1]) * (p[k][0] - p[i][0])
    };
    let triples = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)];
    let signs: Vec<f64> = triples
        .iter()
        .map(|&(i, j, k)| area(a, i, j, k) * area(b, i, j, k))
        .collect();
    signs.iter().all(|&s| s > 0.0)
}

/// Fundamental matrices scored by the Sampson error in pixels.
struct Fundamental {
    p0: Vec<Vec2F64>,
    p1: Vec<Vec2F64>,
}

impl LoModel for Fundamental {
    type Model = Mat3;
    const SAMPLE: usize = 8;

    fn len(&self) -> usize {
        self.p0.len()
    }

    fn minimal(&self, s: &[usize]) -> Vec<Mat3> {
        self.fit(s).into_iter().collect()
    }

    fn error2(&self, f: &Mat3, i: usize) -> f64 {
        let (a, b) = (self.p0[i], self.p1[i]);
        let x0 = [a.x, a.y, 1.0];
        let x1 = [b.x, b.y, 1.0];
        let fx0 = super::mat_vec(f, x0);
        let ftx1 = super::mat_vec(&super::transpose(f), x1);
        let num = x1[0] * fx0[0] + x1[1] * fx0[1] + fx0[2];
        let den = fx0[0] * fx0[0] + fx0[1] * fx0[1] + ftx1[0] * ftx1[0] + ftx1[1] * ftx1[1];
        let e = num * num / den;
        if den > 0.0 && e.is_finite() {
            e
        } else {
            f64::INFINITY
        }
    }

    fn fit(&self, inl: &[usize]) -> Option<Mat3> {
        let a: Vec<Vec2F64> = inl.iter().map(|&i| self.p0[i]).collect();
        let b: Vec<Vec2F64> = inl.iter().map(|&i| self.p1[i]).collect();
        let f = from_k(&kornia_3d::pose::fundamental_8point(&a, &b).ok()?);
        f.iter().flatten().all(|v| v.is_finite()).then_some(f)
    }
}

/// Homography `p1 = H p0` by LO-RANSAC (see the module; threshold on the transfer error in
/// pixels), scaled so that h33 = 1. None with fewer than 4 correspondences or no model.
pub fn lo_ransac_homography(
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    o: &LoRansacOptions,
) -> Option<Estimate<Mat3>> {
    if p0.len() != p1.len() {
        return None;
    }
    let e = lo_msac(
        &Homography {
            p0,
            p1,
            lm: o.homography_lm,
            polish: o.homography_refine,
            polish_scale: o.homography_refine_scale,
            lo_iterations: o.lo_iterations,
        },
        o,
    )?;
    Some(Estimate {
        model: super::normalize_h(e.model)?,
        inliers: e.inliers,
    })
}

/// Fundamental matrix `x1^T F x0 = 0` by LO-RANSAC (see the module; threshold on the Sampson
/// error in pixels). None with fewer than 8 correspondences or no model.
pub fn lo_ransac_fundamental(
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    o: &LoRansacOptions,
) -> Option<Estimate<Mat3>> {
    if p0.len() != p1.len() {
        return None;
    }
    lo_msac(
        &Fundamental {
            p0: pts(p0),
            p1: pts(p1),
        },
        o,
    )
}

/// Levenberg-Marquardt's damping (Marquardt's, of the diagonal): the step `x` of
/// `(J^T W J + lambda diag(J^T W J)) x = -J^T W r`, `lambda` raised tenfold until the model
/// `candidate` makes of it has a finite cost below `c` (at most 10 tries), then lowered tenfold
/// (not under 1e-12). That model and its cost; None when no try lowered the cost.
pub(super) fn damped_step<const N: usize, T>(
    jtj: &[[f64; N]; N],
    jtr: &[f64; N],
    lambda: &mut f64,
    c: f64,
    mut candidate: impl FnMut(&[f64; N]) -> (T, f64),
) -> Option<(T, f64)> {
    for _ in 0..10 {
        let mut m = *jtj;
        for (a, row) in m.iter_mut().enumerate() {
            row[a] += *lambda * jtj[a][a].max(1e-12);
        }
        let Some(step) = solve(m, jtr.map(|v| -v)) else {
            *lambda *= 10.0;
            continue;
        };
        let (q, cq) = candidate(&step);
        if cq.is_finite() && cq < c {
            *lambda = (*lambda / 10.0).max(1e-12);
            return Some((q, cq));
        }
        *lambda *= 10.0;
    }
    None
}

/// Solves the `N x N` system `m x = b` by Gaussian elimination with partial pivoting.
pub(super) fn solve<const N: usize>(mut m: [[f64; N]; N], mut b: [f64; N]) -> Option<[f64; N]> {
    for c in 0..N {
        let p = (c..N).max_by(|&i, &j| m[i][c].abs().total_cmp(&m[j][c].abs()))?;
        if m[p][c].abs() < 1e-300 || !m[p][c].is_finite() {
            return None;
        }
        m.swap(c, p);
        b.swap(c, p);
        for r in c + 1..N {
            let f = m[r][c] / m[c][c];
            let pivot = m[c];
            for (x, p) in m[r][c..].iter_mut().zip(&pivot[c..]) {
                *x -= f * p;
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0; N];
    for c in (0..N).rev() {
        let s: f64 = (c + 1..N).map(|k| m[c][k] * x[k]).sum();
        x[c] = (b[c] - s) / m[c][c];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{corner_error, ransac_homography};

    /// Correspondences of a random homography on a 640 x 480 image: 0.5 px noise, a share of
    /// outliers replaced by random pixels.
    fn planar(seed: u64, n: usize, outliers: f64) -> (Vec<[f64; 2]>, Vec<[f64; 2]>, Mat3) {
        planar_with(seed, n, outliers, false)
    }

    /// [`planar`], with heavy-tailed noise if `heavy`: a fifth of the points 4x noisier (as
    /// keypoints detected at coarser scales), about 1 px instead of 0.5.
    fn planar_with(
        seed: u64,
        n: usize,
        outliers: f64,
        heavy: bool,
    ) -> (Vec<[f64; 2]>, Vec<[f64; 2]>, Mat3) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let h = [
            [
                1.0 + rng.gen_range(-0.2..0.2),
                rng.gen_range(-0.2..0.2),
                rng.gen_range(-40.0..40.0),
            ],
            [
                rng.gen_range(-0.2..0.2),
                1.0 + rng.gen_range(-0.2..0.2),
                rng.gen_range(-40.0..40.0),
            ],
            [rng.gen_range(-3e-4..3e-4), rng.gen_range(-3e-4..3e-4), 1.0],
        ];
        let noise =
            |rng: &mut ChaCha8Rng| (0..4).map(|_| rng.gen_range(-0.866..0.866)).sum::<f64>() / 2.0;
        let (mut p0, mut p1) = (Vec::new(), Vec::new());
        for k in 0..n {
            let x = [rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)];
            let y = apply_h(&h, x);
            let f = if heavy && k % 5 == 0 { 4.0 } else { 1.0 };
            p0.push([x[0] + f * noise(&mut rng), x[1] + f * noise(&mut rng)]);
            p1.push([y[0] + f * noise(&mut rng), y[1] + f * noise(&mut rng)]);
        }
        for q in p1.iter_mut().take((outliers * n as f64) as usize) {
            *q = [rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)];
        }
        (p0, p1, h)
    }

    #[test]
    fn homography_within_a_pixel_under_outliers() {
        for (seed, outliers) in [(1, 0.0), (2, 0.3), (3, 0.6), (4, 0.8)] {
            let (p0, p1, truth) = planar(seed, 300, outliers);
            let o = LoRansacOptions {
                threshold: 3.0,
                seed,
                ..LoRansacOptions::default()
            };
            let est = lo_ransac_homography(&p0, &p1, &o).expect("a model");
            let err = corner_error(&est.model, &truth, (640, 480));
            assert!(err < 1.0, "{outliers} outliers: {err} px");
            let bad = (outliers * 300.0) as usize;
            let wrong = est.inliers[..bad].iter().filter(|&&b| b).count();
            assert!(wrong * 20 <= bad.max(20), "{wrong} of {bad} outliers kept");
            let again = lo_ransac_homography(&p0, &p1, &o).unwrap();
            assert_eq!(again.model, est.model, "same seed, same model");
        }
    }

    #[test]
    fn prosac_starts_from_the_most_confident_and_grows_to_all() {
        let o = LoRansacOptions {
            prosac: true,
            max_iterations: 2000,
            ..LoRansacOptions::default()
        };
        let n = 300;
        let mut sampler = Sampler::new(n, 4, &o);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut s = Vec::new();
        sampler.draw(&mut rng, &mut s);
        let mut first = s.clone();
        first.sort();
        assert_eq!(first, vec![0, 1, 2, 3], "the first sample is the top 4");
        let mut reach = 4;
        let mut reached_all = None;
        for it in 2..=2 * o.max_iterations {
            sampler.draw(&mut rng, &mut s);
            let mut d = s.clone();
            d.sort();
            d.dedup();
            assert_eq!(d.len(), 4, "distinct: {s:?}");
            let top = *d.last().unwrap() + 1;
            // The subset grows by at most one correspondence a sample, never shrinks below
            // what the schedule reached by much (uniform draws within it).
            assert!(top <= reach + 1 || top <= sampler.prosac.as_ref().unwrap().size);
            reach = reach.max(top);
            if it <= 40 {
                assert!(top <= it + 3, "sample {it} reaches {top}");
            }
            if reached_all.is_none() && sampler.prosac.as_ref().unwrap().size == n {
                reached_all = Some(it);
            }
        }
        let all = reached_all.expect("every correspondence is drawn from in the end");
        // T'_N is at most T_N plus one per correspondence (the schedule's ceilings).
        assert!(all <= o.max_iterations + n, "all {n} in by sample {all}");
        assert_eq!(reach, n);
        // The same seed draws the same samples; without PROSAC the draws are uniform.
        let seq = |prosac: bool| {
            let o = LoRansacOptions {
                prosac,
                ..o.clone()
            };
            let mut sampler = Sampler::new(n, 4, &o);
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            (0..50)
                .map(|_| {
                    let mut s = Vec::new();
                    sampler.draw(&mut rng, &mut s);
                    s
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(seq(true), seq(true));
        let uniform_max = seq(false).iter().flatten().copied().max().unwrap();
        assert!(uniform_max > 200, "{uniform_max}");
        assert!(seq(true).iter().flatten().all(|&i| i < 60));
    }

    #[test]
    fn prosac_finds_a_model_that_uniform_sampling_misses_in_few_samples() {
        // 85 % outliers, the inliers most confident: 40 samples find the homography by PROSAC,
        // where uniform samples (a 5e-4 chance each of four inliers) do not.
        let (mut p0, mut p1, truth) = planar(21, 400, 0.85);
        p0.reverse();
        p1.reverse();
        let o = LoRansacOptions {
            threshold: 3.0,
            min_iterations: 40,
            max_iterations: 40,
            seed: 2,
            ..LoRansacOptions::default()
        };
        let prosac = lo_ransac_homography(
            &p0,
            &p1,
            &LoRansacOptions {
                prosac: true,
                ..o.clone()
            },
        )
        .expect("a model");
        let err = corner_error(&prosac.model, &truth, (640, 480));
        assert!(err < 1.0, "PROSAC {err} px");
        let uniform = lo_ransac_homography(&p0, &p1, &o).map_or(f64::INFINITY, |e| {
            corner_error(&e.model, &truth, (640, 480))
        });
        assert!(uniform > 5.0, "uniform {uniform} px");
    }

    #[test]
    fn refinement_lowers_the_minimal_solutions_error() {
        // Over several scenes, the local optimization beats the best minimal sample's model and
        // the plain RANSAC (least-squares refit) in corner error on average, with LM on the
        // transfer error or without; the final Sampson refinement (the default) beats the
        // least squares. (LM on the transfer error is not better than the least squares: with
        // noise in both images the one-sided transfer error is not the likelihood.)
        let (mut plain, mut lsq, mut lm, mut minimal) = (0.0, 0.0, 0.0, 0.0);
        let mut polished = 0.0;
        for seed in 10..20 {
            let (p0, p1, truth) = planar(seed, 200, 0.3);
            let o = LoRansacOptions {
                threshold: 3.0,
                seed,
                homography_refine: false,
                homography_lm: false,
                ..LoRansacOptions::default()
            };
            let l = Homography {
                p0: &p0,
                p1: &p1,
                lm: false,
                polish: false,
                polish_scale: None,
                lo_iterations: 25,
            };
            // The best minimal model of the same number of samples, without LO.
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut s = Vec::new();
            let mut best = (f64::INFINITY, [[0.0; 3]; 3]);
            for _ in 0..1000 {
                draw(&mut rng, p0.len(), 4, &mut s);
                for m in l.minimal(&s) {
                    let (c, _) = score(&l, &m, 9.0);
                    if c < best.0 {
                        best = (c, m);
                    }
                }
            }
            minimal += corner_error(&best.1, &truth, (640, 480));
            let p = ransac_homography(&p0, &p1, 3.0, seed).unwrap();
            plain += corner_error(&p.model, &truth, (640, 480));
            let e = lo_ransac_homography(&p0, &p1, &o).unwrap();
            lsq += corner_error(&e.model, &truth, (640, 480));
            let with_lm = LoRansacOptions {
                homography_lm: true,
                ..o
            };
            let e = lo_ransac_homography(&p0, &p1, &with_lm).unwrap();
            lm += corner_error(&e.model, &truth, (640, 480));
            let with_refine = LoRansacOptions {
                homography_refine: true,
                ..o
            };
            let e = lo_ransac_homography(&p0, &p1, &with_refine).unwrap();
            polished += corner_error(&e.model, &truth, (640, 480));
        }
        assert!(
            polished < minimal,
            "Sampson {polished} vs minimal {minimal}"
        );
        // With Gaussian noise the least squares are about as good (1 px Cauchy loss gives
        // away efficiency: 2.56 against 2.37 px summed); bounded so that a regression shows.
        assert!(
            polished <= lsq * 1.15,
            "Sampson {polished} vs least squares {lsq}"
        );

        assert!(lsq < minimal, "LO {lsq} vs minimal {minimal}");
        assert!(lsq <= plain * 1.05, "LO {lsq} vs plain RANSAC {plain}");
        assert!(lm < minimal, "LM {lm} vs minimal {minimal}");
        assert!(lm <= lsq * 1.1, "LM {lm} vs least squares {lsq}");
        // With heavy-tailed noise, as real keypoints have, the refinement wins.
        let (mut heavy_lsq, mut heavy_sampson) = (0.0, 0.0);
        for seed in 30..50 {
            let (p0, p1, truth) = planar_with(seed, 200, 0.3, true);
            let o = LoRansacOptions {
                threshold: 3.0,
                seed,
                ..LoRansacOptions::default()
            };
            let plain = LoRansacOptions {
                homography_refine: false,
                ..o.clone()
            };
            let e = lo_ransac_homography(&p0, &p1, &plain).unwrap();
            heavy_lsq += corner_error(&e.model, &truth, (640, 480));
            let e = lo_ransac_homography(&p0, &p1, &o).unwrap();
            heavy_sampson += corner_error(&e.model, &truth, (640, 480));
        }
        // (7.26 against 7.90 px summed over these 20 scenes.)
        assert!(
            heavy_sampson < heavy_lsq,
            "heavy tails: Sampson {heavy_sampson} vs least squares {heavy_lsq}"
        );
    }

    #[test]
    fn levenberg_marquardt_reaches_an_exact_homography_from_a_wrong_start() {
        // Noise-free correspondences: from a perturbed start both losses end on the truth (a
        // wrong Jacobian or conditioning would stop short or move away).
        let (p0, _, truth) = planar(3, 100, 0.0);
        let p1: Vec<[f64; 2]> = p0.iter().map(|&p| apply_h(&truth, p)).collect();
        let mut start = truth.map(|r| r.map(|v| v / truth[2][2]));
        start[0][2] += 4.0;
        start[1][0] += 0.01;
        start[2][1] += 1e-5;
        let before = corner_error(&start, &truth, (640, 480));
        assert!(before > 3.0, "{before}");
        let idx: Vec<usize> = (0..p0.len()).collect();
        for (error, loss) in [
            (HError::Sampson, HLoss::Cauchy(1.0)),
            (HError::Transfer, HLoss::Cauchy(1.0)),
            (HError::Transfer, HLoss::Truncated(1e4)),
        ] {
            let h = lm_homography(&p0, &p1, &idx, &start, error, loss, 100);
            let after = corner_error(&h, &truth, (640, 480));
            assert!(
                after < 1e-6,
                "{error:?} {loss:?}: {after} px (from {before})"
            );
        }
        // Too few or coincident points: the start comes back, never NaN.
        let same = vec![[5.0, 5.0]; 10];
        let h = lm_homography(
            &same,
            &same,
            &idx[..10],
            &start,
            HError::Sampson,
            HLoss::Cauchy(1.0),
            100,
        );
        assert_eq!(h, start);
    }

    #[test]
    fn fundamental_keeps_the_inliers() {
        // Points of a 3-D scene seen by two cameras: the inliers' Sampson errors stay small.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let k = [[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]];
        let r = crate::geometry::lo_ransac::rodrigues([0.05, -0.2, 0.03]);
        let t = [0.8, 0.1, 0.05];
        let (mut p0, mut p1) = (Vec::new(), Vec::new());
        for _ in 0..300 {
            let x = [
                rng.gen_range(-2.0..2.0),
                rng.gen_range(-1.5..1.5),
                rng.gen_range(3.0..8.0),
            ];
            let y = crate::geometry::mat_vec(&r, x);
            let y = [y[0] + t[0], y[1] + t[1], y[2] + t[2]];
            let mut pr = |v: [f64; 3]| {
                [
                    k[0][0] * v[0] / v[2] + k[0][2] + rng.gen_range(-0.3..0.3),
                    k[1][1] * v[1] / v[2] + k[1][2] + rng.gen_range(-0.3..0.3),
                ]
            };
            p0.push(pr(x));
            p1.push(pr(y));
        }
        for q in p1.iter_mut().take(120) {
            *q = [rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)];
        }
        let est = lo_ransac_fundamental(&p0, &p1, &LoRansacOptions::default()).unwrap();
        let kept = est.inliers[120..].iter().filter(|&&b| b).count();
        let wrong = est.inliers[..120].iter().filter(|&&b| b).count();
        assert!(kept >= 170, "{kept} of 180 inliers");
        assert!(wrong <= 12, "{wrong} of 120 outliers");
    }

    #[test]
    fn degenerate_inputs_give_no_model_not_a_panic() {
        let o = LoRansacOptions::default();
        let three = vec![[1.0, 2.0]; 3];
        assert!(lo_ransac_homography(&three, &three, &o).is_none());
        let same = vec![[100.0, 100.0]; 50];
        assert!(lo_ransac_homography(&same, &same, &o).is_none());
        let line: Vec<[f64; 2]> = (0..50).map(|i| [i as f64 * 5.0, 100.0]).collect();
        if let Some(e) = lo_ransac_homography(&line, &line, &o) {
            assert!(e.model.iter().flatten().all(|v| v.is_finite()));
        }
        if let Some(e) = lo_ransac_fundamental(&line, &line, &o) {
            assert!(e.model.iter().flatten().all(|v| v.is_finite()));
        }
        assert!(lo_ransac_fundamental(&same[..7], &same[..7], &o).is_none());
        let nan = LoRansacOptions {
            threshold: f64::NAN,
            ..o
        };
        assert!(lo_ransac_homography(&line, &line, &nan).is_none());
    }
    #[test]
    fn local_optimization_keeps_the_lowest_cost_of_its_starts() {
        // With homography_lm the LO result is the best by MSAC cost of the least squares'
        // chain, LM from the chain's best and LM from the sample's own model: never worse
        // than the chain alone or LM from the sample alone.
        for seed in 60..66 {
            let (p0, p1, _) = planar(seed, 150, 0.4);
            let make = |lm| Homography {
                p0: &p0,
                p1: &p1,
                lm,
                polish: false,
                polish_scale: None,
                lo_iterations: 25,
            };
            let (with, without) = (make(true), make(false));
            let t2 = 9.0;
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut s = Vec::new();
            let mut tried = 0;
            while tried < 5 {
                draw(&mut rng, p0.len(), 4, &mut s);
                let Some(m) = with.minimal(&s).pop() else {
                    continue;
                };
                tried += 1;
                let (c, k) = score(&with, &m, t2);
                let (_, both, _) = local_optimization(&with, m, c, k, t2);
                let (_, chain, _) = local_optimization(&without, m, c, k, t2);
                let (from_sample, _) = score(&with, &with.refine(&m, t2), t2);
                assert!(both <= chain + 1e-9, "{both} vs the chain's {chain}");
                assert!(
                    both <= from_sample + 1e-9,
                    "{both} vs LM from the sample {from_sample}"
                );
                assert!(both <= c + 1e-9);
            }
        }
    }

    #[test]
    fn the_refinement_scale_follows_the_inliers_noise() {
        // With 2 px of noise a 1 px Cauchy loss treats most inliers as half-outliers; the
        // scale taken from the inliers' residuals fits them as the noise they are. Summed
        // corner errors over scenes.
        let (mut adaptive, mut fixed) = (0.0, 0.0);
        for seed in 80..95 {
            let (p0, p1, truth) = planar(seed, 120, 0.3);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            // 2 px more noise in image 1 (the points already carry 0.5 px).
            let p1: Vec<[f64; 2]> = p1
                .iter()
                .map(|q| {
                    let g = |rng: &mut ChaCha8Rng| {
                        (0..6).map(|_| rng.gen_range(-1.0..1.0)).sum::<f64>() * 2.0 / 2.0f64.sqrt()
                    };
                    [q[0] + g(&mut rng), q[1] + g(&mut rng)]
                })
                .collect();
            let o = LoRansacOptions {
                threshold: 6.0,
                seed,
                ..LoRansacOptions::default()
            };
            let e = lo_ransac_homography(&p0, &p1, &o).expect("a model");
            adaptive += corner_error(&e.model, &truth, (640, 480));
            let one_px = LoRansacOptions {
                homography_refine_scale: Some(1.0),
                ..o
            };
            let e = lo_ransac_homography(&p0, &p1, &one_px).expect("a model");
            fixed += corner_error(&e.model, &truth, (640, 480));
        }
        assert!(
            adaptive < fixed,
            "adaptive {adaptive} px vs 1 px {fixed} px"
        );
    }
}
