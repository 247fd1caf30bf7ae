//! Timing and peak-memory measurement of the matcher's forward pass (`clustergnn bench`).
//!
//! Each (preset, keypoints) case runs in a fresh child process so that allocations of one case
//! do not inflate the next one's peak. Inside the child, [`run_case`] builds the model and the
//! inputs, resets the kernel's peak-RSS counter (`/proc/self/clear_refs`), runs a warm-up and the
//! timed repeats, and reports `peak_mb` = peak RSS during the forwards minus the RSS before them.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::matchers::ClusterGnn;
use crate::model::cluster;
use crate::model::{HeadKind, ModelConfig};
use crate::types::Features;

/// One measured case.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct BenchRow {
    pub preset: String,
    pub keypoints: usize,
    pub median_ms: f64,
    pub peak_mb: f64,
    /// Head used (the preset's own unless overridden).
    pub head: String,
    /// Query chunks of the complete layers.
    pub query_chunks: usize,
    /// Attention implementation (plain or fused).
    #[serde(default)]
    pub attention: String,
    /// Timed repeats behind the median.
    pub repeats: usize,
    /// Worker threads.
    pub threads: usize,
}

/// What to measure in one child process (`bench` hands it to `clustergnn dev bench-one` as
/// JSON).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct BenchCase {
    pub preset: String,
    pub keypoints: usize,
    pub head: Option<HeadKind>,
    pub query_chunks: Option<usize>,
    pub attention: Option<crate::model::AttentionKind>,
    /// Timed repeats (at most).
    pub repeats: usize,
    /// Stop repeating once this much time was spent in timed runs (at least one run is made).
    pub max_seconds: f64,
    pub seed: u64,
    /// Fit the cluster centers to the inputs by k-means before timing (see
    /// [`ClusterGnn::fit_cluster_centers`]); without it, random centers give degenerate clusters.
    pub fit_centers: bool,
}

/// Random but realistic features: keypoints uniform in a 1024 x 768 image, scores in [0, 1],
/// unit descriptors; seeded.
pub fn random_features(n: usize, dim: usize, seed: u64) -> Features {
    let (w, h) = (1024u32, 768u32);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let keypoints = (0..n)
        .map(|_| [rng.gen_range(0.0..w as f32), rng.gen_range(0.0..h as f32)])
        .collect();
    let scores = (0..n).map(|_| rng.gen_range(0.0..1.0)).collect();
    let mut descriptors = Vec::with_capacity(n * dim);
    for _ in 0..n {
        let v: Vec<f32> = (0..dim).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        descriptors.extend(v.iter().map(|x| x / norm));
    }
    Features {
        keypoints,
        scores,
        descriptors,
        descriptor_dim: dim,
        image_size: (w, h),
    }
}

/// Resident set size and its peak, in KiB, from `/proc/self/status` (Linux; zeros elsewhere).
pub fn rss_kib() -> (u64, u64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |key: &str| {
        status
            .lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// Resets the peak-RSS counter so that VmHWM restarts from the current RSS.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Number of threads candle's CPU kernels use.
pub fn threads() -> usize {
    candle_core::utils::get_num_threads()
}

/// Measures one case in this process (call it in a fresh process for a clean peak).
pub fn run_case(case: &BenchCase) -> Result<BenchRow> {
    let mut config = ModelConfig::preset(&case.preset)?;
    if let Some(h) = case.head {
        config.head = h;
    }
    if let Some(c) = case.query_chunks {
        config.query_chunks = c;
    }
    if let Some(a) = case.attention {
        config.attention = a;
    }
    let mut matcher = ClusterGnn::from_config(&config, case.seed)?;
    let f0 = random_features(case.keypoints, config.descriptor_dim, case.seed + 1);
    let f1 = random_features(case.keypoints, config.descriptor_dim, case.seed + 2);
    if case.fit_centers {
        matcher.fit_cluster_centers(&f0, &f1, 5, case.seed)?;
    }
    crate::alloc::release_free_memory();
    let (rss_before, _) = rss_kib();
    reset_peak_rss();
    matcher.match_features(&f0, &f1)?; // warm-up
    let mut times = Vec::new();
    let started = Instant::now();
    while times.len() < case.repeats.max(1)
        && (times.is_empty() || started.elapsed().as_secs_f64() < case.max_seconds)
    {
        let t = Instant::now();
        matcher.match_features(&f0, &f1)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (_, peak) = rss_kib();
    Ok(BenchRow {
        preset: case.preset.clone(),
        keypoints: case.keypoints,
        median_ms: median(&mut times),
        peak_mb: peak.saturating_sub(rss_before) as f64 / 1024.0,
        head: head_name(config.head),
        query_chunks: config.query_chunks,
        attention: format!("{:?}", config.attention).to_lowercase(),
        repeats: times.len(),
        threads: threads(),
    })
}

/// Short name of a head, as the CLI spells it.
pub fn head_name(h: HeadKind) -> String {
    match h {
        HeadKind::DualSoftmax => "dual-softmax".into(),
        HeadKind::Sinkhorn { iterations } => format!("sinkhorn:{iterations}"),
    }
}

/// A (rows, cols) tensor of standard normal values drawn from a seeded generator.
fn seeded_normal(rows: usize, cols: usize, seed: u64) -> Result<candle_core::Tensor> {
    let (f32, cpu) = (candle_core::DType::F32, &candle_core::Device::Cpu);
    Ok(crate::model::params::seeded_randn(
        seed ^ 0x5eed,
        0.0,
        1.0,
        (rows, cols),
        f32,
        cpu,
    )?)
}

/// Times one cluster-attention layer's attention (q, k, v given) on `tokens` tokens with
/// `clusters` clusters, either balanced (round-robin assignment) or skewed: a fraction `skew`
/// of the queries and keys in cluster 0, the rest spread evenly. Returns the median in ms.
pub fn time_cluster_attention(
    tokens: usize,
    dim: usize,
    clusters: usize,
    skew: f64,
    repeats: usize,
    seed: u64,
    attention: crate::model::AttentionKind,
) -> Result<f64> {
    let mode = crate::model::attention::AttentionMode {
        query_chunks: 1,
        kind: attention,
    };
    let dev = candle_core::Device::Cpu;
    let (layer, _) = crate::model::params::Params::init(seed, false, &dev, |vb| {
        cluster::ClusterLayer::new(dim, 4, clusters, vb)
    })?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x = seeded_normal(tokens, dim, seed)?;
    let big = (skew * tokens as f64) as usize;
    let mut assignment: Vec<u32> = (0..tokens)
        .map(|i| {
            if skew == 0.0 {
                i % clusters
            } else if i < big || clusters == 1 {
                0
            } else {
                1 + i % (clusters - 1)
            }
        })
        .map(|c| c as u32)
        .collect();
    // Shuffle so that cluster membership is not contiguous in token order.
    for i in (1..tokens).rev() {
        assignment.swap(i, rng.gen_range(0..=i));
    }
    let attn = &layer.layer.attn;
    use candle_core::Module;
    let (q, k, v) = (
        attn.q.forward(&x)?,
        attn.k.forward(&x)?,
        attn.v.forward(&x)?,
    );
    let mut times = Vec::new();
    cluster::cluster_attention(attn, &q, &k, &v, &assignment, &assignment, clusters, mode)?;
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        cluster::cluster_attention(attn, &q, &k, &v, &assignment, &assignment, clusters, mode)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(&mut times))
}

/// Times one self-attention layer with its MLP (d = 256, 4 heads) on `tokens` tokens: forward,
/// or forward + backward to the input and the weights. Returns (median ms, peak MB) measured as
/// in [`run_case`].
pub fn time_layer(
    tokens: usize,
    attention: crate::model::AttentionKind,
    backward: bool,
    repeats: usize,
    seed: u64,
) -> Result<(f64, f64)> {
    use crate::model::attention::{AttentionMode, AttentionalLayer};
    let dev = candle_core::Device::Cpu;
    let (layer, params) = crate::model::params::Params::init(seed, backward, &dev, |vb| {
        AttentionalLayer::new(256, 4, vb)
    })?;
    let x = seeded_normal(tokens, 256, seed)?;
    let x = if backward {
        candle_core::Var::from_tensor(&x)?.as_tensor().clone()
    } else {
        x
    };
    let mode = AttentionMode {
        query_chunks: 1,
        kind: attention,
    };
    let run = || -> Result<()> {
        let y = layer.forward(&x, &x, mode)?;
        if backward {
            let g = y.sum_all()?.backward()?;
            std::hint::black_box(g.get(&x));
        }
        Ok(())
    };
    std::hint::black_box(&params);
    crate::alloc::release_free_memory();
    let (rss_before, _) = rss_kib();
    reset_peak_rss();
    run()?;
    let mut times = Vec::new();
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        run()?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (_, peak) = rss_kib();
    Ok((
        median(&mut times),
        peak.saturating_sub(rss_before) as f64 / 1024.0,
    ))
}

/// Median wall time (ms) of LightGlue on the `keypoints` strongest features of each image, and
/// the peak memory it added (MB): one warm-up, then `repeats` runs. Also returns the number of
/// matches and of layers run.
pub fn time_lightglue(
    net: &crate::model::lightglue::LightGlue,
    f0: &Features,
    f1: &Features,
    keypoints: usize,
    repeats: usize,
) -> Result<(f64, f64, usize, usize)> {
    let (a, b) = (f0.strongest(keypoints), f1.strongest(keypoints));
    crate::alloc::release_free_memory();
    let (rss_before, _) = rss_kib();
    reset_peak_rss();
    let (m, layers) = net.run(&a, &b)?;
    let mut times = Vec::new();
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        std::hint::black_box(net.run(&a, &b)?);
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (_, peak) = rss_kib();
    Ok((
        median(&mut times),
        peak.saturating_sub(rss_before) as f64 / 1024.0,
        m.len(),
        layers,
    ))
}
