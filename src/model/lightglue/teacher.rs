//! What training takes from a LightGlue network: a dense teacher's targets for distillation, and
//! cluster centers fitted on the vectors of training photos.

use std::collections::HashMap;

use candle_core::{Device, Tensor};

use super::config::ClusterOptions;
use super::{Block, LightGlue, States, kmeans_centers, log_sigmoid};
use crate::error::{Error, Result};
use crate::types::Features;

/// A teacher's output on one pair: the entries of its final log-assignment whose probability
/// passed a floor, `(i, j, p_ij)`, and its matchability logits of both images (`sigmoid(z)` is
/// the probability that a keypoint has a match).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TeacherTargets {
    pub entries: Vec<(u32, u32, f32)>,
    pub z0: Vec<f32>,
    pub z1: Vec<f32>,
}

impl LightGlue {
    /// The dense network's (every layer, every token, complete attention) final assignment of
    /// a pair: what a student is distilled towards. Entries of the (n x m) log-assignment whose
    /// probability is at least `min_probability` are kept, with the matchability logits.
    pub fn teacher_targets(
        &self,
        f0: &Features,
        f1: &Features,
        min_probability: f32,
    ) -> Result<TeacherTargets> {
        let mut dense = self.config.clone().dense();
        dense.cluster = None;
        let net = self.clone().with_options(dense)?;
        let (n, m) = (f0.len(), f1.len());
        let (s0, s1, last) = match net.run_states(f0, f1, None, false)? {
            States::Done(s0, s1, last) => (s0, s1, last),
            States::Empty(_) => {
                return Ok(TeacherTargets {
                    entries: vec![],
                    z0: vec![0.0; n],
                    z1: vec![0.0; m],
                });
            }
        };
        let a = &net.layers[last].assignment;
        let (la, z0, z1) = a.log_assignment(&s0.x, &s1.x)?;
        let floor = min_probability.max(f32::MIN_POSITIVE).ln();
        let mut entries = Vec::new();
        for i in 0..n {
            let li = log_sigmoid(z0[i]);
            for j in 0..m {
                let l = la[i * m + j] + li + log_sigmoid(z1[j]);
                if l >= floor {
                    entries.push((i as u32, j as u32, l.exp()));
                }
            }
        }
        Ok(TeacherTargets { entries, z0, z1 })
    }
}

/// Fits cluster centers for `options` from the vectors `run_with` collected: spherical
/// k-means (`iterations`) on each layer's self-attention queries and cross-attention vectors.
/// Returns the tensors to store with the weights (`centers.<layer>.self|cross`).
pub fn fit_centers(
    options: &ClusterOptions,
    layers: usize,
    dim: usize,
    vectors: &HashMap<(usize, Block), Vec<f32>>,
    iterations: usize,
) -> Result<Vec<(String, Tensor)>> {
    let mut out = Vec::new();
    for layer in options.from_layer..layers {
        let k = options
            .clusters_at(layer)
            .ok_or_else(|| Error::InvalidInput("cluster options list no counts".into()))?;
        for (block, name) in [
            (Block::SelfAttention, "self"),
            (Block::CrossAttention, "cross"),
        ] {
            let v = vectors.get(&(layer, block)).ok_or_else(|| {
                Error::InvalidInput(format!("no vectors collected for layer {layer}"))
            })?;
            let c = kmeans_centers(&[v], dim, k, iterations)?;
            let rows = c.len() / dim;
            out.push((
                format!("centers.{layer}.{name}"),
                Tensor::from_vec(c, (rows, dim), &Device::Cpu)?,
            ));
        }
    }
    Ok(out)
}
