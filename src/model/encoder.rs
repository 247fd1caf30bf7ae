//! Keypoint encoder (paper eq. 2): KE(I) = D + MLP(K (+) C).
//!
//! Keypoints are normalized as in SuperGlue, `(k - center) / (0.7 * max(w, h))`, concatenated
//! with their detector score, and lifted by an MLP to the descriptor width. Descriptors whose
//! size differs from the network width (SIFT's 128 into d = 256) are first projected linearly.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};

use super::dense;

/// A multi-layer perceptron: Linear, then LayerNorm and ReLU before every layer but the last.
///
/// The paper follows SuperGlue with batch normalization; we use layer normalization, which does
/// not depend on the other pairs of a batch and behaves identically in training and inference.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
    norms: Vec<(Tensor, Tensor)>,
}

impl Mlp {
    /// `channels` = [input, hidden..., output]. `zero_last_bias` starts the last layer's bias at
    /// zero (SuperGlue's choice for the encoder and the message MLPs).
    pub fn new(channels: &[usize], zero_last_bias: bool, vb: VarBuilder) -> Result<Self> {
        let mut layers = Vec::new();
        let mut norms = Vec::new();
        let n = channels.len() - 1;
        for i in 0..n {
            let vbi = vb.pp(format!("layers.{i}"));
            let lin = if i == n - 1 && zero_last_bias {
                let w = vbi.get_with_hints(
                    (channels[i + 1], channels[i]),
                    "weight",
                    candle_nn::init::DEFAULT_KAIMING_NORMAL,
                )?;
                let b = vbi.get_with_hints(channels[i + 1], "bias", candle_nn::Init::Const(0.))?;
                Linear::new(w, Some(b))
            } else {
                linear(channels[i], channels[i + 1], vbi)?
            };
            layers.push(lin);
            if i < n - 1 {
                let vbn = vb.pp(format!("norms.{i}"));
                norms.push((
                    vbn.get_with_hints(channels[i + 1], "weight", candle_nn::Init::Const(1.))?,
                    vbn.get_with_hints(channels[i + 1], "bias", candle_nn::Init::Const(0.))?,
                ));
            }
        }
        Ok(Self { layers, norms })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            x = dense::linear(l, &x)?;
            if let Some((g, b)) = self.norms.get(i) {
                x = dense::layer_norm_relu(&x, g, b)?;
            }
        }
        Ok(x)
    }
}

/// Keypoint (+ score) encoder with the optional descriptor projection.
#[derive(Debug, Clone)]
pub struct KeypointEncoder {
    mlp: Mlp,
    descriptor_proj: Option<Linear>,
}

impl KeypointEncoder {
    pub fn new(
        descriptor_dim: usize,
        dim: usize,
        hidden: &[usize],
        vb: VarBuilder,
    ) -> Result<Self> {
        let mut channels = vec![3];
        channels.extend_from_slice(hidden);
        channels.push(dim);
        let mlp = Mlp::new(&channels, true, vb.pp("kenc"))?;
        let descriptor_proj = if descriptor_dim != dim {
            Some(linear(descriptor_dim, dim, vb.pp("desc_proj"))?)
        } else {
            None
        };
        Ok(Self {
            mlp,
            descriptor_proj,
        })
    }

    /// `keypoints` (n, 2) in pixels, `scores` (n,), `descriptors` (n, descriptor_dim), and the
    /// image size (width, height). Returns (n, dim).
    pub fn forward(
        &self,
        keypoints: &Tensor,
        scores: &Tensor,
        descriptors: &Tensor,
        image_size: (u32, u32),
    ) -> Result<Tensor> {
        let kn = normalize_keypoints(keypoints, image_size)?;
        let input = Tensor::cat(&[&kn, &scores.unsqueeze(1)?], 1)?;
        let d = match &self.descriptor_proj {
            Some(p) => dense::linear(p, descriptors)?,
            None => descriptors.clone(),
        };
        d + self.mlp.forward(&input)?
    }
}

/// SuperGlue's keypoint normalization: centered and divided by 0.7 x the longer side.
pub fn normalize_keypoints(keypoints: &Tensor, (w, h): (u32, u32)) -> Result<Tensor> {
    let (w, h) = (w as f64, h as f64);
    let scale = 0.7 * w.max(h).max(1.0);
    let center = Tensor::new(&[[(w / 2.0) as f32, (h / 2.0) as f32]], keypoints.device())?
        .to_dtype(keypoints.dtype())?;
    keypoints.broadcast_sub(&center)? / scale
}
