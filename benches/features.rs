//! Feature extraction per image size and thread count: SIFT on a procedural texture, and DISK
//! at 1024 px when its weights are fetched (`scripts/fetch-weights.sh`); JPEG decoding, ours
//! (libjpeg-turbo's pixels) against the `image` crate's, alternating in one run.
//! `cargo bench --bench features`
//!
//! OpenCV's and PyTorch's times on the same sizes: `scripts/sift_opencv.py`,
//! `scripts/disk_torch.py` (alternating with ours in one run).

use clustergnn::features::disk::{Disk, DiskOptions};
use clustergnn::features::sift::{self, SiftOptions};
use clustergnn::image::GrayImage;
use clustergnn::image::RgbImage;
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};

/// Smooth gradients with sharp-edged blobs, values 0..255 (deterministic).
fn texture(w: u32, h: u32) -> GrayImage {
    let data = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let blobs = ((x / 23.0).sin() * (y / 17.0).cos() * 3.0).floor() * 30.0;
            (110.0 + 40.0 * (x / 61.0 + y / 97.0).sin() + blobs).clamp(0.0, 255.0)
        })
        .collect();
    GrayImage {
        width: w,
        height: h,
        data,
    }
}

fn features(c: &mut Criterion) {
    let mut g = c.benchmark_group("features");
    g.sample_size(10);
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        for (w, h) in [(640u32, 480u32), (1024, 768), (1600, 1200), (3200, 2400)] {
            let img = texture(w, h);
            let opts = SiftOptions::default();
            g.bench_with_input(
                BenchmarkId::new(format!("sift-{threads}t"), format!("{w}x{h}")),
                &img,
                |b, img| b.iter(|| pool.install(|| sift::extract(img, &opts).unwrap())),
            );
        }
        if let Ok(net) = Disk::pretrained() {
            let img = RgbImage::from_gray(&texture(1024, 768));
            let opts = DiskOptions::default();
            g.bench_with_input(
                BenchmarkId::new(format!("disk-{threads}t"), "1024x768"),
                &img,
                |b, img| b.iter(|| pool.install(|| net.extract(img, &opts).unwrap())),
            );
        } else {
            eprintln!("DISK SKIPPED: no weights (scripts/fetch-weights.sh)");
        }
    }
    g.finish();
}

/// Decoding a 4:2:0 JPEG of the texture (in color) at a ScanNet frame's and a 8 Mpx photo's size.
fn jpeg(c: &mut Criterion) {
    let mut g = c.benchmark_group("jpeg");
    g.sample_size(10);
    let dir = std::env::temp_dir().join(format!("clustergnn-bench-jpeg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (w, h) in [(1296u32, 968u32), (3264, 2448)] {
        let t = texture(w, h);
        let rgb = image::RgbImage::from_fn(w, h, |x, y| {
            let v = t.data[(y * w + x) as usize] as u8;
            image::Rgb([v, v.wrapping_mul(3), 255 - v])
        });
        let path = dir.join(format!("{w}x{h}.jpg"));
        rgb.save(&path).unwrap();
        for name in ["ours", "image-crate"] {
            g.bench_with_input(BenchmarkId::new(name, format!("{w}x{h}")), &path, |b, p| {
                b.iter(|| match name {
                    "ours" => clustergnn::image::decode(p, false).unwrap(),
                    _ => image::open(p).unwrap(),
                })
            });
        }
    }
    g.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, features, jpeg);
criterion_main!(benches);
