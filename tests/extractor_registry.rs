//! Adding an extractor is one file plus one registry line: a tiny extractor (normalized patches
//! at the most textured pixel of each cell) written here, registered, then used by name like
//! the built-in ones: settings checked, its default matcher found, files extracted and cached,
//! matches that follow a known shift.

mod common;

use std::sync::Arc;

use clustergnn::features::registry::{self, ExtractorEntry};
use clustergnn::features::{ExtractFeatures, Extractor, ExtractorSettings};
use clustergnn::image::GrayImage;
use clustergnn::types::Features;
use clustergnn::{Result, matchers};

/// Keypoints: in each `CELL` x `CELL` cell, the pixel whose 3 x 3 neighbourhood varies most;
/// descriptors: the mean-free, L2-normalized 13 x 13 patch around it.
#[derive(Debug)]
struct Patches {
    max_keypoints: usize,
}

const CELL: u32 = 12;
const R: i64 = 6;

impl ExtractFeatures for Patches {
    fn name(&self) -> &'static str {
        "patches"
    }
    fn version(&self) -> &'static str {
        "1"
    }
    fn options(&self) -> serde_json::Value {
        serde_json::json!({ "max_keypoints": self.max_keypoints })
    }
    fn extract(&self, img: &GrayImage) -> Result<Features> {
        let (w, h) = (img.width as i64, img.height as i64);
        let px = |x: i64, y: i64| img.data[(y * w + x) as usize];
        let mut found: Vec<(f32, i64, i64)> = Vec::new();
        for cy in (R + 1..h - R - 1).step_by(CELL as usize) {
            for cx in (R + 1..w - R - 1).step_by(CELL as usize) {
                let mut best = (0f32, 0, 0);
                for y in cy..(cy + CELL as i64).min(h - R - 1) {
                    for x in cx..(cx + CELL as i64).min(w - R - 1) {
                        let v: Vec<f32> = (-1..=1)
                            .flat_map(|dy| (-1..=1).map(move |dx| (dx, dy)))
                            .map(|(dx, dy)| px(x + dx, y + dy))
                            .collect();
                        let m = v.iter().sum::<f32>() / 9.0;
                        let var = v.iter().map(|a| (a - m) * (a - m)).sum::<f32>();
                        if var > best.0 {
                            best = (var, x, y);
                        }
                    }
                }
                if best.0 > 1.0 {
                    found.push(best);
                }
            }
        }
        found.sort_by(|a, b| b.0.total_cmp(&a.0));
        found.truncate(self.max_keypoints);
        let dim = ((2 * R + 1) * (2 * R + 1)) as usize;
        let mut f = Features {
            keypoints: Vec::new(),
            scores: Vec::new(),
            descriptors: Vec::new(),
            descriptor_dim: dim,
            image_size: (img.width, img.height),
        };
        for (s, x, y) in found {
            let patch: Vec<f32> = (-R..=R)
                .flat_map(|dy| (-R..=R).map(move |dx| (dx, dy)))
                .map(|(dx, dy)| px(x + dx, y + dy))
                .collect();
            let m = patch.iter().sum::<f32>() / dim as f32;
            let n = patch.iter().map(|a| (a - m) * (a - m)).sum::<f32>().sqrt();
            f.keypoints.push([x as f32, y as f32]);
            f.scores.push(s);
            f.descriptors.extend(patch.iter().map(|a| (a - m) / n));
        }
        Ok(f)
    }
}

/// The one registry line.
static PATCHES: ExtractorEntry = ExtractorEntry {
    name: "patches",
    about: "normalized patches at each cell's most textured pixel (a test extractor)",
    kind: None,
    takes: &[],
    rotation_invariant: false,
    build: |s| {
        Ok(Extractor::Custom(Arc::new(Patches {
            max_keypoints: s.max_keypoints,
        })))
    },
};

fn registered() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| registry::register(&PATCHES).expect("the name is free"));
}

/// `img` moved by (dx, dy) whole pixels, edge pixels repeated.
fn shifted(img: &GrayImage, dx: i64, dy: i64) -> GrayImage {
    let (w, h) = (img.width as i64, img.height as i64);
    let data = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w - dx).clamp(0, w - 1), (i / w - dy).clamp(0, h - 1));
            img.data[(y * w + x) as usize]
        })
        .collect();
    GrayImage {
        width: img.width,
        height: img.height,
        data,
    }
}

#[test]
fn a_registered_extractor_is_used_by_name_like_the_built_in_ones() {
    registered();
    assert!(registry::names().contains(&"patches"));
    assert!(registry::names().contains(&"sift"));
    // A second extractor of that name, or of a built-in's, is refused.
    assert!(registry::register(&PATCHES).is_err());
    static SIFT_AGAIN: ExtractorEntry = ExtractorEntry {
        name: "sift",
        about: "",
        kind: None,
        takes: &[],
        rotation_invariant: false,
        build: |_| unreachable!(),
    };
    let e = registry::register(&SIFT_AGAIN).unwrap_err().to_string();
    assert!(e.contains("`sift` is already registered"), "{e}");

    // Settings are checked against what it takes, before it is built.
    let s = ExtractorSettings {
        max_keypoints: 300,
        ..ExtractorSettings::default()
    };
    let rooted = ExtractorSettings {
        root_sift: true,
        ..s.clone()
    };
    let e = Extractor::named("patches", &rooted)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("RootSIFT is an option of SIFT, not patches"),
        "{e}"
    );
    let e = Extractor::named("patchez", &s).unwrap_err().to_string();
    assert!(
        e.contains("unknown features `patchez`") && e.contains("patches"),
        "{e}"
    );

    // No matcher was trained on its features: the default is one that takes any.
    assert_eq!(
        matchers::default_for_extractor("patches").unwrap().name,
        "nn"
    );
    assert_eq!(
        matchers::default_for_extractor("aliked-n32").unwrap().name,
        matchers::default_for(clustergnn::FeatureKind::Aliked).name
    );

    // Matches between a texture and its shifted copy follow the shift.
    let x = Extractor::named("patches", &s).unwrap();
    assert_eq!((x.name(), x.version(), x.kind()), ("patches", "1", None));
    // Whole gray levels, so that the PNG written below holds the same pixels.
    let mut img0 = common::images::texture(320, 240, 5);
    img0.data
        .iter_mut()
        .for_each(|v| *v = v.round().clamp(0.0, 255.0));
    let img1 = shifted(&img0, 7, 3);
    let (f0, f1) = (x.extract(&img0).unwrap(), x.extract(&img1).unwrap());
    assert!(f0.len() > 200 && f0.len() <= 300, "{}", f0.len());
    let nn = matchers::load(
        matchers::default_for_extractor("patches").unwrap().name,
        &Default::default(),
    )
    .unwrap();
    let m = nn.match_features(&f0, &f1).unwrap();
    // Mutual nearest neighbours of grid-bound keypoints: most, not all, repeat after a shift
    // (about 83 % here; the chance level is near 0).
    let pairs = m.pairs();
    let right = pairs
        .iter()
        .filter(|&&(i, j, _)| {
            let (a, b) = (f0.keypoints[i], f1.keypoints[j]);
            (b[0] - a[0] - 7.0).abs() < 1.5 && (b[1] - a[1] - 3.0).abs() < 1.5
        })
        .count();
    assert!(pairs.len() >= 100, "{} matches", pairs.len());
    assert!(
        right * 10 >= pairs.len() * 8,
        "{right} of {} follow the shift",
        pairs.len()
    );

    // From a file, through the cache: the same features, and the cache names the extractor.
    let dir = std::env::temp_dir().join(format!("cgnn-registry-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let png = dir.join("a.png");
    common::images::save_png(&img0, &png);
    let cache = dir.join("cache");
    let (g, fresh) = x.extract_file_cached_status(&png, Some(&cache)).unwrap();
    assert!(fresh);
    assert_eq!(g.keypoints, f0.keypoints);
    assert_eq!(g.descriptors, f0.descriptors);
    let (_, fresh) = x.extract_file_cached_status(&png, Some(&cache)).unwrap();
    assert!(!fresh, "the second extraction reads the cache");
    let files: Vec<String> = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        files.iter().any(|f| f.ends_with(".patches.safetensors")),
        "{files:?}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
