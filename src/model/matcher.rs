//! The whole network (paper figure 2): keypoint encoder, complete-graph initialization, cluster
//! module, matching head.

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

use super::attention::{AttentionMode, AttentionalLayer};
use super::cluster::{ClusterLayer, ClusterTrace};
use super::config::{HeadKind, ModelConfig};
use super::encoder::KeypointEncoder;
use super::head;

/// One image's features as tensors on the model's device.
#[derive(Debug, Clone)]
pub struct FeatureTensors {
    /// (n, 2) pixel coordinates.
    pub keypoints: Tensor,
    /// (n,) detector scores.
    pub scores: Tensor,
    /// (n, descriptor_dim).
    pub descriptors: Tensor,
    /// (width, height) in pixels.
    pub image_size: (u32, u32),
}

impl FeatureTensors {
    pub fn len(&self) -> usize {
        self.keypoints.dim(0).unwrap_or(0)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What a forward pass returns.
#[derive(Debug, Clone)]
pub struct ForwardOutput {
    /// Log-assignment (n + 1, m + 1), dustbins in the last row and column.
    pub log_assignment: Tensor,
    /// Per cluster layer, the vectors and assignments (only when asked for).
    pub traces: Vec<ClusterTrace>,
}

/// The matcher network; every preset is this struct with another [`ModelConfig`].
#[derive(Debug, Clone)]
pub struct MatcherNet {
    pub config: ModelConfig,
    encoder: KeypointEncoder,
    /// 2 x complete_pairs layers: even indices are self-attention, odd ones cross-attention.
    complete: Vec<AttentionalLayer>,
    /// Cluster layers of all stages, in order.
    pub cluster: Vec<ClusterLayer>,
    final_proj: Linear,
    bin_score: Tensor,
}

impl MatcherNet {
    pub fn new(config: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let (d, h) = (config.dim, config.heads);
        let encoder = KeypointEncoder::new(
            config.descriptor_dim,
            d,
            &config.encoder_channels,
            vb.clone(),
        )?;
        let complete = (0..2 * config.complete_pairs)
            .map(|i| AttentionalLayer::new(d, h, vb.pp(format!("complete.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let mut cluster = Vec::new();
        for (s, stage) in config.cluster_stages.iter().enumerate() {
            for l in 0..stage.layers {
                cluster.push(ClusterLayer::new(
                    d,
                    h,
                    stage.clusters,
                    vb.pp(format!("cluster.{s}.{l}")),
                )?);
            }
        }
        Ok(Self {
            config: config.clone(),
            encoder,
            complete,
            cluster,
            final_proj: linear(d, d, vb.pp("final_proj"))?,
            bin_score: vb.get_with_hints((), "bin_score", candle_nn::Init::Const(1.0))?,
        })
    }

    pub fn device(&self) -> &Device {
        self.bin_score.device()
    }

    /// Descriptors of both images after the attention layers (before the final projection).
    pub fn descriptors(
        &self,
        f0: &FeatureTensors,
        f1: &FeatureTensors,
        mut traces: Option<&mut Vec<ClusterTrace>>,
    ) -> Result<(Tensor, Tensor)> {
        let mode = AttentionMode {
            query_chunks: self.config.query_chunks,
            kind: self.config.attention,
        };
        let mut d0 =
            self.encoder
                .forward(&f0.keypoints, &f0.scores, &f0.descriptors, f0.image_size)?;
        let mut d1 =
            self.encoder
                .forward(&f1.keypoints, &f1.scores, &f1.descriptors, f1.image_size)?;
        for (i, layer) in self.complete.iter().enumerate() {
            let (n0, n1) = if i % 2 == 0 {
                (
                    layer.forward(&d0, &d0, mode)?,
                    layer.forward(&d1, &d1, mode)?,
                )
            } else {
                (
                    layer.forward(&d0, &d1, mode)?,
                    layer.forward(&d1, &d0, mode)?,
                )
            };
            (d0, d1) = (n0, n1);
        }
        if !self.cluster.is_empty() {
            let n = d0.dim(0)?;
            let mut x = Tensor::cat(&[&d0, &d1], 0)?;
            for layer in &self.cluster {
                x = layer.forward(&x, mode, traces.as_deref_mut())?;
            }
            d0 = x.narrow(0, 0, n)?;
            d1 = x.narrow(0, n, x.dim(0)? - n)?;
        }
        Ok((d0, d1))
    }

    /// Full forward pass: log-assignment with dustbins. Both images need at least one keypoint.
    pub fn forward(
        &self,
        f0: &FeatureTensors,
        f1: &FeatureTensors,
        with_traces: bool,
    ) -> Result<ForwardOutput> {
        let mut traces = Vec::new();
        let (d0, d1) = self.descriptors(f0, f1, with_traces.then_some(&mut traces))?;
        let md0 = self.final_proj.forward(&d0)?;
        let md1 = self.final_proj.forward(&d1)?;
        let aug = head::with_dustbin(&head::scores(&md0, &md1)?, &self.bin_score)?;
        let log_assignment = match self.config.head {
            HeadKind::DualSoftmax => head::dual_softmax(&aug)?,
            HeadKind::Sinkhorn { iterations } => head::log_sinkhorn(&aug, iterations)?,
        };
        Ok(ForwardOutput {
            log_assignment,
            traces,
        })
    }
}
