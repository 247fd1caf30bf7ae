//! The fuzzed entry points: every reader of a file a user (or an attacker) can hand the tool.
//! Each takes arbitrary bytes and must return, never panic, hang or abort; where a reader
//! accepts the bytes, what it returns is checked for the invariants its callers rely on.
//!
//! Shared by the fuzz targets (`fuzz/fuzz_targets/*.rs`, run by `scripts/fuzz.sh`) and by
//! `tests/fuzz_corpus.rs`, which replays the committed corpus (`tests/fixtures/fuzz/<target>/`)
//! in the normal test run.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// The readers that take a path get the bytes through a scratch file of this process and
/// thread (in memory where `/dev/shm` exists).
fn scratch(tag: &str, data: &[u8]) -> PathBuf {
    let dir = if Path::new("/dev/shm").is_dir() {
        PathBuf::from("/dev/shm")
    } else {
        std::env::temp_dir()
    };
    let thread = format!("{:?}", std::thread::current().id())
        .chars()
        .filter(char::is_ascii_digit)
        .collect::<String>();
    let p = dir.join(format!(
        "clustergnn-fuzz-{}-{thread}-{tag}",
        std::process::id()
    ));
    std::fs::write(&p, data).expect("scratch file");
    p
}

/// Weights files: a matcher by path (ClusterGNN, or LightGlue by its metadata).
pub fn weights(data: &[u8]) {
    let p = scratch("weights.safetensors", data);
    let loaded = clustergnn::matchers::load(p.to_str().expect("utf-8"), &Default::default());
    if let Ok(m) = loaded {
        // What loads must match: two small feature sets of the model's descriptor size.
        if let Some(dim) = m.descriptor_dim() {
            let f = features_of(5, dim, 0.0);
            let g = features_of(7, dim, 3.0);
            if let Ok(matches) = m.match_features(&f, &g) {
                for (i, j, c) in matches.pairs() {
                    assert!(i < 5 && j < 7 && c.is_finite(), "match ({i}, {j}, {c})");
                }
            }
        }
    }
    let _ = std::fs::remove_file(p);
}

fn features_of(n: usize, dim: usize, shift: f32) -> clustergnn::Features {
    clustergnn::Features {
        keypoints: (0..n)
            .map(|i| [10.0 + 7.0 * i as f32 + shift, 20.0 + 3.0 * i as f32])
            .collect(),
        scores: vec![0.5; n],
        descriptors: (0..n * dim)
            .map(|k| ((k * 7919 % 101) as f32 / 50.0 - 1.0) / (dim as f32).sqrt())
            .collect(),
        descriptor_dim: dim,
        image_size: (100, 80),
    }
}

/// Feature files: what loads is valid and survives a save / load round trip unchanged.
pub fn features(data: &[u8]) {
    let p = scratch("features.safetensors", data);
    if let Ok((f, meta)) = clustergnn::load_features(&p) {
        f.validate("fuzzed features")
            .expect("loaded features are valid");
        clustergnn::save_features(&p, &f, &meta).expect("saves");
        let (g, meta2) = clustergnn::load_features(&p).expect("reloads");
        assert_eq!(f, g);
        assert_eq!(meta, meta2);
    }
    let _ = std::fs::remove_file(p);
}

/// PyTorch `.pth` files, zip and legacy, whole and under a key.
pub fn pth(data: &[u8]) {
    let p = scratch("weights.pth", data);
    for key in [None, Some("extractor")] {
        if let Ok(tensors) = clustergnn::weights::read_pth(&p, key) {
            assert!(!tensors.is_empty());
        }
    }
    let _ = std::fs::remove_file(p);
}

/// Pair lists: the evaluation sets' (homography or SuperGlue pose format) and `match-pairs`'.
pub fn pairs(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = clustergnn::data::pairs::parse_pairs(text, Path::new("/nonexistent"), "fuzz");
    }
    let p = scratch("pairs.txt", data);
    let names: Vec<String> = ["a.png", "b.png", "c/d.jpg"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let spec = clustergnn::collection::PairSpec::File(p.clone());
    if let Ok(pairs) = clustergnn::collection::make_pairs(&spec, &names, Path::new("/nonexistent"))
    {
        for (i, j) in pairs {
            assert!(i < names.len() && j < names.len() && i != j);
        }
    }
    let _ = std::fs::remove_file(p);
}

/// Result files: `eval`'s per-pair JSON and `match-pairs`' match files, as resume and export
/// read them.
pub fn results(data: &[u8]) {
    let path = Path::new("fuzzed.json");
    if let Ok(r) = serde_json::from_slice::<clustergnn::eval::PairResult>(data)
        && r.validate(path).is_ok()
    {
        for &[i, j] in &r.matches {
            assert!(i < r.keypoints0.len() && j < r.keypoints1.len());
        }
    }
    if let Ok(m) = serde_json::from_slice::<clustergnn::collection::PairMatches>(data)
        && m.validate(50, 60, path).is_ok()
    {
        assert!(m.matches.iter().all(|&[a, b]| a < 50 && b < 60));
    }
}

/// Image files: gray (SIFT) and RGB (DISK) loading, with the EXIF orientation and without.
pub fn image(data: &[u8]) {
    let p = scratch("image", data);
    for exif in [true, false] {
        if let Ok(g) = clustergnn::load_gray_with(&p, exif) {
            assert!(g.width > 0 && g.height > 0);
            assert_eq!(g.data.len(), g.width as usize * g.height as usize);
            assert!(g.data.iter().all(|v| (0.0..=255.0).contains(v)));
        }
        if let Ok(c) = clustergnn::load_rgb_with(&p, exif) {
            assert_eq!(c.data.len(), 3 * c.width as usize * c.height as usize);
            assert!(c.data.iter().all(|v| (0.0..=1.0).contains(v)));
        }
    }
    let _ = std::fs::remove_file(p);
}
