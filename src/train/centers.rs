//! Cluster centers for cluster-accelerated LightGlue, fitted once on training photos: synthetic
//! homography pairs of the photos go through DISK and dense LightGlue, each layer's vectors
//! are sampled, and spherical k-means gives the centers that are stored with the weights.

use std::collections::HashMap;
use std::path::Path;

use candle_core::Tensor;

use crate::data::synthetic::{HomographyRanges, make_pair};
use crate::error::{Error, Result};
use crate::features::disk::{Disk, DiskOptions};
use crate::image::RgbImage;
use crate::model::lightglue::{Block, ClusterOptions, LightGlue, fit_centers};

/// Settings of a center fit.
#[derive(Debug, Clone)]
pub struct CenterFit {
    /// How many photos (evenly spaced in name order) give one synthetic pair each.
    pub photos: usize,
    /// Keep every `stride`-th vector of each call (bounds memory).
    pub stride: usize,
    pub kmeans_iterations: usize,
    pub seed: u64,
    pub options: ClusterOptions,
    pub disk: DiskOptions,
}

/// Fits centers on the photos of `images` and returns the `centers.<layer>.self|cross` tensors.
pub fn fit_lightglue_centers(
    images: &Path,
    net: &LightGlue,
    disk: &Disk,
    fit: &CenterFit,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<(String, Tensor)>> {
    let names = crate::io::list_images(images)?;
    if names.is_empty() {
        return Err(Error::InvalidInput(format!(
            "no images in {}",
            images.display()
        )));
    }
    let n = fit.photos.clamp(1, names.len());
    let dense = net.clone().with_options(net.config.clone().dense())?;
    let mut vectors: HashMap<(usize, Block), Vec<f32>> = HashMap::new();
    let d = net.config.dim;
    for k in 0..n {
        let name = &names[k * names.len() / n];
        let photo = crate::image::load_gray(&images.join(name))?;
        let pair = make_pair(
            &photo,
            640,
            480,
            &HomographyRanges::default(),
            fit.seed + k as u64,
        );
        let f0 = disk.extract(&RgbImage::from_gray(&pair.view0), &fit.disk)?;
        let f1 = disk.extract(&RgbImage::from_gray(&pair.view1), &fit.disk)?;
        let from = fit.options.from_layer;
        dense.run_with(&f0, &f1, &mut |layer, block, v| {
            if layer >= from {
                let e = vectors.entry((layer, block)).or_default();
                for row in v.chunks_exact(d).step_by(fit.stride.max(1)) {
                    e.extend_from_slice(row);
                }
            }
        })?;
        progress(k + 1, n);
    }
    fit_centers(
        &fit.options,
        net.config.layers,
        d,
        &vectors,
        fit.kmeans_iterations,
    )
}

/// Writes `weights` (a converted LightGlue file) again with `centers` added, atomically.
pub fn save_with_centers(weights: &Path, centers: &[(String, Tensor)], out: &Path) -> Result<()> {
    let (map, meta) = crate::weights::load_safetensors(weights)?;
    let mut tensors: Vec<(String, Tensor)> = map
        .into_iter()
        .filter(|(k, _)| !k.starts_with("centers."))
        .collect();
    tensors.extend(centers.iter().cloned());
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    crate::weights::save_safetensors(out, &tensors, meta, false)
}
