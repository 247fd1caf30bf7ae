//! Training pieces: labels against brute force, the loss by hand, one optimizer step, synthesis.

use crate::common;

use candle_core::{DType, Device, Tensor};
use candle_nn::Optimizer;
use clustergnn::data::labels::{self, Labels};
use clustergnn::data::synthetic::{self, HomographyRanges};
use clustergnn::geometry::{Mat3, apply_h, invert};
use clustergnn::model::MatcherNet;
use clustergnn::model::params::Params;
use clustergnn::train::loss;
use common::{images::texture, random_features, tiny_config};
use rand::{Rng, SeedableRng};

fn dist(a: [f64; 2], b: [f32; 2]) -> f64 {
    ((a[0] - b[0] as f64).powi(2) + (a[1] - b[1] as f64).powi(2)).sqrt()
}

#[test]
fn labels_agree_with_brute_force_reprojection() {
    let h: Mat3 = [[1.05, 0.1, 12.0], [-0.08, 0.97, 5.0], [0.0001, 0.0, 1.0]];
    let hi = invert(&h).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let k0: Vec<[f32; 2]> = (0..150)
        .map(|_| [rng.gen_range(0.0..300.0), rng.gen_range(0.0..200.0)])
        .collect();
    // Image 1: reprojections of half of k0 with noise up to 6 px, plus random points.
    let mut k1: Vec<[f32; 2]> = k0[..75]
        .iter()
        .map(|k| {
            let q = apply_h(&h, [k[0] as f64, k[1] as f64]);
            [
                (q[0] + rng.gen_range(-4.0..4.0)) as f32,
                (q[1] + rng.gen_range(-4.0..4.0)) as f32,
            ]
        })
        .collect();
    k1.extend((0..60).map(|_| [rng.gen_range(0.0..300.0f32), rng.gen_range(0.0..200.0f32)]));
    let l = labels::label(&k0, &k1, &h);
    assert!(l.matches.len() > 20 && !l.unmatched0.is_empty() && !l.unmatched1.is_empty());
    for i in 0..k0.len() {
        let p = apply_h(&h, [k0[i][0] as f64, k0[i][1] as f64]);
        let (j, d) = (0..k1.len())
            .map(|j| (j, dist(p, k1[j])))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        let back = apply_h(&hi, [k1[j][0] as f64, k1[j][1] as f64]);
        let (i2, d2) = (0..k0.len())
            .map(|i| (i, dist(back, k0[i])))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        let is_match = d <= 3.0 && i2 == i && d2 <= 3.0;
        assert_eq!(l.matches.contains(&(i, j)), is_match, "keypoint {i}");
        assert_eq!(
            l.unmatched0.contains(&i),
            !is_match && d > 5.0,
            "keypoint {i}"
        );
    }
}

#[test]
fn matching_loss_equals_a_hand_computation() {
    let dev = Device::Cpu;
    // 2 x 3 keypoints, log-assignment 3 x 4.
    let p = Tensor::new(
        &[
            [-0.1f32, -2.0, -3.0, -1.5],
            [-2.5, -0.3, -2.0, -1.0],
            [-1.2, -2.2, -0.4, -9.0],
        ],
        &dev,
    )
    .unwrap();
    let l = Labels {
        matches: vec![(0, 0), (1, 1)],
        unmatched0: vec![],
        unmatched1: vec![2],
    };
    let got = loss::matching_loss(&p, &l)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let want = (0.1 + 0.3) / 2.0 + 0.4;
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    let l = Labels {
        matches: vec![(1, 2)],
        unmatched0: vec![0, 1],
        unmatched1: vec![],
    };
    let got = loss::matching_loss(&p, &l)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let want = 2.0 + (1.5 + 1.0) / 2.0;
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");
}

#[test]
fn one_adam_step_lowers_the_loss_on_its_batch() {
    let cfg = tiny_config();
    let dev = Device::Cpu;
    let (net, params) =
        Params::init_dtype(3, true, DType::F32, &dev, |vb| MatcherNet::new(&cfg, vb)).unwrap();
    let f0 = random_features(20, 16, 1);
    let mut f1 = f0.clone();
    for k in &mut f1.keypoints {
        k[0] += 2.0;
    }
    let h: Mat3 = [[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let l = labels::label(&f0.keypoints, &f1.keypoints, &h);
    let (t0, t1) = (f0.to_tensors(&dev).unwrap(), f1.to_tensors(&dev).unwrap());
    let eval = || {
        let out = net.forward(&t0, &t1, true).unwrap();
        loss::total_loss(&net, &out, &l).unwrap()
    };
    let vars: Vec<candle_core::Var> = params
        .vars()
        .into_iter()
        .filter(|(n, _)| !n.ends_with("centers"))
        .map(|(_, v)| v)
        .collect();
    let mut opt = candle_nn::AdamW::new(
        vars,
        candle_nn::ParamsAdamW {
            lr: 1e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let before = eval();
    opt.backward_step(&before).unwrap();
    let after = eval().to_scalar::<f32>().unwrap();
    assert!(
        after < before.to_scalar::<f32>().unwrap(),
        "{after} vs {before}"
    );
}

#[test]
fn synthetic_pairs_are_seeded_and_consistent_with_their_homography() {
    let photo = texture(500, 400, 7);
    let r = HomographyRanges::default();
    let a = synthetic::make_pair(&photo, 320, 240, &r, 11);
    let b = synthetic::make_pair(&photo, 320, 240, &r, 11);
    assert_eq!(a.h, b.h);
    assert_eq!(a.view1.data, b.view1.data);
    assert!(synthetic::overlap(&a.h, 320, 240) >= 0.5);
    let c = synthetic::make_pair(&photo, 320, 240, &r, 12);
    assert_ne!(a.h, c.h);
    assert_eq!((a.view0.width, a.view0.height), (320, 240));
    // The views really are related by H: SIFT keypoints of both label into many matches, and
    // under a wrong homography into few.
    let opts = clustergnn::features::sift::SiftOptions {
        max_keypoints: 400,
        ..Default::default()
    };
    let f0 = clustergnn::features::sift::extract(&a.view0, &opts).unwrap();
    let f1 = clustergnn::features::sift::extract(&a.view1, &opts).unwrap();
    let good = labels::label(&f0.keypoints, &f1.keypoints, &a.h)
        .matches
        .len();
    let bad = labels::label(&f0.keypoints, &f1.keypoints, &c.h)
        .matches
        .len();
    assert!(
        good >= 30 && good > 3 * bad,
        "{good} matches under H, {bad} under another"
    );
}

/// `--resume` after an interruption ends with exactly the weights of an uninterrupted run.
#[test]
fn resumed_training_reproduces_the_uninterrupted_run() {
    use clustergnn::train::{cache, trainer};
    let dir = std::env::temp_dir().join(format!("cgnn-train-{}", std::process::id()));
    let images = dir.join("photos");
    std::fs::create_dir_all(&images).unwrap();
    for s in 0..3 {
        common::images::save_png(
            &texture(260, 200, 20 + s),
            &images.join(format!("p{s}.png")),
        );
    }
    let opts = cache::PrepareOptions {
        images: images.clone(),
        out: dir.join("cache"),
        pairs_per_image: 2,
        size: (160, 120),
        sift: clustergnn::features::sift::SiftOptions {
            max_keypoints: 48,
            ..Default::default()
        },
        ranges: Default::default(),
        seed: 1,
        val_every: 3,
    };
    assert_eq!(cache::prepare(&opts, |_, _| {}).unwrap(), (3, 0));
    assert_eq!(
        cache::prepare(&opts, |_, _| {}).unwrap(),
        (0, 3),
        "prepare resumes"
    );
    // ... but never over a cache of other settings or photos: its pairs would be mixed in.
    let refused = |o: &cache::PrepareOptions, needle: &str| {
        let e = cache::prepare(o, |_, _| {})
            .expect_err("refused")
            .to_string();
        assert!(e.contains(needle), "{e}");
    };
    refused(
        &cache::PrepareOptions {
            seed: 2,
            ..opts.clone()
        },
        "differing: seed",
    );
    let mut fewer = opts.sift.clone();
    fewer.max_keypoints = 47;
    refused(
        &cache::PrepareOptions {
            sift: fewer,
            ..opts.clone()
        },
        "differing: options",
    );
    let photo = images.join("p1.png");
    let kept = std::fs::read(&photo).unwrap();
    common::images::save_png(&texture(260, 200, 99), &photo);
    refused(&opts, "differing: photos");
    std::fs::write(&photo, kept).unwrap();
    // A folder with other files and no record is not taken for a cache.
    let other = cache::PrepareOptions {
        out: images.clone(),
        ..opts.clone()
    };
    refused(&other, "has no prepare.json");
    // The hidden temporary file of an interrupted shard write is not a shard.
    let shard = std::fs::read_dir(dir.join("cache/train"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    std::fs::copy(&shard, dir.join("cache/train/.00009.safetensors.tmp4242")).unwrap();
    let train = cache::load_split(&dir.join("cache"), "train").unwrap();
    let val = cache::load_split(&dir.join("cache"), "val").unwrap();
    assert_eq!((train.len(), val.len()), (4, 2));
    let mut model = tiny_config();
    model.descriptor_dim = 128;
    let config = |steps| trainer::TrainConfig {
        model: model.clone(),
        steps,
        batch: 2,
        lr: 1e-3,
        lr_decay: 0.5,
        lr_decay_steps: 10,
        ema_beta: 0.99,
        seed: 3,
        val_every: 2,
        checkpoint_seconds: 0.0,
        max_keypoints: 50,
    };
    let a = trainer::train(config(4), &train, &val, &dir.join("a"), false, |_, _, _| {}).unwrap();
    trainer::train(config(2), &train, &val, &dir.join("b"), false, |_, _, _| {}).unwrap();
    // A folder that holds a run is refused without --resume (its work is kept), and --resume
    // of a folder without a checkpoint is an error.
    let before = std::fs::read(dir.join("b/checkpoint.safetensors")).unwrap();
    let e = trainer::train(config(4), &train, &val, &dir.join("b"), false, |_, _, _| {})
        .err()
        .unwrap();
    assert!(e.to_string().contains("already holds a run"), "{e}");
    assert_eq!(
        std::fs::read(dir.join("b/checkpoint.safetensors")).unwrap(),
        before
    );
    assert!(
        trainer::train(
            config(4),
            &train,
            &val,
            &dir.join("none"),
            true,
            |_, _, _| {}
        )
        .is_err()
    );
    let b = trainer::train(config(4), &train, &val, &dir.join("b"), true, |_, _, _| {}).unwrap();
    // A run killed before its first checkpoint (a log, a dead process's partial checkpoint,
    // no checkpoint) is neither stuck nor half-resumed: --resume runs it again from step 0.
    let killed = dir.join("killed");
    std::fs::create_dir_all(&killed).unwrap();
    std::fs::copy(dir.join("b/log.csv"), killed.join("log.csv")).unwrap();
    std::fs::write(
        killed.join(".checkpoint.safetensors.tmp4000000000"),
        b"partial",
    )
    .unwrap();
    let e = trainer::train(config(4), &train, &val, &killed, false, |_, _, _| {})
        .err()
        .unwrap();
    assert!(
        e.to_string()
            .contains("killed before its first checkpoint starts again"),
        "{e}"
    );
    let c = trainer::train(config(4), &train, &val, &killed, true, |_, _, _| {}).unwrap();
    if std::path::Path::new("/proc/self").exists() {
        let left: Vec<_> = std::fs::read_dir(&killed)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }
    let ta = a.params.tensors();
    for other in [&b, &c] {
        for ((na, x), (nb, y)) in ta.iter().zip(&other.params.tensors()) {
            assert_eq!(na, nb);
            assert_eq!(
                x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                "{na}"
            );
        }
    }
    let rows = |p: &std::path::Path| std::fs::read_to_string(p).unwrap().lines().count();
    assert_eq!(rows(&dir.join("b/log.csv")), rows(&killed.join("log.csv")));
    // Training moved the weights, and the log has one row per step with validation rows.
    let fresh = trainer::Trainer::new(config(4)).unwrap();
    assert_ne!(
        fresh
            .params
            .get("final_proj.weight")
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        a.params
            .get("final_proj.weight")
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    );
    let log = std::fs::read_to_string(dir.join("b/log.csv")).unwrap();
    assert_eq!(log.lines().count(), 5, "{log}");
    assert!(
        log.lines()
            .nth(2)
            .unwrap()
            .split(',')
            .nth(3)
            .is_some_and(|v| !v.is_empty())
    );
    assert!(clustergnn::ClusterGnn::from_file(dir.join("a/model.safetensors")).is_ok());
    let png = image::open(dir.join("b/curves.png")).unwrap();
    assert_eq!((png.width(), png.height()), (1200, 450));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn batches_are_a_seeded_function_of_the_step() {
    use clustergnn::train::trainer::batch_indices;
    let a: Vec<usize> = (0..5).flat_map(|s| batch_indices(7, 3, 9, s)).collect();
    // Every epoch of 7 is a permutation.
    let mut first: Vec<usize> = a[..7].to_vec();
    first.sort();
    assert_eq!(first, (0..7).collect::<Vec<_>>());
    assert_eq!(batch_indices(7, 3, 9, 4), a[12..15].to_vec());
    assert_ne!(batch_indices(7, 3, 10, 0), batch_indices(7, 3, 9, 0));
}

/// A new training run starts as the identity on the descriptors: its matches are the mutual
/// nearest neighbours of the input descriptors.
#[test]
fn training_starts_from_the_descriptors() {
    use clustergnn::train::trainer::{TrainConfig, Trainer};
    let mut model = tiny_config();
    model.dim = model.descriptor_dim;
    let t = Trainer::new(TrainConfig {
        model,
        steps: 1,
        batch: 1,
        lr: 1e-4,
        lr_decay: 1.0,
        lr_decay_steps: 1,
        ema_beta: 0.99,
        seed: 5,
        val_every: 0,
        checkpoint_seconds: 1e9,
        max_keypoints: 0,
    })
    .unwrap();
    let f0 = random_features(40, 16, 1);
    let f1 = random_features(30, 16, 2);
    let dev = Device::Cpu;
    let (d0, _) = t
        .net
        .descriptors(
            &f0.to_tensors(&dev).unwrap(),
            &f1.to_tensors(&dev).unwrap(),
            None,
        )
        .unwrap();
    let input = Tensor::from_slice(&f0.descriptors, (40, 16), &dev).unwrap();
    let diff = (d0 - input).unwrap().abs().unwrap().max_all().unwrap();
    assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
    let mut m = t.matcher().unwrap();
    m.set_threshold(0.0);
    let learned = m.match_features(&f0, &f1).unwrap();
    let nn = clustergnn::matchers::nn::mutual_nn(&f0, &f1, None).unwrap();
    assert_eq!(learned.matches0, nn.matches0);
}
