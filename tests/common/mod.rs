#![allow(dead_code)]
//! Helpers shared by the integration tests: seeded random features.

use clustergnn::{Features, ModelConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `n` features with keypoints uniform in a `w x h` image, scores in [0, 1] and unit descriptors.
pub fn random_features(n: usize, dim: usize, seed: u64) -> Features {
    let (w, h) = (640u32, 480u32);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let keypoints = (0..n)
        .map(|_| [rng.gen_range(0.0..w as f32), rng.gen_range(0.0..h as f32)])
        .collect();
    let scores = (0..n).map(|_| rng.gen_range(0.0..1.0)).collect();
    let mut descriptors = Vec::with_capacity(n * dim);
    for _ in 0..n {
        let v: Vec<f32> = (0..dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        descriptors.extend(v.iter().map(|x| x / norm));
    }
    Features {
        keypoints,
        scores,
        descriptors,
        descriptor_dim: dim,
        image_size: (w, h),
    }
}

/// A small configuration with every kind of block, quick to run in tests.
pub fn tiny_config() -> ModelConfig {
    let mut c = ModelConfig::preset("clustergnn-small").unwrap();
    c.name = "tiny".into();
    c.descriptor_dim = 16;
    c.dim = 32;
    c.encoder_channels = vec![8, 16];
    c.complete_pairs = 1;
    c.cluster_stages = vec![
        clustergnn::model::ClusterStage {
            clusters: 2,
            layers: 1,
        },
        clustergnn::model::ClusterStage {
            clusters: 4,
            layers: 1,
        },
    ];
    c.match_threshold = 0.0;
    c
}
pub mod images;

/// A scratch folder `cgnn-<tag>-<pid>` under the system's temp dir, emptied when made and
/// removed when dropped (also when the test fails), so that test runs leave nothing behind.
pub struct TempDir(std::path::PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let d = std::env::temp_dir().join(format!("cgnn-{tag}-{}", std::process::id()));
        std::fs::remove_dir_all(&d).ok();
        std::fs::create_dir_all(&d).unwrap();
        TempDir(d)
    }
}

impl std::ops::Deref for TempDir {
    type Target = std::path::Path;
    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl AsRef<std::path::Path> for TempDir {
    fn as_ref(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.0).ok();
    }
}
