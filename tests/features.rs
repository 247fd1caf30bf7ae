//! SIFT and feature files on procedural images.

mod common;

use clustergnn::features::{self, sift};
use clustergnn::geometry::apply_h;
use common::images::{save_png, test_homography, texture, warp};

#[test]
fn sift_keypoints_reproject_under_a_known_homography() {
    let img = texture(480, 360, 1);
    let h = test_homography();
    let warped = warp(&img, &h, 480, 360);
    let opts = sift::SiftOptions {
        max_keypoints: 500,
        ..Default::default()
    };
    let f0 = sift::extract(&img, &opts).unwrap();
    let f1 = sift::extract(&warped, &opts).unwrap();
    assert!(f0.len() > 100, "{} keypoints", f0.len());
    assert!(f0.len() <= 500);
    // Strongest first.
    assert!(f0.scores.windows(2).all(|w| w[0] >= w[1]));
    // Unit descriptors.
    let n: f32 = f0.descriptor(0).iter().map(|v| v * v).sum();
    assert!((n - 1.0).abs() < 1e-4);
    // Of the image-0 keypoints whose reprojection falls well inside image 1, most have an
    // image-1 keypoint within 2 px.
    let (mut inside, mut hit) = (0, 0);
    for k in &f0.keypoints {
        let q = apply_h(&h, [k[0] as f64, k[1] as f64]);
        if q[0] < 20.0 || q[1] < 20.0 || q[0] > 460.0 || q[1] > 340.0 {
            continue;
        }
        inside += 1;
        let near = f1
            .keypoints
            .iter()
            .any(|p| ((p[0] as f64 - q[0]).powi(2) + (p[1] as f64 - q[1]).powi(2)).sqrt() < 2.0);
        hit += near as usize;
    }
    assert!(inside > 50);
    assert!(
        hit as f64 / inside as f64 > 0.5,
        "{hit} of {inside} reproject within 2 px"
    );
}

#[test]
fn resized_detection_reports_original_pixels_and_rootsift_is_unit() {
    let img = texture(640, 480, 2);
    let full = sift::extract(
        &img,
        &sift::SiftOptions {
            max_keypoints: 300,
            ..Default::default()
        },
    )
    .unwrap();
    let half = sift::extract(
        &img,
        &sift::SiftOptions {
            max_keypoints: 300,
            resize: Some(320),
            root_sift: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(half.image_size, (640, 480));
    // Keypoints from the half-size image land near full-resolution keypoints.
    let near = half
        .keypoints
        .iter()
        .filter(|p| {
            full.keypoints
                .iter()
                .any(|q| (p[0] - q[0]).abs() < 3.0 && (p[1] - q[1]).abs() < 3.0)
        })
        .count();
    assert!(
        near as f64 > 0.4 * half.len() as f64,
        "{near} of {}",
        half.len()
    );
    assert!(
        half.keypoints
            .iter()
            .all(|k| k[0] >= -0.5 && k[0] < 640.0 && k[1] < 480.0)
    );
    let n: f32 = half.descriptor(0).iter().map(|v| v * v).sum();
    assert!((n - 1.0).abs() < 1e-4);
    assert!(half.descriptors.iter().all(|&v| v >= 0.0));
}

#[test]
fn feature_files_round_trip_and_bad_images_are_errors() {
    let dir = std::env::temp_dir().join(format!("cgnn-feat-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let img_path = dir.join("t.png");
    save_png(&texture(200, 150, 3), &img_path);
    let opts = sift::SiftOptions {
        max_keypoints: 100,
        ..Default::default()
    };
    let f = sift::extract_file(&img_path, &opts).unwrap();
    let fp = dir.join("t.features");
    features::save_features(&fp, &f, &opts.metadata()).unwrap();
    let (back, meta) = features::load_features(&fp).unwrap();
    assert_eq!(back, f);
    assert_eq!(meta["extractor"], "sift");
    let e = sift::extract_file(&dir.join("missing.png"), &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("does not exist"), "{e}");
    std::fs::write(dir.join("bad.png"), b"not an image").unwrap();
    let e = sift::extract_file(&dir.join("bad.png"), &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("cannot decode"), "{e}");
    std::fs::write(dir.join("bad.features"), b"junk").unwrap();
    assert!(features::load_features(&dir.join("bad.features")).is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The fixtures of `scripts/jpeg_fixtures.py`: JPEGs written by OpenCV in every sampling layout
/// (4:2:0, 4:2:2, 4:4:0, 4:4:4, 4:1:1, gray), with restart markers, optimized Huffman tables,
/// qualities 5 and 100, sizes down to 1 x 1, a file whose components are named R, G, B (no
/// color transform), and what OpenCV's `imread` (libjpeg-turbo 3.0.3)
/// decodes from each. Ours gives exactly those pixels, in color and in grayscale; a progressive
/// file (not decoded by ours) still reads, through the image crate, close to them.
#[test]
fn jpegs_decode_to_opencv_s_pixels_exactly() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/jpeg");
    let names = [
        "420",
        "422",
        "440",
        "444",
        "411",
        "420-restart",
        "420-optimized",
        "420-q100",
        "420-q5",
        "420-large",
        "422-4x3",
        "420-3x2",
        "420-1x1",
        "gray",
        "444-rgb",
        "420-progressive",
    ];
    for name in names {
        let path = dir.join(format!("{name}.jpg"));
        let rgb = clustergnn::image::load_rgb_with(&path, false).unwrap();
        let want = image::open(dir.join(format!("{name}.rgb.png")))
            .unwrap()
            .to_rgb8();
        assert_eq!((rgb.width, rgb.height), want.dimensions(), "{name}");
        let plane = (rgb.width * rgb.height) as usize;
        let (mut differ, mut worst) = (0, 0i32);
        for (i, p) in want.pixels().enumerate() {
            for c in 0..3 {
                let ours = (rgb.data[c * plane + i] * 255.0).round() as i32;
                let d = (ours - p.0[c] as i32).abs();
                differ += (d > 0) as usize;
                worst = worst.max(d);
            }
        }
        let gray = clustergnn::image::load_gray_with(&path, false).unwrap();
        let want_gray = image::open(dir.join(format!("{name}.gray.png")))
            .unwrap()
            .to_luma8();
        assert_eq!((gray.width, gray.height), want_gray.dimensions(), "{name}");
        let gray_differ = want_gray
            .pixels()
            .zip(&gray.data)
            .filter(|(p, v)| p.0[0] as f32 != **v)
            .count();
        if name == "420-progressive" {
            assert!(worst <= 8, "{name}: off by up to {worst}");
        } else {
            assert_eq!(
                (differ, gray_differ),
                (0, 0),
                "{name}: {differ} RGB values (worst by {worst}) and {gray_differ} gray values differ from OpenCV's"
            );
        }
    }
}

/// `extract_files` (the next image decoded while the network runs on the current one) gives
/// each image's `extract_file` features, in order, and the first image that fails is the error.
#[test]
fn extracting_several_files_at_once_equals_one_by_one() {
    use clustergnn::features::Extractor;
    use clustergnn::features::aliked::{Aliked, AlikedOptions, AlikedVariant};
    let dir = std::env::temp_dir().join(format!("cgnn-files-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let net = Aliked::pretrained(AlikedVariant::N16).unwrap();
    let opts = AlikedOptions {
        max_keypoints: 300,
        resize: Some(256),
        ..Default::default()
    };
    let e = Extractor::Aliked(std::sync::Arc::new(net), opts);
    let paths: Vec<_> = [(320, 240, 1), (200, 260, 2), (256, 256, 3)]
        .iter()
        .map(|&(w, h, seed)| {
            let p = dir.join(format!("{seed}.png"));
            save_png(&texture(w, h, seed), &p);
            p
        })
        .collect();
    let refs: Vec<&std::path::Path> = paths.iter().map(|p| p.as_path()).collect();
    let together = e.extract_files(&refs).unwrap();
    assert_eq!(together.len(), 3);
    for (f, p) in together.iter().zip(&refs) {
        assert!(f.len() > 20, "{} keypoints", f.len());
        assert_eq!(*f, e.extract_file(p).unwrap());
    }
    assert_ne!(together[0], together[1]);
    assert!(e.extract_files(&[]).unwrap().is_empty());
    // The first failure wins: a bad second image, then a missing first one before it.
    std::fs::write(dir.join("bad.png"), b"not an image").unwrap();
    let (bad, missing) = (dir.join("bad.png"), dir.join("missing.png"));
    let err = e
        .extract_files(&[refs[0], &bad, refs[2]])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("cannot decode") && err.contains("bad.png"),
        "{err}"
    );
    let err = e.extract_files(&[&missing, &bad]).unwrap_err().to_string();
    assert!(err.contains("missing.png"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
