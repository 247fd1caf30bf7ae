//! The inverse DCT, as libjpeg-turbo computes it: the accurate integer transform of
//! `jidctint.c` (`JDCT_ISLOW`, the default) for full-size output, and `jidctred.c`'s reduced
//! transforms for libjpeg's DCT scaling (1/2, 1/4, 1/8). Blocks in, samples out; nothing here
//! knows about markers or entropy coding.

use rayon::prelude::*;

// The accurate integer inverse DCT, libjpeg's jidctint.c: CONST_BITS 13, PASS1_BITS 2.
const CONST_BITS: u32 = 13;
const PASS1_BITS: u32 = 2;
const FIX_0_298631336: i32 = 2446;
const FIX_0_390180644: i32 = 3196;
const FIX_0_541196100: i32 = 4433;
const FIX_0_765366865: i32 = 6270;
const FIX_0_899976223: i32 = 7373;
const FIX_1_175875602: i32 = 9633;
const FIX_1_501321110: i32 = 12299;
const FIX_1_847759065: i32 = 15137;
const FIX_1_961570560: i32 = 16069;
const FIX_2_053119869: i32 = 16819;
const FIX_2_562915447: i32 = 20995;
const FIX_3_072711026: i32 = 25172;

#[inline]
fn descale(x: i32, n: u32) -> i32 {
    x.wrapping_add(1 << (n - 1)) >> n
}

/// libjpeg's IDCT range limit: `x + 128` clamped to 0..255 for |x| < 512 (the table is read
/// at `x & 1023`, so wilder values from corrupt data wrap as libjpeg's do).
const IDCT_LIMIT: [u8; 1024] = {
    let mut t = [0u8; 1024];
    let mut m = 0;
    while m < 1024 {
        t[m] = if m < 128 {
            (m + 128) as u8
        } else if m < 512 {
            255
        } else if m < 896 {
            0
        } else {
            (m - 896) as u8
        };
        m += 1;
    }
    t
};

#[inline(always)]
fn idct_limit(x: i32) -> u8 {
    IDCT_LIMIT[(x & 1023) as usize]
}

/// Eight lanes: the 1-D passes run on all eight columns (then rows) of a block at once, which
/// the compiler turns into vector instructions.
type Lanes = [i32; 8];

#[inline(always)]
fn add(a: Lanes, b: Lanes) -> Lanes {
    std::array::from_fn(|i| a[i].wrapping_add(b[i]))
}

#[inline(always)]
fn sub(a: Lanes, b: Lanes) -> Lanes {
    std::array::from_fn(|i| a[i].wrapping_sub(b[i]))
}

#[inline(always)]
fn mul(a: Lanes, k: i32) -> Lanes {
    std::array::from_fn(|i| a[i].wrapping_mul(k))
}

#[inline(always)]
fn shl(a: Lanes) -> Lanes {
    std::array::from_fn(|i| a[i] << CONST_BITS)
}

/// One 1-D pass of jidctint.c's even/odd butterflies on eight inputs (each a lane vector);
/// returns the eight outputs before descaling, in order 0..7. (libjpeg's shortcut for an
/// all-zero AC input gives the same values as the full pass, so there is none here.)
#[inline(always)]
fn butterflies(x: [Lanes; 8]) -> [Lanes; 8] {
    // Even part.
    let (z2, z3) = (x[2], x[6]);
    let z1 = mul(add(z2, z3), FIX_0_541196100);
    let tmp2 = add(z1, mul(z3, -FIX_1_847759065));
    let tmp3 = add(z1, mul(z2, FIX_0_765366865));
    let tmp0 = shl(add(x[0], x[4]));
    let tmp1 = shl(sub(x[0], x[4]));
    let (tmp10, tmp13) = (add(tmp0, tmp3), sub(tmp0, tmp3));
    let (tmp11, tmp12) = (add(tmp1, tmp2), sub(tmp1, tmp2));
    // Odd part.
    let (t0, t1, t2, t3) = (x[7], x[5], x[3], x[1]);
    let z1 = add(t0, t3);
    let z2 = add(t1, t2);
    let z3 = add(t0, t2);
    let z4 = add(t1, t3);
    let z5 = mul(add(z3, z4), FIX_1_175875602);
    let t0 = mul(t0, FIX_0_298631336);
    let t1 = mul(t1, FIX_2_053119869);
    let t2 = mul(t2, FIX_3_072711026);
    let t3 = mul(t3, FIX_1_501321110);
    let z1 = mul(z1, -FIX_0_899976223);
    let z2 = mul(z2, -FIX_2_562915447);
    let z3 = add(mul(z3, -FIX_1_961570560), z5);
    let z4 = add(mul(z4, -FIX_0_390180644), z5);
    let t0 = add(add(t0, z1), z3);
    let t1 = add(add(t1, z2), z4);
    let t2 = add(add(t2, z2), z3);
    let t3 = add(add(t3, z1), z4);
    [
        add(tmp10, t3),
        add(tmp11, t2),
        add(tmp12, t1),
        add(tmp13, t0),
        sub(tmp13, t0),
        sub(tmp12, t1),
        sub(tmp11, t2),
        sub(tmp10, t3),
    ]
}

/// One block: dequantized coefficients in, 8 x 8 samples out (row stride `stride`).
#[inline(always)]
fn idct_block(coefs: &[i16], quant: &[u16; 64], out: &mut [u8], stride: usize) {
    // Pass 1 on the columns (the lanes), results scaled up by 2^PASS1_BITS.
    let rows: [Lanes; 8] = std::array::from_fn(|r| {
        std::array::from_fn(|c| (coefs[8 * r + c] as i32).wrapping_mul(quant[8 * r + c] as i32))
    });
    let y = butterflies(rows);
    // Transposed, so that pass 2 runs on the rows as lanes.
    let t: [Lanes; 8] =
        std::array::from_fn(|c| std::array::from_fn(|r| descale(y[r][c], CONST_BITS - PASS1_BITS)));
    // Pass 2, descaled by 2^(PASS1_BITS + 3) more (the 1/8 of the 2-D transform).
    let z = butterflies(t);
    for r in 0..8 {
        let o = &mut out[r * stride..r * stride + 8];
        for (c, v) in o.iter_mut().enumerate() {
            *v = idct_limit(descale(z[c][r], CONST_BITS + PASS1_BITS + 3));
        }
    }
}

/// A component's samples: its `bw x bh` blocks (64 coefficients each) through the inverse DCT,
/// `bw * 8` samples a row; rows of blocks in parallel.
pub(super) fn inverse_dct(coefs: &[i16], quant: &[u16; 64], bw: usize, bh: usize) -> Vec<u8> {
    let stride = bw * 8;
    let mut out = vec![0u8; stride * bh * 8];
    out.par_chunks_mut((stride * 8).max(1))
        .zip(coefs.par_chunks((bw * 64).max(1)))
        .for_each(|(band, coefs)| inverse_dct_band(coefs, quant, band, stride));
    out
}

crate::kernels::dispatched! {
/// One row of blocks of [`inverse_dct`].
fn inverse_dct_band / inverse_dct_band_portable(coefs: &[i16], quant: &[u16; 64], out: &mut [u8], stride: usize) -> () {
    for (bx, block) in coefs.chunks_exact(64).enumerate() {
        idct_block(block, quant, &mut out[bx * 8..], stride);
    }
}
}

/// jidctred.c's constants (CONST_BITS 13).
const FIX_0_211164243: i64 = 1730;
const FIX_0_509795579: i64 = 4176;
const FIX_0_601344887: i64 = 4926;
const FIX_0_720959822: i64 = 5906;
const FIX_0_850430095: i64 = 6967;
const FIX_1_061594337: i64 = 8697;
const FIX_1_272758580: i64 = 10426;
const FIX_1_451774981: i64 = 11893;
const FIX_2_172734803: i64 = 17799;
const FIX_3_624509785: i64 = 29692;

#[inline]
fn descale64(x: i64, n: u32) -> i64 {
    x.wrapping_add(1 << (n - 1)) >> n
}

/// jidctred.c's 8-to-4 step on the inputs `x[k]` (k = 0..7, 4 unused): the outputs 0..3 before
/// descaling. Its shortcuts for zero inputs give the same values, so there are none here.
#[inline(always)]
fn reduced4(x: [i64; 8]) -> [i64; 4] {
    let tmp0 = x[0] << (CONST_BITS + 1);
    let tmp2 = x[2] * (FIX_1_847759065 as i64) + x[6] * -(FIX_0_765366865 as i64);
    let (tmp10, tmp12) = (tmp0 + tmp2, tmp0 - tmp2);
    let (z1, z2, z3, z4) = (x[7], x[5], x[3], x[1]);
    let t0 =
        z1 * -FIX_0_211164243 + z2 * FIX_1_451774981 + z3 * -FIX_2_172734803 + z4 * FIX_1_061594337;
    let t2 = z1 * -FIX_0_509795579
        + z2 * -FIX_0_601344887
        + z3 * (FIX_0_899976223 as i64)
        + z4 * (FIX_2_562915447 as i64);
    [tmp10 + t2, tmp12 + t0, tmp12 - t0, tmp10 - t2]
}

/// jidctred.c's 8-to-2 step (inputs 2, 4 and 6 unused): outputs 0 and 1 before descaling.
#[inline(always)]
fn reduced2(x: [i64; 8]) -> [i64; 2] {
    let tmp10 = x[0] << (CONST_BITS + 2);
    let tmp0 = x[7] * -FIX_0_720959822
        + x[5] * FIX_0_850430095
        + x[3] * -FIX_1_272758580
        + x[1] * FIX_3_624509785;
    [tmp10 + tmp0, tmp10 - tmp0]
}

/// One block through jidctred.c's `jpeg_idct_4x4`, `_2x2` or `_1x1` (`n` = 4, 2, 1): n x n
/// samples (row stride `stride`). The arithmetic is libjpeg's: dequantized values as C ints,
/// the passes in its 64-bit JLONG, the work array's ints between them.
fn idct_block_reduced(coefs: &[i16], quant: &[u16; 64], out: &mut [u8], stride: usize, n: usize) {
    let q =
        |r: usize, c: usize| (coefs[8 * r + c] as i32).wrapping_mul(quant[8 * r + c] as i32) as i64;
    match n {
        1 => out[0] = idct_limit(descale64(q(0, 0), 3) as i32),
        2 => reduced_passes(q, reduced2, out, stride),
        _ => reduced_passes(q, reduced4, out, stride),
    }
}

/// The two passes of an 8-to-N reduced IDCT: `step` on the columns of the dequantized block `q`
/// into the work array, then on its N rows into the output. libjpeg skips the columns whose
/// outputs the row pass never reads (4; 2, 4 and 6 for N = 2); they are computed and ignored
/// here, with the same result.
fn reduced_passes<const N: usize>(
    q: impl Fn(usize, usize) -> i64,
    step: fn([i64; 8]) -> [i64; N],
    out: &mut [u8],
    stride: usize,
) {
    // The N-point steps carry log2(8 / N) more bits than jidctint.c's.
    let extra = (8 / N).trailing_zeros();
    // The work array: column c's N outputs, as C ints.
    let ws: [[i32; N]; 8] = std::array::from_fn(|c| {
        step(std::array::from_fn(|r| q(r, c)))
            .map(|v| descale64(v, CONST_BITS - PASS1_BITS + extra) as i32)
    });
    for r in 0..N {
        for (x, v) in step(std::array::from_fn(|k| ws[k][r] as i64))
            .into_iter()
            .enumerate()
        {
            out[r * stride + x] =
                idct_limit(descale64(v, CONST_BITS + PASS1_BITS + 3 + extra) as i32);
        }
    }
}

/// [`inverse_dct`] with n x n samples per block (`n` = 4, 2 or 1): `bw * n` samples a row.
pub(super) fn inverse_dct_reduced(
    coefs: &[i16],
    quant: &[u16; 64],
    bw: usize,
    bh: usize,
    n: usize,
) -> Vec<u8> {
    let stride = bw * n;
    let mut out = vec![0u8; stride * bh * n];
    out.par_chunks_mut((stride * n).max(1))
        .zip(coefs.par_chunks((bw * 64).max(1)))
        .for_each(|(band, coefs)| {
            for (bx, block) in coefs.chunks_exact(64).enumerate() {
                idct_block_reduced(block, quant, &mut band[bx * n..], stride, n);
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_integer_idct_is_the_transform_to_within_a_level() {
        // The 2-D inverse DCT by its definition, in floating point.
        let reference = |c: &[f64; 64], x: usize, y: usize| {
            let a = |u: usize| if u == 0 { (0.5f64).sqrt() } else { 1.0 };
            let mut s = 0.0;
            for v in 0..8 {
                for u in 0..8 {
                    s += a(u)
                        * a(v)
                        * c[8 * v + u]
                        * ((2 * x + 1) as f64 * u as f64 * std::f64::consts::PI / 16.0).cos()
                        * ((2 * y + 1) as f64 * v as f64 * std::f64::consts::PI / 16.0).cos();
                }
            }
            (s / 4.0 + 128.0).clamp(0.0, 255.0)
        };
        let mut state = 7u64;
        let mut rand = |m: i64| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 33) as i64 % (2 * m + 1)) - m
        };
        let quant = [1u16; 64];
        let mut worst = 0.0f64;
        for trial in 0..300 {
            let mut coefs = [0i16; 64];
            // DC only, one AC, and dense blocks.
            let dense = match trial % 3 {
                0 => 1,
                1 => 2,
                _ => 64,
            };
            for (k, c) in coefs.iter_mut().enumerate().take(dense) {
                *c = rand(if k == 0 { 600 } else { 120 }) as i16;
            }
            if trial % 3 == 1 {
                coefs.swap(1, 1 + (trial / 3) % 63);
            }
            let mut out = [0u8; 64];
            idct_block(&coefs, &quant, &mut out, 8);
            let c: [f64; 64] = std::array::from_fn(|i| coefs[i] as f64);
            for y in 0..8 {
                for x in 0..8 {
                    worst = worst.max((out[8 * y + x] as f64 - reference(&c, x, y)).abs());
                }
            }
        }
        assert!(worst <= 1.0, "off by {worst}");
        // DC only: (dc / 8) + 128, rounded; limited to 0..255.
        let mut out = [0u8; 64];
        let dc = |v: i16| {
            let mut c = [0i16; 64];
            c[0] = v;
            c
        };
        idct_block(&dc(-36), &quant, &mut out, 8);
        assert!(out.iter().all(|&v| v == 124), "{out:?}");
        idct_block(&dc(2000), &quant, &mut out, 8);
        assert!(out.iter().all(|&v| v == 255));
        idct_block(&dc(-2000), &quant, &mut out, 8);
        assert!(out.iter().all(|&v| v == 0));
    }
}
