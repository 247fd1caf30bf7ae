//! Matrix products on raw CPU buffers, through the `gemm` crate: the one GEMM entry point of the
//! dense layers (`model::dense`) and the convolutions (`features::conv`).

use candle_core::WithDType;

/// `dst (m x n, row stride dst_rs) [+]= lhs . rhs`, with `lhs(i, p) = lhs[i lrs + p lcs]` and
/// `rhs(p, j) = rhs[p rrs + j rcs]`; parallel over the current rayon pool when it has several
/// threads and the product is large enough to pay for it.
///
/// # Safety
/// The pointers must cover the ranges the shapes and strides address.
pub(crate) unsafe fn matmul<T: WithDType>(
    shape: (usize, usize, usize),
    dst: *mut T,
    dst_rs: usize,
    accumulate: bool,
    lhs: (*const T, usize, usize),
    rhs: (*const T, usize, usize),
) {
    let (m, n, k) = shape;
    let threads = rayon::current_num_threads();
    let parallel = threads > 1 && m * n * k >= 1 << 18;
    // SAFETY: forwarded from the caller.
    unsafe { matmul_on(shape, dst, dst_rs, accumulate, lhs, rhs, parallel) }
}

/// [`matmul`] with the parallelism chosen by the caller (`false` inside a parallel loop that
/// already splits the work).
///
/// # Safety
/// The pointers must cover the ranges the shapes and strides address.
pub(crate) unsafe fn matmul_on<T: WithDType>(
    (m, n, k): (usize, usize, usize),
    dst: *mut T,
    dst_rs: usize,
    accumulate: bool,
    (lhs, lrs, lcs): (*const T, usize, usize),
    (rhs, rrs, rcs): (*const T, usize, usize),
    parallel: bool,
) {
    let par = match rayon::current_num_threads() {
        t if parallel && t > 1 => gemm::Parallelism::Rayon(t),
        _ => gemm::Parallelism::None,
    };
    // SAFETY: forwarded from the caller.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs,
            lcs as isize,
            lrs as isize,
            rhs,
            rcs as isize,
            rrs as isize,
            T::one(),
            T::one(),
            false,
            false,
            false,
            par,
        );
    }
}
