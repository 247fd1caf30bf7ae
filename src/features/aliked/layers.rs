//! ALIKED's layers on the convolution blocks of `features::conv`: convolutions with their
//! weights, batch norms, SELU, the deformable 3 x 3 convolution and the residual blocks.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use crate::error::Result;
use crate::features::conv::{
    DIRECT_MAX_COUT, Map, RowConv, SHIFTED_MIN_CIN, blocked_available, conv_direct, conv_same,
    conv_shifted, gemm,
};
use crate::kernels::SendPtr;
use crate::weights;

/// A convolution's weights, `cout x (cin k k)` row-major, and its bias (zeros when it has none).
#[derive(Debug, Clone)]
pub(super) struct Conv {
    pub(super) weight: Vec<f32>,
    /// The same weights as a tensor, for the banded im2col path of inputs of few channels.
    pub(super) tensor: Tensor,
    pub(super) bias: Vec<f32>,
    pub(super) cin: usize,
    pub(super) cout: usize,
    pub(super) k: usize,
}

impl Conv {
    pub(super) fn load(
        map: &HashMap<String, Tensor>,
        name: &str,
        cin: usize,
        cout: usize,
        k: usize,
        bias: bool,
    ) -> Result<Self> {
        let w = weights::get(map, &format!("{name}.weight"), &[cout, cin, k, k])?;
        let weight: Vec<f32> = w.flatten_all()?.to_vec1()?;
        let bias = if bias {
            weights::get(map, &format!("{name}.bias"), &[cout])?.to_vec1()?
        } else {
            vec![0.0; cout]
        };
        Ok(Self {
            tensor: Tensor::from_slice(&weight, (cout, cin * k * k), &Device::Cpu)?,
            weight,
            bias,
            cin,
            cout,
            k,
        })
    }

    /// A 1x1 convolution's output pixel-major (`h x w x cout`), plus bias.
    pub(super) fn forward_pixel_major(&self, x: &Map) -> Map {
        assert_eq!(
            (self.k, x.c),
            (1, self.cin),
            "a 1x1 convolution of its input"
        );
        let n = x.h * x.w;
        let mut data: Vec<f32> = (0..n).flat_map(|_| self.bias.iter().copied()).collect();
        if n > 0 && self.cin > 0 {
            // SAFETY: data is n x cout (row stride cout); the input's element (p, ci) is
            // x.data[ci n + p] (rs 1, cs n) and the weights' (ci, co) weight[co cin + ci]
            // (rs 1, cs cin), inside their cin n and cout cin values.
            unsafe {
                crate::kernels::gemm::matmul_on(
                    (n, self.cout, self.cin),
                    data.as_mut_ptr(),
                    self.cout,
                    true,
                    (x.data.as_ptr(), 1, n),
                    (self.weight.as_ptr(), 1, self.cin),
                    true,
                );
            }
        }
        Map {
            c: self.cout,
            h: x.h,
            w: x.w,
            data,
        }
    }

    /// The "same" convolution (zero padding `k / 2`, stride 1) plus bias.
    pub(super) fn forward(&self, x: &Map) -> Result<Map> {
        debug_assert_eq!(x.c, self.cin);
        if self.k == 1 {
            let n = x.h * x.w;
            let mut data: Vec<f32> = self
                .bias
                .iter()
                .flat_map(|&b| std::iter::repeat_n(b, n))
                .collect();
            gemm(
                &mut data,
                &self.weight,
                &x.data,
                (self.cout, n, self.cin),
                true,
                true,
            );
            return Ok(Map {
                c: self.cout,
                h: x.h,
                w: x.w,
                data,
            });
        }
        if self.cout <= DIRECT_MAX_COUT {
            return Ok(conv_direct(x, &self.weight, &self.bias, self.cout, self.k));
        }
        if self.cin >= SHIFTED_MIN_CIN {
            return Ok(conv_shifted(
                &[x],
                None,
                &self.weight,
                &self.bias,
                self.cout,
                self.k,
            ));
        }
        conv_same(x, &self.tensor, &self.bias, self.cout, self.k)
    }
}

/// Batch norm with running statistics, as `scale x + shift` per channel.
#[derive(Debug, Clone)]
pub(super) struct Norm {
    pub(super) scale: Vec<f32>,
    pub(super) shift: Vec<f32>,
}

impl Norm {
    pub(super) fn load(map: &HashMap<String, Tensor>, name: &str, c: usize) -> Result<Self> {
        let get = |p: &str| -> Result<Vec<f32>> {
            Ok(weights::get(map, &format!("{name}.{p}"), &[c])?.to_vec1()?)
        };
        let (w, b, mean, var) = (
            get("weight")?,
            get("bias")?,
            get("running_mean")?,
            get("running_var")?,
        );
        let scale: Vec<f32> = w
            .iter()
            .zip(&var)
            .map(|(w, v)| w / (v + 1e-5).sqrt())
            .collect();
        let shift = b
            .iter()
            .zip(&mean)
            .zip(&scale)
            .map(|((b, m), s)| b - m * s)
            .collect();
        Ok(Self { scale, shift })
    }

    /// Normalizes a row of channel `c` in place (as [`Norm::apply`]), then SELU when `gate`.
    fn apply_row(&self, c: usize, row: &mut [f32], gate: bool) {
        let (s, t) = (self.scale[c], self.shift[c]);
        for v in row.iter_mut() {
            *v = *v * s + t;
        }
        if gate {
            selu_inplace(row);
        }
    }

    /// Normalizes `x` in place, then SELU when `gate`.
    pub(super) fn apply(&self, x: &mut Map, gate: bool) {
        let plane = x.h * x.w;
        x.data
            .par_chunks_mut(plane.max(1))
            .enumerate()
            .for_each(|(c, ch)| {
                let (s, t) = (self.scale[c], self.shift[c]);
                for v in ch.iter_mut() {
                    *v = *v * s + t;
                }
                if gate {
                    selu_inplace(ch);
                }
            });
    }
}

pub(super) use crate::kernels::selu_inplace;

/// SELU of a slice, in parallel chunks.
pub(super) fn selu_par(x: &mut [f32]) {
    x.par_chunks_mut(1 << 14).for_each(selu_inplace);
}

pub(super) fn selu_map(x: &mut Map) {
    selu_par(&mut x.data);
}

/// A 3x3 deformable convolution (torchvision's `deform_conv2d`, one offset group, no mask, no
/// bias, stride 1, padding 1): the offsets (dy, dx per tap) come from a plain 3x3 convolution of
/// the input; each tap samples the input bilinearly at its shifted position (zero outside), and
/// the samples are multiplied by the weights as one GEMM.
#[derive(Debug, Clone)]
pub(super) struct Deformable {
    pub(super) offset: Conv,
    pub(super) weight: Vec<f32>,
    pub(super) cin: usize,
    pub(super) cout: usize,
}

impl Deformable {
    pub(super) fn forward(&self, x: &Map) -> Result<Map> {
        let (h, w) = (x.h, x.w);
        let n = h * w;
        let mut off = self.offset.forward(x)?;
        let max_offset = h.max(w) as f32 / 4.0;
        off.data
            .par_iter_mut()
            .for_each(|v| *v = v.clamp(-max_offset, max_offset));
        // Each tap's bilinear corners and weights at every pixel, once for all channels.
        let taps: Vec<DeformTaps> = (0..9)
            .into_par_iter()
            .map(|tap| {
                let (ky, kx) = (tap / 3, tap % 3);
                let dy = &off.data[2 * tap * n..(2 * tap + 1) * n];
                let dx = &off.data[(2 * tap + 1) * n..(2 * tap + 2) * n];
                DeformTaps::new(h, w, |p| {
                    let (y, xx) = (p / w, p % w);
                    (
                        (y + ky) as f32 - 1.0 + dy[p],
                        (xx + kx) as f32 - 1.0 + dx[p],
                    )
                })
            })
            .collect();
        // Columns (cin 9) x (h w): row c * 9 + tap, tap = ky * 3 + kx, as the weights.
        let mut cols = vec![0f32; self.cin * 9 * n];
        let rows: Vec<&mut [f32]> = cols.chunks_mut(n).collect();
        rows.into_par_iter().enumerate().for_each(|(row, dst)| {
            let (c, tap) = (row / 9, row % 9);
            taps[tap].sample(&x.data[c * n..(c + 1) * n], dst);
        });
        let mut data = vec![0f32; self.cout * n];
        gemm(
            &mut data,
            &self.weight,
            &cols,
            (self.cout, n, self.cin * 9),
            false,
            true,
        );
        Ok(Map {
            c: self.cout,
            h,
            w,
            data,
        })
    }
}

/// One tap of a deformable convolution at every pixel of an `h x w` map: the four bilinear
/// corners (flat indices) and their weights, as [`sample_deform`] computes them, with a corner
/// outside the map given weight 0 (and index 0), so that sampling a channel is four gathers and
/// the same sums in the same order: bit for bit [`sample_deform`]'s values.
pub(super) struct DeformTaps {
    index: Vec<[u32; 4]>,
    weight: Vec<[f32; 4]>,
}

impl DeformTaps {
    /// The taps at the points `at(p) = (y, x)` of the pixels `p < h w`.
    pub(super) fn new(h: usize, w: usize, at: impl Fn(usize) -> (f32, f32)) -> Self {
        let n = h * w;
        assert!(n <= u32::MAX as usize, "a deformable map of {n} pixels");
        let mut index = vec![[0u32; 4]; n];
        let mut weight = vec![[0f32; 4]; n];
        for p in 0..n {
            let (y, x) = at(p);
            if y <= -1.0 || y >= h as f32 || x <= -1.0 || x >= w as f32 {
                continue;
            }
            let (y0, x0) = (y.floor(), x.floor());
            let (ly, lx) = (y - y0, x - x0);
            let (hy, hx) = (1.0 - ly, 1.0 - lx);
            let (y0, x0) = (y0 as isize, x0 as isize);
            let corners = [(y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)];
            let ws = [hy * hx, hy * lx, ly * hx, ly * lx];
            for (k, ((yy, xx), wk)) in corners.into_iter().zip(ws).enumerate() {
                if yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < w {
                    index[p][k] = (yy as usize * w + xx as usize) as u32;
                    weight[p][k] = wk;
                }
            }
        }
        Self { index, weight }
    }

    /// `dst[p]` = the plane (`h w` values) sampled at pixel p's point.
    pub(super) fn sample(&self, plane: &[f32], dst: &mut [f32]) {
        for ((d, i), wt) in dst.iter_mut().zip(&self.index).zip(&self.weight) {
            let v = |k: usize| plane[i[k] as usize];
            *d = wt[0] * v(0) + wt[1] * v(1) + wt[2] * v(2) + wt[3] * v(3);
        }
    }
}

/// torchvision's `bilinear_interpolate` of deformable convolution: zero when the point is a
/// pixel or more outside, corners outside the map count as zero.
#[inline]
#[cfg(test)]
pub(super) fn sample_deform(plane: &[f32], h: usize, w: usize, y: f32, x: f32) -> f32 {
    if y <= -1.0 || y >= h as f32 || x <= -1.0 || x >= w as f32 {
        return 0.0;
    }
    let (y0, x0) = (y.floor(), x.floor());
    let (ly, lx) = (y - y0, x - x0);
    let (hy, hx) = (1.0 - ly, 1.0 - lx);
    let (y0, x0) = (y0 as isize, x0 as isize);
    let at = |yy: isize, xx: isize| -> f32 {
        if yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < w {
            plane[yy as usize * w + xx as usize]
        } else {
            0.0
        }
    };
    hy * hx * at(y0, x0)
        + hy * lx * at(y0, x0 + 1)
        + ly * hx * at(y0 + 1, x0)
        + ly * lx * at(y0 + 1, x0 + 1)
}

/// PyTorch's `grid_sample(mode="bilinear", padding_mode="zeros", align_corners=True)` of one
/// plane at pixel coordinates (ix, iy), in its order of operations.
#[inline]
pub(super) fn grid_sample(plane: &[f32], h: usize, w: usize, ix: f32, iy: f32) -> f32 {
    let (x0, y0) = (ix.floor(), iy.floor());
    let (x1, y1) = (x0 + 1.0, y0 + 1.0);
    let nw = (x1 - ix) * (y1 - iy);
    let ne = (ix - x0) * (y1 - iy);
    let sw = (x1 - ix) * (iy - y0);
    let se = (ix - x0) * (iy - y0);
    let at = |yy: f32, xx: f32| -> f32 {
        if yy >= 0.0 && xx >= 0.0 && yy < h as f32 && xx < w as f32 {
            plane[yy as usize * w + xx as usize]
        } else {
            0.0
        }
    };
    at(y0, x0) * nw + at(y0, x1) * ne + at(y1, x0) * sw + at(y1, x1) * se
}

/// A 3x3 convolution of a residual block: plain or deformable.
#[derive(Debug, Clone)]
pub(super) enum Conv3 {
    Plain(Conv),
    Deformable(Deformable),
}

impl Conv3 {
    pub(super) fn load(
        map: &HashMap<String, Tensor>,
        name: &str,
        cin: usize,
        cout: usize,
        deformable: bool,
    ) -> Result<Self> {
        if !deformable {
            return Ok(Self::Plain(Conv::load(map, name, cin, cout, 3, false)?));
        }
        let regular = Conv::load(map, &format!("{name}.regular_conv"), cin, cout, 3, false)?;
        Ok(Self::Deformable(Deformable {
            offset: Conv::load(map, &format!("{name}.offset_conv"), cin, 18, 3, true)?,
            weight: regular.weight,
            cin,
            cout,
        }))
    }

    pub(super) fn forward(&self, x: &Map) -> Result<Map> {
        match self {
            Self::Plain(c) => c.forward(x),
            Self::Deformable(d) => d.forward(x),
        }
    }
}

/// `conv -> BN -> SELU -> conv -> BN`, plus the 1x1-convolved input (the residual block), then
/// SELU; without the residual (the first block) the second BN is followed by SELU directly.
#[derive(Debug, Clone)]
pub(super) struct Block {
    pub(super) conv1: Conv3,
    pub(super) bn1: Norm,
    pub(super) conv2: Conv3,
    pub(super) bn2: Norm,
    pub(super) downsample: Option<Conv>,
}

impl Block {
    pub(super) fn load(
        map: &HashMap<String, Tensor>,
        name: &str,
        cin: usize,
        cout: usize,
        residual: bool,
        deformable: bool,
    ) -> Result<Self> {
        Ok(Self {
            conv1: Conv3::load(map, &format!("{name}.conv1"), cin, cout, deformable)?,
            bn1: Norm::load(map, &format!("{name}.bn1"), cout)?,
            conv2: Conv3::load(map, &format!("{name}.conv2"), cout, cout, deformable)?,
            bn2: Norm::load(map, &format!("{name}.bn2"), cout)?,
            downsample: match residual {
                true => Some(Conv::load(
                    map,
                    &format!("{name}.downsample"),
                    cin,
                    cout,
                    1,
                    true,
                )?),
                false => None,
            },
        })
    }

    pub(super) fn forward(&self, x: &Map) -> Result<Map> {
        if let (Conv3::Plain(c1), Conv3::Plain(c2)) = (&self.conv1, &self.conv2)
            && c1.k == 3
            && c2.k == 3
            && blocked_available()
        {
            return Ok(self.forward_banded(x, c1, c2));
        }
        self.forward_layers(x)
    }

    /// [`Block::forward`] a layer at a time over the whole map (deformable blocks; CPUs
    /// without AVX-512).
    pub(super) fn forward_layers(&self, x: &Map) -> Result<Map> {
        let mut y = crate::timings::stage("conv1", || self.conv1.forward(x))?;
        crate::timings::stage("bn1", || self.bn1.apply(&mut y, true));
        let mut y = crate::timings::stage("conv2", || self.conv2.forward(&y))?;
        let _rest = crate::timings::Stage::start("bn2 residual");
        match &self.downsample {
            None => self.bn2.apply(&mut y, true),
            Some(d) => {
                self.bn2.apply(&mut y, false);
                let identity = d.forward(x)?;
                y.data
                    .par_chunks_mut(1 << 14)
                    .zip(identity.data.par_chunks(1 << 14))
                    .for_each(|(v, i)| {
                        v.iter_mut().zip(i).for_each(|(v, i)| *v += i);
                        selu_inplace(v);
                    });
            }
        }
        Ok(y)
    }
}

/// Output rows per band of [`Block::forward_banded`]. On blocks 1 and 2 of the two 8 Mpx photos
/// at 1024 x 768 (5 alternating rounds), 8 and 16 ran alike and 4 slower (docs/speed.md).
const BAND_ROWS: usize = 8;

impl Block {
    /// [`Block::forward`] of a block of two plain 3x3 convolutions, band by band of
    /// [`BAND_ROWS`] output rows: each band's input rows (two more on each side), its first
    /// convolution's rows (one more on each side, zero outside the map: the second
    /// convolution's padding), normalized and activated, and its output rows stay in per-task
    /// buffers a few hundred kB large, so that only the block's input and output cross
    /// memory. The same sums as [`RowConv::row`] of whole maps: each band recomputes its
    /// first convolution's two border rows.
    fn forward_banded(&self, x: &Map, c1: &Conv, c2: &Conv) -> Map {
        let (cin, h, w) = (x.c, x.h, x.w);
        let (mid_c, cout) = (c1.cout, c2.cout);
        let conv1 = RowConv::new(&c1.weight, &c1.bias, cin, mid_c, 3);
        let conv2 = RowConv::new(&c2.weight, &c2.bias, mid_c, cout, 3);
        let down = self
            .downsample
            .as_ref()
            .map(|d| RowConv::new(&d.weight, &d.bias, cin, cout, 1));
        let b = BAND_ROWS;
        let wp = w + 2;
        // Per task: the input rows y0 - 2 .. y0 + b + 2 and the first convolution's rows
        // y0 - 1 .. y0 + b + 1, each zero-padded by one column on both sides (columns 0 and
        // w + 1 are never written), and the band's output.
        let (cs_in, cs_mid, cs_out) = ((b + 4) * wp, (b + 2) * wp, b * w);
        let off1 = conv1.offsets(wp, cs_in);
        let off2 = conv2.offsets(wp, cs_mid);
        let off_down = down.as_ref().map(|d| d.offsets(wp, cs_in));
        let mut out = vec![0f32; cout * h * w];
        let out_ptr = SendPtr(out.as_mut_ptr());
        let row_of =
            |y0: usize, r: usize, above: usize| (y0 + r).checked_sub(above).filter(|&y| y < h);
        (0..h.div_ceil(b)).into_par_iter().for_each_init(
            || {
                (
                    vec![0f32; cin * cs_in],
                    vec![0f32; mid_c * cs_mid],
                    vec![0f32; cout * cs_out],
                    vec![0f32; cout * w],
                )
            },
            |(input, mid, band, identity), bi| {
                let y0 = bi * b;
                let rows = b.min(h - y0);
                for ci in 0..cin {
                    for r in 0..rows + 4 {
                        let d = &mut input[ci * cs_in + r * wp + 1..][..w];
                        match row_of(y0, r, 2) {
                            Some(y) => d.copy_from_slice(&x.data[(ci * h + y) * w..][..w]),
                            None => d.fill(0.0),
                        }
                    }
                }
                for r in 0..rows + 2 {
                    if row_of(y0, r, 1).is_none() {
                        for co in 0..mid_c {
                            mid[co * cs_mid + r * wp + 1..][..w].fill(0.0);
                        }
                        continue;
                    }
                    conv1.row(input, &off1, r * wp, w, &mut mid[r * wp + 1..], cs_mid);
                    for co in 0..mid_c {
                        self.bn1
                            .apply_row(co, &mut mid[co * cs_mid + r * wp + 1..][..w], true);
                    }
                }
                for r in 0..rows {
                    conv2.row(mid, &off2, r * wp, w, &mut band[r * w..], cs_out);
                    if let (Some(d), Some(off)) = (&down, &off_down) {
                        // The 1x1 convolution of input row y0 + r (buffer row r + 2).
                        d.row(input, off, (r + 2) * wp + 1, w, identity, w);
                    }
                    for co in 0..cout {
                        let v = &mut band[co * cs_out + r * w..][..w];
                        match &down {
                            None => self.bn2.apply_row(co, v, true),
                            Some(_) => {
                                self.bn2.apply_row(co, v, false);
                                for (v, i) in v.iter_mut().zip(&identity[co * w..][..w]) {
                                    *v += i;
                                }
                                selu_inplace(v);
                            }
                        }
                    }
                }
                for co in 0..cout {
                    // SAFETY: rows y0 .. y0 + rows of channel co belong to this band alone,
                    // inside `out` (cout x h x w).
                    let dst = unsafe {
                        std::slice::from_raw_parts_mut(
                            out_ptr.get().add((co * h + y0) * w),
                            rows * w,
                        )
                    };
                    dst.copy_from_slice(&band[co * cs_out..][..rows * w]);
                }
            },
        );
        Map {
            c: cout,
            h,
            w,
            data: out,
        }
    }
}
