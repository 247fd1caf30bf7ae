//! JPEG decoding that gives libjpeg-turbo's pixels exactly: the pixels of OpenCV's `imread`
//! (OpenCV bundles libjpeg-turbo and keeps its defaults), which is how the original pipelines
//! we compare against (LightGlue, ALIKED, DISK, `cv2.SIFT`) read their images. Other decoders
//! round differently (zune-jpeg changes 2.6-21.6 % of the RGB values of camera JPEGs by up to
//! 5 levels), and a learned detector's keypoints move with them.
//!
//! The work is split as libjpeg splits it, each part in its own file:
//! - `markers` (`jdmarker.c`, `jdinput.c`): the segments, the frame, each scan driven MCU by
//!   MCU with its restart markers, libjpeg's colour-space rules (JFIF, Adobe, component ids);
//! - entropy decoding: `huffman` (`jdhuff.c`, `jdphuff.c`: sequential and progressive) and
//!   `arith` (`jdarith.c`: the QM coder, sequential and progressive);
//! - `smooth` (`jdcoefct.c`): libjpeg's block smoothing of progressive files whose low
//!   frequencies are not all known;
//! - `idct` (`jidctint.c`, `jidctred.c`): the accurate integer inverse DCT, full and reduced
//!   (1/2, 1/4, 1/8), with the arithmetic of libjpeg-turbo's x86 SIMD code (which OpenCV
//!   runs; the same as the C code's for a sound file, not for a damaged one);
//! - `color` (`jdsample.c`, `jdcolor.c`): fancy upsampling, YCbCr and YCCK conversion, and
//!   OpenCV's conversion of CMYK to colour and gray.
//!
//! What is decoded: every 8-bit DCT JPEG libjpeg-turbo decodes (SOF0, SOF1, SOF2, SOF9,
//! SOF10): baseline, extended, progressive, arithmetic-coded; restart intervals of any length;
//! 1 (gray), 3 (YCbCr, RGB) or 4 (CMYK, YCCK) components, any sampling libjpeg accepts. 12-bit
//! and lossless files are refused with a message naming what the file is. Where libjpeg only
//! warns (extraneous bytes before a marker, a missing end marker after a whole image,
//! anything after a single-scan file's scan, which OpenCV's `imread` ignores) the pixels are
//! the same and the warnings are returned; a file without Huffman tables (a Motion-JPEG frame)
//! takes the standard ones, as libjpeg-turbo does; where it would invent pixels (an
//! invalid Huffman code, data cut before the image ends) the file is refused as [`CORRUPT`].

mod arith;
mod color;
mod huffman;
mod idct;
mod markers;
mod smooth;

use color::{Plane, cmyk_gray_row, cmyk_rgb_row, upsample, upsample_row, ycc_row, ycck_row};
use markers::{ColorSpace, Frame};
use rayon::prelude::*;

/// A decoded image: `channels` (1 or 3) interleaved 8-bit samples per pixel, rows top-down.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded {
    pub width: u32,
    pub height: u32,
    pub channels: usize,
    pub data: Vec<u8>,
    /// What libjpeg would have warned about (none of it changes a pixel).
    pub warnings: Vec<String>,
}

/// The output a caller wants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Output {
    /// One channel: the luma of a YCbCr file (libjpeg's `JCS_GRAYSCALE`), OpenCV's gray of an
    /// RGB or CMYK one.
    Gray,
    /// The file's own: gray for a one-component file, RGB for the others.
    Native,
}

/// Why a file is not decoded.
pub type Refusal = String;

/// How a refusal for broken entropy-coded data or a cut file begins: libjpeg would decode
/// such a file only by inventing pixels. Every other refusal names what the file is (12-bit,
/// lossless, not a JPEG, too large).
pub const CORRUPT: &str = "corrupt JPEG data: ";

/// A refusal for broken entropy-coded data ([`CORRUPT`]).
fn corrupt(why: &str) -> Refusal {
    format!("{CORRUPT}{why}")
}

/// Zigzag position -> natural (row-major) position, with libjpeg's 16 extra entries so that a
/// corrupt run past the end lands on the last coefficient.
const NATURAL: [usize; 80] = {
    let zz: [usize; 64] = [
        0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27,
        20, 13, 6, 7, 14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51,
        58, 59, 52, 45, 38, 31, 39, 46, 53, 60, 61, 54, 47, 55, 62, 63,
    ];
    let mut t = [63usize; 80];
    let mut i = 0;
    while i < 64 {
        t[i] = zz[i];
        i += 1;
    }
    t
};

/// Decodes a JPEG as libjpeg-turbo does, or says why not. `max_pixels` bounds the frame.
pub fn decode(bytes: &[u8], output: Output, max_pixels: u64) -> Result<Decoded, Refusal> {
    decode_scaled(bytes, output, max_pixels, 1)
}

/// The scale denominators libjpeg's DCT scaling gives here (`scale_num = 1`): the image comes
/// out `ceil(size / denom)` on each side.
pub const SCALES: [usize; 4] = [1, 2, 4, 8];

/// [`decode`] at `1 / denom` of the size (`denom` one of [`SCALES`]) as libjpeg-turbo decodes
/// with `scale_num = 1, scale_denom = denom` (OpenCV's `IMREAD_REDUCED_COLOR_2/4/8`): each
/// block's low frequencies through a reduced inverse DCT (`jidctred.c`), and the chroma of a
/// subsampled file scaled less where that spares its upsampling (`jdmaster.c`). Entropy decoding
/// is the same; the inverse DCT, upsampling and colour conversion have 1 / denom^2 of the work.
pub fn decode_scaled(
    bytes: &[u8],
    output: Output,
    max_pixels: u64,
    denom: usize,
) -> Result<Decoded, Refusal> {
    if !SCALES.contains(&denom) {
        return Err(format!("no DCT scaling by 1/{denom}"));
    }
    let frame = crate::timings::stage("entropy", || markers::parse(bytes, max_pixels))?;
    decode_frame(frame, output, denom)
}

/// [`decode_scaled`] at the smallest of [`SCALES`] whose image still has a longer side of at
/// least `long` (1 when none is smaller): the decoded image, the denominator and the full size.
pub fn decode_reduced(
    bytes: &[u8],
    output: Output,
    max_pixels: u64,
    long: usize,
) -> Result<(Decoded, usize, (usize, usize)), Refusal> {
    let frame = crate::timings::stage("entropy", || markers::parse(bytes, max_pixels))?;
    let full = (frame.width, frame.height);
    let side = full.0.max(full.1);
    let denom = SCALES
        .iter()
        .rev()
        .copied()
        .find(|&d| side.div_ceil(d) >= long)
        .unwrap_or(1);
    Ok((decode_frame(frame, output, denom)?, denom, full))
}

/// The pixels of a parsed frame at 1 / `denom` (one of [`SCALES`]).
fn decode_frame(frame: Frame, output: Output, denom: usize) -> Result<Decoded, Refusal> {
    let color = frame.color;
    let gray = output == Output::Gray || color == ColorSpace::Gray;
    // Gray from a YCbCr (or gray) file is its luma; from the others it needs every plane.
    let needed = match color {
        ColorSpace::Gray => 1,
        ColorSpace::YCbCr if gray => 1,
        _ => frame.comps.len(),
    };
    let min = 8 / denom;
    let (w, h) = (
        (frame.width * min).div_ceil(8),
        (frame.height * min).div_ceil(8),
    );
    let smoothing = smooth::applies(&frame);
    let samples = crate::timings::stage("idct", || {
        frame.comps[..needed]
            .iter()
            .map(|c| {
                // A component in no scan keeps zero coefficients through a zero table
                // (jddctmgr.c), as libjpeg leaves it.
                let quant = c.quant.unwrap_or([0; 64]);
                let smoothed;
                let coefs = if smoothing {
                    smoothed = smooth::smoothed(c, frame.mcuy);
                    &smoothed
                } else {
                    &c.coefs
                };
                // jdmaster.c: the component's IDCT size doubles (up to 8) while its sampling
                // ratios stay whole multiples of it.
                let mut ssize = min;
                while ssize < 8
                    && (frame.hmax * min).is_multiple_of(c.h * ssize * 2)
                    && (frame.vmax * min).is_multiple_of(c.v * ssize * 2)
                {
                    ssize *= 2;
                }
                // The upsampler's groups (jdsample.c): this component's h * ssize / min
                // samples make hmax output pixels.
                let (hin, vin) = (c.h * ssize / min, c.v * ssize / min);
                if !frame.hmax.is_multiple_of(hin) || !frame.vmax.is_multiple_of(vin) {
                    return Err(format!(
                        "fractional upsampling at 1/{denom} (sampling {}x{} of {}x{})",
                        c.h, c.v, frame.hmax, frame.vmax
                    ));
                }
                let data = match ssize {
                    8 => idct::inverse_dct(coefs, &quant, c.bw, c.bh),
                    n => idct::inverse_dct_reduced(coefs, &quant, c.bw, c.bh, n),
                };
                Ok(Plane {
                    data,
                    stride: c.bw * ssize,
                    dw: (frame.width * c.h * ssize).div_ceil(frame.hmax * 8),
                    dh: (frame.height * c.v * ssize).div_ceil(frame.vmax * 8),
                    hx: frame.hmax / hin,
                    vy: frame.vmax / vin,
                    // jdsample.c: no fancy upsampling at 1/8 (one sample per block).
                    fancy: min > 1,
                })
            })
            .collect::<Result<Vec<_>, Refusal>>()
    })?;
    let _colour = crate::timings::Stage::start("upsample and colour");
    let out_channels = if gray { 1 } else { 3 };
    let data = if needed == 1 {
        upsample(&samples[0], w, h)
    } else {
        // Rows in parallel bands: each component's row upsampled into a line, then converted.
        const BAND: usize = 16;
        let mut d = vec![0u8; w * h * out_channels];
        d.par_chunks_mut((w * out_channels * BAND).max(1))
            .enumerate()
            .for_each(|(band, rows)| {
                let mut lines = vec![vec![0u8; w]; needed];
                let mut scratch = Vec::new();
                let mut cmyk = vec![0u8; if needed == 4 { 4 * w } else { 0 }];
                for (r, o) in rows.chunks_exact_mut(w * out_channels).enumerate() {
                    let y = band * BAND + r;
                    for (k, line) in lines.iter_mut().enumerate() {
                        upsample_row(&samples[k], y, line, &mut scratch);
                    }
                    convert_row(color, gray, &lines, &mut cmyk, o);
                }
            });
        d
    };
    Ok(Decoded {
        width: w as u32,
        height: h as u32,
        channels: out_channels,
        data,
        warnings: frame.warnings,
    })
}

/// One output row from the components' upsampled rows (`lines`): libjpeg's colour conversion
/// to RGB or CMYK, then OpenCV's of CMYK; `cmyk` is scratch of 4 samples a pixel.
fn convert_row(color: ColorSpace, gray: bool, lines: &[Vec<u8>], cmyk: &mut [u8], o: &mut [u8]) {
    match color {
        ColorSpace::Cmyk | ColorSpace::Ycck => {
            let [a, b, c, k] = [&lines[0], &lines[1], &lines[2], &lines[3]];
            if color == ColorSpace::Ycck {
                ycck_row(a, b, c, k, cmyk);
            } else {
                for (p, (((&a, &b), &c), &k)) in
                    cmyk.chunks_exact_mut(4).zip(a.iter().zip(b).zip(c).zip(k))
                {
                    p.copy_from_slice(&[a, b, c, k]);
                }
            }
            if gray {
                cmyk_gray_row(cmyk, o)
            } else {
                cmyk_rgb_row(cmyk, o)
            }
        }
        _ => {
            let [a, b, c] = [&lines[0], &lines[1], &lines[2]];
            match (gray, color == ColorSpace::Rgb) {
                // libjpeg's rgb_gray_convert (an RGB file asked for gray).
                (true, _) => {
                    for (o, ((&r, &g), &b)) in o.iter_mut().zip(a.iter().zip(b).zip(c)) {
                        let (r, g, b) = (r as i32, g as i32, b as i32);
                        *o = ((19595 * r + 38470 * g + 7471 * b + 32768) >> 16) as u8;
                    }
                }
                (false, true) => {
                    for (o, ((&r, &g), &b)) in o.chunks_exact_mut(3).zip(a.iter().zip(b).zip(c)) {
                        o.copy_from_slice(&[r, g, b]);
                    }
                }
                (false, false) => ycc_row(a, b, c, o),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> Vec<u8> {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/jpeg");
        std::fs::read(dir.join(name)).unwrap()
    }

    /// The offset of marker `FF m`'s segment length.
    fn segment(b: &[u8], m: u8) -> usize {
        b.windows(2).position(|w| w == [0xff, m]).unwrap() + 2
    }

    fn len_at(b: &[u8], i: usize) -> usize {
        u16::from_be_bytes([b[i], b[i + 1]]) as usize
    }

    #[test]
    fn what_is_not_decoded_here_is_refused_with_its_reason() {
        assert!(decode(b"\x89PNG\r\n", Output::Native, 1 << 30).is_err());
        let good = fixture("420.jpg");
        assert!(decode(&good, Output::Native, 1 << 30).is_ok());
        // 61 x 45 is above a 2000-pixel bound.
        assert!(
            decode(&good, Output::Native, 2000)
                .unwrap_err()
                .contains("too large")
        );
        let sof = segment(&good, 0xc0);
        let mut twelve = good.clone();
        twelve[sof + 2] = 12;
        assert!(
            decode(&twelve, Output::Native, 1 << 30)
                .unwrap_err()
                .contains("12-bit")
        );
        let mut lossless = good.clone();
        lossless[sof - 1] = 0xc3;
        assert!(
            decode(&lossless, Output::Native, 1 << 30)
                .unwrap_err()
                .contains("lossless")
        );
        let mut fractional = good.clone();
        // Chroma 3 x 1 against luma 2 x 2.
        fractional[sof + 2 + 6 + 3 + 1] = 0x31;
        assert!(decode(&fractional, Output::Native, 1 << 30).is_err());
    }

    #[test]
    fn a_progressive_file_decodes_to_its_sequential_copy_s_pixels() {
        // 420-progressive-sequential.jpg is `jpegtran -optimize` of 420-progressive.jpg: the
        // same coefficients in one sequential scan.
        let base = decode(
            &fixture("420-progressive-sequential.jpg"),
            Output::Native,
            1 << 30,
        )
        .unwrap();
        let prog = decode(&fixture("420-progressive.jpg"), Output::Native, 1 << 30).unwrap();
        assert_eq!((prog.width, prog.height), (base.width, base.height));
        assert_eq!(prog.data, base.data);
    }

    #[test]
    fn a_file_without_huffman_tables_decodes_with_the_standard_ones() {
        // 420.jpg was written with annex K.3's tables (OpenCV's default), so without its DHT
        // segments (as Motion-JPEG frames come) it decodes to the same pixels.
        let good = fixture("420.jpg");
        let mut bare = good.clone();
        while let Some(at) = bare.windows(2).position(|w| w == [0xff, 0xc4]) {
            let len = len_at(&bare, at + 2);
            bare.drain(at..at + 2 + len);
        }
        assert!(bare.len() < good.len() - 400);
        let want = decode(&good, Output::Native, 1 << 30).unwrap();
        assert_eq!(
            decode(&bare, Output::Native, 1 << 30).unwrap().data,
            want.data
        );
        // Tables 2 and 3 have no standard one: refused, naming the table.
        let sos = segment(&bare, 0xda);
        let mut odd = bare.clone();
        odd[sos + 4] = 0x22;
        let e = decode(&odd, Output::Native, 1 << 30).unwrap_err();
        assert!(e.contains("Huffman table 2"), "{e}");
    }

    #[test]
    fn broken_entropy_coded_data_is_refused_not_decoded_to_garbage() {
        for name in ["420-restart.jpg", "411.jpg", "gray.jpg", "420-large.jpg"] {
            let good = fixture(name);
            decode(&good, Output::Native, 1 << 30).unwrap();
            let sos = segment(&good, 0xda);
            let data = sos + len_at(&good, sos);
            let eoi = good.len() - 2;
            assert_eq!(&good[eoi..], &[0xff, 0xd9]);
            // Cut anywhere inside the scan, the end marker still after it: refused.
            for cut in (data..eoi - 8).step_by(7) {
                let mut bad = good[..cut].to_vec();
                bad.extend([0xff, 0xd9]);
                let e = decode(&bad, Output::Native, 1 << 30).unwrap_err();
                assert!(e.starts_with(CORRUPT), "{name} cut at {cut}: {e}");
                // Without the end marker too.
                let e = decode(&good[..cut], Output::Native, 1 << 30).unwrap_err();
                assert!(e.starts_with(CORRUPT), "{name} cut at {cut}: {e}");
            }
            // A marker inside the scan (an APP marker, or a restart marker where none belongs).
            for marker in [0xe1u8, 0xd5] {
                let mut bad = good.clone();
                let at = data + (eoi - data) / 3;
                bad.splice(at..at, [0xff, marker, 0x00, 0x02]);
                assert!(
                    decode(&bad, Output::Native, 1 << 30).is_err(),
                    "{name} {marker:x}"
                );
            }
        }
        // Restart markers swapped: refused by their order.
        let good = fixture("420-restart.jpg");
        let rst: Vec<usize> = (0..good.len() - 1)
            .filter(|&i| good[i] == 0xff && (0xd0..=0xd7).contains(&good[i + 1]))
            .collect();
        assert!(rst.len() >= 2);
        let mut bad = good.clone();
        bad.swap(rst[0] + 1, rst[1] + 1);
        let e = decode(&bad, Output::Native, 1 << 30).unwrap_err();
        assert!(e.contains("restart marker"), "{e}");
    }

    #[test]
    fn what_libjpeg_only_warns_about_decodes_to_the_same_pixels_with_a_warning() {
        let good = fixture("420-restart.jpg");
        let want = decode(&good, Output::Native, 1 << 30).unwrap();
        assert!(want.warnings.is_empty(), "{:?}", want.warnings);
        // Junk before a restart marker, and before the end marker; the end marker missing.
        let rst = (0..good.len() - 1)
            .find(|&i| good[i] == 0xff && (0xd0..=0xd7).contains(&good[i + 1]))
            .unwrap();
        let mut junk = good.clone();
        junk.splice(rst..rst, [0x12, 0x34, 0x56]);
        let eoi = junk.len() - 2;
        junk.splice(eoi..eoi, [0x77]);
        let got = decode(&junk, Output::Native, 1 << 30).unwrap();
        assert_eq!(got.data, want.data);
        assert_eq!(got.warnings.len(), 2, "{:?}", got.warnings);
        assert!(
            got.warnings[0].contains("3 extraneous bytes"),
            "{:?}",
            got.warnings
        );
        let got = decode(&good[..good.len() - 2], Output::Native, 1 << 30).unwrap();
        assert_eq!(got.data, want.data);
        assert_eq!(got.warnings, ["no end-of-image marker"]);
    }

    #[test]
    fn corrupt_and_cut_files_give_an_answer_never_a_panic() {
        for name in [
            "420-restart.jpg",
            "411.jpg",
            "gray.jpg",
            "420-progressive.jpg",
        ] {
            let good = fixture(name);
            let want = decode(&good, Output::Native, 1 << 30).unwrap();
            let mut state = 99u64;
            let mut ok = 0;
            for i in 0..good.len() {
                for flip in [0xffu8, 0x01, 0x80] {
                    let mut bad = good.clone();
                    bad[i] ^= flip;
                    match decode(&bad, Output::Native, 1 << 30) {
                        Ok(d) => {
                            assert_eq!(
                                d.data.len(),
                                d.width as usize * d.height as usize * d.channels
                            );
                            ok += 1;
                        }
                        Err(e) => assert!(!e.is_empty()),
                    }
                }
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                let mut bad = good.clone();
                bad[i] = (state >> 56) as u8;
                let _ = decode(&bad, Output::Gray, 1 << 30);
                let _ = decode_scaled(&bad, Output::Native, 1 << 30, 4);
                let _ = decode(&good[..i], Output::Native, 1 << 30);
            }
            // Many single flips land in entropy-coded data and still decode (to other pixels).
            assert!(
                ok > good.len() / 2,
                "{name}: {ok} of {} decoded",
                3 * good.len()
            );
            assert_eq!(decode(&good, Output::Native, 1 << 30).unwrap(), want);
        }
    }
}
