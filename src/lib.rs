//! # clustergnn
//!
//! Learned sparse feature matching between two images with ClusterGNN (Shi et al., CVPR 2022),
//! LightGlue, and a SuperGlue-style complete-graph matcher built from the same blocks.
//!
//! ```no_run
//! use clustergnn::prelude::*;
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

#[macro_use]
pub(crate) mod kernels;

pub mod alloc;
pub mod bench;
pub mod collection;
pub mod colmap_model;
pub mod convert;
pub mod data;
pub mod error;
pub mod eval;
pub mod features;
pub mod geometry;
pub mod image;
pub mod io;
pub mod localize;
pub mod matchers;
pub mod model;
#[cfg(feature = "plot")]
pub mod plot;
pub mod pretrained;
pub mod timings;
pub mod train;
pub mod turns;
pub mod types;
#[cfg(feature = "plot")]
pub mod viz;
pub mod weights;

// The public API a user needs, at the root: the values, the extractors, the matchers, the
// geometry. Everything else stays reachable through its module (model internals for research,
// eval/train/collection for the CLI's jobs), but these names are the ones the docs promise.
pub use error::{Error, Result};
pub use features::disk::{Disk, DiskOptions};
pub use features::sift::SiftOptions;
pub use features::{Extractor, load_features, save_features};
pub use geometry::{Estimate, Mat3, Pose, estimate_pose, ransac_homography};
pub use image::{GrayImage, RgbImage, load_gray, load_gray_with, load_rgb, load_rgb_with};
pub use matchers::{BUILTIN_MODEL, ClusterGnn, Matcher, MatcherOptions};
pub use model::{HeadKind, ModelConfig};
pub use types::{FeatureKind, Features, Matches};

/// One `use clustergnn::prelude::*;` for a program that extracts, matches and estimates:
///
/// ```
/// use clustergnn::prelude::*;
/// # fn main() -> clustergnn::Result<()> {
/// // A textured test image and a copy shifted 7 px right (in practice: `load_gray(path)?`).
/// let (w, h) = (160u32, 120u32);
/// let tex = |x: f32, y: f32| 127.0 + 60.0 * (x * 0.21).sin() * (y * 0.17).cos()
///     + 60.0 * ((x * 0.05 + y * 0.09).sin() * 3.0).sin();
/// let img = |dx: f32| GrayImage { width: w, height: h, data: (0..w * h)
///     .map(|i| tex((i % w) as f32 - dx, (i / w) as f32)).collect() };
/// let sift = Extractor::Sift(SiftOptions::default());
/// let (f0, f1) = (sift.extract(&img(0.0))?, sift.extract(&img(7.0))?);
/// let nn = matchers::load("nn", &MatcherOptions::default())?;
/// let m = nn.match_features(&f0, &f1)?;
/// let (p0, p1): (Vec<[f64; 2]>, Vec<[f64; 2]>) = m.pairs().into_iter().map(|(i, j, _)| {
///     let (a, b) = (f0.keypoints[i], f1.keypoints[j]);
///     ([a[0] as f64, a[1] as f64], [b[0] as f64, b[1] as f64])
/// }).unzip();
/// let fit = ransac_homography(&p0, &p1, 1.0, 0).expect("a consensus");
/// assert!((fit.model[0][2] / fit.model[2][2] - 7.0).abs() < 0.5, "{:?}", fit.model);
/// # Ok(()) }
/// ```
pub mod prelude {
    pub use crate::matchers::{self, ClusterGnn, Matcher, MatcherOptions};
    pub use crate::{
        Disk, DiskOptions, Error, Estimate, Extractor, FeatureKind, Features, GrayImage, Matches,
        Pose, Result, SiftOptions, estimate_pose, load_gray, load_rgb, ransac_homography,
    };
}
