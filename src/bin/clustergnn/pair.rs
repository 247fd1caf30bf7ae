//! `match` (two images) and `extract` (one image's features).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clustergnn::eval::PairResult;

use clustergnn::io::check_output;
use clustergnn::timings::stage;

use crate::common::{FeatureArgs, MatcherArgs, TurnArgs};

/// Match two images: features, then the matcher; prints a one-line summary.
#[derive(clap::Args)]
pub struct MatchArgs {
    image0: PathBuf,
    image1: PathBuf,
    #[command(flatten)]
    m: MatcherArgs,
    #[command(flatten)]
    f: FeatureArgs,
    #[command(flatten)]
    t: TurnArgs,
    /// Write keypoints, matches and scores (original pixels) as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Draw both images with the matches, coloured by confidence, into this PNG.
    #[arg(long)]
    viz: Option<PathBuf>,
    /// Replace an existing `--out` or `--viz` file that clustergnn did not write (its own are
    /// replaced anyway; an input never is).
    #[arg(long)]
    overwrite: bool,
    /// Print the time of each stage (decoding, resizing, the extractor's layers, the matcher's
    /// layers and head) after the summary.
    #[arg(long)]
    timings: bool,
}

impl MatchArgs {
    pub fn run(self) -> Result<()> {
        let inputs = [self.image0.as_path(), self.image1.as_path()];
        if let Some(p) = &self.out {
            check_output(p, "out", &inputs, self.overwrite, is_pair_result)?;
        }
        if let Some(p) = &self.viz {
            clustergnn::viz::check_picture_name(p)?;
            check_output(
                p,
                "viz",
                &inputs,
                self.overwrite,
                clustergnn::io::is_our_png,
            )?;
            if self
                .out
                .as_ref()
                .is_some_and(|o| o == p || clustergnn::io::same_file(o, p))
            {
                anyhow::bail!("--out and --viz name one file ({}); give two", p.display());
            }
        }
        if self.timings {
            clustergnn::timings::enable();
        }
        // The matcher's weights load while the images are decoded (the extractor's, small,
        // first: the features need it).
        let extractor = stage("load models", || self.f.extractor())?;
        clustergnn::turns::check_turns(self.t.rotations, &extractor, false)?;
        let t = Instant::now();
        let images = [self.image0.as_path(), self.image1.as_path()];
        let (features, matcher) = stage("features", || {
            extractor.extract_files_beside(&images, || {
                stage("load models", || self.m.build(self.f.kind()))
            })
        });
        let t_features = t.elapsed();
        let (name, matcher) = matcher?;
        let [f0, f1]: [_; 2] = features?.try_into().expect("two images, two feature sets");
        let t = Instant::now();
        let source = clustergnn::turns::Source::Extract {
            extractor: &extractor,
            image1: &self.image1,
        };
        let turned = stage("matching", || {
            clustergnn::turns::match_turned(
                matcher.as_ref(),
                &f0,
                &f1,
                source,
                self.t.rotations,
                clustergnn::eval::RANSAC_SEED,
            )
        })?;
        let t_match = t.elapsed();
        let stages = clustergnn::timings::take();
        let matches = turned.matches;
        let f1 = turned.features1.unwrap_or(f1);
        let turn = if self.t.rotations > 1 {
            format!(", image 1 turned {} degrees", turned.degrees)
        } else {
            String::new()
        };
        println!(
            "{} keypoints / {} keypoints, {} matches ({name}{turn}); features {:.2} s, matching {:.3} s",
            f0.len(),
            f1.len(),
            matches.len(),
            t_features.as_secs_f64(),
            t_match.as_secs_f64()
        );
        if self.timings {
            print!("{}", clustergnn::timings::report(&stages));
        }
        if let Some(p) = &self.out {
            let r = PairResult {
                turn_degrees: (self.t.rotations > 1).then_some(turned.degrees),
                ..PairResult::new(&f0, &f1, &matches)
            };
            clustergnn::io::write_atomic(p, &serde_json::to_vec(&r)?)?;
        }
        if let Some(p) = &self.viz {
            let exif = extractor.apply_exif();
            let img0 = clustergnn::image::load_gray_with(&self.image0, exif)?;
            let img1 = clustergnn::image::load_gray_with(&self.image1, exif)?;
            clustergnn::viz::draw_matches(&img0, &img1, &f0, &f1, &matches, p)?;
        }
        Ok(())
    }
}

/// Extract features of one image into a feature file (safetensors: keypoints, scores,
/// descriptors, image_size).
#[derive(clap::Args)]
pub struct ExtractArgs {
    image: PathBuf,
    #[command(flatten)]
    f: FeatureArgs,
    #[arg(long)]
    out: PathBuf,
    /// Replace an existing `--out` file that is not a feature file of clustergnn's.
    #[arg(long)]
    overwrite: bool,
}

/// Whether a file holds a pair's result as `match --out` writes it.
fn is_pair_result(p: &std::path::Path) -> bool {
    std::fs::read(p).is_ok_and(|b| serde_json::from_slice::<PairResult>(&b).is_ok())
}

/// Whether a file is a feature file as `extract --out` writes it.
fn is_feature_file(p: &std::path::Path) -> bool {
    clustergnn::weights::read_safetensors_metadata(p)
        .is_ok_and(|(_, m)| m.contains_key("extractor"))
}

impl ExtractArgs {
    pub fn run(self) -> Result<()> {
        check_output(
            &self.out,
            "out",
            &[&self.image],
            self.overwrite,
            is_feature_file,
        )?;
        let e = self.f.extractor()?;
        let feats = e.extract_file(&self.image)?;
        clustergnn::features::save_features(&self.out, &feats, &e.metadata())?;
        println!("{} keypoints -> {}", feats.len(), self.out.display());
        Ok(())
    }
}
