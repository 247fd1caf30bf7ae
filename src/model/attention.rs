//! Multi-head attention and the attentional message-passing layer (paper eq. 3).
//!
//! `CA(Fa, Fb) = Fa + MLP(Fa (+) Att(Fa, Fb))`, `Att = softmax(Q K^T / sqrt(d_head)) V`, with
//! `SA(F) = CA(F, F)`. The same [`AttentionalLayer`] serves the complete graphs (self or cross)
//! and, with a set of cluster centers, the cluster graphs of `cluster.rs`.
//!
//! Memory bound of the complete attention: queries are processed in `chunks` slices, so the score
//! scratch of one call is `heads x ceil(n / chunks) x m` floats (plus the same again for the
//! softmax output), instead of `heads x n x m`.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

use super::config::AttentionKind;
use super::encoder::Mlp;
use super::ops::contiguous_f32;
use super::{dense, ops};
use crate::kernels::attention::{self as fused, Segment, Shape};

/// How one attention call runs: query chunks of the plain path, and the implementation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttentionMode {
    pub query_chunks: usize,
    pub kind: AttentionKind,
}

impl AttentionMode {
    pub fn plain(query_chunks: usize) -> Self {
        Self {
            query_chunks,
            kind: AttentionKind::Plain,
        }
    }

    /// Whether the fused kernel serves these tensors (f32 on the CPU; with or without
    /// gradients, since the kernel has a backward).
    pub fn use_fused(&self, q: &Tensor, k: &Tensor, v: &Tensor) -> bool {
        self.kind == AttentionKind::Fused
            && q.device().is_cpu()
            && [q, k, v]
                .iter()
                .all(|t| t.dtype() == candle_core::DType::F32)
    }
}

/// Fused multi-head attention of (n, d) queries on (m, d) keys and values over `segments`,
/// returning (n, d) messages before the merge projection.
pub fn fused_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    segments: &[Segment],
) -> Result<Tensor> {
    let op = FusedAttentionOp {
        heads,
        segments: segments.to_vec(),
        lse: std::sync::Mutex::new(None),
    };
    let op: Box<dyn candle_core::CustomOp3 + Send + Sync> = Box::new(op);
    q.contiguous()?
        .apply_op3_arc(&k.contiguous()?, &v.contiguous()?, std::sync::Arc::new(op))
}

/// The fused kernel as a candle operation with a backward pass. The forward keeps the row
/// log-sum-exps for the backward.
struct FusedAttentionOp {
    heads: usize,
    segments: Vec<Segment>,
    lse: std::sync::Mutex<Option<Vec<f32>>>,
}

impl FusedAttentionOp {
    /// The kernel's sizes for `nq` queries, `nk` keys and rows of `d` values.
    fn shape(&self, nq: usize, nk: usize, d: usize) -> Shape {
        Shape {
            nq,
            nk,
            heads: self.heads,
            dh: d / self.heads,
        }
    }
}

impl candle_core::CustomOp3 for FusedAttentionOp {
    fn name(&self) -> &'static str {
        "fused-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (nq, d) = l1.shape().dims2()?;
        let nk = l2.shape().dims2()?.0;
        if l3.shape().dims2()? != (nk, d) || l2.shape().dims2()?.1 != d {
            candle_core::bail!("fused attention: q, k, v shapes do not agree");
        }
        let (q, k, v) = (
            contiguous_f32(s1, l1, "fused attention")?,
            contiguous_f32(s2, l2, "fused attention")?,
            contiguous_f32(s3, l3, "fused attention")?,
        );
        let (out, lse) = fused::attention_with_lse(q, k, v, self.shape(nq, nk, d), &self.segments);
        *self.lse.lock().expect("lse lock") = Some(lse);
        Ok((candle_core::CpuStorage::F32(out), (nq, d).into()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (nq, d) = q.dims2()?;
        let nk = k.dim(0)?;
        let saved = self.lse.lock().expect("lse lock").clone();
        // The inputs are read in place (no copies); the forward's row statistics are reused.
        let (dq, dk, dv) = ops::with_cpu_slice(q, |qv| {
            ops::with_cpu_slice(k, |kv| {
                ops::with_cpu_slice(v, |vv| {
                    ops::with_cpu_slice(res, |ov| {
                        ops::with_cpu_slice(grad_res, |gv| {
                            let lse = saved.unwrap_or_else(|| {
                                let segs = &self.segments;
                                fused::attention_with_lse(qv, kv, vv, self.shape(nq, nk, d), segs).1
                            });
                            fused::attention_backward(
                                qv,
                                kv,
                                vv,
                                ov,
                                gv,
                                &lse,
                                self.shape(nq, nk, d),
                                &self.segments,
                            )
                        })
                    })
                })
            })
        })?????;
        let dev = q.device();
        Ok((
            Some(Tensor::from_vec(dq, (nq, d), dev)?),
            Some(Tensor::from_vec(dk, (nk, d), dev)?),
            Some(Tensor::from_vec(dv, (nk, d), dev)?),
        ))
    }
}

/// Query, key, value and merge projections of one multi-head attention.
#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    pub(crate) q: Linear,
    pub(crate) k: Linear,
    pub(crate) v: Linear,
    merge: Linear,
    heads: usize,
}

impl MultiHeadAttention {
    pub fn new(dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q: linear(dim, dim, vb.pp("q"))?,
            k: linear(dim, dim, vb.pp("k"))?,
            v: linear(dim, dim, vb.pp("v"))?,
            merge: linear(dim, dim, vb.pp("merge"))?,
            heads,
        })
    }

    pub fn heads(&self) -> usize {
        self.heads
    }

    /// (n, d) -> (heads, n, d_head), contiguous.
    pub(crate) fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (n, d) = x.dims2()?;
        x.reshape((n, self.heads, d / self.heads))?
            .transpose(0, 1)?
            .contiguous()
    }

    /// (heads, n, d_head) -> (n, d).
    pub(crate) fn merge_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (h, n, dh) = x.dims3()?;
        x.transpose(0, 1)?.contiguous()?.reshape((n, h * dh))
    }

    /// Output projection of the concatenated heads.
    pub(crate) fn merge(&self, x: &Tensor) -> Result<Tensor> {
        dense::linear(&self.merge, x)
    }

    /// Full message of queries `x` (n, d) attending to `source` (m, d).
    pub fn forward(&self, x: &Tensor, source: &Tensor, mode: AttentionMode) -> Result<Tensor> {
        let q = dense::linear(&self.q, x)?;
        let k = dense::linear(&self.k, source)?;
        let v = dense::linear(&self.v, source)?;
        let o = if mode.use_fused(&q, &k, &v) {
            let all = Segment {
                q_start: 0,
                q_len: q.dim(0)?,
                k_start: 0,
                k_len: k.dim(0)?,
            };
            fused_attention(&q, &k, &v, self.heads, &[all])?
        } else {
            let (q, k, v) = (
                self.split_heads(&q)?,
                self.split_heads(&k)?,
                self.split_heads(&v)?,
            );
            self.merge_heads(&attend_chunked(&q, &k, &v, mode.query_chunks)?)?
        };
        self.merge(&o)
    }
}

/// softmax(q k^T / sqrt(d_head)) v for q (h, n, dh), k and v (h, m, dh); queries in `chunks`.
pub fn attend_chunked(q: &Tensor, k: &Tensor, v: &Tensor, chunks: usize) -> Result<Tensor> {
    let (_, n, dh) = q.dims3()?;
    let q = (q * (1.0 / (dh as f64).sqrt()))?;
    let kt = k.transpose(1, 2)?;
    let step = n.div_ceil(chunks.max(1)).max(1);
    let mut out = Vec::with_capacity(chunks);
    let mut start = 0;
    while start < n {
        let len = step.min(n - start);
        let qc = q.narrow(1, start, len)?;
        let p = ops::softmax_last(&qc.matmul(&kt)?)?;
        out.push(p.matmul(v)?);
        start += len;
    }
    if out.len() == 1 {
        Ok(out.pop().expect("one chunk"))
    } else {
        Tensor::cat(&out, 1)
    }
}

/// One message-passing layer: attention plus the residual MLP update.
#[derive(Debug, Clone)]
pub struct AttentionalLayer {
    pub attn: MultiHeadAttention,
    mlp: Mlp,
}

impl AttentionalLayer {
    pub fn new(dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            attn: MultiHeadAttention::new(dim, heads, vb.pp("attn"))?,
            mlp: Mlp::new(&[2 * dim, 2 * dim, dim], true, vb.pp("mlp"))?,
        })
    }

    /// The residual update for `x` given its attention message.
    pub fn update(&self, x: &Tensor, message: &Tensor) -> Result<Tensor> {
        x + self.mlp.forward(&Tensor::cat(&[x, message], D::Minus1)?)?
    }

    /// `x` updated by attending to `source` on the complete graph.
    pub fn forward(&self, x: &Tensor, source: &Tensor, mode: AttentionMode) -> Result<Tensor> {
        let m = self.attn.forward(x, source, mode)?;
        self.update(x, &m)
    }
}
