//! ClusterGNN (section 3 of the paper) and its SuperGlue-style sibling as a ready-to-use
//! matcher: network, weights and match threshold; the shipped SIFT model is built in.

use std::path::Path;

use candle_core::{DType, Device};

use super::{Entry, Matcher, MatcherOptions};
use crate::error::{Error, Result};
use crate::model::{MatcherNet, ModelConfig, params::Params};
use crate::types::{FeatureKind, Features, Matches};

/// The registry's entry of the shipped SIFT model.
pub const SHIPPED: Entry = Entry {
    name: BUILTIN_MODEL,
    about: "the shipped ClusterGNN model for SIFT (built into the library)",
    features: Some(FeatureKind::Sift),
    load: |o| {
        Ok(Box::new(
            ClusterGnn::builtin()?.with_options(BUILTIN_MODEL, o)?,
        ))
    },
};

impl ClusterGnn {
    /// This model with the user's options (only `threshold` is one of ClusterGNN's; the others
    /// are refused in the name of the matcher `name`).
    pub fn with_options(mut self, name: &str, o: &MatcherOptions) -> Result<Self> {
        o.refuse(name, &["threshold"])?;
        if let Some(t) = o.threshold {
            self.set_threshold(t);
        }
        Ok(self)
    }
}

impl Matcher for ClusterGnn {
    fn match_features(&self, f0: &Features, f1: &Features) -> Result<Matches> {
        // The Sinkhorn head keeps the (n + 1) x (m + 1) matrix (f16) and its potentials' work.
        super::check_match_size(f0.len() + 1, f1.len() + 1, 6, "clustergnn")?;
        ClusterGnn::match_features(self, f0, f1)
    }

    fn fingerprint(&self) -> String {
        // The parameters as they are now (a trainer's matcher changes them).
        let tensors = self.params.tensors();
        format!(
            "clustergnn weights {} threshold {} config {}",
            crate::weights::tensors_hash(tensors.iter().map(|(n, t)| (n.as_str(), t))),
            self.threshold,
            serde_json::to_string(self.config()).expect("serializes")
        )
    }

    fn descriptor_dim(&self) -> Option<usize> {
        Some(self.config().descriptor_dim)
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

/// Name of the trained model that ships inside the library (`models/clustergnn-sift.safetensors`,
/// see `models/MODEL.md`): `clustergnn-small` with the Sinkhorn head, trained on SIFT features
/// of synthetic homography pairs. [`ClusterGnn::builtin`] loads it; the command line uses it when
/// no model is named.
pub const BUILTIN_MODEL: &str = "clustergnn-sift";

static BUILTIN_WEIGHTS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/models/clustergnn-sift.safetensors"
));

/// A ready-to-use learned matcher: network, weights and match threshold.
#[derive(Clone)]
pub struct ClusterGnn {
    net: MatcherNet,
    params: Params,
    threshold: f32,
}

impl ClusterGnn {
    /// A preset with seeded random weights (for benchmarks, tests and as a training start).
    pub fn from_preset(name: &str, seed: u64) -> Result<Self> {
        Self::from_config(&ModelConfig::preset(name)?, seed)
    }

    /// Any configuration with seeded random weights.
    pub fn from_config(config: &ModelConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let (net, params) =
            Params::init(seed, false, &Device::Cpu, |vb| MatcherNet::new(config, vb))?;
        Ok(Self::assemble(net, params))
    }

    /// The shipped default model, [`BUILTIN_MODEL`], embedded in the library: needs no file.
    pub fn builtin() -> Result<Self> {
        Self::from_bytes(BUILTIN_WEIGHTS, format!("built-in model {BUILTIN_MODEL}"))
    }

    /// Loads a weights file written by [`ClusterGnn::save`] (the configuration is in the file).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_weights(&crate::weights::open(path.as_ref())?)
    }

    /// Loads weights from bytes in memory; `label` names them in errors.
    pub fn from_bytes(bytes: &[u8], label: impl AsRef<Path>) -> Result<Self> {
        Self::from_weights(&crate::weights::Weights::from_bytes(bytes, label.as_ref())?)
    }

    /// Builds the matcher from weights read by [`crate::weights::open`].
    pub fn from_weights(w: &crate::weights::Weights) -> Result<Self> {
        let label = &w.label;
        let dev = Device::Cpu;
        let (config, tensors) = crate::model::params::config_and_tensors(w, &dev)?;
        let (net, params) =
            Params::from_tensors(tensors, false, &dev, |vb| MatcherNet::new(&config, vb)).map_err(
                |e| Error::Weights {
                    path: label.to_path_buf(),
                    msg: match e {
                        Error::Config(m) => m,
                        other => other.to_string(),
                    },
                },
            )?;
        Ok(Self::assemble(net, params))
    }

    /// Builds a matcher from a network and its parameters (as the trainer holds them).
    pub fn assemble(net: MatcherNet, params: Params) -> Self {
        let threshold = net.config.match_threshold;
        Self {
            net,
            params,
            threshold,
        }
    }

    /// Saves weights and configuration to a safetensors file, atomically; `half` stores f16.
    pub fn save(&self, path: impl AsRef<Path>, half: bool) -> Result<()> {
        let dtype = if half { DType::F16 } else { DType::F32 };
        crate::model::params::save_safetensors(
            path.as_ref(),
            &self.net.config,
            &self.params.tensors(),
            dtype,
        )
    }

    pub fn config(&self) -> &ModelConfig {
        &self.net.config
    }

    pub fn net(&self) -> &MatcherNet {
        &self.net
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Fits every cluster layer's centers to this pair's own query/key vectors by seeded
    /// spherical k-means, layer after layer (each layer sees the tokens as updated by the layers
    /// before it with their fitted centers). This is the trainer's initialization, and what a
    /// benchmark with random weights needs so that clusters are as balanced as a trained
    /// model's rather than degenerate.
    pub fn fit_cluster_centers(
        &mut self,
        f0: &Features,
        f1: &Features,
        iterations: usize,
        seed: u64,
    ) -> Result<()> {
        if f0.is_empty() || f1.is_empty() {
            return Ok(());
        }
        let dev = self.net.device().clone();
        let (t0, t1) = (f0.to_tensors(&dev)?, f1.to_tensors(&dev)?);
        Ok(self.net.fit_centers(&t0, &t1, iterations, seed)?)
    }

    /// Overrides the configured minimum match confidence.
    pub fn set_threshold(&mut self, threshold: f32) {
        self.threshold = threshold;
    }

    pub fn threshold(&self) -> f32 {
        self.threshold
    }

    /// Matches two images' features. Fewer than one keypoint on either side gives no matches.
    pub fn match_features(&self, f0: &Features, f1: &Features) -> Result<Matches> {
        let expect = self.net.config.descriptor_dim;
        for (f, what) in [(f0, "image 0 features"), (f1, "image 1 features")] {
            f.validate(what)?;
            if f.descriptor_dim != expect {
                return Err(Error::InvalidInput(format!(
                    "{what}: descriptors have size {}, the model expects {expect}",
                    f.descriptor_dim
                )));
            }
        }
        if f0.is_empty() || f1.is_empty() {
            return Ok(Matches::empty(f0.len(), f1.len()));
        }
        let dev = self.net.device();
        Ok(self
            .net
            .match_pair(&f0.to_tensors(dev)?, &f1.to_tensors(dev)?, self.threshold)?)
    }
}
