//! Image features: SIFT, DISK and ALIKED from an image file ([`Extractor`]), and the feature
//! file format. Images themselves (decoding, resizing) are [`crate::image`]'s.
//!
//! Keypoints are always in the pixel frame of the original file: x right, y down, (0, 0) the
//! center of the top-left pixel, even when the image was resized before detection.

pub mod aliked;
pub(crate) mod conv;
pub mod disk;
pub mod registry;
pub mod sift;

use std::collections::HashMap;
use std::path::Path;

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};
use crate::image::{GrayImage, RgbImage, RgbSource, load_rgb_source};
use crate::types::{FeatureKind, Features};

pub use registry::{ExtractFeatures, ExtractorEntry};

/// The keypoints kept per image unless a caller says otherwise, strongest first (CLI, Python and
/// library alike).
pub const DEFAULT_MAX_KEYPOINTS: usize = 2048;

/// The version of each extractor's output, recorded in every feature file and match folder:
/// bumped whenever a change moves keypoints or descriptors, so that cached features and matches
/// made by an older extractor are recomputed or refused, never mixed with new ones. SIFT 1 was
/// kornia's, 2 is ours (OpenCV 4's), 3 reads JPEGs with libjpeg-turbo's pixels ([`crate::image::jpeg`]);
/// DISK 1 the port of the original, 2 with libjpeg-turbo's pixels.
pub const SIFT_VERSION: &str = "3";
/// See [`SIFT_VERSION`].
pub const DISK_VERSION: &str = "2";
/// See [`SIFT_VERSION`]; ALIKED 1 is the port of the package's, 2 reads JPEGs with
/// libjpeg-turbo's pixels.
pub const ALIKED_VERSION: &str = "2";

/// Serde default of the flags that are on unless a record says otherwise.
pub(crate) fn yes() -> bool {
    true
}

/// [`Extractor::metadata`] of an extractor's name, version and options.
pub(crate) fn metadata_of(
    name: &str,
    version: &str,
    options: &impl serde::Serialize,
) -> HashMap<String, String> {
    HashMap::from([
        ("extractor".to_string(), name.to_string()),
        ("extractor_version".to_string(), version.to_string()),
        (
            "options".to_string(),
            serde_json::to_string(options).expect("serializes"),
        ),
    ])
}

/// A feature extractor with its settings.
#[derive(Debug, Clone)]
pub enum Extractor {
    Sift(sift::SiftOptions),
    Disk(Arc<disk::Disk>, disk::DiskOptions),
    Aliked(Arc<aliked::Aliked>, aliked::AlikedOptions),
    /// An extractor from outside the library ([`registry::register`]).
    Custom(Arc<dyn ExtractFeatures>),
}

impl From<sift::SiftOptions> for Extractor {
    fn from(o: sift::SiftOptions) -> Self {
        Extractor::Sift(o)
    }
}

/// The settings every extractor takes, for [`Extractor::named`].
#[derive(Debug, Clone)]
pub struct ExtractorSettings {
    /// Keep at most this many keypoints, strongest first (at least 1).
    pub max_keypoints: usize,
    /// The longer side before detection: None the extractor's default (at most 3200 px for
    /// SIFT, 1024 px for DISK and ALIKED), `Some(0)` as stored.
    pub resize: Option<u32>,
    /// RootSIFT descriptors (SIFT only).
    pub root_sift: bool,
    pub apply_exif: bool,
    /// SIFT's contrast threshold, in (0, 1] (None: OpenCV's 0.04; SIFT only; see
    /// [`sift::SiftOptions::contrast_threshold`]).
    pub contrast_threshold: Option<f64>,
    /// JPEGs decoded at a reduced scale that still covers the working size (DISK and ALIKED;
    /// see [`aliked::AlikedOptions::reduced_decode`]).
    pub reduced_decode: bool,
}

impl Default for ExtractorSettings {
    fn default() -> Self {
        Self {
            max_keypoints: DEFAULT_MAX_KEYPOINTS,
            resize: None,
            root_sift: false,
            apply_exif: true,
            contrast_threshold: None,
            reduced_decode: false,
        }
    }
}

impl ExtractorSettings {
    /// The working size: `resize` if given (`Some(0)`: as stored), else the extractor's
    /// `default`.
    pub fn resize_or(&self, default: Option<u32>) -> Option<u32> {
        match self.resize {
            Some(0) => None,
            Some(r) => Some(r),
            None => default,
        }
    }
}

impl Extractor {
    /// The extractor of a registry name ([`registry::entries`]; `aliked` is ALIKED-N16; DISK
    /// and ALIKED load their pretrained weights) with `s`.
    pub fn named(name: &str, s: &ExtractorSettings) -> Result<Extractor> {
        let entry = registry::entry(name)?;
        if s.max_keypoints == 0 {
            return Err(Error::InvalidInput(
                "at least 1 keypoint must be kept".into(),
            ));
        }
        if let Some(r) = s.resize
            && r != 0
            && r < MIN_WORK_SIDE
        {
            return Err(Error::InvalidInput(format!(
                "option `resize` {r}: a working size under {MIN_WORK_SIDE} px leaves nothing to \
                 detect (0 keeps the stored size)"
            )));
        }
        if s.reduced_decode && !entry.takes.contains(&"reduced_decode") {
            return Err(Error::InvalidInput(format!(
                "reduced JPEG decoding is an option of DISK and ALIKED (which resize to a fixed \
                 size), not {name}"
            )));
        }
        if s.root_sift && !entry.takes.contains(&"root_sift") {
            return Err(Error::InvalidInput(format!(
                "RootSIFT is an option of SIFT, not {name}"
            )));
        }
        if let Some(t) = s.contrast_threshold {
            if !entry.takes.contains(&"contrast_threshold") {
                return Err(Error::InvalidInput(format!(
                    "the contrast threshold is an option of SIFT, not {name}"
                )));
            }
            if !(t > 0.0 && t <= 1.0) {
                return Err(Error::InvalidInput(format!(
                    "SIFT's contrast threshold must be in (0, 1] (OpenCV's default 0.04, \
                     COLMAP's 0.02), not {t}"
                )));
            }
        }
        (entry.build)(s)
    }

    /// The features matchers are trained on that this extractor gives (None: an extractor of
    /// the program's own that names none).
    pub fn kind(&self) -> Option<FeatureKind> {
        match self {
            Extractor::Sift(_) => Some(FeatureKind::Sift),
            Extractor::Disk(..) => Some(FeatureKind::Disk),
            Extractor::Aliked(..) => Some(FeatureKind::Aliked),
            Extractor::Custom(x) => x.kind(),
        }
    }

    /// `sift`, `disk`, `aliked` (every ALIKED variant: the variant is in [`Self::metadata`]),
    /// or a registered extractor's name.
    pub fn name(&self) -> &'static str {
        match self {
            Extractor::Sift(_) => "sift",
            Extractor::Disk(..) => "disk",
            Extractor::Aliked(..) => "aliked",
            Extractor::Custom(x) => x.name(),
        }
    }

    /// The version of this extractor's output ([`SIFT_VERSION`], [`DISK_VERSION`]).
    pub fn version(&self) -> &'static str {
        match self {
            Extractor::Sift(_) => SIFT_VERSION,
            Extractor::Disk(..) => DISK_VERSION,
            Extractor::Aliked(..) => ALIKED_VERSION,
            Extractor::Custom(x) => x.version(),
        }
    }

    /// Whether image files' EXIF orientation is applied before detection.
    pub fn apply_exif(&self) -> bool {
        match self {
            Extractor::Sift(o) => o.apply_exif,
            Extractor::Disk(_, o) => o.apply_exif,
            Extractor::Aliked(_, o) => o.apply_exif,
            Extractor::Custom(x) => x.apply_exif(),
        }
    }

    /// The settings as feature-file metadata: `extractor`, `extractor_version` and `options`
    /// (JSON). Two feature sets are interchangeable only when all three are equal.
    pub fn metadata(&self) -> HashMap<String, String> {
        match self {
            Extractor::Sift(o) => metadata_of(self.name(), self.version(), o),
            Extractor::Disk(_, o) => metadata_of(self.name(), self.version(), o),
            // The variant is part of what the features are.
            Extractor::Aliked(net, o) => metadata_of(
                self.name(),
                self.version(),
                &serde_json::json!({ "variant": net.variant, "options": o }),
            ),
            Extractor::Custom(x) => metadata_of(self.name(), self.version(), &x.options()),
        }
    }

    /// Features of a grayscale image in memory (DISK sees it as gray RGB); keypoints in its
    /// pixel frame.
    pub fn extract(&self, img: &GrayImage) -> Result<Features> {
        match self {
            Extractor::Sift(o) => sift::extract(img, o),
            Extractor::Disk(net, o) => net.extract(&RgbImage::from_gray(img), o),
            Extractor::Aliked(net, o) => net.extract(&RgbImage::from_gray(img), o),
            Extractor::Custom(x) => x.extract(img),
        }
    }

    /// Features of a colour image in memory (DISK and ALIKED see its colours; SIFT its gray,
    /// OpenCV's weights `(4899 R + 9617 G + 1868 B) / 2^14`); keypoints in its pixel frame.
    pub fn extract_rgb(&self, img: &RgbImage) -> Result<Features> {
        match self {
            Extractor::Sift(o) => sift::extract(&gray_of(img)?, o),
            Extractor::Disk(net, o) => net.extract(img, o),
            Extractor::Aliked(net, o) => net.extract(img, o),
            Extractor::Custom(x) => x.extract_rgb(img),
        }
    }

    /// Features of an image file.
    pub fn extract_file(&self, path: &Path) -> Result<Features> {
        match self {
            Extractor::Sift(o) => sift::extract_file(path, o),
            Extractor::Disk(net, o) => net.extract_work(self.work_image(path)?, o),
            Extractor::Aliked(net, o) => net.extract_work(self.work_image(path)?, o),
            Extractor::Custom(x) => x.extract(&crate::image::load_gray_with(path, x.apply_exif())?),
        }
    }

    /// Features of an image file's copies turned by each of `degrees` (counter-clockwise,
    /// [`crate::image::turn`]), each in its turned copy's pixels (the size turned as
    /// [`crate::image::turn::Turn::turned_size`] of the file's size); the file is decoded once.
    /// DISK and ALIKED turn their working image: a quarter turn permutes its pixels and the
    /// resize commutes with it, so a quarter turn that undoes one of the file's gives the
    /// upright photo's features exactly; any other angle is drawn onto the bounding box, and
    /// the keypoints within [`TURN_MARGIN`] working pixels of the picture's edge (where the
    /// black corners begin) are dropped. The others turn the decoded gray image, by quarter
    /// turns only.
    pub fn extract_file_at_turns(&self, path: &Path, degrees: &[f64]) -> Result<Vec<Features>> {
        use crate::image::turn::Turn;
        let (Extractor::Disk(..) | Extractor::Aliked(..)) = self else {
            let img = crate::image::load_gray_with(path, self.apply_exif())?;
            return degrees
                .iter()
                .map(
                    |&d| match Turn::new(d, (img.width, img.height)).quarters() {
                        Some(q) => self.extract(&img.quarter_turned(q)),
                        None => Err(Error::InvalidInput(format!(
                            "extractor `{}` is tried at quarter turns only (rotations 1, 2 or 4)",
                            self.name()
                        ))),
                    },
                )
                .collect();
        };
        let work = self.work_image(path)?;
        let (img, sx, sy) = work.resized;
        let (ww, wh) = (img.width, img.height);
        let run = |w: WorkImage| match self {
            Extractor::Disk(net, o) => net.extract_work(w, o),
            Extractor::Aliked(net, o) => net.extract_work(w, o),
            _ => unreachable!("matched above"),
        };
        let mut out = Vec::with_capacity(degrees.len());
        for &d in degrees {
            let turn = Turn::new(d, (ww, wh));
            let whole = Turn::new(d, work.size);
            if let Some(q) = turn.quarters() {
                // The turned copy's own resize scales: its features as a turned file's.
                let (tx, ty) = if q % 2 == 1 { (sy, sx) } else { (sx, sy) };
                out.push(run(WorkImage {
                    resized: (img.quarter_turned(q), tx, ty),
                    size: whole.turned_size(),
                })?);
                continue;
            }
            let f = run(WorkImage {
                resized: (img.turned(&turn), 1.0, 1.0),
                size: turn.turned_size(),
            })?;
            let m = TURN_MARGIN;
            let (hi_x, hi_y) = ((ww - 1) as f32 - m, (wh - 1) as f32 - m);
            let upright: Vec<[f32; 2]> = f.keypoints.iter().map(|&k| turn.inverse(k)).collect();
            let keep: Vec<usize> = (0..f.len())
                .filter(|&i| {
                    let [x, y] = upright[i];
                    x >= m && y >= m && x <= hi_x && y <= hi_y
                })
                .collect();
            let mut kept = f.select(&keep);
            kept.keypoints = keep
                .iter()
                .map(|&i| {
                    let [x, y] = upright[i];
                    whole.forward([(x + 0.5) / sx - 0.5, (y + 0.5) / sy - 0.5])
                })
                .collect();
            kept.image_size = whole.turned_size();
            out.push(kept);
        }
        Ok(out)
    }

    /// DISK's or ALIKED's working image of a file: decoded and resized, the full-size image
    /// dropped.
    fn work_image(&self, path: &Path) -> Result<WorkImage> {
        let (resize, reduced) = match self {
            Extractor::Disk(_, o) => (o.resize, o.reduced_decode),
            Extractor::Aliked(_, o) => (o.resize, o.reduced_decode),
            _ => unreachable!("only DISK and ALIKED have working images"),
        };
        if let (true, Some(long)) = (reduced, resize.filter(|&l| l > 0)) {
            let (img, denom, size) =
                crate::image::load_rgb_source_reduced(path, self.apply_exif(), long)?;
            // Pixel i of the 1/d image is the mean of pixels d i .. d i + d - 1: the resize
            // mapping (k + 0.5) / s - 0.5 holds with the scale divided by d.
            let (work, sx, sy) = source_resized(img, resize);
            let d = denom as f32;
            return Ok(WorkImage {
                resized: (work, sx / d, sy / d),
                size,
            });
        }
        let img = load_rgb_source(path, self.apply_exif())?;
        let size = img.size();
        Ok(WorkImage {
            resized: source_resized(img, resize),
            size,
        })
    }

    /// Features of several image files, in order, as [`Extractor::extract_file`] of each. DISK
    /// and ALIKED decode and resize two images at once (the decoder's entropy stage is serial,
    /// so one image alone leaves a core idle), then run the network on each: besides the
    /// network, at most two decoded images are held, and only the second's small working copy
    /// while the network runs on the first. The first image that fails is the error.
    pub fn extract_files(&self, paths: &[&Path]) -> Result<Vec<Features>> {
        self.extract_files_beside(paths, || ()).0
    }

    /// [`Extractor::extract_files`], running `beside` (loading a matcher, say) while the first
    /// images are decoded; what it frees is returned to the system with the decoders' buffers,
    /// before the network runs, so that it does not add to the peak.
    pub fn extract_files_beside<R: Send>(
        &self,
        paths: &[&Path],
        beside: impl FnOnce() -> R + Send,
    ) -> (Result<Vec<Features>>, R) {
        if !matches!(self, Extractor::Disk(..) | Extractor::Aliked(..)) {
            let r = beside();
            return (paths.iter().map(|p| self.extract_file(p)).collect(), r);
        }
        if paths.is_empty() {
            return (Ok(Vec::new()), beside());
        }
        let first_two = &paths[..paths.len().min(2)];
        let decode = |two: &[&Path]| {
            crate::timings::join(
                || self.work_image(two[0]),
                || two.get(1).map(|p| self.work_image(p)),
            )
        };
        let (works, r) = crate::timings::join(|| decode(first_two), beside);
        let mut pending = Some(works);
        let mut out = Vec::with_capacity(paths.len());
        for i in (0..paths.len()).step_by(2) {
            let works = pending
                .take()
                .unwrap_or_else(|| decode(&paths[i..paths.len().min(i + 2)]));
            // The decoders' small buffers (and `beside`'s), freed on several threads (several
            // heaps), go back to the system before the network's allocations: else the peak is
            // the phases' sum. Their big buffers (the binary's `BigBlocks`) stay, for the
            // network's.
            crate::alloc::trim_heaps();
            let (first, second) = works;
            for work in std::iter::once(first).chain(second) {
                let features = work.and_then(|w| match self {
                    Extractor::Disk(net, o) => net.extract_work(w, o),
                    Extractor::Aliked(net, o) => net.extract_work(w, o),
                    _ => unreachable!("checked above"),
                });
                match features {
                    Ok(f) => out.push(f),
                    Err(e) => return (Err(e), r),
                }
            }
        }
        (Ok(out), r)
    }

    /// Features of an image file, computed once: with a `cache` folder, they are read from (or
    /// written to) `cache/<stem>-<key>.<extractor>.safetensors`, where the key hashes the image
    /// path and the options, so another setting or another image never reuses a file; the file
    /// also records the image's content hash and the extractor's version, so an image replaced
    /// under the same name, or features of an older extractor, are extracted again.
    pub fn extract_file_cached(&self, path: &Path, cache: Option<&Path>) -> Result<Features> {
        self.extract_file_cached_status(path, cache).map(|(f, _)| f)
    }

    /// [`Extractor::extract_file_cached`], saying whether the features were computed now
    /// (true) or read from the cache (false).
    pub fn extract_file_cached_status(
        &self,
        path: &Path,
        cache: Option<&Path>,
    ) -> Result<(Features, bool)> {
        let Some(dir) = cache else {
            return Ok((self.extract_file(path)?, true));
        };
        if !path.is_file() {
            // Missing, a folder or a FIFO (which a read would block on): the decoder says which.
            return Ok((self.extract_file(path)?, true));
        }
        let mut meta = self.metadata();
        let content = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        meta.insert(
            "image_hash".to_string(),
            format!("{:016x}", crate::io::fnv1a(crate::io::FNV_OFFSET, content)),
        );
        let file = self.cache_file(dir, path, &meta, "");
        let same = |m: &HashMap<String, String>| {
            ["options", "extractor", "extractor_version", "image_hash"]
                .iter()
                .all(|k| m.get(*k) == meta.get(*k))
        };
        if let Ok((f, m)) = load_features(&file)
            && same(&m)
            && plausible(&f)
        {
            return Ok((f, false));
        }
        let f = self.extract_file(path)?;
        meta.insert(
            "written_by".to_string(),
            concat!("clustergnn ", env!("CARGO_PKG_VERSION")).to_string(),
        );
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        save_features(&file, &f, &meta)?;
        Ok((f, true))
    }

    /// A cache file of `path` in `dir`: `<stem>-<key><suffix>.<extractor>.safetensors`, the key
    /// hashing the path and the options of `meta`.
    fn cache_file(
        &self,
        dir: &Path,
        path: &Path,
        meta: &HashMap<String, String>,
        suffix: &str,
    ) -> std::path::PathBuf {
        let key = crate::io::fnv1a(
            crate::io::FNV_OFFSET,
            path.to_string_lossy()
                .bytes()
                .chain(meta["options"].bytes()),
        );
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_default();
        dir.join(format!(
            "{stem}-{key:016x}.{}{suffix}.safetensors",
            self.name()
        ))
    }

    /// Whether this extractor's descriptors turn with the image (its registry entry's
    /// `rotation_invariant`: SIFT): a turn search then turns only keypoints.
    pub fn rotation_invariant(&self) -> bool {
        let name = match self {
            Extractor::Aliked(net, _) => net.variant.name(),
            _ => self.name(),
        };
        registry::entry(name).is_ok_and(|e| e.rotation_invariant)
    }

    /// The descriptors of `f`, this extractor's features of the image file `path`, computed
    /// again on the image turned by `q` quarter turns counter-clockwise ([`crate::image::turn`]):
    /// the same keypoints (index for index), described as a turned photo would describe them.
    /// DISK and ALIKED run their network on the turned working image (no detection); an
    /// extractor whose descriptors turn with the image gives them back as they are.
    pub fn describe_turned(&self, path: &Path, f: &Features, q: u8) -> Result<Vec<f32>> {
        match self {
            Extractor::Disk(..) | Extractor::Aliked(..) => {}
            _ if self.rotation_invariant() || q.is_multiple_of(4) => {
                return Ok(f.descriptors.clone());
            }
            _ => {
                return Err(Error::InvalidInput(format!(
                    "extractor `{}` cannot describe keypoints on a turned image and its \
                     descriptors do not turn with the image: a turn search needs SIFT, DISK, \
                     ALIKED or an extractor whose descriptors turn",
                    self.name()
                )));
            }
        }
        let work = self.work_image(path)?;
        if work.size != f.image_size {
            return Err(Error::InvalidInput(format!(
                "{}: features of a {} x {} image, the file is {} x {}",
                path.display(),
                f.image_size.0,
                f.image_size.1,
                work.size.0,
                work.size.1
            )));
        }
        let (img, sx, sy) = work.resized;
        let turn = crate::image::turn::Turn::new(90.0 * q as f64, (img.width, img.height));
        let turned = img.quarter_turned(q);
        drop(img);
        let (tw, th) = (turned.width as f32, turned.height as f32);
        let points = f
            .keypoints
            .iter()
            .map(|k| turn.forward([(k[0] + 0.5) * sx - 0.5, (k[1] + 0.5) * sy - 0.5]));
        match self {
            Extractor::Aliked(net, _) => {
                let kn: Vec<[f32; 2]> = points
                    .map(|[x, y]| {
                        [
                            2.0 * x / (tw - 1.0).max(1.0) - 1.0,
                            2.0 * y / (th - 1.0).max(1.0) - 1.0,
                        ]
                    })
                    .collect();
                net.describe_at(&turned, &kn)
            }
            Extractor::Disk(net, _) => {
                let pixels: Vec<usize> = points
                    .map(|[x, y]| {
                        let x = x.round().clamp(0.0, tw - 1.0) as usize;
                        let y = y.round().clamp(0.0, th - 1.0) as usize;
                        y * turned.width as usize + x
                    })
                    .collect();
                net.describe_at(&turned, &pixels)
            }
            _ => unreachable!("checked above"),
        }
    }

    /// [`Extractor::describe_turned`], computed once: with a `cache` folder the descriptors are
    /// kept in `cache/<stem>-<key>.<extractor>.turn<degrees>.safetensors`, recorded with the
    /// extractor's settings, the image's content hash and the keypoints' hash, and reused only
    /// when all of them are the same.
    pub fn describe_turned_cached(
        &self,
        path: &Path,
        f: &Features,
        q: u8,
        cache: Option<&Path>,
    ) -> Result<Vec<f32>> {
        let Some(dir) = cache.filter(|_| path.is_file() && !self.rotation_invariant()) else {
            return self.describe_turned(path, f, q);
        };
        let mut meta = self.metadata();
        let content = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        meta.insert(
            "image_hash".to_string(),
            format!("{:016x}", crate::io::fnv1a(crate::io::FNV_OFFSET, content)),
        );
        let keypoint_bytes = f.keypoints.iter().flatten().flat_map(|v| v.to_le_bytes());
        meta.insert(
            "keypoints_hash".to_string(),
            format!(
                "{:016x}",
                crate::io::fnv1a(crate::io::FNV_OFFSET, keypoint_bytes)
            ),
        );
        meta.insert(
            "turn_degrees".to_string(),
            (90 * (q % 4) as u32).to_string(),
        );
        let suffix = format!(".turn{}", meta["turn_degrees"]);
        let file = self.cache_file(dir, path, &meta, &suffix);
        if let Ok((g, m)) = load_features(&file)
            && meta.iter().all(|(k, v)| m.get(k) == Some(v))
            && g.keypoints == f.keypoints
            && g.descriptors.len() == f.descriptors.len()
            && g.descriptors.iter().all(|v| v.is_finite())
        {
            return Ok(g.descriptors);
        }
        let descriptors = self.describe_turned(path, f, q)?;
        let g = Features {
            descriptors,
            ..f.clone()
        };
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        save_features(&file, &g, &meta)?;
        Ok(g.descriptors)
    }
}

/// Whether cached features could be an extractor's output, beyond their metadata (which a
/// damaged or forged file may keep intact): some keypoints, every one inside the image (a
/// pixel of margin), at least half of them at positions of their own (SIFT repeats a position
/// for a second orientation, no extractor piles them up), finite scores, every descriptor
/// finite and of non-zero norm. Features that are not are extracted again (an image with no
/// keypoints costs little to look at again).
fn plausible(f: &Features) -> bool {
    let (w, h) = (f.image_size.0 as f32, f.image_size.1 as f32);
    let inside = f
        .keypoints
        .iter()
        .all(|k| (-1.0..=w).contains(&k[0]) && (-1.0..=h).contains(&k[1]));
    let positions: std::collections::HashSet<[u32; 2]> = f
        .keypoints
        .iter()
        .map(|k| [k[0].to_bits(), k[1].to_bits()])
        .collect();
    !f.is_empty()
        && inside
        && 2 * positions.len() >= f.len()
        && f.scores.iter().all(|s| s.is_finite())
        && f.descriptors
            .chunks_exact(f.descriptor_dim.max(1))
            .all(|d| d.iter().all(|v| v.is_finite()) && d.iter().any(|&v| v != 0.0))
}

/// Keypoints found on a copy turned by an angle that is not a quarter turn are dropped within
/// this many working pixels of the picture's edge ([`Extractor::extract_file_at_turns`]).
pub const TURN_MARGIN: f32 = 4.0;

/// The smallest longer side `resize` may ask for: below it no detector finds anything.
pub const MIN_WORK_SIDE: u32 = 32;

/// The largest image a detector works on, in pixels: SIFT's scale space and DISK's U-Net take
/// about 250 bytes per pixel, so 16 Mpx is about 4 GB. Larger images need `--resize`.
pub const MAX_WORK_PIXELS: u64 = 16_000_000;

/// The gray image (0..255) of an RGB one (0..1), by OpenCV's weights
/// `(4899 R + 9617 G + 1868 B) / 2^14`.
pub(crate) fn gray_of(img: &RgbImage) -> Result<GrayImage> {
    let plane = (img.width * img.height) as usize;
    if img.data.len() != 3 * plane {
        return Err(Error::InvalidInput(format!(
            "an RGB image of {} x {} needs {} values, got {}",
            img.width,
            img.height,
            3 * plane,
            img.data.len()
        )));
    }
    let (r, rest) = img.data.split_at(plane);
    let (g, b) = rest.split_at(plane);
    let data = (0..plane)
        .map(|i| (4899.0 * r[i] + 9617.0 * g[i] + 1868.0 * b[i]) * (255.0 / 16384.0))
        .collect();
    Ok(GrayImage {
        width: img.width,
        height: img.height,
        data,
    })
}

/// An image resized for a CNN extractor (the `resize` stage): the longer side `long`, or as it
/// is; with the scale factors (resized / original).
pub(crate) fn resized(img: &RgbImage, resize: Option<u32>) -> (RgbImage, f32, f32) {
    crate::timings::stage("resize", || match resize {
        Some(long) if long > 0 => img.resized_long(long),
        _ => (img.clone(), 1.0, 1.0),
    })
}

/// A CNN extractor's working image of a file: [`source_resized`]'s image and scale factors, and
/// the original's size.
pub(crate) struct WorkImage {
    resized: (RgbImage, f32, f32),
    size: (u32, u32),
}

/// [`resized`] of an image as decoded, the same values.
pub(crate) fn source_resized(img: RgbSource, resize: Option<u32>) -> (RgbImage, f32, f32) {
    crate::timings::stage("resize", || match resize {
        Some(long) if long > 0 => img.resized_long(long),
        _ => (img.into_planes(), 1.0, 1.0),
    })
}

/// Refuses a detector's working image of `w x h` above [`MAX_WORK_PIXELS`].
pub(crate) fn check_work_size(w: u32, h: u32, what: &str) -> Result<()> {
    let px = w as u64 * h as u64;
    if px > MAX_WORK_PIXELS {
        return Err(Error::InvalidInput(format!(
            "{what} on a {w} x {h} image ({:.1} Mpx) needs about {:.0} GB; the limit is {} Mpx: \
             set option `resize` (e.g. 4096) to work on a smaller copy",
            px as f64 / 1e6,
            px as f64 * 250.0 / 1e9,
            MAX_WORK_PIXELS / 1_000_000
        )));
    }
    Ok(())
}

/// Writes features as safetensors: `keypoints` (n, 2), `scores` (n), `descriptors` (n, dim),
/// `image_size` (2, as u32 (width, height)), plus `metadata` (extractor settings), atomically.
pub fn save_features(path: &Path, f: &Features, metadata: &HashMap<String, String>) -> Result<()> {
    let dev = Device::Cpu;
    let t = f.to_tensors(&dev)?;
    let size = Tensor::new(&[f.image_size.0, f.image_size.1], &dev)?;
    let tensors = [
        ("keypoints", t.keypoints),
        ("scores", t.scores),
        ("descriptors", t.descriptors),
        ("image_size", size),
    ];
    let bytes = crate::weights::serialize(tensors.iter().map(|(n, t)| (*n, t)), metadata.clone())
        .map_err(|e| Error::InvalidInput(format!("cannot serialize features: {e}")))?;
    crate::io::write_atomic(path, &bytes)
}

/// Reads a feature file written by [`save_features`], with its metadata.
pub fn load_features(path: &Path) -> Result<(Features, HashMap<String, String>)> {
    let bad = |m: String| Error::InvalidInput(format!("feature file {}: {m}", path.display()));
    let (map, metadata) = crate::weights::read_safetensors(path, "feature file")?;
    let get = |n: &str| map.get(n).ok_or_else(|| bad(format!("no `{n}` tensor")));
    let kp = get("keypoints")?.to_dtype(DType::F32)?;
    let desc = get("descriptors")?.to_dtype(DType::F32)?;
    let (n, dim) = desc
        .dims2()
        .map_err(|_| bad("descriptors are not a matrix".into()))?;
    let size: Vec<u32> = get("image_size")?
        .to_vec1()
        .map_err(|_| bad("bad image_size".into()))?;
    if size.len() != 2 || kp.dims() != [n, 2] {
        return Err(bad("inconsistent shapes".into()));
    }
    let keypoints = kp
        .to_vec2::<f32>()?
        .into_iter()
        .map(|r| [r[0], r[1]])
        .collect();
    let f = Features {
        keypoints,
        scores: get("scores")?.to_dtype(DType::F32)?.to_vec1()?,
        descriptors: desc.flatten_all()?.to_vec1()?,
        descriptor_dim: dim,
        image_size: (size[0], size[1]),
    };
    f.validate(&path.display().to_string())?;
    Ok((f, metadata))
}
