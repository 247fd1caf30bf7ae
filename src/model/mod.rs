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
pub use crate::types::FeatureTensors;
pub use config::{AttentionKind, ClusterStage, HeadKind, ModelConfig, PRESETS};
pub use matcher::{ForwardOutput, MatcherNet};
