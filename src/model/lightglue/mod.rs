//! LightGlue (Lindenberger, Sarlin and Pollefeys, ICCV 2023) for inference, on the same fused
//! attention kernel as ClusterGNN, and its cluster-accelerated variant.
//!
//! Per layer: self-attention inside each image with rotary positional encoding (a learned
//! Fourier projection of the normalized keypoint gives each 2-d pair of every head its angle),
//! then bidirectional cross-attention (one query/key projection for both images, so
//! `S_ij = <qk0_i, qk1_j>` is shared by the two directions). Each block updates
//! `x <- x + FFN([x | message])` with FFN = Linear, LayerNorm, GELU, Linear.
//!
//! Head (after the last layer run): `sim = <P x0_i, P x1_j> / sqrt(d)` with a final projection
//! P, matchability logits `z = w . x + b`, and the log-assignment
//! `log softmax_row(sim) + log softmax_col(sim) + log sigmoid(z0_i) + log sigmoid(z1_j)`.
//! Matches are the mutual row/column maxima whose probability exceeds the filter threshold.
//!
//! Adaptive parts (both options, as in the original): early stop when the share of confident
//! tokens exceeds `depth_confidence`, and pruning of tokens that are confidently unmatchable
//! (`width_confidence`).
//!
//! Cluster acceleration (the ClusterGNN idea applied to LightGlue): from layer `from_layer` on,
//! self- and/or cross-attention (`blocks`) run inside clusters. Query and key vectors are
//! assigned to the nearest center by cosine similarity (one assignment shared by the heads; a
//! key may join its `key_clusters` best clusters); queries of cluster c attend only to keys of
//! cluster c, through the fused kernel's per-query key ranges after sorting by cluster. In
//! self-attention the centers describe the queries (keys live in another subspace, and centers
//! of the union would put queries and keys in different clusters), so a key joins the queries
//! it is most aligned with; in cross-attention both images' vectors share one space. Centers
//! come from a few spherical k-means iterations on the pair's own vectors, or are fitted once
//! on training photos (`fit_centers`) and stored with the weights.

use std::collections::HashMap;

use candle_core::{Device, Module, Tensor};
use candle_nn::{LayerNorm, Linear};

use super::cluster::{Grouping, KmeansInit, nearest, nearest_top, spherical_kmeans};
use crate::error::{Error, Result};
use crate::kernels::attention::{self as fused, Segment, Shape};
use crate::kernels::lse;
use crate::types::{Features, Matches};
use crate::weights;

mod config;
mod teacher;

pub use config::{CenterSource, ClusterBlocks, ClusterOptions, LightGlueConfig};
pub use teacher::{TeacherTargets, fit_centers};

/// `x -> x W^T + b` followed by LayerNorm, GELU and a second linear layer: the blocks' FFN.
#[derive(Debug, Clone)]
struct Ffn {
    l0: Linear,
    norm: LayerNorm,
    l1: Linear,
}

impl Ffn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.norm.forward(&self.l0.forward(x)?)?;
        // Inference: the vectorized GELU (candle's evaluates erf in f64, one value at a time:
        // 7 % of LightGlue's time by perf at 1024 keypoints); training keeps candle's, which
        // has a backward.
        let h = if crate::model::ops::lean(&h) {
            let mut v = h.flatten_all()?.to_vec1::<f32>()?;
            crate::kernels::gelu_inplace(&mut v);
            Tensor::from_vec(v, h.shape(), h.device())?
        } else {
            h.gelu_erf()?
        };
        Ok(self.l1.forward(&h)?)
    }
}

#[derive(Debug, Clone)]
struct SelfBlock {
    /// Rows reordered at load time to [q | k | v], each (heads x d_head) head-major.
    qkv: Linear,
    out: Linear,
    ffn: Ffn,
}

#[derive(Debug, Clone)]
struct CrossBlock {
    qk: Linear,
    v: Linear,
    out: Linear,
    ffn: Ffn,
}

#[derive(Debug, Clone)]
struct Assignment {
    final_proj: Linear,
    matchability: Linear,
}

#[derive(Debug, Clone)]
struct Layer {
    self_attn: SelfBlock,
    cross_attn: CrossBlock,
    assignment: Assignment,
    /// Token confidence (all layers but the last).
    token: Option<Linear>,
    /// Fitted centers for self- and cross-attention, when the weights have them.
    centers: Option<(Tensor, Tensor)>,
}

/// Per-token rotary angles: (n, d_head / 2).
struct Rotary {
    cos: Vec<f32>,
    sin: Vec<f32>,
    pairs: usize,
}

/// LightGlue with its weights.
#[derive(Debug, Clone)]
pub struct LightGlue {
    pub config: LightGlueConfig,
    /// The weights file's [`weights::Weights::hash`].
    pub weights_hash: String,
    input_proj: Linear,
    /// Fourier projection (d_head / 2, 2).
    wr: Tensor,
    layers: Vec<Layer>,
    /// Each recent image's tokens after the first self-attention, which does not depend on the
    /// partner: an image matched against several others (`match-pairs`, one query against a
    /// database) computes it once.
    first_self: FirstSelfCache,
}

/// The tokens after layer 0's (complete) self-attention of the last [`FIRST_SELF_IMAGES`]
/// images, by a hash of their features; empty when cloned.
#[derive(Default)]
struct FirstSelfCache(std::sync::Mutex<Vec<(String, Tensor)>>);

/// How many images' first-layer tokens are kept (2048 keypoints at d = 256: 2 MB each).
const FIRST_SELF_IMAGES: usize = 16;

impl Clone for FirstSelfCache {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for FirstSelfCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("FirstSelfCache")
    }
}

impl FirstSelfCache {
    /// The tokens of `key`, now the most recent.
    fn get(&self, key: &str) -> Option<Tensor> {
        let mut v = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let at = v.iter().position(|(k, _)| k == key)?;
        let hit = v.remove(at);
        let x = hit.1.clone();
        v.push(hit);
        Some(x)
    }

    /// Keeps `x` for `key`, forgetting the least recent beyond [`FIRST_SELF_IMAGES`].
    fn put(&self, key: String, x: &Tensor) {
        let mut v = self.0.lock().unwrap_or_else(|e| e.into_inner());
        v.retain(|(k, _)| *k != key);
        if v.len() >= FIRST_SELF_IMAGES {
            v.remove(0);
        }
        v.push((key, x.clone()));
    }
}

/// A hash of everything of the features that the network reads ([`crate::io::ContentHasher`]).
fn features_key(f: &Features) -> String {
    let floats = 2 * f.keypoints.len() + f.descriptors.len();
    let mut h = crate::io::ContentHasher::new(24 + 4 * floats);
    h.update(&(f.len() as u64).to_le_bytes());
    h.update(&(f.descriptor_dim as u64).to_le_bytes());
    h.update(&f.image_size.0.to_le_bytes());
    h.update(&f.image_size.1.to_le_bytes());
    let mut bytes = Vec::with_capacity(4096);
    let keypoints = f.keypoints.as_flattened();
    for part in keypoints.chunks(1024).chain(f.descriptors.chunks(1024)) {
        bytes.clear();
        bytes.extend(part.iter().flat_map(|v| v.to_le_bytes()));
        h.update(&bytes);
    }
    h.finish()
}

/// [`weights::tensors_hash`] of a state dict, by name order.
fn tensors_hash(map: &HashMap<String, Tensor>) -> String {
    let mut names: Vec<&String> = map.keys().collect();
    names.sort();
    weights::tensors_hash(names.into_iter().map(|n| (n.as_str(), &map[n])))
}

/// Tokens of one image as the layers see them.
struct Side {
    x: Tensor,
    rot: Rotary,
    /// Original keypoint index of each token (pruning removes tokens).
    index: Vec<usize>,
}

/// What [`LightGlue::run_with`] hands the vectors to: `(layer, block, vectors)`.
type Collect<'a> = &'a mut dyn FnMut(usize, Block, &[f32]);

/// Where the layers ended: the tokens after the last layer that ran, or no tokens left.
enum States {
    Done(Side, Side, usize),
    Empty(usize),
}

impl LightGlue {
    /// Loads converted weights (`clustergnn convert`); the configuration is in the metadata.
    pub fn from_weights(w: &weights::Weights) -> Result<Self> {
        let bad = |msg: String| w.error(msg);
        let (network, config) = w.network()?;
        if network != "lightglue" {
            return Err(bad(format!("these are {network} weights, not LightGlue's")));
        }
        let config: LightGlueConfig = config
            .ok_or_else(|| bad("no LightGlue configuration".into()))
            .and_then(|c| {
                serde_json::from_value(c).map_err(|e| bad(format!("bad config ({e})")))
            })?;
        Self::build(config, &w.tensors, Some(w.hash.clone()))
    }

    /// Builds the network from a state dict named as the original's
    /// (`transformers.<i>.self_attn.Wqkv.weight`, ...; the older `self_attn.<i>.` names too).
    pub fn from_tensors(config: LightGlueConfig, map: &HashMap<String, Tensor>) -> Result<Self> {
        Self::build(config, map, None)
    }

    /// [`LightGlue::from_tensors`], recording `hash` as the weights' (a file's content hash),
    /// or the tensors' own hash when None.
    fn build(
        config: LightGlueConfig,
        map: &HashMap<String, Tensor>,
        hash: Option<String>,
    ) -> Result<Self> {
        let map: HashMap<String, Tensor> = map
            .iter()
            .map(|(k, v)| (canonical_name(k), v.clone()))
            .collect();
        config.validate()?;
        let (d, h) = (config.dim, config.heads);
        let dh = d / h;
        let lin = |name: &str, o: usize, i: usize| -> Result<Linear> {
            Ok(Linear::new(
                weights::get(&map, &format!("{name}.weight"), &[o, i])?,
                Some(weights::get(&map, &format!("{name}.bias"), &[o])?),
            ))
        };
        let ffn = |p: &str| -> Result<Ffn> {
            Ok(Ffn {
                l0: lin(&format!("{p}.ffn.0"), 2 * d, 2 * d)?,
                norm: LayerNorm::new(
                    weights::get(&map, &format!("{p}.ffn.1.weight"), &[2 * d])?,
                    weights::get(&map, &format!("{p}.ffn.1.bias"), &[2 * d])?,
                    1e-5,
                ),
                l1: lin(&format!("{p}.ffn.3"), d, 2 * d)?,
            })
        };
        let perm = Tensor::from_vec(qkv_order(d, h), 3 * d, &Device::Cpu)?;
        let input_proj = if config.input_dim == d && !map.contains_key("input_proj.weight") {
            Linear::new(Tensor::eye(d, candle_core::DType::F32, &Device::Cpu)?, None)
        } else {
            lin("input_proj", d, config.input_dim)?
        };
        let mut layers = Vec::new();
        for i in 0..config.layers {
            let p = format!("transformers.{i}");
            let qkv = lin(&format!("{p}.self_attn.Wqkv"), 3 * d, d)?;
            let qkv = Linear::new(
                qkv.weight().index_select(&perm, 0)?,
                Some(qkv.bias().expect("bias").index_select(&perm, 0)?),
            );
            let centers = match (
                map.get(&format!("centers.{i}.self")),
                map.get(&format!("centers.{i}.cross")),
            ) {
                (Some(s), Some(c)) => Some((s.clone(), c.clone())),
                _ => None,
            };
            layers.push(Layer {
                self_attn: SelfBlock {
                    qkv,
                    out: lin(&format!("{p}.self_attn.out_proj"), d, d)?,
                    ffn: ffn(&format!("{p}.self_attn"))?,
                },
                cross_attn: CrossBlock {
                    qk: lin(&format!("{p}.cross_attn.to_qk"), d, d)?,
                    v: lin(&format!("{p}.cross_attn.to_v"), d, d)?,
                    out: lin(&format!("{p}.cross_attn.to_out"), d, d)?,
                    ffn: ffn(&format!("{p}.cross_attn"))?,
                },
                assignment: Assignment {
                    final_proj: lin(&format!("log_assignment.{i}.final_proj"), d, d)?,
                    matchability: lin(&format!("log_assignment.{i}.matchability"), 1, d)?,
                },
                token: if i + 1 < config.layers {
                    Some(lin(&format!("token_confidence.{i}.token.0"), 1, d)?)
                } else {
                    None
                },
                centers,
            });
        }
        let wr = weights::get(&map, "posenc.Wr.weight", &[dh / 2, 2])?;
        Ok(Self {
            config,
            weights_hash: hash.unwrap_or_else(|| tensors_hash(&map)),
            input_proj,
            wr,
            layers,
            first_self: FirstSelfCache::default(),
        })
    }

    /// The same network with another configuration of its inference options (threshold,
    /// adaptivity, clusters); shape fields must agree.
    pub fn with_options(mut self, config: LightGlueConfig) -> Result<Self> {
        config.validate()?;
        if (config.input_dim, config.dim, config.heads, config.layers)
            != (
                self.config.input_dim,
                self.config.dim,
                self.config.heads,
                self.config.layers,
            )
        {
            return Err(Error::InvalidInput(
                "LightGlue options change the network's shape".into(),
            ));
        }
        if let Some(c) = &config.cluster
            && c.centers == CenterSource::Fitted
            && (c.from_layer..self.config.layers).any(|i| self.layers[i].centers.is_none())
        {
            return Err(Error::InvalidInput(
                "fitted cluster centers requested but the weights have none (fit them with `clustergnn dev fit-centers`)".into(),
            ));
        }
        self.config = config;
        Ok(self)
    }

    /// Matches two images' features (keypoints in pixels of images of the given sizes).
    pub fn match_features(&self, f0: &Features, f1: &Features) -> Result<Matches> {
        Ok(self.run(f0, f1)?.0)
    }

    /// As [`Self::match_features`], also returning the number of layers that ran.
    pub fn run(&self, f0: &Features, f1: &Features) -> Result<(Matches, usize)> {
        self.run_cached(f0, f1, None, true)
    }

    /// As [`Self::run`], handing `collect(layer, block, vectors)` the vectors that cluster
    /// attention assigns ((n x dim) row-major): the rotated queries of each image's
    /// self-attention and the query/key vectors of each image in cross-attention.
    pub fn run_with(
        &self,
        f0: &Features,
        f1: &Features,
        collect: &mut dyn FnMut(usize, Block, &[f32]),
    ) -> Result<(Matches, usize)> {
        self.run_cached(f0, f1, Some(collect), false)
    }

    /// [`Self::run_with`], reusing the first layer's self-attention of an image seen recently
    /// when `cache` (and that layer's self-attention is complete).
    fn run_cached(
        &self,
        f0: &Features,
        f1: &Features,
        collect: Option<Collect>,
        cache: bool,
    ) -> Result<(Matches, usize)> {
        let (n, m) = (f0.len(), f1.len());
        let (s0, s1, last, ran) = match self.run_states(f0, f1, collect, cache)? {
            States::Done(s0, s1, last) => (s0, s1, last, last + 1),
            States::Empty(ran) => return Ok((Matches::empty(n, m), ran)),
        };
        let local = crate::timings::stage("head", || {
            self.layers[last]
                .assignment
                .matches(&s0.x, &s1.x, self.config.filter_threshold)
        })?;
        let mut out = Matches::empty(n, m);
        for (a, mb) in local.matches0.iter().enumerate() {
            if let Some(b) = *mb {
                out.insert(s0.index[a], s1.index[b], local.scores0[a]);
            }
        }
        Ok((out, ran))
    }

    /// Runs the layers (with early stop and pruning as configured) and returns the tokens
    /// after the last layer that ran. Without `collect` the two images' halves of each block
    /// run side by side ([`side_by_side`]); with it one after the other, so that it sees the
    /// vectors in order.
    fn run_states(
        &self,
        f0: &Features,
        f1: &Features,
        mut collect: Option<Collect>,
        cache: bool,
    ) -> Result<States> {
        let parallel = collect.is_none();
        for (f, what) in [(f0, "image 0 features"), (f1, "image 1 features")] {
            f.validate(what)?;
            if f.descriptor_dim != self.config.input_dim {
                return Err(Error::InvalidInput(format!(
                    "{what}: descriptors of size {}, LightGlue expects {}",
                    f.descriptor_dim, self.config.input_dim
                )));
            }
        }
        let (n, m) = (f0.len(), f1.len());
        if n == 0 || m == 0 {
            return Ok(States::Empty(0));
        }
        let (mut s0, mut s1) = crate::timings::stage("encoder", || {
            Ok::<_, Error>((self.side(f0)?, self.side(f1)?))
        })?;
        let c = &self.config;
        let mut last = 0;
        for (i, layer) in self.layers.iter().enumerate() {
            last = i;
            let clusters = c.cluster.as_ref().and_then(|o| o.clusters_at(i));
            let centers = match (&c.cluster, clusters) {
                (Some(o), Some(_)) if o.centers == CenterSource::Fitted => layer.centers.clone(),
                _ => None,
            };
            let kmeans = match &c.cluster {
                Some(ClusterOptions {
                    centers: CenterSource::Kmeans { iterations },
                    ..
                }) => *iterations,
                _ => 0,
            };
            let plan = clusters.map(|k| ClusterPlan {
                clusters: k,
                key_top: c.cluster.as_ref().map_or(1, |o| o.key_clusters),
                centers,
                kmeans,
            });
            let blocks = c.cluster.as_ref().map_or(ClusterBlocks::Both, |o| o.blocks);
            let self_plan = plan.as_ref().filter(|_| blocks != ClusterBlocks::CrossOnly);
            let cross_plan = plan.as_ref().filter(|_| blocks != ClusterBlocks::SelfOnly);
            let mut hook = |b: Block, v: &[f32]| {
                if let Some(c) = collect.as_mut() {
                    c(i, b, v)
                }
            };
            let _layer = crate::timings::Stage::start(&format!("layer {i}"));
            crate::timings::stage("self", || -> Result<()> {
                // Layer 0's complete self-attention depends on the image alone.
                let reuse = cache && i == 0 && self_plan.is_none();
                let one = |s: &mut Side, f: &Features, hook: &mut dyn FnMut(Block, &[f32])| {
                    let key = reuse.then(|| features_key(f));
                    if let Some(x) = key.as_deref().and_then(|k| self.first_self.get(k)) {
                        s.x = x;
                        return Ok(());
                    }
                    s.x = layer
                        .self_attn
                        .forward(&s.x, &s.rot, c.heads, self_plan, hook)?;
                    if let Some(k) = key {
                        self.first_self.put(k, &s.x);
                    }
                    Ok::<_, Error>(())
                };
                if parallel {
                    let (a, b) = side_by_side(
                        true,
                        || one(&mut s0, f0, &mut |_, _| {}),
                        || one(&mut s1, f1, &mut |_, _| {}),
                    );
                    a.and(b)
                } else {
                    one(&mut s0, f0, &mut hook)?;
                    one(&mut s1, f1, &mut hook)
                }
            })?;
            let (x0, x1) = crate::timings::stage("cross", || {
                layer
                    .cross_attn
                    .forward(&s0.x, &s1.x, c.heads, cross_plan, parallel, &mut hook)
            })?;
            s0.x = x0;
            s1.x = x1;
            let _rest = crate::timings::Stage::start("confidence and pruning");
            if i + 1 == self.layers.len() {
                break;
            }
            let token = layer
                .token
                .as_ref()
                .expect("token head below the last layer");
            let conf = |x: &Tensor| -> Result<Vec<f32>> {
                Ok(candle_nn::ops::sigmoid(&token.forward(x)?)?
                    .flatten_all()?
                    .to_vec1()?)
            };
            let threshold = c.confidence_threshold(i);
            let (t0, t1) = if c.depth_confidence > 0.0 {
                let (t0, t1) = (conf(&s0.x)?, conf(&s1.x)?);
                let unconfident = t0.iter().chain(&t1).filter(|&&t| t < threshold).count();
                let ratio = 1.0 - unconfident as f32 / (n + m) as f32;
                if ratio > c.depth_confidence {
                    break;
                }
                (Some(t0), Some(t1))
            } else {
                (None, None)
            };
            if c.width_confidence > 0.0 {
                for (s, t) in [(&mut s0, t0), (&mut s1, t1)] {
                    let z = layer.assignment.matchability(&s.x)?;
                    let keep: Vec<u32> = (0..z.len())
                        .filter(|&k| {
                            z[k] > 1.0 - c.width_confidence
                                || t.as_ref().is_some_and(|t| t[k] <= threshold)
                        })
                        .map(|k| k as u32)
                        .collect();
                    if keep.len() < z.len() {
                        s.prune(&keep)?;
                    }
                }
                if s0.index.is_empty() || s1.index.is_empty() {
                    return Ok(States::Empty(i + 1));
                }
            }
        }
        Ok(States::Done(s0, s1, last))
    }

    fn side(&self, f: &Features) -> Result<Side> {
        let dev = Device::Cpu;
        let desc = Tensor::from_slice(&f.descriptors, (f.len(), f.descriptor_dim), &dev)?;
        let x = self.input_proj.forward(&desc)?;
        let kn = normalized_keypoints(f);
        let proj: Vec<f32> = Tensor::from_vec(kn, (f.len(), 2), &dev)?
            .matmul(&self.wr.t()?)?
            .flatten_all()?
            .to_vec1()?;
        Ok(Side {
            x,
            rot: Rotary {
                cos: proj.iter().map(|a| a.cos()).collect(),
                sin: proj.iter().map(|a| a.sin()).collect(),
                pairs: self.wr.dim(0)?,
            },
            index: (0..f.len()).collect(),
        })
    }
}

impl Side {
    fn prune(&mut self, keep: &[u32]) -> Result<()> {
        let idx = Tensor::from_slice(keep, keep.len(), self.x.device())?;
        self.x = self.x.index_select(&idx, 0)?;
        let p = self.rot.pairs;
        let pick = |v: &[f32]| -> Vec<f32> {
            keep.iter()
                .flat_map(|&k| v[k as usize * p..(k as usize + 1) * p].iter().copied())
                .collect()
        };
        self.rot.cos = pick(&self.rot.cos);
        self.rot.sin = pick(&self.rot.sin);
        self.index = keep.iter().map(|&k| self.index[k as usize]).collect();
        Ok(())
    }
}

/// The attention blocks of a layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Block {
    SelfAttention,
    CrossAttention,
}

/// How one layer's attention is restricted.
struct ClusterPlan {
    clusters: usize,
    key_top: usize,
    /// Fitted centers (self, cross); else k-means on the pair's vectors.
    centers: Option<(Tensor, Tensor)>,
    kmeans: usize,
}

impl SelfBlock {
    fn forward(
        &self,
        x: &Tensor,
        rot: &Rotary,
        heads: usize,
        plan: Option<&ClusterPlan>,
        collect: &mut dyn FnMut(Block, &[f32]),
    ) -> Result<Tensor> {
        let (n, d) = x.dims2()?;
        let qkv = self.qkv.forward(x)?;
        let mut q = qkv
            .narrow(1, 0, d)?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let mut k = qkv
            .narrow(1, d, d)?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let v = qkv
            .narrow(1, 2 * d, d)?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        rotate(&mut q, rot, heads, d);
        rotate(&mut k, rot, heads, d);
        collect(Block::SelfAttention, &q);
        let context = match plan {
            None => fused::attention(
                &q,
                &k,
                &v,
                Shape {
                    nq: n,
                    nk: n,
                    heads,
                    dh: d / heads,
                },
                &[whole(n, n)],
            ),
            Some(p) => {
                let centers = match &p.centers {
                    Some((s, _)) => s.flatten_all()?.to_vec1()?,
                    // Centers of the queries: a key joins the cluster whose center it has
                    // the largest cosine with, i.e. the queries that attend to it most. (Keys
                    // live in another subspace; centers of the union would separate queries
                    // from keys.)
                    None => kmeans_centers(&[&q], d, p.clusters, p.kmeans)?,
                };
                clustered(&q, &k, &v, n, heads, d, &centers, p.key_top)?
            }
        };
        let message = self
            .out
            .forward(&Tensor::from_vec(context, (n, d), x.device())?)?;
        Ok((x + self.ffn.forward(&Tensor::cat(&[x, &message], 1)?)?)?)
    }
}

/// `(a(), b())`, on both workers at once ([`crate::timings::join`]) when `parallel`: the two
/// images' halves of a block, whose small serial steps (copies, the rotary encoding, layer
/// norms) would otherwise leave a core idle. Each half's own kernels are parallel too.
fn side_by_side<A, B, RA, RB>(parallel: bool, a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA + Send,
    B: FnOnce() -> RB + Send,
    RA: Send,
    RB: Send,
{
    match parallel {
        true => crate::timings::join(a, b),
        false => (a(), b()),
    }
}

impl CrossBlock {
    fn forward(
        &self,
        x0: &Tensor,
        x1: &Tensor,
        heads: usize,
        plan: Option<&ClusterPlan>,
        parallel: bool,
        collect: &mut dyn FnMut(Block, &[f32]),
    ) -> Result<(Tensor, Tensor)> {
        let (n, d) = x0.dims2()?;
        let m = x1.dim(0)?;
        let vec = |t: Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_vec1::<f32>()?) };
        let project = |x: &Tensor| -> Result<(Vec<f32>, Vec<f32>)> {
            Ok((vec(self.qk.forward(x)?)?, vec(self.v.forward(x)?)?))
        };
        let (p0, p1) = side_by_side(parallel, || project(x0), || project(x1));
        let ((qk0, v0), (qk1, v1)) = (p0?, p1?);
        collect(Block::CrossAttention, &qk0);
        collect(Block::CrossAttention, &qk1);
        let dh = d / heads;
        let (m0, m1) = match plan {
            None => {
                let attend = |q: &[f32], k: &[f32], v: &[f32], nq: usize, nk: usize| {
                    let shape = Shape { nq, nk, heads, dh };
                    Ok::<_, Error>(fused::attention(q, k, v, shape, &[whole(nq, nk)]))
                };
                side_by_side(
                    parallel,
                    || attend(&qk0, &qk1, &v1, n, m),
                    || attend(&qk1, &qk0, &v0, m, n),
                )
            }
            Some(p) => {
                let centers = match &p.centers {
                    Some((_, c)) => c.flatten_all()?.to_vec1()?,
                    None => kmeans_centers(&[&qk0, &qk1], d, p.clusters, p.kmeans)?,
                };
                side_by_side(
                    parallel,
                    || clustered(&qk0, &qk1, &v1, n, heads, d, &centers, p.key_top),
                    || clustered(&qk1, &qk0, &v0, m, heads, d, &centers, p.key_top),
                )
            }
        };
        let update = |x: &Tensor, message: Result<Vec<f32>>| -> Result<Tensor> {
            let message =
                self.out
                    .forward(&Tensor::from_vec(message?, (x.dim(0)?, d), x.device())?)?;
            Ok((x + self.ffn.forward(&Tensor::cat(&[x, &message], 1)?)?)?)
        };
        let (y0, y1) = side_by_side(parallel, || update(x0, m0), || update(x1, m1));
        Ok((y0?, y1?))
    }
}

impl Assignment {
    fn matchability(&self, x: &Tensor) -> Result<Vec<f32>> {
        Ok(candle_nn::ops::sigmoid(&self.matchability.forward(x)?)?
            .flatten_all()?
            .to_vec1()?)
    }

    /// The (n x m) log dual-softmax `log softmax_row(sim) + log softmax_col(sim)` (row-major)
    /// and the matchability logits of both images; the log-assignment adds
    /// `log sigmoid(z0_i) + log sigmoid(z1_j)`.
    fn log_assignment(&self, x0: &Tensor, x1: &Tensor) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let (n, d) = x0.dims2()?;
        let m = x1.dim(0)?;
        let scale = (d as f64).powf(-0.25);
        let md0 = (self.final_proj.forward(x0)? * scale)?;
        let md1 = (self.final_proj.forward(x1)? * scale)?;
        let mut sim: Vec<f32> = md0.matmul(&md1.t()?)?.flatten_all()?.to_vec1()?;
        let z = |t: &Tensor| -> Result<Vec<f32>> {
            Ok(self.matchability.forward(t)?.flatten_all()?.to_vec1()?)
        };
        let rl = lse::row_lse(&sim, n, m, &vec![0.0; m]);
        let cl = lse::col_lse(&sim, n, m, &vec![0.0; n]);
        for (i, row) in sim.chunks_exact_mut(m.max(1)).enumerate().take(n) {
            for (j, s) in row.iter_mut().enumerate() {
                *s = 2.0 * *s - rl[i] - cl[j];
            }
        }
        Ok((sim, z(x0)?, z(x1)?))
    }

    /// Mutual best matches of the log-assignment whose probability exceeds `threshold`. The
    /// full (n x m) matrix is built.
    fn matches(&self, x0: &Tensor, x1: &Tensor, threshold: f32) -> Result<Matches> {
        let n = x0.dim(0)?;
        let m = x1.dim(0)?;
        let (la, z0, z1) = self.log_assignment(x0, x1)?;
        let c0: Vec<f32> = z0.iter().map(|&z| log_sigmoid(z)).collect();
        let c1: Vec<f32> = z1.iter().map(|&z| log_sigmoid(z)).collect();
        let score = |i: usize, j: usize| la[i * m + j] + c0[i] + c1[j];
        let mut best0 = vec![(f32::NEG_INFINITY, 0usize); n];
        let mut best1 = vec![(f32::NEG_INFINITY, 0usize); m];
        for (i, b0) in best0.iter_mut().enumerate() {
            for (j, b1) in best1.iter_mut().enumerate() {
                let s = score(i, j);
                // First maximum wins, as torch's max.
                if s > b0.0 {
                    *b0 = (s, j);
                }
                if s > b1.0 {
                    *b1 = (s, i);
                }
            }
        }
        let mut out = Matches::empty(n, m);
        for (i, &(s, j)) in best0.iter().enumerate() {
            if best1[j].1 == i {
                let p = s.exp();
                if p > threshold {
                    out.insert(i, j, p);
                }
            }
        }
        Ok(out)
    }
}

pub(crate) fn log_sigmoid(z: f32) -> f32 {
    // log(1 / (1 + e^-z)), stable for both signs.
    if z >= 0.0 {
        -(-z).exp().ln_1p()
    } else {
        z - z.exp().ln_1p()
    }
}

/// One segment: every query attends to every key.
pub(crate) fn whole(nq: usize, nk: usize) -> Segment {
    Segment {
        q_start: 0,
        q_len: nq,
        k_start: 0,
        k_len: nk,
    }
}

/// Rotary encoding in place on (n, heads x d_head) rows: pair (2i, 2i+1) of every head is
/// rotated by the token's angle i.
fn rotate(x: &mut [f32], rot: &Rotary, heads: usize, d: usize) {
    let dh = d / heads;
    let p = rot.pairs;
    for (t, row) in x.chunks_exact_mut(d).enumerate() {
        let (cos, sin) = (&rot.cos[t * p..(t + 1) * p], &rot.sin[t * p..(t + 1) * p]);
        for h in 0..heads {
            let hr = &mut row[h * dh..(h + 1) * dh];
            for i in 0..p {
                let (a, b) = (hr[2 * i], hr[2 * i + 1]);
                hr[2 * i] = a * cos[i] - b * sin[i];
                hr[2 * i + 1] = b * cos[i] + a * sin[i];
            }
        }
    }
}

/// Spherical k-means from evenly spaced rows (deterministic): per-pair centers.
fn kmeans_centers(sets: &[&[f32]], d: usize, k: usize, iterations: usize) -> Result<Vec<f32>> {
    Ok(spherical_kmeans(
        sets,
        d,
        k,
        iterations,
        KmeansInit::Spread,
    )?)
}

/// Attention of queries (nq x d) on keys and values (nk x d) restricted to clusters: both are
/// assigned to `centers`, sorted by cluster, and each cluster's queries attend only to that
/// cluster's keys (a cluster with queries but no keys sends zero).
#[allow(clippy::too_many_arguments)]
fn clustered(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    nq: usize,
    heads: usize,
    d: usize,
    centers: &[f32],
    key_top: usize,
) -> Result<Vec<f32>> {
    let clusters = centers.len() / d;
    if clusters == 0 || q.is_empty() || k.is_empty() {
        return Ok(vec![0.0; nq * d]);
    }
    let gq = Grouping::new(&nearest(q, d, centers)?, clusters);
    // Each key joins its `key_top` best clusters: entry e of the assignment is key e / top.
    let top = key_top.clamp(1, clusters.max(1));
    let gk = Grouping::new(&nearest_top(k, d, centers, top)?, clusters);
    let key_order: Vec<u32> = gk.order.iter().map(|&e| e / top as u32).collect();
    let gather = |x: &[f32], order: &[u32]| -> Vec<f32> {
        order
            .iter()
            .flat_map(|&t| x[t as usize * d..(t as usize + 1) * d].iter().copied())
            .collect()
    };
    let (qs, ks, vs) = (
        gather(q, &gq.order),
        gather(k, &key_order),
        gather(v, &key_order),
    );
    let segments = gq.segments(&gk);
    let nk = key_order.len();
    let sorted = fused::attention(
        &qs,
        &ks,
        &vs,
        Shape {
            nq,
            nk,
            heads,
            dh: d / heads,
        },
        &segments,
    );
    let mut out = vec![0f32; nq * d];
    for (r, &t) in gq.order.iter().enumerate() {
        out[t as usize * d..(t as usize + 1) * d].copy_from_slice(&sorted[r * d..(r + 1) * d]);
    }
    Ok(out)
}

/// Keypoints as LightGlue sees them, (n x 2) row-major: centered on the image and divided by
/// half its longer side.
pub(crate) fn normalized_keypoints(f: &Features) -> Vec<f32> {
    let (w, h) = (f.image_size.0 as f32, f.image_size.1 as f32);
    let s = w.max(h) / 2.0;
    f.keypoints
        .iter()
        .flat_map(|k| [(k[0] - w / 2.0) / s, (k[1] - h / 2.0) / s])
        .collect()
}

/// The rows of the original `Wqkv` in the order [q | k | v] (each heads x d_head, head-major):
/// the original splits its output as (heads, d_head, 3), so row `h*3dh + 3j + c` is component
/// c (q, k, v) of dimension j of head h.
pub(crate) fn qkv_order(d: usize, heads: usize) -> Vec<u32> {
    let dh = d / heads;
    (0..3)
        .flat_map(|c| {
            (0..heads).flat_map(move |hh| (0..dh).map(move |j| (hh * 3 * dh + 3 * j + c) as u32))
        })
        .collect()
}

/// `self_attn.<i>.` and `cross_attn.<i>.` (older checkpoints) as `transformers.<i>.…`.
pub(crate) fn canonical_name(k: &str) -> String {
    for block in ["self_attn", "cross_attn"] {
        if let Some(rest) = k.strip_prefix(&format!("{block}."))
            && let Some((i, tail)) = rest.split_once('.')
            && i.parse::<usize>().is_ok()
        {
            return format!("transformers.{i}.{block}.{tail}");
        }
    }
    k.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` keypoints in a 640 x 480 image with unit descriptors; a view of `base` has its
    /// keypoints moved by under a pixel and its descriptors perturbed, so the two match.
    fn features(n: usize, seed: u64, base: Option<&Features>) -> Features {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let dim = 128;
        let mut f = base.cloned().unwrap_or_else(|| Features {
            keypoints: (0..n)
                .map(|_| [rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)])
                .collect(),
            scores: vec![1.0; n],
            descriptors: (0..n * dim).map(|_| rng.gen_range(-1.0..1.0)).collect(),
            descriptor_dim: dim,
            image_size: (640, 480),
        });
        if base.is_some() {
            f.keypoints
                .iter_mut()
                .flatten()
                .for_each(|v| *v += rng.gen_range(-0.5..0.5));
            f.descriptors
                .iter_mut()
                .for_each(|v| *v += rng.gen_range(-0.2..0.2));
        }
        for d in f.descriptors.chunks_exact_mut(dim) {
            let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt();
            d.iter_mut().for_each(|v| *v /= norm);
        }
        f
    }

    #[test]
    fn an_image_matched_again_reuses_its_first_self_attention_with_the_same_results() {
        let path = crate::pretrained::shipped_path("clustergnn-aliked.safetensors").unwrap();
        let net = LightGlue::from_weights(&crate::weights::open(&path).unwrap()).unwrap();
        let a = features(300, 1, None);
        let (b, c) = (features(0, 2, Some(&a)), features(0, 3, Some(&a)));
        let cached = |net: &LightGlue| net.first_self.0.lock().unwrap().len();
        let ab = net.run(&a, &b).unwrap();
        assert!(ab.0.len() > 100, "{} matches", ab.0.len());
        assert_eq!(cached(&net), 2);
        // `a` from the cache, then both; a clone starts with an empty cache.
        let ac = net.run(&a, &c).unwrap();
        assert_eq!(cached(&net), 3);
        let ca = net.run(&c, &a).unwrap();
        assert_eq!(cached(&net), 3);
        assert_eq!(ac, net.clone().run(&a, &c).unwrap());
        assert_eq!(ca, net.clone().run(&c, &a).unwrap());
        // The uncached path, with the two images' halves of each block one after the other
        // (`run_with`; `run` runs them side by side), gives the same; the cache stays bounded.
        assert_eq!(ab, net.run_with(&a, &b, &mut |_, _, _| {}).unwrap());
        for seed in 0..FIRST_SELF_IMAGES as u64 + 3 {
            net.run(&features(40, 100 + seed, None), &a).unwrap();
        }
        assert_eq!(cached(&net), FIRST_SELF_IMAGES);
    }

    #[test]
    fn hostile_configurations_are_refused_before_any_allocation() {
        let empty = HashMap::new();
        let mut c = LightGlueConfig::disk();
        c.heads = 0;
        let e = LightGlue::from_tensors(c, &empty)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("heads 0"), "{e}");
        let mut c = LightGlueConfig::disk();
        c.dim = 1 << 40;
        assert!(LightGlue::from_tensors(c, &empty).is_err());
        let mut c = LightGlueConfig::disk();
        c.cluster = Some(ClusterOptions {
            clusters: vec![],
            ..ClusterOptions::paper(3, 9, CenterSource::Fitted)
        });
        assert!(
            c.validate()
                .err()
                .unwrap()
                .to_string()
                .contains("cluster counts")
        );
        let mut c = LightGlueConfig::disk();
        c.filter_threshold = f32::NAN;
        assert!(c.validate().is_err());
        assert!(LightGlueConfig::disk().validate().is_ok());
        let mut c = LightGlueConfig::disk();
        c.cluster = Some(ClusterOptions::paper(
            3,
            9,
            CenterSource::Kmeans { iterations: 5 },
        ));
        assert!(c.validate().is_ok());
    }

    #[test]
    fn rotary_rotates_pairs_by_their_angle() {
        let rot = Rotary {
            cos: vec![0.0, 1.0],
            sin: vec![1.0, 0.0],
            pairs: 2,
        };
        // One token, one head of 4 dims: pair 0 rotated by 90 degrees, pair 1 unchanged.
        let mut x = vec![1.0, 2.0, 3.0, 4.0];
        rotate(&mut x, &rot, 1, 4);
        assert_eq!(x, vec![-2.0, 1.0, 3.0, 4.0]);
    }

    #[test]
    fn one_cluster_equals_complete_attention() {
        let (nq, nk, heads, d) = (37, 23, 2, 8);
        let r = |n: usize, s: f32| -> Vec<f32> {
            (0..n * d).map(|i| (i as f32 * s).sin() * 1.3).collect()
        };
        let (q, k, v) = (r(nq, 0.37), r(nk, 0.71), r(nk, 1.13));
        let full = fused::attention(
            &q,
            &k,
            &v,
            Shape {
                nq,
                nk,
                heads,
                dh: d / heads,
            },
            &[whole(nq, nk)],
        );
        let centers = vec![1.0; d];
        let one = clustered(&q, &k, &v, nq, heads, d, &centers, 1).unwrap();
        for (a, b) in full.iter().zip(&one) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        // Two opposite centers split the tokens: the result differs from complete attention.
        let mut two = vec![1.0; d];
        two.extend(vec![-1.0; d]);
        let split = clustered(&q, &k, &v, nq, heads, d, &two, 1).unwrap();
        // Keys in both clusters: every query meets every key again.
        let both = clustered(&q, &k, &v, nq, heads, d, &two, 2).unwrap();
        for (a, b) in full.iter().zip(&both) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        assert!(full.iter().zip(&split).any(|(a, b)| (a - b).abs() > 1e-3));
    }

    #[test]
    fn kmeans_separates_two_groups() {
        let d = 4;
        let mut x = Vec::new();
        for i in 0..20 {
            let e = (i as f32) * 0.01;
            if i % 2 == 0 {
                x.extend([1.0, e, 0.0, 0.0]);
            } else {
                x.extend([0.0, 0.0, 1.0, e]);
            }
        }
        let c = kmeans_centers(&[&x], d, 2, 3).unwrap();
        let a = nearest(&x, d, &c).unwrap();
        for i in 0..20 {
            assert_eq!(a[i] == a[0], i % 2 == 0);
        }
    }

    #[test]
    fn paper_cluster_schedule_grows() {
        let o = ClusterOptions::paper(3, 9, CenterSource::Fitted);
        assert_eq!(o.clusters, vec![16, 16, 32, 32, 64, 128]);
        assert_eq!(o.clusters_at(2), None);
        assert_eq!(o.clusters_at(3), Some(16));
        assert_eq!(o.clusters_at(8), Some(128));
        let o = ClusterOptions::paper(1, 9, CenterSource::Fitted);
        assert_eq!(o.clusters, vec![16, 16, 32, 32, 64, 64, 128, 128]);
    }

    #[test]
    fn old_names_are_renamed() {
        assert_eq!(
            canonical_name("self_attn.3.Wqkv.weight"),
            "transformers.3.self_attn.Wqkv.weight"
        );
        assert_eq!(canonical_name("posenc.Wr.weight"), "posenc.Wr.weight");
    }
}
