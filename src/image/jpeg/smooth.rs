//! Block smoothing, as libjpeg-turbo's coefficient controller (`jdcoefct.c`,
//! decompress_smooth_data) applies it to progressive files whose low AC coefficients are not
//! all known to full precision (a file that stops after its DC scans, or after a partial
//! refinement): each block's first 9 AC coefficients that are still zero are estimated from the
//! DC values of the 5 x 5 blocks around it (T.81 annex K.8, on a wider window), and with no AC
//! data at all the DC is interpolated too. libjpeg does this by default (`do_block_smoothing`),
//! and so OpenCV's `imread` does.

use super::markers::{Component, Frame};

/// Natural-order positions of the first 9 zigzag AC coefficients, and the DC.
const POS: [usize; 10] = [0, 1, 8, 16, 9, 2, 3, 10, 17, 24];

/// libjpeg's smoothing_ok: a progressive file, every component's quantization table latched
/// with nonzero steps at the estimated positions and its DC known, and some estimated
/// coefficient not known to its last bit.
pub(super) fn applies(f: &Frame) -> bool {
    if !f.progressive {
        return false;
    }
    let mut useful = false;
    for c in &f.comps {
        let Some(q) = &c.quant else { return false };
        if POS.iter().any(|&p| q[p] == 0) || c.coef_bits[0] < 0 {
            return false;
        }
        useful |= c.coef_bits[1..10].iter().any(|&b| b != 0);
    }
    useful
}

/// One estimate: `num / (q * 256)` rounded, at most `2^al - 1` in magnitude when the
/// coefficient is known to bit `al` (al > 0).
fn predict(num: i64, q: i64, al: i8) -> i16 {
    let clamp = |p: i64| {
        if al > 0 && p >= 1 << al {
            (1 << al) - 1
        } else {
            p
        }
    };
    let pred = if num >= 0 {
        clamp(((q << 7) + num) / (q << 8))
    } else {
        -clamp(((q << 7) - num) / (q << 8))
    };
    pred as i16
}

/// The component's coefficients with libjpeg's estimates filled in; `imcu_rows` is the frame's
/// count of MCU rows (libjpeg's `total_iMCU_rows`).
pub(super) fn smoothed(c: &Component, imcu_rows: usize) -> Vec<i16> {
    let mut out = c.coefs.clone();
    let q = c.quant.expect("applies() checked the table");
    let qv = |k: usize| q[POS[k]] as i64;
    let bits = &c.coef_bits;
    let change_dc = bits[1..10].iter().all(|&b| b == -1);
    let (wb, hb) = c.blocks();
    let dc_at = |row: usize, col: usize| c.coefs[(row * c.bw + col) * 64] as i64;
    for r in 0..imcu_rows {
        // jdcoefct.c counts the last iMCU row's block rows, and from them the image's, as it
        // does (the neighbour rows it picks are then the same as by the true counts).
        let block_rows = if r + 1 < imcu_rows || hb % c.v == 0 {
            c.v
        } else {
            hb % c.v
        };
        let image_rows = block_rows * imcu_rows;
        for br in 0..block_rows {
            let (img_row, row) = (r * block_rows + br, r * c.v + br);
            let prev = if img_row > 0 { row - 1 } else { row };
            let pp = if img_row > 1 { row - 2 } else { prev };
            let next = if img_row + 1 < image_rows {
                row + 1
            } else {
                row
            };
            let nn = if img_row + 2 < image_rows {
                row + 2
            } else {
                next
            };
            let rows = [pp, prev, row, next, nn];
            let mut d = [[0i64; 5]; 5];
            for (k, &rr) in rows.iter().enumerate() {
                d[k] = [dc_at(rr, 0); 5];
            }
            let last = wb - 1;
            for col in 0..wb {
                if col == 0 && col < last {
                    for (k, &rr) in rows.iter().enumerate() {
                        d[k][3] = dc_at(rr, 1);
                        d[k][4] = d[k][3];
                    }
                }
                if col + 1 < last {
                    for (k, &rr) in rows.iter().enumerate() {
                        d[k][4] = dc_at(rr, col + 2);
                    }
                }
                let at = (row * c.bw + col) * 64;
                estimate(&mut out[at..at + 64], &d, bits, &qv, change_dc);
                for dk in &mut d {
                    dk.copy_within(1..5, 0);
                }
            }
        }
    }
    out
}

/// The estimates of one block from the DC values `d` around it (d[2][2] its own), libjpeg's
/// integer kernels.
fn estimate(
    w: &mut [i16],
    d: &[[i64; 5]; 5],
    bits: &[i8; 64],
    qv: &impl Fn(usize) -> i64,
    change_dc: bool,
) {
    // DC01..DC25 of jdcoefct.c, row by row.
    let dc = |n: usize| d[(n - 1) / 5][(n - 1) % 5];
    let q00 = qv(0);
    let mut set = |k: usize, num: i64| {
        let al = bits[k];
        if al != 0 && w[POS[k]] == 0 {
            w[POS[k]] = predict(q00 * num, qv(k), al);
        }
    };
    // AC01
    set(
        1,
        if change_dc {
            -dc(1) - dc(2) + dc(4) + dc(5) - 3 * dc(6) + 13 * dc(7) - 13 * dc(9) + 3 * dc(10)
                - 3 * dc(11)
                + 38 * dc(12)
                - 38 * dc(14)
                + 3 * dc(15)
                - 3 * dc(16)
                + 13 * dc(17)
                - 13 * dc(19)
                + 3 * dc(20)
                - dc(21)
                - dc(22)
                + dc(24)
                + dc(25)
        } else {
            -7 * dc(11) + 50 * dc(12) - 50 * dc(14) + 7 * dc(15)
        },
    );
    // AC10
    set(
        2,
        if change_dc {
            -dc(1) - 3 * dc(2) - 3 * dc(3) - 3 * dc(4) - dc(5) - dc(6)
                + 13 * dc(7)
                + 38 * dc(8)
                + 13 * dc(9)
                - dc(10)
                + dc(16)
                - 13 * dc(17)
                - 38 * dc(18)
                - 13 * dc(19)
                + dc(20)
                + dc(21)
                + 3 * dc(22)
                + 3 * dc(23)
                + 3 * dc(24)
                + dc(25)
        } else {
            -7 * dc(3) + 50 * dc(8) - 50 * dc(18) + 7 * dc(23)
        },
    );
    // AC20
    set(
        3,
        if change_dc {
            dc(3) + 2 * dc(7) + 7 * dc(8) + 2 * dc(9) - 5 * dc(12) - 14 * dc(13) - 5 * dc(14)
                + 2 * dc(17)
                + 7 * dc(18)
                + 2 * dc(19)
                + dc(23)
        } else {
            -dc(3) + 13 * dc(8) - 24 * dc(13) + 13 * dc(18) - dc(23)
        },
    );
    // AC11
    set(
        4,
        if change_dc {
            -dc(1) + dc(5) + 9 * dc(7) - 9 * dc(9) - 9 * dc(17) + 9 * dc(19) + dc(21) - dc(25)
        } else {
            dc(10) + dc(16) - 10 * dc(17) + 10 * dc(19) - dc(2) - dc(20) + dc(22) - dc(24) + dc(4)
                - dc(6)
                + 10 * dc(7)
                - 10 * dc(9)
        },
    );
    // AC02
    set(
        5,
        if change_dc {
            2 * dc(7) - 5 * dc(8) + 2 * dc(9) + dc(11) + 7 * dc(12) - 14 * dc(13)
                + 7 * dc(14)
                + dc(15)
                + 2 * dc(17)
                - 5 * dc(18)
                + 2 * dc(19)
        } else {
            -dc(11) + 13 * dc(12) - 24 * dc(13) + 13 * dc(14) - dc(15)
        },
    );
    if change_dc {
        // AC03, AC12, AC21, AC30
        set(6, dc(7) - dc(9) + 2 * dc(12) - 2 * dc(14) + dc(17) - dc(19));
        set(7, dc(7) - 3 * dc(8) + dc(9) - dc(17) + 3 * dc(18) - dc(19));
        set(8, dc(7) - dc(9) - 3 * dc(12) + 3 * dc(14) + dc(17) - dc(19));
        set(9, dc(7) + 2 * dc(8) + dc(9) - dc(17) - 2 * dc(18) - dc(19));
        // The DC itself, by a Gaussian-like kernel that keeps the average.
        let num = q00
            * (-2 * dc(1) - 6 * dc(2) - 8 * dc(3) - 6 * dc(4) - 2 * dc(5) - 6 * dc(6)
                + 6 * dc(7)
                + 42 * dc(8)
                + 6 * dc(9)
                - 6 * dc(10)
                - 8 * dc(11)
                + 42 * dc(12)
                + 152 * dc(13)
                + 42 * dc(14)
                - 8 * dc(15)
                - 6 * dc(16)
                + 6 * dc(17)
                + 42 * dc(18)
                + 6 * dc(19)
                - 6 * dc(20)
                - 2 * dc(21)
                - 6 * dc(22)
                - 8 * dc(23)
                - 6 * dc(24)
                - 2 * dc(25));
        w[0] = predict(num, q00, 0);
    }
}
