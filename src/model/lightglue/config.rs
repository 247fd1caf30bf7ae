//! LightGlue's configuration: the network's size, its adaptive parts (early stop, pruning) and
//! the cluster acceleration, stored in converted weights' metadata.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Where cluster centers come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CenterSource {
    /// Spherical k-means on the pair's own query and key vectors, seeded deterministically.
    Kmeans { iterations: usize },
    /// Centers fitted on training photos, stored in the weights (`centers.<layer>.self|cross`).
    Fitted,
}

/// Cluster-restricted attention from `from_layer` on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClusterOptions {
    pub from_layer: usize,
    /// Clusters of each layer from `from_layer` on (the last entry repeats).
    pub clusters: Vec<usize>,
    pub centers: CenterSource,
    /// Each key joins this many clusters (its best centers), so that a query near a cluster
    /// border still meets it; 1 is a partition.
    #[serde(default = "one")]
    pub key_clusters: usize,
    /// Which attention blocks run inside clusters (the others stay complete).
    #[serde(default)]
    pub blocks: ClusterBlocks,
}

/// The attention blocks that cluster attention replaces.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClusterBlocks {
    #[default]
    Both,
    SelfOnly,
    CrossOnly,
}

impl crate::types::Choice for ClusterBlocks {
    const WHAT: &'static str = "cluster blocks";
    const CHOICES: &'static [(Self, &'static str, &'static str)] = &[
        (
            Self::Both,
            "both",
            "self- and cross-attention inside clusters",
        ),
        (
            Self::SelfOnly,
            "self-only",
            "self-attention inside clusters, cross complete",
        ),
        (
            Self::CrossOnly,
            "cross-only",
            "cross-attention inside clusters, self complete",
        ),
    ];
}

impl std::fmt::Display for ClusterBlocks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(crate::types::Choice::name(*self))
    }
}

impl std::str::FromStr for ClusterBlocks {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> crate::error::Result<Self> {
        crate::types::Choice::from_name(s)
    }
}

fn one() -> usize {
    1
}

impl ClusterOptions {
    /// The paper's growing counts 16, 32, 64, 128 spread over layers `from_layer..layers` (four
    /// near-equal stages, earlier stages longer).
    pub fn paper(from_layer: usize, layers: usize, centers: CenterSource) -> Self {
        Self::stages(from_layer, layers, &[16, 32, 64, 128], centers)
    }

    /// Stage counts `counts` spread over layers `from_layer..layers` as in [`Self::paper`].
    pub fn stages(
        from_layer: usize,
        layers: usize,
        counts: &[usize],
        centers: CenterSource,
    ) -> Self {
        let rest = layers.saturating_sub(from_layer);
        let ns = counts.len().max(1);
        let clusters = (0..counts.len())
            .flat_map(|s| std::iter::repeat_n(counts[s], rest / ns + usize::from(s < rest % ns)))
            .collect();
        Self {
            from_layer,
            clusters,
            centers,
            key_clusters: 1,
            blocks: ClusterBlocks::Both,
        }
    }

    pub fn clusters_at(&self, layer: usize) -> Option<usize> {
        let i = layer.checked_sub(self.from_layer)?;
        self.clusters.get(i).or(self.clusters.last()).copied()
    }
}

/// The network's shape and its inference options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LightGlueConfig {
    pub input_dim: usize,
    pub dim: usize,
    pub heads: usize,
    pub layers: usize,
    /// Minimum match probability.
    pub filter_threshold: f32,
    /// Early stop when this share of tokens is confident; negative disables.
    pub depth_confidence: f32,
    /// Prune tokens with matchability below `1 - width_confidence`; negative disables.
    pub width_confidence: f32,
    pub cluster: Option<ClusterOptions>,
}

impl LightGlueConfig {
    /// LightGlue for DISK descriptors, with the original's defaults.
    pub fn disk() -> Self {
        Self {
            input_dim: 128,
            dim: 256,
            heads: 4,
            layers: 9,
            filter_threshold: 0.1,
            depth_confidence: 0.95,
            width_confidence: 0.99,
            cluster: None,
        }
    }

    /// Every layer, every token (no early stop, no pruning).
    pub fn dense(mut self) -> Self {
        self.depth_confidence = -1.0;
        self.width_confidence = -1.0;
        self
    }

    /// Checks every field before anything is allocated: sizes in range (a configuration read
    /// from a file may say anything), thresholds finite, cluster options consistent.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidInput(format!("LightGlue config: {m}")));
        let (d, h) = (self.dim, self.heads);
        if !(1..=64).contains(&h) || !(2..=4096).contains(&d) || d % h != 0 || (d / h) % 2 != 0 {
            return bad(format!(
                "dim {d} and heads {h}: need 1..=64 heads and a dim up to 4096 that is a multiple of 2 x heads"
            ));
        }
        if !(1..=4096).contains(&self.input_dim) || !(1..=64).contains(&self.layers) {
            return bad(format!(
                "input_dim {} (1..=4096) or layers {} (1..=64) out of range",
                self.input_dim, self.layers
            ));
        }
        if !(0.0..1.0).contains(&self.filter_threshold)
            || !self.depth_confidence.is_finite()
            || !self.width_confidence.is_finite()
        {
            return bad(format!(
                "filter_threshold {} must be in [0, 1), the confidences finite",
                self.filter_threshold
            ));
        }
        if let Some(c) = &self.cluster {
            if c.clusters.is_empty() || c.clusters.iter().any(|&k| !(1..=65536).contains(&k)) {
                return bad(format!(
                    "cluster counts {:?}: need at least one, each in 1..=65536",
                    c.clusters
                ));
            }
            if !(1..=8).contains(&c.key_clusters) || c.from_layer > self.layers {
                return bad(format!(
                    "key_clusters {} (1..=8) or from_layer {} (at most {} layers) out of range",
                    c.key_clusters, c.from_layer, self.layers
                ));
            }
            if let CenterSource::Kmeans { iterations } = c.centers
                && !(1..=1000).contains(&iterations)
            {
                return bad(format!("k-means iterations {iterations}: need 1..=1000"));
            }
        }
        Ok(())
    }

    pub(super) fn confidence_threshold(&self, layer: usize) -> f32 {
        (0.8 + 0.1 * (-4.0 * layer as f32 / self.layers as f32).exp()).clamp(0.0, 1.0)
    }
}
