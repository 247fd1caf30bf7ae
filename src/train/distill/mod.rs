//! Training `clustergnn-disk` and `clustergnn-aliked`: a cluster-attention student of
//! LightGlue-DISK (or -ALIKED), taught by the dense pretrained network and by ground truth.
//!
//! Data (`prepare --features disk|aliked`): synthetic homography pairs of the training photos
//! with DISK (ALIKED) features, labelled by the paper's 3 px / 5 px rule, plus real pairs of photos of one
//! scene without ground truth. For every pair the teacher (dense LightGlue) runs once and its
//! final assignment is cached sparsely ([`TeacherTargets`]).
//!
//! Loss of one pair, averaged over the student's layers (LightGlue supervises every layer):
//! - ground truth (synthetic pairs): LightGlue's NLL, `0.5 mean_{(i,j) in M} -L_ij +
//!   0.5 (mean_{i in U0} -log sigmoid(-z0_i) + mean_{j in U1} -log sigmoid(-z1_j)) / 2`, with
//!   `L_ij = dual_ij + log sigmoid(z0_i) + log sigmoid(z1_j)`;
//! - distillation (every pair): the same with the teacher's soft labels,
//!   `0.5 sum_T p_ij (-L_ij) / sum_T p_ij + 0.5 BCE(sigmoid(z_student), sigmoid(z_teacher))`;
//! - plus the token-confidence BCE (target: the layer's row/column prediction equals the last
//!   layer's, on detached tokens, as LightGlue trains its early-stop heads) and 0.1 x the
//!   paper's clustering loss of every cluster-attention call.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::adam::Adam;
use super::student::{Student, dense_vectors};
use crate::data::labels::{self};
use crate::error::{Error, Result};
use crate::model::cluster::{ema_update, kmeans_init};
use crate::model::lightglue::{Block, LightGlueConfig, TeacherTargets};
use crate::types::Features;

/// Weight of the clustering loss (gamma in the paper's eq. 11).
pub const CLUSTER_WEIGHT: f64 = 0.1;

/// Teacher entries below this probability are not cached.
pub const TEACHER_MIN_PROBABILITY: f32 = 0.01;

mod data;
mod loss;

pub use data::{
    DistillFeatures, DistillPair, DistillPrepare, cache_extractor, consecutive_pairs, load_split,
    prepare, write_shard,
};
pub use loss::{cluster_loss, confidence_loss, distill_loss, gt_loss, log_sigmoid, pair_loss};

/// The [`crate::train::cache::PREPARE_RECORD`] key that names a distillation cache's extractor.
pub const RECORD_EXTRACTOR: &str = "extractor";

/// Settings of a distillation run (stored in the checkpoint; a resumed run keeps them).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DistillConfig {
    /// The student's network and cluster options.
    pub model: LightGlueConfig,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    /// Learning rate multiplied by `lr_decay` every `lr_decay_steps` steps (smoothly).
    pub lr_decay: f64,
    pub lr_decay_steps: usize,
    pub ema_beta: f64,
    pub seed: u64,
    pub val_every: usize,
    pub checkpoint_seconds: f64,
    /// Each view keeps its this many strongest keypoints (0: all); the teacher's targets are
    /// restricted to them.
    pub max_keypoints: usize,
    /// k-means iterations of the center initialization.
    pub kmeans_iterations: usize,
}

impl DistillConfig {
    /// The clustergnn-disk recipe (models/MODEL.md) for the student `model`.
    pub fn new(model: LightGlueConfig) -> Self {
        Self {
            model,
            steps: 3000,
            batch: 1,
            lr: 2e-5,
            lr_decay: 0.5,
            lr_decay_steps: 1500,
            ema_beta: 0.99,
            seed: 0,
            val_every: 200,
            checkpoint_seconds: 300.0,
            max_keypoints: 0,
            kmeans_iterations: 10,
        }
    }
}

/// The features of a pair restricted to each view's `n` strongest keypoints, and the teacher's
/// targets on them.
pub fn restrict(p: &DistillPair, n: usize) -> DistillPair {
    if n == 0 || (p.f0.len() <= n && p.f1.len() <= n) {
        return p.clone();
    }
    let keep = |f: &Features| -> Vec<usize> {
        let mut order: Vec<usize> = (0..f.len()).collect();
        order.sort_by(|&a, &b| f.scores[b].total_cmp(&f.scores[a]).then(a.cmp(&b)));
        order.truncate(n);
        order.sort_unstable();
        order
    };
    let (k0, k1) = (keep(&p.f0), keep(&p.f1));
    let remap = |k: &[usize], len: usize| -> Vec<Option<u32>> {
        let mut r = vec![None; len];
        for (new, &old) in k.iter().enumerate() {
            r[old] = Some(new as u32);
        }
        r
    };
    let (r0, r1) = (remap(&k0, p.f0.len()), remap(&k1, p.f1.len()));
    let t = &p.teacher;
    DistillPair {
        f0: p.f0.strongest(n),
        f1: p.f1.strongest(n),
        h: p.h,
        teacher: TeacherTargets {
            entries: t
                .entries
                .iter()
                .filter_map(|&(i, j, pr)| Some((r0[i as usize]?, r1[j as usize]?, pr)))
                .collect(),
            z0: k0.iter().map(|&i| t.z0[i]).collect(),
            z1: k1.iter().map(|&j| t.z1[j]).collect(),
        },
    }
}

/// A student being trained.
pub struct DistillTrainer {
    pub config: DistillConfig,
    pub student: Student,
    pub adam: Adam,
}

const META_TRAIN: &str = "distill_config";

impl DistillTrainer {
    /// A new run from the teacher's weights (`map`, names as in converted LightGlue weights).
    pub fn new(config: DistillConfig, map: &HashMap<String, Tensor>) -> Result<Self> {
        if config.batch == 0 {
            return Err(Error::InvalidInput("batch must be at least 1".into()));
        }
        let student = Student::from_tensors(config.model.clone(), map)?;
        let adam = Adam::new(student.vars().to_vec(), config.lr)?;
        Ok(Self {
            config,
            student,
            adam,
        })
    }

    fn lr_at(&self, step: usize) -> f64 {
        let c = &self.config;
        c.lr * c
            .lr_decay
            .powf(step as f64 / c.lr_decay_steps.max(1) as f64)
    }

    /// k-means initialization of every cluster layer's centers from `pairs` under the dense
    /// graph: self-attention centers from the queries, cross-attention centers from both
    /// images' vectors (seeded k-means++ and `kmeans_iterations` Lloyd steps).
    pub fn init_centers(&mut self, pairs: &[&DistillPair]) -> Result<()> {
        let s = &self.student;
        let opts = s
            .config
            .cluster
            .clone()
            .expect("a student has cluster options");
        let net = s.to_lightglue_dense()?;
        let fs: Vec<(&Features, &Features)> = pairs.iter().map(|p| (&p.f0, &p.f1)).collect();
        let vectors = dense_vectors(&net, &fs, opts.from_layer)?;
        let d = s.config.dim;
        let mut centers = HashMap::new();
        for layer in s.cluster_layers() {
            let k = opts.clusters_at(layer).expect("a cluster layer");
            let mut pair = Vec::new();
            for (b, salt) in [(Block::SelfAttention, 1u64), (Block::CrossAttention, 2)] {
                let v = &vectors[&(layer, b)];
                let t = Tensor::from_slice(v, (v.len() / d, d), &Device::Cpu)?;
                let seed = self.config.seed ^ ((layer as u64) << 8) ^ salt;
                pair.push(kmeans_init(
                    &t,
                    k.min(t.dim(0)?),
                    self.config.kmeans_iterations,
                    seed,
                )?);
            }
            let c = pair.pop().expect("two");
            centers.insert(layer, (pair.pop().expect("two"), c));
        }
        self.student.centers = centers;
        Ok(())
    }

    /// One optimization step on `pairs[idx]`; returns the mean loss and its mean parts.
    pub fn step(&mut self, pairs: &[DistillPair], idx: &[usize]) -> Result<(f64, [f64; 4])> {
        let views: Vec<DistillPair> = idx
            .iter()
            .map(|&i| restrict(&pairs[i], self.config.max_keypoints))
            .filter(|p| !p.f0.is_empty() && !p.f1.is_empty())
            .collect();
        if views.is_empty() {
            self.adam.step += 1;
            return Ok((0.0, [0.0; 4]));
        }
        if !self.student.has_centers() {
            let refs: Vec<&DistillPair> = views.iter().collect();
            self.init_centers(&refs)?;
        }
        self.adam.lr = self.lr_at(self.adam.step);
        let mut total = Tensor::zeros((), DType::F32, &Device::Cpu)?;
        let mut parts = [0.0; 4];
        let mut traces = Vec::new();
        for p in &views {
            let out = self.student.forward(&p.f0, &p.f1, true)?;
            let (l, pt) = pair_loss(&self.student, &out, p, &p.f0, &p.f1)?;
            total = (total + l)?;
            for (a, b) in parts.iter_mut().zip(pt) {
                *a += b / views.len() as f64;
            }
            traces.push(out.traces);
        }
        let mean = (total / views.len() as f64)?;
        let value = mean.to_scalar::<f32>()? as f64;
        if !value.is_finite() {
            return Err(Error::InvalidInput(format!(
                "the loss is not finite at step {} (lower option `lr`)",
                self.adam.step
            )));
        }
        self.adam.backward_step(&mean)?;
        // EMA of the centers (paper: beta 0.99) from the vectors each call assigned.
        let mut by_set: HashMap<(usize, Block), (Vec<Tensor>, Vec<u32>)> = HashMap::new();
        for t in traces.iter().flatten().filter(|t| t.ema) {
            let e = by_set.entry((t.layer, t.block)).or_default();
            e.0.push(t.vectors.detach());
            e.1.extend_from_slice(&t.assignment);
        }
        for ((layer, block), (vecs, assign)) in by_set {
            let all = Tensor::cat(&vecs, 0)?;
            let (s, c) = self
                .student
                .centers
                .get_mut(&layer)
                .expect("a cluster layer");
            let target = match block {
                Block::SelfAttention => s,
                Block::CrossAttention => c,
            };
            *target = ema_update(target, &all, &assign, self.config.ema_beta)?;
        }
        Ok((value, parts))
    }

    /// On `pairs`: the share of the teacher's matches (mutual, above the threshold) that the
    /// student's inference network finds, and the precision of the student's matches against
    /// ground truth (pairs with a homography).
    pub fn validate(&self, pairs: &[DistillPair]) -> Result<(f64, f64)> {
        let net = self.student.to_lightglue()?;
        let thr = net.config.filter_threshold;
        let (mut found, mut teacher_n, mut correct, mut predicted) = (0usize, 0usize, 0, 0);
        for p in pairs {
            let p = restrict(p, self.config.max_keypoints);
            let m = net.match_features(&p.f0, &p.f1)?;
            let teacher = teacher_matches(&p.teacher, thr);
            teacher_n += teacher.len();
            found += teacher
                .iter()
                .filter(|&&(i, j)| m.matches0[i] == Some(j))
                .count();
            if let Some(h) = &p.h {
                let l = labels::label(&p.f0.keypoints, &p.f1.keypoints, h);
                let gt: std::collections::HashSet<(usize, usize)> =
                    l.matches.iter().copied().collect();
                for (i, j, _) in m.pairs() {
                    predicted += 1;
                    correct += gt.contains(&(i, j)) as usize;
                }
            }
        }
        Ok((
            found as f64 / teacher_n.max(1) as f64,
            correct as f64 / predicted.max(1) as f64,
        ))
    }

    /// Writes the student, its centers, Adam's state and the step, atomically.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        super::run::save_checkpoint(
            path,
            self.student.tensors()?,
            &self.adam,
            META_TRAIN,
            &self.config,
            [],
        )
    }

    /// Restores a checkpoint written by [`DistillTrainer::save_checkpoint`].
    pub fn load_checkpoint(path: &Path) -> Result<Self> {
        let c = super::run::load_checkpoint::<DistillConfig>(
            path,
            META_TRAIN,
            "no distillation config (not a clustergnn-disk run)",
        )?;
        let bad = |m: String| Error::InvalidInput(format!("checkpoint {}: {m}", path.display()));
        let mut t = Self::new(c.config, &c.tensors)?;
        t.adam.load_state(&c.tensors, c.step).map_err(bad)?;
        Ok(t)
    }

    /// Writes the student as LightGlue weights with fitted centers (f16 with `half`), loadable
    /// by [`crate::model::lightglue::LightGlue::from_weights`].
    pub fn save_model(&self, path: &Path, half: bool, provenance: &str) -> Result<()> {
        let mut config = self.student.config.clone();
        if let Some(c) = &mut config.cluster {
            c.centers = crate::model::lightglue::CenterSource::Fitted;
        }
        let meta = serde_json::json!({
            "network": "lightglue",
            "source": provenance,
            "config": config,
        });
        let metadata: HashMap<String, String> =
            [(crate::weights::METADATA_KEY.to_string(), meta.to_string())].into();
        crate::weights::save_safetensors(path, &self.student.tensors()?, metadata, half)
    }
}

/// The precision against ground truth of the teacher's matches (its mutual best entries above
/// `threshold`) on the pairs with a homography, each view restricted to `max_keypoints`: the
/// reference for the student's validation precision.
pub fn teacher_precision(pairs: &[DistillPair], max_keypoints: usize, threshold: f32) -> f64 {
    let (mut correct, mut predicted) = (0usize, 0usize);
    for p in pairs.iter().filter(|p| p.h.is_some()) {
        let p = restrict(p, max_keypoints);
        let h = p.h.expect("filtered");
        let l = labels::label(&p.f0.keypoints, &p.f1.keypoints, &h);
        let gt: std::collections::HashSet<(usize, usize)> = l.matches.iter().copied().collect();
        for m in teacher_matches(&p.teacher, threshold) {
            predicted += 1;
            correct += gt.contains(&m) as usize;
        }
    }
    correct as f64 / predicted.max(1) as f64
}

/// The teacher's mutual best entries above `threshold`, as matches.
pub fn teacher_matches(t: &TeacherTargets, threshold: f32) -> Vec<(usize, usize)> {
    let (n, m) = (t.z0.len(), t.z1.len());
    let mut best0 = vec![(0f32, usize::MAX); n];
    let mut best1 = vec![(0f32, usize::MAX); m];
    for &(i, j, p) in &t.entries {
        let (i, j) = (i as usize, j as usize);
        if p > best0[i].0 {
            best0[i] = (p, j);
        }
        if p > best1[j].0 {
            best1[j] = (p, i);
        }
    }
    best0
        .iter()
        .enumerate()
        .filter(|&(i, &(p, j))| j != usize::MAX && best1[j].1 == i && p > threshold)
        .map(|(i, &(_, j))| (i, j))
        .collect()
}

impl super::run::Run for DistillTrainer {
    type Pair = DistillPair;
    const LOG_HEADER: &'static str =
        "step,loss,lr,val_agreement,val_precision,step_seconds,gt,distill,confidence,clustering";
    fn done(&self) -> usize {
        self.adam.step
    }
    fn budget(&mut self) -> &mut usize {
        &mut self.config.steps
    }
    fn schedule(&self) -> (usize, u64, usize, f64) {
        let c = &self.config;
        (c.batch, c.seed, c.val_every, c.checkpoint_seconds)
    }
    fn lr_at(&self, step: usize) -> f64 {
        DistillTrainer::lr_at(self, step)
    }
    fn step(&mut self, pairs: &[DistillPair], idx: &[usize]) -> Result<(f64, String)> {
        let (l, p) = DistillTrainer::step(self, pairs, idx)?;
        Ok((
            l,
            format!(",{:.5},{:.5},{:.5},{:.5}", p[0], p[1], p[2], p[3]),
        ))
    }
    fn validate(&self, pairs: &[DistillPair]) -> Result<(f64, f64)> {
        DistillTrainer::validate(self, pairs)
    }
    fn save_checkpoint(&self, path: &Path) -> Result<()> {
        DistillTrainer::save_checkpoint(self, path)
    }
}

/// Runs (or resumes) a distillation run until `config.steps`, as [`super::trainer::train`]:
/// `run/checkpoint.safetensors` at least every `checkpoint_seconds` and at the end,
/// `run/log.csv` (step, loss, lr, teacher agreement and precision on `val`, seconds, and the
/// loss parts), `run/curves.png`, and `run/model.safetensors` (f16) at the end.
pub fn train(
    config: DistillConfig,
    teacher: &HashMap<String, Tensor>,
    train_pairs: &[DistillPair],
    val_pairs: &[DistillPair],
    run: &Path,
    resume: bool,
    mut progress: impl FnMut(usize, usize, f64),
) -> Result<DistillTrainer> {
    let steps = config.steps;
    let t = super::run::run(
        run,
        resume,
        steps,
        train_pairs,
        val_pairs,
        |checkpoint| match checkpoint {
            Some(c) => DistillTrainer::load_checkpoint(c),
            None => DistillTrainer::new(config, teacher),
        },
        &mut progress,
    )?;
    t.save_model(&run.join("model.safetensors"), true, "clustergnn distill")?;
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    use crate::data::labels::Labels;
    use crate::model::cluster::clustering_loss;
    use crate::model::lightglue::LightGlue;
    use crate::model::lightglue::{CenterSource, ClusterOptions};
    use crate::model::params::seeded_randn;
    use crate::train::student::LayerOutput;
    use crate::train::student::random_weights;

    fn tiny_config() -> LightGlueConfig {
        let mut c = LightGlueConfig {
            input_dim: 8,
            dim: 16,
            heads: 2,
            layers: 4,
            filter_threshold: 0.02,
            depth_confidence: -1.0,
            width_confidence: -1.0,
            cluster: None,
        };
        let mut o = ClusterOptions::stages(2, c.layers, &[2, 3], CenterSource::Fitted);
        o.key_clusters = 2;
        c.cluster = Some(o);
        c
    }

    fn one_step_config() -> DistillConfig {
        DistillConfig {
            model: tiny_config(),
            steps: 1,
            batch: 1,
            lr: 1e-3,
            lr_decay: 1.0,
            lr_decay_steps: 1,
            ema_beta: 0.99,
            seed: 1,
            val_every: 0,
            checkpoint_seconds: 1e9,
            max_keypoints: 0,
            kmeans_iterations: 3,
        }
    }

    /// Features of `n` keypoints on a 100 x 80 image, seeded.
    fn features(n: usize, dim: usize, seed: u64) -> Features {
        let dev = Device::Cpu;
        let kp: Vec<f32> = seeded_randn(seed, 0.0, 1.0, (n, 2), DType::F32, &dev)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let desc = seeded_randn(seed + 1, 0.0, 1.0, (n, dim), DType::F32, &dev)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        Features {
            keypoints: kp
                .chunks_exact(2)
                .map(|p| [50.0 + 20.0 * p[0], 40.0 + 15.0 * p[1]])
                .collect(),
            scores: (0..n).map(|i| ((i * 37) % 101) as f32).collect(),
            descriptors: desc,
            descriptor_dim: dim,
            image_size: (100, 80),
        }
    }

    /// A pair whose second view is the first shifted by (3, 2) px, with teacher targets from
    /// the dense network of `map`.
    fn pair(map: &HashMap<String, Tensor>, seed: u64) -> DistillPair {
        let f0 = features(30, 8, seed);
        let mut f1 = features(26, 8, seed + 7);
        for (k, p) in f1.keypoints.iter_mut().enumerate().take(20) {
            *p = [f0.keypoints[k][0] + 3.0, f0.keypoints[k][1] + 2.0];
        }
        f1.descriptors[..20 * 8].copy_from_slice(&f0.descriptors[..20 * 8]);
        let mut dense = tiny_config().dense();
        dense.cluster = None;
        let teacher = LightGlue::from_tensors(dense, map).unwrap();
        let t = teacher.teacher_targets(&f0, &f1, 1e-3).unwrap();
        DistillPair {
            f0,
            f1,
            h: Some([[1.0, 0.0, 3.0], [0.0, 1.0, 2.0], [0.0, 0.0, 1.0]]),
            teacher: t,
        }
    }

    fn full_log_assignment(o: &LayerOutput) -> Vec<f32> {
        let dual: Vec<f32> = o.dual.flatten_all().unwrap().to_vec1().unwrap();
        let z0: Vec<f32> = o.z0.flatten_all().unwrap().to_vec1().unwrap();
        let z1: Vec<f32> = o.z1.flatten_all().unwrap().to_vec1().unwrap();
        let m = z1.len();
        let ls = crate::model::lightglue::log_sigmoid;
        dual.iter()
            .enumerate()
            .map(|(k, d)| d + ls(z0[k / m]) + ls(z1[k % m]))
            .collect()
    }

    #[test]
    fn dense_student_equals_the_inference_network() {
        let map = random_weights(&tiny_config(), 3).unwrap();
        let p = pair(&map, 11);
        let s = Student::from_tensors(tiny_config(), &map).unwrap();
        let out = s.forward(&p.f0, &p.f1, false).unwrap();
        assert_eq!(out.layers.len(), 4);
        assert!(out.traces.is_empty());
        let la = full_log_assignment(out.layers.last().unwrap());
        // Every teacher entry (probability >= 1e-3) is the student's entry.
        assert!(p.teacher.entries.len() > 5);
        let m = p.f1.len();
        for &(i, j, pr) in &p.teacher.entries {
            let l = la[i as usize * m + j as usize];
            assert!((l - pr.ln()).abs() < 2e-4, "({i}, {j}): {l} vs {}", pr.ln());
        }
        let z0: Vec<f32> = out.layers[3].z0.flatten_all().unwrap().to_vec1().unwrap();
        for (a, b) in z0.iter().zip(&p.teacher.z0) {
            assert!((a - b).abs() < 1e-4);
        }
    }

    #[test]
    fn clustered_student_equals_inference_with_fitted_centers() {
        let map = random_weights(&tiny_config(), 5).unwrap();
        let p = pair(&map, 13);
        let mut t = DistillTrainer::new(one_step_config(), &map).unwrap();
        t.init_centers(&[&p]).unwrap();
        assert!(t.student.has_centers());
        assert_eq!(t.student.centers[&3].0.dim(0).unwrap(), 3);
        let out = t.student.forward(&p.f0, &p.f1, true).unwrap();
        // Layers 2 and 3: self (queries, keys) of both images and cross.
        assert_eq!(out.traces.len(), 2 * (4 + 1));
        let dense = t.student.forward(&p.f0, &p.f1, false).unwrap();
        let la = full_log_assignment(out.layers.last().unwrap());
        let la_dense = full_log_assignment(dense.layers.last().unwrap());
        assert!(
            la.iter().zip(&la_dense).any(|(a, b)| (a - b).abs() > 1e-3),
            "cluster attention changed nothing"
        );
        // The inference network with the stored centers gives the same mutual matches.
        let net = t.student.to_lightglue().unwrap();
        let mi = net.match_features(&p.f0, &p.f1).unwrap();
        let (n, m) = (p.f0.len(), p.f1.len());
        let mut found = 0;
        for i in 0..n {
            let row = &la[i * m..(i + 1) * m];
            let (j, &best) = row
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(&a.0)))
                .unwrap();
            let col_best =
                (0..n).max_by(|&a, &b| la[a * m + j].total_cmp(&la[b * m + j]).then(b.cmp(&a)));
            let mutual = col_best == Some(i) && best.exp() > net.config.filter_threshold;
            assert_eq!(mi.matches0[i], mutual.then_some(j), "keypoint {i}");
            if mutual {
                found += 1;
                assert!((mi.scores0[i] - best.exp()).abs() < 1e-4);
            }
        }
        assert!(found > 0);
    }

    /// The losses' gradients in f64 against central differences: ground-truth NLL and
    /// distillation (w.r.t. the dual-softmax input and the matchability logits) and the
    /// clustering loss (w.r.t. the vectors).
    #[test]
    fn loss_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let (n, m) = (5, 4);
        let r = |seed, shape: (usize, usize)| {
            seeded_randn(seed, 0.0, 1.0, shape, DType::F64, &dev).unwrap()
        };
        let sim0 = r(1, (n, m));
        let z00 = r(2, (n, 1));
        let z10 = r(3, (m, 1));
        let labels = Labels {
            matches: vec![(0, 1), (2, 3)],
            unmatched0: vec![1, 4],
            unmatched1: vec![0],
        };
        let teacher = TeacherTargets {
            entries: vec![(0, 1, 0.7), (2, 3, 0.4), (3, 0, 0.05)],
            z0: vec![1.0, -2.0, 0.5, 0.1, -0.3],
            z1: vec![-1.0, 2.0, 0.0, 0.8],
        };
        let loss = |sim: &Tensor, z0: &Tensor, z1: &Tensor| -> Tensor {
            let dual = (crate::model::ops::log_softmax(sim, 1).unwrap()
                + crate::model::ops::log_softmax(sim, 0).unwrap())
            .unwrap();
            (gt_loss(&dual, z0, z1, &labels).unwrap()
                + distill_loss(&dual, z0, z1, &teacher).unwrap())
            .unwrap()
        };
        let vars: Vec<candle_core::Var> = [&sim0, &z00, &z10]
            .iter()
            .map(|t| candle_core::Var::from_tensor(t).unwrap())
            .collect();
        let l = loss(
            vars[0].as_tensor(),
            vars[1].as_tensor(),
            vars[2].as_tensor(),
        );
        let grads = l.backward().unwrap();
        let eps = 1e-6;
        for (k, v) in vars.iter().enumerate() {
            let g: Vec<f64> = grads
                .get(v.as_tensor())
                .expect("a gradient")
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let base: Vec<f64> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            for e in 0..base.len() {
                let at = |delta: f64| {
                    let mut x = base.clone();
                    x[e] += delta;
                    let t = Tensor::from_vec(x, v.as_tensor().shape(), &dev).unwrap();
                    let mut ins = [sim0.clone(), z00.clone(), z10.clone()];
                    ins[k] = t;
                    loss(&ins[0], &ins[1], &ins[2]).to_scalar::<f64>().unwrap()
                };
                let fd = (at(eps) - at(-eps)) / (2.0 * eps);
                assert!(
                    (fd - g[e]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "input {k}[{e}]: {fd} vs {}",
                    g[e]
                );
            }
        }
        // Clustering loss w.r.t. the vectors.
        let x0 = r(4, (7, 3));
        let centers = r(5, (2, 3));
        let assign = vec![0u32, 1, 1, 0, 1, 0, 0];
        let x = candle_core::Var::from_tensor(&x0).unwrap();
        let g: Vec<f64> = clustering_loss(x.as_tensor(), &centers, &assign)
            .unwrap()
            .backward()
            .unwrap()
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let base: Vec<f64> = x0.flatten_all().unwrap().to_vec1().unwrap();
        for e in 0..base.len() {
            let at = |delta: f64| {
                let mut v = base.clone();
                v[e] += delta;
                let t = Tensor::from_vec(v, (7, 3), &dev).unwrap();
                clustering_loss(&t, &centers, &assign)
                    .unwrap()
                    .to_scalar::<f64>()
                    .unwrap()
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            assert!(
                (fd - g[e]).abs() < 1e-6 * (1.0 + fd.abs()),
                "vector [{e}]: {fd} vs {}",
                g[e]
            );
        }
    }

    /// Every trained part of the student gets the gradient that a central difference of the
    /// whole loss measures (f32, along one seeded direction per tensor), with complete and with
    /// cluster attention. The token-confidence heads read detached tokens (as LightGlue trains
    /// them), so for the other parts the difference is taken without the confidence term.
    #[test]
    fn student_gradients_match_finite_differences() {
        let map = random_weights(&tiny_config(), 7).unwrap();
        let p = pair(&map, 17);
        let mut t = DistillTrainer::new(one_step_config(), &map).unwrap();
        t.init_centers(&[&p]).unwrap();
        let s = &t.student;
        let names = [
            "input_proj.weight",
            "transformers.0.self_attn.Wqkv.weight",
            "transformers.3.self_attn.Wqkv.weight",
            "transformers.3.self_attn.ffn.1.weight",
            "transformers.2.cross_attn.to_qk.weight",
            "transformers.3.cross_attn.to_v.bias",
            "transformers.3.cross_attn.ffn.0.weight",
            "log_assignment.1.final_proj.weight",
            "log_assignment.3.matchability.bias",
            "token_confidence.2.token.0.weight",
        ];
        for clusters in [false, true] {
            for (k, name) in names.iter().enumerate() {
                let with_conf = name.starts_with("token_confidence");
                let loss = |s: &Student| -> Tensor {
                    let out = s.forward(&p.f0, &p.f1, clusters).unwrap();
                    let total = pair_loss(s, &out, &p, &p.f0, &p.f1).unwrap().0;
                    if with_conf {
                        total
                    } else {
                        (total - confidence_loss(&out).unwrap()).unwrap()
                    }
                };
                let (_, var) = s.vars().iter().find(|(n, _)| n == name).expect(name);
                let grads = loss(s).backward().unwrap();
                let g = grads.get(var.as_tensor()).expect("a gradient");
                let dir = seeded_randn(
                    100 + k as u64,
                    0.0,
                    1.0,
                    var.shape(),
                    DType::F32,
                    &Device::Cpu,
                )
                .unwrap();
                let analytic = (g * &dir)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                let base = var.as_tensor().detach().copy().unwrap();
                let eps = 1e-3;
                let at = |delta: f64| {
                    var.set(&(&base + (&dir * delta).unwrap()).unwrap())
                        .unwrap();
                    loss(s).to_scalar::<f32>().unwrap()
                };
                let fd = (at(eps) - at(-eps)) / (2.0 * eps as f32);
                var.set(&base).unwrap();
                assert!(
                    analytic.abs() > 1e-3 && (fd - analytic).abs() < 0.03 * analytic.abs() + 1e-3,
                    "{name} (clusters {clusters}): finite difference {fd}, gradient {analytic}"
                );
            }
        }
    }

    fn temp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cg-distill-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn interrupted_and_resumed_training_ends_bit_identical() {
        let map = random_weights(&tiny_config(), 9).unwrap();
        let pairs: Vec<DistillPair> = (0..3).map(|k| pair(&map, 20 + 10 * k)).collect();
        let mut real = pairs[2].clone();
        real.h = None;
        let pairs = vec![pairs[0].clone(), pairs[1].clone(), real];
        let cfg = |steps| DistillConfig {
            model: tiny_config(),
            steps,
            batch: 2,
            lr: 1e-3,
            lr_decay: 0.5,
            lr_decay_steps: 4,
            ema_beta: 0.9,
            seed: 3,
            val_every: 2,
            checkpoint_seconds: 1e9,
            max_keypoints: 24,
            kmeans_iterations: 3,
        };
        let (a, b) = (temp("straight"), temp("resumed"));
        let straight = train(cfg(5), &map, &pairs, &pairs[..1], &a, false, |_, _, _| {}).unwrap();
        train(cfg(2), &map, &pairs, &pairs[..1], &b, false, |_, _, _| {}).unwrap();
        // The same folder again without --resume is refused (it holds a run).
        assert!(train(cfg(5), &map, &pairs, &pairs[..1], &b, false, |_, _, _| {}).is_err());
        let resumed = train(cfg(5), &map, &pairs, &pairs[..1], &b, true, |_, _, _| {}).unwrap();
        let ta = straight.student.tensors().unwrap();
        let tb = resumed.student.tensors().unwrap();
        assert_eq!(ta.len(), tb.len());
        let mut moved = false;
        let start: HashMap<String, Tensor> = map.clone();
        for ((na, xa), (nb, xb)) in ta.iter().zip(&tb) {
            assert_eq!(na, nb);
            let va: Vec<f32> = xa.flatten_all().unwrap().to_vec1().unwrap();
            let vb: Vec<f32> = xb.flatten_all().unwrap().to_vec1().unwrap();
            assert!(
                va.iter().zip(&vb).all(|(x, y)| x.to_bits() == y.to_bits()),
                "{na}"
            );
            if let Some(s) = start.get(na)
                && !na.contains("Wqkv")
            {
                let vs: Vec<f32> = s.flatten_all().unwrap().to_vec1().unwrap();
                moved |= vs != va;
            }
        }
        assert!(moved, "training changed no weight");
        let la = std::fs::read_to_string(a.join("log.csv")).unwrap();
        let lb = std::fs::read_to_string(b.join("log.csv")).unwrap();
        let strip = |s: &str| -> Vec<String> {
            // Everything but the wall time (column 6).
            s.lines()
                .map(|l| {
                    let mut f: Vec<&str> = l.split(',').collect();
                    f.remove(5);
                    f.join(",")
                })
                .collect()
        };
        assert_eq!(strip(&la), strip(&lb));
        assert_eq!(la.lines().count(), 6);
        // The saved model runs as LightGlue with fitted centers.
        let net =
            LightGlue::from_weights(&crate::weights::open(&a.join("model.safetensors")).unwrap())
                .unwrap();
        assert_eq!(
            net.config.cluster.as_ref().unwrap().centers,
            CenterSource::Fitted
        );
        net.match_features(&pairs[0].f0, &pairs[0].f1).unwrap();
        let _ = std::fs::remove_dir_all(&a);
        let _ = std::fs::remove_dir_all(&b);
    }

    #[test]
    fn shards_round_trip_and_damaged_ones_are_refused() {
        let map = random_weights(&tiny_config(), 2).unwrap();
        let mut pairs = vec![pair(&map, 40), pair(&map, 50)];
        pairs[1].h = None;
        let dir = temp("shards");
        write_shard(&dir.join("train").join("00000.safetensors"), &pairs, "x").unwrap();
        // Without the record of `prepare`, the folder is not taken for a cache.
        let e = load_split(&dir, "train").unwrap_err().to_string();
        assert!(
            e.contains("has no prepare.json") && e.contains("--features disk|aliked"),
            "{e}"
        );
        let record = dir.join(crate::train::cache::PREPARE_RECORD);
        std::fs::write(&record, r#"{"kind": "sift", "extractor": "sift"}"#).unwrap();
        let e = load_split(&dir, "train").unwrap_err().to_string();
        assert!(e.contains("a cache of `prepare --features sift`"), "{e}");
        std::fs::write(&record, r#"{"kind": "distill", "extractor": "disk"}"#).unwrap();
        assert_eq!(load_split(&dir, "train").unwrap(), pairs);
        assert!(load_split(&dir, "val").unwrap().is_empty());
        // A teacher index beyond the keypoints is refused.
        let mut bad = pairs.clone();
        bad[0].teacher.entries.push((999, 0, 0.5));
        write_shard(&dir.join("train").join("00001.safetensors"), &bad, "x").unwrap();
        let e = load_split(&dir, "train").unwrap_err().to_string();
        assert!(e.contains("out of range"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn restriction_keeps_the_strongest_and_renumbers_the_teacher() {
        let map = random_weights(&tiny_config(), 4).unwrap();
        let p = pair(&map, 60);
        let r = restrict(&p, 10);
        assert_eq!((r.f0.len(), r.f1.len()), (10, 10));
        assert_eq!(r.f0, p.f0.strongest(10));
        let pos0 = |k: [f32; 2]| p.f0.keypoints.iter().position(|&q| q == k).unwrap() as u32;
        let pos1 = |k: [f32; 2]| p.f1.keypoints.iter().position(|&q| q == k).unwrap() as u32;
        for &(i, j, pr) in &r.teacher.entries {
            let (oi, oj) = (
                pos0(r.f0.keypoints[i as usize]),
                pos1(r.f1.keypoints[j as usize]),
            );
            assert!(p.teacher.entries.contains(&(oi, oj, pr)));
        }
        let kept = p
            .teacher
            .entries
            .iter()
            .filter(|&&(i, j, _)| {
                r.f0.keypoints.contains(&p.f0.keypoints[i as usize])
                    && r.f1.keypoints.contains(&p.f1.keypoints[j as usize])
            })
            .count();
        assert_eq!(kept, r.teacher.entries.len());
        assert_eq!(
            r.teacher.z0[0],
            p.teacher.z0[pos0(r.f0.keypoints[0]) as usize]
        );
    }

    #[test]
    fn real_pairs_are_consecutive_photos_of_one_scene() {
        let names: Vec<String> = [
            "a__1.jpg",
            "a__2.jpg",
            "b__1.jpg",
            "sc__x.jpg",
            "sc__y.jpg",
            "sc__z.jpg",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let p = consecutive_pairs(&names, &["sc", "b"]);
        assert_eq!(
            p,
            vec![
                ("sc__x.jpg".to_string(), "sc__y.jpg".to_string()),
                ("sc__y.jpg".to_string(), "sc__z.jpg".to_string())
            ]
        );
        let t = TeacherTargets {
            entries: vec![(0, 0, 0.9), (0, 1, 0.05), (1, 1, 0.6), (2, 1, 0.7)],
            z0: vec![0.0; 3],
            z1: vec![0.0; 2],
        };
        assert_eq!(teacher_matches(&t, 0.1), vec![(0, 0), (2, 1)]);
        assert_eq!(teacher_matches(&t, 0.8), vec![(0, 0)]);
    }
}
