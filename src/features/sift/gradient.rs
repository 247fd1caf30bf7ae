//! Gradients of an octave image's samples, as OpenCV's SIFT computes them for orientation
//! histograms and descriptors: orientation by `fastAtan2`, magnitude, Gaussian weight.

/// OpenCV's `fastAtan2`: degrees in [0, 360), a 7th-order polynomial (error about 0.01 deg).
#[inline]
#[allow(clippy::excessive_precision)]
pub(crate) fn fast_atan2(y: f32, x: f32) -> f32 {
    const D: f32 = (180.0 / std::f64::consts::PI) as f32;
    let (p1, p3, p5, p7) = (
        0.9997878412794807 * D,
        -0.3258083974640975 * D,
        0.1555786518463281 * D,
        -0.04432655554792128 * D,
    );
    // Branch-free (selects), so that loops over samples vectorize.
    let (ax, ay) = (x.abs(), y.abs());
    let swap = ax < ay;
    let (num, den) = if swap { (ax, ay) } else { (ay, ax) };
    let eps = f64::EPSILON as f32;
    let c = num / (den + eps);
    let c2 = c * c;
    let p = (((p7 * c2 + p5) * c2 + p3) * c2 + p1) * c;
    let a = if swap { 90.0 - p } else { p };
    let a = if x < 0.0 { 180.0 - a } else { a };
    if y < 0.0 { 360.0 - a } else { a }
}

dispatched! {
    /// Per sample: the gradient's orientation (degrees) into `ori`, and its magnitude times
    /// `exp(w)` into `w` (vectorized: OpenCV's `fastAtan2`, `magnitude`, `exp` passes).
    pub(crate) fn weighted_gradients / weighted_gradients_portable(
        dx: &[f32],
        dy: &[f32],
        w: &mut [f32],
        ori: &mut [f32],
    ) -> () {
        for (((&x, &y), w), o) in dx.iter().zip(dy).zip(w.iter_mut()).zip(ori.iter_mut()) {
            *o = fast_atan2(y, x);
            *w = (x * x + y * y).sqrt() * crate::kernels::fast_exp(*w);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_atan2_is_within_a_hundredth_of_a_degree() {
        for k in 0..720 {
            let a = (k as f64 + 0.3) * std::f64::consts::PI / 360.0;
            let (x, y) = (a.cos() as f32 * 3.0, a.sin() as f32 * 3.0);
            let want = a.to_degrees();
            let got = fast_atan2(y, x) as f64;
            let diff = (got - want + 540.0).rem_euclid(360.0) - 180.0;
            assert!(diff.abs() < 0.01, "{want} {got}");
        }
    }
}
