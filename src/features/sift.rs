//! SIFT through `kornia-imgproc`'s pure-Rust implementation (it agrees with OpenCV's), with a
//! keypoint budget (strongest first), resizing, and RootSIFT.

use std::collections::HashMap;
use std::path::Path;

use kornia_imgproc::features::{FirstOctave, SiftConfig, SiftWorkspace, sift_detect_and_compute};
use serde::{Deserialize, Serialize};

use super::{GrayImage, load_gray};
use crate::error::{Error, Result};
use crate::types::Features;

/// Extraction settings; stored in feature files' metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiftOptions {
    /// Keep at most this many keypoints, the highest responses first (0: all).
    pub max_keypoints: usize,
    /// Resize so that the longer side is at most this (None: as stored).
    pub resize: Option<u32>,
    /// RootSIFT (L1-normalize, square root) instead of L2-normalized SIFT.
    pub root_sift: bool,
    /// Upsample 2x before the pyramid, as OpenCV does by default.
    pub double_first_octave: bool,
}

impl Default for SiftOptions {
    fn default() -> Self {
        Self {
            max_keypoints: 2048,
            resize: None,
            root_sift: false,
            double_first_octave: true,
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
    extract(&load_gray(path)?, opts)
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
    super::check_work_size(work.width, work.height, "SIFT")?;
    let cfg = SiftConfig::default();
    let mut ws = SiftWorkspace::new();
    let first = if opts.double_first_octave {
        FirstOctave::Double
    } else {
        FirstOctave::Native
    };
    let raw = sift_detect_and_compute(
        &mut ws,
        &work.data,
        work.width as usize,
        work.height as usize,
        &cfg,
        first,
        usize::MAX,
        false,
    )
    .map_err(|e| Error::InvalidInput(format!("SIFT failed: {e}")))?;
    let dim = kornia_imgproc::features::DESCR_LEN;
    let mut order: Vec<usize> = (0..raw.keypoints.len()).collect();
    order.sort_by(|&a, &b| {
        raw.keypoints[b]
            .response
            .total_cmp(&raw.keypoints[a].response)
            .then(a.cmp(&b))
    });
    if opts.max_keypoints > 0 {
        order.truncate(opts.max_keypoints);
    }
    let mut f = Features {
        keypoints: Vec::with_capacity(order.len()),
        scores: Vec::with_capacity(order.len()),
        descriptors: Vec::with_capacity(order.len() * dim),
        descriptor_dim: dim,
        image_size: (img.width, img.height),
    };
    for i in order {
        let k = &raw.keypoints[i];
        // Pixel centers map as (x + 0.5) * s - 0.5 between resolutions.
        f.keypoints.push([
            ((k.x as f64 + 0.5) * sx - 0.5) as f32,
            ((k.y as f64 + 0.5) * sy - 0.5) as f32,
        ]);
        f.scores.push(k.response);
        let d = &raw.descriptors[i * dim..(i + 1) * dim];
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
