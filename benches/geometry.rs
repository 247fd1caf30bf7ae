//! The minimal solvers of the robust estimators: our 5-point essential-matrix solver against
//! kornia-3d's on the same random five correspondences (alternating in one run).
//! `cargo bench --bench geometry`

use clustergnn::geometry::five_point::essential_5pt;
use criterion::{Criterion, criterion_group, criterion_main};
use kornia_algebra::Vec2F64;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Five normalized points in each image.
type Sample = ([[f64; 2]; 5], [[f64; 2]; 5]);

/// 64 random samples of five normalized correspondences (random, as most RANSAC samples are).
fn samples() -> Vec<Sample> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    (0..64)
        .map(|_| {
            let mut p =
                || std::array::from_fn(|_| [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)]);
            (p(), p())
        })
        .collect()
}

fn five_point(c: &mut Criterion) {
    let s = samples();
    let mut g = c.benchmark_group("essential_5pt");
    g.bench_function("ours", |b| {
        b.iter(|| {
            s.iter()
                .map(|(a, b)| essential_5pt(a, b).len())
                .sum::<usize>()
        })
    });
    let k: Vec<([Vec2F64; 5], [Vec2F64; 5])> = s
        .iter()
        .map(|(a, b)| {
            (
                a.map(|p| Vec2F64::new(p[0], p[1])),
                b.map(|p| Vec2F64::new(p[0], p[1])),
            )
        })
        .collect();
    g.bench_function("kornia-3d", |b| {
        b.iter(|| {
            k.iter()
                .map(|(a, b)| kornia_3d::pose::essential_5pt(a, b).len())
                .sum::<usize>()
        })
    });
    g.finish();
}

criterion_group!(benches, five_point);
criterion_main!(benches);
