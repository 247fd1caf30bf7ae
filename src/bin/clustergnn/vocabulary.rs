//! `vocabulary`: fit the visual vocabulary of `match-pairs --retrieval` on a folder of photos.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clustergnn::collection::retrieval::{Vocabulary, descriptor_space};

use crate::common::{FeatureArgs, progress_bar};

/// Fit a retrieval vocabulary (spherical k-means of the photos' local descriptors) for
/// `match-pairs --retrieval`.
#[derive(clap::Args)]
pub struct VocabularyArgs {
    /// Folder of training photos (never the images you evaluate on).
    #[arg(long)]
    images: PathBuf,
    /// The vocabulary file to write (safetensors; refused if it exists, see --overwrite).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=65536))]
    clusters: u32,
    /// At most this many descriptors of each photo (a seeded choice).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    per_image: u32,
    /// Lloyd iterations after the k-means++ seeding.
    #[arg(long, default_value_t = 25, value_parser = clap::value_parser!(u32).range(0..=1000))]
    iterations: u32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Keep the photos' features here (reused by a later run with the same settings).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Replace an existing vocabulary file.
    #[arg(long)]
    overwrite: bool,
    #[command(flatten)]
    f: FeatureArgs,
}

impl VocabularyArgs {
    pub fn run(self) -> Result<()> {
        if self.out.exists() && !self.overwrite {
            bail!(
                "{} exists; give --overwrite to replace it",
                self.out.display()
            );
        }
        let x = self.f.extractor()?;
        let names = clustergnn::io::list_images(&self.images)?;
        if names.is_empty() {
            bail!("no images in {}", self.images.display());
        }
        let bar = progress_bar(names.len() as u64, "photos");
        let mut features = Vec::with_capacity(names.len());
        for name in &names {
            features.push(x.extract_file_cached(&self.images.join(name), self.cache.as_deref())?);
            bar.inc(1);
        }
        bar.finish_and_clear();
        let v = Vocabulary::fit(
            &features,
            &descriptor_space(&x),
            self.clusters as usize,
            self.per_image as usize,
            self.iterations as usize,
            self.seed,
        )?;
        v.save(&self.out)?;
        println!(
            "{} clusters of {} {} descriptors ({} photos, {} descriptors) -> {}",
            v.config.clusters,
            v.config.dim,
            v.config.descriptors,
            v.config.images,
            v.config.samples,
            self.out.display()
        );
        Ok(())
    }
}
