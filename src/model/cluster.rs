//! The cluster module (paper section 3.3.2): attention restricted to clusters of query and key
//! vectors, over the union of both images' tokens.
//!
//! `Att^(F~) = M . softmax(Q~ K~^T / sqrt(d)) V~`, with `F~ = Fa u Fb` and `m_ij = 1` when query i
//! and key j belong to the same cluster. Each query and each key is assigned to its nearest
//! center by cosine distance `1 - c.f / (|c| |f|)`; the assignment is shared by the heads. The
//! matrix M is never formed: tokens are sorted by cluster, and each cluster's queries attend to
//! that cluster's keys only, so a layer costs `sum_c nq_c nk_c d` multiply-adds, about `n^2 / k`
//! when clusters are balanced. A cluster with queries but no keys sends a zero message.
//!
//! The crate's one cluster toolkit: [`nearest`] / [`nearest_top`] (assignment by cosine),
//! [`spherical_kmeans`] (with [`KmeansInit`]), [`Grouping`] and the grouped attention, used by
//! ClusterGNN and by cluster-accelerated LightGlue alike.
//!
//! Training-time pieces: [`kmeans_init`] (seeded spherical k-means for the initial centers),
//! [`ema_update`] (`c = beta c + (1 - beta) mean(assigned)`, beta = 0.99 in the paper) and
//! [`clustering_loss`]. At inference the centers are fixed model state.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::attention::{
    AttentionMode, AttentionalLayer, MultiHeadAttention, attend_chunked, fused_attention,
};
use super::{dense, ops};
use crate::kernels::Segment;

/// At most this many query rows of one cluster are processed at once, so that a degenerate
/// assignment (every token in one cluster) still has bounded attention scratch.
const MAX_CLUSTER_QUERY_ROWS: usize = 2048;

/// Row chunks of a cluster layer's update (MLP on [x | message]).
const UPDATE_CHUNKS: usize = 4;

/// What one cluster layer saw, kept for the training losses and the center updates.
#[derive(Debug, Clone)]
pub struct ClusterTrace {
    /// Query vectors (N, d) of the union of both images.
    pub queries: Tensor,
    /// Key vectors (N, d).
    pub keys: Tensor,
    pub query_assignment: Vec<u32>,
    pub key_assignment: Vec<u32>,
}

/// An attentional layer whose attention runs inside clusters.
#[derive(Debug, Clone)]
pub struct ClusterLayer {
    pub layer: AttentionalLayer,
    /// Cluster centers (k, d): model state, saved with the weights, updated by EMA in training.
    pub centers: Tensor,
}

impl ClusterLayer {
    pub fn new(dim: usize, heads: usize, clusters: usize, vb: VarBuilder) -> Result<Self> {
        let layer = AttentionalLayer::new(dim, heads, vb.clone())?;
        let centers = vb.get_with_hints(
            (clusters, dim),
            "centers",
            candle_nn::Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
        )?;
        Ok(Self { layer, centers })
    }

    pub fn clusters(&self) -> usize {
        self.centers.dim(0).unwrap_or(0)
    }

    /// Updates `x` (N, d), the union of both images' tokens. With `trace`, records the vectors
    /// and assignments.
    pub fn forward(
        &self,
        x: &Tensor,
        mode: AttentionMode,
        trace: Option<&mut Vec<ClusterTrace>>,
    ) -> Result<Tensor> {
        let attn = &self.layer.attn;
        let q = dense::linear(&attn.q, x)?;
        let k = dense::linear(&attn.k, x)?;
        let v = dense::linear(&attn.v, x)?;
        // Centers are state, not a gradient path.
        let centers = self.centers.detach();
        let qa = assign(&q, &centers)?;
        let ka = assign(&k, &centers)?;
        let message = cluster_attention(attn, &q, &k, &v, &qa, &ka, self.clusters(), mode)?;
        if let Some(t) = trace {
            t.push(ClusterTrace {
                queries: q,
                keys: k,
                query_assignment: qa,
                key_assignment: ka,
            });
        } else {
            // Not needed any more: free them before the update's activations exist.
            drop((q, k));
        }
        drop(v);
        let merged = attn.merge(&message)?;
        drop(message);
        // The update is per token: rows in chunks bound its activations (the union of both
        // images is twice the tokens a complete-graph layer sees).
        let n = x.dim(0)?;
        let chunk = n.div_ceil(UPDATE_CHUNKS).max(1);
        if n <= chunk {
            return self.layer.update(x, &merged);
        }
        let parts = (0..n)
            .step_by(chunk)
            .map(|s| {
                let len = chunk.min(n - s);
                self.layer
                    .update(&x.narrow(0, s, len)?, &merged.narrow(0, s, len)?)
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&parts, 0)
    }
}

/// Index of the nearest center by cosine distance for each row of `vectors` (N, d).
pub fn assign(vectors: &Tensor, centers: &Tensor) -> Result<Vec<u32>> {
    if vectors.dim(0)? == 0 {
        return Ok(vec![]);
    }
    let d = vectors.dim(1)?;
    let flat = |t: &Tensor| -> Result<Vec<f32>> {
        t.detach().to_dtype(DType::F32)?.flatten_all()?.to_vec1()
    };
    nearest(&flat(vectors)?, d, &flat(centers)?)
}

/// Tokens grouped by cluster: `order` lists token indices cluster by cluster (ascending index
/// inside a cluster), `offsets[c]..offsets[c + 1]` is cluster c's range in `order`.
#[derive(Debug, Clone, PartialEq)]
pub struct Grouping {
    pub order: Vec<u32>,
    pub offsets: Vec<usize>,
}

impl Grouping {
    /// Counting sort of `assignment` into `clusters` groups.
    pub fn new(assignment: &[u32], clusters: usize) -> Self {
        let mut offsets = vec![0usize; clusters + 1];
        for &a in assignment {
            offsets[a as usize + 1] += 1;
        }
        for c in 0..clusters {
            offsets[c + 1] += offsets[c];
        }
        let mut next = offsets.clone();
        let mut order = vec![0u32; assignment.len()];
        for (i, &a) in assignment.iter().enumerate() {
            order[next[a as usize]] = i as u32;
            next[a as usize] += 1;
        }
        Self { order, offsets }
    }

    pub fn len(&self, c: usize) -> usize {
        self.offsets[c + 1] - self.offsets[c]
    }

    /// The fused kernel's segments for queries grouped by `self` and keys by `keys`: cluster
    /// c's queries against cluster c's keys, for the clusters that have both (queries of the
    /// others are covered by no segment, so their message is zero).
    pub fn segments(&self, keys: &Grouping) -> Vec<Segment> {
        (0..self.offsets.len() - 1)
            .filter(|&c| self.len(c) > 0 && keys.len(c) > 0)
            .map(|c| Segment {
                q_start: self.offsets[c],
                q_len: self.len(c),
                k_start: keys.offsets[c],
                k_len: keys.len(c),
            })
            .collect()
    }
}

/// Cluster-restricted multi-head attention before the merge projection: for q, k, v (N, d) and
/// the assignments of queries and keys, returns the (N, d) messages in token order.
#[allow(clippy::too_many_arguments)]
pub fn cluster_attention(
    attn: &MultiHeadAttention,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    query_assignment: &[u32],
    key_assignment: &[u32],
    clusters: usize,
    mode: AttentionMode,
) -> Result<Tensor> {
    let (n, d) = q.dims2()?;
    let dev = q.device();
    let gq = Grouping::new(query_assignment, clusters);
    let gk = Grouping::new(key_assignment, clusters);
    let idx = |o: &[u32]| Tensor::from_slice(o, o.len(), dev);
    let mut inverse = vec![0u32; n];
    for (r, &t) in gq.order.iter().enumerate() {
        inverse[t as usize] = r as u32;
    }
    if mode.use_fused(q, k, v) {
        let segments = gq.segments(&gk);
        let qs = q.index_select(&idx(&gq.order)?, 0)?;
        let ks = k.index_select(&idx(&gk.order)?, 0)?;
        let vs = v.index_select(&idx(&gk.order)?, 0)?;
        let sorted = fused_attention(&qs, &ks, &vs, attn.heads(), &segments)?;
        return sorted.index_select(&idx(&inverse)?, 0);
    }
    let qs = attn.split_heads(&q.index_select(&idx(&gq.order)?, 0)?)?;
    let ks = attn.split_heads(&k.index_select(&idx(&gk.order)?, 0)?)?;
    let vs = attn.split_heads(&v.index_select(&idx(&gk.order)?, 0)?)?;
    let heads = attn.heads();
    let mut parts = Vec::new();
    for c in 0..clusters {
        let nq = gq.len(c);
        if nq == 0 {
            continue;
        }
        let nk = gk.len(c);
        let qc = qs.narrow(1, gq.offsets[c], nq)?;
        if nk == 0 {
            parts.push(Tensor::zeros((heads, nq, d / heads), q.dtype(), dev)?);
            continue;
        }
        let kc = ks.narrow(1, gk.offsets[c], nk)?;
        let vc = vs.narrow(1, gk.offsets[c], nk)?;
        parts.push(attend_chunked(
            &qc,
            &kc,
            &vc,
            nq.div_ceil(MAX_CLUSTER_QUERY_ROWS),
        )?);
    }
    let sorted = attn.merge_heads(&Tensor::cat(&parts, 1)?)?;
    // Back to token order: row order[r] of the output is row r of `sorted`.
    sorted.index_select(&idx(&inverse)?, 0)
}

/// How spherical k-means places its first centers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KmeansInit {
    /// Evenly spaced rows (deterministic, no seed): per-pair clustering at inference.
    Spread,
    /// k-means++ on cosine distance, seeded: the initial centers of training.
    PlusPlus { seed: u64 },
}

/// Unit-length copies of the rows (`d` wide) of all `sets`, one after another.
fn unit_rows(sets: &[&[f32]], d: usize) -> Vec<f32> {
    sets.iter()
        .flat_map(|s| s.chunks_exact(d))
        .flat_map(|r| {
            let norm = r.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            r.iter().map(move |v| v / norm)
        })
        .collect()
}

/// The first `k` centers (rows of `unit`, n x d) by `init`.
fn initial_centers(unit: &[f32], d: usize, k: usize, init: KmeansInit) -> Vec<f32> {
    let n = unit.len() / d;
    let row = |i: usize| &unit[i * d..(i + 1) * d];
    match init {
        KmeansInit::Spread => (0..k)
            .flat_map(|c| row(c * n / k).iter().copied())
            .collect(),
        KmeansInit::PlusPlus { seed } => {
            let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut centers: Vec<f32> = Vec::with_capacity(k * d);
            centers.extend_from_slice(row(rng.gen_range(0..n)));
            let mut best = vec![f32::INFINITY; n];
            for c in 1..k {
                let last = centers[(c - 1) * d..c * d].to_vec();
                for (i, b) in best.iter_mut().enumerate() {
                    *b = b.min((1.0 - dot(row(i), &last)).max(0.0));
                }
                let total: f32 = best.iter().sum();
                let pick = if total > 0.0 {
                    let mut r = rng.gen_range(0.0..total);
                    best.iter()
                        .position(|&b| {
                            r -= b;
                            r <= 0.0
                        })
                        .unwrap_or(n - 1)
                } else {
                    rng.gen_range(0..n)
                };
                centers.extend_from_slice(row(pick));
            }
            centers
        }
    }
}

/// Spherical k-means on the rows (`d` wide) of the union of `sets`, the one k-means of the
/// crate: `min(k, n)` centers placed by `init`, then `iterations` Lloyd steps on the unit rows
/// (assign to the nearest center by cosine, [`nearest`]; a center becomes its members' sum,
/// which cosine assignment does not need normalized). A cluster that loses every member keeps
/// its center. Row-major centers; empty when there are no rows or `k` is 0.
pub fn spherical_kmeans(
    sets: &[&[f32]],
    d: usize,
    k: usize,
    iterations: usize,
    init: KmeansInit,
) -> Result<Vec<f32>> {
    let unit = unit_rows(sets, d);
    let n = unit.len() / d.max(1);
    if n == 0 || k == 0 {
        return Ok(Vec::new());
    }
    let k = k.min(n);
    let mut centers = initial_centers(&unit, d, k, init);
    for _ in 0..iterations {
        let a = nearest(&unit, d, &centers)?;
        let (sum, count) = cluster_sums(&unit, d, &a, k);
        for c in 0..k {
            if count[c] > 0 {
                centers[c * d..(c + 1) * d].copy_from_slice(&sum[c * d..(c + 1) * d]);
            }
        }
    }
    Ok(centers)
}

/// Index of the center (k x d, row-major) of highest cosine similarity for each row of `x`.
pub fn nearest(x: &[f32], d: usize, centers: &[f32]) -> Result<Vec<u32>> {
    nearest_top(x, d, centers, 1)
}

/// The `top` centers of highest cosine similarity for each row of `x`, best first, flattened
/// (row-major, `top` per row; fewer centers than `top` repeat none).
pub fn nearest_top(x: &[f32], d: usize, centers: &[f32], top: usize) -> Result<Vec<u32>> {
    if d == 0
        || centers.is_empty()
        || !x.len().is_multiple_of(d)
        || !centers.len().is_multiple_of(d)
    {
        candle_core::bail!(
            "nearest centers: {} values and {} center values are not rows of {d}",
            x.len(),
            centers.len()
        );
    }
    let k = centers.len() / d;
    let top = top.clamp(1, k);
    let norms: Vec<f32> = centers
        .chunks_exact(d)
        .map(|c| c.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12))
        .collect();
    let dev = Device::Cpu;
    let xt = Tensor::from_slice(x, (x.len() / d, d), &dev)?;
    let ct = Tensor::from_slice(centers, (k, d), &dev)?;
    let sims: Vec<f32> = xt.matmul(&ct.t()?)?.flatten_all()?.to_vec1()?;
    let mut out = Vec::with_capacity(sims.len() / k * top);
    let mut row_best: Vec<(f32, u32)> = Vec::with_capacity(k);
    for row in sims.chunks_exact(k) {
        row_best.clear();
        row_best.extend(
            row.iter()
                .enumerate()
                .map(|(c, &s)| (s / norms[c], c as u32)),
        );
        // Highest first; ties by the lower index.
        row_best.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        out.extend(row_best[..top].iter().map(|&(_, c)| c));
    }
    Ok(out)
}

/// Spherical k-means on the rows of `vectors` (N, d) for training: `clusters` unit centers,
/// seeded k-means++ ([`KmeansInit::PlusPlus`]) then `iterations` Lloyd steps of
/// [`spherical_kmeans`]; with fewer rows than clusters, the centers found are repeated in turn
/// to fill the count. Returns (clusters, d)
/// in `vectors`' dtype.
pub fn kmeans_init(
    vectors: &Tensor,
    clusters: usize,
    iterations: usize,
    seed: u64,
) -> Result<Tensor> {
    let (n, d) = vectors.dims2()?;
    if n == 0 || clusters == 0 {
        candle_core::bail!("k-means needs at least one vector and one cluster");
    }
    let x: Vec<f32> = vectors
        .detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    let mut c = spherical_kmeans(
        &[&x],
        d,
        clusters,
        iterations,
        KmeansInit::PlusPlus { seed },
    )?;
    for r in 0..clusters.saturating_sub(c.len() / d) {
        let from = (r % (c.len() / d)) * d;
        let row = c[from..from + d].to_vec();
        c.extend(row);
    }
    let c = Tensor::from_vec(c, (clusters, d), vectors.device())?;
    ops::l2_normalize_rows(&c)?.to_dtype(vectors.dtype())
}

/// EMA update of the centers (k, d) from `vectors` (N, d) and their assignment:
/// `c = beta c + (1 - beta) mean(unit vectors assigned to c)`; centers with no member are kept.
/// Vectors are unit-normalized first, since assignment is by cosine, so a center moves toward
/// the mean direction of its members.
pub fn ema_update(
    centers: &Tensor,
    vectors: &Tensor,
    assignment: &[u32],
    beta: f64,
) -> Result<Tensor> {
    let (k, d) = centers.dims2()?;
    let dev: Device = centers.device().clone();
    let x: Vec<f32> = ops::l2_normalize_rows(&vectors.detach().to_dtype(DType::F32)?)?
        .flatten_all()?
        .to_vec1()?;
    let mut c: Vec<f32> = centers
        .detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    let (sums, counts) = cluster_sums(&x, d, assignment, k);
    for j in 0..k {
        if counts[j] > 0 {
            let inv = 1.0 / counts[j] as f32;
            for (cv, s) in c[j * d..(j + 1) * d]
                .iter_mut()
                .zip(&sums[j * d..(j + 1) * d])
            {
                *cv = beta as f32 * *cv + (1.0 - beta as f32) * s * inv;
            }
        }
    }
    Tensor::from_vec(c, (k, d), &dev)?.to_dtype(centers.dtype())
}

/// Sum and count of the rows of `x` (row-major, `d` wide) assigned to each of `k` clusters.
pub fn cluster_sums(x: &[f32], d: usize, assignment: &[u32], k: usize) -> (Vec<f32>, Vec<usize>) {
    let mut sums = vec![0f32; k * d];
    let mut counts = vec![0usize; k];
    for (i, &a) in assignment.iter().enumerate() {
        counts[a as usize] += 1;
        for (s, v) in sums[a as usize * d..(a as usize + 1) * d]
            .iter_mut()
            .zip(&x[i * d..(i + 1) * d])
        {
            *s += v;
        }
    }
    (sums, counts)
}

/// Clustering loss of one layer (paper eq. 8, read as the k-means objective over assigned
/// pairs): mean over vectors f of |f/|f| - c/|c||, c the vector's center. The gradient flows
/// into the vectors (and so into the query/key projections); the centers are EMA state.
pub fn clustering_loss(vectors: &Tensor, centers: &Tensor, assignment: &[u32]) -> Result<Tensor> {
    let idx = Tensor::from_slice(assignment, assignment.len(), vectors.device())?;
    let c = ops::l2_normalize_rows(&centers.detach())?.index_select(&idx, 0)?;
    let f = ops::l2_normalize_rows(vectors)?;
    ((f - c)?.sqr()?.sum(1)? + 1e-12)?.sqrt()?.mean_all()
}
