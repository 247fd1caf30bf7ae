//! The whole network (paper figure 2): keypoint encoder, complete-graph initialization, cluster
//! module, matching head.

use candle_core::{Device, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

use super::attention::{AttentionMode, AttentionalLayer};
use super::cluster::{ClusterLayer, ClusterTrace};
use super::config::{HeadKind, ModelConfig};
use super::encoder::KeypointEncoder;
use super::ops::lean;
use super::{dense, head};
use crate::types::FeatureTensors;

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

    fn mode(&self) -> AttentionMode {
        AttentionMode {
            query_chunks: self.config.query_chunks,
            kind: self.config.attention,
        }
    }

    /// Keypoint encoding and the complete-graph layers (self, cross, self, ...).
    fn complete_graph(&self, f0: &FeatureTensors, f1: &FeatureTensors) -> Result<(Tensor, Tensor)> {
        let mode = self.mode();
        let encode = |f: &FeatureTensors| {
            self.encoder
                .forward(&f.keypoints, &f.scores, &f.descriptors, f.image_size)
        };
        let (mut d0, mut d1) = (encode(f0)?, encode(f1)?);
        for (i, layer) in self.complete.iter().enumerate() {
            let (s0, s1) = if i % 2 == 0 { (&d0, &d1) } else { (&d1, &d0) };
            let n0 = layer.forward(&d0, s0, mode)?;
            let n1 = layer.forward(&d1, s1, mode)?;
            (d0, d1) = (n0, n1);
        }
        Ok((d0, d1))
    }

    /// Descriptors of both images after the attention layers (before the final projection).
    pub fn descriptors(
        &self,
        f0: &FeatureTensors,
        f1: &FeatureTensors,
        mut traces: Option<&mut Vec<ClusterTrace>>,
    ) -> Result<(Tensor, Tensor)> {
        let (d0, d1) = self.complete_graph(f0, f1)?;
        if self.cluster.is_empty() {
            return Ok((d0, d1));
        }
        let n = d0.dim(0)?;
        let mut x = Tensor::cat(&[&d0, &d1], 0)?;
        for layer in &self.cluster {
            x = layer.forward(&x, self.mode(), traces.as_deref_mut())?;
        }
        Ok((x.narrow(0, 0, n)?, x.narrow(0, n, x.dim(0)? - n)?))
    }

    /// Fits each cluster layer's centers by seeded spherical k-means to the query and key
    /// vectors it receives for this pair, layer after layer (a layer sees the tokens as updated
    /// by the layers before it, with their fitted centers).
    pub fn fit_centers(
        &mut self,
        f0: &FeatureTensors,
        f1: &FeatureTensors,
        iterations: usize,
        seed: u64,
    ) -> Result<()> {
        let mode = self.mode();
        let (d0, d1) = self.complete_graph(f0, f1)?;
        let mut x = Tensor::cat(&[&d0, &d1], 0)?;
        for (l, layer) in self.cluster.iter_mut().enumerate() {
            let q = dense::linear(&layer.layer.attn.q, &x)?;
            let k = dense::linear(&layer.layer.attn.k, &x)?;
            let both = Tensor::cat(&[&q, &k], 0)?;
            let clusters = layer.clusters();
            layer.centers =
                super::cluster::kmeans_init(&both, clusters, iterations, seed + l as u64)?;
            x = layer.forward(&x, mode, None)?;
        }
        Ok(())
    }

    /// Matches of a pair at `threshold`. At inference (f32 on the CPU, no gradient) the head
    /// streams over blocks of the score matrix ([`head::stream_matches`]); otherwise, or in
    /// another dtype, it is [`head::mutual_matches`] of [`MatcherNet::forward`].
    pub fn match_pair(
        &self,
        f0: &FeatureTensors,
        f1: &FeatureTensors,
        threshold: f32,
    ) -> Result<crate::types::Matches> {
        let (d0, d1) = crate::timings::stage("network", || self.descriptors(f0, f1, None))?;
        let _head = crate::timings::Stage::start("head");
        let md0 = dense::linear(&self.final_proj, &d0)?;
        let md1 = dense::linear(&self.final_proj, &d1)?;
        if lean(&md0) && lean(&md1) && lean(&self.bin_score) {
            let bin = self.bin_score.to_scalar::<f32>()?;
            return head::stream_matches(&md0, &md1, bin, self.config.head, threshold);
        }
        head::mutual_matches(&self.log_assignment(&md0, &md1)?, threshold)
    }

    /// The head on final descriptors: scores, dustbins, dual-softmax or Sinkhorn.
    fn log_assignment(&self, md0: &Tensor, md1: &Tensor) -> Result<Tensor> {
        let aug = head::with_dustbin(&head::scores(md0, md1)?, &self.bin_score)?;
        match self.config.head {
            HeadKind::DualSoftmax => head::dual_softmax(&aug),
            HeadKind::Sinkhorn { iterations } => head::log_sinkhorn(&aug, iterations),
        }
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
        let md0 = dense::linear(&self.final_proj, &d0)?;
        let md1 = dense::linear(&self.final_proj, &d1)?;
        Ok(ForwardOutput {
            log_assignment: self.log_assignment(&md0, &md1)?,
            traces,
        })
    }
}
