//! Every matcher in one place: the [`Matcher`] trait, the options a user can give, and the
//! registry by name that the evaluation, the collection tools and the command line share.
//!
//! A new matcher is one file here (its type, `impl Matcher`, and an [`Entry`]) plus one line in
//! [`REGISTRY`].

pub mod clustergnn;
pub mod lightglue;
pub mod nn;

use std::path::Path;

pub use clustergnn::{BUILTIN_MODEL, ClusterGnn};
pub use lightglue::{CLUSTERGNN_ALIKED, CLUSTERGNN_DISK, LIGHTGLUE_ALIKED, LIGHTGLUE_DISK};
pub use nn::Nn;

use crate::error::{Error, Result};
use crate::model::lightglue::{CenterSource, ClusterBlocks};
use crate::types::{FeatureKind, Features, Matches};

/// What matches the features of a pair of images.
pub trait Matcher: Send + Sync {
    /// Matches two images' features (mutual: each keypoint at most once).
    fn match_features(&self, f0: &Features, f1: &Features) -> Result<Matches>;

    /// Everything its matches depend on (kind, weights' hash, configuration and options), as
    /// one line: results record it, and a rerun with another fingerprint redoes them.
    fn fingerprint(&self) -> String;

    /// The descriptor size the matcher was trained on (`None`: any size).
    fn descriptor_dim(&self) -> Option<usize> {
        None
    }

    /// The concrete matcher, for tools that need one kind (e.g. LightGlue's benchmark).
    fn as_any(&self) -> &dyn std::any::Any;
}

/// A matcher known by name.
pub struct Entry {
    /// The name users give (`--matcher NAME`).
    pub name: &'static str,
    /// One line for help texts.
    pub about: &'static str,
    /// The features it was trained on (`None`: any descriptors). The first entry of a kind is
    /// that kind's default matcher.
    pub features: Option<FeatureKind>,
    /// Builds it with the user's options (refusing the options it does not take).
    pub load: fn(&MatcherOptions) -> Result<Box<dyn Matcher>>,
}

/// The named matchers, defaults first.
pub static REGISTRY: &[Entry] = &[
    clustergnn::SHIPPED,
    lightglue::SHIPPED_DISK,
    lightglue::PRETRAINED_DISK,
    lightglue::SHIPPED_ALIKED,
    lightglue::PRETRAINED_ALIKED,
    nn::ENTRY,
];

/// Cluster-restricted attention requested for a LightGlue network, whose depth places the
/// stages.
#[derive(Debug, Clone, PartialEq)]
pub struct ClusterRequest {
    pub centers: CenterSource,
    /// First layer with cluster attention.
    pub from_layer: usize,
    /// Cluster counts of the stages, spread over the cluster layers.
    pub counts: Vec<usize>,
    /// Each key joins its this many best clusters.
    pub key_clusters: usize,
    pub blocks: ClusterBlocks,
}

impl Default for ClusterRequest {
    /// The paper's stages 16, 32, 64, 128 from layer 3, centers stored with the weights.
    fn default() -> Self {
        Self {
            centers: CenterSource::Fitted,
            from_layer: 3,
            counts: vec![16, 32, 64, 128],
            key_clusters: 1,
            blocks: ClusterBlocks::Both,
        }
    }
}

/// The options a user can give a matcher; each matcher refuses those it does not take.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MatcherOptions {
    /// Lowe's ratio test (`nn`), in (0, 1].
    pub ratio: Option<f32>,
    /// Minimum match confidence of a learned matcher, in [0, 1).
    pub threshold: Option<f32>,
    /// LightGlue: every layer on every keypoint (no early stop, no pruning).
    pub dense: bool,
    /// LightGlue: cluster-restricted attention.
    pub clusters: Option<ClusterRequest>,
}

impl MatcherOptions {
    /// The names of the options that are set.
    fn given(&self) -> Vec<&'static str> {
        let mut v = Vec::new();
        if self.ratio.is_some() {
            v.push("ratio");
        }
        if self.threshold.is_some() {
            v.push("threshold");
        }
        if self.dense {
            v.push("dense");
        }
        if self.clusters.is_some() {
            v.push("clusters");
        }
        v
    }

    /// Checks the values, and that `matcher` takes every option given (`takes`).
    pub fn refuse(&self, matcher: &str, takes: &[&str]) -> Result<()> {
        if let Some(o) = self.given().into_iter().find(|o| !takes.contains(o)) {
            let takes = if takes.is_empty() {
                "no options".to_string()
            } else {
                takes
                    .iter()
                    .map(|t| format!("`{t}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            return Err(Error::InvalidInput(format!(
                "option `{o}` is not one that `{matcher}` takes (its options: {takes})"
            )));
        }
        if let Some(r) = self.ratio
            && !(r > 0.0 && r <= 1.0)
        {
            return Err(Error::InvalidInput(format!(
                "option `ratio` {r}: the ratio test needs a ratio in (0, 1]"
            )));
        }
        if let Some(t) = self.threshold
            && !(0.0..1.0).contains(&t)
        {
            return Err(Error::InvalidInput(format!(
                "option `threshold` {t}: a match confidence threshold is in [0, 1)"
            )));
        }
        if let Some(c) = &self.clusters {
            if c.counts.is_empty() || c.counts.contains(&0) {
                return Err(Error::InvalidInput(
                    "cluster counts must be positive, at least one".into(),
                ));
            }
            if !(1..=8).contains(&c.key_clusters) {
                return Err(Error::InvalidInput(format!(
                    "keys join 1 to 8 clusters, not {}",
                    c.key_clusters
                )));
            }
            if let CenterSource::Kmeans { iterations } = c.centers
                && !(1..=1000).contains(&iterations)
            {
                return Err(Error::InvalidInput(format!(
                    "k-means iterations must be in 1..=1000, not {iterations}"
                )));
            }
        }
        Ok(())
    }
}

/// The most memory a matcher's (n x m) matrices may take for one pair.
pub const MAX_MATCH_BYTES: u64 = 8 << 30;

/// Refuses a pair whose `n x m` matrices at `bytes_per_cell` would exceed [`MAX_MATCH_BYTES`]
/// (measured: LightGlue's peak at 8192 x 8192 keypoints is about 10 bytes per cell), before any
/// of it is allocated.
pub fn check_match_size(n: usize, m: usize, bytes_per_cell: u64, matcher: &str) -> Result<()> {
    let need = n as u64 * m as u64 * bytes_per_cell;
    if need > MAX_MATCH_BYTES {
        return Err(Error::InvalidInput(format!(
            "`{matcher}` on {n} x {m} keypoints needs about {:.1} GB for its score matrices \
             (limit {} GB): keep fewer keypoints (option `max_keypoints`)",
            need as f64 / 1e9,
            MAX_MATCH_BYTES >> 30
        )));
    }
    Ok(())
}

/// The registry's entry called `name`.
pub fn entry(name: &str) -> Option<&'static Entry> {
    REGISTRY.iter().find(|e| e.name == name)
}

/// The default matcher of `features`.
pub fn default_for(features: FeatureKind) -> &'static Entry {
    REGISTRY
        .iter()
        .find(|e| e.features == Some(features))
        .or_else(|| REGISTRY.iter().find(|e| e.features.is_none()))
        .expect("the registry has a matcher for any features")
}

/// Loads a named matcher, or a weights file (ClusterGNN's, or LightGlue's: their metadata says
/// which).
pub fn load(name: &str, options: &MatcherOptions) -> Result<Box<dyn Matcher>> {
    if let Some(e) = entry(name) {
        return (e.load)(options);
    }
    let p = Path::new(name);
    if p.exists() {
        // Opened once; its metadata says which network it is.
        let w = crate::weights::open(p)?;
        if w.network().is_ok_and(|(network, _)| network == "lightglue") {
            return Ok(Box::new(lightglue::load_weights(name, &w, options)?));
        }
        return Ok(Box::new(
            ClusterGnn::from_weights(&w)?.with_options(name, options)?,
        ));
    }
    Err(Error::InvalidInput(format!(
        "unknown matcher `{name}`: give {}, or the path of a weights file",
        REGISTRY
            .iter()
            .map(|e| format!("`{}`", e.name))
            .collect::<Vec<_>>()
            .join(", ")
    )))
}

/// The default matcher of the extractor registered as `extractor` (`sift`, `aliked-n32`, ...):
/// the default of its features' kind, or a matcher that takes any features (`nn`) when no
/// matcher was trained on them.
pub fn default_for_extractor(extractor: &str) -> Result<&'static Entry> {
    let e = crate::features::registry::entry(extractor)?;
    Ok(match e.kind {
        Some(kind) => default_for(kind),
        None => REGISTRY
            .iter()
            .find(|e| e.features.is_none())
            .expect("the registry has a matcher for any features"),
    })
}

/// The matcher for `features`: `name` if given (refused if it was trained on other features),
/// else the features' default.
pub fn load_for(
    name: Option<&str>,
    features: FeatureKind,
    options: &MatcherOptions,
) -> Result<(String, Box<dyn Matcher>)> {
    let name = name.unwrap_or(default_for(features).name);
    if let Some(e) = entry(name)
        && let Some(want) = e.features
        && want != features
    {
        return Err(Error::InvalidInput(format!(
            "`{name}` was trained on {want} features; choose them with option `features` (`{want}`)"
        )));
    }
    Ok((name.to_string(), load(name, options)?))
}

/// An error unless the matcher registered as `name` takes the features of the extractor
/// named `extractor` (a matcher trained on one kind refuses the others', and those of
/// extractors we do not have, e.g. hloc's `superpoint`; a weights file or `nn` takes any).
pub fn check_extractor(name: &str, extractor: &str) -> Result<()> {
    let have = crate::features::registry::entry(extractor)
        .ok()
        .and_then(|e| e.kind);
    match trained_on(name) {
        Some(want) if have != Some(want) => Err(Error::InvalidInput(format!(
            "`{name}` was trained on {want} features, and these are {extractor}'s; extract \
             them with `{want}`, or choose a matcher of {extractor}'s features"
        ))),
        _ => Ok(()),
    }
}

/// The kind of features the matcher registered as `name` was trained on (None: any, or not a
/// registered name).
pub fn trained_on(name: &str) -> Option<FeatureKind> {
    entry(name).and_then(|e| e.features)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registry_names_are_unique_and_every_kind_has_a_default() {
        for (i, e) in REGISTRY.iter().enumerate() {
            assert!(
                REGISTRY[i + 1..].iter().all(|o| o.name != e.name),
                "{}",
                e.name
            );
        }
        assert_eq!(default_for(FeatureKind::Sift).name, BUILTIN_MODEL);
        assert_eq!(default_for(FeatureKind::Disk).name, CLUSTERGNN_DISK);
        // Shipped, so that the default pipeline needs no download.
        assert_eq!(
            default_for(FeatureKind::Aliked).name,
            lightglue::CLUSTERGNN_ALIKED
        );
        let kind = crate::features::registry::entry(crate::features::registry::DEFAULT)
            .unwrap()
            .kind
            .unwrap();
        assert_eq!(default_for(kind).name, lightglue::CLUSTERGNN_ALIKED);
    }

    #[test]
    fn options_a_matcher_does_not_take_are_refused() {
        let o = MatcherOptions {
            threshold: Some(0.2),
            ..Default::default()
        };
        let e = load("nn", &o).err().unwrap().to_string();
        assert!(
            e.contains("option `threshold` is not one that `nn` takes"),
            "{e}"
        );
        let o = MatcherOptions {
            ratio: Some(f32::NAN),
            ..Default::default()
        };
        assert!(load("nn", &o).err().unwrap().to_string().contains("(0, 1]"));
        let o = MatcherOptions {
            threshold: Some(2.0),
            ..Default::default()
        };
        assert!(load(BUILTIN_MODEL, &o).is_err());
        let e = load_for(Some(BUILTIN_MODEL), FeatureKind::Disk, &Default::default())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("option `features` (`sift`)"), "{e}");
        let e = load("no-such-matcher", &Default::default())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("`nn`") && e.contains("weights file"), "{e}");
    }

    #[test]
    fn pairs_too_large_for_memory_are_refused_before_allocation() {
        let f = |n: usize| Features {
            keypoints: vec![[0.0, 0.0]; n],
            scores: vec![0.5; n],
            descriptors: vec![0.1; n * 2],
            descriptor_dim: 2,
            image_size: (10, 10),
        };
        // 60 000 x 60 000 cells at 4 bytes: 14 GB.
        let e = Nn { ratio: None }
            .match_features(&f(60_000), &f(60_000))
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("option `max_keypoints`") && e.contains("14.4 GB"),
            "{e}"
        );
        assert!(check_match_size(8192, 8192, 12, "x").is_ok());
    }

    #[test]
    fn the_builtin_model_loads_by_name_with_its_threshold() {
        let o = MatcherOptions {
            threshold: Some(0.5),
            ..Default::default()
        };
        let (name, m) = load_for(None, FeatureKind::Sift, &o).unwrap();
        assert_eq!(name, BUILTIN_MODEL);
        let m = m.as_any().downcast_ref::<ClusterGnn>().unwrap();
        assert_eq!(m.threshold(), 0.5);
    }
}
