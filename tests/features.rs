//! SIFT and feature files on procedural images.

use crate::common;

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

/// The sequential JPEG fixtures of `scripts/jpeg_fixtures.py` (every one ours decodes).
const SEQUENTIAL: [&str; 15] = [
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
];

/// The fixtures of `scripts/jpeg_fixtures.py`: JPEGs written by OpenCV in every sampling layout
/// (4:2:0, 4:2:2, 4:4:0, 4:4:4, 4:1:1, gray), with restart markers, optimized Huffman tables,
/// qualities 5 and 100, sizes down to 1 x 1, a file whose components are named R, G, B (no
/// color transform), and what OpenCV's `imread` (libjpeg-turbo 3.0.3)
/// decodes from each, and a progressive file. Ours gives exactly those pixels, in color and in
/// grayscale. (The corpora of tests/jpeg_corpus.rs cover every other coding.)
#[test]
fn jpegs_decode_to_opencv_s_pixels_exactly() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/jpeg");
    let names = SEQUENTIAL.iter().chain(&["420-progressive"]);
    for &name in names {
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
        assert_eq!(
            (differ, gray_differ),
            (0, 0),
            "{name}: {differ} RGB values (worst by {worst}) and {gray_differ} gray values differ from OpenCV's"
        );
    }
}

/// The reduced decodes of `scripts/jpeg_fixtures.py`: what OpenCV (libjpeg-turbo 3.0.3) decodes
/// with `IMREAD_REDUCED_COLOR_2/4/8` and `IMREAD_REDUCED_GRAYSCALE_2/4/8` from each sequential
/// fixture (every sampling layout, sizes down to 1 x 1). Ours gives exactly those pixels.
/// `arith-orientation6.jpg`: a 60 x 40 photo written by Pillow with EXIF orientation 6, made
/// arithmetic-coded by `jpegtran -arithmetic -copy all` (which the `image` crate cannot open, so
/// its orientation is read by our own EXIF reader). Applied, it is turned by a quarter, as
/// OpenCV's `imread` turns it.
#[test]
fn the_exif_orientation_of_an_arithmetic_coded_jpeg_is_applied() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/jpeg/arith-orientation6.jpg");
    let stored = clustergnn::image::load_gray_with(&path, false).unwrap();
    let turned = clustergnn::image::load_gray(&path).unwrap();
    assert_eq!((stored.width, stored.height), (60, 40));
    assert_eq!((turned.width, turned.height), (40, 60));
    // Orientation 6: turned 90 degrees clockwise, new (x, y) = stored (y, h - 1 - x).
    for y in 0..60 {
        for x in 0..40 {
            let want = stored.data[((39 - x) * 60 + y) as usize];
            assert_eq!(turned.data[(y * 40 + x) as usize], want, "({x}, {y})");
        }
    }
}

#[test]
fn scaled_decoding_gives_opencv_s_reduced_pixels_exactly() {
    use clustergnn::image::jpeg::{Output, decode_scaled};
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/jpeg");
    for name in SEQUENTIAL {
        let bytes = std::fs::read(dir.join(format!("{name}.jpg"))).unwrap();
        for d in [2, 4, 8] {
            for (output, want) in [(Output::Native, "rgb"), (Output::Gray, "gray")] {
                let ours = decode_scaled(&bytes, output, u64::MAX, d).unwrap();
                let png = image::open(dir.join(format!("{name}.{want}{d}.png"))).unwrap();
                let (want_data, dims) = match (want, ours.channels) {
                    ("gray", _) | (_, 1) => {
                        (png.to_luma8().into_raw(), png.to_luma8().dimensions())
                    }
                    _ => (png.to_rgb8().into_raw(), png.to_rgb8().dimensions()),
                };
                assert_eq!((ours.width, ours.height), dims, "{name} 1/{d} {want}");
                let differ = ours
                    .data
                    .iter()
                    .zip(&want_data)
                    .filter(|(a, b)| a != b)
                    .count();
                assert_eq!(differ, 0, "{name} 1/{d} {want}: {differ} values differ");
            }
        }
    }
    let bytes = std::fs::read(dir.join("420.jpg")).unwrap();
    assert!(decode_scaled(&bytes, Output::Native, u64::MAX, 3).is_err());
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

/// `reduced_decode`: a large JPEG decoded at 1/2 (its 1/4 would be under the 512 px working
/// size) gives ALIKED keypoints in the full image's pixels, where the exact decode puts them;
/// a PNG (not reduced) gives the exact decode's features; SIFT refuses the option.
#[test]
fn reduced_jpeg_decoding_keeps_keypoints_in_the_full_image_s_pixels() {
    use clustergnn::features::aliked::{Aliked, AlikedOptions, AlikedVariant};
    use clustergnn::features::{Extractor, ExtractorSettings};
    let dir = std::env::temp_dir().join(format!("cgnn-reduced-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let img = texture(1280, 960, 7);
    let jpeg = dir.join("big.jpg");
    let rgb = image::RgbImage::from_fn(img.width, img.height, |x, y| {
        image::Rgb([img.data[(y * img.width + x) as usize] as u8; 3])
    });
    image::DynamicImage::ImageRgb8(rgb).save(&jpeg).unwrap();
    let png = dir.join("big.png");
    save_png(&img, &png);
    let net = std::sync::Arc::new(Aliked::pretrained(AlikedVariant::N16).unwrap());
    let opts = |reduced_decode| AlikedOptions {
        max_keypoints: 400,
        resize: Some(512),
        reduced_decode,
        ..Default::default()
    };
    let exact = Extractor::Aliked(net.clone(), opts(false));
    let reduced = Extractor::Aliked(net, opts(true));
    let (a, b) = (
        exact.extract_file(&jpeg).unwrap(),
        reduced.extract_file(&jpeg).unwrap(),
    );
    assert_eq!((a.image_size, b.image_size), ((1280, 960), (1280, 960)));
    assert!(
        a.len() > 100 && b.len() > 100,
        "{} and {}",
        a.len(),
        b.len()
    );
    assert_ne!(
        a.keypoints, b.keypoints,
        "the reduced decode has other pixels"
    );
    // Each reduced keypoint's nearest exact one (working pixels are 2.5 full pixels).
    let mut d: Vec<f32> = b
        .keypoints
        .iter()
        .map(|p| {
            a.keypoints
                .iter()
                .map(|q| (p[0] - q[0]).hypot(p[1] - q[1]))
                .fold(f32::INFINITY, f32::min)
        })
        .collect();
    d.sort_by(f32::total_cmp);
    let (median, mean_dx) = (
        d[d.len() / 2],
        b.keypoints.iter().map(|p| p[0]).sum::<f32>() / b.len() as f32
            - a.keypoints.iter().map(|p| p[0]).sum::<f32>() / a.len() as f32,
    );
    assert!(median < 1.0, "median distance {median} px");
    assert!(
        d[d.len() * 3 / 4] < 2.5,
        "upper quartile {} px",
        d[d.len() * 3 / 4]
    );
    assert!(
        mean_dx.abs() < 3.0,
        "keypoints shifted by {mean_dx} px on average"
    );
    assert_eq!(
        reduced.extract_file(&png).unwrap(),
        exact.extract_file(&png).unwrap()
    );
    // A quarter turn by EXIF: the full size's sides swap with the image's.
    let turned = dir.join("turned.jpg");
    std::fs::write(
        &turned,
        common::images::jpeg_with_orientation(1280, 960, 6, true),
    )
    .unwrap();
    let (a, b) = (
        exact.extract_file(&turned).unwrap(),
        reduced.extract_file(&turned).unwrap(),
    );
    assert_eq!((a.image_size, b.image_size), ((960, 1280), (960, 1280)));
    assert!(
        b.keypoints
            .iter()
            .all(|p| p[0] > -1.0 && p[0] < 960.0 && p[1] > -1.0 && p[1] < 1280.0)
    );
    let e = Extractor::named(
        "sift",
        &ExtractorSettings {
            reduced_decode: true,
            ..Default::default()
        },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("option of DISK and ALIKED"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
