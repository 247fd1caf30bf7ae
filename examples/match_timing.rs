//! Times one matcher on one pair of images, for comparisons with other callers of the same
//! library (scripts/bench_python.py: the Python package's overhead). Prints a JSON object with
//! the keypoint counts and the seconds of every `match_features` call.
//!
//!     cargo run --release --example match_timing -- IMG0 IMG1 [MATCHER] [REPEATS] [KEYPOINTS]

use std::path::Path;
use std::time::Instant;

use clustergnn::{Extractor, MatcherOptions, SiftOptions, matchers};

fn main() -> clustergnn::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        eprintln!("usage: match_timing IMG0 IMG1 [MATCHER] [REPEATS] [KEYPOINTS]");
        std::process::exit(2);
    }
    let name = args.get(2).map_or("clustergnn-sift", String::as_str);
    let parse =
        |i: usize, default: usize| args.get(i).and_then(|s| s.parse().ok()).unwrap_or(default);
    let (repeats, keypoints) = (parse(3, 5), parse(4, 2048));
    let sift = Extractor::Sift(SiftOptions {
        max_keypoints: keypoints,
        ..SiftOptions::default()
    });
    let f0 = sift.extract_file(Path::new(&args[0]))?;
    let f1 = sift.extract_file(Path::new(&args[1]))?;
    let m = matchers::load(name, &MatcherOptions::default())?;
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let t = Instant::now();
        let r = m.match_features(&f0, &f1)?;
        times.push(t.elapsed().as_secs_f64());
        std::hint::black_box(r);
    }
    println!(
        "{}",
        serde_json::json!({"n0": f0.len(), "n1": f1.len(), "matcher": name, "seconds": times})
    );
    Ok(())
}
