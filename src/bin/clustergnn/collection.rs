//! `match-pairs` (a collection, resumable and shardable) and `export-colmap`.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clustergnn::collection::{self, CollectionOptions, PairSpec};

use crate::common::{FeatureArgs, MatcherArgs, Shard, TurnArgs, follow, progress_bar};

/// Match a collection of images (resumable, shardable): features once per image.
#[derive(clap::Args)]
pub struct MatchPairsArgs {
    /// Folder of images.
    #[arg(long)]
    images: PathBuf,
    /// The pairs, in the grammar Python's `pairs=` takes too: a file of `NAME0 NAME1` lines,
    /// `exhaustive`, `sequential:W` or `retrieval:K` (the flags below are shorthands).
    #[arg(long, value_name = "FILE|SPEC", conflicts_with_all = ["exhaustive", "sequential", "retrieval"])]
    pairs: Option<PairSpec>,
    /// Every pair of images.
    #[arg(long, conflicts_with_all = ["sequential", "retrieval"])]
    exhaustive: bool,
    /// Each image with its K most similar images by global descriptor (VLAD over the shipped
    /// vocabulary of the features, or --vocabulary); the pairs are written to
    /// OUT/pairs-retrieval.txt and the global descriptors kept in OUT/retrieval.safetensors,
    /// so a rerun on a grown collection describes only the new images.
    #[arg(long, value_name = "K", conflicts_with = "sequential",
          value_parser = clap::value_parser!(u32).range(1..=10_000))]
    retrieval: Option<u32>,
    /// A vocabulary of `clustergnn vocabulary` for retrieval pairs.
    #[arg(long)]
    vocabulary: Option<PathBuf>,
    /// Each image with the next W images in name order.
    #[arg(long, value_name = "W")]
    sequential: Option<usize>,
    /// This job's share, I/N (0-based): pairs whose index is I modulo N.
    #[arg(long, default_value = "0/1")]
    shard: Shard,
    #[command(flatten)]
    m: MatcherArgs,
    #[command(flatten)]
    f: FeatureArgs,
    #[command(flatten)]
    t: TurnArgs,
    /// Output folder: features/ and matches/.
    #[arg(long)]
    out: PathBuf,
}

impl MatchPairsArgs {
    pub fn run(self) -> Result<()> {
        let mut spec: PairSpec =
            match (self.pairs, self.exhaustive, self.sequential, self.retrieval) {
                (Some(p), ..) => p,
                (None, true, ..) => PairSpec::Exhaustive,
                (None, false, Some(w), _) => format!("sequential:{w}").parse()?,
                (None, false, None, Some(k)) => format!("retrieval:{k}").parse()?,
                _ => bail!(
                    "say which pairs: --pairs FILE, --exhaustive, --sequential W or --retrieval K"
                ),
            };
        match &mut spec {
            PairSpec::Retrieval { vocabulary, .. } => *vocabulary = self.vocabulary,
            _ if self.vocabulary.is_some() => {
                bail!("--vocabulary is for retrieval pairs (--retrieval K)")
            }
            _ => {}
        }
        let (_, matcher) = self.m.build(self.f.kind())?;
        let opts = CollectionOptions {
            images: self.images,
            out: self.out,
            pairs: spec,
            features: self.f.extractor()?,
            shard: (self.shard.0, self.shard.1),
            turns: self.t.rotations,
        };
        let retrieval = matches!(opts.pairs, PairSpec::Retrieval { .. });
        let bar = progress_bar(0, "images described");
        let r = collection::resolve_pairs(&opts, follow(&bar))?;
        bar.finish_and_clear();
        if retrieval {
            println!(
                "retrieval: {} images described, {} reused, {} pairs -> {}",
                r.described,
                r.reused,
                r.pairs.len(),
                opts.out.join(collection::RETRIEVAL_PAIRS).display()
            );
        }
        let bar = progress_bar(0, "pairs");
        let (done, skipped) =
            collection::match_resolved(&opts, &r.names, &r.pairs, matcher.as_ref(), follow(&bar))?;
        bar.finish_and_clear();
        println!("{done} pairs matched, {skipped} already done");
        Ok(())
    }
}

/// Write images, keypoints, descriptors and matches into a COLMAP database.
#[derive(clap::Args)]
pub struct ExportColmapArgs {
    #[arg(long)]
    images: PathBuf,
    /// The output folder of match-pairs.
    #[arg(long)]
    matches: PathBuf,
    #[arg(long)]
    database: PathBuf,
    /// Replace an existing database.
    #[arg(long)]
    overwrite: bool,
    /// Also write two-view geometries (fundamental-matrix inliers at 1 px, by --estimator).
    #[arg(long)]
    two_view_geometries: bool,
    /// Robust estimator of the two-view geometries (with --two-view-geometries).
    #[arg(long, requires = "two_view_geometries", value_parser = crate::common::choice::<clustergnn::geometry::Estimator>(), default_value_t = clustergnn::geometry::Estimator::default())]
    estimator: clustergnn::geometry::Estimator,
    #[command(flatten)]
    f: FeatureArgs,
}

impl ExportColmapArgs {
    pub fn run(self) -> Result<()> {
        let s = collection::colmap::export(&collection::colmap::ExportOptions {
            images: &self.images,
            matches: &self.matches,
            database: &self.database,
            features: self.f.extractor()?,
            overwrite: self.overwrite,
            two_view: self.two_view_geometries,
            estimator: self.estimator,
        })?;
        println!(
            "{} images, {} pairs, {} matches, {} verified pairs -> {}",
            s.images,
            s.pairs,
            s.matches,
            s.verified_pairs,
            self.database.display()
        );
        Ok(())
    }
}
