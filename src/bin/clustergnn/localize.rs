//! `localize`: query photos localized against a COLMAP model (hloc's pipeline).

use std::path::PathBuf;

use anyhow::Result;
use clustergnn::geometry::AbsolutePoseOptions;
use clustergnn::localize::{self, LocalizeOptions, PoseGate, ReferenceSpec};

use crate::common::{FeatureArgs, MatcherArgs, Shard, TurnArgs, follow, progress_bar};

/// Localize query photos against a sparse 3-D model: retrieval, matching, 2D-3D, absolute pose.
/// Writes hloc's results (`name qw qx qy qz tx ty tz`, world to camera) and a per-query log
/// (OUT.log.jsonl); resumable and shardable.
#[derive(clap::Args)]
pub struct LocalizeArgs {
    /// The COLMAP sparse model (cameras, images, points3D; .bin or .txt), built from the same
    /// features (match-pairs + export-colmap + COLMAP's mapper).
    #[arg(long)]
    model: PathBuf,
    /// The folder of the model's images.
    #[arg(long)]
    images: PathBuf,
    /// A folder of query images, or a list file (a path per line relative to the list, optionally
    /// followed by `MODEL WIDTH HEIGHT PARAMS...`, as hloc's queries_with_intrinsics.txt).
    #[arg(long)]
    queries: PathBuf,
    /// Intrinsics of the queries, hloc's `NAME MODEL WIDTH HEIGHT PARAMS...` lines (else EXIF
    /// focal length, else 1.2 x the longer side).
    #[arg(long)]
    query_cameras: Option<PathBuf>,
    /// Match each query with its K nearest reference images by global descriptor.
    #[arg(long, value_name = "K", default_value_t = 20, conflicts_with = "pairs",
          value_parser = clap::value_parser!(u32).range(1..=10_000))]
    retrieval: u32,
    /// A vocabulary of `clustergnn vocabulary` for the retrieval.
    #[arg(long, conflicts_with = "pairs")]
    vocabulary: Option<PathBuf>,
    /// hloc's pairs file (`QUERY REFERENCE` lines) instead of retrieval.
    #[arg(long)]
    pairs: Option<PathBuf>,
    #[command(flatten)]
    t: TurnArgs,
    /// Split the retrieved images by covisibility and keep the cluster with the most inliers
    /// (hloc's covisibility_clustering).
    #[arg(long)]
    covisibility_clustering: bool,
    /// Inlier threshold on the reprojection error, in pixels (hloc's 12).
    #[arg(long, default_value_t = AbsolutePoseOptions::default().threshold)]
    threshold_px: f64,
    /// The fewest inliers of a reported pose; a query with fewer is "not localized".
    #[arg(long, default_value_t = PoseGate::default().min_inliers)]
    min_inliers: usize,
    /// The smallest share of its 2D-3D correspondences a reported pose has as inliers.
    #[arg(long, default_value_t = PoseGate::default().min_inlier_ratio)]
    min_inlier_ratio: f64,
    /// Seed of the RANSAC sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// This job's share, I/N (0-based): queries whose index is I modulo N.
    #[arg(long, default_value = "0/1")]
    shard: Shard,
    #[command(flatten)]
    m: MatcherArgs,
    #[command(flatten)]
    f: FeatureArgs,
    /// The results file.
    #[arg(long)]
    out: PathBuf,
    /// Reference features, global descriptors and per-query records (default: OUT.work/).
    #[arg(long)]
    work: Option<PathBuf>,
    /// Also write each query's 2D-3D correspondences to WORK/correspondences/NAME.json.
    #[arg(long)]
    save_correspondences: bool,
    /// Replace an existing `--out` file that is not a results file of `localize`.
    #[arg(long)]
    overwrite: bool,
}

impl LocalizeArgs {
    pub fn run(self) -> Result<()> {
        // Its own results file (and log) is resumed; neither may replace the query list, the
        // query cameras, or a file of the user's (what else, the library checks).
        let mut inputs = vec![self.queries.as_path()];
        inputs.extend(self.query_cameras.as_deref());
        let log = localize::log_path(&self.out);
        for out in [&self.out, &log] {
            clustergnn::io::check_output(out, "out", &inputs, self.overwrite, |_| {
                localize::is_results_file(&self.out)
            })?;
        }
        let queries = localize::read_queries(&self.queries, self.query_cameras.as_deref())?;
        let (name, matcher) = self.m.build(self.f.kind())?;
        let references = match self.pairs {
            Some(p) => ReferenceSpec::Pairs(p),
            None => ReferenceSpec::Retrieval {
                k: self.retrieval as usize,
                vocabulary: self.vocabulary,
            },
        };
        let work = self
            .work
            .unwrap_or_else(|| localize::default_work(&self.out));
        let o = LocalizeOptions {
            model: self.model,
            images: self.images,
            queries,
            features: self.f.extractor()?,
            matcher_label: self.m.label(&name),
            references,
            pose: AbsolutePoseOptions {
                threshold: self.threshold_px,
                seed: self.seed,
                ..Default::default()
            },
            covisibility: self.covisibility_clustering,
            out: self.out,
            work,
            shard: (self.shard.0, self.shard.1),
            save_correspondences: self.save_correspondences,
            gate: PoseGate {
                min_inliers: self.min_inliers,
                min_inlier_ratio: self.min_inlier_ratio,
            },
            turns: self.t.rotations,
        };
        let bar = progress_bar(0, "queries");
        let s = localize::localize(&o, matcher.as_ref(), follow(&bar))?;
        bar.finish_and_clear();
        let pending = if s.pending > 0 {
            format!(", {} left to other shards", s.pending)
        } else {
            String::new()
        };
        println!(
            "{} queries localized, {} not ({} processed now, {} already done{pending}) -> {} \
             (log {})",
            s.localized,
            s.failed,
            s.processed,
            s.skipped,
            o.out.display(),
            s.log.display()
        );
        Ok(())
    }
}
