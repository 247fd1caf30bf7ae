//! The training loop: Adam with exponential decay, several pairs per step, k-means
//! initialization and EMA updates of the cluster centers, validation precision and recall, a
//! CSV log, and atomic checkpoints from which `--resume` continues exactly.
//!
//! Exact resume: the data order of step s is a function of (seed, s) only (a seeded permutation
//! per epoch), and the checkpoint holds the weights, the centers, Adam's moments and step; so an
//! interrupted and resumed run computes the same steps as an uninterrupted one.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

pub use super::run::batch_indices;
use serde::{Deserialize, Serialize};

use super::adam::Adam;
use super::cache::CachedPair;
use super::loss;
use crate::data::labels;
use crate::error::{Error, Result};
use crate::geometry::Mat3;
use crate::model::cluster::ema_update;
use crate::model::params::Params;
use crate::model::{ModelConfig, head, matcher::MatcherNet};
use crate::types::Features;

/// Settings of a run (stored in the checkpoint; a resumed run keeps them).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainConfig {
    pub model: ModelConfig,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    /// Learning rate multiplied by `lr_decay` every `lr_decay_steps` steps (smoothly).
    pub lr_decay: f64,
    pub lr_decay_steps: usize,
    pub ema_beta: f64,
    pub seed: u64,
    /// Validation every this many steps (0: never).
    pub val_every: usize,
    /// Checkpoint at least this often, in seconds.
    pub checkpoint_seconds: f64,
    /// Each view keeps its this many strongest keypoints (0: all of the cache's).
    #[serde(default)]
    pub max_keypoints: usize,
}

impl TrainConfig {
    /// The SIFT recipe's schedule (models/MODEL.md) for `model`.
    pub fn new(model: ModelConfig) -> Self {
        Self {
            model,
            steps: 20000,
            batch: 4,
            lr: 1e-4,
            lr_decay: 0.5,
            lr_decay_steps: 10000,
            ema_beta: 0.99,
            seed: 0,
            val_every: 500,
            checkpoint_seconds: 300.0,
            max_keypoints: 0,
        }
    }
}

/// One row of the CSV log.
#[derive(Debug, Clone, PartialEq)]
pub struct LogRow {
    pub step: usize,
    pub loss: f64,
    pub lr: f64,
    pub val_precision: Option<f64>,
    pub val_recall: Option<f64>,
}

/// Cosine similarity of input descriptors times this is the initial matching score.
const START_SCORE_SCALE: f64 = 10.0;

/// The training start: every residual branch (the keypoint encoder's last layer and each
/// attentional layer's last MLP layer) starts at zero, so the network starts as the identity on
/// the descriptors; the final projection starts as `sqrt(10 sqrt(d))` x identity, so the scores
/// start as 10 x the cosine of the descriptors, and the dustbin at 0.7 of that scale. The
/// untrained model is then mutual nearest neighbour with a soft assignment, and training learns
/// what the graph adds to it. (From a random start, 1000 steps on these CPUs did not recover the
/// descriptors' own matching ability; see models/MODEL.md.)
fn start_from_descriptors(params: &Params, dim: usize) -> Result<()> {
    let vars = params.vars();
    let last_layer = |prefix: &str| {
        vars.iter()
            .filter_map(|(n, _)| {
                n.strip_prefix(prefix)?
                    .split('.')
                    .next()?
                    .parse::<usize>()
                    .ok()
            })
            .max()
    };
    let mut prefixes: Vec<String> = vars
        .iter()
        .filter_map(|(n, _)| {
            n.find(".mlp.layers.")
                .map(|i| format!("{}.mlp.layers.", &n[..i]))
        })
        .collect();
    prefixes.push("kenc.layers.".into());
    prefixes.sort();
    prefixes.dedup();
    for prefix in prefixes {
        let Some(last) = last_layer(&prefix) else {
            continue;
        };
        for (n, v) in &vars {
            if n == &format!("{prefix}{last}.weight") || n == &format!("{prefix}{last}.bias") {
                v.set(&v.as_tensor().zeros_like()?)?;
            }
        }
    }
    let s = (START_SCORE_SCALE * (dim as f64).sqrt()).sqrt();
    for (n, v) in &vars {
        match n.as_str() {
            "final_proj.weight" => {
                let eye = Tensor::eye(dim, v.dtype(), v.device())?;
                v.set(&(eye * s)?)?
            }
            "final_proj.bias" => v.set(&v.as_tensor().zeros_like()?)?,
            "bin_score" => {
                v.set(&Tensor::new(0.7 * START_SCORE_SCALE, v.device())?.to_dtype(v.dtype())?)?
            }
            _ => {}
        }
    }
    Ok(())
}

/// A model being trained.
pub struct Trainer {
    pub config: TrainConfig,
    pub net: MatcherNet,
    pub params: Params,
    pub adam: Adam,
    centers_ready: bool,
}

const META_TRAIN: &str = "train_config";

impl Trainer {
    pub fn new(config: TrainConfig) -> Result<Self> {
        config.model.validate()?;
        if config.batch == 0 {
            return Err(Error::InvalidInput("batch must be at least 1".into()));
        }
        let (net, params) =
            Params::init_dtype(config.seed, true, DType::F32, &Device::Cpu, |vb| {
                MatcherNet::new(&config.model, vb)
            })?;
        let vars = params
            .vars()
            .into_iter()
            .filter(|(n, _)| !n.ends_with(".centers"))
            .collect();
        start_from_descriptors(&params, config.model.dim)?;
        let adam = Adam::new(vars, config.lr)?;
        Ok(Self {
            config,
            net,
            params,
            adam,
            centers_ready: false,
        })
    }

    fn center_vars(&self) -> Vec<candle_core::Var> {
        self.params
            .vars()
            .into_iter()
            .filter(|(n, _)| n.ends_with(".centers"))
            .map(|(_, v)| v)
            .collect()
    }

    fn lr_at(&self, step: usize) -> f64 {
        let c = &self.config;
        c.lr * c
            .lr_decay
            .powf(step as f64 / c.lr_decay_steps.max(1) as f64)
    }

    /// The features of a cached pair as this run trains on them.
    fn views(&self, p: &CachedPair) -> (Features, Features) {
        match self.config.max_keypoints {
            0 => (p.f0.clone(), p.f1.clone()),
            n => (p.f0.strongest(n), p.f1.strongest(n)),
        }
    }

    /// One optimization step on `pairs[idx]`; returns the mean loss.
    pub fn step(&mut self, pairs: &[CachedPair], idx: &[usize]) -> Result<f64> {
        let dev = Device::Cpu;
        let usable: Vec<(Features, Features, Mat3)> = idx
            .iter()
            .map(|&i| &pairs[i])
            .filter(|p| !p.f0.is_empty() && !p.f1.is_empty())
            .map(|p| {
                let (f0, f1) = self.views(p);
                (f0, f1, p.h)
            })
            .collect();
        if usable.is_empty() {
            self.adam.step += 1;
            return Ok(0.0);
        }
        if !self.centers_ready {
            // k-means initialization from the first batch's first pair (paper: k-means init).
            let (f0, f1, _) = &usable[0];
            let mut fitted = self.net.clone();
            fitted.fit_centers(
                &f0.to_tensors(&dev)?,
                &f1.to_tensors(&dev)?,
                10,
                self.config.seed,
            )?;
            for (var, layer) in self.center_vars().iter().zip(&fitted.cluster) {
                var.set(&layer.centers)?;
            }
            self.centers_ready = true;
        }
        self.adam.lr = self.lr_at(self.adam.step);
        let mut total = Tensor::zeros((), DType::F32, &dev)?;
        let mut traces = Vec::new();
        for (f0, f1, h) in &usable {
            let (t0, t1) = (f0.to_tensors(&dev)?, f1.to_tensors(&dev)?);
            let out = self.net.forward(&t0, &t1, true)?;
            let l = labels::label(&f0.keypoints, &f1.keypoints, h);
            total = (total + loss::total_loss(&self.net, &out, &l)?)?;
            traces.push(out.traces);
        }
        let mean = (total / usable.len() as f64)?;
        let value = mean.to_scalar::<f32>()? as f64;
        self.adam.backward_step(&mean)?;
        // EMA update of the centers from the queries and keys each layer assigned.
        for (l, var) in self.center_vars().iter().enumerate() {
            let mut vecs = Vec::new();
            let mut assign = Vec::new();
            for tr in &traces {
                let t = &tr[l];
                vecs.push(t.queries.detach());
                vecs.push(t.keys.detach());
                assign.extend_from_slice(&t.query_assignment);
                assign.extend_from_slice(&t.key_assignment);
            }
            let all = Tensor::cat(&vecs, 0)?;
            var.set(&ema_update(
                var.as_tensor(),
                &all,
                &assign,
                self.config.ema_beta,
            )?)?;
        }
        Ok(value)
    }

    /// Match precision and recall on `pairs` at the model's threshold.
    pub fn validate(&self, pairs: &[CachedPair]) -> Result<(f64, f64)> {
        let dev = Device::Cpu;
        let (mut correct, mut predicted, mut truth) = (0usize, 0usize, 0usize);
        for p in pairs
            .iter()
            .filter(|p| !p.f0.is_empty() && !p.f1.is_empty())
        {
            let (f0, f1) = self.views(p);
            let out = self
                .net
                .forward(&f0.to_tensors(&dev)?, &f1.to_tensors(&dev)?, false)?;
            let m = head::mutual_matches(
                &out.log_assignment.detach(),
                self.config.model.match_threshold,
            )?;
            let l = labels::label(&f0.keypoints, &f1.keypoints, &p.h);
            let gt: std::collections::HashSet<(usize, usize)> = l.matches.iter().copied().collect();
            truth += gt.len();
            for (i, j, _) in m.pairs() {
                predicted += 1;
                correct += gt.contains(&(i, j)) as usize;
            }
        }
        Ok((
            correct as f64 / predicted.max(1) as f64,
            correct as f64 / truth.max(1) as f64,
        ))
    }

    /// Writes weights, centers, Adam's state and the step, atomically.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        super::run::save_checkpoint(
            path,
            self.params.tensors(),
            &self.adam,
            META_TRAIN,
            &self.config,
            [
                (
                    crate::model::params::CONFIG_KEY.to_string(),
                    self.config.model.to_json(),
                ),
                ("centers_ready".to_string(), self.centers_ready.to_string()),
            ],
        )
    }

    /// Restores a checkpoint written by [`Trainer::save_checkpoint`].
    pub fn load_checkpoint(path: &Path) -> Result<Self> {
        let c = super::run::load_checkpoint::<TrainConfig>(path, META_TRAIN, "no training config")?;
        let (map, meta) = (c.tensors, c.metadata);
        let bad = |m: String| Error::InvalidInput(format!("checkpoint {}: {m}", path.display()));
        let mut t = Self::new(c.config)?;
        for (name, var) in t.params.vars() {
            var.set(
                map.get(&name)
                    .ok_or_else(|| bad(format!("no tensor {name}")))?,
            )?;
        }
        t.adam.load_state(&map, c.step).map_err(bad)?;
        t.centers_ready = meta.get("centers_ready").is_some_and(|v| v == "true");
        Ok(t)
    }

    /// The current model as an inference matcher.
    pub fn matcher(&self) -> Result<crate::matchers::ClusterGnn> {
        let tensors: HashMap<String, Tensor> = self
            .params
            .tensors()
            .into_iter()
            .map(|(n, t)| (n, t.detach()))
            .collect();
        let (net, params) = Params::from_tensors(tensors, false, &Device::Cpu, |vb| {
            MatcherNet::new(&self.config.model, vb)
        })?;
        Ok(crate::matchers::ClusterGnn::assemble(net, params))
    }
}

impl super::run::Run for Trainer {
    type Pair = CachedPair;
    const LOG_HEADER: &'static str = "step,loss,lr,val_precision,val_recall,step_seconds";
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
        Trainer::lr_at(self, step)
    }
    fn step(&mut self, pairs: &[CachedPair], idx: &[usize]) -> Result<(f64, String)> {
        Ok((Trainer::step(self, pairs, idx)?, String::new()))
    }
    fn validate(&self, pairs: &[CachedPair]) -> Result<(f64, f64)> {
        Trainer::validate(self, pairs)
    }
    fn save_checkpoint(&self, path: &Path) -> Result<()> {
        Trainer::save_checkpoint(self, path)
    }
}

/// Runs (or resumes) training until `config.steps`: checkpoints to `run/checkpoint.safetensors`
/// every `checkpoint_seconds` and at the end, appends to `run/log.csv` (one row per step with
/// its wall time; drawn in
/// `run/curves.png`), saves
/// `run/model.safetensors` at the end. `progress(step, total, loss)` after each step.
pub fn train(
    config: TrainConfig,
    train_pairs: &[CachedPair],
    val_pairs: &[CachedPair],
    run: &Path,
    resume: bool,
    mut progress: impl FnMut(usize, usize, f64),
) -> Result<Trainer> {
    let steps = config.steps;
    let t = super::run::run(
        run,
        resume,
        steps,
        train_pairs,
        val_pairs,
        |checkpoint| match checkpoint {
            Some(c) => Trainer::load_checkpoint(c),
            None => Trainer::new(config),
        },
        &mut progress,
    )?;
    t.matcher()?.save(run.join("model.safetensors"), false)?;
    Ok(t)
}
