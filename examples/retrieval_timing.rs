//! Times the exact retrieval search ([`clustergnn::collection::retrieval::top_k`]) on random
//! unit global descriptors of the shipped vocabularies' size (64 x 128 = 8,192 values), for the
//! README's extrapolation to large collections. Prints one JSON line per collection size:
//! images, seconds, seconds per image, and n^2 scaled to 10^5 images.
//!
//!     cargo run --release --example retrieval_timing -- [SIZES, default 1000,4000,10000] [K]

use std::time::Instant;

use clustergnn::collection::retrieval::top_k;
use rand::{Rng, SeedableRng};

fn main() -> clustergnn::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let sizes: Vec<usize> = args
        .first()
        .map_or("1000,4000,10000", String::as_str)
        .split(',')
        .filter_map(|s| s.parse().ok())
        .collect();
    let k = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(20);
    let dim = 64 * 128;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for n in sizes {
        let mut g: Vec<f32> = (0..n * dim).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        for row in g.chunks_exact_mut(dim) {
            let s = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            row.iter_mut().for_each(|v| *v /= s);
        }
        let t = Instant::now();
        let nb = top_k(&g, dim, k)?;
        let secs = t.elapsed().as_secs_f64();
        assert_eq!(nb.len(), n);
        println!(
            "{{\"images\": {n}, \"k\": {k}, \"seconds\": {secs:.3}, \"ms_per_image\": {:.3}, \"extrapolated_1e5_seconds\": {:.0}}}",
            1000.0 * secs / n as f64,
            secs * (1e5 / n as f64).powi(2)
        );
    }
    Ok(())
}
