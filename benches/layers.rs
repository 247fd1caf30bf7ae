//! One complete (self-attention) layer and one cluster layer, d = 256, 4 heads, forward; and
//! the complete layer's forward + backward (to its input and weights), as in training.
//! `cargo bench --bench layers`

use candle_core::{DType, Device, Tensor};
use clustergnn::model::AttentionKind;
use clustergnn::model::attention::{AttentionMode, AttentionalLayer};
use clustergnn::model::cluster::ClusterLayer;
use clustergnn::model::params::{Params, seeded_randn};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};

fn layers(c: &mut Criterion) {
    let dev = Device::Cpu;
    let (complete, _) =
        Params::init(0, false, &dev, |vb| AttentionalLayer::new(256, 4, vb)).unwrap();
    let (cluster, _) =
        Params::init(0, false, &dev, |vb| ClusterLayer::new(256, 4, 64, vb)).unwrap();
    let mut g = c.benchmark_group("layer");
    g.sample_size(10);
    for n in [1024usize, 2048, 4096] {
        let x = seeded_randn(1, 0.0, 1.0, (n, 256), DType::F32, &dev).unwrap();
        for kind in [AttentionKind::Plain, AttentionKind::Fused] {
            let mode = AttentionMode {
                query_chunks: 4,
                kind,
            };
            g.bench_with_input(
                BenchmarkId::new(format!("complete-{kind:?}"), n),
                &x,
                |b, x| b.iter(|| complete.forward(x, x, mode).unwrap()),
            );
            // The cluster layer sees both images: 2n tokens, 64 clusters.
            let x2 = Tensor::cat(&[&x, &x.neg().unwrap()], 0).unwrap();
            g.bench_with_input(
                BenchmarkId::new(format!("cluster64-{kind:?}"), 2 * n),
                &x2,
                |b, x2| b.iter(|| cluster.forward(x2, mode, None).unwrap()),
            );
        }
    }
    g.finish();
}

fn training(c: &mut Criterion) {
    let dev = Device::Cpu;
    let (layer, params) =
        Params::init(0, true, &dev, |vb| AttentionalLayer::new(256, 4, vb)).unwrap();
    let mut g = c.benchmark_group("layer-train");
    g.sample_size(10);
    for n in [1024usize, 2048] {
        let x = candle_core::Var::from_tensor(
            &seeded_randn(1, 0.0, 1.0, (n, 256), DType::F32, &dev).unwrap(),
        )
        .unwrap();
        for kind in [AttentionKind::Plain, AttentionKind::Fused] {
            let mode = AttentionMode {
                query_chunks: 1,
                kind,
            };
            g.bench_with_input(
                BenchmarkId::new(format!("complete-{kind:?}"), n),
                x.as_tensor(),
                |b, x| {
                    b.iter(|| {
                        let y = layer.forward(x, x, mode).unwrap();
                        y.sum_all().unwrap().backward().unwrap()
                    })
                },
            );
        }
    }
    std::hint::black_box(&params);
    g.finish();
}

criterion_group!(benches, layers, training);
criterion_main!(benches);
