//! The student of `clustergnn-disk`: LightGlue's network as a differentiable candle graph, with
//! cluster attention (the paper's section 3.3.2) in self- and cross-attention from
//! `ClusterOptions::from_layer` on, initialized from pretrained LightGlue weights.
//!
//! The forward is the inference network of `model::lightglue` written with tensors, so that
//! gradients flow: rotary encoding as `x * C + swap(x) * S`, attention through the fused
//! kernel's autograd node (per-cluster key ranges after sorting by cluster), FFN = Linear,
//! LayerNorm, GELU, Linear. The Fourier projection of the positional encoding is kept fixed.
//! Every layer yields its log dual-softmax and matchability logits (LightGlue supervises every
//! layer), and the token-confidence logits of its (detached) tokens.
//!
//! Cluster centers are state, not parameters (cosine assignment, k-means initialization, EMA
//! updates by the trainer). In self-attention the centers describe the queries; a key joins
//! the clusters of the queries it is most aligned with (`key_clusters` best), as at inference.
//! The trained weights are written in the layout of converted LightGlue weights plus
//! `centers.<layer>.self|cross`, so [`LightGlue::from_tensors`] runs them with fitted centers.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::Linear;

use crate::error::{Error, Result};
use crate::model::cluster::{Grouping, nearest, nearest_top};
use crate::model::lightglue::{
    Block, CenterSource, ClusterBlocks, LightGlue, LightGlueConfig, canonical_name,
    normalized_keypoints, qkv_order, whole,
};
use crate::model::{attention::fused_attention, dense, ops};
use crate::types::Features;

/// One trainable linear layer: the var names of its weight and bias.
#[derive(Debug, Clone)]
struct Lin {
    linear: Linear,
}

impl Lin {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        dense::linear(&self.linear, x)
    }
}

#[derive(Debug, Clone)]
struct Ffn {
    l0: Lin,
    gain: Tensor,
    bias: Tensor,
    l1: Lin,
}

impl Ffn {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = ops::layer_norm(&self.l0.forward(x)?, &self.gain, &self.bias)?.gelu_erf()?;
        self.l1.forward(&h)
    }
}

#[derive(Debug, Clone)]
struct StudentLayer {
    qkv: Lin,
    self_out: Lin,
    self_ffn: Ffn,
    qk: Lin,
    v: Lin,
    cross_out: Lin,
    cross_ffn: Ffn,
    final_proj: Lin,
    matchability: Lin,
    token: Option<Lin>,
}

/// The per-layer outputs the losses read.
#[derive(Debug, Clone)]
pub struct LayerOutput {
    /// `log softmax_row(sim) + log softmax_col(sim)`, (n, m).
    pub dual: Tensor,
    /// Matchability logits (n, 1) and (m, 1).
    pub z0: Tensor,
    pub z1: Tensor,
    /// Token-confidence logits of the layer's detached tokens, (n, 1) and (m, 1); none after
    /// the last layer.
    pub conf: Option<(Tensor, Tensor)>,
}

/// The vectors one cluster-attention call assigned, for the clustering loss and the EMA.
#[derive(Debug, Clone)]
pub struct ClusterTrace {
    pub layer: usize,
    pub block: Block,
    /// (N, d) vectors (tracked) and the index of the center each was assigned to.
    pub vectors: Tensor,
    pub assignment: Vec<u32>,
    /// Whether the EMA follows these vectors (self-attention: queries only).
    pub ema: bool,
}

/// A forward pass.
#[derive(Debug, Clone)]
pub struct StudentOutput {
    pub layers: Vec<LayerOutput>,
    pub traces: Vec<ClusterTrace>,
}

/// The trainable network.
#[derive(Debug, Clone)]
pub struct Student {
    pub config: LightGlueConfig,
    /// Trainable variables under their names in the weights file (`Wqkv` rows in [q|k|v]
    /// order; [`Student::tensors`] restores the original order).
    vars: Vec<(String, Var)>,
    /// Fixed tensors (the Fourier projection).
    fixed: Vec<(String, Tensor)>,
    input_proj: Lin,
    wr: Tensor,
    layers: Vec<StudentLayer>,
    /// Centers (self, cross) of each layer with cluster attention.
    pub centers: HashMap<usize, (Tensor, Tensor)>,
}

impl Student {
    /// The student from a LightGlue state dict (names as in converted weights): every weight
    /// but the positional encoding's becomes a variable. `config.cluster` must be set.
    pub fn from_tensors(config: LightGlueConfig, map: &HashMap<String, Tensor>) -> Result<Self> {
        let Some(cluster) = &config.cluster else {
            return Err(Error::InvalidInput(
                "a student needs cluster options (the layers that run cluster attention)".into(),
            ));
        };
        if cluster.clusters.is_empty() || cluster.clusters.contains(&0) {
            return Err(Error::InvalidInput(
                "cluster counts must be positive".into(),
            ));
        }
        if cluster.from_layer >= config.layers {
            return Err(Error::InvalidInput(format!(
                "cluster attention from layer {} of {}: no layer would cluster",
                cluster.from_layer, config.layers
            )));
        }
        // Shapes, names and the permutation are checked by the inference loader.
        LightGlue::from_tensors(config.clone(), map)?;
        let map: HashMap<String, Tensor> = map
            .iter()
            .map(|(k, v)| (canonical_name(k), v.to_dtype(DType::F32)))
            .map(|(k, v)| v.map(|v| (k, v)))
            .collect::<candle_core::Result<_>>()?;
        let (d, h) = (config.dim, config.heads);
        let perm = Tensor::from_vec(qkv_order(d, h), 3 * d, &Device::Cpu)?;
        let vars = std::cell::RefCell::new(Vec::<(String, Var)>::new());
        let var = |name: String, t: Tensor| -> Result<Tensor> {
            let v = Var::from_tensor(&t.contiguous()?)?;
            let out = v.as_tensor().clone();
            vars.borrow_mut().push((name, v));
            Ok(out)
        };
        let lin = |name: &str, permute: bool| -> Result<Lin> {
            let mut w = map[&format!("{name}.weight")].clone();
            let mut b = map[&format!("{name}.bias")].clone();
            if permute {
                w = w.index_select(&perm, 0)?;
                b = b.index_select(&perm, 0)?;
            }
            let w = var(format!("{name}.weight"), w)?;
            let b = var(format!("{name}.bias"), b)?;
            Ok(Lin {
                linear: Linear::new(w, Some(b)),
            })
        };
        let input_proj = if map.contains_key("input_proj.weight") {
            lin("input_proj", false)?
        } else {
            Lin {
                linear: Linear::new(Tensor::eye(d, DType::F32, &Device::Cpu)?, None),
            }
        };
        let mut layers = Vec::new();
        for i in 0..config.layers {
            let p = format!("transformers.{i}");
            let qkv = lin(&format!("{p}.self_attn.Wqkv"), true)?;
            let self_out = lin(&format!("{p}.self_attn.out_proj"), false)?;
            let self_l0 = lin(&format!("{p}.self_attn.ffn.0"), false)?;
            let self_l1 = lin(&format!("{p}.self_attn.ffn.3"), false)?;
            let qk = lin(&format!("{p}.cross_attn.to_qk"), false)?;
            let v = lin(&format!("{p}.cross_attn.to_v"), false)?;
            let cross_out = lin(&format!("{p}.cross_attn.to_out"), false)?;
            let cross_l0 = lin(&format!("{p}.cross_attn.ffn.0"), false)?;
            let cross_l1 = lin(&format!("{p}.cross_attn.ffn.3"), false)?;
            let final_proj = lin(&format!("log_assignment.{i}.final_proj"), false)?;
            let matchability = lin(&format!("log_assignment.{i}.matchability"), false)?;
            let token = if i + 1 < config.layers {
                Some(lin(&format!("token_confidence.{i}.token.0"), false)?)
            } else {
                None
            };
            let norm = |block: &str| -> Result<(Tensor, Tensor)> {
                let g = format!("{p}.{block}.ffn.1.weight");
                let b = format!("{p}.{block}.ffn.1.bias");
                Ok((
                    var(g.clone(), map[&g].clone())?,
                    var(b.clone(), map[&b].clone())?,
                ))
            };
            let (sg, sb) = norm("self_attn")?;
            let (cg, cb) = norm("cross_attn")?;
            layers.push(StudentLayer {
                qkv,
                self_out,
                self_ffn: Ffn {
                    l0: self_l0,
                    gain: sg,
                    bias: sb,
                    l1: self_l1,
                },
                qk,
                v,
                cross_out,
                cross_ffn: Ffn {
                    l0: cross_l0,
                    gain: cg,
                    bias: cb,
                    l1: cross_l1,
                },
                final_proj,
                matchability,
                token,
            });
        }
        let wr = map["posenc.Wr.weight"].clone();
        let mut centers = HashMap::new();
        for i in 0..config.layers {
            if let (Some(s), Some(c)) = (
                map.get(&format!("centers.{i}.self")),
                map.get(&format!("centers.{i}.cross")),
            ) {
                centers.insert(i, (s.clone(), c.clone()));
            }
        }
        Ok(Self {
            config,
            vars: vars.into_inner(),
            fixed: vec![("posenc.Wr.weight".into(), wr.clone())],
            input_proj,
            wr,
            layers,
            centers,
        })
    }

    /// The trainable variables with their names.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// Whether every cluster layer has centers.
    pub fn has_centers(&self) -> bool {
        self.cluster_layers().all(|i| self.centers.contains_key(&i))
    }

    /// The layers that run cluster attention.
    pub fn cluster_layers(&self) -> impl Iterator<Item = usize> + '_ {
        let from = self
            .config
            .cluster
            .as_ref()
            .map_or(usize::MAX, |c| c.from_layer);
        (0..self.config.layers).filter(move |&i| i >= from)
    }

    /// The weights in the layout of converted LightGlue weights (the original `Wqkv` row
    /// order), with the centers; detached.
    pub fn tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let (d, h) = (self.config.dim, self.config.heads);
        let order = qkv_order(d, h);
        let mut inverse = vec![0u32; order.len()];
        for (new, &old) in order.iter().enumerate() {
            inverse[old as usize] = new as u32;
        }
        let inverse = Tensor::from_vec(inverse, 3 * d, &Device::Cpu)?;
        let mut out = Vec::new();
        for (name, v) in &self.vars {
            let t = v.as_tensor().detach();
            let t = if name.contains(".self_attn.Wqkv.") {
                t.index_select(&inverse, 0)?
            } else {
                t
            };
            out.push((name.clone(), t));
        }
        out.extend(self.fixed.iter().cloned());
        let mut keys: Vec<&usize> = self.centers.keys().collect();
        keys.sort();
        for &i in keys {
            let (s, c) = &self.centers[&i];
            out.push((format!("centers.{i}.self"), s.clone()));
            out.push((format!("centers.{i}.cross"), c.clone()));
        }
        Ok(out)
    }

    /// The student as an inference network with fitted centers (its options as configured).
    pub fn to_lightglue(&self) -> Result<LightGlue> {
        let map: HashMap<String, Tensor> = self.tensors()?.into_iter().collect();
        let mut config = self.config.clone();
        if let Some(c) = &mut config.cluster {
            c.centers = CenterSource::Fitted;
        }
        LightGlue::from_tensors(config, &map)
    }

    /// The student's weights as a dense inference network (complete attention, every layer and
    /// token): its own teacher graph.
    pub fn to_lightglue_dense(&self) -> Result<LightGlue> {
        let map: HashMap<String, Tensor> = self.tensors()?.into_iter().collect();
        let mut config = self.config.clone().dense();
        config.cluster = None;
        LightGlue::from_tensors(config, &map)
    }

    /// The forward pass on two images' features, every layer, every token. With `clusters`
    /// false, every layer runs complete attention (the teacher's graph with these weights).
    pub fn forward(&self, f0: &Features, f1: &Features, clusters: bool) -> Result<StudentOutput> {
        let c = &self.config;
        for (f, what) in [(f0, "image 0 features"), (f1, "image 1 features")] {
            f.validate(what)?;
            if f.descriptor_dim != c.input_dim || f.is_empty() {
                return Err(Error::InvalidInput(format!(
                    "{what}: {} descriptors of size {}; the student takes at least one of size {}",
                    f.len(),
                    f.descriptor_dim,
                    c.input_dim
                )));
            }
        }
        let (mut x0, r0) = self.side(f0)?;
        let (mut x1, r1) = self.side(f1)?;
        let options = c.cluster.as_ref().expect("checked at construction");
        let mut layers = Vec::with_capacity(c.layers);
        let mut traces = Vec::new();
        for (i, l) in self.layers.iter().enumerate() {
            let centers = if clusters && options.clusters_at(i).is_some() {
                Some(self.centers.get(&i).ok_or_else(|| {
                    Error::InvalidInput(format!("no cluster centers for layer {i}"))
                })?)
            } else {
                None
            };
            let self_c = centers
                .filter(|_| options.blocks != ClusterBlocks::CrossOnly)
                .map(|(s, _)| s);
            let cross_c = centers
                .filter(|_| options.blocks != ClusterBlocks::SelfOnly)
                .map(|(_, c)| c);
            let top = options.key_clusters;
            x0 = self.self_block(l, &x0, &r0, self_c, top, i, &mut traces)?;
            x1 = self.self_block(l, &x1, &r1, self_c, top, i, &mut traces)?;
            (x0, x1) = self.cross_block(l, &x0, &x1, cross_c, top, i, &mut traces)?;
            let scale = (c.dim as f64).powf(-0.25);
            let md0 = (l.final_proj.forward(&x0)? * scale)?;
            let md1 = (l.final_proj.forward(&x1)? * scale)?;
            let sim = md0.matmul(&md1.t()?)?;
            let dual = (ops::log_softmax(&sim, 1)? + ops::log_softmax(&sim, 0)?)?;
            let conf = match &l.token {
                Some(t) => Some((t.forward(&x0.detach())?, t.forward(&x1.detach())?)),
                None => None,
            };
            layers.push(LayerOutput {
                dual,
                z0: l.matchability.forward(&x0)?,
                z1: l.matchability.forward(&x1)?,
                conf,
            });
        }
        Ok(StudentOutput { layers, traces })
    }

    /// Input projection and the rotary factors `(C, S)` of one image: `rot(x) = x C + swap(x) S`
    /// where `swap` exchanges the two entries of every pair.
    fn side(&self, f: &Features) -> Result<(Tensor, (Tensor, Tensor))> {
        let dev = Device::Cpu;
        let (n, d) = (f.len(), self.config.dim);
        let desc = Tensor::from_slice(&f.descriptors, (n, f.descriptor_dim), &dev)?;
        let x = self.input_proj.forward(&desc)?;
        let kn = normalized_keypoints(f);
        let angles: Vec<f32> = Tensor::from_vec(kn, (n, 2), &dev)?
            .matmul(&self.wr.t()?)?
            .flatten_all()?
            .to_vec1()?;
        let pairs = self.wr.dim(0)?;
        let heads = self.config.heads;
        let (mut cm, mut sm) = (Vec::with_capacity(n * d), Vec::with_capacity(n * d));
        for t in 0..n {
            for _ in 0..heads {
                for p in 0..pairs {
                    let (co, si) = (angles[t * pairs + p].cos(), angles[t * pairs + p].sin());
                    cm.extend([co, co]);
                    sm.extend([-si, si]);
                }
            }
        }
        Ok((
            x,
            (
                Tensor::from_vec(cm, (n, d), &dev)?,
                Tensor::from_vec(sm, (n, d), &dev)?,
            ),
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn self_block(
        &self,
        l: &StudentLayer,
        x: &Tensor,
        rot: &(Tensor, Tensor),
        centers: Option<&Tensor>,
        key_top: usize,
        layer: usize,
        traces: &mut Vec<ClusterTrace>,
    ) -> Result<Tensor> {
        let (n, d) = x.dims2()?;
        let heads = self.config.heads;
        let qkv = l.qkv.forward(x)?;
        let swap: Vec<u32> = (0..d as u32).map(|j| j ^ 1).collect();
        let swap = Tensor::from_vec(swap, d, x.device())?;
        let rope = |t: Tensor| -> candle_core::Result<Tensor> {
            let t = t.contiguous()?;
            (t.broadcast_mul(&rot.0)? + t.index_select(&swap, 1)?.broadcast_mul(&rot.1)?)?
                .contiguous()
        };
        let q = rope(qkv.narrow(1, 0, d)?)?;
        let k = rope(qkv.narrow(1, d, d)?)?;
        let v = qkv.narrow(1, 2 * d, d)?.contiguous()?;
        let context = match centers {
            None => fused_attention(&q, &k, &v, heads, &[whole(n, n)])?,
            Some(c) => {
                let (out, qa, ka) = clustered(&q, &k, &v, heads, c, key_top)?;
                traces.push(ClusterTrace {
                    layer,
                    block: Block::SelfAttention,
                    vectors: q.clone(),
                    assignment: qa,
                    ema: true,
                });
                traces.push(ClusterTrace {
                    layer,
                    block: Block::SelfAttention,
                    vectors: k.clone(),
                    assignment: ka,
                    ema: false,
                });
                out
            }
        };
        let message = l.self_out.forward(&context)?;
        Ok((x + l.self_ffn.forward(&Tensor::cat(&[x, &message], 1)?)?)?)
    }

    #[allow(clippy::too_many_arguments)]
    fn cross_block(
        &self,
        l: &StudentLayer,
        x0: &Tensor,
        x1: &Tensor,
        centers: Option<&Tensor>,
        key_top: usize,
        layer: usize,
        traces: &mut Vec<ClusterTrace>,
    ) -> Result<(Tensor, Tensor)> {
        let (n, m) = (x0.dim(0)?, x1.dim(0)?);
        let heads = self.config.heads;
        let (qk0, qk1) = (l.qk.forward(x0)?, l.qk.forward(x1)?);
        let (v0, v1) = (l.v.forward(x0)?, l.v.forward(x1)?);
        let (m0, m1) = match centers {
            None => (
                fused_attention(&qk0, &qk1, &v1, heads, &[whole(n, m)])?,
                fused_attention(&qk1, &qk0, &v0, heads, &[whole(m, n)])?,
            ),
            Some(c) => {
                let (m0, a0, _) = clustered(&qk0, &qk1, &v1, heads, c, key_top)?;
                let (m1, a1, _) = clustered(&qk1, &qk0, &v0, heads, c, key_top)?;
                let mut a = a0;
                a.extend(a1);
                traces.push(ClusterTrace {
                    layer,
                    block: Block::CrossAttention,
                    vectors: Tensor::cat(&[&qk0, &qk1], 0)?,
                    assignment: a,
                    ema: true,
                });
                (m0, m1)
            }
        };
        let m0 = l.cross_out.forward(&m0)?;
        let m1 = l.cross_out.forward(&m1)?;
        let y0 = (x0 + l.cross_ffn.forward(&Tensor::cat(&[x0, &m0], 1)?)?)?;
        let y1 = (x1 + l.cross_ffn.forward(&Tensor::cat(&[x1, &m1], 1)?)?)?;
        Ok((y0, y1))
    }
}

/// Cluster-restricted attention of `q` (nq, d) on `k`, `v` (nk, d), as at inference
/// (`model::lightglue`): queries to their nearest center, keys to their `key_top` nearest,
/// sorted by cluster, the fused kernel over each cluster's range. Returns the (nq, d) context
/// in token order, the queries' centers and the keys' first centers.
fn clustered(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    centers: &Tensor,
    key_top: usize,
) -> Result<(Tensor, Vec<u32>, Vec<u32>)> {
    let (nq, d) = q.dims2()?;
    let dev = q.device();
    let cv: Vec<f32> = centers.flatten_all()?.to_vec1()?;
    let clusters = cv.len() / d;
    let qv: Vec<f32> = q.detach().flatten_all()?.to_vec1()?;
    let kv: Vec<f32> = k.detach().flatten_all()?.to_vec1()?;
    let qa = nearest(&qv, d, &cv)?;
    let top = key_top.clamp(1, clusters.max(1));
    let ka_top = nearest_top(&kv, d, &cv, top)?;
    let gq = Grouping::new(&qa, clusters);
    let gk = Grouping::new(&ka_top, clusters);
    let key_order: Vec<u32> = gk.order.iter().map(|&e| e / top as u32).collect();
    let idx = |o: &[u32]| Tensor::from_slice(o, o.len(), dev);
    let mut inverse = vec![0u32; nq];
    for (r, &t) in gq.order.iter().enumerate() {
        inverse[t as usize] = r as u32;
    }
    let qs = q.index_select(&idx(&gq.order)?, 0)?;
    let ko = idx(&key_order)?;
    let (ks, vs) = (k.index_select(&ko, 0)?, v.index_select(&ko, 0)?);
    let sorted = fused_attention(&qs, &ks, &vs, heads, &gq.segments(&gk))?;
    let out = sorted.index_select(&idx(&inverse)?, 0)?;
    let ka = ka_top.iter().step_by(top).copied().collect();
    Ok((out, qa, ka))
}

/// Every layer's input to cluster attention under complete attention (the dense graph of
/// `net`), for the k-means initialization: per cluster layer, the rotated self-attention
/// queries of both images and the cross-attention vectors of both images.
pub fn dense_vectors(
    net: &LightGlue,
    pairs: &[(&Features, &Features)],
    from_layer: usize,
) -> Result<HashMap<(usize, Block), Vec<f32>>> {
    let mut dense_cfg = net.config.clone().dense();
    dense_cfg.cluster = None;
    let dense = net.clone().with_options(dense_cfg)?;
    let mut vectors: HashMap<(usize, Block), Vec<f32>> = HashMap::new();
    for (f0, f1) in pairs {
        dense.run_with(f0, f1, &mut |layer, block, v| {
            if layer >= from_layer {
                vectors
                    .entry((layer, block))
                    .or_default()
                    .extend_from_slice(v);
            }
        })?;
    }
    Ok(vectors)
}

/// Seeded random LightGlue weights of `config`'s shape, named as converted weights (for tests
/// and benchmarks of the student and of the inference network).
pub fn random_weights(config: &LightGlueConfig, seed: u64) -> Result<HashMap<String, Tensor>> {
    let dev = Device::Cpu;
    let (d, h, i) = (config.dim, config.heads, config.input_dim);
    let dh = d / h;
    let mut out = HashMap::new();
    let mut k = 0u64;
    let mut put = |name: String, shape: &[usize], std: f64| -> Result<()> {
        k += 1;
        let t = crate::model::params::seeded_randn(
            seed.wrapping_add(k),
            0.0,
            std,
            shape.to_vec(),
            DType::F32,
            &dev,
        )?;
        out.insert(name, t);
        Ok(())
    };
    type Put<'a> = dyn FnMut(String, &[usize], f64) -> Result<()> + 'a;
    let lin = |put: &mut Put, name: &str, o: usize, inp: usize| -> Result<()> {
        put(
            format!("{name}.weight"),
            &[o, inp],
            1.0 / (inp as f64).sqrt(),
        )?;
        put(format!("{name}.bias"), &[o], 0.02)
    };
    lin(&mut put, "input_proj", d, i)?;
    put("posenc.Wr.weight".into(), &[dh / 2, 2], 1.0)?;
    for l in 0..config.layers {
        let p = format!("transformers.{l}");
        lin(&mut put, &format!("{p}.self_attn.Wqkv"), 3 * d, d)?;
        lin(&mut put, &format!("{p}.self_attn.out_proj"), d, d)?;
        lin(&mut put, &format!("{p}.cross_attn.to_qk"), d, d)?;
        lin(&mut put, &format!("{p}.cross_attn.to_v"), d, d)?;
        lin(&mut put, &format!("{p}.cross_attn.to_out"), d, d)?;
        for b in ["self_attn", "cross_attn"] {
            lin(&mut put, &format!("{p}.{b}.ffn.0"), 2 * d, 2 * d)?;
            put(format!("{p}.{b}.ffn.1.weight"), &[2 * d], 0.1)?;
            put(format!("{p}.{b}.ffn.1.bias"), &[2 * d], 0.1)?;
            lin(&mut put, &format!("{p}.{b}.ffn.3"), d, 2 * d)?;
        }
        lin(&mut put, &format!("log_assignment.{l}.final_proj"), d, d)?;
        lin(&mut put, &format!("log_assignment.{l}.matchability"), 1, d)?;
        if l + 1 < config.layers {
            lin(&mut put, &format!("token_confidence.{l}.token.0"), 1, d)?;
        }
    }
    // LayerNorm gains near 1.
    for (name, t) in out.iter_mut() {
        if name.ends_with(".ffn.1.weight") {
            *t = (t.clone() + 1.0)?;
        }
    }
    Ok(out)
}
