//! The turn search (`clustergnn::turns`): image 1 tried at several in-plane turns.

use crate::common::TempDir;
use crate::common::images::{save_png, test_homography, texture, warp};
use clustergnn::Features;
use clustergnn::features::{Extractor, ExtractorSettings};
use clustergnn::geometry::{Mat3, apply_h, mat_mul};
use clustergnn::image::GrayImage;
use clustergnn::image::turn::Turn;
use clustergnn::matchers;
use clustergnn::turns::{Source, check_turns, match_turned};

fn aliked(max_keypoints: usize) -> Extractor {
    Extractor::named(
        "aliked",
        &ExtractorSettings {
            max_keypoints,
            ..Default::default()
        },
    )
    .unwrap()
}

/// The map of a turn as a homography.
fn turn_h(t: &Turn) -> Mat3 {
    let o = t.forward([0.0, 0.0]);
    let x = t.forward([1.0, 0.0]);
    let y = t.forward([0.0, 1.0]);
    let f = |v: f32| v as f64;
    [
        [f(x[0] - o[0]), f(y[0] - o[0]), f(o[0])],
        [f(x[1] - o[1]), f(y[1] - o[1]), f(o[1])],
        [0.0, 0.0, 1.0],
    ]
}

/// The turn search with image 1's turned copies extracted again.
fn search(
    e: &Extractor,
    matcher: &dyn clustergnn::Matcher,
    (f0, f1): (&Features, &Features),
    image1: &std::path::Path,
    turns: usize,
) -> clustergnn::turns::TurnedMatches {
    let source = Source::Extract {
        extractor: e,
        image1,
    };
    match_turned(matcher, f0, f1, source, turns, 0).unwrap()
}

/// The matches whose image-1 keypoint lies within 3 px of where `h` takes the image-0 one.
fn right(h: &Mat3, f0: &Features, f1: &Features, m: &clustergnn::Matches) -> usize {
    m.pairs()
        .iter()
        .filter(|&&(i, j, _)| {
            let k = f0.keypoints[i];
            let p = apply_h(h, [k[0] as f64, k[1] as f64]);
            let q = f1.keypoints[j];
            (p[0] - q[0] as f64).hypot(p[1] - q[1] as f64) < 3.0
        })
        .count()
}

/// A textured image, its warp by a known homography, and that warp turned by `q` quarter
/// turns, saved as PNGs; with the homography from image 0 to the turned image 1.
fn turned_pair(dir: &std::path::Path, q: u8) -> (std::path::PathBuf, std::path::PathBuf, Mat3) {
    let img0 = texture(480, 360, 5);
    let h = test_homography();
    let img1: GrayImage = warp(&img0, &h, 480, 360).quarter_turned(q);
    let (p0, p1) = (dir.join("0.png"), dir.join(format!("1-turn{q}.png")));
    save_png(&img0, &p0);
    save_png(&img1, &p1);
    let t = Turn::new(90.0 * q as f64, (480, 360));
    (p0, p1, mat_mul(&turn_h(&t), &h))
}

/// Described where they were found, unturned, keypoints keep the extractor's own descriptors;
/// described on the image turned by a quarter turn, they get the descriptors that the turned
/// copy's own extraction gives at the same places.
#[test]
fn turned_descriptors_are_the_turned_copy_s_at_the_same_keypoints() {
    let dir = TempDir::new("turn-describe");
    let e = aliked(400);
    let (_, p1, _) = turned_pair(&dir, 0);
    let f = e.extract_file(&p1).unwrap();
    let worst = |a: &[f32], b: &[f32]| {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    let same = e.describe_turned(&p1, &f, 0).unwrap();
    assert!(worst(&f.descriptors, &same) < 1e-4);
    for q in 1..4u8 {
        // The turned copy's features, their keypoints taken back to the upright image.
        let h = e
            .extract_file_at_turns(&p1, &[90.0 * q as f64])
            .unwrap()
            .remove(0);
        let t = Turn::new(90.0 * q as f64, f.image_size);
        assert_eq!(h.image_size, t.turned_size());
        let mut upright = h.clone();
        upright.keypoints = h.keypoints.iter().map(|&k| t.inverse(k)).collect();
        upright.image_size = f.image_size;
        let d = e.describe_turned(&p1, &upright, q).unwrap();
        let w = worst(&h.descriptors, &d);
        assert!(w < 2e-3, "turn {q}: descriptors differ by {w}");
        assert!(worst(&f.descriptors[..64], &d[..64]) > 1e-2 || h.len() != f.len());
    }
}

/// The search finds the turn that undoes a known one, and the matches it returns, in image 1's
/// upright pixels, follow the pair's homography composed with the turn.
#[test]
fn the_turn_search_finds_a_known_turn_and_keeps_original_pixels() {
    let dir = TempDir::new("turn-search");
    let e = aliked(512);
    let matcher = matchers::load("clustergnn-aliked", &Default::default()).unwrap();
    for q in [1u8, 2, 3] {
        let (p0, p1, h) = turned_pair(&dir, q);
        let f0 = e.extract_file(&p0).unwrap();
        let f1 = e.extract_file(&p1).unwrap();
        let upright_only = matcher.match_features(&f0, &f1).unwrap();
        let r = search(&e, matcher.as_ref(), (&f0, &f1), &p1, 4);
        let want = (360.0 - 90.0 * q as f64) % 360.0;
        assert_eq!(r.degrees, want, "turn {q}: trials {:?}", r.trials);
        // The keypoints of the turned copy, back in image 1's pixels.
        let g = r.features1.as_ref().expect("features of the turned copy");
        assert_eq!(g.image_size, f1.image_size);
        let (w, h1) = (g.image_size.0 as f32, g.image_size.1 as f32);
        assert!(
            g.keypoints
                .iter()
                .all(|k| k[0] > -1.0 && k[1] > -1.0 && k[0] < w && k[1] < h1)
        );
        let pairs = r.matches.pairs();
        let good = right(&h, &f0, g, &r.matches);
        assert!(
            pairs.len() > 100 && good * 10 >= pairs.len() * 9,
            "turn {q}: {good} of {} matches within 3 px (upright only: {})",
            pairs.len(),
            upright_only.len()
        );
        assert!(pairs.len() > 2 * upright_only.len());
        // Described again instead (index for index with image 1's own keypoints): the same
        // turn, more matches than upright only, and no features of its own.
        let describe = Source::Describe {
            extractor: &e,
            image1: &p1,
            cache: Some(&dir),
        };
        let d = match_turned(matcher.as_ref(), &f0, &f1, describe, 4, 0).unwrap();
        assert_eq!(
            d.degrees, want,
            "described, turn {q}: trials {:?}",
            d.trials
        );
        assert!(d.features1.is_none());
        let right = |m: &clustergnn::Matches| right(&h, &f0, &f1, m);
        // (Measured: 113 of 150, 37 of 65, 78 of 109 right; upright only, none right.)
        let (good, all) = (right(&d.matches), d.matches.len());
        assert!(
            good >= 30 && 2 * good > all && right(&upright_only) < 10,
            "described, turn {q}: {good} of {all} right; upright only {} of {}",
            right(&upright_only),
            upright_only.len()
        );
        // Its descriptors were kept, and a second search reads them back.
        let again = match_turned(matcher.as_ref(), &f0, &f1, describe, 4, 0).unwrap();
        assert_eq!(again.matches, d.matches);
    }
}

/// A pair turned by 180 degrees, searched, matches as the upright pair does: the same image 0
/// keypoints find the same places in image 1, turned.
#[test]
fn a_half_turned_pair_matches_as_the_upright_pair() {
    let dir = TempDir::new("turn-half");
    let e = aliked(512);
    let matcher = matchers::load("clustergnn-aliked", &Default::default()).unwrap();
    let (p0, p1, _) = turned_pair(&dir, 0);
    let (_, p1h, _) = turned_pair(&dir, 2);
    let f0 = e.extract_file(&p0).unwrap();
    let (f1, f1h) = (e.extract_file(&p1).unwrap(), e.extract_file(&p1h).unwrap());
    let upright = matcher.match_features(&f0, &f1).unwrap();
    let r = search(&e, matcher.as_ref(), (&f0, &f1h), &p1h, 4);
    assert_eq!(r.degrees, 180.0);
    // The turned copy is the upright image, pixel for pixel: the same matches, confidences
    // and keypoints, the keypoints in the half-turned file's pixels.
    let g = r.features1.expect("features of the turned copy");
    let t = Turn::new(180.0, f1h.image_size);
    assert_eq!(r.matches.pairs().len(), upright.len());
    for ((i, j, c), (ih, jh, ch)) in upright.pairs().into_iter().zip(r.matches.pairs()) {
        let (a, b) = (f1.keypoints[j], t.forward(g.keypoints[jh]));
        assert!(i == ih && (c - ch).abs() < 1e-5, "match {i}");
        assert!(
            (a[0] - b[0]).abs() < 1e-3 && (a[1] - b[1]).abs() < 1e-3,
            "{a:?} {b:?}"
        );
    }
}

/// Counts the turn search cannot run are refused with the reason; one turn is the matcher.
#[test]
fn turn_counts_are_checked_and_one_turn_is_plain_matching() {
    let e = aliked(256);
    for bad in [0, 37] {
        let err = check_turns(bad, &e, false).unwrap_err().to_string();
        assert!(err.contains("rotations must be in 1..=36"), "{err}");
    }
    // ALIKED is extracted again at any angle, but described again at quarter turns only.
    assert!(check_turns(8, &e, false).is_ok());
    for bad in [3, 8] {
        let err = check_turns(bad, &e, true).unwrap_err().to_string();
        assert!(err.contains("quarter turns (1, 2 or 4)"), "{err}");
    }
    let sift = Extractor::named("sift", &ExtractorSettings::default()).unwrap();
    assert!(check_turns(8, &sift, true).is_ok() && check_turns(37, &sift, false).is_err());
    let dir = TempDir::new("turn-one");
    let (p0, p1, _) = turned_pair(&dir, 1);
    let matcher = matchers::load("clustergnn-aliked", &Default::default()).unwrap();
    let (f0, f1) = (e.extract_file(&p0).unwrap(), e.extract_file(&p1).unwrap());
    let r = search(&e, matcher.as_ref(), (&f0, &f1), &p1, 1);
    assert_eq!(r.matches, matcher.match_features(&f0, &f1).unwrap());
    assert!(r.trials.is_empty() && r.degrees == 0.0);
    // An upright pair whose matches are confidently right: the search stops at the upright
    // turn, and its matches are plain matching's.
    let (p0, p1, _) = turned_pair(&dir, 0);
    let (f0, f1) = (e.extract_file(&p0).unwrap(), e.extract_file(&p1).unwrap());
    let r = search(&e, matcher.as_ref(), (&f0, &f1), &p1, 4);
    assert_eq!(r.matches, matcher.match_features(&f0, &f1).unwrap());
    assert!(r.degrees == 0.0 && r.features1.is_none());
    assert!(r.trials[0].inliers.unwrap() >= clustergnn::turns::CONFIDENT_INLIERS);
    assert!(
        r.trials[1..]
            .iter()
            .all(|t| t.matches.is_none() && t.votes.is_none())
    );
}

/// At an angle that is not a quarter turn, ALIKED is extracted again on the copy turned onto
/// its bounding box: a pair whose second image is turned by 135 degrees is found at the turn
/// that undoes it (225 of 8 turns), its matches follow the truth, and none of image 1's
/// keypoints lies outside the picture (the turned copy's black corners give none).
#[test]
fn three_eighths_of_a_turn_are_found_by_extracting_a_turned_copy() {
    use clustergnn::image::RgbImage;
    let dir = TempDir::new("turn-eighth");
    let img0 = texture(480, 360, 5);
    let h = test_homography();
    let img1 = warp(&img0, &h, 480, 360);
    let t = Turn::new(135.0, (480, 360));
    let rgb = RgbImage {
        width: 480,
        height: 360,
        data: [&img1.data[..], &img1.data[..], &img1.data[..]].concat(),
    };
    let turned = rgb.turned(&t);
    let (tw, th) = t.turned_size();
    let n = (tw * th) as usize;
    let gray = GrayImage {
        width: tw,
        height: th,
        data: turned.data[..n].to_vec(),
    };
    let (p0, p1) = (dir.join("0.png"), dir.join("1.png"));
    save_png(&img0, &p0);
    save_png(&gray, &p1);
    let e = aliked(512);
    let matcher = matchers::load("clustergnn-aliked", &Default::default()).unwrap();
    let f0 = e.extract_file(&p0).unwrap();
    let f1 = e.extract_file(&p1).unwrap();
    let r = search(&e, matcher.as_ref(), (&f0, &f1), &p1, 8);
    assert_eq!(r.degrees, 225.0, "trials {:?}", r.trials);
    let g = r.features1.expect("features of the turned copy");
    assert_eq!(g.image_size, (tw, th));
    // Every keypoint inside the picture (the file's pixels where image 1 was drawn).
    assert!(g.keypoints.iter().all(|&k| {
        let [x, y] = t.inverse(k);
        x > -1.0 && y > -1.0 && x < 480.0 && y < 360.0
    }));
    let truth = mat_mul(&turn_h(&t), &h);
    let good = right(&truth, &f0, &g, &r.matches);
    let upright = matcher.match_features(&f0, &f1).unwrap();
    assert!(
        good > 100 && good * 10 >= r.matches.len() * 8 && good > right(&truth, &f0, &f1, &upright),
        "{good} of {} right (upright only: {} of {})",
        r.matches.len(),
        right(&truth, &f0, &f1, &upright),
        upright.len()
    );
}
