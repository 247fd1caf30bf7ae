//! Our SIFT against OpenCV 4's (`cv2.SIFT`, opencv-python-headless 4.10) on a procedural
//! image: the fixture was written by `scripts/sift_agreement.py` from the PNG that
//! `examples/fixture_images.rs` writes, which this test makes again in code.

use crate::common;

use base64::Engine;
use clustergnn::features::sift::{self, DESCR_LEN, SiftParams};
use clustergnn::image::load_gray;
use common::images;
use serde_json::Value;

struct Reference {
    keypoints: Vec<[f64; 6]>,
    descriptors: Vec<u8>,
    counts_at: Vec<(usize, usize)>,
}

fn reference() -> Reference {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/sift/pair0_1.opencv.json"
    );
    let j: Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let keypoints = j["keypoints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| {
            let v: Vec<f64> = k
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            [v[0], v[1], v[2], v[3], v[4], v[5]]
        })
        .collect();
    let descriptors = base64::engine::general_purpose::STANDARD
        .decode(j["descriptors"].as_str().unwrap())
        .unwrap();
    let counts_at = j["counts_at_nfeatures"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(n, c)| (n.parse().unwrap(), c.as_u64().unwrap() as usize))
        .collect();
    Reference {
        keypoints,
        descriptors,
        counts_at,
    }
}

/// The fixture's image, through a PNG as the script read it.
fn image() -> clustergnn::GrayImage {
    // Each test its own folder (removed after): the tests run in parallel in one process.
    let tag = format!("sift-{:?}", std::thread::current().id()).replace(['(', ')'], "");
    let dir = common::TempDir::new(&tag);
    let p = dir.join("fixture.png");
    images::save_png(&images::fixture_pairs()[0].1, &p);
    load_gray(&p).unwrap()
}

fn angle_diff(a: f64, b: f64) -> f64 {
    ((a - b + 180.0).rem_euclid(360.0) - 180.0).abs()
}

#[test]
fn sift_agrees_with_opencv_on_a_procedural_image() {
    let r = reference();
    let ours = sift::detect_and_compute(&image(), &SiftParams::default()).unwrap();
    let n = r.keypoints.len();
    assert!(n > 300, "the fixture has {n} keypoints");
    let count_diff = (ours.keypoints.len() as f64 - n as f64).abs() / n as f64;
    assert!(
        count_diff <= 0.02,
        "{} keypoints, OpenCV {n}",
        ours.keypoints.len()
    );
    let (mut found, mut close) = (0, 0);
    for (i, k) in r.keypoints.iter().enumerate() {
        let best = ours
            .keypoints
            .iter()
            .enumerate()
            .filter(|(_, o)| angle_diff(o.angle as f64, k[3]) <= 2.0)
            .map(|(j, o)| (j, (o.x as f64 - k[0]).hypot(o.y as f64 - k[1])))
            .filter(|&(_, d)| d <= 0.5)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        let Some((j, _)) = best else { continue };
        found += 1;
        let a = &r.descriptors[i * DESCR_LEN..(i + 1) * DESCR_LEN];
        let b = &ours.descriptors[j * DESCR_LEN..(j + 1) * DESCR_LEN];
        let dot: f64 = a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum();
        let na: f64 = a.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
        let nb: f64 = b.iter().map(|&y| (y as f64).powi(2)).sum::<f64>().sqrt();
        if dot / (na * nb).max(1e-12) > 0.99 {
            close += 1;
        }
        // Scale and response are OpenCV's too.
        let o = &ours.keypoints[j];
        assert!(
            (o.size as f64 - k[2]).abs() < 0.01 * k[2],
            "size {} vs {}",
            o.size,
            k[2]
        );
        assert!(
            (o.response as f64 - k[4]).abs() < 1e-3,
            "response {} vs {}",
            o.response,
            k[4]
        );
        // The packed octave: octave and layer equal, the sub-layer (its bits 16..) within 1.
        let (a, b) = (o.octave as i64, k[5] as i64);
        assert_eq!(a & 0xffff, b & 0xffff, "octave and layer");
        assert!(
            ((a >> 16) - (b >> 16)).abs() <= 1,
            "sub-layer {} vs {}",
            a >> 16,
            b >> 16
        );
    }
    assert!(
        found as f64 >= 0.95 * n as f64,
        "{found} of {n} OpenCV keypoints found"
    );
    assert!(
        close as f64 >= 0.99 * found as f64,
        "{close} of {found} descriptors close"
    );
}

#[test]
fn the_keypoint_budget_is_opencv_s_cut_strongest_first() {
    let r = reference();
    let img = image();
    let all = sift::detect_and_compute(&img, &SiftParams::default()).unwrap();
    for (budget, opencv_count) in r.counts_at {
        let cut = sift::detect_and_compute(
            &img,
            &SiftParams {
                n_features: budget,
                ..Default::default()
            },
        )
        .unwrap();
        // OpenCV keeps every keypoint tied with the last one kept (two orientations of one
        // extremum share its response), so the count can exceed the budget, as OpenCV's.
        assert_eq!(cut.keypoints.len(), opencv_count, "budget {budget}");
        assert!(cut.keypoints.len() >= budget);
        let resp: Vec<f32> = cut.keypoints.iter().map(|k| k.response).collect();
        assert!(resp.windows(2).all(|w| w[0] >= w[1]), "strongest first");
        // The cut is a prefix of the full list, descriptors included.
        assert_eq!(&cut.keypoints[..], &all.keypoints[..cut.keypoints.len()]);
        assert_eq!(
            &cut.descriptors[..],
            &all.descriptors[..cut.descriptors.len()]
        );
    }
}

#[test]
fn bad_parameters_and_images_are_errors() {
    let img = image();
    for p in [
        SiftParams {
            layers: 0,
            ..Default::default()
        },
        SiftParams {
            sigma: f64::NAN,
            ..Default::default()
        },
        SiftParams {
            edge_threshold: -1.0,
            ..Default::default()
        },
    ] {
        assert!(sift::detect_and_compute(&img, &p).is_err(), "{p:?}");
    }
    let empty = clustergnn::GrayImage {
        width: 0,
        height: 0,
        data: vec![],
    };
    assert!(sift::detect_and_compute(&empty, &SiftParams::default()).is_err());
    let short = clustergnn::GrayImage {
        width: 10,
        height: 10,
        data: vec![0.0; 50],
    };
    assert!(sift::detect_and_compute(&short, &SiftParams::default()).is_err());
    // Tiny and flat images give no keypoints, not a panic.
    for (w, h) in [(1, 1), (3, 40), (17, 9)] {
        let tiny = clustergnn::GrayImage {
            width: w,
            height: h,
            data: (0..w * h).map(|i| (i * 37 % 255) as f32).collect(),
        };
        sift::detect_and_compute(&tiny, &SiftParams::default()).unwrap();
    }
    let flat = clustergnn::GrayImage {
        width: 64,
        height: 64,
        data: vec![128.0; 64 * 64],
    };
    assert!(
        sift::detect_and_compute(&flat, &SiftParams::default())
            .unwrap()
            .keypoints
            .is_empty()
    );
}

#[test]
fn the_contrast_threshold_counts_as_opencv_s() {
    let j: Value = serde_json::from_slice(
        &std::fs::read(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/sift/pair0_1.opencv.json"
        ))
        .unwrap(),
    )
    .unwrap();
    let img = image();
    let mut counts = vec![];
    for (t, c) in j["counts_at_contrast_threshold"].as_object().unwrap() {
        let t: f64 = t.parse().unwrap();
        let opencv = c.as_u64().unwrap() as f64;
        let p = SiftParams {
            contrast_threshold: t,
            ..Default::default()
        };
        let ours = sift::detect_and_compute(&img, &p).unwrap().keypoints.len();
        assert!(
            (ours as f64 - opencv).abs() <= 0.02 * opencv,
            "threshold {t}: {ours} keypoints, OpenCV {opencv}"
        );
        // The extractor's option reaches the detector.
        let opts = sift::SiftOptions {
            max_keypoints: 0,
            contrast_threshold: t,
            ..Default::default()
        };
        assert_eq!(sift::extract(&img, &opts).unwrap().len(), ours);
        counts.push((t, ours));
    }
    counts.sort_by(|a, b| a.0.total_cmp(&b.0));
    assert_eq!(counts.len(), 2);
    let default = sift::detect_and_compute(&img, &SiftParams::default())
        .unwrap()
        .keypoints
        .len();
    assert!(
        counts[0].1 > default && default > counts[1].1,
        "{counts:?} vs {default}"
    );
}

#[test]
fn only_a_non_default_contrast_threshold_is_recorded() {
    use clustergnn::features::{Extractor, ExtractorSettings};
    let default = sift::SiftOptions::default().metadata();
    assert!(!default["options"].contains("contrast"), "{default:?}");
    let low = sift::SiftOptions {
        contrast_threshold: 0.02,
        ..Default::default()
    };
    let m = low.metadata();
    let back: sift::SiftOptions = serde_json::from_str(&m["options"]).unwrap();
    assert_eq!(back, low);
    // A record written before the option existed reads as the default.
    let old: sift::SiftOptions = serde_json::from_str(&default["options"]).unwrap();
    assert_eq!(old.contrast_threshold, sift::DEFAULT_CONTRAST_THRESHOLD);
    let named = |name: &str, t: f64| {
        Extractor::named(
            name,
            &ExtractorSettings {
                contrast_threshold: Some(t),
                ..Default::default()
            },
        )
    };
    match named("sift", 0.02).unwrap() {
        Extractor::Sift(o) => assert_eq!(o.contrast_threshold, 0.02),
        other => panic!("{other:?}"),
    }
    for t in [0.0, -0.01, 1.5, f64::NAN, f64::INFINITY] {
        let e = named("sift", t).unwrap_err().to_string();
        assert!(e.contains("contrast threshold"), "{t}: {e}");
    }
    let e = named("disk", 0.02).unwrap_err().to_string();
    assert!(e.contains("option of SIFT"), "{e}");
}
