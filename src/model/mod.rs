//! The ClusterGNN matcher network and its SuperGlue-style sibling, as configurations of the same
//! blocks. Read in order: `config`, `encoder`, `attention`, `cluster`, `head`, `matcher`.

pub mod attention;
pub mod cluster;
pub mod config;
pub mod dense;
pub mod encoder;
pub mod head;
pub mod lightglue;
pub mod matcher;
pub mod ops;
pub mod params;

pub use crate::kernels::{Segment, Shape};
pub use config::{AttentionKind, ClusterStage, HeadKind, ModelConfig, PRESETS};
pub use matcher::{FeatureTensors, ForwardOutput, MatcherNet};

impl crate::types::Features {
    /// The features as tensors on `dev`.
    pub fn to_tensors(&self, dev: &candle_core::Device) -> crate::Result<FeatureTensors> {
        let n = self.len();
        let flat: Vec<f32> = self.keypoints.iter().flatten().copied().collect();
        Ok(FeatureTensors {
            keypoints: candle_core::Tensor::from_vec(flat, (n, 2), dev)?,
            scores: candle_core::Tensor::from_slice(&self.scores, n, dev)?,
            descriptors: candle_core::Tensor::from_slice(
                &self.descriptors,
                (n, self.descriptor_dim),
                dev,
            )?,
            image_size: self.image_size,
        })
    }
}
