//! The extractors by name, shaped like the matchers' registry: each entry says what it is, the
//! kind of features matchers are trained on, which of [`ExtractorSettings`]' extractor-specific
//! options it takes, and how it is built. The CLI's `--features` choices and Python's names
//! come from here.
//!
//! A new extractor is one file (a type implementing [`ExtractFeatures`]) plus one line: in
//! [`BUILTIN`] for the library's own, or a [`register`] call for a program's own.

use std::sync::{Arc, RwLock};

use super::{Extractor, ExtractorSettings, aliked, disk, sift};
use crate::error::{Error, Result};
use crate::image::{GrayImage, RgbImage};
use crate::types::{FeatureKind, Features};

/// An extractor's registry entry.
#[derive(Debug)]
pub struct ExtractorEntry {
    /// The name `--features` and Python's `features=` take.
    pub name: &'static str,
    /// One line for the CLI's help.
    pub about: &'static str,
    /// The features matchers are trained on (None: only matchers that take any features, `nn`).
    pub kind: Option<FeatureKind>,
    /// The extractor-specific options of [`ExtractorSettings`] it takes: `root_sift`,
    /// `contrast_threshold`, `reduced_decode` (every extractor takes `max_keypoints`, `resize` and `apply_exif`).
    pub takes: &'static [&'static str],
    /// Whether its descriptors turn with the image (SIFT's orientation): a turn search
    /// ([`crate::turns`]) then only turns the keypoints, at any angle; the others are
    /// extracted or described again on each turned copy. (ALIKED-N16rot, trained with
    /// rotations, is not: moved keypoints with its upright descriptors score 0 on half-turned
    /// dev pairs.)
    pub rotation_invariant: bool,
    /// Builds the extractor with the settings (already checked against `takes`).
    pub build: fn(&ExtractorSettings) -> Result<Extractor>,
}

/// An extractor outside the built-in ones: what [`Extractor::Custom`] holds.
pub trait ExtractFeatures: Send + Sync + std::fmt::Debug {
    /// Its registry name.
    fn name(&self) -> &'static str;
    /// The version of its output, recorded in feature files (bump it whenever a change moves
    /// keypoints or descriptors).
    fn version(&self) -> &'static str;
    /// Its options, recorded in feature files: two feature sets are interchangeable only when
    /// name, version and options are equal.
    fn options(&self) -> serde_json::Value;
    /// Whether image files' EXIF orientation is applied before detection.
    fn apply_exif(&self) -> bool {
        true
    }
    /// The features matchers are trained on (None: only `nn`-like matchers apply).
    fn kind(&self) -> Option<FeatureKind> {
        None
    }
    /// Features of a gray image (values 0..255), keypoints in its pixel frame.
    fn extract(&self, img: &GrayImage) -> Result<Features>;
    /// Features of a colour image (0..1); by default its gray as [`Extractor::extract_rgb`]
    /// gives SIFT.
    fn extract_rgb(&self, img: &RgbImage) -> Result<Features> {
        self.extract(&super::gray_of(img)?)
    }
}

fn sift_entry(s: &ExtractorSettings) -> Result<Extractor> {
    Ok(Extractor::Sift(sift::SiftOptions {
        max_keypoints: s.max_keypoints,
        resize: s.resize_or(sift::SiftOptions::default().resize),
        root_sift: s.root_sift,
        apply_exif: s.apply_exif,
        contrast_threshold: s
            .contrast_threshold
            .unwrap_or(sift::DEFAULT_CONTRAST_THRESHOLD),
        ..sift::SiftOptions::default()
    }))
}

fn disk_entry(s: &ExtractorSettings) -> Result<Extractor> {
    Ok(Extractor::Disk(
        Arc::new(disk::Disk::pretrained()?),
        disk::DiskOptions {
            max_keypoints: s.max_keypoints,
            resize: s.resize_or(disk::DiskOptions::default().resize),
            apply_exif: s.apply_exif,
            reduced_decode: s.reduced_decode,
            ..disk::DiskOptions::default()
        },
    ))
}

fn aliked_entry(v: aliked::AlikedVariant, s: &ExtractorSettings) -> Result<Extractor> {
    Ok(Extractor::Aliked(
        Arc::new(aliked::Aliked::pretrained(v)?),
        aliked::AlikedOptions {
            max_keypoints: s.max_keypoints,
            resize: s.resize_or(aliked::AlikedOptions::default().resize),
            apply_exif: s.apply_exif,
            reduced_decode: s.reduced_decode,
            ..aliked::AlikedOptions::default()
        },
    ))
}

/// The extractor used when the user names none (`match`, `match-pairs`, `eval`, `localize`, the
/// Python package): ALIKED-N16, whose weights ship in `models/`, with its default matcher
/// `clustergnn-aliked`. Chosen by measurement (README, "Which pipeline"; docs/geometry.md):
/// against SIFT + clustergnn-sift on the owner's hidden sets pose AUC@10 74.8 against 67.9, on
/// the dev sets pose AUC@10 39.7 against 37.5 and homography AUC@5 px 40.4 against 30.5, and
/// two 8 Mpx photos matched in 4.3-4.4 s against 5.6-6.2 s with a quarter of the memory.
pub const DEFAULT: &str = "aliked";

/// The library's extractors, in the order the CLI lists them.
pub const BUILTIN: &[ExtractorEntry] = &[
    ExtractorEntry {
        name: "sift",
        about: "SIFT (ours, OpenCV 4's algorithm)",
        kind: Some(FeatureKind::Sift),
        takes: &["root_sift", "contrast_threshold"],
        rotation_invariant: true,
        build: sift_entry,
    },
    ExtractorEntry {
        name: "disk",
        about: "DISK (pretrained; scripts/fetch-weights.sh gets it)",
        kind: Some(FeatureKind::Disk),
        takes: &["reduced_decode"],
        rotation_invariant: false,
        build: disk_entry,
    },
    ExtractorEntry {
        name: "aliked",
        about: "ALIKED-N16 (pretrained; LightGlue-ALIKED's features)",
        kind: Some(FeatureKind::Aliked),
        takes: &["reduced_decode"],
        rotation_invariant: false,
        build: |s| aliked_entry(aliked::AlikedVariant::N16, s),
    },
    ExtractorEntry {
        name: "aliked-n16rot",
        about: "ALIKED-N16 trained with rotations",
        kind: Some(FeatureKind::Aliked),
        takes: &["reduced_decode"],
        rotation_invariant: false,
        build: |s| aliked_entry(aliked::AlikedVariant::N16Rot, s),
    },
    ExtractorEntry {
        name: "aliked-n32",
        about: "ALIKED-N16 with 32 sample positions",
        kind: Some(FeatureKind::Aliked),
        takes: &["reduced_decode"],
        rotation_invariant: false,
        build: |s| aliked_entry(aliked::AlikedVariant::N32, s),
    },
    ExtractorEntry {
        name: "aliked-t16",
        about: "ALIKED's tiny network (64-d descriptors)",
        kind: Some(FeatureKind::Aliked),
        takes: &["reduced_decode"],
        rotation_invariant: false,
        build: |s| aliked_entry(aliked::AlikedVariant::T16, s),
    },
];

/// Names that stand for a registry name (the package's own name of ALIKED-N16).
const ALIASES: &[(&str, &str)] = &[("aliked-n16", "aliked")];

static REGISTERED: RwLock<Vec<&'static ExtractorEntry>> = RwLock::new(Vec::new());

/// Adds an extractor of the program's own to the registry (refused if the name is taken).
pub fn register(entry: &'static ExtractorEntry) -> Result<()> {
    let mut r = REGISTERED.write().unwrap_or_else(|e| e.into_inner());
    if BUILTIN
        .iter()
        .chain(r.iter().copied())
        .any(|e| e.name == entry.name)
        || ALIASES.iter().any(|(a, _)| *a == entry.name)
    {
        return Err(Error::InvalidInput(format!(
            "an extractor named `{}` is already registered",
            entry.name
        )));
    }
    r.push(entry);
    Ok(())
}

/// Every extractor: the built-in ones, then the registered ones.
pub fn entries() -> Vec<&'static ExtractorEntry> {
    let r = REGISTERED.read().unwrap_or_else(|e| e.into_inner());
    BUILTIN.iter().chain(r.iter().copied()).collect()
}

/// The extractor called `name` (or an alias of it); an unknown name is refused with the list.
pub fn entry(name: &str) -> Result<&'static ExtractorEntry> {
    let known = ALIASES
        .iter()
        .find(|(a, _)| *a == name)
        .map_or(name, |(_, n)| n);
    entries()
        .into_iter()
        .find(|e| e.name == known)
        .ok_or_else(|| {
            Error::InvalidInput(format!(
                "unknown features `{name}` (available: {})",
                names().join(", ")
            ))
        })
}

/// The names of [`entries`], for messages.
pub fn names() -> Vec<&'static str> {
    entries().iter().map(|e| e.name).collect()
}
