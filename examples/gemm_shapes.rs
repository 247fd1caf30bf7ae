//! GFLOP/s of the matrix products inside the fused attention kernel (`src/model/fused.rs`), by
//! operand layout, on one thread: a query tile of 128 rows, a key block of 512, d_head = 64, rows
//! of q, k, v 256 floats apart as in the projections. It is the measurement behind the kernel's
//! column-major score blocks.
//!
//!     cargo run --release --example gemm_shapes
//!
//! Operands stay in cache across the repeats, so the figures are upper bounds of what the
//! kernel sees; compare rows of one run (the machine is noisy).

use std::time::Instant;

/// A (rows, columns) strided view: element (i, j) at `i * rs + j * cs`.
#[derive(Clone, Copy)]
struct View {
    rs: isize,
    cs: isize,
}

const ROW_MAJOR_TOKENS: View = View { rs: 256, cs: 1 };

fn col_major(rows: usize) -> View {
    View {
        rs: 1,
        cs: rows as isize,
    }
}

fn row_major(cols: usize) -> View {
    View {
        rs: cols as isize,
        cs: 1,
    }
}

/// `dst (m x n) [+]= lhs (m x k) . rhs (k x n)`, timed over repeats; prints GFLOP/s.
#[allow(clippy::too_many_arguments)]
fn time(
    name: &str,
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    dv: View,
    lhs: &[f32],
    lv: View,
    rhs: &[f32],
    rv: View,
) {
    let extent =
        |v: View, r: usize, c: usize| ((r - 1) as isize * v.rs + (c - 1) as isize * v.cs) as usize;
    assert!(
        extent(dv, m, n) < dst.len()
            && extent(lv, m, k) < lhs.len()
            && extent(rv, k, n) < rhs.len()
    );
    // About 10 GFLOP per row.
    let repeats = (1e10 / (2.0 * (m * n * k) as f64)).clamp(5.0, 5000.0) as usize;
    let t = Instant::now();
    for _ in 0..repeats {
        // SAFETY: the views stay inside the slices (asserted above).
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                dst.as_mut_ptr(),
                dv.cs,
                dv.rs,
                true,
                lhs.as_ptr(),
                lv.cs,
                lv.rs,
                rhs.as_ptr(),
                rv.cs,
                rv.rs,
                1.0f32,
                1e-3f32,
                false,
                false,
                false,
                gemm::Parallelism::None,
            )
        }
    }
    let flops = 2.0 * (m * n * k) as f64 * repeats as f64;
    println!(
        "{name:48} {:6.1} GFLOP/s",
        flops / t.elapsed().as_secs_f64() / 1e9
    );
}

fn main() {
    let (tq, tk, dh) = (128usize, 512usize, 64usize);
    let tokens = vec![0.01f32; 4096 * 256];
    let mut tokens_out = vec![0.0f32; 4096 * 256];
    let block = vec![0.01f32; tq * tk];
    let mut block_out = vec![0.0f32; tq * tk];
    let mut small = vec![0.0f32; tk * dh];
    let kt = View { rs: 1, cs: 256 }; // K^T (or V^T) read from token-major rows
    println!("forward");
    time(
        "S = Q K^T, S row-major",
        (tq, tk, dh),
        &mut block_out,
        row_major(tk),
        &tokens,
        ROW_MAJOR_TOKENS,
        &tokens,
        kt,
    );
    time(
        "S = Q K^T, S column-major",
        (tq, tk, dh),
        &mut block_out,
        col_major(tq),
        &tokens,
        ROW_MAJOR_TOKENS,
        &tokens,
        kt,
    );
    time(
        "acc += P V, P row-major",
        (tq, dh, tk),
        &mut small,
        row_major(dh),
        &block,
        row_major(tk),
        &tokens,
        ROW_MAJOR_TOKENS,
    );
    time(
        "acc += P V, P column-major",
        (tq, dh, tk),
        &mut small,
        row_major(dh),
        &block,
        col_major(tq),
        &tokens,
        ROW_MAJOR_TOKENS,
    );
    println!("backward (dP = dO V^T has the shape of S)");
    let pt_of_row_major = View {
        rs: 1,
        cs: tk as isize,
    };
    let pt_of_col_major = View {
        rs: tq as isize,
        cs: 1,
    };
    time(
        "dV += P^T dO, P row-major",
        (tk, dh, tq),
        &mut tokens_out,
        ROW_MAJOR_TOKENS,
        &block,
        pt_of_row_major,
        &tokens,
        ROW_MAJOR_TOKENS,
    );
    time(
        "dV += P^T dO, P column-major",
        (tk, dh, tq),
        &mut tokens_out,
        ROW_MAJOR_TOKENS,
        &block,
        pt_of_col_major,
        &tokens,
        ROW_MAJOR_TOKENS,
    );
    time(
        "dQ += dS K, dS row-major",
        (tq, dh, tk),
        &mut tokens_out,
        ROW_MAJOR_TOKENS,
        &block,
        row_major(tk),
        &tokens,
        ROW_MAJOR_TOKENS,
    );
    time(
        "dQ += dS K, dS column-major",
        (tq, dh, tk),
        &mut tokens_out,
        ROW_MAJOR_TOKENS,
        &block,
        col_major(tq),
        &tokens,
        ROW_MAJOR_TOKENS,
    );
    let n = 1024;
    let a = vec![0.01f32; n * n];
    let mut c = vec![0.0f32; n * n];
    println!("reference");
    time(
        "1024^3, column-major",
        (n, n, n),
        &mut c,
        col_major(n),
        &a,
        col_major(n),
        &a,
        col_major(n),
    );
}
