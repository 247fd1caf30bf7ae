//! Writes the first, valid inputs of each fuzz target (`fuzz/entries.rs`) into
//! `DIR/<target>/`: small files of every format the tool reads (the `.pth` seeds come from
//! torch, in `scripts/fuzz.sh`).
//!
//!     cargo run --release --example fuzz_seeds -- DIR

#[path = "../tests/common/mod.rs"]
mod common;

use std::path::Path;

fn write(dir: &Path, target: &str, name: &str, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir.join(target))?;
    std::fs::write(dir.join(target).join(name), bytes)?;
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let dir = std::path::PathBuf::from(std::env::args().nth(1).unwrap_or("fuzz-seeds".into()));
    let tmp = dir.join("tmp");
    std::fs::create_dir_all(&tmp)?;

    // Weights: a tiny ClusterGNN with every kind of block, in f16 and in f32.
    let mut config = common::tiny_config();
    config.encoder_channels = vec![4];
    config.dim = 8;
    config.heads = 2;
    let m = clustergnn::matchers::ClusterGnn::from_config(&config, 1)?;
    for (half, name) in [
        (true, "tiny-f16.safetensors"),
        (false, "tiny-f32.safetensors"),
    ] {
        m.save(tmp.join(name), half)?;
        write(&dir, "weights", name, &std::fs::read(tmp.join(name))?)?;
    }

    // Features: a few keypoints, as `extract` writes them.
    let f = common::random_features(6, 8, 2);
    let e: clustergnn::Extractor = clustergnn::SiftOptions::default().into();
    clustergnn::save_features(&tmp.join("f.safetensors"), &f, &e.metadata())?;
    write(
        &dir,
        "features",
        "six.safetensors",
        &std::fs::read(tmp.join("f.safetensors"))?,
    )?;

    // Images: gray and RGB PNG, JPEG, and the other formats the decoder takes.
    let img = common::images::texture(24, 16, 3);
    let gray = image::GrayImage::from_fn(24, 16, |x, y| {
        image::Luma([img.data[(y * 24 + x) as usize] as u8])
    });
    let rgb = image::RgbImage::from_fn(12, 8, |x, y| image::Rgb([x as u8 * 20, y as u8 * 30, 7]));
    for (name, format) in [
        ("gray.png", image::ImageFormat::Png),
        ("gray.jpg", image::ImageFormat::Jpeg),
        ("gray.bmp", image::ImageFormat::Bmp),
        ("gray.pgm", image::ImageFormat::Pnm),
        ("gray.tif", image::ImageFormat::Tiff),
    ] {
        gray.save_with_format(tmp.join(name), format)?;
        write(&dir, "image", name, &std::fs::read(tmp.join(name))?)?;
    }
    for (name, format) in [
        ("rgb.png", image::ImageFormat::Png),
        ("rgb.jpg", image::ImageFormat::Jpeg),
        ("rgb.webp", image::ImageFormat::WebP),
    ] {
        rgb.save_with_format(tmp.join(name), format)?;
        write(&dir, "image", name, &std::fs::read(tmp.join(name))?)?;
    }

    // Pair lists of both protocols and of `match-pairs`.
    write(
        &dir,
        "pairs",
        "homography.txt",
        b"# IMG0 IMG1 H\na.png b.png 1 0 5 0 1 -3 0 0 1\n",
    )?;
    let k = "500 0 320 0 500 240 0 0 1";
    let t = "1 0 0 0.1 0 1 0 0 0 0 1 0.2 0 0 0 1";
    write(
        &dir,
        "pairs",
        "pose.txt",
        format!("a.jpg b.jpg 0 0 {k} {k} {t}\n").as_bytes(),
    )?;
    write(
        &dir,
        "pairs",
        "collection.txt",
        b"a.png b.png\nb.png c/d.jpg\n",
    )?;

    // Results: `eval`'s per-pair file and `match-pairs`' match file.
    let r = clustergnn::eval::PairResult {
        keypoints0: vec![[1.0, 2.0], [3.5, 4.0]],
        keypoints1: vec![[2.0, 2.0], [4.0, 4.5], [9.0, 1.0]],
        matches: vec![[0, 1], [1, 2]],
        scores: vec![0.9, 0.4],
        turn_degrees: None,
    };
    write(&dir, "results", "eval.json", &serde_json::to_vec(&r)?)?;
    let pm = clustergnn::collection::PairMatches {
        image0: "a.png".into(),
        image1: "b.png".into(),
        matches: vec![[0, 3], [2, 1]],
        scores: vec![0.7, 0.2],
        made_from: Some(clustergnn::collection::MadeFrom {
            features0: "00000000000000aa".into(),
            features1: "00000000000000bb".into(),
            matcher: "nn ratio None".into(),
        }),
        turn_degrees: None,
    };
    write(&dir, "results", "pair.json", &serde_json::to_vec(&pm)?)?;
    std::fs::remove_dir_all(&tmp)?;
    println!("{}", dir.display());
    Ok(())
}
