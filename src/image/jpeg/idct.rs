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

/// Each lane's value wrapped to 16 bits, as a 16-bit SIMD addition leaves it.
#[inline(always)]
fn wrap16(a: Lanes) -> Lanes {
    std::array::from_fn(|i| a[i] as i16 as i32)
}

/// One 1-D pass of jidctint.c's even/odd butterflies on eight inputs (each a lane vector of
/// 16-bit values), as libjpeg-turbo's x86 SIMD code (`jsimd_idct_islow_avx2`, the code
/// OpenCV's `imread` runs) computes it: the products and their sums in 32 bits, but the sums
/// of two inputs (`in0 + in4`, `in0 - in4`, `in7 + in3`, `in5 + in1`) in 16 bits. For the
/// coefficients of a sound file nothing overflows and this is jidctint.c's arithmetic; for
/// the wild ones of a damaged file, it wraps where libjpeg-turbo's wraps. Returns the eight
/// outputs before descaling, in order 0..7.
#[inline(always)]
fn butterflies(x: [Lanes; 8]) -> [Lanes; 8] {
    // Even part.
    let (z2, z3) = (x[2], x[6]);
    let z1 = mul(add(z2, z3), FIX_0_541196100);
    let tmp2 = add(z1, mul(z3, -FIX_1_847759065));
    let tmp3 = add(z1, mul(z2, FIX_0_765366865));
    let tmp0 = shl(wrap16(add(x[0], x[4])));
    let tmp1 = shl(wrap16(sub(x[0], x[4])));
    let (tmp10, tmp13) = (add(tmp0, tmp3), sub(tmp0, tmp3));
    let (tmp11, tmp12) = (add(tmp1, tmp2), sub(tmp1, tmp2));
    // Odd part.
    let (t0, t1, t2, t3) = (x[7], x[5], x[3], x[1]);
    let z1 = add(t0, t3);
    let z2 = add(t1, t2);
    let z3 = wrap16(add(t0, t2));
    let z4 = wrap16(add(t1, t3));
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

/// A pass's output descaled by `n` bits and saturated to 16 bits (`vpackssdw`).
#[inline(always)]
fn descale_sat16(x: i32, n: u32) -> i32 {
    descale(x, n).clamp(i16::MIN as i32, i16::MAX as i32)
}

/// One block: dequantized coefficients in, 8 x 8 samples out (row stride `stride`), with
/// libjpeg-turbo's SIMD data flow: coefficients times quantization steps kept to 16 bits
/// (`vpmullw`), each pass's outputs saturated to 16 bits, the samples clamped to 0..255; and
/// its shortcut when every coefficient past the first row is zero (the first row, times its
/// steps and scaled by 2^PASS1_BITS in 16 bits, is then each column's pass-1 output).
#[inline(always)]
fn idct_block(coefs: &[i16], quant: &[u16; 64], out: &mut [u8], stride: usize) {
    let deq = |i: usize| (coefs[i] as i32).wrapping_mul(quant[i] as i32) as i16 as i32;
    // Pass 1 on the columns (the lanes), results scaled up by 2^PASS1_BITS; transposed, so
    // that pass 2 runs on the rows as lanes.
    let t: [Lanes; 8] = if coefs[8..64].iter().all(|&c| c == 0) {
        std::array::from_fn(|c| [(deq(c) << PASS1_BITS) as i16 as i32; 8])
    } else {
        let rows: [Lanes; 8] = std::array::from_fn(|r| std::array::from_fn(|c| deq(8 * r + c)));
        let y = butterflies(rows);
        std::array::from_fn(|c| {
            std::array::from_fn(|r| descale_sat16(y[r][c], CONST_BITS - PASS1_BITS))
        })
    };
    // Pass 2, descaled by 2^(PASS1_BITS + 3) more (the 1/8 of the 2-D transform).
    let z = butterflies(t);
    for r in 0..8 {
        let o = &mut out[r * stride..r * stride + 8];
        for (c, v) in o.iter_mut().enumerate() {
            let x = descale_sat16(z[c][r], CONST_BITS + PASS1_BITS + 3);
            *v = (x.clamp(-128, 127) + 128) as u8;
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
const FIX_0_211164243: i32 = 1730;
const FIX_0_509795579: i32 = 4176;
const FIX_0_601344887: i32 = 4926;
const FIX_0_720959822: i32 = 5906;
const FIX_0_850430095: i32 = 6967;
const FIX_1_061594337: i32 = 8697;
const FIX_1_272758580: i32 = 10426;
const FIX_1_451774981: i32 = 11893;
const FIX_2_172734803: i32 = 17799;
const FIX_3_624509785: i32 = 29692;

/// A sum of products in 32 bits, wrapping as `pmaddwd` and `paddd` do.
#[inline(always)]
fn dot<const K: usize>(x: [i32; K], k: [i32; K]) -> i32 {
    x.iter()
        .zip(k)
        .fold(0i32, |s, (&x, k)| s.wrapping_add(x.wrapping_mul(k)))
}

/// jidctred.c's 8-to-4 step on 16-bit inputs `x[k]` (k = 0..7, 4 unused), in 32 bits as
/// libjpeg-turbo's `jsimd_idct_4x4_sse2` computes it: the outputs 0..3 before descaling.
#[inline(always)]
fn reduced4(x: [i32; 8]) -> [i32; 4] {
    let tmp0 = x[0] << (CONST_BITS + 1);
    let tmp2 = dot([x[2], x[6]], [FIX_1_847759065, -FIX_0_765366865]);
    let (tmp10, tmp12) = (tmp0.wrapping_add(tmp2), tmp0.wrapping_sub(tmp2));
    let odd = [x[7], x[5], x[3], x[1]];
    let t0 = dot(
        odd,
        [
            -FIX_0_211164243,
            FIX_1_451774981,
            -FIX_2_172734803,
            FIX_1_061594337,
        ],
    );
    let t2 = dot(
        odd,
        [
            -FIX_0_509795579,
            -FIX_0_601344887,
            FIX_0_899976223,
            FIX_2_562915447,
        ],
    );
    [
        tmp10.wrapping_add(t2),
        tmp12.wrapping_add(t0),
        tmp12.wrapping_sub(t0),
        tmp10.wrapping_sub(t2),
    ]
}

/// jidctred.c's 8-to-2 odd part on 16-bit inputs (1, 3, 5, 7).
#[inline(always)]
fn reduced2_odd(x: [i32; 8]) -> i32 {
    dot(
        [x[7], x[5], x[3], x[1]],
        [
            -FIX_0_720959822,
            FIX_0_850430095,
            -FIX_1_272758580,
            FIX_3_624509785,
        ],
    )
}

/// A sample from a pass-2 output: saturated to 16, then 8 bits, centred (`packssdw`,
/// `packsswb`, `paddb`).
#[inline(always)]
fn sample(x: i32) -> u8 {
    (x.clamp(i16::MIN as i32, i16::MAX as i32).clamp(-128, 127) + 128) as u8
}

/// One block through jidctred.c's `jpeg_idct_4x4`, `_2x2` or `_1x1` (`n` = 4, 2, 1): n x n
/// samples (row stride `stride`), with the arithmetic of the code libjpeg-turbo runs on x86:
/// `jsimd_idct_4x4_sse2` and `jsimd_idct_2x2_sse2` (dequantized values kept to 16 bits, the
/// passes in 32, saturation between them), and C's `jpeg_idct_1x1` (quantization steps as
/// 16-bit `ISLOW_MULT_TYPE`, its range-limit table). For a sound file this is jidctred.c's
/// arithmetic exactly.
fn idct_block_reduced(coefs: &[i16], quant: &[u16; 64], out: &mut [u8], stride: usize, n: usize) {
    let deq = |i: usize| (coefs[i] as i32).wrapping_mul(quant[i] as i32) as i16 as i32;
    match n {
        1 => {
            let dc = (coefs[0] as i32).wrapping_mul(quant[0] as i16 as i32);
            out[0] = idct_limit(descale(dc, 3));
        }
        2 => {
            // Pass 1 on columns 0, 1, 3, 5, 7 (rows 0, 1, 3, 5, 7), kept in 32 bits.
            let ws: [[i32; 2]; 8] = std::array::from_fn(|c| {
                let x: [i32; 8] = std::array::from_fn(|r| deq(8 * r + c));
                let (even, odd) = (x[0] << (CONST_BITS + 2), reduced2_odd(x));
                [even.wrapping_add(odd), even.wrapping_sub(odd)]
                    .map(|v| descale(v, CONST_BITS - PASS1_BITS + 2))
            });
            for r in 0..2 {
                // The odd inputs saturated to 16 bits; the even one shifted in 32.
                let x: [i32; 8] =
                    std::array::from_fn(|c| ws[c][r].clamp(i16::MIN as i32, i16::MAX as i32));
                let even = ws[0][r].wrapping_shl(CONST_BITS + 2);
                let odd = reduced2_odd(x);
                let d = CONST_BITS + PASS1_BITS + 3 + 2;
                out[r * stride] = sample(descale(even.wrapping_add(odd), d));
                out[r * stride + 1] = sample(descale(even.wrapping_sub(odd), d));
            }
        }
        _ => {
            // Pass 1 on the columns; the shortcut when rows 1-3 and 5-7 are zero (the first
            // row times its steps, scaled by 2^PASS1_BITS in 16 bits).
            let zero = (8..64).filter(|i| i / 8 != 4).all(|i| coefs[i] == 0);
            let ws: [[i32; 4]; 8] = std::array::from_fn(|c| {
                if zero {
                    [(deq(c) << PASS1_BITS) as i16 as i32; 4]
                } else {
                    reduced4(std::array::from_fn(|r| deq(8 * r + c)))
                        .map(|v| descale_sat16(v, CONST_BITS - PASS1_BITS + 1))
                }
            });
            for r in 0..4 {
                let y = reduced4(std::array::from_fn(|c| ws[c][r]));
                for (x, v) in y.into_iter().enumerate() {
                    out[r * stride + x] = sample(descale(v, CONST_BITS + PASS1_BITS + 3 + 1));
                }
            }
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

    #[test]
    fn damaged_coefficients_wrap_and_saturate_as_libjpeg_turbo_s_simd_code_does() {
        // A DC of 5000 times a step of 8: 40000 wraps to -25536 in 16 bits (vpmullw), and
        // times 4 (PASS1_BITS) to 28928; the row pass gives (28928 + 16) >> 5 = 904, clamped
        // to 127, so 255. jidctint.c in C ints would give 40000 * 4 / 32 = 5000, whose
        // range-limit entry (5000 & 1023 = 904) is 8: what OpenCV's imread does not give.
        let mut c = [0i16; 64];
        c[0] = 5000;
        let mut quant = [1u16; 64];
        quant[0] = 8;
        let mut out = [0u8; 64];
        idct_block(&c, &quant, &mut out, 8);
        assert!(out.iter().all(|&v| v == 255), "{out:?}");
        // With an AC coefficient the full column pass runs, whose outputs saturate to 16 bits
        // instead of wrapping: -25536 times 4 stays at -32768, and every sample is 0.
        c[8] = 1;
        idct_block(&c, &quant, &mut out, 8);
        assert!(out.iter().all(|&v| v == 0), "{out:?}");
        // Reduced: 1/2 (the SSE2 4 x 4 code) saturates too; 1/8 (C) wraps through the
        // range-limit table, its step taken as a 16-bit ISLOW_MULT_TYPE.
        c[8] = 0;
        let mut small = [0u8; 16];
        idct_block_reduced(&c, &quant, &mut small, 4, 4);
        assert!(small.iter().all(|&v| v == 255), "{small:?}");
        let mut one = [0u8; 1];
        idct_block_reduced(&c, &quant, &mut one, 1, 1);
        assert_eq!(one[0], idct_limit(descale(40000, 3)));
        quant[0] = 40000;
        c[0] = 1;
        idct_block_reduced(&c, &quant, &mut one, 1, 1);
        assert_eq!(one[0], idct_limit(descale(40000 - 65536, 3)));
    }
}
