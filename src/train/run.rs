//! The loop every training run shares (`train` and `distill`): refuse to start over a run or to
//! resume nothing, resume from the checkpoint with the log cut back to it, then step, log,
//! validate, and write the log, the checkpoint and the curves at least every
//! `checkpoint_seconds` and at the end.

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use candle_core::Tensor;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::adam::Adam;
use crate::error::{Error, Result};

/// Checkpoint metadata key of the steps done.
const META_STEP: &str = "step";

/// What the loop needs of a trainer.
pub(crate) trait Run: Sized {
    type Pair;
    /// The log's header: `step,loss,lr,` then the two validation columns, `step_seconds`, then
    /// the columns of [`Run::step`]'s extra values.
    const LOG_HEADER: &'static str;
    /// Steps done so far.
    fn done(&self) -> usize;
    /// The step budget; a resumed run may be given a larger one.
    fn budget(&mut self) -> &mut usize;
    /// (batch, seed, val_every, checkpoint_seconds) of the run's configuration.
    fn schedule(&self) -> (usize, u64, usize, f64);
    fn lr_at(&self, step: usize) -> f64;
    /// One optimizer step on the pairs `idx`: the loss, and the row's extra columns (each
    /// with its leading comma).
    fn step(&mut self, pairs: &[Self::Pair], idx: &[usize]) -> Result<(f64, String)>;
    /// The two validation figures of the log.
    fn validate(&self, pairs: &[Self::Pair]) -> Result<(f64, f64)>;
    fn save_checkpoint(&self, path: &Path) -> Result<()>;
}

/// Runs (or, with `resume`, continues) a run in the folder `run` until `steps`: `start(None)`
/// makes a new trainer, `start(Some(checkpoint))` restores one from
/// `run/checkpoint.safetensors`. Writes `run/log.csv`
/// and `run/curves.png`; `progress(step, total, loss)` after each step. The caller saves the
/// model.
pub(crate) fn run<T: Run>(
    run: &Path,
    resume: bool,
    steps: usize,
    train_pairs: &[T::Pair],
    val_pairs: &[T::Pair],
    start: impl FnOnce(Option<&Path>) -> Result<T>,
    mut progress: impl FnMut(usize, usize, f64),
) -> Result<T> {
    if train_pairs.is_empty() {
        return Err(Error::InvalidInput(
            "the training cache holds no pairs".into(),
        ));
    }
    std::fs::create_dir_all(run).map_err(|e| Error::io(run, e))?;
    // A killed write's partial checkpoint or log (its process gone).
    crate::io::remove_stale_temps(run);
    let ckpt = run.join("checkpoint.safetensors");
    let log = run.join("log.csv");
    // A run killed before its first checkpoint has a log and nothing to resume from: resuming
    // it starts it again from step 0 (its log rows are dropped and made again).
    let before_first_checkpoint = !ckpt.exists() && log.exists();
    if resume && !ckpt.exists() && !before_first_checkpoint {
        return Err(Error::InvalidInput(format!(
            "option `resume`: {} has no checkpoint",
            run.display()
        )));
    }
    if !resume && (ckpt.exists() || log.exists()) {
        return Err(Error::InvalidInput(format!(
            "{} already holds a run; set option `resume` to continue it (a run killed before its \
             first checkpoint starts again), or choose another output folder",
            run.display()
        )));
    }
    let mut t = if resume && !before_first_checkpoint {
        // The run continues with its own settings; only the step budget may be extended.
        let mut t = start(Some(&ckpt))?;
        *t.budget() = steps;
        t
    } else {
        start(None)?
    };
    let (batch, seed, val_every, checkpoint_seconds) = t.schedule();
    let mut rows = read_log(&log, t.done());
    let mut last_ckpt = Instant::now();
    while t.done() < *t.budget() {
        let step = t.done();
        let idx = batch_indices(train_pairs.len(), batch, seed, step);
        let lr = t.lr_at(step);
        let started = Instant::now();
        let (l, extra) = t.step(train_pairs, &idx)?;
        let secs = started.elapsed().as_secs_f64();
        let (mut a, mut b) = (String::new(), String::new());
        if val_every > 0 && (step + 1) % val_every == 0 && !val_pairs.is_empty() {
            let v = t.validate(val_pairs)?;
            (a, b) = (format!("{:.4}", v.0), format!("{:.4}", v.1));
        }
        rows.push(format!(
            "{},{l:.6},{lr:.3e},{a},{b},{secs:.3}{extra}",
            step + 1
        ));
        let total = *t.budget();
        progress(t.done(), total, l);
        if last_ckpt.elapsed().as_secs_f64() >= checkpoint_seconds || t.done() == total {
            // The log first, then the checkpoint: a kill between them leaves the log ahead,
            // and a resume drops its extra rows and computes them again (the steps are
            // deterministic); the other order would lose rows for good.
            let csv = format!("{}\n{}\n", T::LOG_HEADER, rows.join("\n"));
            crate::io::write_atomic(&log, csv.as_bytes())?;
            t.save_checkpoint(&ckpt)?;
            #[cfg(feature = "plot")]
            crate::plot::plot_training(&csv, &run.join("curves.png"))?;
            last_ckpt = Instant::now();
        }
    }
    Ok(t)
}

/// The pairs of step `step`: positions in a seeded permutation of the data, epoch by epoch.
pub fn batch_indices(n: usize, batch: usize, seed: u64, step: usize) -> Vec<usize> {
    let mut out = Vec::with_capacity(batch);
    let mut cache: Option<(usize, Vec<usize>)> = None;
    for b in 0..batch {
        let g = step * batch + b;
        let (epoch, pos) = (g / n, g % n);
        if cache.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut p: Vec<usize> = (0..n).collect();
            p.shuffle(&mut ChaCha8Rng::seed_from_u64(
                seed ^ (epoch as u64).wrapping_mul(0x9e3779b97f4a7c15),
            ));
            cache = Some((epoch, p));
        }
        out.push(cache.as_ref().expect("set").1[pos]);
    }
    out
}

/// Rows of an existing log up to `step` (those after the checkpoint are dropped on resume).
pub(crate) fn read_log(path: &Path, step: usize) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .skip(1)
        .filter(|l| {
            l.split(',')
                .next()
                .and_then(|s| s.parse::<usize>().ok())
                .is_some_and(|s| s <= step)
        })
        .map(str::to_string)
        .collect()
}

/// Writes a checkpoint atomically: `tensors` with Adam's state, the step, the run's
/// configuration as JSON under `config_key`, and `extra` metadata.
pub(crate) fn save_checkpoint(
    path: &Path,
    mut tensors: Vec<(String, Tensor)>,
    adam: &Adam,
    config_key: &str,
    config: &impl serde::Serialize,
    extra: impl IntoIterator<Item = (String, String)>,
) -> Result<()> {
    tensors.extend(adam.state_tensors());
    let mut meta: HashMap<String, String> = extra.into_iter().collect();
    meta.insert(META_STEP.to_string(), adam.step.to_string());
    meta.insert(
        config_key.to_string(),
        serde_json::to_string(config).expect("serializes"),
    );
    let bytes = crate::weights::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), meta)
        .map_err(|e| Error::InvalidInput(format!("cannot serialize a checkpoint: {e}")))?;
    crate::io::write_atomic(path, &bytes)
}

/// What [`load_checkpoint`] reads back.
pub(crate) struct Checkpoint<C> {
    pub tensors: HashMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
    pub config: C,
    pub step: usize,
}

/// A checkpoint written by [`save_checkpoint`], with its configuration under `config_key`
/// (`missing` says what a file without it is not).
pub(crate) fn load_checkpoint<C: serde::de::DeserializeOwned>(
    path: &Path,
    config_key: &str,
    missing: &str,
) -> Result<Checkpoint<C>> {
    let (map, meta) = crate::weights::read_safetensors(path, "checkpoint")?;
    let bad = |m: String| Error::InvalidInput(format!("checkpoint {}: {m}", path.display()));
    let config: C = serde_json::from_str(
        meta.get(config_key)
            .ok_or_else(|| bad(missing.to_string()))?,
    )
    .map_err(|e| bad(e.to_string()))?;
    let step: usize = meta
        .get(META_STEP)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| bad("no step".into()))?;
    Ok(Checkpoint {
        tensors: map,
        metadata: meta,
        config,
        step,
    })
}
