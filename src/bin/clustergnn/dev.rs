//! `clustergnn dev ...`: the developers' commands (benchmark children for scripts, fitting
//! centers), kept out of the user's `--help`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clustergnn::bench::{self, BenchCase};
use clustergnn::features::disk::{Disk, DiskOptions};
use clustergnn::features::sift::{self, SiftOptions};
use clustergnn::model::AttentionKind;
use clustergnn::model::lightglue::{CenterSource, ClusterOptions, LightGlue};
use clustergnn::pretrained::{PretrainedKind, pretrained_path};
use clustergnn::train::centers;

use crate::common::{MatcherArgs, follow, progress_bar};

#[derive(clap::Subcommand)]
pub enum DevCmd {
    /// Time LightGlue on two feature files' strongest keypoints and print JSON (used by
    /// scripts/bench_lightglue_torch.py).
    BenchLightglue(BenchLightglueArgs),
    /// Fit cluster centers for cluster-accelerated LightGlue on training photos (one synthetic
    /// pair each, DISK features) and write the weights with them (`--clusters fitted`).
    FitCenters(FitCentersArgs),
    /// Time one self-attention layer with its MLP and print JSON (used by
    /// scripts/attention_sdpa.py).
    BenchLayer(BenchLayerArgs),
    /// Time one SIFT extraction of an image (decoding excluded) and print JSON (used by
    /// scripts/sift_opencv.py).
    SiftTime(SiftTimeArgs),
    /// Time DISK (or `--network aliked`: ALIKED-N16) extraction of an image at 1024 px
    /// (decoding excluded; the median of `--repeats` after one untimed) and print JSON (used
    /// by scripts/disk_torch.py).
    DiskTime(DiskTimeArgs),
    /// Write an image as the RGB extractors see it (decoded by our reader, EXIF applied) to a
    /// PNG, so that another implementation can be fed exactly our pixels.
    DecodeRgb(DecodeRgbArgs),
    /// Decode JPEGs with our decoder alone, at 1, 1/2, 1/4 and 1/8 of the size, in colour and
    /// gray, into raw files and an index (used by scripts/jpeg_corpus.py to compare with
    /// OpenCV).
    DecodeJpegs(DecodeJpegsArgs),
    /// Raw SIFT of an image as OpenCV reports it (keypoints x, y, size, angle, response,
    /// octave; 0..255 descriptors) into a JSON file (used by scripts/sift_opencv.py).
    SiftDump(SiftDumpArgs),
    /// Measure one case in this process and print its JSON row (used by `bench`).
    BenchOne(BenchOneArgs),
    /// Estimate the homography of each problem of a JSON file (`[{"p0": [[x, y], ...], "p1":
    /// ...}, ...]`) by our LO-RANSAC over seeds, and write the estimates with the time of each
    /// (used by scripts/homography_versus.py).
    Homography(HomographyArgs),
}

impl DevCmd {
    pub fn run(self) -> Result<()> {
        match self {
            DevCmd::BenchLightglue(a) => a.run(),
            DevCmd::FitCenters(a) => a.run(),
            DevCmd::BenchLayer(a) => a.run(),
            DevCmd::SiftTime(a) => a.run(),
            DevCmd::DiskTime(a) => a.run(),
            DevCmd::DecodeRgb(a) => a.run(),
            DevCmd::DecodeJpegs(a) => a.run(),
            DevCmd::SiftDump(a) => a.run(),
            DevCmd::BenchOne(a) => a.run(),
            DevCmd::Homography(a) => a.run(),
        }
    }
}

/// The arguments of `clustergnn dev bench-lightglue`.
#[derive(clap::Args)]
pub struct BenchLightglueArgs {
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
}

impl BenchLightglueArgs {
    fn run(self) -> Result<()> {
        let BenchLightglueArgs {
            features0,
            features1,
            keypoints,
            repeats,
            m,
        } = self;
        // The features' kind, from the file (DISK when it does not say).
        let (_, meta) = clustergnn::weights::read_safetensors_metadata(&features0)?;
        let kind = meta
            .get("extractor")
            .and_then(|e| e.parse().ok())
            .unwrap_or(clustergnn::FeatureKind::Disk);
        let (name, matcher) = m.build(kind)?;
        let Some(net) = matcher.as_any().downcast_ref::<LightGlue>() else {
            bail!("bench-lightglue needs a LightGlue matcher (lightglue-disk, clustergnn-disk)");
        };
        let (f0, _) = clustergnn::features::load_features(&features0)?;
        let (f1, _) = clustergnn::features::load_features(&features1)?;
        let (ms, mb, matches, layers) = bench::time_lightglue(net, &f0, &f1, keypoints, repeats)?;
        println!(
            "{}",
            serde_json::json!({"keypoints": keypoints, "median_ms": ms, "peak_mb": mb,
                "matches": matches, "layers": layers, "matcher": m.label(&name)})
        );
        Ok(())
    }
}

/// The arguments of `clustergnn dev fit-centers`.
#[derive(clap::Args)]
pub struct FitCentersArgs {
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
    /// Keep every this many vectors of each attention call (bounds memory).
    #[arg(long, default_value_t = 4)]
    stride: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output weights (default: replace the models folder's lightglue-disk.safetensors).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl FitCentersArgs {
    fn run(self) -> Result<()> {
        let FitCentersArgs {
            images,
            photos,
            cluster_from,
            kmeans_iterations,
            stride,
            seed,
            out,
        } = self;
        let lg_path = pretrained_path(PretrainedKind::LightGlueDisk)?;
        let net = LightGlue::from_weights(&clustergnn::weights::open(&lg_path)?)?;
        let disk = Disk::pretrained()?;
        let fit = centers::CenterFit {
            photos,
            stride,
            kmeans_iterations,
            seed,
            options: ClusterOptions::paper(cluster_from, net.config.layers, CenterSource::Fitted),
            disk: DiskOptions::default(),
        };
        let bar = progress_bar(photos as u64, "photos");
        let c = centers::fit_lightglue_centers(&images, &net, &disk, &fit, follow(&bar))?;
        bar.finish_and_clear();
        let out = out.unwrap_or(lg_path.clone());
        centers::save_with_centers(&lg_path, &c, &out)?;
        println!("{} center sets -> {}", c.len(), out.display());
        Ok(())
    }
}

/// The arguments of `clustergnn dev bench-layer`.
#[derive(clap::Args)]
pub struct BenchLayerArgs {
    #[arg(long)]
    tokens: usize,
    #[arg(long, default_value = "fused")]
    attention: AttentionKind,
    #[arg(long)]
    backward: bool,
    #[arg(long, default_value_t = 3)]
    repeats: usize,
}

impl BenchLayerArgs {
    fn run(self) -> Result<()> {
        let BenchLayerArgs {
            tokens,
            attention,
            backward,
            repeats,
        } = self;
        let (ms, mb) = bench::time_layer(tokens, attention, backward, repeats, 0)?;
        println!(
            "{}",
            serde_json::json!({"tokens": tokens, "median_ms": ms, "peak_mb": mb})
        );
        Ok(())
    }
}

/// The arguments of `clustergnn dev sift-time`.
#[derive(clap::Args)]
pub struct SiftTimeArgs {
    image: PathBuf,
    #[arg(long, default_value_t = 2048)]
    max_keypoints: usize,
    /// Extractions timed (the median is printed) after one untimed.
    #[arg(long, default_value_t = 1)]
    repeats: usize,
}

impl SiftTimeArgs {
    fn run(self) -> Result<()> {
        let SiftTimeArgs {
            image,
            max_keypoints,
            repeats,
        } = self;
        let img = clustergnn::image::load_gray(&image)?;
        let opts = SiftOptions {
            max_keypoints,
            ..SiftOptions::default()
        };
        print_median_time(repeats, || Ok(sift::extract(&img, &opts)?.len()))?;
        Ok(())
    }
}

/// The arguments of `clustergnn dev disk-time`.
#[derive(clap::Args)]
pub struct DiskTimeArgs {
    image: PathBuf,
    #[arg(long, default_value_t = 2048)]
    max_keypoints: usize,
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    #[arg(long, default_value = "disk")]
    network: String,
}

impl DiskTimeArgs {
    fn run(self) -> Result<()> {
        let DiskTimeArgs {
            image,
            max_keypoints,
            repeats,
            network,
        } = self;
        let img = clustergnn::image::load_rgb(&image)?;
        if network == "aliked" {
            use clustergnn::features::aliked::{Aliked, AlikedOptions, AlikedVariant};
            let net = Aliked::pretrained(AlikedVariant::N16)?;
            let opts = AlikedOptions {
                max_keypoints,
                ..AlikedOptions::default()
            };
            print_median_time(repeats, || Ok(net.extract(&img, &opts)?.len()))?;
        } else {
            let net = Disk::pretrained()?;
            let opts = DiskOptions {
                max_keypoints,
                ..DiskOptions::default()
            };
            print_median_time(repeats, || Ok(net.extract(&img, &opts)?.len()))?;
        }
        Ok(())
    }
}

/// The arguments of `clustergnn dev decode-rgb`.
#[derive(clap::Args)]
pub struct DecodeRgbArgs {
    image: PathBuf,
    out: PathBuf,
    /// The grayscale image SIFT sees instead (8-bit PNG).
    #[arg(long)]
    gray: bool,
}

impl DecodeRgbArgs {
    fn run(self) -> Result<()> {
        let DecodeRgbArgs { image, out, gray } = self;
        if gray {
            let g = clustergnn::image::load_gray(&image)?;
            let px = image::GrayImage::from_fn(g.width, g.height, |x, y| {
                image::Luma([g.data[(y * g.width + x) as usize] as u8])
            });
            px.save(&out)?;
        } else {
            let img = clustergnn::image::load_rgb(&image)?;
            let (w, h) = (img.width, img.height);
            let plane = (w * h) as usize;
            let px = image::RgbImage::from_fn(w, h, |x, y| {
                let i = (y * w + x) as usize;
                let c = |k: usize| (img.data[k * plane + i] * 255.0).round() as u8;
                image::Rgb([c(0), c(1), c(2)])
            });
            px.save(&out)?;
        }
        Ok(())
    }
}

/// The arguments of `clustergnn dev decode-jpegs`.
#[derive(clap::Args)]
pub struct DecodeJpegsArgs {
    /// Where the decodes go: `I.rgbD` (RGB, interleaved) and `I.grayD` for the I-th file and
    /// each denominator D, and `index.tsv` (I, file, `ok` or `refused`, width, height, the
    /// warnings or the reason).
    #[arg(long, required_unless_present = "time")]
    out: Option<PathBuf>,
    /// Instead: time the full-size colour decode of each file (from memory) this many times
    /// after one untimed, and print a JSON row per file with the median (used by
    /// scripts/jpeg_speed.py).
    #[arg(long)]
    time: Option<usize>,
    files: Vec<PathBuf>,
}

impl DecodeJpegsArgs {
    fn run(self) -> Result<()> {
        use clustergnn::image::{MAX_IMAGE_PIXELS, jpeg};
        use std::io::Write;
        if let Some(repeats) = self.time {
            for file in &self.files {
                let bytes =
                    std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
                let decode = || {
                    jpeg::decode(&bytes, jpeg::Output::Native, MAX_IMAGE_PIXELS)
                        .map_err(|why| anyhow::anyhow!("{}: {why}", file.display()))
                };
                let (ms, d) = median_ms(repeats, decode)?;
                let row = serde_json::json!({
                    "file": file.display().to_string(),
                    "width": d.width,
                    "height": d.height,
                    "ms": ms,
                });
                println!("{row}");
            }
            return Ok(());
        }
        let out = self.out.context("--out")?;
        std::fs::create_dir_all(&out)?;
        let mut index = String::new();
        for (i, file) in self.files.iter().enumerate() {
            let bytes =
                std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
            let mut row = format!("{i}\t{}\t", file.display());
            let mut notes = Vec::new();
            for d in jpeg::SCALES {
                for (output, name) in [(jpeg::Output::Native, "rgb"), (jpeg::Output::Gray, "gray")]
                {
                    match jpeg::decode_scaled(&bytes, output, MAX_IMAGE_PIXELS, d) {
                        Ok(img) => {
                            let data = match (name, img.channels) {
                                ("rgb", 1) => img.data.iter().flat_map(|&v| [v; 3]).collect(),
                                _ => img.data,
                            };
                            std::fs::write(out.join(format!("{i}.{name}{d}")), data)?;
                            if d == 1 && name == "rgb" {
                                row += &format!("ok\t{}\t{}\t", img.width, img.height);
                                notes = img.warnings;
                            }
                        }
                        Err(why) => {
                            if d == 1 && name == "rgb" {
                                row += "refused\t0\t0\t";
                                notes = vec![why];
                            }
                        }
                    }
                }
            }
            index += &format!("{row}{}\n", notes.join("; ").replace(['\t', '\n'], " "));
        }
        std::fs::File::create(out.join("index.tsv"))?.write_all(index.as_bytes())?;
        Ok(())
    }
}

/// The arguments of `clustergnn dev sift-dump`.
#[derive(clap::Args)]
pub struct SiftDumpArgs {
    image: PathBuf,
    /// Keep the strongest this many (0: all).
    #[arg(long, default_value_t = 0)]
    max_keypoints: usize,
    #[arg(long)]
    out: PathBuf,
}

impl SiftDumpArgs {
    fn run(self) -> Result<()> {
        let SiftDumpArgs {
            image,
            max_keypoints,
            out,
        } = self;
        let img = clustergnn::image::load_gray(&image)?;
        let raw = sift::detect_and_compute(
            &img,
            &sift::SiftParams {
                n_features: max_keypoints,
                ..Default::default()
            },
        )?;
        let kps: Vec<[f32; 6]> = raw
            .keypoints
            .iter()
            .map(|k| [k.x, k.y, k.size, k.angle, k.response, k.octave as f32])
            .collect();
        let desc: Vec<Vec<u8>> = raw
            .descriptors
            .chunks_exact(sift::DESCR_LEN)
            .map(|d| d.iter().map(|&v| v as u8).collect())
            .collect();
        let json = serde_json::json!({"keypoints": kps, "descriptors": desc});
        clustergnn::io::write_atomic(&out, &serde_json::to_vec(&json)?)?;
        Ok(())
    }
}

/// The arguments of `clustergnn dev bench-one`.
#[derive(clap::Args)]
pub struct BenchOneArgs {
    /// The case as JSON (`clustergnn::bench::BenchCase`).
    case: String,
}

impl BenchOneArgs {
    fn run(self) -> Result<()> {
        let BenchOneArgs { case } = self;
        let case: BenchCase =
            serde_json::from_str(&case).context("a benchmark case must be JSON")?;
        let row = bench::run_case(&case)?;
        println!("{}", serde_json::to_string(&row)?);
        Ok(())
    }
}

/// Runs `f` once untimed, then `repeats` (at least 1) times, and prints the median time in ms
/// with the keypoint count `f` returns, as JSON.
fn print_median_time(repeats: usize, f: impl FnMut() -> Result<usize>) -> Result<()> {
    let (ms, n) = median_ms(repeats, f)?;
    println!("{}", serde_json::json!({"ms": ms, "keypoints": n}));
    Ok(())
}

/// The median of `repeats` timed calls of `f` (ms) after one untimed, and the last result.
fn median_ms<T>(repeats: usize, mut f: impl FnMut() -> Result<T>) -> Result<(f64, T)> {
    let mut last = f()?;
    let mut times = Vec::new();
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        last = std::hint::black_box(f()?);
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], last))
}

/// The arguments of `clustergnn dev homography`.
#[derive(clap::Args)]
pub struct HomographyArgs {
    problems: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// RANSAC seeds 0..N-1 (seed s solves problem set s when the file holds several sets:
    /// `[[problem, ...], ...]`, else every seed solves the one set).
    #[arg(long, default_value_t = 1)]
    seeds: u64,
    #[arg(long, default_value_t = 3.0)]
    threshold: f64,
    /// `lo-ransac`, `prosac` (the problems' order is their confidence) or `ransac`.
    #[arg(long, default_value = "lo-ransac", value_parser = crate::common::choice::<clustergnn::geometry::Estimator>())]
    estimator: clustergnn::geometry::Estimator,
    /// LO-RANSAC settings changed from their defaults, `NAME=VALUE` (the fields of
    /// `LoRansacOptions`: `homography_refine=false`, `min_iterations=100`, ...), for
    /// measuring a variant against the default.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    set: Vec<String>,
}

/// `LoRansacOptions` with `NAME=VALUE` settings applied.
fn lo_options_with(
    threshold: f64,
    seed: u64,
    estimator: clustergnn::geometry::Estimator,
    set: &[String],
) -> Result<clustergnn::geometry::LoRansacOptions> {
    let mut o = clustergnn::geometry::lo_options(threshold, seed, estimator);
    for kv in set {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--set {kv}: NAME=VALUE"))?;
        let flag = || {
            v.parse::<bool>()
                .with_context(|| format!("--set {kv}: true or false"))
        };
        let count = || {
            v.parse::<usize>()
                .with_context(|| format!("--set {kv}: a count"))
        };
        let real = || {
            v.parse::<f64>()
                .with_context(|| format!("--set {kv}: a number"))
        };
        match k {
            "homography_lm" => o.homography_lm = flag()?,
            "homography_refine" => o.homography_refine = flag()?,
            "prosac" => o.prosac = flag()?,
            "homography_refine_scale" => o.homography_refine_scale = Some(real()?),
            "min_iterations" => o.min_iterations = count()?,
            "max_iterations" => o.max_iterations = count()?,
            "lo_iterations" => o.lo_iterations = count()?,
            "confidence" => o.confidence = real()?,
            "trials_multiplier" => o.trials_multiplier = real()?,
            _ => bail!("--set {kv}: no LO-RANSAC setting {k}"),
        }
    }
    Ok(o)
}

#[derive(serde::Deserialize)]
struct HomographyProblem {
    p0: Vec<[f64; 2]>,
    p1: Vec<[f64; 2]>,
}

#[derive(serde::Deserialize)]
#[serde(untagged)]
enum HomographyProblems {
    One(Vec<HomographyProblem>),
    PerSeed(Vec<Vec<HomographyProblem>>),
}

impl HomographyArgs {
    fn run(self) -> Result<()> {
        let text = std::fs::read_to_string(&self.problems)
            .with_context(|| format!("reading {}", self.problems.display()))?;
        let sets = match serde_json::from_str(&text).context("homography problems must be JSON")? {
            HomographyProblems::One(set) => vec![set],
            HomographyProblems::PerSeed(sets) => sets,
        };
        if sets.len() != 1 && sets.len() as u64 != self.seeds {
            bail!("{} problem sets for {} seeds", sets.len(), self.seeds);
        }
        let mut rows = Vec::new();
        for seed in 0..self.seeds {
            let set = &sets[if sets.len() == 1 { 0 } else { seed as usize }];
            let mut hs = Vec::with_capacity(set.len());
            let mut us = Vec::with_capacity(set.len());
            let o = lo_options_with(self.threshold, seed, self.estimator, &self.set)?;
            for p in set {
                if p.p0.len() != p.p1.len() {
                    bail!("p0 and p1 differ in length");
                }
                let start = Instant::now();
                let h = if self.estimator == clustergnn::geometry::Estimator::Ransac {
                    clustergnn::geometry::estimate_homography_with(
                        self.estimator,
                        &p.p0,
                        &p.p1,
                        self.threshold,
                        seed,
                    )
                } else {
                    clustergnn::geometry::lo_ransac_homography(&p.p0, &p.p1, &o)
                };
                us.push(start.elapsed().as_secs_f64() * 1e6);
                hs.push(h.map(|e| e.model));
            }
            rows.push(serde_json::json!({"seed": seed, "H": hs, "us": us}));
        }
        clustergnn::io::write_atomic(&self.out, &serde_json::to_vec(&rows)?)?;
        Ok(())
    }
}
