//! `bench`: time and peak memory of the matcher's forward pass, one fresh process per case
//! (`clustergnn dev bench-one`).

use std::path::PathBuf;
use std::process::Command;

use anyhow::{Context, Result, bail};
use clustergnn::HeadKind;
use clustergnn::bench::{self, BenchRow};
use clustergnn::model::AttentionKind;

/// Time the forward pass and measure peak memory, one fresh process per case.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// Comma-separated presets, each optionally `PRESET@HEAD` (e.g. superglue@dual-softmax) to
    /// run it with the other head.
    #[arg(long, default_value = "clustergnn,superglue")]
    presets: String,
    /// Comma-separated keypoint counts per image.
    #[arg(long, value_delimiter = ',', default_values_t = [512, 1024, 2048, 4096, 8192])]
    keypoints: Vec<usize>,
    /// Head for every preset (overrides the preset's own): dual-softmax, sinkhorn[:ITERS].
    #[arg(long)]
    head: Option<HeadKind>,
    /// Query chunks of the complete layers for every preset (default: the preset's own).
    #[arg(long)]
    query_chunks: Option<usize>,
    /// Attention implementation: plain (candle ops, materializes the scores, as the original
    /// SuperGlue) or fused (tiled kernel, the default).
    #[arg(long, default_value = "fused")]
    attention: AttentionKind,
    /// Timed repeats after one warm-up; the median is reported.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Stop repeating a case after this many seconds of timed runs (one run at least).
    #[arg(long, default_value_t = 60.0)]
    max_seconds: f64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Keep the random cluster centers instead of fitting them to the inputs by k-means
    /// (random centers put most tokens in few clusters).
    #[arg(long)]
    random_centers: bool,
    /// Write the rows as a JSON list here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Draw time and memory against keypoints here (PNG).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Also time one cluster-attention layer of this many tokens, balanced and with half the
    /// tokens in one cluster.
    #[arg(long)]
    skew_tokens: Option<usize>,
    /// Clusters of the skew measurement.
    #[arg(long, default_value_t = 64)]
    skew_clusters: usize,
}

impl BenchArgs {
    pub fn run(self) -> Result<()> {
        let a = self;
        let counts = &a.keypoints;
        let exe = std::env::current_exe().context("cannot find the clustergnn executable")?;
        let mut rows: Vec<BenchRow> = Vec::new();
        for spec in a.presets.split(',').map(str::trim) {
            let (preset, head) = match spec.split_once('@') {
                Some((p, h)) => (p, Some(h.parse::<HeadKind>()?)),
                None => (spec, a.head),
            };
            clustergnn::ModelConfig::preset(preset)?;
            for &n in counts {
                let case = bench::BenchCase {
                    preset: preset.to_string(),
                    keypoints: n,
                    head,
                    query_chunks: a.query_chunks,
                    attention: Some(a.attention),
                    repeats: a.repeats,
                    max_seconds: a.max_seconds,
                    seed: a.seed,
                    fit_centers: !a.random_centers,
                };
                let mut cmd = Command::new(&exe);
                cmd.args(["dev", "bench-one", &serde_json::to_string(&case)?]);
                if let Some(t) = a.threads {
                    cmd.env("RAYON_NUM_THREADS", t.to_string());
                }
                let out = cmd
                    .output()
                    .context("cannot start a benchmark child process")?;
                if !out.status.success() {
                    bail!(
                        "benchmark of {spec} at {n} keypoints failed: {}",
                        String::from_utf8_lossy(&out.stderr).trim()
                    );
                }
                let row: BenchRow = serde_json::from_slice(&out.stdout)
                    .context("benchmark child printed no result row")?;
                eprintln!(
                    "{:<18} {:<14} {:<6} {:>6} keypoints  {:>10.1} ms  {:>9.1} MB  ({} runs, {} threads)",
                    row.preset,
                    row.head,
                    row.attention,
                    row.keypoints,
                    row.median_ms,
                    row.peak_mb,
                    row.repeats,
                    row.threads
                );
                rows.push(row);
                if let Some(p) = &a.json {
                    clustergnn::io::write_atomic(
                        p,
                        serde_json::to_string_pretty(&rows)?.as_bytes(),
                    )?;
                }
            }
        }
        if let Some(tokens) = a.skew_tokens {
            let k = a.skew_clusters;
            let balanced =
                bench::time_cluster_attention(tokens, 256, k, 0.0, a.repeats, a.seed, a.attention)?;
            let skewed =
                bench::time_cluster_attention(tokens, 256, k, 0.5, a.repeats, a.seed, a.attention)?;
            let complete =
                bench::time_cluster_attention(tokens, 256, 1, 0.0, a.repeats, a.seed, a.attention)?;
            eprintln!(
                "cluster attention, {tokens} tokens, d 256: {k} balanced clusters {balanced:.1} ms, \
             half the tokens in one cluster {skewed:.1} ms, one cluster (complete) {complete:.1} ms"
            );
        }
        if let Some(p) = &a.plot {
            clustergnn::plot::plot_bench(&rows, p)?;
        }
        Ok(())
    }
}
