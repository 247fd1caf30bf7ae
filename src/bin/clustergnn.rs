//! The `clustergnn` command line: subcommands only; the work is done by the library.

use std::path::PathBuf;
use std::process::{Command, ExitCode};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use clustergnn::HeadKind;
use clustergnn::bench::{self, BenchCase, BenchRow};
use clustergnn::collection::{self, CollectionOptions, PairSpec};
use clustergnn::data::synthetic::HomographyRanges;
use clustergnn::eval::{self, EvalOptions, PairMatcher, PairResult};
use clustergnn::features::Extractor;
use clustergnn::features::disk::{Disk, DiskOptions};
use clustergnn::features::sift::{self, SiftOptions};
use clustergnn::model::AttentionKind;
use clustergnn::model::lightglue::{CenterSource, ClusterBlocks, ClusterOptions};
use clustergnn::weights::{PretrainedKind, pretrained_path};
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "clustergnn",
    version,
    about = "Learned sparse feature matching (ClusterGNN)"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Match two images: SIFT features, then the matcher; prints a one-line summary.
    Match {
        image0: PathBuf,
        image1: PathBuf,
        #[command(flatten)]
        m: MatcherArgs,
        #[command(flatten)]
        f: FeatureArgs,
        /// Write keypoints, matches and scores (original pixels) as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Draw both images with the matches, coloured by confidence, into this PNG.
        #[arg(long)]
        viz: Option<PathBuf>,
    },
    /// Match a collection of images (resumable, shardable): features once per image.
    MatchPairs {
        /// Folder of images.
        #[arg(long)]
        images: PathBuf,
        /// File of `NAME0 NAME1` lines.
        #[arg(long, conflicts_with_all = ["exhaustive", "sequential"])]
        pairs: Option<PathBuf>,
        /// Every pair of images.
        #[arg(long)]
        exhaustive: bool,
        /// Each image with the next W images in name order.
        #[arg(long, value_name = "W")]
        sequential: Option<usize>,
        /// This job's share, I/N (0-based): pairs whose index is I modulo N.
        #[arg(long, default_value = "0/1")]
        shard: String,
        #[command(flatten)]
        m: MatcherArgs,
        #[command(flatten)]
        f: FeatureArgs,
        /// Output folder: features/ and matches/.
        #[arg(long)]
        out: PathBuf,
    },
    /// Write images, keypoints, descriptors and matches into a COLMAP database.
    ExportColmap {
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
        /// Also write two-view geometries (8-point RANSAC inliers, 1 px).
        #[arg(long)]
        two_view_geometries: bool,
        #[command(flatten)]
        f: FeatureArgs,
    },
    /// Make the training cache: synthetic homography pairs of each photo with SIFT features
    /// (resumable; every 10th photo is held out for validation).
    Prepare {
        #[arg(long)]
        images: PathBuf,
        #[arg(long, default_value_t = 10)]
        pairs_per_image: usize,
        #[arg(long)]
        out: PathBuf,
        /// Crop size WxH of both views.
        #[arg(long, default_value = "640x480")]
        size: String,
        #[arg(long, default_value_t = 1024)]
        max_keypoints: usize,
        /// Perspective of the random homographies: each corner moves by up to this fraction of
        /// the crop size.
        #[arg(long, default_value_t = HomographyRanges::default().perspective)]
        perspective: f64,
        /// In-plane rotation of the random homographies, up to this many degrees either way.
        #[arg(long, default_value_t = HomographyRanges::default().max_rotation_deg)]
        max_rotation: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// `sift`, or `disk`: DISK features (pretrained, at the crop size) with the targets of
        /// the dense pretrained LightGlue teacher, for `clustergnn distill`.
        #[arg(long, default_value = "sift")]
        features: String,
        /// DISK: real pairs (teacher targets only) of consecutive photos (name order) whose
        /// name prefix before `__` starts with one of these, comma-separated; `none` for none.
        #[arg(long, default_value = DEFAULT_REAL_SCENES)]
        real_scenes: String,
        /// DISK: this job's share, I/N (0-based): photos and real pairs whose index is I modulo
        /// N, so that N jobs fill one cache together.
        #[arg(long, default_value = "0/1")]
        shard: String,
    },
    /// Distil dense pretrained LightGlue-DISK into a student with cluster attention (the
    /// clustergnn-disk recipe) on a cache of `prepare --features disk` (resumable).
    Distill {
        #[arg(long)]
        cache: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 4000)]
        steps: usize,
        #[arg(long, default_value_t = 1)]
        batch: usize,
        #[arg(long, default_value_t = 1e-5)]
        lr: f64,
        #[arg(long, default_value_t = 0.5)]
        lr_decay: f64,
        #[arg(long, default_value_t = 4000)]
        lr_decay_steps: usize,
        /// Validation (teacher agreement, precision) every this many steps on the val split.
        #[arg(long, default_value_t = 250)]
        val_every: usize,
        #[arg(long, default_value_t = 300.0)]
        checkpoint_seconds: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Train on each view's this many strongest keypoints (0: all the cache holds).
        #[arg(long, default_value_t = 0)]
        max_keypoints: usize,
        /// First layer with cluster attention.
        #[arg(long, default_value_t = 3)]
        cluster_from: usize,
        /// Cluster counts of the stages, spread over the cluster layers.
        #[arg(long, default_value = "16,32,64,128")]
        cluster_counts: String,
        /// Each key joins its this many best clusters.
        #[arg(long, default_value_t = 2)]
        key_clusters: usize,
        /// Start from this student (weights with centers) instead of the pretrained teacher;
        /// Adam's state starts afresh. For continuing from shipped weights in a new session.
        #[arg(long)]
        init: Option<PathBuf>,
        #[arg(long)]
        resume: bool,
    },
    /// Train a matcher on a cache made by `prepare` (resumable with --resume).
    Train {
        /// A preset name or a JSON model configuration file.
        #[arg(long)]
        config: String,
        #[arg(long)]
        cache: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 20000)]
        steps: usize,
        #[arg(long, default_value_t = 4)]
        batch: usize,
        #[arg(long, default_value_t = 1e-4)]
        lr: f64,
        /// The learning rate is multiplied by this every --lr-decay-steps steps.
        #[arg(long, default_value_t = 0.5)]
        lr_decay: f64,
        #[arg(long, default_value_t = 10000)]
        lr_decay_steps: usize,
        #[arg(long, default_value_t = 500)]
        val_every: usize,
        #[arg(long, default_value_t = 300.0)]
        checkpoint_seconds: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Train on each view's this many strongest keypoints (0: all the cache holds).
        #[arg(long, default_value_t = 0)]
        max_keypoints: usize,
        #[arg(long)]
        resume: bool,
    },
    /// Evaluate a matcher on a homography or pose pairs file (resumable).
    Eval {
        /// The pairs file (homography or SuperGlue pose format).
        #[arg(long)]
        dataset: PathBuf,
        #[command(flatten)]
        m: MatcherArgs,
        #[command(flatten)]
        f: FeatureArgs,
        /// Results folder: <i>.json per pair, summary.json, summary.md.
        #[arg(long)]
        out: PathBuf,
        /// Recompute pairs that already have a result file.
        #[arg(long)]
        force: bool,
    },
    /// Convert a pretrained PyTorch checkpoint (DISK or LightGlue) to safetensors with its
    /// configuration (scripts/fetch-weights.sh runs it).
    Convert {
        /// The `.pth` file.
        #[arg(long)]
        input: PathBuf,
        /// `disk` (disk-depth-save.pth) or `lightglue-disk` (disk_lightglue.pth).
        #[arg(long)]
        network: String,
        /// Output file (default: the models folder's disk-depth.safetensors or
        /// lightglue-disk.safetensors, where `--features disk` and `--matcher lightglue-disk`
        /// look).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Store f16 (half the size).
        #[arg(long)]
        half: bool,
    },
    /// Extract features of one image into a feature file (safetensors: keypoints, scores,
    /// descriptors, image_size).
    Extract {
        image: PathBuf,
        #[command(flatten)]
        f: FeatureArgs,
        #[arg(long)]
        out: PathBuf,
    },
    /// Time LightGlue on two feature files' strongest keypoints and print JSON (used by
    /// scripts/bench_lightglue_torch.py).
    BenchLightglue {
        #[arg(long)]
        features0: PathBuf,
        #[arg(long)]
        features1: PathBuf,
        #[arg(long)]
        keypoints: usize,
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        #[command(flatten)]
        m: MatcherArgs,
    },
    /// Fit cluster centers for cluster-accelerated LightGlue on training photos (one synthetic
    /// pair each, DISK features) and write the weights with them (`--clusters fitted`).
    FitCenters {
        /// Folder of training photos.
        #[arg(long)]
        images: PathBuf,
        /// Number of photos used.
        #[arg(long, default_value_t = 16)]
        photos: usize,
        /// First layer with cluster attention.
        #[arg(long, default_value_t = 3)]
        cluster_from: usize,
        #[arg(long, default_value_t = 20)]
        kmeans_iterations: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output weights (default: replace the models folder's lightglue-disk.safetensors).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Score pair results written by another tool (`<i>.json` with keypoints and matches per
    /// pair, as `eval` writes them; e.g. scripts/eval_lightglue_torch.py) with eval's metrics.
    Score {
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
        #[arg(long, default_value_t = clustergnn::eval::RANSAC_SEED)]
        ransac_seed: u64,
    },
    /// Time the forward pass and measure peak memory, one fresh process per case.
    Bench(BenchArgs),
    /// Time one self-attention layer with its MLP and print JSON (used by
    /// scripts/attention_sdpa.py).
    #[command(hide = true)]
    BenchLayer {
        #[arg(long)]
        tokens: usize,
        #[arg(long, default_value = "fused")]
        attention: AttentionKind,
        #[arg(long)]
        backward: bool,
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// Time one SIFT extraction of an image (decoding excluded) and print JSON (used by
    /// scripts/sift_opencv.py).
    #[command(hide = true)]
    SiftTime {
        image: PathBuf,
        #[arg(long, default_value_t = 2048)]
        max_keypoints: usize,
    },
    /// Measure one case in this process and print its JSON row (used by `bench`).
    #[command(hide = true)]
    BenchOne {
        #[arg(long)]
        preset: String,
        #[arg(long)]
        keypoints: usize,
        #[arg(long)]
        head: Option<HeadKind>,
        #[arg(long)]
        query_chunks: Option<usize>,
        #[arg(long)]
        attention: Option<AttentionKind>,
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        #[arg(long, default_value_t = 60.0)]
        max_seconds: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        random_centers: bool,
    },
}

#[derive(clap::Args)]
struct MatcherArgs {
    /// `clustergnn-sift` (the shipped model, for SIFT; the default with `--features sift`),
    /// `clustergnn-disk` (the shipped cluster-attention LightGlue, for DISK; the default with
    /// `--features disk`), `lightglue-disk` (pretrained dense LightGlue, for `--features disk`;
    /// scripts/fetch-weights.sh gets it), `nn` (mutual nearest neighbour) or a weights file.
    #[arg(long, visible_alias = "model")]
    matcher: Option<String>,
    /// Lowe's ratio test for `nn` (e.g. 0.8).
    #[arg(long)]
    ratio: Option<f32>,
    /// Minimum confidence of a model's match (default: the model's own).
    #[arg(long)]
    threshold: Option<f32>,
    /// LightGlue: run every layer on every keypoint (no early stop, no pruning).
    #[arg(long)]
    dense: bool,
    /// LightGlue: cluster-restricted attention from --cluster-from on, with centers by
    /// `kmeans` on each pair's own vectors or `fitted` ones stored with the weights.
    #[arg(long)]
    clusters: Option<String>,
    /// LightGlue: first layer with cluster attention.
    #[arg(long, default_value_t = 3)]
    cluster_from: usize,
    /// LightGlue: cluster counts of the stages spread over the cluster layers.
    #[arg(long, default_value = "16,32,64,128")]
    cluster_counts: String,
    /// LightGlue: each key joins its this many best clusters.
    #[arg(long, default_value_t = 1)]
    key_clusters: usize,
    /// LightGlue: the blocks with cluster attention: `both`, `self-only` or `cross-only`.
    #[arg(long, default_value = "both")]
    cluster_blocks: String,
    /// LightGlue: k-means iterations for `--clusters kmeans`.
    #[arg(long, default_value_t = 5)]
    kmeans_iterations: usize,
}

impl MatcherArgs {
    fn build(&self) -> Result<PairMatcher> {
        let mut matcher = PairMatcher::from_name(self.name(), self.ratio)?;
        let lightglue_only = self.dense || self.clusters.is_some();
        match (&mut matcher, self.threshold) {
            (PairMatcher::Model(model), Some(t)) => model.set_threshold(t),
            (PairMatcher::Nn { .. }, Some(_)) => {
                bail!("--threshold is for a learned matcher; `nn` takes --ratio")
            }
            _ => {}
        }
        if let PairMatcher::LightGlue(lg) = &mut matcher {
            let mut c = lg.config.clone();
            if let Some(t) = self.threshold {
                c.filter_threshold = t;
            }
            if self.dense {
                c = c.dense();
            }
            if let Some(kind) = &self.clusters {
                let centers = match kind.as_str() {
                    "kmeans" => CenterSource::Kmeans {
                        iterations: self.kmeans_iterations,
                    },
                    "fitted" => CenterSource::Fitted,
                    other => bail!("--clusters takes `kmeans` or `fitted`, not `{other}`"),
                };
                let counts = parse_list(&self.cluster_counts)?;
                let mut o = ClusterOptions::stages(self.cluster_from, c.layers, &counts, centers);
                o.key_clusters = self.key_clusters;
                o.blocks = match self.cluster_blocks.as_str() {
                    "both" => ClusterBlocks::Both,
                    "self-only" => ClusterBlocks::SelfOnly,
                    "cross-only" => ClusterBlocks::CrossOnly,
                    other => {
                        bail!("--cluster-blocks takes both, self-only or cross-only, not `{other}`")
                    }
                };
                c.cluster = Some(o);
            }
            **lg = (**lg).clone().with_options(c)?;
        } else if lightglue_only {
            bail!(
                "--dense and --clusters are options of the LightGlue matchers (lightglue-disk, clustergnn-disk)"
            );
        }
        Ok(matcher)
    }

    /// The label of this matcher and its options in summaries.
    fn label(&self) -> String {
        let mut s = self.name().to_string();
        if let Some(r) = self.ratio {
            s += &format!(" (ratio {r})");
        }
        if let Some(t) = self.threshold {
            s += &format!(" (threshold {t})");
        }
        if self.dense {
            s += " (dense)";
        }
        if let Some(c) = &self.clusters {
            s += &format!(
                " (clusters {c} {} from layer {}, keys in {}, {})",
                self.cluster_counts, self.cluster_from, self.key_clusters, self.cluster_blocks
            );
        }
        s
    }

    /// The matcher's name (the default of the features when none was given).
    fn name(&self) -> &str {
        self.matcher.as_deref().unwrap_or(clustergnn::BUILTIN_MODEL)
    }

    /// Chooses the default matcher of the features when none was named, and refuses the
    /// built-in matchers on features they were not trained for.
    fn check_features(&mut self, f: &FeatureArgs) -> Result<()> {
        if self.matcher.is_none() {
            self.matcher = Some(match f.features.as_str() {
                "disk" => clustergnn::eval::CLUSTERGNN_DISK.to_string(),
                _ => clustergnn::BUILTIN_MODEL.to_string(),
            });
        }
        let want = match self.name() {
            clustergnn::BUILTIN_MODEL => "sift",
            clustergnn::eval::LIGHTGLUE_DISK | clustergnn::eval::CLUSTERGNN_DISK => "disk",
            _ => return Ok(()),
        };
        if f.features != want {
            bail!(
                "`{}` was trained on {want} features; add --features {want}",
                self.name()
            );
        }
        Ok(())
    }
}

#[derive(clap::Args)]
struct FeatureArgs {
    /// Feature extractor: `sift`, or `disk` (pretrained; scripts/fetch-weights.sh gets it).
    #[arg(long, default_value = "sift")]
    features: String,
    /// Keep at most this many keypoints per image, strongest first.
    #[arg(long, default_value_t = 2048)]
    max_keypoints: usize,
    /// Resize images before detection so that the longer side is this: at most this for
    /// SIFT (default: as stored), exactly this for DISK (default 1024, as the original; 0 keeps
    /// the stored size).
    #[arg(long)]
    resize: Option<u32>,
    /// RootSIFT descriptors.
    #[arg(long)]
    root_sift: bool,
}

impl FeatureArgs {
    fn extractor(&self) -> Result<Extractor> {
        match self.features.as_str() {
            "sift" => Ok(Extractor::Sift(SiftOptions {
                max_keypoints: self.max_keypoints,
                resize: self.resize,
                root_sift: self.root_sift,
                ..SiftOptions::default()
            })),
            "disk" => {
                if self.root_sift {
                    bail!("--root-sift is an option of SIFT, not DISK");
                }
                let net = Disk::pretrained()?;
                Ok(Extractor::Disk(
                    std::sync::Arc::new(net),
                    DiskOptions {
                        max_keypoints: self.max_keypoints,
                        resize: match self.resize {
                            Some(0) => None,
                            Some(r) => Some(r),
                            None => DiskOptions::default().resize,
                        },
                        ..DiskOptions::default()
                    },
                ))
            }
            other => bail!("unknown features `{other}` (available: sift, disk)"),
        }
    }
}

fn match_cmd(
    image0: PathBuf,
    image1: PathBuf,
    mut m: MatcherArgs,
    f: FeatureArgs,
    out: Option<PathBuf>,
    viz: Option<PathBuf>,
) -> Result<()> {
    m.check_features(&f)?;
    let extractor = f.extractor()?;
    let matcher = m.build()?;
    let t = Instant::now();
    let f0 = extractor.extract_file(&image0)?;
    let f1 = extractor.extract_file(&image1)?;
    let t_features = t.elapsed();
    let t = Instant::now();
    let matches = matcher.run(&f0, &f1)?;
    let t_match = t.elapsed();
    println!(
        "{} keypoints / {} keypoints, {} matches ({}); features {:.2} s, matching {:.3} s",
        f0.len(),
        f1.len(),
        matches.len(),
        m.name(),
        t_features.as_secs_f64(),
        t_match.as_secs_f64()
    );
    if let Some(p) = out {
        let r = PairResult::new(&f0, &f1, &matches);
        clustergnn::io::write_atomic(&p, &serde_json::to_vec(&r)?)?;
    }
    if let Some(p) = viz {
        let img0 = clustergnn::features::load_gray(&image0)?;
        let img1 = clustergnn::features::load_gray(&image1)?;
        clustergnn::viz::draw_matches(&img0, &img1, &f0, &f1, &matches, &p)?;
    }
    Ok(())
}

fn eval_cmd(
    dataset: PathBuf,
    mut m: MatcherArgs,
    f: FeatureArgs,
    out: PathBuf,
    force: bool,
) -> Result<()> {
    m.check_features(&f)?;
    let opts = EvalOptions {
        pairs_file: dataset,
        out,
        features: f.extractor()?,
        matcher_name: m.label(),
        force,
    };
    let matcher = m.build()?;
    let bar = progress_bar(0, "pairs");
    let summary = eval::run(&opts, &matcher, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    print!("{}", summary.markdown());
    Ok(())
}

#[derive(clap::Args)]
struct BenchArgs {
    /// Comma-separated presets, each optionally `PRESET@HEAD` (e.g. superglue@dual-softmax) to
    /// run it with the other head.
    #[arg(long, default_value = "clustergnn,superglue")]
    presets: String,
    /// Comma-separated keypoint counts per image.
    #[arg(long, default_value = "512,1024,2048,4096,8192")]
    keypoints: String,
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

/// A progress bar counting `unit` (e.g. "pairs"), with elapsed and remaining time.
/// Name prefixes of the training photos' multi-view scenes (real pairs for distillation).
const DEFAULT_REAL_SCENES: &str =
    "openmvg-sceaux,opensfm-lund,vggsfm-,hloc,superglue,lightglue,roma,imcui,pyslam";

#[allow(clippy::too_many_arguments)]
fn prepare_disk(
    images: PathBuf,
    out: PathBuf,
    pairs_per_image: usize,
    size: (u32, u32),
    max_keypoints: usize,
    ranges: HomographyRanges,
    seed: u64,
    real_scenes: &str,
    shard: (usize, usize),
) -> Result<()> {
    use clustergnn::train::distill;
    if max_keypoints == 0 {
        bail!("--max-keypoints must be at least 1");
    }
    let disk = Disk::pretrained()?;
    let teacher = clustergnn::model::lightglue::LightGlue::from_file(&pretrained_path(
        PretrainedKind::LightGlueDisk,
    )?)?;
    let names = clustergnn::collection::list_images(&images)?;
    let scenes: Vec<&str> = if real_scenes == "none" {
        vec![]
    } else {
        real_scenes.split(',').filter(|s| !s.is_empty()).collect()
    };
    let opts = distill::DistillPrepare {
        images,
        out,
        pairs_per_image,
        size,
        disk: DiskOptions {
            max_keypoints,
            resize: None,
            ..DiskOptions::default()
        },
        ranges,
        seed,
        val_every: 10,
        real_pairs: distill::consecutive_pairs(&names, &scenes),
        shard,
    };
    let bar = progress_bar(0, "photos and real pairs");
    let (written, skipped) = distill::prepare(&opts, &disk, &teacher, |d, t| {
        bar.set_length(t as u64);
        bar.set_position(d as u64);
    })?;
    bar.finish_and_clear();
    println!("{written} shards prepared, {skipped} already done");
    Ok(())
}

/// `I/N` with `I < N`.
fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (i, n): (usize, usize) = s
        .split_once('/')
        .and_then(|(i, n)| Some((i.parse().ok()?, n.parse().ok()?)))
        .with_context(|| format!("--shard `{s}` is not I/N"))?;
    if n == 0 || i >= n {
        bail!("--shard {i}/{n}: need 0 <= I < N");
    }
    Ok((i, n))
}

fn progress_bar(len: u64, unit: &str) -> indicatif::ProgressBar {
    let template = format!("{{bar:40}} {{pos}}/{{len}} {unit}, {{elapsed}} elapsed, {{eta}} left");
    indicatif::ProgressBar::new(len)
        .with_style(indicatif::ProgressStyle::with_template(&template).expect("valid template"))
}

fn parse_list(s: &str) -> Result<Vec<usize>> {
    s.split(',')
        .map(|v| {
            v.trim()
                .parse::<usize>()
                .with_context(|| format!("`{v}` is not a count"))
        })
        .collect()
}

fn bench_cmd(a: BenchArgs) -> Result<()> {
    let counts = parse_list(&a.keypoints)?;
    let exe = std::env::current_exe().context("cannot find the clustergnn executable")?;
    let mut rows: Vec<BenchRow> = Vec::new();
    for spec in a.presets.split(',').map(str::trim) {
        let (preset, head) = match spec.split_once('@') {
            Some((p, h)) => (p, Some(h.parse::<HeadKind>()?)),
            None => (spec, a.head),
        };
        clustergnn::ModelConfig::preset(preset)?;
        for &n in &counts {
            let mut cmd = Command::new(&exe);
            cmd.args([
                "bench-one",
                "--preset",
                preset,
                "--keypoints",
                &n.to_string(),
            ])
            .args(["--repeats", &a.repeats.to_string()])
            .args(["--max-seconds", &a.max_seconds.to_string()])
            .args(["--seed", &a.seed.to_string()]);
            if let Some(h) = head {
                cmd.args(["--head", &bench::head_name(h)]);
            }
            cmd.args([
                "--attention",
                match a.attention {
                    AttentionKind::Plain => "plain",
                    AttentionKind::Fused => "fused",
                },
            ]);
            if let Some(c) = a.query_chunks {
                cmd.args(["--query-chunks", &c.to_string()]);
            }
            if a.random_centers {
                cmd.arg("--random-centers");
            }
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
                clustergnn::io::write_atomic(p, serde_json::to_string_pretty(&rows)?.as_bytes())?;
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

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Cmd::Match {
            image0,
            image1,
            m,
            f,
            out,
            viz,
        } => match_cmd(image0, image1, m, f, out, viz),
        Cmd::Eval {
            dataset,
            m,
            f,
            out,
            force,
        } => eval_cmd(dataset, m, f, out, force),
        Cmd::MatchPairs {
            images,
            pairs,
            exhaustive,
            sequential,
            shard,
            m,
            f,
            out,
        } => {
            let spec = match (pairs, exhaustive, sequential) {
                (Some(p), _, _) => PairSpec::File(p),
                (None, true, _) => PairSpec::Exhaustive,
                (None, false, Some(w)) => PairSpec::Sequential(w),
                _ => bail!("say which pairs: --pairs FILE, --exhaustive or --sequential W"),
            };
            let shard = parse_shard(&shard)?;
            let mut m = m;
            m.check_features(&f)?;
            let opts = CollectionOptions {
                images,
                out,
                pairs: spec,
                features: f.extractor()?,
                shard,
            };
            let matcher = m.build()?;
            let bar = progress_bar(0, "pairs");
            let (done, skipped) = collection::match_collection(&opts, &matcher, |d, t| {
                bar.set_length(t as u64);
                bar.set_position(d as u64);
            })?;
            bar.finish_and_clear();
            println!("{done} pairs matched, {skipped} already done");
            Ok(())
        }
        Cmd::ExportColmap {
            images,
            matches,
            database,
            overwrite,
            two_view_geometries,
            f,
        } => {
            let s = collection::colmap::export(&collection::colmap::ExportOptions {
                images: &images,
                matches: &matches,
                database: &database,
                features: f.extractor()?,
                overwrite,
                two_view: two_view_geometries,
            })?;
            println!(
                "{} images, {} pairs, {} matches, {} verified pairs -> {}",
                s.images,
                s.pairs,
                s.matches,
                s.verified_pairs,
                database.display()
            );
            Ok(())
        }
        Cmd::Prepare {
            images,
            pairs_per_image,
            out,
            size,
            max_keypoints,
            perspective,
            max_rotation,
            seed,
            features,
            real_scenes,
            shard,
        } => {
            if !(0.0..0.5).contains(&perspective) || !(0.0..=180.0).contains(&max_rotation) {
                bail!("--perspective must be in [0, 0.5) and --max-rotation in [0, 180]");
            }
            let (w, h): (u32, u32) = size
                .split_once('x')
                .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
                .with_context(|| format!("--size `{size}` is not WxH"))?;
            if !(16..=4096).contains(&w) || !(16..=4096).contains(&h) {
                bail!("--size {w}x{h}: each side must be in 16..=4096 pixels");
            }
            let ranges = HomographyRanges {
                perspective,
                max_rotation_deg: max_rotation,
                ..HomographyRanges::default()
            };
            match features.as_str() {
                "sift" => {}
                "disk" => {
                    return prepare_disk(
                        images,
                        out,
                        pairs_per_image,
                        (w, h),
                        max_keypoints,
                        ranges,
                        seed,
                        &real_scenes,
                        parse_shard(&shard)?,
                    );
                }
                other => bail!("--features `{other}`: prepare takes sift or disk"),
            }
            let opts = clustergnn::train::cache::PrepareOptions {
                images,
                out,
                pairs_per_image,
                size: (w, h),
                sift: SiftOptions {
                    max_keypoints,
                    ..SiftOptions::default()
                },
                ranges,
                seed,
                val_every: 10,
            };
            let bar = progress_bar(0, "photos");
            let (written, skipped) = clustergnn::train::cache::prepare(&opts, |d, t| {
                bar.set_length(t as u64);
                bar.set_position(d as u64);
            })?;
            bar.finish_and_clear();
            println!("{written} photos prepared, {skipped} already done");
            Ok(())
        }
        Cmd::Train {
            config,
            cache,
            out,
            steps,
            batch,
            lr,
            lr_decay,
            lr_decay_steps,
            val_every,
            checkpoint_seconds,
            seed,
            max_keypoints,
            resume,
        } => {
            use clustergnn::train::{cache as tcache, trainer};
            let model = if std::path::Path::new(&config).exists() {
                clustergnn::ModelConfig::from_json(&std::fs::read_to_string(&config)?)?
            } else {
                clustergnn::ModelConfig::preset(&config)?
            };
            let train_pairs = tcache::load_split(&cache, "train")?;
            let val_pairs = tcache::load_split(&cache, "val")?;
            let cfg = trainer::TrainConfig {
                model,
                steps,
                batch,
                lr,
                lr_decay,
                lr_decay_steps,
                ema_beta: 0.99,
                seed,
                val_every,
                checkpoint_seconds,
                max_keypoints,
            };
            let bar = progress_bar(steps as u64, "steps, loss {msg}");
            trainer::train(cfg, &train_pairs, &val_pairs, &out, resume, |s, _, l| {
                bar.set_position(s as u64);
                bar.set_message(format!("{l:.3}"));
            })?;
            bar.finish_and_clear();
            println!(
                "trained to {steps} steps: {}",
                out.join("model.safetensors").display()
            );
            Ok(())
        }
        Cmd::Distill {
            cache,
            out,
            steps,
            batch,
            lr,
            lr_decay,
            lr_decay_steps,
            val_every,
            checkpoint_seconds,
            seed,
            max_keypoints,
            cluster_from,
            cluster_counts,
            key_clusters,
            init,
            resume,
        } => {
            use clustergnn::train::distill;
            let teacher_path = match &init {
                Some(p) => p.clone(),
                None => pretrained_path(PretrainedKind::LightGlueDisk)?,
            };
            let (teacher, _) = clustergnn::weights::load_safetensors(&teacher_path)?;
            let mut model = clustergnn::model::lightglue::LightGlueConfig::disk();
            let counts = parse_list(&cluster_counts)?;
            if counts.is_empty() || counts.contains(&0) {
                bail!("--cluster-counts needs positive counts");
            }
            if !(1..=8).contains(&key_clusters) {
                bail!("--key-clusters must be in 1..=8");
            }
            let mut o =
                ClusterOptions::stages(cluster_from, model.layers, &counts, CenterSource::Fitted);
            o.key_clusters = key_clusters;
            model.cluster = Some(o);
            let mut train_pairs = distill::load_split(&cache, "train")?;
            train_pairs.extend(distill::load_split(&cache, "real")?);
            let val_pairs = distill::load_split(&cache, "val")?;
            let cfg = distill::DistillConfig {
                model,
                steps,
                batch,
                lr,
                lr_decay,
                lr_decay_steps,
                ema_beta: 0.99,
                seed,
                val_every,
                checkpoint_seconds,
                max_keypoints,
                kmeans_iterations: 10,
            };
            println!(
                "{} training pairs, {} validation pairs (teacher's precision there {:.4}); teacher/start {}",
                train_pairs.len(),
                val_pairs.len(),
                distill::teacher_precision(&val_pairs, max_keypoints, cfg.model.filter_threshold),
                teacher_path.display()
            );
            let bar = progress_bar(steps as u64, "steps, loss {msg}");
            distill::train(
                cfg,
                &teacher,
                &train_pairs,
                &val_pairs,
                &out,
                resume,
                |s, _, l| {
                    bar.set_position(s as u64);
                    bar.set_message(format!("{l:.3}"));
                },
            )?;
            bar.finish_and_clear();
            println!(
                "trained to {steps} steps: {}",
                out.join("model.safetensors").display()
            );
            Ok(())
        }
        Cmd::Bench(a) => bench_cmd(a),
        Cmd::BenchLayer {
            tokens,
            attention,
            backward,
            repeats,
        } => {
            let (ms, mb) = bench::time_layer(tokens, attention, backward, repeats, 0)?;
            println!(
                "{}",
                serde_json::json!({"tokens": tokens, "median_ms": ms, "peak_mb": mb})
            );
            Ok(())
        }
        Cmd::Extract { image, f, out } => {
            let e = f.extractor()?;
            let feats = e.extract_file(&image)?;
            clustergnn::features::save_features(&out, &feats, &e.metadata())?;
            println!("{} keypoints -> {}", feats.len(), out.display());
            Ok(())
        }
        Cmd::BenchLightglue {
            features0,
            features1,
            keypoints,
            repeats,
            m,
        } => {
            let PairMatcher::LightGlue(net) = m.build()? else {
                bail!("bench-lightglue needs --matcher lightglue-disk");
            };
            let (f0, _) = clustergnn::features::load_features(&features0)?;
            let (f1, _) = clustergnn::features::load_features(&features1)?;
            let (ms, mb, matches, layers) =
                bench::time_lightglue(&net, &f0, &f1, keypoints, repeats)?;
            println!(
                "{}",
                serde_json::json!({"keypoints": keypoints, "median_ms": ms, "peak_mb": mb,
                    "matches": matches, "layers": layers, "matcher": m.label()})
            );
            Ok(())
        }
        Cmd::FitCenters {
            images,
            photos,
            cluster_from,
            kmeans_iterations,
            seed,
            out,
        } => {
            let lg_path = pretrained_path(PretrainedKind::LightGlueDisk)?;
            let net = clustergnn::model::lightglue::LightGlue::from_file(&lg_path)?;
            let disk = Disk::pretrained()?;
            let fit = clustergnn::train::centers::CenterFit {
                photos,
                stride: 4,
                kmeans_iterations,
                seed,
                options: ClusterOptions::paper(
                    cluster_from,
                    net.config.layers,
                    CenterSource::Fitted,
                ),
                disk: DiskOptions::default(),
            };
            let bar = progress_bar(photos as u64, "photos");
            let centers = clustergnn::train::centers::fit_lightglue_centers(
                &images,
                &net,
                &disk,
                &fit,
                |d, n| {
                    bar.set_length(n as u64);
                    bar.set_position(d as u64);
                },
            )?;
            bar.finish_and_clear();
            let out = out.unwrap_or(lg_path.clone());
            clustergnn::train::centers::save_with_centers(&lg_path, &centers, &out)?;
            println!("{} center sets -> {}", centers.len(), out.display());
            Ok(())
        }
        Cmd::Score {
            dataset,
            results,
            label,
            ransac_seed,
        } => {
            print!(
                "{}",
                eval::score(&dataset, &results, &label, ransac_seed)?.markdown()
            );
            Ok(())
        }
        Cmd::Convert {
            input,
            network,
            out,
            half,
        } => {
            let kind = clustergnn::weights::PretrainedKind::parse(&network)?;
            let out =
                out.unwrap_or_else(|| clustergnn::weights::models_dir().join(kind.file_name()));
            let n = clustergnn::convert::convert(&input, kind, &out, half)?;
            println!("{n} tensors -> {}", out.display());
            Ok(())
        }
        Cmd::SiftTime {
            image,
            max_keypoints,
        } => {
            let img = clustergnn::features::load_gray(&image)?;
            let opts = SiftOptions {
                max_keypoints,
                ..SiftOptions::default()
            };
            let t = Instant::now();
            let f = sift::extract(&img, &opts)?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            println!("{}", serde_json::json!({"ms": ms, "keypoints": f.len()}));
            Ok(())
        }
        Cmd::BenchOne {
            preset,
            keypoints,
            head,
            query_chunks,
            attention,
            repeats,
            max_seconds,
            seed,
            random_centers,
        } => {
            let row = bench::run_case(&BenchCase {
                preset,
                keypoints,
                head,
                query_chunks,
                attention,
                repeats,
                max_seconds,
                seed,
                fit_centers: !random_centers,
            })?;
            println!("{}", serde_json::to_string(&row)?);
            Ok(())
        }
    }
}

/// Exit codes: 0 success, 1 a user error (bad input, file, configuration), 2 an internal error.
fn exit_code(e: &anyhow::Error) -> u8 {
    match e.downcast_ref::<clustergnn::Error>() {
        Some(clustergnn::Error::Candle(_)) => 2,
        Some(_) => 1,
        None => 1,
    }
}

fn main() -> ExitCode {
    clustergnn::alloc::tune_allocator();
    clustergnn::alloc::quiet_idle_workers();
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .init();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(exit_code(&e))
        }
    }
}
