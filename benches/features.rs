//! Feature extraction per image size and thread count: SIFT on a procedural texture, and DISK
//! at 1024 px when its weights are fetched (`scripts/fetch-weights.sh`).
//! `cargo bench --bench features`
//!
//! OpenCV's and PyTorch's times on the same sizes: `scripts/sift_opencv.py`,
//! `scripts/disk_torch.py` (alternating with ours in one run).

use clustergnn::features::GrayImage;
use clustergnn::features::disk::{Disk, DiskOptions, RgbImage};
use clustergnn::features::sift::{self, SiftOptions};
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
        for (w, h) in [(640u32, 480u32), (1024, 768), (1600, 1200)] {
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

criterion_group!(benches, features);
criterion_main!(benches);
