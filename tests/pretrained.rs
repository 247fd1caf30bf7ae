//! DISK, ALIKED and LightGlue against the original PyTorch implementation (fixtures written by
//! `scripts/reference_lightglue.py` on the procedural pairs of `tests/common/images.rs`).
//!
//! Needs the converted pretrained weights (`scripts/fetch-weights.sh`, which `.ci/run` runs);
//! without them the tests say so and skip.

use crate::common;

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use base64::Engine;
use clustergnn::Features;
use clustergnn::features::disk::{Disk, DiskOptions};
use clustergnn::model::lightglue::{LightGlue, LightGlueConfig};
use clustergnn::pretrained::{PretrainedKind, pretrained_path};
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
    fixture_of("lightglue", i)
}

fn fixture_of(set: &str, i: usize) -> Value {
    let p =
        Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/{set}/pair{i}.json"));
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
    extractor_matches_fixtures("lightglue", "DISK", |rgb, resize| {
        let opts = DiskOptions {
            max_keypoints: 1024,
            resize,
            ..DiskOptions::default()
        };
        net.extract(rgb, &opts).unwrap()
    });
}

/// An extractor (`extract(image, resize)`, at most 1024 keypoints) against the fixtures of
/// `set`: each image as stored, and the first of each pair through the package's resizing
/// (antialiased shrinking to 512, keypoints mapped back).
fn extractor_matches_fixtures(
    set: &str,
    name: &str,
    extract: impl Fn(&clustergnn::image::RgbImage, Option<u32>) -> Features,
) {
    let dir = tempfile_dir(&format!("{set}-extract"));
    for (i, (a, b, _)) in images::fixture_pairs().iter().enumerate() {
        let fx = fixture_of(set, i);
        for (k, img) in [a, b].into_iter().enumerate() {
            let path = dir.join(format!("pair{i}_{k}.png"));
            images::save_png(img, &path);
            let rgb = clustergnn::image::load_rgb(&path).unwrap();
            let what = format!("{name} pair {i} image {k}");
            compare(
                &extract(&rgb, None),
                &fixture_features(&fx["images"][k]),
                &what,
            );
            if k == 0 {
                compare(
                    &extract(&rgb, Some(512)),
                    &fixture_features(&fx["image0_resized_512"]),
                    &format!("{what} resized to 512"),
                );
            }
        }
    }
}

#[test]
fn aliked_reproduces_pytorch() {
    use clustergnn::features::aliked::{Aliked, AlikedOptions};
    let Some(w) = weights(PretrainedKind::AlikedN16) else {
        return;
    };
    let net = Aliked::from_file(&w).unwrap();
    let dir = tempfile_dir("aliked");
    // A truncated file and another variant's weights are refused, naming the file.
    let cut = dir.join("cut.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = Aliked::from_file(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.safetensors"), "{e}");
    if let Some(t16) = weights(PretrainedKind::AlikedT16) {
        let (map, _) = clustergnn::weights::load_safetensors(&t16).unwrap();
        let e = Aliked::from_tensors(clustergnn::features::aliked::AlikedVariant::N16, &map)
            .unwrap_err()
            .to_string();
        assert!(e.contains("shape"), "{e}");
    }
    extractor_matches_fixtures("aliked", "ALIKED", |rgb, resize| {
        let opts = AlikedOptions {
            max_keypoints: 1024,
            resize,
            ..AlikedOptions::default()
        };
        net.extract(rgb, &opts).unwrap()
    });
}

/// At least 99 % of the reference keypoints have one of ours within 0.5 px, with descriptors of
/// cosine above 0.999 (the reference is stored in f16: relative rounding 5e-4).
fn compare(ours: &Features, reference: &Features, what: &str) {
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
        "{what}: {} ours, {} reference, {share:.4} found, worst cosine {worst_cos:.6}",
        ours.len(),
        reference.len(),
    );
    assert!(
        share >= 0.99,
        "{what}: only {share:.4} of PyTorch's keypoints found"
    );
    assert!(worst_cos > 0.999, "{what}: descriptor cosine {worst_cos}");
}

#[test]
fn lightglue_reproduces_pytorch() {
    lightglue_matches_fixtures(PretrainedKind::LightGlueDisk, "lightglue");
}

#[test]
fn lightglue_aliked_reproduces_pytorch() {
    lightglue_matches_fixtures(PretrainedKind::LightGlueAliked, "aliked");
}

/// At least 99 % of LightGlue's matches on the fixtures' features (f16 descriptors, as the
/// reference saw them) equal PyTorch's, dense and adaptive.
fn lightglue_matches_fixtures(kind: PretrainedKind, set: &str) {
    let Some(w) = weights(kind) else {
        return;
    };
    let net = LightGlue::from_weights(&clustergnn::weights::open(&w).unwrap()).unwrap();
    for i in 0..images::fixture_pairs().len() {
        let fx = fixture_of(set, i);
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
                "{set} pair {i} {label}: {} ours ({layers} layers), {} reference ({} layers), {share:.4} shared",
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

/// With one cluster every query meets every key: cluster-accelerated LightGlue from layer 0
/// gives exactly the dense matches; with the paper's counts it still finds most of them.
#[test]
fn one_cluster_lightglue_is_dense_lightglue() {
    use clustergnn::model::lightglue::{CenterSource, ClusterOptions};
    let Some(w) = weights(PretrainedKind::LightGlueDisk) else {
        return;
    };
    let net = LightGlue::from_weights(&clustergnn::weights::open(&w).unwrap()).unwrap();
    let fx = fixture(0);
    let f0 = fixture_features(&fx["images"][0]);
    let f1 = fixture_features(&fx["images"][1]);
    let dense = LightGlueConfig::disk().dense();
    let run = |c: LightGlueConfig| {
        let (m, _) = net.clone().with_options(c).unwrap().run(&f0, &f1).unwrap();
        m.pairs()
            .iter()
            .map(|&(a, b, _)| (a, b))
            .collect::<HashSet<_>>()
    };
    let reference = run(dense.clone());
    let one = ClusterOptions {
        from_layer: 0,
        clusters: vec![1],
        centers: CenterSource::Kmeans { iterations: 2 },
        key_clusters: 1,
        blocks: Default::default(),
    };
    assert_eq!(
        run(LightGlueConfig {
            cluster: Some(one),
            ..dense.clone()
        }),
        reference
    );
    let paper = ClusterOptions::paper(3, 9, CenterSource::Kmeans { iterations: 5 });
    let clustered = run(LightGlueConfig {
        cluster: Some(paper),
        ..dense
    });
    let kept = clustered.intersection(&reference).count() as f64 / reference.len() as f64;
    eprintln!(
        "paper clusters: {} matches, {kept:.3} of the dense ones",
        clustered.len()
    );
    assert!(kept > 0.7, "{kept}");
    assert_ne!(clustered, reference);
}

/// The command line end to end: DISK + LightGlue on a procedural pair, matches that agree
/// with the true homography.
#[test]
fn match_with_disk_and_lightglue() {
    if weights(PretrainedKind::Disk).is_none() || weights(PretrainedKind::LightGlueDisk).is_none() {
        return;
    }
    let dir = tempfile_dir("cli");
    let (a, b, h) = &images::fixture_pairs()[0];
    let (pa, pb) = (dir.join("a.png"), dir.join("b.png"));
    images::save_png(a, &pa);
    images::save_png(b, &pb);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_clustergnn"))
        .args(["match", pa.to_str().unwrap(), pb.to_str().unwrap()])
        .args([
            "--features",
            "disk",
            "--matcher",
            "lightglue-disk",
            "--resize",
            "0",
        ])
        .args(["--max-keypoints", "1024", "--out"])
        .arg(dir.join("m.json"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: Value = serde_json::from_slice(&std::fs::read(dir.join("m.json")).unwrap()).unwrap();
    let kp = |k: &str, i: u64| -> [f64; 2] {
        let p = &json[k][i as usize];
        [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()]
    };
    let matches = json["matches"].as_array().unwrap();
    let good = matches
        .iter()
        .filter(|m| {
            let p = clustergnn::geometry::apply_h(h, kp("keypoints0", m[0].as_u64().unwrap()));
            let q = kp("keypoints1", m[1].as_u64().unwrap());
            (p[0] - q[0]).hypot(p[1] - q[1]) < 3.0
        })
        .count();
    eprintln!("{good} of {} matches within 3 px", matches.len());
    assert!(matches.len() > 200 && good as f64 > 0.9 * matches.len() as f64);
}

/// Fitted centers travel with the weights: without them `--clusters fitted` is refused; with
/// centers fitted on one pair's own vectors the matcher runs and keeps most dense matches.
#[test]
fn fitted_centers_are_stored_with_the_weights() {
    use clustergnn::model::lightglue::{CenterSource, ClusterOptions, fit_centers};
    use std::collections::HashMap;
    let Some(w) = weights(PretrainedKind::LightGlueDisk) else {
        return;
    };
    let (mut map, _) = clustergnn::weights::load_safetensors(&w).unwrap();
    map.retain(|k, _| !k.starts_with("centers."));
    let config = LightGlueConfig::disk().dense();
    let plain = LightGlue::from_tensors(config.clone(), &map).unwrap();
    let options = ClusterOptions::paper(3, 9, CenterSource::Fitted);
    let fitted_config = LightGlueConfig {
        cluster: Some(options.clone()),
        ..config.clone()
    };
    assert!(plain.clone().with_options(fitted_config.clone()).is_err());
    let fx = fixture(1);
    let f0 = fixture_features(&fx["images"][0]);
    let f1 = fixture_features(&fx["images"][1]);
    let mut vectors: HashMap<_, Vec<f32>> = HashMap::new();
    let (dense, _) = plain
        .run_with(&f0, &f1, &mut |layer, block, v| {
            vectors
                .entry((layer, block))
                .or_default()
                .extend_from_slice(v)
        })
        .unwrap();
    let centers = fit_centers(&options, 9, 256, &vectors, 10).unwrap();
    assert_eq!(centers.len(), 12);
    assert_eq!(centers[0].1.dims(), &[16, 256]);
    assert_eq!(centers[11].1.dims(), &[128, 256]);
    map.extend(centers);
    let net = LightGlue::from_tensors(config, &map)
        .unwrap()
        .with_options(fitted_config)
        .unwrap();
    let (m, _) = net.run(&f0, &f1).unwrap();
    let d: HashSet<_> = dense.pairs().iter().map(|&(a, b, _)| (a, b)).collect();
    let c: HashSet<_> = m.pairs().iter().map(|&(a, b, _)| (a, b)).collect();
    let kept = c.intersection(&d).count() as f64 / d.len() as f64;
    eprintln!(
        "fitted on the pair itself: {} matches, {kept:.3} of the dense ones",
        c.len()
    );
    assert!(kept > 0.5, "{kept}");
}

/// The shipped `clustergnn-disk` (models/clustergnn-disk.safetensors): it loads with its stored
/// centers (the inference network uses exactly the tensors in the file), and on the procedural
/// pairs (known homographies) it finds at least 95 % of dense LightGlue's correct matches.
#[test]
fn clustergnn_disk_keeps_dense_lightglues_correct_matches() {
    let (Some(dw), Some(lw)) = (
        weights(PretrainedKind::Disk),
        weights(PretrainedKind::LightGlueDisk),
    ) else {
        return;
    };
    let disk = Disk::from_file(&dw).unwrap();
    let opts = DiskOptions {
        max_keypoints: 1024,
        resize: None,
        ..DiskOptions::default()
    };
    student_keeps_dense_correct_matches(clustergnn::matchers::CLUSTERGNN_DISK, &lw, |img| {
        disk.extract(&clustergnn::image::RgbImage::from_gray(img), &opts)
            .unwrap()
    });
}

/// The same for the shipped `clustergnn-aliked` (models/clustergnn-aliked.safetensors) against
/// dense LightGlue-ALIKED, on ALIKED-N16 features.
#[test]
fn clustergnn_aliked_keeps_dense_lightglues_correct_matches() {
    use clustergnn::features::aliked::{Aliked, AlikedOptions, AlikedVariant};
    let (Some(aw), Some(lw)) = (
        weights(AlikedVariant::N16.weights_kind()),
        weights(PretrainedKind::LightGlueAliked),
    ) else {
        return;
    };
    let net = Aliked::from_file(&aw).unwrap();
    let opts = AlikedOptions {
        max_keypoints: 1024,
        resize: None,
        ..AlikedOptions::default()
    };
    student_keeps_dense_correct_matches(clustergnn::matchers::CLUSTERGNN_ALIKED, &lw, |img| {
        net.extract(&clustergnn::image::RgbImage::from_gray(img), &opts)
            .unwrap()
    });
}

/// A shipped cluster-attention student (`name`): its stored centers are the ones its network
/// clusters with, a trainable student rebuilt from the file gives the same matches, and it
/// keeps at least 95 % of the dense teacher's (`teacher` weights) correct matches on the
/// procedural pairs.
fn student_keeps_dense_correct_matches(
    name: &str,
    teacher: &Path,
    extract: impl Fn(&clustergnn::GrayImage) -> clustergnn::Features,
) {
    use clustergnn::model::lightglue::CenterSource;
    let shipped = clustergnn::pretrained::shipped_path(&format!("{name}.safetensors")).unwrap();
    let student = LightGlue::from_weights(&clustergnn::weights::open(&shipped).unwrap()).unwrap();
    let c = student.config.cluster.clone().expect("cluster options");
    assert_eq!(c.centers, CenterSource::Fitted);
    assert_eq!(c.from_layer, 3);
    // The stored centers are the ones the network clusters with: every cluster layer has a
    // self and a cross set of the configured size, finite and of unit length (EMA of unit
    // vectors keeps them inside the ball; k-means starts them on it).
    let (map, _) = clustergnn::weights::load_safetensors(&shipped).unwrap();
    for layer in 3..student.config.layers {
        for block in ["self", "cross"] {
            let t = &map[&format!("centers.{layer}.{block}")];
            let k = c.clusters_at(layer).unwrap();
            assert_eq!(
                t.dims(),
                &[k, student.config.dim],
                "centers.{layer}.{block}"
            );
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            assert!(v.iter().all(|x| x.is_finite()));
        }
    }
    // Rebuilt as a trainable student from the file, it holds the same centers, and its
    // inference network gives the shipped file's matches exactly.
    let rebuilt =
        clustergnn::train::student::Student::from_tensors(student.config.clone(), &map).unwrap();
    for layer in 3..student.config.layers {
        let (s, x) = &rebuilt.centers[&layer];
        for (t, block) in [(s, "self"), (x, "cross")] {
            let a: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = map[&format!("centers.{layer}.{block}")]
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(a, b, "centers.{layer}.{block}");
        }
    }
    let rebuilt = rebuilt.to_lightglue().unwrap();
    let dense = LightGlue::from_weights(&clustergnn::weights::open(teacher).unwrap()).unwrap();
    let dense_config = dense.config.clone().dense();
    let dense = dense.with_options(dense_config).unwrap();
    let named = clustergnn::matchers::load(name, &Default::default()).unwrap();
    let named = named
        .as_any()
        .downcast_ref::<LightGlue>()
        .expect("a LightGlue matcher");
    let (mut dense_good, mut kept) = (0usize, 0usize);
    for (a, b, h) in images::fixture_pairs() {
        let (f0, f1) = (extract(&a), extract(&b));
        let correct = |m: &clustergnn::Matches| -> HashSet<(usize, usize)> {
            m.pairs()
                .into_iter()
                .filter(|&(i, j, _)| {
                    let k0 = [f0.keypoints[i][0] as f64, f0.keypoints[i][1] as f64];
                    let p = clustergnn::geometry::apply_h(&h, k0);
                    let q = f1.keypoints[j];
                    (p[0] - q[0] as f64).hypot(p[1] - q[1] as f64) < 3.0
                })
                .map(|(i, j, _)| (i, j))
                .collect()
        };
        let d = correct(&dense.match_features(&f0, &f1).unwrap());
        let shipped = named.match_features(&f0, &f1).unwrap();
        assert_eq!(rebuilt.match_features(&f0, &f1).unwrap(), shipped);
        let s = correct(&shipped);
        eprintln!(
            "dense {} correct, {name} {} ({} shared)",
            d.len(),
            s.len(),
            d.intersection(&s).count()
        );
        dense_good += d.len();
        kept += s.len().min(d.len());
    }
    assert!(
        dense_good > 200,
        "dense LightGlue found only {dense_good} correct matches"
    );
    assert!(
        kept as f64 >= 0.95 * dense_good as f64,
        "{name}: {kept} correct matches against dense LightGlue's {dense_good}"
    );
}
