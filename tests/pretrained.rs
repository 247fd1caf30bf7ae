//! DISK and LightGlue against the original PyTorch implementation (fixtures written by
//! `scripts/reference_lightglue.py` on the procedural pairs of `tests/common/images.rs`).
//!
//! Needs the converted pretrained weights (`scripts/fetch-weights.sh`, which `.ci/run` runs);
//! without them the tests say so and skip.

mod common;

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use base64::Engine;
use clustergnn::Features;
use clustergnn::features::disk::{self, Disk, DiskOptions};
use clustergnn::model::lightglue::{LightGlue, LightGlueConfig};
use clustergnn::weights::{PretrainedKind, pretrained_path};
use common::images;
use serde_json::Value;

fn weights(kind: PretrainedKind) -> Option<PathBuf> {
    match pretrained_path(kind) {
        Ok(p) => Some(p),
        Err(e) => {
            eprintln!("SKIPPED: {e}");
            None
        }
    }
}

fn fixture(i: usize) -> Value {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(format!("tests/fixtures/lightglue/pair{i}.json"));
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn fixture_features(v: &Value) -> Features {
    let kp: Vec<[f32; 2]> = v["keypoints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| [k[0].as_f64().unwrap() as f32, k[1].as_f64().unwrap() as f32])
        .collect();
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(v["descriptors_f16"].as_str().unwrap())
        .unwrap();
    let descriptors: Vec<f32> = bytes
        .chunks_exact(2)
        .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
        .collect();
    let size = v["image_size"].as_array().unwrap();
    Features {
        scores: v["scores"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s.as_f64().unwrap() as f32)
            .collect(),
        descriptor_dim: descriptors.len() / kp.len(),
        keypoints: kp,
        descriptors,
        image_size: (
            size[0].as_u64().unwrap() as u32,
            size[1].as_u64().unwrap() as u32,
        ),
    }
}

fn pairs_of(v: &Value) -> HashSet<(usize, usize)> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|m| {
            (
                m[0].as_u64().unwrap() as usize,
                m[1].as_u64().unwrap() as usize,
            )
        })
        .collect()
}

#[test]
fn disk_reproduces_pytorch() {
    let Some(w) = weights(PretrainedKind::Disk) else {
        return;
    };
    let net = Disk::from_file(&w).unwrap();
    let dir = tempfile_dir("disk");
    for (i, (a, b, _)) in images::fixture_pairs().iter().enumerate() {
        let fx = fixture(i);
        for (k, img) in [a, b].into_iter().enumerate() {
            let path = dir.join(format!("pair{i}_{k}.png"));
            images::save_png(img, &path);
            let rgb = disk::load_rgb(&path).unwrap();
            let opts = DiskOptions {
                max_keypoints: 1024,
                resize: None,
                ..DiskOptions::default()
            };
            let ours = net.extract(&rgb, &opts).unwrap();
            let reference = fixture_features(&fx["images"][k]);
            let mut found = 0;
            let mut worst_cos = 1.0f32;
            for (r, kr) in reference.keypoints.iter().enumerate() {
                let hit = ours
                    .keypoints
                    .iter()
                    .position(|ko| (ko[0] - kr[0]).abs() <= 0.5 && (ko[1] - kr[1]).abs() <= 0.5);
                if let Some(o) = hit {
                    found += 1;
                    let cos: f32 = ours
                        .descriptor(o)
                        .iter()
                        .zip(reference.descriptor(r))
                        .map(|(x, y)| x * y)
                        .sum();
                    worst_cos = worst_cos.min(cos);
                }
            }
            let share = found as f64 / reference.len() as f64;
            eprintln!(
                "pair {i} image {k}: {} ours, {} reference, {:.4} found, worst cosine {worst_cos:.6}",
                ours.len(),
                reference.len(),
                share
            );
            assert!(
                share >= 0.99,
                "only {share:.4} of PyTorch's keypoints found"
            );
            // The reference descriptors are stored in f16 (relative rounding 5e-4).
            assert!(worst_cos > 0.999, "descriptor cosine {worst_cos}");
        }
    }
}

#[test]
fn lightglue_reproduces_pytorch() {
    let Some(w) = weights(PretrainedKind::LightGlueDisk) else {
        return;
    };
    let net = LightGlue::from_file(&w).unwrap();
    for i in 0..images::fixture_pairs().len() {
        let fx = fixture(i);
        let f0 = fixture_features(&fx["images"][0]);
        let f1 = fixture_features(&fx["images"][1]);
        for (label, config) in [
            ("dense", LightGlueConfig::disk().dense()),
            ("adaptive", LightGlueConfig::disk()),
        ] {
            let net = net.clone().with_options(config).unwrap();
            let (m, layers) = net.run(&f0, &f1).unwrap();
            let ours: HashSet<(usize, usize)> = m.pairs().iter().map(|&(a, b, _)| (a, b)).collect();
            let reference = pairs_of(&fx[label]["matches"]);
            let common = ours.intersection(&reference).count();
            let share = common as f64 / ours.len().max(reference.len()) as f64;
            eprintln!(
                "pair {i} {label}: {} ours ({layers} layers), {} reference ({} layers), {share:.4} shared",
                ours.len(),
                reference.len(),
                fx[label]["layers"]
            );
            assert!(
                share >= 0.99,
                "{label}: only {share:.4} of the matches agree"
            );
        }
    }
}

fn tempfile_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("clustergnn-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}
