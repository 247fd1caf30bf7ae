//! # clustergnn
//!
//! Learned sparse feature matching between two images with ClusterGNN (Shi et al., CVPR 2022),
//! LightGlue, and a SuperGlue-style complete-graph matcher built from the same blocks.
//!
//! ```no_run
//! use clustergnn::{FeatureKind, Features, matchers};
//! # fn main() -> clustergnn::Result<()> {
//! // The default matcher of SIFT features (the shipped model), by name as the CLI does;
//! // `matchers::ClusterGnn::from_file(path)` loads a model of your own.
//! let (_, matcher) = matchers::load_for(None, FeatureKind::Sift, &Default::default())?;
//! # let (f0, f1): (Features, Features) = unimplemented!();
//! let matches = matcher.match_features(&f0, &f1)?;
//! for (i, j, confidence) in matches.pairs() {
//!     println!("{i} <-> {j} ({confidence:.2})");
//! }
//! # Ok(()) }
//! ```
//!
//! The layers, bottom up: [`types`] (plain values) and [`error`]; [`model`] (the networks, one
//! file per section of the papers); [`matchers`] (every matcher behind one trait, by name);
//! [`features`], [`geometry`], [`data`]; then [`eval`], [`train`] and [`collection`].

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
pub(crate) mod kernels;
pub mod matchers;
pub mod model;
#[cfg(feature = "plot")]
pub mod plot;
pub mod train;
pub mod types;
#[cfg(feature = "plot")]
pub mod viz;
pub mod weights;

pub use error::{Error, Result};
pub use matchers::{BUILTIN_MODEL, ClusterGnn, Matcher, MatcherOptions};
pub use model::{HeadKind, ModelConfig};
pub use types::{FeatureKind, Features, Matches};
