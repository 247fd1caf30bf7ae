//! LightGlue (Lindenberger et al., ICCV 2023) as a matcher: the pretrained DISK and ALIKED
//! networks and the shipped cluster-attention students `clustergnn-disk` and `clustergnn-aliked`. The network itself is
//! [`crate::model::lightglue`]; this file applies the user's options to it.

use std::path::Path;

use super::{Entry, Matcher, MatcherOptions};
use crate::error::Result;
use crate::model::lightglue::{ClusterOptions, LightGlue};
use crate::pretrained::{self, PretrainedKind};
use crate::types::{FeatureKind, Features, Matches};

/// The name of the pretrained LightGlue matcher for DISK features.
pub const LIGHTGLUE_DISK: &str = "lightglue-disk";

/// The name of the shipped cluster-attention LightGlue for DISK features
/// (`models/clustergnn-disk.safetensors`, see models/MODEL.md).
pub const CLUSTERGNN_DISK: &str = "clustergnn-disk";

/// The name of the shipped cluster-attention LightGlue for ALIKED-N16 features
/// (`models/clustergnn-aliked.safetensors`, see models/MODEL.md).
pub const CLUSTERGNN_ALIKED: &str = "clustergnn-aliked";

/// The name of the pretrained LightGlue matcher for ALIKED features.
pub const LIGHTGLUE_ALIKED: &str = "lightglue-aliked";

/// The options LightGlue takes.
const TAKES: &[&str] = &["threshold", "dense", "clusters"];

/// Pretrained dense LightGlue-DISK (`scripts/fetch-weights.sh` gets it).
pub const PRETRAINED_DISK: Entry = Entry {
    name: LIGHTGLUE_DISK,
    about: "pretrained LightGlue for DISK (scripts/fetch-weights.sh gets it)",
    features: Some(FeatureKind::Disk),
    load: |o| {
        let p = pretrained::pretrained_path(PretrainedKind::LightGlueDisk)?;
        Ok(Box::new(load_file(LIGHTGLUE_DISK, &p, o)?))
    },
};

/// Pretrained dense LightGlue-ALIKED (`scripts/fetch-weights.sh` gets it).
pub const PRETRAINED_ALIKED: Entry = Entry {
    name: LIGHTGLUE_ALIKED,
    about: "pretrained LightGlue for ALIKED-N16 (scripts/fetch-weights.sh gets it)",
    features: Some(FeatureKind::Aliked),
    load: |o| {
        let p = pretrained::pretrained_path(PretrainedKind::LightGlueAliked)?;
        Ok(Box::new(load_file(LIGHTGLUE_ALIKED, &p, o)?))
    },
};

/// The shipped LightGlue-DISK with trained cluster attention.
pub const SHIPPED_DISK: Entry = Entry {
    name: CLUSTERGNN_DISK,
    about: "the shipped cluster-attention LightGlue for DISK (models/MODEL.md)",
    features: Some(FeatureKind::Disk),
    load: |o| {
        let p = pretrained::shipped_path("clustergnn-disk.safetensors")?;
        Ok(Box::new(load_file(CLUSTERGNN_DISK, &p, o)?))
    },
};

/// The shipped LightGlue-ALIKED with trained cluster attention (distilled as clustergnn-disk).
pub const SHIPPED_ALIKED: Entry = Entry {
    name: CLUSTERGNN_ALIKED,
    about: "the shipped cluster-attention LightGlue for ALIKED-N16 (models/MODEL.md)",
    features: Some(FeatureKind::Aliked),
    load: |o| {
        let p = pretrained::shipped_path("clustergnn-aliked.safetensors")?;
        Ok(Box::new(load_file(CLUSTERGNN_ALIKED, &p, o)?))
    },
};

/// LightGlue weights from a file, with the options applied (those LightGlue does not take are
/// refused in the name of the matcher `name`).
pub fn load_file(name: &str, path: &Path, o: &MatcherOptions) -> Result<LightGlue> {
    o.refuse(name, TAKES)?;
    load_weights(name, &crate::weights::open(path)?, o)
}

/// [`load_file`] of weights already read.
pub fn load_weights(
    name: &str,
    w: &crate::weights::Weights,
    o: &MatcherOptions,
) -> Result<LightGlue> {
    o.refuse(name, TAKES)?;
    let net = LightGlue::from_weights(w)?;
    let mut c = net.config.clone();
    if let Some(t) = o.threshold {
        c.filter_threshold = t;
    }
    if o.dense {
        c = c.dense();
    }
    if let Some(r) = &o.clusters {
        // The stage layout needs the network's depth.
        let mut clusters = ClusterOptions::stages(r.from_layer, c.layers, &r.counts, r.centers);
        clusters.key_clusters = r.key_clusters;
        clusters.blocks = r.blocks;
        c.cluster = Some(clusters);
    }
    net.with_options(c)
}

impl Matcher for LightGlue {
    fn match_features(&self, f0: &Features, f1: &Features) -> Result<Matches> {
        super::check_match_size(f0.len(), f1.len(), 12, "lightglue")?;
        LightGlue::match_features(self, f0, f1)
    }

    fn fingerprint(&self) -> String {
        format!(
            "lightglue weights {} config {}",
            self.weights_hash,
            serde_json::to_string(&self.config).expect("serializes")
        )
    }

    fn descriptor_dim(&self) -> Option<usize> {
        Some(self.config.input_dim)
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}
