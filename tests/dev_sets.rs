//! The nearest-neighbour baseline and the shipped model on the real development sets. Needs
//! `../shared/data/dev` (present in CI); each test skips with a message when it is absent.

use std::path::PathBuf;

use clustergnn::Matcher;
use clustergnn::eval::{self, EvalOptions};
use clustergnn::features::sift::SiftOptions;
use clustergnn::matchers::{self, Nn};

const SEEDS: u64 = 3;

/// `eval::run` of `matcher` on `../shared/data/dev/<set>` and the mean of its AUCs over RANSAC
/// seeds 0..SEEDS (one seed's AUC on 11 pairs moves by several points); `None` (and a message)
/// when the set is absent.
fn run_dev(set: &str, name: &str, matcher: &dyn Matcher) -> Option<(eval::Summary, Vec<f64>)> {
    let pairs = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!("../shared/data/dev/{set}/pairs.txt"));
    if !pairs.exists() {
        eprintln!("skipped: {} is absent", pairs.display());
        return None;
    }
    let out = std::env::temp_dir().join(format!("cgnn-dev-{set}-{}", std::process::id()));
    let opts = EvalOptions {
        pairs_file: pairs,
        out: out.clone(),
        features: SiftOptions::default().into(),
        matcher_name: name.into(),
        force: true,
        estimator: Default::default(),
        turns: 1,
    };
    let s = eval::run(&opts, matcher, |_, _| {}).unwrap();
    let mut mean = vec![0.0; s.auc.len()];
    for seed in 0..SEEDS {
        let r = eval::score(&opts.pairs_file, &out, name, seed, opts.estimator).unwrap();
        for (m, (_, a)) in mean.iter_mut().zip(&r.auc) {
            *m += a / SEEDS as f64;
        }
    }
    std::fs::remove_dir_all(&out).ok();
    Some((s, mean))
}

#[test]
fn nn_baseline_on_the_dev_homography_set_is_near_the_opencv_reference() {
    let nn = Nn { ratio: Some(0.8) };
    let Some((s, _)) = run_dev("homography", "nn", &nn) else {
        return;
    };
    assert_eq!(s.pairs, 11);
    // OpenCV SIFT + mutual NN + ratio 0.8: accuracy at 3 px 27.3 %, AUC at 10 px 32.6 %.
    let acc3 = s.accuracy.iter().find(|(t, _)| *t == 3.0).unwrap().1;
    let auc10 = s.auc.iter().find(|(t, _)| *t == 10.0).unwrap().1;
    assert!(acc3 >= 0.18, "accuracy at 3 px {acc3}");
    assert!(auc10 >= 0.25, "AUC at 10 px {auc10}");
    assert!(s.mean_matches > 150.0, "{} matches", s.mean_matches);
}

/// The shipped model on the real pose set (needs `../shared/data/dev`; skips otherwise): its pose
/// AUC at 10 degrees, mean of 3 RANSAC seeds, is above the nearest neighbour's (mutual, ratio
/// 0.8) with the same features and estimator (see models/MODEL.md, "Estimators").
#[test]
fn shipped_model_beats_nn_on_the_dev_pose_set() {
    let name = clustergnn::BUILTIN_MODEL;
    let Some((s, model)) = run_dev(
        "pose",
        name,
        matchers::load(name, &Default::default()).unwrap().as_ref(),
    ) else {
        return;
    };
    assert_eq!(s.pairs, 11);
    let (_, nn) = run_dev("pose", "nn", &Nn { ratio: Some(0.8) }).unwrap();
    // AUC@5, AUC@10, AUC@20.
    assert!(
        model[1] > nn[1],
        "pose AUC at 10 degrees {} vs nn {}",
        model[1],
        nn[1]
    );
    assert!(model[1] >= 0.30, "pose AUC at 10 degrees {}", model[1]);
}
