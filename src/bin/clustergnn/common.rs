//! Options shared by several commands: the matcher, the features, shards and progress bars.

use anyhow::Result;
use clustergnn::FeatureKind;
use clustergnn::features::{Extractor, ExtractorSettings};
use clustergnn::matchers::{self, ClusterRequest, Matcher, MatcherOptions};
use clustergnn::model::lightglue::{CenterSource, ClusterBlocks};
use clustergnn::types::Choice;

/// The value parser of a library [`Choice`] (estimators, feature kinds, networks): its names as
/// clap's possible values, with their help, parsed by the library's own grammar.
pub fn choice<T: Choice + Clone + Send + Sync>() -> impl clap::builder::TypedValueParser<Value = T>
{
    use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
    PossibleValuesParser::new(
        T::CHOICES
            .iter()
            .map(|(_, name, help)| PossibleValue::new(*name).help(*help)),
    )
    .map(|name| T::from_name(&name).expect("clap checked that the name is listed"))
}

/// Where cluster centers come from (`--clusters`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Centers {
    /// Spherical k-means on each pair's own vectors.
    Kmeans,
    /// Centers stored with the weights (`clustergnn dev fit-centers`, or trained).
    Fitted,
}

/// The turn search: image 1 tried at several in-plane turns.
#[derive(clap::Args, Clone, Copy)]
pub struct TurnArgs {
    /// Try image 1 at this many in-plane turns, evenly over the circle (4: 0, 90, 180 and 270
    /// degrees; 8: every 45 degrees) and keep the one with the most geometric inliers;
    /// keypoints stay in the original pixels. 1 (the default): upright only. Up to 36; DISK and
    /// ALIKED are extracted again on each turned copy (one more network run per turn), SIFT
    /// turns its keypoints only. match-pairs and localize describe one keypoint set again at
    /// each turn, which takes 1, 2 or 4 with DISK and ALIKED.
    #[arg(long, default_value_t = 1)]
    pub rotations: usize,
}

#[derive(clap::Args, Clone)]
pub struct MatcherArgs {
    /// `clustergnn-sift` (the shipped model, for SIFT; the default with `--features sift`),
    /// `clustergnn-disk` (the shipped cluster-attention LightGlue, for DISK; the default with
    /// `--features disk`), `lightglue-disk` (pretrained dense LightGlue, for `--features disk`;
    /// scripts/fetch-weights.sh gets it), `clustergnn-aliked` (the shipped cluster-attention
    /// LightGlue for ALIKED; the default, with the default `--features aliked`),
    /// `lightglue-aliked` (pretrained LightGlue for ALIKED; scripts/fetch-weights.sh gets it),
    /// `nn` (mutual nearest neighbour) or a weights file.
    #[arg(long, visible_alias = "model")]
    pub matcher: Option<String>,
    /// Lowe's ratio test for `nn` (e.g. 0.8), in (0, 1].
    #[arg(long)]
    pub ratio: Option<f32>,
    /// Minimum confidence of a learned matcher's match, in [0, 1) (default: the model's own).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// LightGlue: run every layer on every keypoint (no early stop, no pruning).
    #[arg(long)]
    pub dense: bool,
    /// LightGlue: cluster-restricted attention from --cluster-from on.
    #[arg(long, value_enum)]
    pub clusters: Option<Centers>,
    /// LightGlue: first layer with cluster attention.
    #[arg(long, default_value_t = ClusterRequest::default().from_layer)]
    pub cluster_from: usize,
    /// LightGlue: cluster counts of the stages spread over the cluster layers.
    #[arg(long, value_delimiter = ',', default_values_t = ClusterRequest::default().counts)]
    pub cluster_counts: Vec<usize>,
    /// LightGlue: each key joins its this many best clusters.
    #[arg(long, default_value_t = ClusterRequest::default().key_clusters)]
    pub key_clusters: usize,
    /// LightGlue: the blocks with cluster attention.
    #[arg(long, value_parser = choice::<ClusterBlocks>(), default_value_t = ClusterBlocks::Both)]
    pub cluster_blocks: ClusterBlocks,
    /// LightGlue: k-means iterations for `--clusters kmeans`.
    #[arg(long, default_value_t = 5)]
    pub kmeans_iterations: usize,
}

impl MatcherArgs {
    pub fn options(&self) -> MatcherOptions {
        MatcherOptions {
            ratio: self.ratio,
            threshold: self.threshold,
            dense: self.dense,
            clusters: self.clusters.map(|c| ClusterRequest {
                centers: match c {
                    Centers::Kmeans => CenterSource::Kmeans {
                        iterations: self.kmeans_iterations,
                    },
                    Centers::Fitted => CenterSource::Fitted,
                },
                from_layer: self.cluster_from,
                counts: self.cluster_counts.clone(),
                key_clusters: self.key_clusters,
                blocks: self.cluster_blocks,
            }),
        }
    }

    /// The matcher for these features (the features' default when none was named) and its
    /// name; a built-in matcher is refused on features it was not trained for.
    pub fn build(&self, features: FeatureKind) -> Result<(String, Box<dyn Matcher>)> {
        Ok(matchers::load_for(
            self.matcher.as_deref(),
            features,
            &self.options(),
        )?)
    }

    /// The label of `name` with these options in summaries.
    pub fn label(&self, name: &str) -> String {
        let mut s = name.to_string();
        if let Some(r) = self.ratio {
            s += &format!(" (ratio {r})");
        }
        if let Some(t) = self.threshold {
            s += &format!(" (threshold {t})");
        }
        if self.dense {
            s += " (dense)";
        }
        if let Some(c) = self.clusters {
            let counts: Vec<String> = self.cluster_counts.iter().map(|c| c.to_string()).collect();
            s += &format!(
                " (clusters {} {} from layer {}, keys in {}, {})",
                match c {
                    Centers::Kmeans => "kmeans",
                    Centers::Fitted => "fitted",
                },
                counts.join(","),
                self.cluster_from,
                self.key_clusters,
                self.cluster_blocks
            );
        }
        s
    }
}

/// `--features`: the extractor registry's names, each with its line of help.
fn feature_names() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(
        clustergnn::features::registry::BUILTIN
            .iter()
            .map(|e| clap::builder::PossibleValue::new(e.name).help(e.about)),
    )
}

#[derive(clap::Args, Clone)]
pub struct FeatureArgs {
    /// Feature extractor (ALIKED-N16, the default, ships in models/; DISK and the other ALIKED
    /// variants come from scripts/fetch-weights.sh).
    #[arg(long, default_value = clustergnn::features::registry::DEFAULT, value_parser = feature_names())]
    pub features: String,
    /// Keep at most this many keypoints per image, strongest first.
    #[arg(long, default_value_t = clustergnn::features::DEFAULT_MAX_KEYPOINTS as u32, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub max_keypoints: u32,
    /// Resize images before detection so that the longer side is this: at most this for
    /// SIFT (default 3200, as COLMAP), exactly this for DISK and ALIKED (default 1024, as the
    /// originals); 0 keeps the stored size.
    #[arg(long, value_parser = clap::value_parser!(u32).range(0..=16384))]
    pub resize: Option<u32>,
    /// RootSIFT descriptors.
    #[arg(long)]
    pub root_sift: bool,
    /// SIFT's contrast threshold (OpenCV's, default 0.04); 0.02 is COLMAP's and finds about
    /// twice the keypoints. The shipped clustergnn-sift was trained at 0.04.
    #[arg(long)]
    pub contrast_threshold: Option<f64>,
    /// Take the pixels as stored, ignoring the images' EXIF orientation (applied by default,
    /// as OpenCV, COLMAP and photo viewers do).
    #[arg(long)]
    pub ignore_exif: bool,
    /// DISK and ALIKED: decode JPEGs at 1/2, 1/4 or 1/8 of their size (libjpeg's DCT scaling,
    /// OpenCV's IMREAD_REDUCED_COLOR_*) when that still covers --resize, then resize. Faster on
    /// large photos, but not the pixels the original pipelines saw (docs/speed.md).
    #[arg(long)]
    pub reduced_decode: bool,
}

impl FeatureArgs {
    /// The kind of features matchers see.
    pub fn kind(&self) -> FeatureKind {
        clustergnn::features::registry::entry(&self.features)
            .ok()
            .and_then(|e| e.kind)
            .expect("--features takes the built-in extractors, each of a kind")
    }

    pub fn extractor(&self) -> Result<Extractor> {
        Ok(Extractor::named(
            &self.features,
            &ExtractorSettings {
                max_keypoints: self.max_keypoints as usize,
                resize: self.resize,
                root_sift: self.root_sift,
                apply_exif: !self.ignore_exif,
                contrast_threshold: self.contrast_threshold,
                reduced_decode: self.reduced_decode,
            },
        )?)
    }
}

/// `I/N`, this job's share: items whose index is I modulo N.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard(pub usize, pub usize);

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (i, n): (usize, usize) = s
            .split_once('/')
            .and_then(|(i, n)| Some((i.parse().ok()?, n.parse().ok()?)))
            .ok_or_else(|| format!("`{s}` is not I/N"))?;
        if n == 0 || i >= n {
            return Err(format!("{i}/{n}: need 0 <= I < N"));
        }
        Ok(Shard(i, n))
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.0, self.1)
    }
}

/// `WxH` in pixels, each side in 16..=4096.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Size(pub u32, pub u32);

impl std::str::FromStr for Size {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (w, h): (u32, u32) = s
            .split_once('x')
            .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
            .ok_or_else(|| format!("`{s}` is not WxH"))?;
        if !(16..=4096).contains(&w) || !(16..=4096).contains(&h) {
            return Err(format!("{w}x{h}: each side must be in 16..=4096 pixels"));
        }
        Ok(Size(w, h))
    }
}

impl std::fmt::Display for Size {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.0, self.1)
    }
}

/// A progress bar counting `unit` (e.g. "pairs"), with elapsed and remaining time.
pub fn progress_bar(len: u64, unit: &str) -> indicatif::ProgressBar {
    let template = format!("{{bar:40}} {{pos}}/{{len}} {unit}, {{elapsed}} elapsed, {{eta}} left");
    let style = indicatif::ProgressStyle::with_template(&template)
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    indicatif::ProgressBar::new(len).with_style(style)
}

/// A progress callback `(done, total)` that drives `bar`.
pub fn follow(bar: &indicatif::ProgressBar) -> impl FnMut(usize, usize) + '_ {
    |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    }
}
