//! The plain values every layer shares: one image's [`Features`], a pair's [`Matches`], and the
//! [`FeatureKind`] a matcher was trained on, and the features as tensors ([`FeatureTensors`]).
//! Nothing here depends on another module but the
//! error type.

use candle_core::Tensor;

use crate::error::{Error, Result};

/// A closed set of named values (estimators, feature kinds, networks, ...): the one grammar of
/// their names, for the CLI and Python alike. The CLI lists [`Choice::CHOICES`] as its possible
/// values and parses with [`Choice::from_name`]; so does Python.
pub trait Choice: Sized + Copy + PartialEq + 'static {
    /// What the names name, for messages (`estimator`, `features`).
    const WHAT: &'static str;
    /// Every value with its name and one line of help, in the order they are listed.
    const CHOICES: &'static [(Self, &'static str, &'static str)];

    /// The value's name.
    fn name(self) -> &'static str {
        Self::CHOICES
            .iter()
            .find(|(v, _, _)| *v == self)
            .map(|(_, n, _)| *n)
            .expect("every value is listed in CHOICES")
    }

    /// The value named `s`, or an error listing the names.
    fn from_name(s: &str) -> Result<Self> {
        Self::CHOICES
            .iter()
            .find(|(_, n, _)| *n == s)
            .map(|(v, _, _)| *v)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::CHOICES.iter().map(|(_, n, _)| *n).collect();
                Error::InvalidInput(format!(
                    "unknown {} `{s}` (available: {})",
                    Self::WHAT,
                    names.join(", ")
                ))
            })
    }
}

/// The feature extractors a matcher can be trained on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FeatureKind {
    /// SIFT (OpenCV-style, 128-d).
    Sift,
    /// DISK (pretrained depth model, 128-d).
    Disk,
    /// ALIKED (pretrained, 128-d for N16; the variant is the extractor's option).
    Aliked,
}

impl Choice for FeatureKind {
    const WHAT: &'static str = "features";
    const CHOICES: &'static [(Self, &'static str, &'static str)] = &[
        (Self::Sift, "sift", "SIFT (OpenCV's algorithm, 128-d)"),
        (
            Self::Disk,
            "disk",
            "DISK (the pretrained depth model, 128-d)",
        ),
        (
            Self::Aliked,
            "aliked",
            "ALIKED (pretrained; N16 gives 128-d)",
        ),
    ];
}

impl FeatureKind {
    /// The name on the command line and in files: `sift`, `disk`, `aliked`.
    pub fn name(self) -> &'static str {
        Choice::name(self)
    }
}

impl std::fmt::Display for FeatureKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(crate::types::Choice::name(*self))
    }
}

impl std::str::FromStr for FeatureKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        crate::types::Choice::from_name(s)
    }
}

/// Whether index pairs `[i, j]` are one-to-one: no keypoint of either image in two of them
/// (what every matcher here gives, and what result files are checked for).
pub fn one_to_one(matches: &[[usize; 2]]) -> bool {
    let mut seen0 = std::collections::HashSet::new();
    let mut seen1 = std::collections::HashSet::new();
    matches
        .iter()
        .all(|&[a, b]| seen0.insert(a) && seen1.insert(b))
}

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
        self.select(&keep)
    }

    /// The keypoints `keep` (indices, in that order) with their scores and descriptors.
    pub fn select(&self, keep: &[usize]) -> Features {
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
}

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

impl Features {
    /// The features as tensors on `dev`.
    pub fn to_tensors(&self, dev: &candle_core::Device) -> Result<FeatureTensors> {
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

/// A pair's matches, from both images' sides (always mutual: `matches0[i] == Some(j)` exactly
/// when `matches1[j] == Some(i)`; [`Matches::insert`] keeps it so).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Matches {
    /// For each keypoint of image 0, its match in image 1.
    pub matches0: Vec<Option<usize>>,
    /// Confidence of each image-0 keypoint's match (0 where unmatched).
    pub scores0: Vec<f32>,
    /// For each keypoint of image 1, its match in image 0.
    pub matches1: Vec<Option<usize>>,
    /// Confidence of each image-1 keypoint's match (0 where unmatched).
    pub scores1: Vec<f32>,
}

impl Matches {
    /// No matches between `n` and `m` keypoints.
    pub fn empty(n: usize, m: usize) -> Self {
        Self {
            matches0: vec![None; n],
            scores0: vec![0.0; n],
            matches1: vec![None; m],
            scores1: vec![0.0; m],
        }
    }

    /// Records the mutual match `i <-> j` with `confidence` on both sides. Callers match each
    /// `i` and each `j` at most once (a mutual check or a one-to-one assignment).
    pub fn insert(&mut self, i: usize, j: usize, confidence: f32) {
        debug_assert!(self.matches0[i].is_none() && self.matches1[j].is_none());
        self.matches0[i] = Some(j);
        self.scores0[i] = confidence;
        self.matches1[j] = Some(i);
        self.scores1[j] = confidence;
    }

    /// The matches as (index in image 0, index in image 1, confidence).
    pub fn pairs(&self) -> Vec<(usize, usize, f32)> {
        self.matches0
            .iter()
            .enumerate()
            .filter_map(|(i, m)| m.map(|j| (i, j, self.scores0[i])))
            .collect()
    }

    /// The same matches seen from image 1's side (image 1 becomes image 0).
    pub fn swapped(self) -> Matches {
        Matches {
            matches0: self.matches1,
            scores0: self.scores1,
            matches1: self.matches0,
            scores1: self.scores0,
        }
    }

    /// Number of matches.
    pub fn len(&self) -> usize {
        self.matches0.iter().filter(|m| m.is_some()).count()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::{Features, Matches};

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

    #[test]
    fn insert_keeps_both_sides_mutual() {
        let mut m = Matches::empty(3, 2);
        m.insert(2, 0, 0.7);
        m.insert(0, 1, 0.4);
        assert_eq!(m.matches0, vec![Some(1), None, Some(0)]);
        assert_eq!(m.matches1, vec![Some(2), Some(0)]);
        assert_eq!(m.scores1, vec![0.7, 0.4]);
        assert_eq!(m.pairs(), vec![(0, 1, 0.4), (2, 0, 0.7)]);
        assert_eq!(m.len(), 2);
    }
}
