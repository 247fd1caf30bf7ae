//! `convert`: a pretrained PyTorch checkpoint to safetensors with its configuration.

use std::path::PathBuf;

use anyhow::Result;
use clustergnn::pretrained::{PretrainedKind, models_dir};

/// Convert a pretrained PyTorch checkpoint (DISK or LightGlue) to safetensors with its
/// configuration (scripts/fetch-weights.sh runs it).
#[derive(clap::Args)]
pub struct ConvertArgs {
    /// The `.pth` file.
    #[arg(long)]
    input: PathBuf,
    /// `disk` (disk-depth-save.pth) or `lightglue-disk` (disk_lightglue.pth).
    #[arg(long, value_parser = crate::common::choice::<PretrainedKind>())]
    network: PretrainedKind,
    /// Output file (default: the models folder's disk-depth.safetensors or
    /// lightglue-disk.safetensors, where `--features disk` and `--matcher lightglue-disk`
    /// look).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Store f16 (half the size).
    #[arg(long)]
    half: bool,
}

impl ConvertArgs {
    pub fn run(self) -> Result<()> {
        let out = self
            .out
            .unwrap_or_else(|| models_dir().join(self.network.file_name()));
        let n = clustergnn::convert::convert(&self.input, self.network, &out, self.half)?;
        println!("{n} tensors -> {}", out.display());
        Ok(())
    }
}
