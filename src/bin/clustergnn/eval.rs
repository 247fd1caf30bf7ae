//! `eval` (a matcher on a pairs file, resumable) and `score` (results of another tool).

use std::path::PathBuf;

use anyhow::Result;
use clustergnn::eval::{self, EvalOptions};
use clustergnn::geometry::Estimator;

use crate::common::{FeatureArgs, MatcherArgs, TurnArgs, follow, progress_bar};

/// Evaluate a matcher on a homography or pose pairs file (resumable).
#[derive(clap::Args)]
pub struct EvalArgs {
    /// The pairs file (homography or SuperGlue pose format).
    #[arg(long)]
    dataset: PathBuf,
    #[command(flatten)]
    m: MatcherArgs,
    #[command(flatten)]
    f: FeatureArgs,
    #[command(flatten)]
    t: TurnArgs,
    /// Results folder: <i>.json per pair, summary.json, summary.md.
    #[arg(long)]
    out: PathBuf,
    /// Recompute pairs that already have a result file, and write into a folder that holds
    /// files but is not an evaluation's (no run.json).
    #[arg(long, visible_alias = "overwrite")]
    force: bool,
    /// Robust estimator of the poses and homographies.
    #[arg(long, value_parser = crate::common::choice::<Estimator>(), default_value_t = Estimator::default())]
    estimator: Estimator,
}

impl EvalArgs {
    pub fn run(self) -> Result<()> {
        let (name, matcher) = self.m.build(self.f.kind())?;
        let features = self.f.extractor()?;
        clustergnn::turns::check_turns(self.t.rotations, &features, false)?;
        let mut matcher_name = label(self.m.label(&name), self.estimator);
        if self.t.rotations > 1 {
            matcher_name += &format!(" (rotations {})", self.t.rotations);
        }
        let opts = EvalOptions {
            pairs_file: self.dataset,
            out: self.out,
            features,
            matcher_name,
            force: self.force,
            estimator: self.estimator,
            turns: self.t.rotations,
        };
        let bar = progress_bar(0, "pairs");
        let summary = eval::run(&opts, matcher.as_ref(), follow(&bar))?;
        bar.finish_and_clear();
        print!("{}", summary.markdown());
        Ok(())
    }
}

/// Score pair results written by another tool (`<i>.json` with keypoints and matches per
/// pair, as `eval` writes them; e.g. scripts/eval_lightglue_torch.py) with eval's metrics.
#[derive(clap::Args)]
pub struct ScoreArgs {
    /// The pairs file (homography or SuperGlue pose format).
    #[arg(long)]
    dataset: PathBuf,
    /// Folder of `<i>.json` results; summary.json and summary.md are written there.
    #[arg(long)]
    results: PathBuf,
    /// Name of the method in the summary.
    #[arg(long, default_value = "external")]
    label: String,
    /// Seed of the RANSACs (eval uses 0); other seeds show how much a result owes to
    /// RANSAC's luck.
    #[arg(long, default_value_t = eval::RANSAC_SEED)]
    ransac_seed: u64,
    /// Robust estimator of the poses and homographies.
    #[arg(long, value_parser = crate::common::choice::<Estimator>(), default_value_t = Estimator::default())]
    estimator: Estimator,
}

/// The summary's name of a method, with the estimator when it is not the default.
fn label(name: String, estimator: Estimator) -> String {
    if estimator == Estimator::default() {
        return name;
    }
    format!("{name} [{estimator}]")
}

impl ScoreArgs {
    pub fn run(self) -> Result<()> {
        let s = eval::score(
            &self.dataset,
            &self.results,
            &label(self.label, self.estimator),
            self.ransac_seed,
            self.estimator,
        )?;
        print!("{}", s.markdown());
        Ok(())
    }
}
