//! Visual localization against a sparse 3-D model, hloc's `localize_sfm` pipeline:
//!
//! 1. the reference images are the model's registered images; their features are extracted
//!    once into the work folder (`work/features/`, reused across queries and runs) and must be
//!    the model's 2-D points (the model built from these features: `match-pairs`,
//!    `export-colmap`, COLMAP's mapper), which is checked;
//! 2. each query's features; its intrinsics from [`Query::camera`] (hloc's
//!    `queries_with_intrinsics.txt`), else the EXIF focal length in 35 mm terms, else hloc's
//!    guess, a SIMPLE_RADIAL camera of focal length 1.2 x the longer side (the log says which);
//! 3. retrieval: the `k` reference images nearest the query by VLAD global descriptor (the
//!    vocabulary of `match-pairs --retrieval`; the references' descriptors kept in
//!    `work/retrieval.safetensors`), or the pairs of a file (hloc's `query reference` lines);
//! 4. the query matched with each retrieved image, the matches lifted to 2D-3D through the
//!    reference keypoints' 3-D points;
//! 5. optionally ([`LocalizeOptions::covisibility`]) the retrieved images split into
//!    covisibility clusters (images that see a common 3-D point), a pose per cluster, the one
//!    with the most inliers kept, as hloc's `covisibility_clustering`;
//! 6. the absolute pose by LO-RANSAC ([`crate::geometry::absolute_pose`]).
//!
//! Each query's result is a JSON record in `work/queries/`, naming what it depends on (the
//! query image's content hash, the features, the matcher, the model's files, the options): a
//! rerun skips a query whose record still matches and redoes one that does not, so runs resume
//! and shard (`shard` I/N: the queries whose index is I modulo N). The results file (hloc's and
//! the Long-Term Visual Localization benchmark's `name qw qx qy qz tx ty tz`, world to camera,
//! one line per localized query) and the log (a JSON line per query) are then written from the
//! records of every query, atomically. A query that cannot be localized gets no pose line,
//! only its reason in the log: never a made-up pose.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::collection::retrieval::{GlobalStore, Vocabulary};
use crate::colmap_model::{self, Reconstruction};
use crate::error::{Error, Result};
use crate::features::Extractor;
use crate::geometry::{
    AbsolutePoseOptions, Camera, CameraModel, absolute_pose, rotation_to_quaternion,
};
use crate::io::{FNV_OFFSET, fnv1a};
use crate::matchers::Matcher;
use crate::types::Features;

/// A query image: its name in the results, its file, and its camera if known.
#[derive(Debug, Clone)]
pub struct Query {
    pub name: String,
    pub path: PathBuf,
    pub camera: Option<Camera>,
}

/// Which reference images each query is matched with.
#[derive(Debug, Clone)]
pub enum ReferenceSpec {
    /// The `k` nearest by global descriptor (the shipped vocabulary of the features, or this
    /// one).
    Retrieval {
        k: usize,
        vocabulary: Option<PathBuf>,
    },
    /// hloc's pairs file: `QUERY REFERENCE` lines (the query's name, the model's image name).
    Pairs(PathBuf),
}

/// Settings of [`localize`].
pub struct LocalizeOptions {
    /// The sparse model's folder (cameras, images, points3D; `.bin` or `.txt`).
    pub model: PathBuf,
    /// The folder of the model's images (names as the model gives them).
    pub images: PathBuf,
    pub queries: Vec<Query>,
    pub features: Extractor,
    /// The matcher's name and options, recorded with each result.
    pub matcher_label: String,
    pub references: ReferenceSpec,
    pub pose: AbsolutePoseOptions,
    pub covisibility: bool,
    /// The results file.
    pub out: PathBuf,
    /// Features, global descriptors and per-query records.
    pub work: PathBuf,
    pub shard: (usize, usize),
    /// Also write each query's 2D-3D correspondences (those of the pose's covisibility
    /// cluster, or all) to `work/correspondences/NAME.json`, as hloc's `results_logs.pkl`
    /// keeps them: to compare estimators, or to look at a failure.
    pub save_correspondences: bool,
    /// When a pose counts as a localization.
    pub gate: PoseGate,
    /// Each query tried at this many in-plane turns against each reference image
    /// ([`crate::turns`], the query's keypoints described again on each turned copy); 1:
    /// upright only.
    pub turns: usize,
}

/// When an estimated pose is reported: enough inliers, a large enough share of the 2D-3D
/// correspondences, and an image large enough that the inlier threshold means something.
/// Below it, the query is "not localized" with the reason; never a made-up pose.
///
/// The defaults are measured (`scripts/localization_gate.py`, docs/localization.md, 61 true
/// and 70 unrelated queries of seven scenes): true queries have a median of 300-380 inliers
/// at ratios of 0.58-0.76; photos of other places, which the estimator gives a pose 62 times
/// in 70, a median of 12.5 inliers (at most 50) at a ratio of 0.12. At 50 and 0.25 no
/// unrelated photo keeps its pose, and 86 % of the true ones keep theirs (those refused are
/// the ones with few inliers, whose poses are the worst); COLMAP's 30 and 0.25 let one
/// unrelated photo through (31 inliers, 0.30).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseGate {
    /// The fewest inliers of a reported pose.
    pub min_inliers: usize,
    /// The smallest share of the 2D-3D correspondences (of the pose's covisibility cluster)
    /// that are inliers.
    pub min_inlier_ratio: f64,
}

impl Default for PoseGate {
    fn default() -> Self {
        Self {
            min_inliers: 50,
            min_inlier_ratio: 0.25,
        }
    }
}

impl PoseGate {
    /// An error unless the settings make sense.
    pub fn check(&self) -> Result<()> {
        if !(0.0..=1.0).contains(&self.min_inlier_ratio) {
            return Err(Error::InvalidInput(format!(
                "the minimum inlier ratio must be between 0 and 1, not {}",
                self.min_inlier_ratio
            )));
        }
        Ok(())
    }

    /// Why a pose of `inliers` among `correspondences` is not reported, or None.
    fn refuses(&self, inliers: usize, correspondences: usize) -> Option<String> {
        let ratio = inliers as f64 / correspondences.max(1) as f64;
        if inliers < self.min_inliers {
            Some(format!(
                "the best pose has {inliers} inliers among {correspondences} 2D-3D \
                 correspondences, fewer than the {} a localization needs (option min_inliers)",
                self.min_inliers
            ))
        } else if ratio < self.min_inlier_ratio {
            Some(format!(
                "the best pose has {inliers} inliers among {correspondences} 2D-3D \
                 correspondences ({:.1} %), below the {:.1} % a localization needs (option \
                 min_inlier_ratio)",
                100.0 * ratio,
                100.0 * self.min_inlier_ratio
            ))
        } else {
            None
        }
    }
}

/// The largest chance that a point anywhere in the image falls within the inlier threshold of
/// a given pixel (the threshold's disc over the image's area): above it, an image is too small
/// for its threshold and inliers say nothing (16 x 12 pixels at 12 px: every point is one).
pub const MAX_CHANCE_INLIER: f64 = 0.01;

/// Why an image of `width` x `height` is too small for the inlier threshold `threshold`, or
/// None.
fn too_small(width: u32, height: u32, threshold: f64) -> Option<String> {
    let chance =
        std::f64::consts::PI * threshold * threshold / (f64::from(width) * f64::from(height));
    (chance > MAX_CHANCE_INLIER).then(|| {
        format!(
            "the image is {width} x {height} pixels: at the {threshold} px inlier threshold a \
             random point is an inlier by chance {:.1} % of the time (at most {} % gives a \
             pose that means something); give a larger image or a smaller threshold",
            100.0 * chance.min(1.0),
            100.0 * MAX_CHANCE_INLIER
        )
    })
}

/// A query's 2D-3D correspondences, as [`LocalizeOptions::save_correspondences`] writes them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedCorrespondences {
    pub name: String,
    /// The key of the query's record: the file belongs to that record only.
    pub key: String,
    pub camera_model: String,
    pub width: u64,
    pub height: u64,
    pub camera_params: Vec<f64>,
    /// Pixels in COLMAP's convention (the centre of the top-left pixel at (0.5, 0.5)).
    pub points2d: Vec<[f64; 2]>,
    pub points3d: Vec<[f64; 3]>,
    pub point3d_ids: Vec<u64>,
}

/// Where a query's intrinsics came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IntrinsicsSource {
    Given,
    Exif,
    Guess,
}

/// Wall time of each stage of a query, in milliseconds.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    pub features: f64,
    pub retrieval: f64,
    pub matching: f64,
    pub pose: f64,
}

/// The record of one query (a line of the log).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueryRecord {
    pub name: String,
    /// What the result depends on; a record whose key differs is redone.
    pub key: String,
    pub localized: bool,
    /// Why not, when not.
    pub reason: Option<String>,
    /// World to camera: `(qw, qx, qy, qz)` and `t`.
    pub qvec: Option<[f64; 4]>,
    pub tvec: Option<[f64; 3]>,
    pub intrinsics: IntrinsicsSource,
    pub camera_model: String,
    pub camera_params: Vec<f64>,
    pub retrieved: Vec<String>,
    pub correspondences: usize,
    pub inliers: usize,
    /// The covisibility cluster the pose came from (its image count), when clustering.
    pub cluster_size: Option<usize>,
    pub times_ms: StageTimes,
    /// With a turn search: the query's turn (degrees counter-clockwise) against the reference
    /// image it matched most.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turn_degrees: Option<f64>,
}

/// What [`localize`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalizeSummary {
    /// Queries of this shard processed now, and skipped as done.
    pub processed: usize,
    pub skipped: usize,
    /// Of all queries with a record: localized, and not.
    pub localized: usize,
    pub failed: usize,
    /// Queries of the list that have no record yet (other shards' work).
    pub pending: usize,
    pub log: PathBuf,
}

/// The default work folder of a results file: `results.txt` -> `results.txt.work/`.
pub fn default_work(out: &Path) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".work");
    PathBuf::from(s)
}

/// Whether `out` is a results file that [`localize`] wrote: every line a name and seven finite
/// numbers (hloc's format), with its log beside it, each line of which is a query record.
/// Recognised by its contents, so that a file of the user's of the same name is never taken
/// for one.
pub fn is_results_file(out: &Path) -> bool {
    let (Ok(results), Ok(log)) = (
        std::fs::read_to_string(out),
        std::fs::read_to_string(log_path(out)),
    ) else {
        return false;
    };
    let pose_line = |l: &str| {
        let t: Vec<&str> = l.split_whitespace().collect();
        t.len() >= 8
            && t[t.len() - 7..]
                .iter()
                .all(|v| v.parse::<f64>().is_ok_and(f64::is_finite))
    };
    results
        .lines()
        .filter(|l| !l.trim().is_empty())
        .all(pose_line)
        && log
            .lines()
            .filter(|l| !l.trim().is_empty())
            .all(|l| serde_json::from_str::<QueryRecord>(l).is_ok())
}

/// The log file beside a results file: `results.txt` -> `results.txt.log.jsonl`.
pub fn log_path(out: &Path) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".log.jsonl");
    PathBuf::from(s)
}

/// hloc's `queries_with_intrinsics.txt`: `NAME MODEL WIDTH HEIGHT PARAMS...` lines.
pub fn read_query_cameras(path: &Path) -> Result<HashMap<String, Camera>> {
    let text = crate::io::read_text(path)?;
    let mut out = HashMap::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim_start_matches('\u{feff}').trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let tok: Vec<&str> = line.split_whitespace().collect();
        let camera = parse_camera(&tok[1..])
            .map_err(|e| Error::InvalidInput(format!("{} line {}: {e}", path.display(), ln + 1)))?;
        if out.insert(tok[0].to_string(), camera).is_some() {
            return Err(Error::InvalidInput(format!(
                "{} line {}: {} again",
                path.display(),
                ln + 1,
                tok[0]
            )));
        }
    }
    Ok(out)
}

/// `MODEL WIDTH HEIGHT PARAMS...` as a camera the pose solver supports.
fn parse_camera(tok: &[&str]) -> Result<Camera> {
    let bad = |m: String| Error::InvalidInput(m);
    if tok.len() < 3 {
        return Err(bad("a camera is MODEL WIDTH HEIGHT PARAMS...".into()));
    }
    let model = CameraModel::from_name(tok[0])?;
    let int = |s: &str| {
        s.parse::<u64>()
            .ok()
            .filter(|&v| v > 0)
            .ok_or_else(|| bad(format!("image size {s:?} is not a positive integer")))
    };
    let (w, h) = (int(tok[1])?, int(tok[2])?);
    let params = tok[3..]
        .iter()
        .map(|s| {
            s.parse::<f64>()
                .map_err(|_| bad(format!("camera parameter {s:?} is not a number")))
        })
        .collect::<Result<Vec<f64>>>()?;
    let camera = Camera::new(model, w, h, params)?;
    camera.require_perspective()?;
    Ok(camera)
}

/// The queries of a folder (its images) or of a list file (a query per line: a path relative
/// to the list's folder, optionally followed by its camera, `MODEL WIDTH HEIGHT PARAMS...`, so
/// that hloc's `queries_with_intrinsics.txt` is a list); cameras of `cameras` (hloc's format)
/// are given to the queries they name, and must all name a query.
pub fn read_queries(spec: &Path, cameras: Option<&Path>) -> Result<Vec<Query>> {
    let mut queries = if spec.is_dir() {
        crate::io::list_images(spec)?
            .into_iter()
            .map(|name| Query {
                path: spec.join(&name),
                name,
                camera: None,
            })
            .collect::<Vec<_>>()
    } else {
        let text = crate::io::read_text(spec)?;
        let root = spec.parent().unwrap_or(Path::new("."));
        let mut out = Vec::new();
        for (ln, line) in text.lines().enumerate() {
            let line = line.trim_start_matches('\u{feff}').trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let tok: Vec<&str> = line.split_whitespace().collect();
            let camera = if tok.len() > 1 {
                Some(parse_camera(&tok[1..]).map_err(|e| {
                    Error::InvalidInput(format!("{} line {}: {e}", spec.display(), ln + 1))
                })?)
            } else {
                None
            };
            out.push(Query {
                name: tok[0].to_string(),
                path: root.join(tok[0]),
                camera,
            });
        }
        if out.is_empty() {
            return Err(Error::InvalidInput(format!(
                "query list {} names no image",
                spec.display()
            )));
        }
        out
    };
    let mut seen = BTreeSet::new();
    if let Some(q) = queries.iter().find(|q| !seen.insert(q.name.clone())) {
        return Err(Error::InvalidInput(format!(
            "query {} is listed twice",
            q.name
        )));
    }
    if let Some(path) = cameras {
        let mut given = read_query_cameras(path)?;
        for q in &mut queries {
            if let Some(c) = given.remove(&q.name) {
                q.camera = Some(c);
            }
        }
        if let Some(name) = given.keys().min() {
            return Err(Error::InvalidInput(format!(
                "{} gives a camera for {name}, which is not among the queries",
                path.display()
            )));
        }
    }
    Ok(queries)
}

/// hloc's pairs file as query name -> reference names (in file order, each once).
fn read_pairs(path: &Path, rec: &Reconstruction) -> Result<HashMap<String, Vec<String>>> {
    let names: BTreeSet<&str> = rec.images.values().map(|im| im.name.as_str()).collect();
    let mut out: HashMap<String, Vec<String>> = HashMap::new();
    for (ln, query, reference) in crate::io::read_name_pairs(path, "QUERY REFERENCE")? {
        if !names.contains(reference.as_str()) {
            return Err(Error::InvalidInput(format!(
                "{} line {ln}: reference {reference} is not an image of the model",
                path.display(),
            )));
        }
        let refs = out.entry(query).or_default();
        if !refs.contains(&reference) {
            refs.push(reference);
        }
    }
    Ok(out)
}

fn file_hash(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Ok(format!("{:016x}", fnv1a(FNV_OFFSET, bytes)))
}

/// The model's content hash (its three files).
fn model_hash(dir: &Path) -> Result<String> {
    let format = colmap_model::detect_format(dir)?;
    let ext = if format == colmap_model::ModelFormat::Binary {
        "bin"
    } else {
        "txt"
    };
    let mut h = FNV_OFFSET;
    for n in ["cameras", "images", "points3D"] {
        let p = dir.join(format!("{n}.{ext}"));
        h = fnv1a(h, std::fs::read(&p).map_err(|e| Error::io(&p, e))?);
    }
    Ok(format!("{h:016x}"))
}

/// The camera of a query and where it came from; a given camera for another size of the image
/// is rescaled when the image is a scaled copy (with a log line), else the reason the query
/// cannot be localized.
fn query_camera(
    q: &Query,
    f: &Features,
) -> std::result::Result<(Camera, IntrinsicsSource), (Camera, String)> {
    let (w, h) = f.image_size;
    if let Some(c) = &q.camera {
        if (c.width, c.height) == (u64::from(w), u64::from(h)) {
            return Ok((c.clone(), IntrinsicsSource::Given));
        }
        return match c.rescaled(u64::from(w), u64::from(h)) {
            Some(r) => {
                tracing::info!(
                    "query {}: its camera is for {} x {} pixels, the image is {w} x {h}: focal \
                     length and principal point scaled by {:.4}",
                    q.name,
                    c.width,
                    c.height,
                    f64::from(w) / c.width as f64
                );
                Ok((r, IntrinsicsSource::Given))
            }
            None => Err((
                c.clone(),
                format!(
                    "its camera is for {} x {} pixels, but the image is {w} x {h}, not a scaled \
                     copy{}; give the camera of this image",
                    c.width,
                    c.height,
                    if (c.width, c.height) == (u64::from(h), u64::from(w)) {
                        " (turned: the image is read upright by its EXIF orientation)"
                    } else {
                        ""
                    }
                ),
            )),
        };
    }
    // COLMAP's principal point: the image centre, in its convention.
    let (cx, cy) = (f64::from(w) / 2.0, f64::from(h) / 2.0);
    let (focal, source) = match crate::image::exif::exif_focal_px(&q.path, w, h) {
        Some(fp) => (fp, IntrinsicsSource::Exif),
        None => (1.2 * f64::from(w.max(h)), IntrinsicsSource::Guess),
    };
    let camera = Camera {
        model: CameraModel::SIMPLE_RADIAL,
        width: u64::from(w),
        height: u64::from(h),
        params: vec![focal, cx, cy, 0.0],
    };
    Ok((camera, source))
}

/// The reference side: the model, its images' features (checked against its 2-D points once
/// each), and their global descriptors when retrieving.
struct References<'a> {
    o: &'a LocalizeOptions,
    rec: Reconstruction,
    /// Image ids in name order.
    ids: Vec<u32>,
    by_name: HashMap<String, u32>,
    checked: std::cell::RefCell<BTreeSet<u32>>,
    retrieval: Option<(Vocabulary, Vec<f32>)>,
    pairs: Option<HashMap<String, Vec<String>>>,
}

impl References<'_> {
    fn features(&self, id: u32) -> Result<Features> {
        let im = &self.rec.images[&id];
        let path = self.o.images.join(&im.name);
        if !path.is_file() {
            return Err(Error::InvalidInput(format!(
                "reference image {} of the model is not in {}",
                im.name,
                self.o.images.display()
            )));
        }
        let f = self
            .o
            .features
            .extract_file_cached(&path, Some(&self.o.work.join("features")))?;
        if self.checked.borrow().contains(&id) {
            return Ok(f);
        }
        // The model's 2-D points must be these keypoints (COLMAP's +0.5 convention).
        let agree = f.keypoints.len() == im.points2d.len()
            && f.keypoints.iter().zip(&im.points2d).all(|(k, p)| {
                (f64::from(k[0]) + 0.5 - p.xy[0]).abs() < 1e-2
                    && (f64::from(k[1]) + 0.5 - p.xy[1]).abs() < 1e-2
            });
        if !agree {
            return Err(Error::InvalidInput(format!(
                "reference image {}: its {} features ({} keypoints) are not the model's {} 2-D \
                 points; build the model from the same features (match-pairs and \
                 export-colmap with the same feature options, then COLMAP's mapper)",
                im.name,
                self.o.features.name(),
                f.keypoints.len(),
                im.points2d.len()
            )));
        }
        self.checked.borrow_mut().insert(id);
        Ok(f)
    }

    /// The reference images of a query, best first.
    fn retrieve(&self, name: &str, f: &Features) -> Result<Vec<u32>> {
        if let Some(pairs) = &self.pairs {
            return Ok(pairs
                .get(name)
                .map(|refs| refs.iter().map(|r| self.by_name[r]).collect())
                .unwrap_or_default());
        }
        let (Some((vocabulary, global)), ReferenceSpec::Retrieval { k, .. }) =
            (&self.retrieval, &self.o.references)
        else {
            return Ok(Vec::new());
        };
        let q = vocabulary.vlad(f)?;
        let dim = q.len();
        let mut scored: Vec<(f32, u32)> = global
            .chunks_exact(dim.max(1))
            .zip(&self.ids)
            .map(|(g, &id)| (g.iter().zip(&q).map(|(a, b)| a * b).sum::<f32>(), id))
            .collect();
        scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        Ok(scored.into_iter().take(*k).map(|(_, id)| id).collect())
    }
}

/// The covisibility clusters of `ids`: connected components of "sees a common 3-D point",
/// largest first (ties: the earliest retrieved first), each in retrieval order.
fn covisibility_clusters(rec: &Reconstruction, ids: &[u32]) -> Vec<Vec<u32>> {
    let seen: Vec<BTreeSet<u64>> = ids
        .iter()
        .map(|id| {
            rec.images[id]
                .points2d
                .iter()
                .filter_map(|p| p.point3d_id)
                .collect()
        })
        .collect();
    let mut component: Vec<usize> = (0..ids.len()).collect();
    fn root(c: &mut [usize], mut i: usize) -> usize {
        while c[i] != i {
            c[i] = c[c[i]];
            i = c[i];
        }
        i
    }
    for a in 0..ids.len() {
        for b in a + 1..ids.len() {
            if !seen[a].is_disjoint(&seen[b]) {
                let (ra, rb) = (root(&mut component, a), root(&mut component, b));
                component[ra.max(rb)] = ra.min(rb);
            }
        }
    }
    let mut groups: BTreeMap<usize, Vec<u32>> = BTreeMap::new();
    for (i, &id) in ids.iter().enumerate() {
        let r = root(&mut component, i);
        groups.entry(r).or_default().push(id);
    }
    let mut out: Vec<(usize, Vec<u32>)> = groups.into_iter().collect();
    out.sort_by(|a, b| b.1.len().cmp(&a.1.len()).then(a.0.cmp(&b.0)));
    out.into_iter().map(|(_, g)| g).collect()
}

/// One query's 2D-3D correspondences from its matches with each reference: (pixel in COLMAP's
/// convention, world point) per reference image, duplicates of a (keypoint, 3-D point) pair
/// across references once.
type Lifted = Vec<(u32, Vec<(usize, u64)>)>;

/// A query's features `f` matched with a reference image's `fr` (query first); with a turn
/// search ([`LocalizeOptions::turns`]) the query is the image turned, and the turn found comes
/// with the matches.
fn match_reference(
    refs: &References,
    matcher: &dyn Matcher,
    q: &Query,
    f: &Features,
    fr: &Features,
) -> Result<(crate::types::Matches, Option<f64>)> {
    if refs.o.turns == 1 {
        return Ok((matcher.match_features(f, fr)?, None));
    }
    let source = crate::turns::Source::Describe {
        extractor: &refs.o.features,
        image1: &q.path,
        cache: Some(&refs.o.work.join("features")),
    };
    let t = crate::turns::match_turned(matcher, fr, f, source, refs.o.turns, refs.o.pose.seed)?;
    Ok((t.matches.swapped(), Some(t.degrees)))
}

fn localize_one(
    refs: &References,
    matcher: &dyn Matcher,
    q: &Query,
    key: String,
) -> Result<(QueryRecord, SavedCorrespondences)> {
    let mut times = StageTimes::default();
    let t = Instant::now();
    let f = refs
        .o
        .features
        .extract_file_cached(&q.path, Some(&refs.o.work.join("features")))?;
    times.features = t.elapsed().as_secs_f64() * 1e3;
    let (camera, intrinsics, refused) = match query_camera(q, &f) {
        Ok((c, i)) => (c, i, None),
        Err((c, why)) => (c, IntrinsicsSource::Given, Some(why)),
    };
    let refused =
        refused.or_else(|| too_small(f.image_size.0, f.image_size.1, refs.o.pose.threshold));
    let mut saved = SavedCorrespondences {
        name: q.name.clone(),
        key: key.clone(),
        camera_model: camera.model.name().to_string(),
        width: camera.width,
        height: camera.height,
        camera_params: camera.params.clone(),
        points2d: Vec::new(),
        points3d: Vec::new(),
        point3d_ids: Vec::new(),
    };
    let mut record = QueryRecord {
        name: q.name.clone(),
        key,
        localized: false,
        reason: None,
        qvec: None,
        tvec: None,
        intrinsics,
        camera_model: camera.model.name().to_string(),
        camera_params: camera.params.clone(),
        retrieved: Vec::new(),
        correspondences: 0,
        inliers: 0,
        cluster_size: None,
        times_ms: times.clone(),
        turn_degrees: None,
    };
    if let Some(why) = refused {
        record.reason = Some(why);
        return Ok((record, saved));
    }
    let t = Instant::now();
    let retrieved = refs.retrieve(&q.name, &f)?;
    record.times_ms.retrieval = t.elapsed().as_secs_f64() * 1e3;
    record.retrieved = retrieved
        .iter()
        .map(|id| refs.rec.images[id].name.clone())
        .collect();
    if retrieved.is_empty() {
        record.reason = Some("no reference image retrieved (or paired) for it".into());
        return Ok((record, saved));
    }
    let t = Instant::now();
    let mut lifted: Lifted = Vec::new();
    let mut most = 0;
    for &id in &retrieved {
        let fr = refs.features(id)?;
        let (m, turn) = match_reference(refs, matcher, q, &f, &fr)?;
        if let Some(d) = turn.filter(|_| m.len() > most) {
            most = m.len();
            record.turn_degrees = Some(d);
        }
        let im = &refs.rec.images[&id];
        let pairs: Vec<(usize, u64)> = m
            .pairs()
            .into_iter()
            .filter_map(|(i, j, _)| im.points2d.get(j)?.point3d_id.map(|p| (i, p)))
            .collect();
        lifted.push((id, pairs));
    }
    record.times_ms.matching = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let groups = if refs.o.covisibility {
        covisibility_clusters(&refs.rec, &retrieved)
    } else {
        vec![retrieved.clone()]
    };
    let mut best: Option<(crate::geometry::AbsolutePose, usize, usize)> = None;
    let mut total = 0;
    for group in &groups {
        let mut seen = BTreeSet::new();
        let (mut p2, mut p3, mut pids) = (Vec::new(), Vec::new(), Vec::new());
        for (id, pairs) in &lifted {
            if !group.contains(id) {
                continue;
            }
            for &(i, pid) in pairs {
                if seen.insert((i, pid)) {
                    let k = f.keypoints[i];
                    p2.push([f64::from(k[0]) + 0.5, f64::from(k[1]) + 0.5]);
                    p3.push(refs.rec.points3d[&pid].xyz);
                    pids.push(pid);
                }
            }
        }
        let est = absolute_pose(&p2, &p3, &camera, &refs.o.pose)?;
        // The saved correspondences: the pose's group, else the largest.
        let keep = match (&est, &best) {
            (Some(e), Some(b)) => e.num_inliers > b.0.num_inliers,
            (Some(_), None) => true,
            (None, None) => p2.len() > total,
            (None, Some(_)) => false,
        };
        total = total.max(p2.len());
        if keep {
            (saved.points2d, saved.points3d, saved.point3d_ids) = (p2.clone(), p3, pids);
        }
        if let Some(est) = est
            && best
                .as_ref()
                .is_none_or(|b| est.num_inliers > b.0.num_inliers)
        {
            best = Some((est, p2.len(), group.len()));
        }
    }
    record.times_ms.pose = t.elapsed().as_secs_f64() * 1e3;
    record.correspondences = total;
    match best {
        None => {
            record.reason = Some(if total < 4 {
                format!("{total} 2D-3D correspondences, fewer than the 4 a pose needs")
            } else {
                format!("no pose with 4 inliers among {total} 2D-3D correspondences")
            });
        }
        Some((est, n, size)) => {
            record.correspondences = n;
            record.inliers = est.num_inliers;
            record.cluster_size = refs.o.covisibility.then_some(size);
            record.reason = refs.o.gate.refuses(est.num_inliers, n);
            if record.reason.is_none() {
                record.localized = true;
                record.qvec = Some(rotation_to_quaternion(&est.pose.r));
                record.tvec = Some(est.pose.t);
            }
        }
    }
    Ok((record, saved))
}

/// The file of a query's record in `work/queries/`.
fn record_file(work: &Path, name: &str) -> PathBuf {
    work.join("queries")
        .join(format!("{}.json", name.replace(['/', '\\'], "%")))
}

/// The file of a query's saved correspondences in `work/correspondences/`.
pub fn correspondences_file(work: &Path, name: &str) -> PathBuf {
    work.join("correspondences")
        .join(format!("{}.json", name.replace(['/', '\\'], "%")))
}

/// Localizes the queries (see the module); `progress(done, total)` after each query of this
/// shard.
pub fn localize(
    o: &LocalizeOptions,
    matcher: &dyn Matcher,
    mut progress: impl FnMut(usize, usize),
) -> Result<LocalizeSummary> {
    let (shard, shards) = o.shard;
    if shards == 0 || shard >= shards {
        return Err(Error::InvalidInput(format!(
            "shard {shard}/{shards}: need 0 <= I < N"
        )));
    }
    if o.queries.is_empty() {
        return Err(Error::InvalidInput("no queries to localize".into()));
    }
    if o.work.exists() && !o.work.is_dir() {
        return Err(Error::InvalidInput(format!(
            "the work folder {} (option `work`) is a file, not a folder; give a folder's name",
            o.work.display()
        )));
    }
    if !(o.pose.threshold.is_finite() && o.pose.threshold > 0.0) {
        return Err(Error::InvalidInput(format!(
            "the reprojection threshold must be a positive number of pixels, not {}",
            o.pose.threshold
        )));
    }
    o.gate.check()?;
    let rec = colmap_model::read_model(&o.model)?;
    if rec.images.is_empty() {
        return Err(Error::InvalidInput(format!(
            "COLMAP model {} has no registered images",
            o.model.display()
        )));
    }
    // No output may replace an input.
    let log = log_path(&o.out);
    let inputs: Vec<PathBuf> = o
        .queries
        .iter()
        .map(|q| q.path.clone())
        .chain(rec.images.values().map(|im| o.images.join(&im.name)))
        .chain(
            ["cameras", "images", "points3D"]
                .iter()
                .flat_map(|n| ["bin", "txt"].map(|e| o.model.join(format!("{n}.{e}")))),
        )
        .chain(match &o.references {
            ReferenceSpec::Pairs(p) => Some(p.clone()),
            ReferenceSpec::Retrieval { vocabulary, .. } => vocabulary.clone(),
        })
        .collect();
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    };
    for out in [&o.out, &log] {
        if let Some(i) = inputs.iter().find(|i| same(out, i)) {
            return Err(Error::InvalidInput(format!(
                "output {} is an input ({}); choose another output file",
                out.display(),
                i.display()
            )));
        }
        if out.is_dir() {
            return Err(Error::InvalidInput(format!(
                "output {} is a folder; option `out` names the results file",
                out.display()
            )));
        }
    }
    let mut ids: Vec<u32> = rec.images.keys().copied().collect();
    ids.sort_by(|a, b| rec.images[a].name.cmp(&rec.images[b].name));
    let by_name = ids
        .iter()
        .map(|&id| (rec.images[&id].name.clone(), id))
        .collect();
    let pairs = match &o.references {
        ReferenceSpec::Pairs(p) => Some(read_pairs(p, &rec)?),
        ReferenceSpec::Retrieval { k, .. } if *k == 0 => {
            return Err(Error::InvalidInput(
                "retrieval needs at least 1 reference image per query".into(),
            ));
        }
        ReferenceSpec::Retrieval { .. } => None,
    };
    let model_hash = model_hash(&o.model)?;
    let pose = &o.pose;
    crate::turns::check_turns(o.turns, &o.features, true)?;
    let mut options = format!(
        "{:?}|{}|{}|{}|{}|{}|{}|{}|{:?}",
        o.references,
        pose.threshold,
        pose.min_iterations,
        pose.max_iterations,
        pose.confidence,
        pose.refine,
        pose.seed,
        o.covisibility,
        o.gate
    );
    if o.turns > 1 {
        options += &format!("|rotations {}", o.turns);
    }
    let feature_meta: BTreeMap<String, String> = o.features.metadata().into_iter().collect();
    let pairs_hash = match &o.references {
        ReferenceSpec::Pairs(p) => file_hash(p)?,
        ReferenceSpec::Retrieval {
            vocabulary: Some(v),
            ..
        } => file_hash(v)?,
        _ => String::new(),
    };
    let camera_text = |c: &Option<Camera>| {
        c.as_ref()
            .map(|c| format!("{} {} {} {:?}", c.model, c.width, c.height, c.params))
    };
    // One run's settings per work folder at a time (its shards share them): every setting a
    // query's record depends on, the query list with its cameras included.
    let matcher_fingerprint = matcher.fingerprint();
    let query_list = o.queries.iter().fold(FNV_OFFSET, |h, q| {
        let line = format!(
            "{} {} {:?}\n",
            q.name,
            q.path.display(),
            camera_text(&q.camera)
        );
        fnv1a(h, line.bytes())
    });
    let run_settings = format!(
        "model {model_hash} | images {} | references {pairs_hash} | options {options} | \
         queries {query_list:016x}",
        o.images.display()
    );
    let _lock = crate::io::WriterLock::acquire(
        &o.work,
        &[
            (
                "features",
                &crate::collection::features_settings(&o.features),
            ),
            (
                "matcher",
                &format!("{} {matcher_fingerprint}", o.matcher_label),
            ),
            ("localization", &run_settings),
        ],
    )?;
    let qdir = o.work.join("queries");
    std::fs::create_dir_all(&qdir).map_err(|e| Error::io(&qdir, e))?;
    crate::collection::check_features_record(&o.work, &o.features, true)?;
    let cdir = o.work.join("correspondences");
    if o.save_correspondences {
        std::fs::create_dir_all(&cdir).map_err(|e| Error::io(&cdir, e))?;
    }
    for d in [qdir.clone(), cdir, o.work.join("features"), o.work.clone()] {
        crate::io::remove_stale_temps(&d);
    }
    for f in [&o.out, &log] {
        crate::io::remove_stale_temps_of(f);
    }
    let key_of = |q: &Query| -> Result<String> {
        let camera = camera_text(&q.camera);
        let text = format!(
            "query {} | camera {camera:?} | features {} | matcher {} {matcher_fingerprint} | \
             model {model_hash} | references {pairs_hash} | options {options} | images {}",
            file_hash(&q.path)?,
            serde_json::to_string(&feature_meta).unwrap_or_default(),
            o.matcher_label,
            o.images.display()
        );
        Ok(format!("{:016x}", fnv1a(FNV_OFFSET, text.bytes())))
    };
    let mut refs = References {
        o,
        rec,
        ids,
        by_name,
        checked: Default::default(),
        retrieval: None,
        pairs,
    };
    let mine: Vec<&Query> = o
        .queries
        .iter()
        .enumerate()
        .filter(|(k, _)| k % shards == shard)
        .map(|(_, q)| q)
        .collect();
    let mut todo = Vec::new();
    let mut keys = HashMap::new();
    let mut skipped = 0;
    for q in &mine {
        if !q.path.is_file() {
            return Err(Error::InvalidInput(format!(
                "query image {} does not exist",
                q.path.display()
            )));
        }
        let key = key_of(q)?;
        keys.insert(q.name.clone(), key.clone());
        let done = std::fs::read(record_file(&o.work, &q.name))
            .ok()
            .and_then(|b| serde_json::from_slice::<QueryRecord>(&b).ok())
            .is_some_and(|r| r.key == key && r.name == q.name)
            && (!o.save_correspondences
                || std::fs::read(correspondences_file(&o.work, &q.name))
                    .ok()
                    .and_then(|b| serde_json::from_slice::<SavedCorrespondences>(&b).ok())
                    .is_some_and(|c| c.key == key && c.name == q.name));
        if done {
            skipped += 1;
        } else {
            todo.push((*q, key));
        }
    }
    if !todo.is_empty()
        && let ReferenceSpec::Retrieval { vocabulary, .. } = &o.references
    {
        let vocabulary = match vocabulary {
            Some(p) => Vocabulary::from_file(p)?,
            None => Vocabulary::shipped(&o.features)?,
        };
        vocabulary.check(&o.features)?;
        let store_path = o.work.join(crate::collection::retrieval::STORE_FILE);
        let mut store = GlobalStore::load(&store_path, &vocabulary, &o.features)?;
        let mut global = Vec::new();
        let mut described = 0;
        for &id in &refs.ids {
            let name = refs.rec.images[&id].name.clone();
            let hash = file_hash(&o.images.join(&name)).map_err(|_| {
                Error::InvalidInput(format!(
                    "reference image {name} of the model is not in {}",
                    o.images.display()
                ))
            })?;
            if let Some(v) = store.get(&name, &hash) {
                global.extend_from_slice(v);
            } else {
                let v = vocabulary.vlad(&refs.features(id)?)?;
                global.extend_from_slice(&v);
                store.insert(&name, hash, v);
                described += 1;
            }
        }
        if described > 0 {
            store.save(&store_path, &vocabulary, &o.features)?;
        }
        refs.retrieval = Some((vocabulary, global));
    }
    let total = todo.len();
    for (k, (q, key)) in todo.into_iter().enumerate() {
        let (r, saved) = localize_one(&refs, matcher, q, key)?;
        if o.save_correspondences {
            let bytes =
                serde_json::to_vec(&saved).map_err(|e| Error::InvalidInput(e.to_string()))?;
            crate::io::write_atomic(&correspondences_file(&o.work, &q.name), &bytes)?;
        }
        let bytes =
            serde_json::to_vec_pretty(&r).map_err(|e| Error::InvalidInput(e.to_string()))?;
        crate::io::write_atomic(&record_file(&o.work, &q.name), &bytes)?;
        progress(k + 1, total);
    }
    // The results and the log, from every query's current record.
    let mut results = String::new();
    let mut lines = String::new();
    let (mut localized, mut failed, mut pending) = (0, 0, 0);
    for q in &o.queries {
        let r = std::fs::read(record_file(&o.work, &q.name))
            .ok()
            .and_then(|b| serde_json::from_slice::<QueryRecord>(&b).ok())
            .filter(|r| {
                // This shard's keys are known; another shard's query is keyed now.
                let key = match keys.get(&q.name) {
                    Some(k) => Some(k.clone()),
                    None => q.path.is_file().then(|| key_of(q).ok()).flatten(),
                };
                r.name == q.name && key.is_some_and(|k| k == r.key)
            });
        let Some(r) = r else {
            pending += 1;
            continue;
        };
        if let (true, Some(qv), Some(t)) = (r.localized, r.qvec, r.tvec) {
            localized += 1;
            results += &format!(
                "{} {} {} {} {} {} {} {}\n",
                r.name, qv[0], qv[1], qv[2], qv[3], t[0], t[1], t[2]
            );
        } else {
            failed += 1;
        }
        lines += &serde_json::to_string(&r).map_err(|e| Error::InvalidInput(e.to_string()))?;
        lines += "\n";
    }
    // The log first: a results file is recognised as ours by the log beside it, so a run
    // killed between the two leaves no results file that its rerun would refuse.
    crate::io::write_atomic(&log, lines.as_bytes())?;
    crate::io::write_atomic(&o.out, results.as_bytes())?;
    Ok(LocalizeSummary {
        processed: total,
        skipped,
        localized,
        failed,
        pending,
        log,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn covisibility_splits_images_that_share_no_point() {
        let mut rec = crate::colmap_model::tests::small_model();
        // Image 9 sees nothing the others see.
        let mut im = rec.images[&1].clone();
        im.points2d = vec![crate::colmap_model::Point2D {
            xy: [0.0, 0.0],
            point3d_id: None,
        }];
        rec.images.insert(9, im);
        let c = covisibility_clusters(&rec, &[9, 1, 2]);
        assert_eq!(c, vec![vec![1, 2], vec![9]]);
    }

    #[test]
    fn query_cameras_are_read_and_checked() {
        let dir = std::env::temp_dir().join(format!("cgnn-loc-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("q.txt");
        std::fs::write(
            &p,
            "\u{feff}a.jpg SIMPLE_RADIAL 640 480 500 320 240 0.01\nb.jpg PINHOLE 10 10 1 1 5 5\n",
        )
        .unwrap();
        let qs = read_queries(&p, None).unwrap();
        assert_eq!(qs.len(), 2);
        assert_eq!(qs[0].name, "a.jpg");
        assert_eq!(
            qs[0].camera.as_ref().unwrap().params,
            vec![500.0, 320.0, 240.0, 0.01]
        );
        std::fs::write(&p, "a.jpg OPENCV_FISHEYE 640 480 1 1 1 1 0 0 0 0\n").unwrap();
        let e = read_queries(&p, None).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("not supported"), "{e}");
        std::fs::write(&p, "a.jpg PINHOLE 640 480 1 1\n").unwrap();
        assert!(
            read_queries(&p, None)
                .unwrap_err()
                .to_string()
                .contains("parameters")
        );
        std::fs::write(&p, "a.jpg\na.jpg\n").unwrap();
        assert!(
            read_queries(&p, None)
                .unwrap_err()
                .to_string()
                .contains("twice")
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
