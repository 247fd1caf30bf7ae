//! The loss of one pair (see the module above): ground truth, distillation, token confidence and
//! the clustering loss, averaged over the student's layers.

use candle_core::{DType, Device, Tensor};

use crate::data::labels::{self, Labels};
use crate::error::{Error, Result};
use crate::model::cluster::clustering_loss;
use crate::model::lightglue::{Block, TeacherTargets};
use crate::train::student::{LayerOutput, Student, StudentOutput};
use crate::types::Features;

use super::{CLUSTER_WEIGHT, DistillPair};

/// `log sigmoid(z)`, differentiable and stable: `min(z, 0) - log(1 + exp(-|z|))`.
pub fn log_sigmoid(z: &Tensor) -> candle_core::Result<Tensor> {
    let min0 = (z - z.relu()?)?;
    min0 - (z.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// `L_ij` of the log-assignment at the given entries, as a vector.
pub(super) fn entries_at(
    dual: &Tensor,
    ls0: &Tensor,
    ls1: &Tensor,
    ij: &[(u32, u32)],
) -> Result<Tensor> {
    let m = dual.dim(1)?;
    let dev = dual.device();
    let flat: Vec<u32> = ij.iter().map(|&(i, j)| i * m as u32 + j).collect();
    let is: Vec<u32> = ij.iter().map(|&(i, _)| i).collect();
    let js: Vec<u32> = ij.iter().map(|&(_, j)| j).collect();
    let t = |v: Vec<u32>| Tensor::from_vec(v.clone(), v.len(), dev);
    let d = dual.flatten_all()?.index_select(&t(flat)?, 0)?;
    let a = ls0.flatten_all()?.index_select(&t(is)?, 0)?;
    let b = ls1.flatten_all()?.index_select(&t(js)?, 0)?;
    Ok(((d + a)? + b)?)
}

pub(super) fn mean_neg(v: &Tensor) -> Result<Option<Tensor>> {
    if v.dim(0)? == 0 {
        return Ok(None);
    }
    Ok(Some(v.mean_all()?.neg()?))
}

pub(super) fn zero(like: &Tensor) -> Result<Tensor> {
    Ok(Tensor::zeros((), like.dtype(), like.device())?)
}

/// LightGlue's NLL of one layer's output under ground-truth labels (balance 0.5).
pub fn gt_loss(dual: &Tensor, z0: &Tensor, z1: &Tensor, l: &Labels) -> Result<Tensor> {
    let (ls0, ls1) = (log_sigmoid(z0)?, log_sigmoid(z1)?);
    let ij: Vec<(u32, u32)> = l
        .matches
        .iter()
        .map(|&(i, j)| (i as u32, j as u32))
        .collect();
    let pos = mean_neg(&entries_at(dual, &ls0, &ls1, &ij)?)?;
    let dev = dual.device();
    let pick = |z: &Tensor, idx: &[usize]| -> Result<Option<Tensor>> {
        let v: Vec<u32> = idx.iter().map(|&i| i as u32).collect();
        let t = Tensor::from_vec(v, idx.len(), dev)?;
        mean_neg(&log_sigmoid(&z.flatten_all()?.neg()?)?.index_select(&t, 0)?)
    };
    let negs: Vec<Tensor> = [pick(z0, &l.unmatched0)?, pick(z1, &l.unmatched1)?]
        .into_iter()
        .flatten()
        .collect();
    let mut total = zero(dual)?;
    if let Some(p) = pos {
        total = (total + (p * 0.5)?)?;
    }
    if !negs.is_empty() {
        let k = negs.len() as f64;
        for n in negs {
            total = (total + (n * (0.5 / k))?)?;
        }
    }
    Ok(total)
}

/// Binary cross-entropy of logits `z` against probabilities `t` (same length), mean.
pub(super) fn bce_logits(z: &Tensor, t: &Tensor) -> Result<Tensor> {
    let z = z.flatten_all()?;
    let pos = (log_sigmoid(&z)? * t)?;
    let neg = (log_sigmoid(&z.neg()?)? * (t.neg()? + 1.0)?)?;
    Ok((pos + neg)?.mean_all()?.neg()?)
}

/// Distillation of one layer's output towards the teacher's assignment.
pub fn distill_loss(dual: &Tensor, z0: &Tensor, z1: &Tensor, t: &TeacherTargets) -> Result<Tensor> {
    let (ls0, ls1) = (log_sigmoid(z0)?, log_sigmoid(z1)?);
    let dev = dual.device();
    let dt = dual.dtype();
    let mut total = zero(dual)?;
    if !t.entries.is_empty() {
        let ij: Vec<(u32, u32)> = t.entries.iter().map(|&(i, j, _)| (i, j)).collect();
        let p: Vec<f32> = t.entries.iter().map(|e| e.2).collect();
        let mass: f32 = p.iter().sum();
        let w = Tensor::from_vec(p, ij.len(), dev)?.to_dtype(dt)?;
        let l = entries_at(dual, &ls0, &ls1, &ij)?;
        let pos = ((l * w)?.sum_all()?.neg()? / mass.max(1e-6) as f64)?;
        total = (total + (pos * 0.5)?)?;
    }
    let sig = |z: &[f32]| -> Result<Tensor> {
        let v: Vec<f32> = z.iter().map(|&z| 1.0 / (1.0 + (-z).exp())).collect();
        Ok(Tensor::from_vec(v, z.len(), dev)?.to_dtype(dt)?)
    };
    let b0 = bce_logits(z0, &sig(&t.z0)?)?;
    let b1 = bce_logits(z1, &sig(&t.z1)?)?;
    Ok((total + ((b0 + b1)? * 0.25)?)?)
}

/// Per token, the index it is matched to, or `None` for its dustbin.
type Predictions = Vec<Option<u32>>;

/// Each token's prediction from one layer's output: the column (row) of its row's (column's)
/// maximum of the log-assignment, or `None` when its dustbin is larger.
pub(super) fn predictions(o: &LayerOutput) -> Result<(Predictions, Predictions)> {
    let dual = o.dual.detach().to_dtype(DType::F32)?;
    let (n, m) = dual.dims2()?;
    let d: Vec<f32> = dual.flatten_all()?.to_vec1()?;
    let z0: Vec<f32> =
        o.z0.detach()
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
    let z1: Vec<f32> =
        o.z1.detach()
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
    let ls = crate::model::lightglue::log_sigmoid;
    let mut best0 = vec![(f32::NEG_INFINITY, None); n];
    let mut best1 = vec![(f32::NEG_INFINITY, None); m];
    for i in 0..n {
        best0[i] = (ls(-z0[i]), None);
    }
    for j in 0..m {
        best1[j] = (ls(-z1[j]), None);
    }
    for i in 0..n {
        for j in 0..m {
            let l = d[i * m + j] + ls(z0[i]) + ls(z1[j]);
            if l > best0[i].0 {
                best0[i] = (l, Some(j as u32));
            }
            if l > best1[j].0 {
                best1[j] = (l, Some(i as u32));
            }
        }
    }
    Ok((
        best0.into_iter().map(|b| b.1).collect(),
        best1.into_iter().map(|b| b.1).collect(),
    ))
}

/// Token-confidence loss of a forward pass: at every layer but the last, BCE of the token
/// heads against "this token's prediction equals the last layer's".
pub fn confidence_loss(out: &StudentOutput) -> Result<Tensor> {
    let last = out
        .layers
        .last()
        .ok_or_else(|| Error::InvalidInput("no layers".into()))?;
    let (f0, f1) = predictions(last)?;
    let mut total = zero(&last.dual)?;
    let mut count = 0usize;
    for o in &out.layers {
        let Some((c0, c1)) = &o.conf else { continue };
        let (p0, p1) = predictions(o)?;
        for (c, p, f) in [(c0, &p0, &f0), (c1, &p1, &f1)] {
            let t: Vec<f32> = p
                .iter()
                .zip(f)
                .map(|(a, b)| (a == b) as u8 as f32)
                .collect();
            let t = Tensor::from_vec(t, p.len(), c.device())?.to_dtype(c.dtype())?;
            total = (total + bce_logits(c, &t)?)?;
            count += 1;
        }
    }
    Ok((total / count.max(1) as f64)?)
}

/// The clustering loss of a forward pass: the mean over its cluster-attention calls (queries
/// and keys of self-attention, both images' vectors of cross-attention, every cluster layer).
/// A mean, not a sum: summed over the 30 calls of 6 layers, 0.1 x the loss would outweigh the
/// matching loss (about 2.6 against 0.4 at the start of a run).
pub fn cluster_loss(student: &Student, out: &StudentOutput) -> Result<Tensor> {
    let mut total = Tensor::zeros((), DType::F32, &Device::Cpu)?;
    if out.traces.is_empty() {
        return Ok(total);
    }
    for t in &out.traces {
        let (s, c) = &student.centers[&t.layer];
        let centers = match t.block {
            Block::SelfAttention => s,
            Block::CrossAttention => c,
        };
        total = (total + clustering_loss(&t.vectors, centers, &t.assignment)?)?;
    }
    Ok((total / out.traces.len() as f64)?)
}

/// The loss of one pair, and its parts (ground truth, distillation, confidence, clustering).
pub fn pair_loss(
    student: &Student,
    out: &StudentOutput,
    pair: &DistillPair,
    f0: &Features,
    f1: &Features,
) -> Result<(Tensor, [f64; 4])> {
    let labels = pair
        .h
        .as_ref()
        .map(|h| labels::label(&f0.keypoints, &f1.keypoints, h));
    let layers = out.layers.len() as f64;
    let mut gt = zero(&out.layers[0].dual)?;
    let mut di = gt.clone();
    for o in &out.layers {
        if let Some(l) = &labels {
            gt = (gt + gt_loss(&o.dual, &o.z0, &o.z1, l)?)?;
        }
        di = (di + distill_loss(&o.dual, &o.z0, &o.z1, &pair.teacher)?)?;
    }
    let (gt, di) = ((gt / layers)?, (di / layers)?);
    let conf = confidence_loss(out)?;
    let cl = cluster_loss(student, out)?;
    let total = (((&gt + &di)? + &conf)? + (&cl * CLUSTER_WEIGHT)?)?;
    let v = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
    Ok((total, [v(&gt)?, v(&di)?, v(&conf)?, v(&cl)?]))
}
