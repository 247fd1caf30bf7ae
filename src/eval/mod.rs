//! The evaluation protocols of the paper: homography estimation (corner error, accuracy and AUC
//! at pixel thresholds) and relative pose (AUC of the pose error at 5, 10, 20 degrees), with a
//! resumable runner that writes one result file per pair.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::pairs::{GroundTruth, Pair, Protocol, read_pairs};
use crate::error::{Error, Result};
use crate::features::Extractor;
use crate::geometry::{self, Mat3};
use crate::matchers::Matcher;
use crate::types::{Features, Matches};

/// Seed of every RANSAC in the evaluation.
pub const RANSAC_SEED: u64 = 0;

pub use crate::matchers::{CLUSTERGNN_DISK, LIGHTGLUE_DISK};

/// The largest keypoint coordinate a result may hold, in pixels (no image is larger).
pub const MAX_COORDINATE: f32 = 1e6;

/// The per-pair result file, `<i>.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PairResult {
    pub keypoints0: Vec<[f32; 2]>,
    pub keypoints1: Vec<[f32; 2]>,
    pub matches: Vec<[usize; 2]>,
    pub scores: Vec<f32>,
    /// The turn of image 1 (degrees counter-clockwise) at which a turn search
    /// ([`crate::turns`]) found the matches; absent when none ran. Keypoints are upright
    /// either way.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turn_degrees: Option<f64>,
}

impl PairResult {
    pub fn new(f0: &Features, f1: &Features, m: &Matches) -> Self {
        let pairs = m.pairs();
        Self {
            keypoints0: f0.keypoints.clone(),
            keypoints1: f1.keypoints.clone(),
            matches: pairs.iter().map(|&(i, j, _)| [i, j]).collect(),
            scores: pairs.iter().map(|&(_, _, s)| s).collect(),
            turn_degrees: None,
        }
    }

    /// Checks that the matches index the keypoints, each keypoint at most once, one finite
    /// score per match, keypoints finite and within [`MAX_COORDINATE`] pixels; `path` names the
    /// file in the message.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let bad = |what: &str| {
            Err(Error::InvalidInput(format!(
                "{}: {what} (rerun with option `force`)",
                path.display()
            )))
        };
        if self
            .matches
            .iter()
            .any(|&[i, j]| i >= self.keypoints0.len() || j >= self.keypoints1.len())
        {
            return bad("matches beyond the keypoints");
        }
        if self.scores.len() != self.matches.len() {
            return bad("not one score per match");
        }
        if self.scores.iter().any(|s| !s.is_finite()) {
            return bad("scores that are not finite");
        }
        let sane = |k: &[f32; 2]| k.iter().all(|v| v.is_finite() && v.abs() <= MAX_COORDINATE);
        if !self.keypoints0.iter().chain(&self.keypoints1).all(sane) {
            return bad(&format!(
                "keypoints that are not finite or beyond {MAX_COORDINATE} px"
            ));
        }
        if !crate::types::one_to_one(&self.matches) {
            return bad("a keypoint matched twice (matches are one-to-one)");
        }
        Ok(())
    }

    /// The matched keypoints, in the file's order or, for PROSAC, most confident first (ties
    /// in the file's order).
    fn matched_points(&self, estimator: geometry::Estimator) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
        let p = |k: [f32; 2]| [k[0] as f64, k[1] as f64];
        let mut order: Vec<usize> = (0..self.matches.len()).collect();
        if estimator == geometry::Estimator::Prosac {
            order.sort_by(|&a, &b| self.scores[b].total_cmp(&self.scores[a]));
        }
        order
            .iter()
            .map(|&m| {
                let [i, j] = self.matches[m];
                (p(self.keypoints0[i]), p(self.keypoints1[j]))
            })
            .unzip()
    }
}

/// Metrics of one pair.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PairMetrics {
    /// Corner error (px) or pose error (degrees); infinite when estimation failed.
    pub error: f64,
    /// Fraction of matches that are correct under the ground truth.
    pub precision: f64,
    pub matches: usize,
}

/// Corner error and match precision at 3 px of a homography pair; `size0` is IMG0's size.
pub fn homography_metrics(
    r: &PairResult,
    h_true: &Mat3,
    size0: (u32, u32),
    seed: u64,
    estimator: geometry::Estimator,
) -> PairMetrics {
    let (p0, p1) = r.matched_points(estimator);
    let error = match geometry::estimate_homography_with(estimator, &p0, &p1, 3.0, seed) {
        Some(e) => geometry::corner_error(&e.model, h_true, size0),
        None => f64::INFINITY,
    };
    let correct = p0
        .iter()
        .zip(&p1)
        .filter(|(a, b)| {
            let q = geometry::apply_h(h_true, **a);
            ((q[0] - b[0]).powi(2) + (q[1] - b[1]).powi(2)).sqrt() < 3.0
        })
        .count();
    PairMetrics {
        error,
        precision: correct as f64 / p0.len().max(1) as f64,
        matches: p0.len(),
    }
}

/// Pose error and epipolar precision (symmetric epipolar distance < 5e-4) of a pose pair.
pub fn pose_metrics(
    r: &PairResult,
    k0: &Mat3,
    k1: &Mat3,
    r_true: &Mat3,
    t_true: &[f64; 3],
    seed: u64,
    estimator: geometry::Estimator,
) -> PairMetrics {
    let (p0, p1) = r.matched_points(estimator);
    // Both estimators threshold the Sampson error in pixels at 1 px.
    let error = match geometry::estimate_pose_with(estimator, &p0, &p1, k0, k1, 1.0, seed) {
        Some(e) => geometry::pose_error_deg(&e.model, r_true, t_true),
        None => f64::INFINITY,
    };
    let e_true = geometry::mat_mul(&geometry::skew(t_true), r_true);
    let n0 = geometry::normalize_points(&p0, k0);
    let n1 = geometry::normalize_points(&p1, k1);
    let correct = n0
        .iter()
        .zip(&n1)
        .filter(|(a, b)| geometry::symmetric_epipolar_distance(**a, **b, &e_true) < 5e-4)
        .count();
    PairMetrics {
        error,
        precision: correct as f64 / p0.len().max(1) as f64,
        matches: p0.len(),
    }
}

/// Aggregate of a protocol over all pairs.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Summary {
    pub protocol: String,
    pub pairs: usize,
    pub matcher: String,
    /// Homography: accuracy (fraction of pairs with corner error below) at 1, 3, 5 px.
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub accuracy: Vec<(f64, f64)>,
    /// (threshold, AUC): corner error at 1, 3, 5, 10 px, or pose error at 5, 10, 20 degrees.
    pub auc: Vec<(f64, f64)>,
    pub precision: f64,
    pub mean_matches: f64,
    pub per_pair: Vec<PairMetrics>,
}

/// Summarizes per-pair metrics.
pub fn summarize(protocol: Protocol, matcher: &str, per_pair: Vec<PairMetrics>) -> Summary {
    let errors: Vec<f64> = per_pair.iter().map(|m| m.error).collect();
    let n = per_pair.len().max(1) as f64;
    let (acc_t, auc_t): (&[f64], &[f64]) = match protocol {
        Protocol::Homography => (&[1.0, 3.0, 5.0], &[1.0, 3.0, 5.0, 10.0]),
        Protocol::Pose => (&[], &[5.0, 10.0, 20.0]),
    };
    Summary {
        protocol: format!("{protocol:?}").to_lowercase(),
        pairs: per_pair.len(),
        matcher: matcher.to_string(),
        accuracy: acc_t
            .iter()
            .map(|&t| (t, errors.iter().filter(|&&e| e < t).count() as f64 / n))
            .collect(),
        auc: auc_t
            .iter()
            .copied()
            .zip(geometry::auc(&errors, auc_t))
            .collect(),
        precision: per_pair.iter().map(|m| m.precision).sum::<f64>() / n,
        mean_matches: per_pair.iter().map(|m| m.matches as f64).sum::<f64>() / n,
        per_pair,
    }
}

impl Summary {
    /// The markdown table of the summary (percentages).
    pub fn markdown(&self) -> String {
        let mut head = vec!["matcher".to_string()];
        let mut row = vec![self.matcher.clone()];
        let unit = if self.protocol == "homography" {
            "px"
        } else {
            "deg"
        };
        for (t, a) in &self.accuracy {
            head.push(format!("acc@{t}{unit}"));
            row.push(format!("{:.1}", a * 100.0));
        }
        for (t, a) in &self.auc {
            head.push(format!("AUC@{t}{unit}"));
            row.push(format!("{:.1}", a * 100.0));
        }
        head.push("precision".into());
        row.push(format!("{:.1}", self.precision * 100.0));
        head.push("matches".into());
        row.push(format!("{:.0}", self.mean_matches));
        format!(
            "| {} |\n|{}|\n| {} |\n",
            head.join(" | "),
            vec!["---"; head.len()].join("|"),
            row.join(" | ")
        )
    }
}

/// Settings of an evaluation run.
pub struct EvalOptions {
    pub pairs_file: PathBuf,
    pub out: PathBuf,
    pub features: Extractor,
    pub matcher_name: String,
    pub force: bool,
    /// The robust estimator of the poses and homographies.
    pub estimator: crate::geometry::Estimator,
    /// Image 1 tried at this many turns ([`crate::turns`]; 1: upright only).
    pub turns: usize,
}

/// What a results folder was made with (`run.json`): a resumed evaluation must be the same.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunManifest {
    pub matcher: String,
    /// The pairs file's content hash (FNV-1a, hex).
    pub pairs_hash: String,
    /// The extractor's name and options.
    pub features: std::collections::BTreeMap<String, String>,
    /// The turn search's count (absent: 1, upright only, as before the search existed).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub turns: usize,
}

fn one() -> usize {
    1
}

fn is_one(n: &usize) -> bool {
    *n == 1
}

/// The content hash of a pairs file, as [`RunManifest::pairs_hash`] records it.
fn pairs_hash(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Ok(format!(
        "{:016x}",
        crate::io::fnv1a(crate::io::FNV_OFFSET, bytes)
    ))
}

/// Runs (or resumes) an evaluation: per-pair results in `out/<i>.json` (existing ones are reused
/// unless `force`), then `summary.json` and `summary.md`. Features are computed once per image
/// and kept in `out/features/`, so another matcher on the same folder reuses them. `out/run.json`
/// records the matcher, the pairs file and the features: resuming with other ones is refused
/// (with `force` everything is recomputed). `progress` is called after each pair.
pub fn run(
    opts: &EvalOptions,
    matcher: &dyn Matcher,
    mut progress: impl FnMut(usize, usize),
) -> Result<Summary> {
    let (protocol, pairs) = read_pairs(&opts.pairs_file)?;
    let manifest_path = opts.out.join("run.json");
    // A folder of the user's (files, but no run.json of an evaluation: none, or one that is
    // not eval's by its contents) is not written into: its summary.md could be theirs.
    let ours = std::fs::read(&manifest_path)
        .ok()
        .is_some_and(|b| serde_json::from_slice::<RunManifest>(&b).is_ok());
    let foreign = std::fs::read_dir(&opts.out).is_ok_and(|mut d| d.next().is_some()) && !ours;
    if foreign && !opts.force {
        return Err(Error::InvalidInput(format!(
            "{} holds files but no run.json of an evaluation: not a folder of `eval`'s; use \
             another output folder, or option `force` to write into it",
            opts.out.display()
        )));
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::io(&opts.out, e))?;
    let manifest = RunManifest {
        matcher: opts.matcher_name.clone(),
        pairs_hash: pairs_hash(&opts.pairs_file)?,
        features: opts.features.metadata().into_iter().collect(),
        turns: opts.turns,
    };
    let manifest_json = serde_json::to_string(&manifest).expect("serializes");
    let _lock = crate::io::WriterLock::acquire(&opts.out, &[("evaluation", &manifest_json)])?;
    crate::io::remove_stale_temps(&opts.out);
    crate::io::remove_stale_temps(&opts.out.join("features"));
    let has_results = pairs
        .iter()
        .any(|p| opts.out.join(format!("{}.json", p.index)).exists());
    if !opts.force && has_results {
        let old: Option<RunManifest> = std::fs::read(&manifest_path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        if old.as_ref() != Some(&manifest) {
            return Err(Error::InvalidInput(format!(
                "{} holds results made {} (this run: matcher `{}`, features {}); use another output folder, or option `force` to recompute them",
                opts.out.display(),
                match &old {
                    Some(o) => format!("with matcher `{}` and other settings or pairs", o.matcher),
                    None => "without a run.json (another tool or version)".to_string(),
                },
                manifest.matcher,
                manifest
                    .features
                    .get("extractor")
                    .map_or("?", |s| s.as_str()),
            )));
        }
    }
    crate::io::write_atomic(
        &manifest_path,
        &serde_json::to_vec_pretty(&manifest).expect("serializes"),
    )?;
    let mut metrics = Vec::with_capacity(pairs.len());
    for (done, pair) in pairs.iter().enumerate() {
        let path = opts.out.join(format!("{}.json", pair.index));
        let result = match (opts.force, std::fs::read(&path)) {
            (false, Ok(bytes)) => {
                let r = serde_json::from_slice::<PairResult>(&bytes).map_err(|e| {
                    Error::InvalidInput(format!(
                        "{} is corrupt ({e}); rerun with option `force`",
                        path.display()
                    ))
                })?;
                r.validate(&path)?;
                r
            }
            _ => {
                let r = match_pair(
                    pair,
                    &opts.features,
                    matcher,
                    &opts.out.join("features"),
                    opts.turns,
                )?;
                let json = serde_json::to_vec(&r).expect("serializes");
                crate::io::write_atomic(&path, &json)?;
                r
            }
        };
        metrics.push(pair_metrics(pair, &result, RANSAC_SEED, opts.estimator)?);
        progress(done + 1, pairs.len());
    }
    let summary = summarize(protocol, &opts.matcher_name, metrics);
    let json = serde_json::to_vec_pretty(&summary).expect("serializes");
    crate::io::write_atomic(&opts.out.join("summary.json"), &json)?;
    crate::io::write_atomic(&opts.out.join("summary.md"), summary.markdown().as_bytes())?;
    Ok(summary)
}

/// Scores results that another tool wrote: `dir/<i>.json` ([`PairResult`]: keypoints in
/// original pixels and matches) for every pair of `pairs_file`, with the same RANSAC and
/// metrics as [`run`] (RANSAC seeded with `seed`; [`RANSAC_SEED`] is eval's); writes
/// `summary.json` and `summary.md` there.
pub fn score(
    pairs_file: &Path,
    dir: &Path,
    label: &str,
    seed: u64,
    estimator: geometry::Estimator,
) -> Result<Summary> {
    let (protocol, pairs) = read_pairs(pairs_file)?;
    // Results that eval made name their pairs file: another one's are not scored.
    let manifest: Option<RunManifest> = std::fs::read(dir.join("run.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    let hash = pairs_hash(pairs_file)?;
    if let Some(m) = manifest.as_ref().filter(|m| m.pairs_hash != hash) {
        return Err(Error::InvalidInput(format!(
            "the results in {} were made by `eval` for another pairs file (its run.json: pairs \
             {}, this file: {hash}); score them against the pairs file they were made for",
            dir.display(),
            m.pairs_hash
        )));
    }
    // The summaries are replaced only in eval's folder or where they are a summary's.
    let summary_json = dir.join("summary.json");
    let ours = manifest.is_some()
        || std::fs::read(&summary_json)
            .ok()
            .is_some_and(|b| serde_json::from_slice::<Summary>(&b).is_ok());
    for f in [summary_json.clone(), dir.join("summary.md")] {
        if f.exists() && !ours {
            return Err(Error::InvalidInput(format!(
                "{} exists and is not a summary of `eval` or `score` (no summary.json of one \
                 nor run.json of `eval` beside it): move it, or score into another folder",
                f.display()
            )));
        }
    }
    let mut metrics = Vec::with_capacity(pairs.len());
    for pair in &pairs {
        let path = dir.join(format!("{}.json", pair.index));
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let r: PairResult = serde_json::from_slice(&bytes).map_err(|e| {
            Error::InvalidInput(format!("{} is not a pair result ({e})", path.display()))
        })?;
        r.validate(&path)?;
        fits_pair(&r, pair, pairs_file, &path)?;
        metrics.push(pair_metrics(pair, &r, seed, estimator)?);
    }
    let summary = summarize(protocol, label, metrics);
    let json = serde_json::to_vec_pretty(&summary).expect("serializes");
    crate::io::write_atomic(&dir.join("summary.json"), &json)?;
    crate::io::write_atomic(&dir.join("summary.md"), summary.markdown().as_bytes())?;
    Ok(summary)
}

/// An error unless every keypoint of a result lies within its pair's images (either way up,
/// a pixel of slack): results of another pairs file's images are not scored against this one.
fn fits_pair(r: &PairResult, pair: &Pair, pairs_file: &Path, path: &Path) -> Result<()> {
    for (kps, image) in [(&r.keypoints0, &pair.image0), (&r.keypoints1, &pair.image1)] {
        let (w, h) = image::image_dimensions(image)
            .map_err(|e| Error::InvalidInput(format!("cannot read {} ({e})", image.display())))?;
        let within = |k: &[f32; 2], w: u32, h: u32| {
            k[0] >= -1.0 && k[1] >= -1.0 && k[0] <= w as f32 && k[1] <= h as f32
        };
        if let Some(k) = kps.iter().find(|k| !within(k, w, h) && !within(k, h, w)) {
            return Err(Error::InvalidInput(format!(
                "{}: keypoint ({}, {}) lies outside {} ({w} x {h} pixels), the image of line {} \
                 of {}: these are not results of this pairs file",
                path.display(),
                k[0],
                k[1],
                image.display(),
                pair.line,
                pairs_file.display()
            )));
        }
    }
    Ok(())
}

fn match_pair(
    pair: &Pair,
    opts: &Extractor,
    matcher: &dyn Matcher,
    cache: &Path,
    turns: usize,
) -> Result<PairResult> {
    let f0 = opts.extract_file_cached(&pair.image0, Some(cache))?;
    let f1 = opts.extract_file_cached(&pair.image1, Some(cache))?;
    // With one turn this is the matcher alone.
    let source = crate::turns::Source::Extract {
        extractor: opts,
        image1: &pair.image1,
    };
    let t = crate::turns::match_turned(matcher, &f0, &f1, source, turns, RANSAC_SEED)?;
    Ok(PairResult {
        turn_degrees: (turns > 1).then_some(t.degrees),
        ..PairResult::new(&f0, t.features1.as_ref().unwrap_or(&f1), &t.matches)
    })
}

fn pair_metrics(
    pair: &Pair,
    r: &PairResult,
    seed: u64,
    estimator: geometry::Estimator,
) -> Result<PairMetrics> {
    Ok(match &pair.truth {
        GroundTruth::Homography(h) => {
            let (w, h0) = image::image_dimensions(&pair.image0).map_err(|e| {
                Error::InvalidInput(format!("cannot read {} ({e})", pair.image0.display()))
            })?;
            homography_metrics(r, h, (w, h0), seed, estimator)
        }
        GroundTruth::Pose { k0, k1, r: rt, t } => pose_metrics(r, k0, k1, rt, t, seed, estimator),
    })
}
