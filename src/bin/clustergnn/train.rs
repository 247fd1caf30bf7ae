//! `train` (a ClusterGNN/SuperGlue model on a SIFT cache) and `distill` (the clustergnn-disk
//! recipe); both resumable. Their schedules' defaults are the library's recipes
//! (`TrainConfig::new`, `DistillConfig::new`).

use std::path::PathBuf;

use anyhow::{Result, bail};
use clustergnn::model::lightglue::{CenterSource, ClusterOptions, LightGlueConfig};
use clustergnn::pretrained::{PretrainedKind, pretrained_path};
use clustergnn::train::distill::{self, DistillConfig};
use clustergnn::train::{cache, trainer};

use crate::common::progress_bar;

/// The optimization schedule; unset values take the command's recipe.
#[derive(clap::Args)]
pub struct ScheduleArgs {
    #[arg(long)]
    cache: PathBuf,
    /// Run folder: checkpoint, log.csv, curves.png, model.safetensors.
    #[arg(long)]
    out: PathBuf,
    /// Optimizer steps in all [train 20000, distill 3000].
    #[arg(long)]
    steps: Option<usize>,
    /// Pairs per step [train 4, distill 1].
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1024))]
    batch: Option<u64>,
    /// Adam's learning rate [train 1e-4, distill 2e-5].
    #[arg(long)]
    lr: Option<f64>,
    /// The learning rate is multiplied by this every --lr-decay-steps steps [0.5].
    #[arg(long)]
    lr_decay: Option<f64>,
    /// [train 10000, distill 1500].
    #[arg(long)]
    lr_decay_steps: Option<usize>,
    /// Validation every this many steps [train 500, distill 200].
    #[arg(long)]
    val_every: Option<usize>,
    /// Checkpoint at least this often [300 s].
    #[arg(long)]
    checkpoint_seconds: Option<f64>,
    /// Seed of the data order and the initialization [0].
    #[arg(long)]
    seed: Option<u64>,
    /// Train on each view's this many strongest keypoints [0: all the cache holds].
    #[arg(long)]
    max_keypoints: Option<usize>,
    /// Continue the run in --out (its own settings are kept).
    #[arg(long)]
    resume: bool,
}

/// Sets the schedule fields of a configuration (`TrainConfig` and `DistillConfig` share them).
macro_rules! apply_schedule {
    ($a:expr, $c:expr) => {{
        let a = &$a;
        let c = &mut $c;
        if let Some(v) = a.steps {
            c.steps = v;
        }
        if let Some(v) = a.batch {
            c.batch = v as usize;
        }
        if let Some(v) = a.lr {
            c.lr = v;
        }
        if let Some(v) = a.lr_decay {
            c.lr_decay = v;
        }
        if let Some(v) = a.lr_decay_steps {
            c.lr_decay_steps = v;
        }
        if let Some(v) = a.val_every {
            c.val_every = v;
        }
        if let Some(v) = a.checkpoint_seconds {
            c.checkpoint_seconds = v;
        }
        if let Some(v) = a.seed {
            c.seed = v;
        }
        if let Some(v) = a.max_keypoints {
            c.max_keypoints = v;
        }
        if c.steps == 0 {
            bail!("--steps 0: a run of no steps would write an untrained model");
        }
        if c.lr_decay_steps == 0 {
            bail!("--lr-decay-steps 0: the learning rate decays every N >= 1 steps");
        }
        if !(c.lr.is_finite() && c.lr >= 0.0 && c.lr < 1.0) {
            bail!("--lr {}: a learning rate is in [0, 1)", c.lr);
        }
        if !(c.lr_decay.is_finite() && c.lr_decay > 0.0 && c.lr_decay <= 1.0) {
            bail!("--lr-decay {}: a decay factor is in (0, 1]", c.lr_decay);
        }
        if !(c.checkpoint_seconds.is_finite() && c.checkpoint_seconds >= 0.0) {
            bail!("--checkpoint-seconds must be a finite number of seconds");
        }
    }};
}

/// Train a matcher on a cache made by `prepare` (resumable with --resume).
#[derive(clap::Args)]
pub struct TrainArgs {
    /// A preset name or a JSON model configuration file.
    #[arg(long)]
    config: String,
    #[command(flatten)]
    s: ScheduleArgs,
}

impl TrainArgs {
    pub fn run(self) -> Result<()> {
        let model = if std::path::Path::new(&self.config).exists() {
            clustergnn::ModelConfig::from_json(&std::fs::read_to_string(&self.config)?)?
        } else {
            clustergnn::ModelConfig::preset(&self.config)?
        };
        let mut cfg = trainer::TrainConfig::new(model);
        apply_schedule!(self.s, cfg);
        let train_pairs = cache::load_split(&self.s.cache, "train")?;
        let val_pairs = cache::load_split(&self.s.cache, "val")?;
        let (steps, out, resume) = (cfg.steps, self.s.out.clone(), self.s.resume);
        with_step_bar(steps, &out, |step| {
            trainer::train(cfg, &train_pairs, &val_pairs, &out, resume, |s, _, l| {
                step(s, l)
            })
            .map(drop)
        })
    }
}

/// Distil dense pretrained LightGlue-DISK (or -ALIKED, after the cache's features) into a
/// student with cluster attention (the clustergnn-disk recipe) on a cache of `prepare
/// --features disk|aliked` (resumable).
#[derive(clap::Args)]
pub struct DistillArgs {
    #[command(flatten)]
    s: ScheduleArgs,
    /// First layer with cluster attention.
    #[arg(long, default_value_t = 3)]
    cluster_from: usize,
    /// Cluster counts of the stages, spread over the cluster layers.
    #[arg(long, value_delimiter = ',', default_values_t = [16, 32, 64, 128])]
    cluster_counts: Vec<usize>,
    /// Each key joins its this many best clusters.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(1..=8))]
    key_clusters: u64,
    /// Start from this student (weights with centers) instead of the pretrained teacher;
    /// Adam's state starts afresh. For continuing from shipped weights in a new session.
    #[arg(long)]
    init: Option<PathBuf>,
}

impl DistillArgs {
    pub fn run(self) -> Result<()> {
        let kind = match distill::cache_extractor(&self.s.cache)?.as_str() {
            "aliked" => PretrainedKind::LightGlueAliked,
            _ => PretrainedKind::LightGlueDisk,
        };
        let teacher_path = match &self.init {
            Some(p) => p.clone(),
            None => pretrained_path(kind)?,
        };
        let w = clustergnn::weights::open(&teacher_path)?;
        match w.network() {
            Ok((network, _)) if network == "lightglue" => {}
            Ok((network, _)) => bail!(
                "{}: these are {network} weights; distill starts from LightGlue weights (--init \
                 takes a student of an earlier distill run or a shipped clustergnn-disk/-aliked)",
                teacher_path.display()
            ),
            Err(e) => bail!("{e}; distill starts from LightGlue weights"),
        }
        let teacher = w.tensors;
        if self.cluster_counts.is_empty() || self.cluster_counts.contains(&0) {
            bail!("--cluster-counts needs positive counts");
        }
        let mut model = LightGlueConfig::disk();
        let mut o = ClusterOptions::stages(
            self.cluster_from,
            model.layers,
            &self.cluster_counts,
            CenterSource::Fitted,
        );
        o.key_clusters = self.key_clusters as usize;
        model.cluster = Some(o);
        let mut cfg = DistillConfig::new(model);
        apply_schedule!(self.s, cfg);
        let mut train_pairs = distill::load_split(&self.s.cache, "train")?;
        train_pairs.extend(distill::load_split(&self.s.cache, "real")?);
        let val_pairs = distill::load_split(&self.s.cache, "val")?;
        println!(
            "{} training pairs, {} validation pairs (teacher's precision there {:.4}); teacher/start {}",
            train_pairs.len(),
            val_pairs.len(),
            distill::teacher_precision(&val_pairs, cfg.max_keypoints, cfg.model.filter_threshold),
            teacher_path.display()
        );
        let (steps, out, resume) = (cfg.steps, self.s.out.clone(), self.s.resume);
        with_step_bar(steps, &out, |step| {
            distill::train(
                cfg,
                &teacher,
                &train_pairs,
                &val_pairs,
                &out,
                resume,
                |s, _, l| step(s, l),
            )
            .map(drop)
        })
    }
}

/// Runs a training loop `f` with a progress bar of `steps` (fed by the callback `f` gets), then
/// says where the model is.
fn with_step_bar(
    steps: usize,
    out: &std::path::Path,
    f: impl FnOnce(&mut dyn FnMut(usize, f64)) -> clustergnn::Result<()>,
) -> Result<()> {
    let bar = progress_bar(steps as u64, "steps, loss {msg}");
    f(&mut |s, l| {
        bar.set_position(s as u64);
        bar.set_message(format!("{l:.3}"));
    })?;
    bar.finish_and_clear();
    println!(
        "trained to {steps} steps: {}",
        out.join("model.safetensors").display()
    );
    Ok(())
}
