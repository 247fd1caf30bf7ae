//! `prepare`: the training cache of synthetic homography pairs (SIFT) or of DISK / ALIKED pairs
//! with the dense LightGlue teacher's targets (for `distill`).

use std::path::PathBuf;

use anyhow::{Result, bail};
use clustergnn::FeatureKind;
use clustergnn::data::synthetic::HomographyRanges;
use clustergnn::features::sift::SiftOptions;
use clustergnn::features::{Extractor, ExtractorSettings};
use clustergnn::model::lightglue::LightGlue;
use clustergnn::pretrained::{PretrainedKind, pretrained_path};
use clustergnn::train::{cache, distill};

use crate::common::{Shard, Size, follow, progress_bar};

/// Name prefixes of the training photos' multi-view scenes (real pairs for distillation).
const DEFAULT_REAL_SCENES: &str =
    "openmvg-sceaux,opensfm-lund,vggsfm-,hloc,superglue,lightglue,roma,imcui,pyslam";

/// Every this many photos one is held out for validation.
const VAL_EVERY: usize = 10;

/// Make the training cache: synthetic homography pairs of each photo with SIFT features
/// (resumable; every 10th photo is held out for validation).
#[derive(clap::Args)]
pub struct PrepareArgs {
    #[arg(long)]
    images: PathBuf,
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pairs_per_image: u32,
    #[arg(long)]
    out: PathBuf,
    /// Crop size WxH of both views (each side 16..=4096).
    #[arg(long, default_value = "640x480")]
    size: Size,
    #[arg(long, default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    max_keypoints: u32,
    /// Perspective of the random homographies: each corner moves by up to this fraction of
    /// the crop size, in [0, 0.5).
    #[arg(long, default_value_t = HomographyRanges::default().perspective)]
    perspective: f64,
    /// In-plane rotation of the random homographies, up to this many degrees either way.
    #[arg(long, default_value_t = HomographyRanges::default().max_rotation_deg)]
    max_rotation: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// `sift`, or `disk` / `aliked`: DISK / ALIKED-N16 features (pretrained, at the crop size;
    /// the real pairs' photos at the extractor's default 1024 px for ALIKED, as stored for
    /// DISK) with the targets of the dense pretrained LightGlue teacher, for `clustergnn
    /// distill`.
    #[arg(long, value_parser = crate::common::choice::<FeatureKind>(), default_value_t = FeatureKind::Sift)]
    features: FeatureKind,
    /// DISK / ALIKED: real pairs (teacher targets only) of consecutive photos (name order) whose
    /// name prefix before `__` starts with one of these, comma-separated; `none` for none.
    #[arg(long, default_value = DEFAULT_REAL_SCENES)]
    real_scenes: String,
    /// DISK / ALIKED: this job's share, I/N (0-based): photos and real pairs whose index is I modulo
    /// N, so that N jobs fill one cache together.
    #[arg(long, default_value = "0/1")]
    shard: Shard,
}

impl PrepareArgs {
    pub fn run(self) -> Result<()> {
        if !(0.0..0.5).contains(&self.perspective) || !(0.0..=180.0).contains(&self.max_rotation) {
            bail!("--perspective must be in [0, 0.5) and --max-rotation in [0, 180]");
        }
        let ranges = HomographyRanges {
            perspective: self.perspective,
            max_rotation_deg: self.max_rotation,
            ..HomographyRanges::default()
        };
        match self.features {
            FeatureKind::Disk => self.distill(ranges, "disk", PretrainedKind::LightGlueDisk),
            FeatureKind::Aliked => self.distill(ranges, "aliked", PretrainedKind::LightGlueAliked),
            FeatureKind::Sift => {
                if self.shard != Shard(0, 1) {
                    bail!("--shard is an option of `prepare --features disk|aliked`");
                }
                let opts = cache::PrepareOptions {
                    images: self.images,
                    out: self.out,
                    pairs_per_image: self.pairs_per_image as usize,
                    size: (self.size.0, self.size.1),
                    sift: SiftOptions {
                        max_keypoints: self.max_keypoints as usize,
                        ..SiftOptions::default()
                    },
                    ranges,
                    seed: self.seed,
                    val_every: VAL_EVERY,
                };
                let bar = progress_bar(0, "photos");
                let (written, skipped) = cache::prepare(&opts, follow(&bar))?;
                bar.finish_and_clear();
                println!("{written} photos prepared, {skipped} already done");
                Ok(())
            }
        }
    }

    fn distill(self, ranges: HomographyRanges, name: &str, teacher: PretrainedKind) -> Result<()> {
        let at = |resize: Option<u32>| {
            Extractor::named(
                name,
                &ExtractorSettings {
                    max_keypoints: self.max_keypoints as usize,
                    resize,
                    ..ExtractorSettings::default()
                },
            )
        };
        // The crops as they are; the real photos as the recipe of clustergnn-disk had them
        // (DISK: as stored) or at ALIKED's default size (its cost grows with the pixels).
        let synthetic = at(Some(0))?;
        let real = if name == "disk" {
            at(Some(0))?
        } else {
            at(None)?
        };
        let teacher =
            LightGlue::from_weights(&clustergnn::weights::open(&pretrained_path(teacher)?)?)?;
        let names = clustergnn::io::list_images(&self.images)?;
        let scenes: Vec<&str> = if self.real_scenes == "none" {
            vec![]
        } else {
            self.real_scenes
                .split(',')
                .filter(|s| !s.is_empty())
                .collect()
        };
        let opts = distill::DistillPrepare {
            images: self.images.clone(),
            out: self.out.clone(),
            pairs_per_image: self.pairs_per_image as usize,
            size: (self.size.0, self.size.1),
            ranges,
            seed: self.seed,
            val_every: VAL_EVERY,
            real_pairs: distill::consecutive_pairs(&names, &scenes),
            shard: (self.shard.0, self.shard.1),
        };
        let bar = progress_bar(0, "photos and real pairs");
        let (written, skipped) = distill::prepare(
            &opts,
            distill::DistillFeatures {
                synthetic: &synthetic,
                real: &real,
            },
            &teacher,
            follow(&bar),
        )?;
        bar.finish_and_clear();
        println!("{written} shards prepared, {skipped} already done");
        Ok(())
    }
}
