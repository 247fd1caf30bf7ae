//! Upsampling and colour conversion, as libjpeg-turbo's `jdsample.c` and `jdcolor.c` do them
//! with their defaults, and OpenCV's conversion of four-component (CMYK, YCCK) files: planes of
//! samples in, output rows out.

use rayon::prelude::*;

/// A component's samples after the inverse DCT, as the upsampler reads them.
pub(super) struct Plane {
    pub data: Vec<u8>,
    /// Samples per row of `data` (whole blocks).
    pub stride: usize,
    /// The component's own size in samples (libjpeg's `downsampled_width` / `_height`).
    pub dw: usize,
    pub dh: usize,
    /// Output pixels per sample across and down.
    pub hx: usize,
    pub vy: usize,
    /// Fancy (triangle) upsampling, else replication.
    pub fancy: bool,
}

/// A component brought to the output's `w x h` as libjpeg-turbo's jdsample.c does with fancy
/// upsampling on, rows in parallel.
pub(super) fn upsample(p: &Plane, w: usize, h: usize) -> Vec<u8> {
    let mut out = vec![0u8; w * h];
    out.par_chunks_mut(w.max(1))
        .enumerate()
        .for_each_init(Vec::new, |line, (y, o)| upsample_row(p, y, o, line));
    out
}

/// Row `y` of [`upsample`] into `o` (the output's width); `line` is scratch.
pub(super) fn upsample_row(p: &Plane, y: usize, o: &mut [u8], line: &mut Vec<u8>) {
    let (s, stride, hx, vy) = (&p.data, p.stride, p.hx, p.vy);
    let (dw, dh) = (p.dw, p.dh);
    let w = o.len();
    // Row r of the component, with the rows above the first and below the last replicated (the
    // context rows libjpeg's main controller supplies).
    let row = |r: isize| {
        let r = r.clamp(0, dh as isize - 1) as usize;
        &s[r * stride..r * stride + dw]
    };
    line.resize(dw * hx, 0);
    let (r, phase) = (y / vy, y % vy);
    match (hx, vy) {
        (1, 1) => o.copy_from_slice(&row(r as isize)[..w]),
        _ if !p.fancy => {
            let src = row(r as isize);
            for (x, v) in o.iter_mut().enumerate() {
                *v = src[x / hx];
            }
        }
        (2, 1) if dw > 2 => {
            h2v1_fancy(row(r as isize), line);
            o.copy_from_slice(&line[..w]);
        }
        (1, 2) => {
            // h1v2_fancy_upsample: the nearer row 3/4, the other 1/4; bias 1 above, 2 below.
            let (near, far, bias) = match phase {
                0 => (row(r as isize), row(r as isize - 1), 1),
                _ => (row(r as isize), row(r as isize + 1), 2),
            };
            for (x, v) in o.iter_mut().enumerate() {
                *v = ((near[x] as u32 * 3 + far[x] as u32 + bias) >> 2) as u8;
            }
        }
        (2, 2) if dw > 2 => {
            let far = if phase == 0 {
                r as isize - 1
            } else {
                r as isize + 1
            };
            h2v2_fancy(row(r as isize), row(far), line);
            o.copy_from_slice(&line[..w]);
        }
        _ => {
            // int_upsample (and h2v1 / h2v2 without fancy upsampling): replication.
            let src = row(r as isize);
            for (x, v) in o.iter_mut().enumerate() {
                *v = src[x / hx];
            }
        }
    }
}

crate::kernels::dispatched! {
    /// h2v1_fancy_upsample: each output pixel 3/4 its sample and 1/4 the nearer neighbour.
    /// (The columns in between as shifted slices in u16, so that the loop vectorizes.)
    fn h2v1_fancy / h2v1_fancy_generic(src: &[u8], out: &mut [u8]) -> () {
        let n = src.len();
        out[0] = src[0];
        out[1] = ((src[0] as u32 * 3 + src[1] as u32 + 2) >> 2) as u8;
        for (o, ((&p, &c), &x)) in out[2..2 * n - 2]
            .chunks_exact_mut(2)
            .zip(src[..n - 2].iter().zip(&src[1..n - 1]).zip(&src[2..]))
        {
            let v = c as u16 * 3;
            o[0] = ((v + p as u16 + 1) >> 2) as u8;
            o[1] = ((v + x as u16 + 2) >> 2) as u8;
        }
        out[2 * n - 2] = ((src[n - 1] as u32 * 3 + src[n - 2] as u32 + 1) >> 2) as u8;
        out[2 * n - 1] = src[n - 1];
    }
}

crate::kernels::dispatched! {
    /// h2v2_fancy_upsample: column sums 3 * near row + far row, then the same 3:1 across
    /// columns, biases 8 and 7 alternating (the columns in between as shifted slices in u16,
    /// so that the loop vectorizes).
    fn h2v2_fancy / h2v2_fancy_generic(near: &[u8], far: &[u8], out: &mut [u8]) -> () {
        let n = near.len();
        let sum = |i: usize| near[i] as u32 * 3 + far[i] as u32;
        out[0] = ((sum(0) * 4 + 8) >> 4) as u8;
        out[1] = ((sum(0) * 3 + sum(1) + 7) >> 4) as u8;
        let s = |a: &u8, b: &u8| *a as u16 * 3 + *b as u16;
        let (prev, cur, next) = (
            near[..n - 2].iter().zip(&far[..n - 2]),
            near[1..n - 1].iter().zip(&far[1..n - 1]),
            near[2..].iter().zip(&far[2..]),
        );
        for (o, (((pn, pf), (cn, cf)), (nn, nf))) in
            out[2..2 * n - 2].chunks_exact_mut(2).zip(prev.zip(cur).zip(next))
        {
            let (p, c, x) = (s(pn, pf), s(cn, cf), s(nn, nf));
            o[0] = ((c * 3 + p + 8) >> 4) as u8;
            o[1] = ((c * 3 + x + 7) >> 4) as u8;
        }
        out[2 * n - 2] = ((sum(n - 1) * 3 + sum(n - 2) + 8) >> 4) as u8;
        out[2 * n - 1] = ((sum(n - 1) * 4 + 7) >> 4) as u8;
    }
}

crate::kernels::dispatched! {
    /// libjpeg's ycc_rgb_convert of one row into interleaved RGB, the tables' entries
    /// ([`YccTables`]) computed in place (the same integers; test), so that it vectorizes.
    pub(super) fn ycc_row / ycc_row_generic(y: &[u8], cb: &[u8], cr: &[u8], out: &mut [u8]) -> () {
        // FIX(1.40200), FIX(1.77200), FIX(0.71414), FIX(0.34414) at SCALEBITS 16.
        const CR_R: i32 = 91_881;
        const CB_B: i32 = 116_130;
        const CR_G: i32 = 46_802;
        const CB_G: i32 = 22_554;
        const ONE_HALF: i32 = 1 << 15;
        for (o, ((&yy, &b), &r)) in out.chunks_exact_mut(3).zip(y.iter().zip(cb).zip(cr)) {
            let (yy, b, r) = (yy as i32, b as i32 - 128, r as i32 - 128);
            o[0] = (yy + ((CR_R * r + ONE_HALF) >> 16)).clamp(0, 255) as u8;
            o[1] = (yy + ((-CB_G * b + ONE_HALF - CR_G * r) >> 16)).clamp(0, 255) as u8;
            o[2] = (yy + ((CB_B * b + ONE_HALF) >> 16)).clamp(0, 255) as u8;
        }
    }
}

/// libjpeg's `ycck_cmyk_convert` of one row: Y, Cb, Cr to R, G, B as [`ycc_row`] does, each then
/// inverted into C, M, Y; K as it is.
pub(super) fn ycck_row(y: &[u8], cb: &[u8], cr: &[u8], k: &[u8], out: &mut [u8]) {
    let mut rgb = vec![0u8; y.len() * 3];
    ycc_row(y, cb, cr, &mut rgb);
    for ((o, p), &k) in out.chunks_exact_mut(4).zip(rgb.chunks_exact(3)).zip(k) {
        o.copy_from_slice(&[255 - p[0], 255 - p[1], 255 - p[2], k]);
    }
}

/// OpenCV's `icvCvt_CMYK2BGR_8u_C4C3R` (how `imread` turns a CMYK or YCCK JPEG, decoded by
/// libjpeg as CMYK, into colour), written as RGB: each of C, M, Y becomes
/// `k - ((255 - v) * k >> 8)`.
pub(super) fn cmyk_rgb_row(cmyk: &[u8], out: &mut [u8]) {
    for (o, p) in out.chunks_exact_mut(3).zip(cmyk.chunks_exact(4)) {
        let k = p[3] as u32;
        for (o, &v) in o.iter_mut().zip(&p[..3]) {
            *o = (k - (((255 - v as u32) * k) >> 8)) as u8;
        }
    }
}

/// OpenCV's `icvCvt_CMYK2Gray_8u_C4C1R`: [`cmyk_rgb_row`]'s colour, then its gray weights
/// (4899, 9617, 1868 of 2^14, rounded).
pub(super) fn cmyk_gray_row(cmyk: &[u8], out: &mut [u8]) {
    let mut rgb = vec![0u8; out.len() * 3];
    cmyk_rgb_row(cmyk, &mut rgb);
    for (o, p) in out.iter_mut().zip(rgb.chunks_exact(3)) {
        let (r, g, b) = (p[0] as u32, p[1] as u32, p[2] as u32);
        *o = ((4899 * r + 9617 * g + 1868 * b + 8192) >> 14) as u8;
    }
}

/// libjpeg's ycc_rgb_convert tables (SCALEBITS 16), the reference of [`ycc_row`].
#[cfg(test)]
struct YccTables {
    cr_r: [i32; 256],
    cb_b: [i32; 256],
    cr_g: [i32; 256],
    cb_g: [i32; 256],
}

#[cfg(test)]
impl YccTables {
    fn new() -> Self {
        const ONE_HALF: i32 = 1 << 15;
        let fix = |x: f64| (x * 65536.0 + 0.5) as i32;
        let mut t = YccTables {
            cr_r: [0; 256],
            cb_b: [0; 256],
            cr_g: [0; 256],
            cb_g: [0; 256],
        };
        for i in 0..256 {
            let x = i as i32 - 128;
            t.cr_r[i] = (fix(1.40200) * x + ONE_HALF) >> 16;
            t.cb_b[i] = (fix(1.77200) * x + ONE_HALF) >> 16;
            t.cr_g[i] = -fix(0.71414) * x;
            t.cb_g[i] = -fix(0.34414) * x + ONE_HALF;
        }
        t
    }

    /// ycc_rgb_convert of one row into interleaved RGB.
    fn convert(&self, y: &[u8], cb: &[u8], cr: &[u8], out: &mut [u8]) {
        let clamp = |v: i32| v.clamp(0, 255) as u8;
        for (o, ((&yy, &b), &r)) in out.chunks_exact_mut(3).zip(y.iter().zip(cb).zip(cr)) {
            let (yy, b, r) = (yy as i32, b as usize, r as usize);
            o[0] = clamp(yy + self.cr_r[r]);
            o[1] = clamp(yy + ((self.cb_g[b] + self.cr_g[r]) >> 16));
            o[2] = clamp(yy + self.cb_b[b]);
        }
    }
}

/// libjpeg's ycc_rgb_convert of whole planes.
#[cfg(test)]
fn ycc_to_rgb(y: &[u8], cb: &[u8], cr: &[u8]) -> Vec<u8> {
    let mut out = vec![0u8; y.len() * 3];
    YccTables::new().convert(y, cb, cr, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fancy_upsampling_keeps_flat_chroma_and_interpolates_3_to_1() {
        let mut out = [0u8; 8];
        h2v1_fancy(&[50, 50, 50, 50], &mut out);
        assert_eq!(out, [50; 8]);
        h2v1_fancy(&[0, 100, 200, 100], &mut out);
        // Each output: 3/4 its own sample, 1/4 the nearer neighbour; edges replicated.
        assert_eq!(out, [0, 25, 75, 125, 175, 175, 125, 100]);
        h2v2_fancy(&[80, 80, 80], &[80, 80, 80], &mut out[..6]);
        assert_eq!(&out[..6], &[80; 6]);
        // Rows 0 and 100: 3/4 of the nearer row.
        h2v2_fancy(&[100, 100, 100], &[0, 0, 0], &mut out[..6]);
        assert_eq!(&out[..6], &[75; 6]);
    }

    #[test]
    fn computed_colour_conversion_is_libjpegs_tables_for_every_sample() {
        let t = YccTables::new();
        let cb: Vec<u8> = (0..=255).collect();
        for y in 0..=255u8 {
            for cr in 0..=255u8 {
                let (ys, crs) = (vec![y; 256], vec![cr; 256]);
                let (mut want, mut got) = (vec![0u8; 768], vec![0u8; 768]);
                t.convert(&ys, &cb, &crs, &mut want);
                ycc_row(&ys, &cb, &crs, &mut got);
                assert_eq!(got, want, "y {y} cr {cr}");
            }
        }
    }

    #[test]
    fn ycc_tables_are_libjpeg_s() {
        // Gray stays gray; pure red's YCbCr (76, 85, 255) goes back to (254, 0, 0) as in libjpeg.
        assert_eq!(ycc_to_rgb(&[77], &[128], &[128]), [77, 77, 77]);
        assert_eq!(ycc_to_rgb(&[76], &[85], &[255]), [254, 0, 0]);
        // G = 255 - 0.34414 * 127 - 0.71414 * 127 = 120.6: libjpeg floors the sum of its two
        // table entries (the rounding half is in the Cb table): -133.9 -> -134, so 121.
        assert_eq!(ycc_to_rgb(&[255], &[255], &[255]), [255, 121, 255]);
    }
}
