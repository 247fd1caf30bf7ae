//! # clustergnn
//!
//! Learned sparse feature matching between two images with ClusterGNN (Shi et al., CVPR 2022),
//! and a SuperGlue-style complete-graph matcher built from the same blocks.
//!
//! ```no_run
//! use clustergnn::{Features, Matcher};
//! # fn main() -> clustergnn::Result<()> {
//! let matcher = Matcher::from_preset("clustergnn-small", 0)?; // or Matcher::from_file(path)
//! # let (f0, f1): (Features, Features) = unimplemented!();
//! let matches = matcher.match_features(&f0, &f1)?;
//! for (i, j, confidence) in matches.pairs() {
//!     println!("{i} <-> {j} ({confidence:.2})");
//! }
//! # Ok(()) }
//! ```

pub mod alloc;
pub mod bench;
pub mod collection;
pub mod convert;
pub mod data;
pub mod error;
pub mod eval;
pub mod features;
pub mod geometry;
pub mod io;
pub mod matching;
pub mod model;
pub mod plot;
pub mod train;
pub mod viz;
pub mod weights;

use std::path::Path;

use candle_core::{DType, Device, Tensor};

pub use error::{Error, Result};
use model::{FeatureTensors, MatcherNet, params::Params};
pub use model::{HeadKind, Matches, ModelConfig};

/// Keypoints, scores and descriptors of one image.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Features {
    /// (x, y) in pixels of the original image: x right, y down, (0, 0) the center of the
    /// top-left pixel.
    pub keypoints: Vec<[f32; 2]>,
    /// Detector response of each keypoint.
    pub scores: Vec<f32>,
    /// Row-major `keypoints.len() x descriptor_dim` descriptors.
    pub descriptors: Vec<f32>,
    pub descriptor_dim: usize,
    /// (width, height) of the image in pixels.
    pub image_size: (u32, u32),
}

impl Features {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// The `n` keypoints of highest score (ties by index), in their original order; all of
    /// them when there are at most `n`.
    pub fn strongest(&self, n: usize) -> Features {
        if self.len() <= n {
            return self.clone();
        }
        let mut order: Vec<usize> = (0..self.len()).collect();
        order.sort_by(|&a, &b| self.scores[b].total_cmp(&self.scores[a]).then(a.cmp(&b)));
        let mut keep = order[..n].to_vec();
        keep.sort_unstable();
        Features {
            keypoints: keep.iter().map(|&i| self.keypoints[i]).collect(),
            scores: keep.iter().map(|&i| self.scores[i]).collect(),
            descriptors: keep
                .iter()
                .flat_map(|&i| self.descriptor(i).iter().copied())
                .collect(),
            descriptor_dim: self.descriptor_dim,
            image_size: self.image_size,
        }
    }

    /// Descriptor of keypoint `i`.
    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.descriptor_dim..(i + 1) * self.descriptor_dim]
    }

    /// Checks sizes and values; `what` names the features in the message.
    pub fn validate(&self, what: &str) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidInput(format!("{what}: {m}")));
        let n = self.keypoints.len();
        if self.scores.len() != n {
            return bad(format!("{n} keypoints but {} scores", self.scores.len()));
        }
        if self.descriptor_dim == 0 || self.descriptors.len() != n * self.descriptor_dim {
            return bad(format!(
                "{} descriptor values do not make {n} descriptors of size {}",
                self.descriptors.len(),
                self.descriptor_dim
            ));
        }
        if self.image_size.0 == 0 || self.image_size.1 == 0 {
            return bad(format!("image size {:?} is empty", self.image_size));
        }
        if let Some(i) = self
            .keypoints
            .iter()
            .position(|k| !k[0].is_finite() || !k[1].is_finite())
        {
            return bad(format!("keypoint {i} is not finite"));
        }
        if let Some(i) = self.scores.iter().position(|s| !s.is_finite()) {
            return bad(format!("score {i} is not finite"));
        }
        if let Some(v) = self.descriptors.iter().position(|d| !d.is_finite()) {
            return bad(format!(
                "descriptor {} has a non-finite value (NaN or infinity)",
                v / self.descriptor_dim
            ));
        }
        Ok(())
    }

    /// The features as tensors on `dev`.
    pub fn to_tensors(&self, dev: &Device) -> Result<FeatureTensors> {
        let n = self.len();
        let flat: Vec<f32> = self.keypoints.iter().flatten().copied().collect();
        Ok(FeatureTensors {
            keypoints: Tensor::from_vec(flat, (n, 2), dev)?,
            scores: Tensor::from_slice(&self.scores, n, dev)?,
            descriptors: Tensor::from_slice(&self.descriptors, (n, self.descriptor_dim), dev)?,
            image_size: self.image_size,
        })
    }
}

/// Name of the trained model that ships inside the library (`models/clustergnn-sift.safetensors`,
/// see `models/MODEL.md`): `clustergnn-small` with the Sinkhorn head, trained on SIFT features
/// of synthetic homography pairs. [`Matcher::builtin`] loads it; the command line uses it when
/// no model is named.
pub const BUILTIN_MODEL: &str = "clustergnn-sift";

static BUILTIN_WEIGHTS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/models/clustergnn-sift.safetensors"
));

/// A ready-to-use learned matcher: network, weights and match threshold.
#[derive(Clone)]
pub struct Matcher {
    net: MatcherNet,
    params: Params,
    threshold: f32,
}

impl Matcher {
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

    /// Loads a weights file written by [`Matcher::save`] (the configuration is in the file).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// Loads weights from bytes in memory; `label` names them in errors.
    pub fn from_bytes(bytes: &[u8], label: impl AsRef<Path>) -> Result<Self> {
        let label = label.as_ref();
        let dev = Device::Cpu;
        let (config, tensors) = model::params::load_safetensors_bytes(bytes, label, &dev)?;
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
        model::params::save_safetensors(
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

#[cfg(test)]
mod tests {
    use super::Features;

    #[test]
    fn strongest_keeps_the_top_scores_in_order() {
        let f = Features {
            keypoints: vec![[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]],
            scores: vec![0.5, 0.9, 0.1, 0.9],
            descriptors: vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0],
            descriptor_dim: 2,
            image_size: (10, 10),
        };
        let s = f.strongest(2);
        assert_eq!(s.keypoints, vec![[1.0, 1.0], [3.0, 3.0]]);
        assert_eq!(s.descriptors, vec![2.0, 3.0, 6.0, 7.0]);
        assert_eq!(s.scores, vec![0.9, 0.9]);
        let s = f.strongest(3);
        assert_eq!(s.keypoints, vec![[0.0, 0.0], [1.0, 1.0], [3.0, 3.0]]);
        assert_eq!(f.strongest(10), f);
    }
}
