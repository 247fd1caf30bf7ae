//! The nearest-neighbour baseline on the real development set. Needs `../shared/data/dev`
//! (present in CI); skips with a message when it is absent.

use std::path::PathBuf;

use clustergnn::eval::{self, EvalOptions, PairMatcher};
use clustergnn::features::sift::SiftOptions;

#[test]
fn nn_baseline_on_the_dev_homography_set_is_near_the_opencv_reference() {
    let pairs =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/dev/homography/pairs.txt");
    if !pairs.exists() {
        eprintln!("skipped: {} is absent", pairs.display());
        return;
    }
    let out = std::env::temp_dir().join(format!("cgnn-dev-h-{}", std::process::id()));
    let opts = EvalOptions {
        pairs_file: pairs,
        out: out.clone(),
        sift: SiftOptions::default(),
        matcher_name: "nn".into(),
        force: true,
    };
    let s = eval::run(&opts, &PairMatcher::Nn { ratio: Some(0.8) }, |_, _| {}).unwrap();
    assert_eq!(s.pairs, 11);
    // OpenCV SIFT + mutual NN + ratio 0.8: accuracy at 3 px 27.3 %, AUC at 10 px 32.6 %.
    let acc3 = s.accuracy.iter().find(|(t, _)| *t == 3.0).unwrap().1;
    let auc10 = s.auc.iter().find(|(t, _)| *t == 10.0).unwrap().1;
    assert!(acc3 >= 0.18, "accuracy at 3 px {acc3}");
    assert!(auc10 >= 0.25, "AUC at 10 px {auc10}");
    assert!(s.mean_matches > 150.0, "{} matches", s.mean_matches);
    std::fs::remove_dir_all(&out).ok();
}

/// The shipped model on the real pose set (needs `../shared/data/dev`; skips otherwise): its pose
/// AUC at 10 degrees is above both nearest-neighbour baselines' (24.6 and 31.1 % measured, 37.4 %
/// for the model; see models/MODEL.md).
#[test]
fn shipped_model_beats_nn_on_the_dev_pose_set() {
    let pairs = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/dev/pose/pairs.txt");
    if !pairs.exists() {
        eprintln!("skipped: {} is absent", pairs.display());
        return;
    }
    let out = std::env::temp_dir().join(format!("cgnn-dev-p-{}", std::process::id()));
    let opts = EvalOptions {
        pairs_file: pairs,
        out: out.clone(),
        sift: SiftOptions::default(),
        matcher_name: clustergnn::BUILTIN_MODEL.into(),
        force: true,
    };
    let matcher = PairMatcher::from_name(clustergnn::BUILTIN_MODEL, None).unwrap();
    let s = eval::run(&opts, &matcher, |_, _| {}).unwrap();
    assert_eq!(s.pairs, 11);
    let auc10 = s.auc.iter().find(|(t, _)| *t == 10.0).unwrap().1;
    assert!(auc10 >= 0.34, "pose AUC at 10 degrees {auc10}");
    std::fs::remove_dir_all(&out).ok();
}
