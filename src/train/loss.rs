//! The paper's losses: the matching NLL (eq. 9) and the clustering loss of every stage.
//!
//! Eq. 9 writes the three sums multiplied by the set sizes; we read that as the normalization it
//! is meant to be, a mean over each set: `L_m = -mean_{(i,j) in M} P_ij
//! - mean_{i in Ma} P_{i,m+1} - mean_{j in Mb} P_{n+1,j}` (an empty set contributes 0).

use candle_core::{Result, Tensor};

use crate::data::labels::Labels;
use crate::model::ForwardOutput;
use crate::model::cluster::clustering_loss;
use crate::model::matcher::MatcherNet;

/// Weight of the clustering loss (gamma in eq. 11).
pub const CLUSTER_WEIGHT: f64 = 0.1;

fn mean_at(flat: &Tensor, idx: &[u32]) -> Result<Option<Tensor>> {
    if idx.is_empty() {
        return Ok(None);
    }
    let t = Tensor::from_slice(idx, idx.len(), flat.device())?;
    Ok(Some(flat.index_select(&t, 0)?.mean_all()?.neg()?))
}

/// Matching loss of a log-assignment (n + 1, m + 1) under `labels`.
pub fn matching_loss(log_assignment: &Tensor, labels: &Labels) -> Result<Tensor> {
    let (n1, m1) = log_assignment.dims2()?;
    let (n, m) = (n1 - 1, m1 - 1);
    let flat = log_assignment.flatten_all()?;
    let at = |i: usize, j: usize| (i * m1 + j) as u32;
    let parts = [
        mean_at(
            &flat,
            &labels
                .matches
                .iter()
                .map(|&(i, j)| at(i, j))
                .collect::<Vec<_>>(),
        )?,
        mean_at(
            &flat,
            &labels
                .unmatched0
                .iter()
                .map(|&i| at(i, m))
                .collect::<Vec<_>>(),
        )?,
        mean_at(
            &flat,
            &labels
                .unmatched1
                .iter()
                .map(|&j| at(n, j))
                .collect::<Vec<_>>(),
        )?,
    ];
    let mut total = Tensor::zeros((), log_assignment.dtype(), log_assignment.device())?;
    for p in parts.into_iter().flatten() {
        total = (total + p)?;
    }
    Ok(total)
}

/// Clustering loss summed over the cluster layers of a forward pass (queries and keys).
pub fn total_clustering_loss(net: &MatcherNet, out: &ForwardOutput) -> Result<Tensor> {
    let dev = out.log_assignment.device();
    let mut total = Tensor::zeros((), out.log_assignment.dtype(), dev)?;
    for (t, layer) in out.traces.iter().zip(&net.cluster) {
        let q = clustering_loss(&t.queries, &layer.centers, &t.query_assignment)?;
        let k = clustering_loss(&t.keys, &layer.centers, &t.key_assignment)?;
        total = (total + q + k)?;
    }
    Ok(total)
}

/// The total loss of eq. 11: matching loss plus 0.1 x the clustering losses.
pub fn total_loss(net: &MatcherNet, out: &ForwardOutput, labels: &Labels) -> Result<Tensor> {
    matching_loss(&out.log_assignment, labels)?
        + (total_clustering_loss(net, out)? * CLUSTER_WEIGHT)?
}
