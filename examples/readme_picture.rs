//! The README's picture: a procedural texture and its warp by a known homography, matched by
//! the default pipeline (ALIKED-N16 + clustergnn-aliked, both shipped), drawn coloured by
//! confidence. Nothing foreign is needed.
//!
//!     cargo run --release --example readme_picture -- docs/match.png

#[allow(dead_code)]
#[path = "../tests/common/images.rs"]
mod images;

use clustergnn::features::{Extractor, ExtractorSettings, registry};
use clustergnn::geometry::apply_h;
use clustergnn::{matchers, viz};

fn main() -> anyhow::Result<()> {
    let out = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "docs/match.png".into());
    let img0 = images::texture(640, 480, 11);
    let h = images::test_homography();
    let img1 = images::warp(&img0, &h, 640, 480);
    let extractor = Extractor::named(registry::DEFAULT, &ExtractorSettings::default())?;
    let (f0, f1) = (extractor.extract(&img0)?, extractor.extract(&img1)?);
    let kind = extractor.kind().expect("the default extractor has a kind");
    let (_, matcher) = matchers::load_for(None, kind, &Default::default())?;
    let m = matcher.match_features(&f0, &f1)?;
    let correct = m
        .pairs()
        .iter()
        .filter(|&&(i, j, _)| {
            let p = apply_h(&h, [f0.keypoints[i][0] as f64, f0.keypoints[i][1] as f64]);
            let q = f1.keypoints[j];
            (p[0] - q[0] as f64).hypot(p[1] - q[1] as f64) < 3.0
        })
        .count();
    viz::draw_matches(&img0, &img1, &f0, &f1, &m, std::path::Path::new(&out))?;
    println!(
        "{} / {} keypoints, {} matches, {correct} within 3 px of the true homography: {out}",
        f0.len(),
        f1.len(),
        m.len()
    );
    Ok(())
}
