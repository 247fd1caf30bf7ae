//! The CPU kernels under the networks: run-time SIMD dispatch, a vectorized exponential, the
//! fused attention ([`attention`]) and the log-sum-exp / Sinkhorn reductions of the matching
//! heads ([`lse`]), and the matrix products of the dense layers and convolutions ([`gemm`]). Plain
//! slices in and out; the candle ops that wrap them live in `model`.

/// `fn name / portable(args) -> ret { body }` defines `portable`, the body as an
/// `#[inline(always)]` function, and `name`, which runs copies of it compiled for AVX-512 or
/// for AVX2 + FMA when the CPU has them (detected at run time), else the portable one.
macro_rules! dispatched {
    ($(#[$m:meta])* $vis:vis fn $name:ident / $portable:ident($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty $body:block) => {
        #[inline(always)]
        pub(crate) fn $portable($($arg: $ty),*) -> $ret $body

        $(#[$m])*
        $vis fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) -> $ret {
                    $portable($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) -> $ret {
                    $portable($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports the features the copy is compiled for.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $portable($($arg),*)
        }
    };
}

pub(crate) use dispatched;

pub mod attention;
pub(crate) mod gemm;
pub mod lse;

pub use attention::{Segment, Shape};

/// A raw pointer that workers share; each writes a disjoint part of the buffer it points to.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: the pointer is only dereferenced by workers that write disjoint index ranges of a
// buffer that outlives the parallel loop (the callers split the output by rows or tiles), so
// sharing it between threads creates no aliasing writes.
unsafe impl Send for SendPtr {}
// SAFETY: as for `Send`: shared references only hand out the pointer; the writes through it
// are disjoint.
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// A method (not the field) so that closures capture the whole `Sync` wrapper.
    pub(crate) fn get(&self) -> *mut f32 {
        self.0
    }
}

#[inline(always)]
pub(crate) fn max_of(x: &[f32]) -> f32 {
    // Eight lanes so that the compiler vectorizes the reduction.
    let mut m = [f32::NEG_INFINITY; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            m[i] = m[i].max(c[i]);
        }
    }
    let mut r = m.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for &v in rest {
        r = r.max(v);
    }
    r
}

dispatched! {
    /// `x[i] = exp(x[i] - shift)` in place; returns the sum. Dispatches at run time to AVX-512
    /// or AVX2 code, with a portable fallback.
    pub fn exp_shift_sum / exp_shift_sum_generic(x: &mut [f32], shift: f32) -> f32 {
        let mut acc = [0f32; 16];
        let mut chunks = x.chunks_exact_mut(16);
        for c in &mut chunks {
            for i in 0..16 {
                let e = fast_exp(c[i] - shift);
                c[i] = e;
                acc[i] += e;
            }
        }
        let mut total: f32 = acc.iter().sum();
        for v in chunks.into_remainder() {
            let e = fast_exp(*v - shift);
            *v = e;
            total += e;
        }
        total
    }
}

/// `x[i] = exp(x[i])` in place, with the same run-time dispatch as [`exp_shift_sum`].
pub fn exp_inplace(x: &mut [f32]) {
    exp_shift_sum(x, 0.0);
}

/// exp(x) for x <= 0 (and moderate positive x), relative error below 2e-7; exp(-inf) = 0.
/// Branch-free so that it vectorizes: x = n ln2 + r, exp(r) by a degree-6 polynomial, 2^n
/// from the exponent bits.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let underflow = if x < -87.0 { 0.0 } else { 1.0 };
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest by the 1.5 * 2^23 trick: vectorizes, unlike f32::round.
    const MAGIC: f32 = 12_582_912.0;
    let shifted = x * LOG2E + MAGIC;
    let n = shifted - MAGIC;
    // The integer n sits in the low mantissa bits of `shifted` (no saturating float cast).
    let n_int = shifted.to_bits().wrapping_sub(0x4B40_0000);
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67
                    + r * (0.041_666_668 + r * (0.008_333_334 + r * 0.001_388_889)))));
    let bits = n_int.wrapping_add(127) << 23;
    p * f32::from_bits(bits) * underflow
}

/// expm1(x) for x <= 0 (and -inf), relative error below 5e-7, branch-free so that it
/// vectorizes: x = n ln2 + r (|r| <= ln2 / 2), expm1(r) by its Taylor polynomial of degree 7
/// (fused multiply-adds), then `2^n expm1(r) + (2^n - 1)`, which is expm1(r) itself near 0
/// (n = 0: no cancellation) and stays above 0.29 in magnitude elsewhere.
#[inline(always)]
pub fn expm1_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // -88 keeps 2^n a normal number or zero; NaN stays NaN.
    let x = x.clamp(-88.0, 0.0);
    const MAGIC: f32 = 12_582_912.0;
    let shifted = x.mul_add(LOG2E, MAGIC);
    let n = shifted - MAGIC;
    let n_int = shifted.to_bits().wrapping_sub(0x4B40_0000);
    let r = (-n).mul_add(LN2_LO, (-n).mul_add(LN2_HI, x));
    let p = (1.0 / 5040.0f32)
        .mul_add(r, 1.0 / 720.0)
        .mul_add(r, 1.0 / 120.0)
        .mul_add(r, 1.0 / 24.0)
        .mul_add(r, 1.0 / 6.0)
        .mul_add(r, 0.5)
        .mul_add(r, 1.0);
    let scale = f32::from_bits(n_int.wrapping_add(127) << 23);
    (scale * r).mul_add(p, scale - 1.0)
}

/// SELU with PyTorch's constants.
#[inline(always)]
pub fn selu(x: f32) -> f32 {
    const ALPHA: f32 = 1.673_263_2;
    const SCALE: f32 = 1.050_701;
    // Not `x.min(0.0)`, which would turn NaN into 0.
    let neg = SCALE * ALPHA * expm1_nonpositive(if x > 0.0 { 0.0 } else { x });
    if x > 0.0 { SCALE * x } else { neg }
}

dispatched! {
    /// [`selu`] in place, with [`exp_shift_sum`]'s run-time dispatch.
    pub fn selu_inplace / selu_inplace_generic(x: &mut [f32]) -> () {
        for v in x.iter_mut() {
            *v = selu(*v);
        }
    }
}

/// erf(x), absolute error below 6e-7 in f32 (the formula's own 1.5e-7, then f32 rounding; PyTorch's has the same):
/// Abramowitz and Stegun 7.1.26, the formula of
/// PyTorch's vectorized CPU `erf` (and so of its `GELU`); branch-free so that it vectorizes.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (0.327_591_1f32).mul_add(a, 1.0);
    let r = 1.061_405_4f32
        .mul_add(t, -1.453_152)
        .mul_add(t, 1.421_413_8)
        .mul_add(t, -0.284_496_74)
        .mul_add(t, 0.254_829_6);
    let y = (-(t * fast_exp(-(a * a)))).mul_add(r, 1.0);
    y.copysign(x)
}

dispatched! {
    /// GELU (the erf form, PyTorch's `nn.GELU()`) in place, `0.5 x (1 + erf(x / sqrt 2))` with
    /// [`erf`], with [`exp_shift_sum`]'s run-time dispatch.
    pub fn gelu_inplace / gelu_inplace_generic(x: &mut [f32]) -> () {
        for v in x.iter_mut() {
            let h = 0.5 * *v;
            *v = h.mul_add(erf(*v * std::f32::consts::FRAC_1_SQRT_2), h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gelu_matches_the_exact_formula() {
        // Against erf in f64 (libm's, through candle's), over the range that matters and its
        // tails; NaN stays NaN.
        let exact = |x: f64| 0.5 * x * (1.0 + candle_core::cpu::erf::erf_f64(x / 2f64.sqrt()));
        let mut xs: Vec<f32> = (0..60000).map(|i| -30.0 + i as f32 * 0.001).collect();
        xs.extend([0.0, -0.0, 1e-30, -1e-30, 40.0, -40.0, f32::MAX, -f32::MAX]);
        let mut got = xs.clone();
        gelu_inplace(&mut got);
        for (&x, &g) in xs.iter().zip(&got) {
            let want = exact(x as f64);
            let err = (g as f64 - want).abs();
            assert!(
                err <= 3e-7 * (x.abs() as f64).max(1.0) + 2e-7 * want.abs(),
                "gelu({x}) = {g}, want {want}"
            );
        }
        for &x in xs.iter().filter(|x| x.abs() < 10.0) {
            let want = candle_core::cpu::erf::erf_f64(x as f64);
            assert!(
                (erf(x) as f64 - want).abs() < 6e-7,
                "erf({x}) = {}, want {want}",
                erf(x)
            );
        }
        let mut nan = [f32::NAN];
        gelu_inplace(&mut nan);
        assert!(nan[0].is_nan());
    }

    #[test]
    fn selu_matches_the_exact_formula() {
        let exact = |x: f64| {
            let (alpha, scale) = (1.673_263_242_354_377_3, 1.050_700_987_355_480_5);
            if x > 0.0 {
                scale * x
            } else {
                scale * alpha * x.exp_m1()
            }
        };
        let mut xs: Vec<f32> = (0..40000).map(|i| -100.0 + i as f32 * 0.0026).collect();
        xs.extend([
            0.0,
            -0.0,
            -1e-30,
            -1e-8,
            -0.5,
            -0.499_999_97,
            -0.500_000_06,
            f32::NEG_INFINITY,
        ]);
        let mut got = xs.clone();
        selu_inplace(&mut got);
        for (&x, &g) in xs.iter().zip(&got) {
            let want = exact(x as f64);
            let err = (g as f64 - want).abs();
            assert!(
                err <= 5e-7 * want.abs() + 1e-37,
                "selu({x}) = {g}, want {want}"
            );
        }
        assert_eq!(selu(f32::NEG_INFINITY), -1.758_099_3);
        assert!(selu(f32::NAN).is_nan());
    }

    #[test]
    fn fast_exp_is_accurate() {
        for i in 0..20000 {
            let x = -87.0 + i as f32 * 0.0044;
            let want = (x as f64).exp();
            let got = fast_exp(x) as f64;
            assert!(
                ((got - want) / want).abs() < 5e-7,
                "exp({x}) = {got}, want {want}"
            );
        }
        assert_eq!(fast_exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(fast_exp(-200.0), 0.0);
    }
}
