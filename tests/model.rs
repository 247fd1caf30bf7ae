//! Reference checks of the matcher network.

use crate::common;

use candle_core::{DType, Device, Tensor, Var};
use clustergnn::model::AttentionKind;
use clustergnn::model::attention::{AttentionMode, attend_chunked};
use clustergnn::model::cluster::{self, ClusterLayer};
use clustergnn::model::ops::max_abs_diff;
use clustergnn::model::params::{Params, seeded_randn};
use clustergnn::model::{FeatureTensors, MatcherNet};
use clustergnn::{ClusterGnn, Error, Features};
use common::{random_features, tiny_config};

fn max_rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    let zero = a.zeros_like().unwrap();
    let scale = max_abs_diff(a, &zero).unwrap().max(1e-6);
    max_abs_diff(a, b).unwrap() / scale
}

fn cluster_layer(dim: usize, heads: usize, clusters: usize, seed: u64) -> ClusterLayer {
    Params::init(seed, false, &Device::Cpu, |vb| {
        ClusterLayer::new(dim, heads, clusters, vb)
    })
    .unwrap()
    .0
}

#[test]
fn one_cluster_equals_complete_attention_over_the_union() {
    let dev = Device::Cpu;
    let layer = cluster_layer(32, 4, 1, 3);
    // Union of 23 + 14 tokens of two images.
    let x = seeded_randn(1, 0.0, 1.0, (37, 32), DType::F32, &dev).unwrap();
    for kind in [AttentionKind::Plain, AttentionKind::Fused] {
        let mode = AttentionMode {
            query_chunks: 1,
            kind,
        };
        let clustered = layer.forward(&x, mode, None).unwrap();
        let complete = layer
            .layer
            .forward(&x, &x, AttentionMode::plain(1))
            .unwrap();
        let d = max_rel_diff(&clustered, &complete);
        assert!(d < 1e-4, "{kind:?}: relative difference {d}");
    }
}

#[test]
fn query_chunks_do_not_change_attention() {
    let dev = Device::Cpu;
    let q = seeded_randn(2, 0.0, 1.0, (4, 61, 8), DType::F32, &dev).unwrap();
    let k = seeded_randn(3, 0.0, 1.0, (4, 29, 8), DType::F32, &dev).unwrap();
    let v = seeded_randn(4, 0.0, 1.0, (4, 29, 8), DType::F32, &dev).unwrap();
    let one = attend_chunked(&q, &k, &v, 1).unwrap();
    for chunks in [2, 4, 7, 61, 100] {
        assert!(max_rel_diff(&one, &attend_chunked(&q, &k, &v, chunks).unwrap()) < 1e-6);
    }
}

/// Dense masked reference of cluster attention: softmax over the keys of the query's cluster,
/// zero when that cluster has no key.
fn masked_reference(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    qa: &[u32],
    ka: &[u32],
    heads: usize,
) -> Tensor {
    let (n, d) = q.dims2().unwrap();
    let dh = d / heads;
    let q = q.to_vec2::<f32>().unwrap();
    let k = k.to_vec2::<f32>().unwrap();
    let v = v.to_vec2::<f32>().unwrap();
    let mut out = vec![0f32; n * d];
    for h in 0..heads {
        for i in 0..n {
            let keys: Vec<usize> = (0..n).filter(|&j| ka[j] == qa[i]).collect();
            if keys.is_empty() {
                continue;
            }
            let s: Vec<f32> = keys
                .iter()
                .map(|&j| {
                    (0..dh)
                        .map(|c| q[i][h * dh + c] * k[j][h * dh + c])
                        .sum::<f32>()
                        / (dh as f32).sqrt()
                })
                .collect();
            let mx = s.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let e: Vec<f32> = s.iter().map(|x| (x - mx).exp()).collect();
            let z: f32 = e.iter().sum();
            for (w, &j) in e.iter().zip(&keys) {
                for c in 0..dh {
                    out[i * d + h * dh + c] += w / z * v[j][h * dh + c];
                }
            }
        }
    }
    Tensor::from_vec(out, (n, d), &Device::Cpu).unwrap()
}

#[test]
fn cluster_attention_matches_masked_dense_reference() {
    let dev = Device::Cpu;
    let layer = cluster_layer(16, 2, 5, 1);
    let n = 40;
    let q = seeded_randn(5, 0.0, 1.0, (n, 16), DType::F32, &dev).unwrap();
    let k = seeded_randn(6, 0.0, 1.0, (n, 16), DType::F32, &dev).unwrap();
    let v = seeded_randn(7, 0.0, 1.0, (n, 16), DType::F32, &dev).unwrap();
    // Cluster 0: queries and keys; 1: queries only (zero message); 2: keys only; 3: empty;
    // 4: queries and keys.
    let qa: Vec<u32> = (0..n).map(|i| [0, 1, 4][i % 3]).collect();
    let ka: Vec<u32> = (0..n).map(|i| [0, 2, 4, 4][i % 4]).collect();
    let want = masked_reference(&q, &k, &v, &qa, &ka, 2);
    let plain = AttentionMode::plain(1);
    let fused = AttentionMode {
        query_chunks: 1,
        kind: AttentionKind::Fused,
    };
    let via_kernel =
        cluster::cluster_attention(&layer.layer.attn, &q, &k, &v, &qa, &ka, 5, fused).unwrap();
    assert!(max_rel_diff(&via_kernel, &want) < 1e-5);
    let got =
        cluster::cluster_attention(&layer.layer.attn, &q, &k, &v, &qa, &ka, 5, plain).unwrap();
    assert!(max_rel_diff(&got, &want) < 1e-5);
    let rows = got.to_vec2::<f32>().unwrap();
    for (i, r) in rows.iter().enumerate() {
        if qa[i] == 1 {
            assert!(
                r.iter().all(|&x| x == 0.0),
                "query {i} in a keyless cluster"
            );
        } else {
            assert!(r.iter().any(|&x| x != 0.0));
        }
    }
    // Every token in one cluster is complete attention.
    let all = vec![2u32; n];
    let got =
        cluster::cluster_attention(&layer.layer.attn, &q, &k, &v, &all, &all, 5, plain).unwrap();
    assert!(max_rel_diff(&got, &masked_reference(&q, &k, &v, &all, &all, 2)) < 1e-5);
}

#[test]
fn assignment_is_by_cosine() {
    let dev = Device::Cpu;
    let centers = Tensor::new(&[[1f32, 0.], [0., 1.], [-1., -1.]], &dev).unwrap();
    // Far-away points with the same direction go to the same center as near ones.
    let x = Tensor::new(&[[10f32, 1.], [0.1, 0.01], [0.2, 3.], [-5., -4.]], &dev).unwrap();
    assert_eq!(cluster::assign(&x, &centers).unwrap(), vec![0, 0, 1, 2]);
}

fn net_and_params(seed: u64, trainable: bool, dtype: DType) -> (MatcherNet, Params) {
    let cfg = tiny_config();
    Params::init_dtype(seed, trainable, dtype, &Device::Cpu, |vb| {
        MatcherNet::new(&cfg, vb)
    })
    .unwrap()
}

fn tensors(f: &Features, dtype: DType) -> FeatureTensors {
    let t = f.to_tensors(&Device::Cpu).unwrap();
    FeatureTensors {
        keypoints: t.keypoints.to_dtype(dtype).unwrap(),
        scores: t.scores.to_dtype(dtype).unwrap(),
        descriptors: t.descriptors.to_dtype(dtype).unwrap(),
        image_size: t.image_size,
    }
}

#[test]
fn permuting_keypoints_permutes_the_assignment() {
    let (net, _) = net_and_params(5, false, DType::F32);
    let f0 = random_features(30, 16, 1);
    let f1 = random_features(25, 16, 2);
    let perm: Vec<usize> = (0..30).map(|i| (i * 7 + 3) % 30).collect();
    let mut g0 = f0.clone();
    g0.keypoints = perm.iter().map(|&p| f0.keypoints[p]).collect();
    g0.scores = perm.iter().map(|&p| f0.scores[p]).collect();
    g0.descriptors = perm
        .iter()
        .flat_map(|&p| f0.descriptor(p).to_vec())
        .collect();
    let a = net
        .forward(&tensors(&f0, DType::F32), &tensors(&f1, DType::F32), false)
        .unwrap();
    let b = net
        .forward(&tensors(&g0, DType::F32), &tensors(&f1, DType::F32), false)
        .unwrap();
    let a = a.log_assignment.to_vec2::<f32>().unwrap();
    let b = b.log_assignment.to_vec2::<f32>().unwrap();
    for (i, &p) in perm.iter().enumerate() {
        for j in 0..=25 {
            assert!((b[i][j] - a[p][j]).abs() < 1e-4, "row {i} col {j}");
        }
    }
    // The dustbin row is unchanged.
    for j in 0..=25 {
        assert!((b[30][j] - a[30][j]).abs() < 1e-4);
    }
}

#[test]
fn safetensors_round_trip_gives_identical_outputs() {
    let m = ClusterGnn::from_config(&tiny_config(), 11).unwrap();
    let dir = tempdir("roundtrip");
    let path = dir.join("m.safetensors");
    m.save(&path, false).unwrap();
    let back = ClusterGnn::from_file(&path).unwrap();
    assert_eq!(back.config(), m.config());
    let f0 = random_features(20, 16, 3);
    let f1 = random_features(18, 16, 4);
    let t0 = f0.to_tensors(&Device::Cpu).unwrap();
    let t1 = f1.to_tensors(&Device::Cpu).unwrap();
    let a = m.net().forward(&t0, &t1, false).unwrap().log_assignment;
    let b = back.net().forward(&t0, &t1, false).unwrap().log_assignment;
    assert_eq!(a.to_vec2::<f32>().unwrap(), b.to_vec2::<f32>().unwrap());
    assert_eq!(
        m.match_features(&f0, &f1).unwrap(),
        back.match_features(&f0, &f1).unwrap()
    );
    // Half precision loads and stays close.
    m.save(dir.join("h.safetensors"), true).unwrap();
    let half = ClusterGnn::from_file(dir.join("h.safetensors")).unwrap();
    let c = half.net().forward(&t0, &t1, false).unwrap().log_assignment;
    assert!(max_rel_diff(&a, &c) < 2e-2);
    assert!(
        std::fs::metadata(dir.join("h.safetensors")).unwrap().len()
            < std::fs::metadata(&path).unwrap().len()
    );
}

fn tempdir(tag: &str) -> common::TempDir {
    common::TempDir::new(&format!("test-{tag}"))
}

#[test]
fn corrupt_or_mismatched_weights_are_clear_errors() {
    let dir = tempdir("corrupt");
    let bad = dir.join("bad.safetensors");
    std::fs::write(&bad, b"this is not a weights file").unwrap();
    let e = ClusterGnn::from_file(&bad).err().unwrap();
    assert!(matches!(e, Error::Weights { .. }), "{e}");
    assert!(ClusterGnn::from_file(dir.join("missing.safetensors")).is_err());

    // A tensor whose shape does not fit the configuration is named.
    let m = ClusterGnn::from_config(&tiny_config(), 1).unwrap();
    let mut ts = m.params().tensors();
    let victim = ts
        .iter()
        .position(|(n, _)| n == "final_proj.weight")
        .unwrap();
    ts[victim].1 = Tensor::zeros((3, 3), DType::F32, &Device::Cpu).unwrap();
    let p = dir.join("shape.safetensors");
    clustergnn::model::params::save_safetensors(&p, m.config(), &ts, DType::F32).unwrap();
    let msg = ClusterGnn::from_file(&p).err().unwrap().to_string();
    assert!(
        msg.contains("final_proj.weight") && msg.contains("shape"),
        "{msg}"
    );

    // A missing tensor is named too.
    ts.remove(victim);
    clustergnn::model::params::save_safetensors(&p, m.config(), &ts, DType::F32).unwrap();
    let msg = ClusterGnn::from_file(&p).err().unwrap().to_string();
    assert!(
        msg.contains("final_proj.weight") && msg.contains("missing"),
        "{msg}"
    );

    // A file of a bigger model does not load as a smaller one's tensors.
    let other = ClusterGnn::from_preset("superglue-small", 0).unwrap();
    let p2 = dir.join("mix.safetensors");
    clustergnn::model::params::save_safetensors(
        &p2,
        m.config(),
        &other.params().tensors(),
        DType::F32,
    )
    .unwrap();
    assert!(ClusterGnn::from_file(&p2).is_err());
}

#[test]
fn edge_cases_of_keypoint_counts() {
    let m = ClusterGnn::from_config(&tiny_config(), 2).unwrap();
    let empty = random_features(0, 16, 0);
    let some = random_features(12, 16, 1);
    let r = m.match_features(&empty, &some).unwrap();
    assert!(r.is_empty());
    assert_eq!(r.matches1.len(), 12);
    assert!(m.match_features(&some, &empty).unwrap().is_empty());
    let one = random_features(1, 16, 2);
    let r = m.match_features(&one, &one).unwrap();
    assert_eq!(r.matches0.len(), 1);
    let r = m.match_features(&one, &some).unwrap();
    assert_eq!(r.matches1.len(), 12);
}

#[test]
fn bad_descriptors_are_clear_errors() {
    let m = ClusterGnn::from_config(&tiny_config(), 2).unwrap();
    let good = random_features(10, 16, 1);
    let mut nan = good.clone();
    nan.descriptors[37] = f32::NAN;
    let msg = m.match_features(&nan, &good).err().unwrap().to_string();
    assert!(
        msg.contains("descriptor 2") && msg.contains("non-finite"),
        "{msg}"
    );
    let wrong = random_features(10, 32, 1);
    let msg = m.match_features(&good, &wrong).err().unwrap().to_string();
    assert!(msg.contains("size 32") && msg.contains("16"), "{msg}");
    let mut short = good.clone();
    short.descriptors.pop();
    assert!(m.match_features(&short, &good).is_err());
    let mut scores = good.clone();
    scores.scores.pop();
    assert!(m.match_features(&scores, &good).is_err());
}

#[test]
fn fused_and_plain_attention_give_the_same_model_output() {
    let mut cfg = tiny_config();
    cfg.attention = AttentionKind::Plain;
    let plain = ClusterGnn::from_config(&cfg, 3).unwrap();
    cfg.attention = AttentionKind::Fused;
    let fused = ClusterGnn::from_config(&cfg, 3).unwrap();
    let t0 = random_features(300, 16, 1)
        .to_tensors(&Device::Cpu)
        .unwrap();
    let t1 = random_features(280, 16, 2)
        .to_tensors(&Device::Cpu)
        .unwrap();
    let a = plain.net().forward(&t0, &t1, false).unwrap().log_assignment;
    let b = fused.net().forward(&t0, &t1, false).unwrap().log_assignment;
    let d = max_rel_diff(&a, &b);
    assert!(d < 1e-4, "{d}");
}

#[test]
fn outputs_are_deterministic() {
    let a = ClusterGnn::from_config(&tiny_config(), 7).unwrap();
    let b = ClusterGnn::from_config(&tiny_config(), 7).unwrap();
    let c = ClusterGnn::from_config(&tiny_config(), 8).unwrap();
    let f0 = random_features(20, 16, 3);
    let f1 = random_features(22, 16, 4);
    let t0 = f0.to_tensors(&Device::Cpu).unwrap();
    let t1 = f1.to_tensors(&Device::Cpu).unwrap();
    let run = |m: &ClusterGnn| {
        let out = m.net().forward(&t0, &t1, false).unwrap();
        out.log_assignment.to_vec2::<f32>().unwrap()
    };
    let (la, lb, lc) = (run(&a), run(&b), run(&c));
    assert_eq!(la, lb);
    assert_ne!(la, lc);
}

/// Central finite differences against autograd, in f64, through the whole network (encoder,
/// complete layers, cluster layers, head), for both heads.
#[test]
fn gradients_match_finite_differences() {
    for head in [
        clustergnn::HeadKind::DualSoftmax,
        clustergnn::HeadKind::Sinkhorn { iterations: 5 },
    ] {
        let mut cfg = tiny_config();
        cfg.head = head;
        let (net, params) = Params::init_dtype(4, true, DType::F64, &Device::Cpu, |vb| {
            MatcherNet::new(&cfg, vb)
        })
        .unwrap();
        let f0 = tensors(&random_features(9, 16, 1), DType::F64);
        let f1 = tensors(&random_features(7, 16, 2), DType::F64);
        let w = seeded_randn(8, 0.0, 1.0, (10, 8), DType::F64, &Device::Cpu).unwrap();
        let loss = |net: &MatcherNet| -> Tensor {
            let out = net.forward(&f0, &f1, true).unwrap();
            let mut l = (out.log_assignment * &w).unwrap().sum_all().unwrap();
            for (t, layer) in out.traces.iter().zip(&net.cluster) {
                let c = cluster::clustering_loss(&t.queries, &layer.centers, &t.query_assignment)
                    .unwrap();
                l = (l + c).unwrap();
            }
            l
        };
        let grads = loss(&net).backward().unwrap();
        let vars = params.vars();
        let checked = [
            "kenc.layers.0.weight",
            "desc_proj.weight",
            "complete.0.attn.q.weight",
            "complete.1.mlp.layers.1.weight",
            "cluster.0.0.attn.k.weight",
            "cluster.1.0.mlp.norms.0.weight",
            "final_proj.bias",
            "bin_score",
        ];
        for name in checked {
            let var: &Var = &vars
                .iter()
                .find(|(n, _)| n == name)
                .unwrap_or_else(|| panic!("{name}"))
                .1;
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            let g: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
            let orig = var.as_tensor().copy().unwrap();
            let flat: Vec<f64> = orig.flatten_all().unwrap().to_vec1().unwrap();
            for &e in [0usize, flat.len() / 2, flat.len() - 1].iter() {
                let eps = 1e-6;
                let mut plus = flat.clone();
                plus[e] += eps;
                var.set(&Tensor::from_vec(plus, orig.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                let lp = loss(&net).to_scalar::<f64>().unwrap();
                let mut minus = flat.clone();
                minus[e] -= eps;
                var.set(&Tensor::from_vec(minus, orig.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                let lm = loss(&net).to_scalar::<f64>().unwrap();
                var.set(&orig).unwrap();
                let fd = (lp - lm) / (2.0 * eps);
                let tol = 1e-4 * (1.0 + fd.abs());
                assert!(
                    (fd - g[e]).abs() < tol,
                    "{head:?} {name}[{e}]: autograd {} vs finite difference {fd}",
                    g[e]
                );
            }
        }
    }
}

#[test]
fn kmeans_finds_separated_directions_and_is_seeded() {
    let dev = Device::Cpu;
    let dirs = [[1f32, 0., 0.], [0., 1., 0.], [0., 0., 1.]];
    let mut data = Vec::new();
    let mut truth = Vec::new();
    for i in 0..60 {
        let c = i % 3;
        let s = 1.0 + (i as f32) * 0.1;
        data.extend(
            dirs[c]
                .iter()
                .enumerate()
                .map(|(k, v)| s * (v + 0.05 * ((i * 7 + k) % 5) as f32 / 5.0)),
        );
        truth.push(c);
    }
    let x = Tensor::from_vec(data, (60, 3), &dev).unwrap();
    let c = cluster::kmeans_init(&x, 3, 10, 42).unwrap();
    let again = cluster::kmeans_init(&x, 3, 10, 42).unwrap();
    assert_eq!(c.to_vec2::<f32>().unwrap(), again.to_vec2::<f32>().unwrap());
    let a = cluster::assign(&x, &c).unwrap();
    // Pure clusters: every true group maps to one cluster, and the three are different.
    let mut map = [u32::MAX; 3];
    for (i, &t) in truth.iter().enumerate() {
        if map[t] == u32::MAX {
            map[t] = a[i];
        }
        assert_eq!(map[t], a[i]);
    }
    assert!(map[0] != map[1] && map[1] != map[2] && map[0] != map[2]);
}

#[test]
fn ema_moves_centers_toward_their_members() {
    let dev = Device::Cpu;
    let centers = Tensor::new(&[[1f32, 0.], [0., 1.]], &dev).unwrap();
    let x = Tensor::new(&[[2f32, 1.], [4., 1.]], &dev).unwrap();
    let new = cluster::ema_update(&centers, &x, &[0, 0], 0.99)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    let m = [
        (2f32 / 5f32.sqrt() + 4. / 17f32.sqrt()) / 2.,
        (1. / 5f32.sqrt() + 1. / 17f32.sqrt()) / 2.,
    ];
    assert!((new[0][0] - (0.99 + 0.01 * m[0])).abs() < 1e-6);
    assert!((new[0][1] - 0.01 * m[1]).abs() < 1e-6);
    assert_eq!(new[1], vec![0., 1.], "a center without members is kept");
    // Distance to the member mean shrinks.
    let before = ((1. - m[0]).powi(2) + m[1].powi(2)).sqrt();
    let after = ((new[0][0] - m[0]).powi(2) + (new[0][1] - m[1]).powi(2)).sqrt();
    assert!(after < before);
}

#[test]
fn clustering_loss_is_zero_at_the_centers_and_positive_elsewhere() {
    let dev = Device::Cpu;
    let centers = Tensor::new(&[[1f32, 0.], [0., 2.]], &dev).unwrap();
    let on = Tensor::new(&[[3f32, 0.], [0., 0.5]], &dev).unwrap();
    let l = cluster::clustering_loss(&on, &centers, &[0, 1])
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(l < 1e-5);
    let off = Tensor::new(&[[1f32, 1.], [0., 0.5]], &dev).unwrap();
    let l = cluster::clustering_loss(&off, &centers, &[0, 1])
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let want = ((1. - 0.5f32.sqrt()).powi(2) + 0.5).sqrt() / 2.0;
    assert!((l - want).abs() < 1e-5, "{l} vs {want}");
}

/// The fused kernel's backward against candle's autograd through the plain reference, on
/// awkward sizes, for complete attention and for cluster segments.
#[test]
fn fused_backward_equals_autograd_of_the_plain_reference() {
    use clustergnn::model::Segment;
    use clustergnn::model::attention::fused_attention;
    let dev = Device::Cpu;
    let heads = 4;
    // (130, 1030): a partial query tile and three key blocks, the last one partial.
    for (n, m) in [(1usize, 1usize), (7, 7), (63, 300), (1000, 63), (130, 1030)] {
        let q = Var::from_tensor(&seeded_randn(9, 0.0, 1.0, (n, 32), DType::F32, &dev).unwrap())
            .unwrap();
        let k = Var::from_tensor(&seeded_randn(10, 0.0, 1.0, (m, 32), DType::F32, &dev).unwrap())
            .unwrap();
        let v = Var::from_tensor(&seeded_randn(11, 0.0, 1.0, (m, 32), DType::F32, &dev).unwrap())
            .unwrap();
        let w = seeded_randn(12, 0.0, 1.0, (n, 32), DType::F32, &dev).unwrap();
        let seg = [Segment {
            q_start: 0,
            q_len: n,
            k_start: 0,
            k_len: m,
        }];
        let fused =
            fused_attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), heads, &seg).unwrap();
        let split = |t: &Tensor| {
            t.reshape((t.dim(0).unwrap(), heads, 8))
                .unwrap()
                .transpose(0, 1)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let plain = attend_chunked(
            &split(q.as_tensor()),
            &split(k.as_tensor()),
            &split(v.as_tensor()),
            1,
        )
        .unwrap()
        .transpose(0, 1)
        .unwrap()
        .reshape((n, 32))
        .unwrap();
        assert!(max_rel_diff(&fused, &plain) < 1e-4);
        let gf = (fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gp = (plain * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, var) in [("q", &q), ("k", &k), ("v", &v)] {
            let a = gf.get(var.as_tensor()).unwrap();
            let b = gp.get(var.as_tensor()).unwrap();
            // Relative to the gradient's scale (1x1 has dq = 0 up to rounding).
            let scale = max_abs_diff(b, &b.zeros_like().unwrap()).unwrap().max(1e-2);
            let diff = max_abs_diff(a, b).unwrap();
            assert!(diff / scale < 1e-3, "{n}x{m} d{name}: {diff} of {scale}");
        }
    }
    // Cluster attention through the kernel, with gradients, equals the plain cluster path.
    let layer = cluster_layer(16, 2, 5, 1);
    let n = 50;
    let x =
        Var::from_tensor(&seeded_randn(13, 0.0, 1.0, (n, 16), DType::F32, &dev).unwrap()).unwrap();
    let qa: Vec<u32> = (0..n).map(|i| [0, 1, 4][i % 3]).collect();
    let ka: Vec<u32> = (0..n).map(|i| [0, 2, 4, 4][i % 4]).collect();
    let w = seeded_randn(14, 0.0, 1.0, (n, 16), DType::F32, &dev).unwrap();
    let grads = |kind| {
        let mode = AttentionMode {
            query_chunks: 1,
            kind,
        };
        let t = x.as_tensor();
        let out = cluster::cluster_attention(
            &layer.layer.attn,
            &(t * 1.5).unwrap(),
            &t.sin().unwrap(),
            t,
            &qa,
            &ka,
            5,
            mode,
        )
        .unwrap();
        (out * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
            .get(x.as_tensor())
            .unwrap()
            .clone()
    };
    let d = max_rel_diff(&grads(AttentionKind::Plain), &grads(AttentionKind::Fused));
    assert!(d < 1e-3, "{d}");
}
