//! Model configuration: every architectural choice of the paper (and of its ablations) is a
//! field here, so that an ablation is a configuration and not a code change.
//!
//! The configuration is stored as JSON in the metadata of every weights file (key `config`), so
//! a weights file alone is enough to rebuild its model.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The most Sinkhorn iterations a configuration may ask for (SuperGlue uses 100; a bound keeps a
/// hostile file from running for ever).
pub const MAX_SINKHORN_ITERATIONS: usize = 10_000;

/// How the score matrix with its dustbins is turned into an assignment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum HeadKind {
    /// Log-softmax over rows plus log-softmax over columns of the score matrix augmented with a
    /// learned dustbin row and column (paper, matching module).
    DualSoftmax,
    /// Log-space Sinkhorn optimal transport with a learned dustbin (SuperGlue).
    Sinkhorn { iterations: usize },
}

impl std::str::FromStr for HeadKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "dual-softmax" => Ok(HeadKind::DualSoftmax),
            "sinkhorn" => Ok(HeadKind::Sinkhorn { iterations: 100 }),
            _ => match s.strip_prefix("sinkhorn:").map(str::parse::<usize>) {
                Some(Ok(iterations)) if (1..=MAX_SINKHORN_ITERATIONS).contains(&iterations) => {
                    Ok(HeadKind::Sinkhorn { iterations })
                }
                _ => Err(Error::Config(format!(
                    "unknown head `{s}` (expected dual-softmax, sinkhorn or sinkhorn:ITERATIONS)"
                ))),
            },
        }
    }
}

/// How attention is computed. Both give the same result (to rounding) and both have a backward
/// pass; `Fused` never writes the score matrix (its backward recomputes score tiles from the
/// saved row log-sum-exps, as FlashAttention does).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AttentionKind {
    /// candle operations; materializes `heads x (n / query_chunks) x m` scores. The reference.
    Plain,
    /// The tiled online-softmax kernel of `kernels/attention.rs`.
    #[default]
    Fused,
}

impl std::str::FromStr for AttentionKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "plain" => Ok(AttentionKind::Plain),
            "fused" => Ok(AttentionKind::Fused),
            _ => Err(Error::Config(format!(
                "unknown attention `{s}` (expected plain or fused)"
            ))),
        }
    }
}

/// One stage of the cluster module: `layers` cluster-attention layers sharing a cluster count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClusterStage {
    pub clusters: usize,
    pub layers: usize,
}

/// The complete description of a matcher network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Preset name, or any label.
    pub name: String,
    /// Size of the input descriptors (128 for SIFT). A linear projection to `dim` is added when
    /// they differ.
    pub descriptor_dim: usize,
    /// Width of the network, d.
    pub dim: usize,
    /// Attention heads; `dim` must be divisible by it.
    pub heads: usize,
    /// Hidden widths of the keypoint encoder MLP on (normalized x, normalized y, score).
    pub encoder_channels: Vec<usize>,
    /// Complete-graph layers, counted in (self, cross) pairs: 3 for ClusterGNN's initialization
    /// module, 9 for SuperGlue's 18 alternating layers.
    pub complete_pairs: usize,
    /// The cluster module's stages, in order.
    pub cluster_stages: Vec<ClusterStage>,
    /// Queries of the complete layers are processed in this many chunks, which bounds the
    /// attention scratch of one layer by ceil(n / chunks) x m x heads floats.
    pub query_chunks: usize,
    /// Assignment head.
    pub head: HeadKind,
    /// Minimum confidence of a match at inference.
    pub match_threshold: f32,
    /// Attention implementation at inference.
    #[serde(default)]
    pub attention: AttentionKind,
}

/// Names accepted by [`ModelConfig::preset`].
pub const PRESETS: &[&str] = &[
    "clustergnn",
    "clustergnn-small",
    "superglue",
    "superglue-small",
];

impl ModelConfig {
    /// A named configuration: `clustergnn` (the paper), `superglue` (18 complete layers,
    /// Sinkhorn), and their d = 128 versions `clustergnn-small` and `superglue-small`.
    pub fn preset(name: &str) -> Result<Self> {
        let paper_stages = [16, 32, 64, 128]
            .into_iter()
            .map(|clusters| ClusterStage {
                clusters,
                layers: 2,
            })
            .collect::<Vec<_>>();
        let clustergnn = |dim: usize| ModelConfig {
            name: name.to_string(),
            descriptor_dim: 128,
            dim,
            heads: 4,
            encoder_channels: vec![32, 64, 128, 256],
            complete_pairs: 3,
            cluster_stages: paper_stages.clone(),
            query_chunks: 4,
            head: HeadKind::DualSoftmax,
            match_threshold: 0.2,
            attention: AttentionKind::Fused,
        };
        let superglue = |dim: usize| ModelConfig {
            complete_pairs: 9,
            cluster_stages: vec![],
            query_chunks: 1,
            head: HeadKind::Sinkhorn { iterations: 100 },
            ..clustergnn(dim)
        };
        let cfg = match name {
            "clustergnn" => clustergnn(256),
            "clustergnn-small" => clustergnn(128),
            "superglue" => superglue(256),
            "superglue-small" => superglue(128),
            _ => {
                return Err(Error::Config(format!(
                    "unknown preset `{name}` (known: {})",
                    PRESETS.join(", ")
                )));
            }
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the invariants the model relies on.
    pub fn validate(&self) -> Result<()> {
        let fail = |m: String| Err(Error::Config(m));
        if self.dim == 0 || self.heads == 0 || !self.dim.is_multiple_of(self.heads) {
            return fail(format!(
                "dim {} must be a positive multiple of heads {}",
                self.dim, self.heads
            ));
        }
        // Bounds before anything is allocated: a configuration read from a file may say
        // anything (a dim of 2^40 would abort on allocation).
        if self.dim > 4096 || self.heads > 64 {
            return fail(format!(
                "dim {} (at most 4096) or heads {} (at most 64) out of range",
                self.dim, self.heads
            ));
        }
        if !(1..=4096).contains(&self.descriptor_dim) {
            return fail(format!(
                "descriptor_dim {} must be in 1..=4096",
                self.descriptor_dim
            ));
        }
        if self.encoder_channels.len() > 16 || self.encoder_channels.iter().any(|&c| c > 4096) {
            return fail("encoder_channels: at most 16 layers of at most 4096 channels".into());
        }
        let layers =
            self.complete_pairs + self.cluster_stages.iter().map(|s| s.layers).sum::<usize>();
        if self.complete_pairs > 64 || layers > 128 || self.query_chunks > 4096 {
            return fail(format!(
                "{} complete pairs (at most 64), {layers} layers (at most 128) or {} query chunks (at most 4096) out of range",
                self.complete_pairs, self.query_chunks
            ));
        }
        if let Some(s) = self.cluster_stages.iter().find(|s| s.clusters > 65536) {
            return fail(format!("cluster stage {s:?}: at most 65536 clusters"));
        }
        if self.query_chunks == 0 {
            return fail("query_chunks must be at least 1".into());
        }
        if self.complete_pairs == 0 && self.cluster_stages.is_empty() {
            return fail("the model needs at least one attention layer".into());
        }
        if let Some(s) = self
            .cluster_stages
            .iter()
            .find(|s| s.clusters == 0 || s.layers == 0)
        {
            return fail(format!(
                "cluster stage {s:?} needs clusters >= 1 and layers >= 1"
            ));
        }
        if let HeadKind::Sinkhorn { iterations } = self.head
            && !(1..=MAX_SINKHORN_ITERATIONS).contains(&iterations)
        {
            return fail(format!(
                "sinkhorn needs 1..={MAX_SINKHORN_ITERATIONS} iterations, not {iterations}"
            ));
        }
        if !(0.0..=1.0).contains(&self.match_threshold) {
            return fail(format!(
                "match_threshold {} is outside [0, 1]",
                self.match_threshold
            ));
        }
        Ok(())
    }

    /// Total number of cluster-attention layers.
    pub fn cluster_layers(&self) -> usize {
        self.cluster_stages.iter().map(|s| s.layers).sum()
    }

    /// The configuration as JSON (what weights files store).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serializes")
    }

    /// Parses the JSON that [`ModelConfig::to_json`] writes, and validates it.
    pub fn from_json(s: &str) -> Result<Self> {
        let cfg: ModelConfig =
            serde_json::from_str(s).map_err(|e| Error::Config(format!("bad config JSON: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for name in PRESETS {
            let cfg = ModelConfig::preset(name).unwrap();
            assert_eq!(ModelConfig::from_json(&cfg.to_json()).unwrap(), cfg);
        }
        let paper = ModelConfig::preset("clustergnn").unwrap();
        assert_eq!(paper.cluster_layers(), 8);
        assert_eq!(
            paper
                .cluster_stages
                .iter()
                .map(|s| s.clusters)
                .collect::<Vec<_>>(),
            [16, 32, 64, 128]
        );
        assert!(ModelConfig::preset("nope").is_err());
    }

    #[test]
    fn invalid_configs_are_rejected() {
        let mut cfg = ModelConfig::preset("clustergnn-small").unwrap();
        cfg.heads = 3;
        assert!(cfg.validate().is_err());
        let mut cfg = ModelConfig::preset("clustergnn-small").unwrap();
        cfg.cluster_stages[1].clusters = 0;
        assert!(cfg.validate().is_err());
    }

    #[test]
    fn head_parses() {
        assert_eq!(
            "dual-softmax".parse::<HeadKind>().unwrap(),
            HeadKind::DualSoftmax
        );
        assert_eq!(
            "sinkhorn:20".parse::<HeadKind>().unwrap(),
            HeadKind::Sinkhorn { iterations: 20 }
        );
        assert!("softmax".parse::<HeadKind>().is_err());
    }
}
