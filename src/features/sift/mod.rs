//! SIFT (Lowe, IJCV 2004) as OpenCV 4's `cv::SIFT` computes it, written for speed: the scale
//! space in f32 with vectorized separable blurs (`pyramid`), extrema, refinement and
//! orientations parallel over rows ([`detect`]), descriptors parallel over keypoints with
//! per-thread buffers ([`descriptor`]). The defaults are OpenCV's (doubled first octave,
//! sigma 1.6, 3 layers per octave, contrast threshold 0.04, edge threshold 10). On top of that:
//! a keypoint budget (strongest first), resizing and RootSIFT.
//!
//! This replaced `kornia-imgproc`'s SIFT (the same algorithm, scalar on x86: 7-10x OpenCV's
//! time); [`SiftImpl::Kornia`] remains only as the label of records it made.

pub mod descriptor;
pub mod detect;
mod gradient;
mod pyramid;

use std::collections::HashMap;
use std::path::Path;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::image::{GrayImage, load_gray_with};
use crate::types::Features;
pub use descriptor::DESCR_LEN;
pub use detect::SiftKeypoint;

/// Which implementation computes SIFT.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SiftImpl {
    /// This crate's ([`detect_and_compute`]).
    #[default]
    Native,
    /// `kornia-imgproc`'s, which earlier versions used: records without an `implementation`
    /// field were made by it. It is no longer built in; extracting with it is an error.
    Kornia,
}

/// The detector's parameters, OpenCV's `SIFT_create` arguments (their defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct SiftParams {
    /// Keep the strongest this many (0: all); ties at the cut are kept, as OpenCV does.
    pub n_features: usize,
    /// Layers per octave in which extrema are searched.
    pub layers: usize,
    pub contrast_threshold: f64,
    pub edge_threshold: f64,
    /// Blur of each octave's first image.
    pub sigma: f64,
    /// Upsample the image 2x before the pyramid (octave -1).
    pub double_first_octave: bool,
}

impl Default for SiftParams {
    fn default() -> Self {
        Self {
            n_features: 0,
            layers: 3,
            contrast_threshold: 0.04,
            edge_threshold: 10.0,
            sigma: 1.6,
            double_first_octave: true,
        }
    }
}

impl SiftParams {
    fn validate(&self) -> Result<()> {
        let ok = (1..=16).contains(&self.layers)
            && self.sigma.is_finite()
            && self.sigma > 0.0
            && self.sigma <= 16.0
            && self.contrast_threshold.is_finite()
            && self.contrast_threshold >= 0.0
            && self.edge_threshold.is_finite()
            && self.edge_threshold > 0.0;
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidInput(format!(
                "SIFT parameters out of range: {self:?}"
            )))
        }
    }
}

/// Keypoints (OpenCV's frame: pixel (0, 0) at (0, 0)) and descriptors (`DESCR_LEN` integers
/// 0..255 per keypoint, as OpenCV's float descriptors), strongest first.
#[derive(Debug, Clone, Default)]
pub struct RawSift {
    pub keypoints: Vec<SiftKeypoint>,
    pub descriptors: Vec<f32>,
}

/// OpenCV's `KeyPoint_LessThan`: x, y ascending, then size descending, angle ascending,
/// response descending, octave descending.
fn opencv_order(a: &SiftKeypoint, b: &SiftKeypoint) -> std::cmp::Ordering {
    a.x.total_cmp(&b.x)
        .then(a.y.total_cmp(&b.y))
        .then(b.size.total_cmp(&a.size))
        .then(a.angle.total_cmp(&b.angle))
        .then(b.response.total_cmp(&a.response))
        .then(b.octave.cmp(&a.octave))
}

/// SIFT keypoints and descriptors of a grayscale image (values 0..255), OpenCV's
/// `detectAndCompute`: duplicates (same position, size and angle) removed, the `n_features`
/// cut applied (ties kept), then sorted by response, strongest first (ties in OpenCV's
/// keypoint order).
pub fn detect_and_compute(img: &GrayImage, p: &SiftParams) -> Result<RawSift> {
    p.validate()?;
    let (w, h) = (img.width as usize, img.height as usize);
    if w == 0 || h == 0 || img.data.len() != w * h {
        return Err(Error::InvalidInput(format!(
            "SIFT needs a non-empty image whose data has width x height values (got {w} x {h}, {} values)",
            img.data.len()
        )));
    }
    super::check_work_size(img.width, img.height, "SIFT")?;
    let _sift = crate::timings::Stage::start("sift");
    let pyramid_stage = crate::timings::Stage::start("pyramid");
    let plane = pyramid::Plane {
        w,
        h,
        data: img.data.clone(),
    };
    let init = 0.5f32;
    let sigma = p.sigma as f32;
    let (base, first_octave) = if p.double_first_octave {
        let d = (sigma * sigma - init * init * 4.0).max(0.01).sqrt();
        let doubled = pyramid::upsample2(&plane);
        drop(plane);
        (pyramid::blur(&doubled, d as f64), -1)
    } else {
        let d = (sigma * sigma - init * init).max(0.01).sqrt();
        (pyramid::blur(&plane, d as f64), 0)
    };
    let min_side = base.w.min(base.h) as f64;
    let octaves = (pyramid::cv_round(min_side.log2() - 2.0) - first_octave as i64).max(1) as usize;
    drop(pyramid_stage);
    // Octave by octave: build it, find its keypoints, keep the layers descriptors read. The
    // peak is one octave's Gaussians plus the kept layers (0.8 GB at 3200 px, doubled, where
    // the whole Gaussian and difference pyramids were 1.9 GB).
    let mut described: Vec<Vec<pyramid::Plane>> = Vec::with_capacity(octaves);
    let mut kps = Vec::new();
    let mut base = base;
    for o in 0.. {
        let pyramid_stage = crate::timings::Stage::start("pyramid");
        let octave = pyramid::Octave::build(base, p.layers, p.sigma);
        drop(pyramid_stage);
        let detection = crate::timings::Stage::start("detection and orientation");
        kps.extend(detect::keypoints(&octave, o, p));
        drop(detection);
        let _pyramid = crate::timings::Stage::start("pyramid");
        let next = (o + 1 < octaves).then(|| octave.next_base(p.layers));
        described.push(octave.into_described(p.layers));
        match next {
            Some(n) => base = n,
            None => break,
        }
    }
    let detection = crate::timings::Stage::start("detection and orientation");
    kps.sort_by(opencv_order);
    kps.dedup_by(|b, a| a.x == b.x && a.y == b.y && a.size == b.size && a.angle == b.angle);
    // Strongest first; a stable sort keeps OpenCV's order among equal responses.
    kps.sort_by(|a, b| b.response.total_cmp(&a.response));
    if p.n_features > 0 && kps.len() > p.n_features {
        let cut = kps[p.n_features - 1].response;
        let keep = kps.partition_point(|k| k.response >= cut);
        kps.truncate(keep);
    }
    if first_octave < 0 {
        for k in &mut kps {
            k.octave = (k.octave & !255) | ((k.octave + first_octave) & 255);
            k.x *= 0.5;
            k.y *= 0.5;
            k.size *= 0.5;
        }
    }
    drop(detection);
    let _descriptors = crate::timings::Stage::start("descriptors");
    let mut descriptors = vec![0f32; kps.len() * DESCR_LEN];
    descriptors
        .par_chunks_mut(DESCR_LEN)
        .zip(&kps)
        .with_min_len(8)
        .for_each_init(descriptor::Scratch::default, |scratch, (dst, k)| {
            let (o, layer, scale) = k.unpack_octave();
            let img = &described[(o - first_octave) as usize][layer - 1];
            let mut angle = 360.0 - k.angle;
            if (angle - 360.0).abs() < f32::EPSILON {
                angle = 0.0;
            }
            descriptor::describe(
                img,
                [k.x * scale, k.y * scale],
                angle,
                k.size * scale * 0.5,
                scratch,
                dst,
            );
        });
    Ok(RawSift {
        keypoints: kps,
        descriptors,
    })
}

/// Extraction settings; stored in feature files' metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiftOptions {
    /// Keep at most this many keypoints, the highest responses first (0: all). The native
    /// implementation keeps OpenCV's ties at the cut (a keypoint with two orientations has two
    /// entries of one response), so a few more can come back.
    pub max_keypoints: usize,
    /// Resize so that the longer side is at most this (None: as stored). The default, 3200, is
    /// COLMAP's `max_image_size`: a 24 Mpx photo is worked on at 7 Mpx (about 0.9 GB) instead of
    /// being refused by the working-size limit, and images up to 3200 px are untouched.
    pub resize: Option<u32>,
    /// RootSIFT (L1-normalize, square root) instead of L2-normalized SIFT.
    pub root_sift: bool,
    /// Upsample 2x before the pyramid, as OpenCV does by default.
    pub double_first_octave: bool,
    /// Which implementation (records written before this field existed were kornia's).
    #[serde(default = "kornia")]
    pub implementation: SiftImpl,
    /// Apply the image file's EXIF orientation (as OpenCV's `imread` and COLMAP do); false
    /// takes the pixels as stored. Records written before this field existed applied it.
    #[serde(default = "crate::features::yes")]
    pub apply_exif: bool,
    /// OpenCV's `contrastThreshold`: extrema whose DoG value (image in 0..1) is below this
    /// divided by the layers per octave are dropped. The default, 0.04, is OpenCV's; 0.02 is
    /// COLMAP's (its `peak_threshold` 0.02 / 3) and finds about twice the keypoints. Only a
    /// value other than the default is written to records, so records written before this
    /// field existed (and default ones) read the same.
    #[serde(
        default = "default_contrast_threshold",
        skip_serializing_if = "is_default_contrast_threshold"
    )]
    pub contrast_threshold: f64,
}

fn kornia() -> SiftImpl {
    SiftImpl::Kornia
}

/// OpenCV's default [`SiftOptions::contrast_threshold`].
pub const DEFAULT_CONTRAST_THRESHOLD: f64 = 0.04;

fn default_contrast_threshold() -> f64 {
    DEFAULT_CONTRAST_THRESHOLD
}

fn is_default_contrast_threshold(t: &f64) -> bool {
    *t == DEFAULT_CONTRAST_THRESHOLD
}

/// The default longest side of SIFT's working image ([`SiftOptions::resize`]).
pub const DEFAULT_RESIZE: u32 = 3200;

impl Default for SiftOptions {
    fn default() -> Self {
        Self {
            max_keypoints: super::DEFAULT_MAX_KEYPOINTS,
            resize: Some(DEFAULT_RESIZE),
            root_sift: false,
            double_first_octave: true,
            implementation: SiftImpl::Native,
            apply_exif: true,
            contrast_threshold: DEFAULT_CONTRAST_THRESHOLD,
        }
    }
}

impl SiftOptions {
    /// The settings as feature-file metadata.
    pub fn metadata(&self) -> HashMap<String, String> {
        super::Extractor::Sift(self.clone()).metadata()
    }
}

/// SIFT features of an image file.
pub fn extract_file(path: &Path, opts: &SiftOptions) -> Result<Features> {
    extract(&load_gray_with(path, opts.apply_exif)?, opts)
}

/// SIFT features of an image file, computed once (see [`super::Extractor::extract_file_cached`]).
pub fn extract_file_cached(
    path: &Path,
    opts: &SiftOptions,
    cache: Option<&Path>,
) -> Result<Features> {
    super::Extractor::Sift(opts.clone()).extract_file_cached(path, cache)
}

/// SIFT features of a grayscale image (values 0..255).
pub fn extract(img: &GrayImage, opts: &SiftOptions) -> Result<Features> {
    let (work, sx, sy) = match opts.resize {
        Some(long) => img.resized_to(long),
        None => (img.clone(), 1.0, 1.0),
    };
    let raw = match opts.implementation {
        SiftImpl::Native => detect_and_compute(
            &work,
            &SiftParams {
                n_features: opts.max_keypoints,
                double_first_octave: opts.double_first_octave,
                contrast_threshold: opts.contrast_threshold,
                ..SiftParams::default()
            },
        )?,
        SiftImpl::Kornia => {
            return Err(Error::InvalidInput(
                "kornia-imgproc's SIFT is no longer built in (this version has its own, \
                 OpenCV-compatible SIFT): extract these features again"
                    .into(),
            ));
        }
    };
    let n = raw.keypoints.len();
    let mut f = Features {
        keypoints: Vec::with_capacity(n),
        scores: Vec::with_capacity(n),
        descriptors: Vec::with_capacity(n * DESCR_LEN),
        descriptor_dim: DESCR_LEN,
        image_size: (img.width, img.height),
    };
    for (k, d) in raw
        .keypoints
        .iter()
        .zip(raw.descriptors.chunks_exact(DESCR_LEN))
    {
        // Pixel centers map as (x + 0.5) * s - 0.5 between resolutions.
        f.keypoints.push([
            ((k.x as f64 + 0.5) * sx - 0.5) as f32,
            ((k.y as f64 + 0.5) * sy - 0.5) as f32,
        ]);
        f.scores.push(k.response);
        f.descriptors
            .extend(normalize_descriptor(d, opts.root_sift));
    }
    Ok(f)
}

/// L2-normalized SIFT, or RootSIFT (square root of the L1-normalized descriptor).
pub fn normalize_descriptor(d: &[f32], root: bool) -> Vec<f32> {
    if root {
        let l1: f32 = d.iter().map(|v| v.abs()).sum::<f32>().max(1e-12);
        d.iter().map(|v| (v.abs() / l1).sqrt()).collect()
    } else {
        let l2 = d.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        d.iter().map(|v| v / l2).collect()
    }
}
