//! Baseline JPEG decoding that gives libjpeg-turbo's pixels exactly: the pixels of OpenCV's
//! `imread` (OpenCV bundles libjpeg-turbo and keeps its defaults), which is how the original
//! pipelines we compare against (LightGlue, ALIKED, DISK, `cv2.SIFT`) read their images. Other
//! decoders round differently (through the `image` crate, zune-jpeg changes 2.6-21.6 % of the
//! RGB values of the dev set's camera JPEGs by up to 5 levels), and a learned detector's
//! keypoints move with them. What has to match libjpeg-turbo, and does here:
//! - the accurate integer inverse DCT (`jidctint.c`, `JDCT_ISLOW`, the default): Loeffler,
//!   Ligtenberg and Moschytz's factorization with 13-bit constants, two passes with 2 extra bits
//!   between them, its output range limiting;
//! - "fancy" upsampling of subsampled chroma (`jdsample.c`): the triangle filter, weights 3/4
//!   and 1/4 in each upsampled direction, with libjpeg's rounding biases that alternate between
//!   output pixels, edge samples replicated;
//! - YCbCr to RGB by libjpeg's tables (`jdcolor.c`, 16-bit fixed point); grayscale output from
//!   a color file is the luma channel; RGB files (Adobe transform 0, or components named R G B)
//!   are taken as they are.
//!
//! What is decoded here: sequential Huffman-coded 8-bit JPEGs (SOF0, SOF1) with 1 or 3
//! components, any integral sampling factors, restart intervals, interleaved or not. Everything
//! else (progressive, arithmetic-coded, 12-bit, lossless, CMYK) and any corrupt stream is
//! refused with a reason, and the caller decodes the file with the `image` crate as before.

use rayon::prelude::*;

/// A decoded image: `channels` (1 or 3) interleaved 8-bit samples per pixel, rows top-down.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded {
    pub width: u32,
    pub height: u32,
    pub channels: usize,
    pub data: Vec<u8>,
}

/// The output a caller wants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Output {
    /// One channel: the luma of a color file (libjpeg's `JCS_GRAYSCALE`).
    Gray,
    /// The file's own: gray for a one-component file, RGB for a color one.
    Native,
}

/// Why a file is not decoded here (the caller falls back to another decoder).
pub type Refusal = String;

/// How a refusal for broken entropy-coded data begins: such a file is corrupt, and no other
/// decoder may be tried on it (a lenient one decodes it to garbage); every other refusal is of
/// what this decoder does not do (progressive, arithmetic coding, ...), left to another.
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

/// The most blocks one interleaved MCU may hold (libjpeg's `D_MAX_BLOCKS_IN_MCU`).
const MAX_BLOCKS_IN_MCU: usize = 10;

/// A Huffman table: a 9-bit lookahead table for short codes, the canonical code ranges for
/// longer ones (libjpeg's `maxcode` / `valoffset`).
#[derive(Debug, Clone)]
struct Huffman {
    /// For each 9-bit prefix: `length << 8 | symbol`, 0 when the code is longer than 9 bits.
    fast: Vec<u16>,
    /// Largest code of each length (index 1..=16), -1 if none.
    maxcode: [i32; 17],
    /// Index of the first symbol of each length in `values`, minus that length's first code.
    valoffset: [i32; 17],
    values: Vec<u8>,
}

const FAST_BITS: u32 = 9;

impl Huffman {
    fn new(counts: &[u8; 16], values: &[u8]) -> Result<Self, Refusal> {
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        if total > 256 || total != values.len() {
            return Err("bad Huffman table".into());
        }
        let mut fast = vec![0u16; 1 << FAST_BITS];
        let (mut maxcode, mut valoffset) = ([-1i32; 17], [0i32; 17]);
        let (mut code, mut k) = (0u32, 0usize);
        for len in 1..=16u32 {
            let n = counts[len as usize - 1] as usize;
            if n > 0 {
                valoffset[len as usize] = k as i32 - code as i32;
                for _ in 0..n {
                    // More codes than the length has: an invalid table (and, unchecked, an
                    // index past the lookahead table).
                    if code >= 1 << len {
                        return Err("bad Huffman table".into());
                    }
                    if len <= FAST_BITS {
                        let shift = FAST_BITS - len;
                        for low in 0..(1u32 << shift) {
                            fast[((code << shift) | low) as usize] =
                                ((len << 8) | values[k] as u32) as u16;
                        }
                    }
                    code += 1;
                    k += 1;
                }
                maxcode[len as usize] = code as i32 - 1;
            }
            code <<= 1;
        }
        Ok(Huffman {
            fast,
            maxcode,
            valoffset,
            values: values.to_vec(),
        })
    }
}

/// The entropy-coded bits of a scan: bytes with `FF 00` unstuffed; at a marker (or the end of
/// the data) it stops and supplies zero bits, as libjpeg does. Unlike libjpeg, which warns and
/// goes on, a block that needed those zero bits is refused ([`Bits::check_not_past_end`]): the
/// scan was cut, or a marker stands inside it.
struct Bits<'a> {
    data: &'a [u8],
    pos: usize,
    acc: u64,
    n: u32,
    at_marker: bool,
    /// How many of the `n` bits in `acc` (its lowest ones) are zeros supplied past the data.
    padding: u32,
}

impl<'a> Bits<'a> {
    fn new(data: &'a [u8], pos: usize) -> Self {
        Bits {
            data,
            pos,
            acc: 0,
            n: 0,
            at_marker: false,
            padding: 0,
        }
    }

    fn fill(&mut self) {
        while self.n <= 56 {
            let mut byte = 0u8;
            if self.at_marker {
                self.padding += 8;
            } else {
                match self.data.get(self.pos) {
                    None => {
                        self.at_marker = true;
                        self.padding += 8;
                    }
                    Some(&0xff) => match self.data.get(self.pos + 1) {
                        Some(0) => {
                            byte = 0xff;
                            self.pos += 2;
                        }
                        _ => {
                            self.at_marker = true;
                            self.padding += 8;
                        }
                    },
                    Some(&b) => {
                        byte = b;
                        self.pos += 1;
                    }
                }
            }
            self.acc = (self.acc << 8) | byte as u64;
            self.n += 8;
        }
    }

    #[inline]
    fn peek(&mut self, k: u32) -> u32 {
        if self.n < k {
            self.fill();
        }
        ((self.acc >> (self.n - k)) & ((1u64 << k) - 1)) as u32
    }

    #[inline]
    fn consume(&mut self, k: u32) {
        self.n -= k;
    }

    #[inline]
    fn get(&mut self, k: u32) -> u32 {
        if k == 0 {
            return 0;
        }
        let v = self.peek(k);
        self.consume(k);
        v
    }

    fn symbol(&mut self, t: &Huffman) -> Result<u8, Refusal> {
        let e = t.fast[self.peek(FAST_BITS) as usize];
        if e != 0 {
            self.consume((e >> 8) as u32);
            return Ok(e as u8);
        }
        for len in FAST_BITS + 1..=16 {
            let code = self.peek(len) as i32;
            if code <= t.maxcode[len as usize] {
                self.consume(len);
                let i = (t.valoffset[len as usize] + code) as usize;
                return t
                    .values
                    .get(i)
                    .copied()
                    .ok_or(corrupt("a Huffman code that decodes to no symbol"));
            }
        }
        Err(corrupt("a Huffman code that decodes to no symbol"))
    }

    /// `s` bits as a signed value (JPEG's EXTEND).
    #[inline]
    fn signed(&mut self, s: u32) -> i32 {
        if s == 0 {
            return 0;
        }
        let v = self.get(s) as i32;
        if v < (1 << (s - 1)) {
            v - (1 << s) + 1
        } else {
            v
        }
    }

    /// Refuses a block decoded from bits past the data: the padding is the lowest bits of the
    /// accumulator, so some of it was consumed when fewer bits are left than were padded.
    #[inline]
    fn check_not_past_end(&self) -> Result<(), Refusal> {
        if self.n < self.padding {
            Err(corrupt(
                "the entropy-coded data ends inside a block (the file is cut, or a marker stands \
                 inside a scan)",
            ))
        } else {
            Ok(())
        }
    }

    /// At a restart: drops the bits left in the byte and reads the marker `FF D0+expected`.
    fn restart(&mut self, expected: u8) -> Result<(), Refusal> {
        self.acc = 0;
        self.n = 0;
        self.padding = 0;
        if self.at_marker && self.data.get(self.pos + 1) == Some(&(0xd0 + expected)) {
            self.pos += 2;
            self.at_marker = false;
            Ok(())
        } else {
            Err(corrupt("restart marker missing or out of order"))
        }
    }
}

#[derive(Debug, Clone)]
struct Component {
    id: u8,
    h: usize,
    v: usize,
    tq: usize,
    /// Blocks allocated per row and rows of blocks (whole MCUs).
    bw: usize,
    bh: usize,
    /// The component's own size in samples (libjpeg's `downsampled_width` / `_height`).
    dw: usize,
    dh: usize,
    /// Coefficients, 64 per block, natural order.
    coefs: Vec<i16>,
    /// The quantization table latched at the component's first scan.
    quant: Option<[u16; 64]>,
    dc_table: usize,
    ac_table: usize,
}

/// A JPEG's frame and coefficients after its scans.
struct Frame {
    width: usize,
    height: usize,
    comps: Vec<Component>,
    hmax: usize,
    vmax: usize,
    mcux: usize,
    mcuy: usize,
    /// Color space of a 3-component file: true for RGB (no transform).
    rgb: bool,
}

fn u16_at(b: &[u8], i: usize) -> Result<usize, Refusal> {
    match b.get(i..i + 2) {
        Some(s) => Ok(u16::from_be_bytes([s[0], s[1]]) as usize),
        None => Err("segment past the end of the file".into()),
    }
}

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
    let frame = crate::timings::stage("entropy", || parse(bytes, max_pixels))?;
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
    let frame = crate::timings::stage("entropy", || parse(bytes, max_pixels))?;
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
    let gray = output == Output::Gray || frame.comps.len() == 1;
    let rgb = frame.comps.len() == 3 && frame.rgb;
    // Gray from a YCbCr file is its luma; from an RGB file it needs all three planes.
    let needed = if gray && !rgb { 1 } else { frame.comps.len() };
    let min = 8 / denom;
    let (w, h) = (
        (frame.width * min).div_ceil(8),
        (frame.height * min).div_ceil(8),
    );
    let samples = crate::timings::stage("idct", || {
        frame.comps[..needed]
            .iter()
            .map(|c| {
                let quant = c.quant.ok_or("a component has no scan")?;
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
                    8 => inverse_dct(&c.coefs, &quant, c.bw, c.bh),
                    n => inverse_dct_reduced(&c.coefs, &quant, c.bw, c.bh, n),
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
    let data = if gray && !rgb {
        upsample(&samples[0], w, h)
    } else {
        // Rows in parallel bands: each component's row upsampled into a line, then converted.
        const BAND: usize = 16;
        let out_channels = if gray { 1 } else { 3 };
        let mut d = vec![0u8; w * h * out_channels];
        d.par_chunks_mut((w * out_channels * BAND).max(1))
            .enumerate()
            .for_each(|(band, rows)| {
                let mut lines = [vec![0u8; w], vec![0u8; w], vec![0u8; w]];
                let mut scratch = Vec::new();
                for (r, o) in rows.chunks_exact_mut(w * out_channels).enumerate() {
                    let y = band * BAND + r;
                    for (k, line) in lines.iter_mut().enumerate() {
                        upsample_row(&samples[k], y, line, &mut scratch);
                    }
                    let [a, b, c] = &lines;
                    match (gray, rgb) {
                        // libjpeg's rgb_gray_convert (an RGB file asked for gray).
                        (true, _) => {
                            for (o, ((&r, &g), &b)) in o.iter_mut().zip(a.iter().zip(b).zip(c)) {
                                let (r, g, b) = (r as i32, g as i32, b as i32);
                                *o = ((19595 * r + 38470 * g + 7471 * b + 32768) >> 16) as u8;
                            }
                        }
                        (false, true) => {
                            for (o, ((&r, &g), &b)) in
                                o.chunks_exact_mut(3).zip(a.iter().zip(b).zip(c))
                            {
                                o.copy_from_slice(&[r, g, b]);
                            }
                        }
                        (false, false) => ycc_row(a, b, c, o),
                    }
                }
            });
        d
    };
    Ok(Decoded {
        width: w as u32,
        height: h as u32,
        channels: if gray { 1 } else { 3 },
        data,
    })
}

/// A component's samples after the inverse DCT, as the upsampler reads them.
struct Plane {
    data: Vec<u8>,
    /// Samples per row of `data` (whole blocks).
    stride: usize,
    /// The component's own size in samples (libjpeg's `downsampled_width` / `_height`).
    dw: usize,
    dh: usize,
    /// Output pixels per sample across and down.
    hx: usize,
    vy: usize,
    /// Fancy (triangle) upsampling, else replication.
    fancy: bool,
}

/// Reads the markers and decodes every scan's coefficients.
fn parse(b: &[u8], max_pixels: u64) -> Result<Frame, Refusal> {
    if !b.starts_with(&[0xff, 0xd8]) {
        return Err("not a JPEG".into());
    }
    let mut qt: [Option<[u16; 64]>; 4] = [None; 4];
    let mut dc: [Option<Huffman>; 4] = Default::default();
    let mut ac: [Option<Huffman>; 4] = Default::default();
    let (mut frame, mut restart, mut jfif, mut adobe) = (None::<Frame>, 0usize, false, None);
    let mut pos = 2;
    loop {
        // Markers may be preceded by any number of FF fill bytes.
        if b.get(pos) != Some(&0xff) {
            return Err("expected a marker".into());
        }
        while b.get(pos) == Some(&0xff) {
            pos += 1;
        }
        let marker = *b.get(pos).ok_or("no end-of-image marker")?;
        pos += 1;
        match marker {
            0xd9 => break,
            0xd0..=0xd7 | 0x01 => continue,
            _ => {}
        }
        let len = u16_at(b, pos)?;
        let seg = b
            .get(pos + 2..pos + len)
            .ok_or("segment past the end of the file")?;
        if len < 2 {
            return Err("bad segment length".into());
        }
        match marker {
            0xdb => {
                let mut s = seg;
                while !s.is_empty() {
                    let (pq, tq) = ((s[0] >> 4) as usize, (s[0] & 15) as usize);
                    let size = if pq == 0 { 64 } else { 128 };
                    if tq > 3 || pq > 1 || s.len() < 1 + size {
                        return Err("bad quantization table".into());
                    }
                    let mut t = [0u16; 64];
                    for (k, &n) in NATURAL[..64].iter().enumerate() {
                        t[n] = if pq == 0 {
                            s[1 + k] as u16
                        } else {
                            u16::from_be_bytes([s[1 + 2 * k], s[2 + 2 * k]])
                        };
                    }
                    qt[tq] = Some(t);
                    s = &s[1 + size..];
                }
            }
            0xc4 => {
                let mut s = seg;
                while !s.is_empty() {
                    if s.len() < 17 {
                        return Err("bad Huffman table".into());
                    }
                    let (class, th) = (s[0] >> 4, (s[0] & 15) as usize);
                    let counts: [u8; 16] = s[1..17].try_into().expect("16 bytes");
                    let n: usize = counts.iter().map(|&c| c as usize).sum();
                    let values = s.get(17..17 + n).ok_or("bad Huffman table")?;
                    if th > 3 || class > 1 {
                        return Err("bad Huffman table".into());
                    }
                    let t = Some(Huffman::new(&counts, values)?);
                    if class == 0 {
                        dc[th] = t
                    } else {
                        ac[th] = t
                    }
                    s = &s[17 + n..];
                }
            }
            0xdd => restart = u16_at(seg, 0)?,
            0xe0 => jfif |= seg.starts_with(b"JFIF\0"),
            0xee if seg.len() >= 12 && seg.starts_with(b"Adobe") => adobe = Some(seg[11]),
            0xc0 | 0xc1 => {
                if frame.is_some() {
                    return Err("two frames".into());
                }
                frame = Some(read_frame(seg, max_pixels)?);
            }
            0xc2 | 0xc3 | 0xc5..=0xc7 | 0xc9..=0xcb | 0xcd..=0xcf => {
                return Err(format!(
                    "JPEG process SOF{} is not decoded here",
                    marker - 0xc0
                ));
            }
            0xdc => return Err("DNL marker".into()),
            0xda => {
                let f = frame.as_mut().ok_or("scan before the frame")?;
                pos = scan(b, pos + len, seg, f, &qt, &dc, &ac, restart)?;
                continue;
            }
            _ => {}
        }
        pos += len;
    }
    let mut f = frame.ok_or("no frame")?;
    if f.comps.len() == 3 {
        // libjpeg's default_decompress_parms.
        let ids: Vec<u8> = f.comps.iter().map(|c| c.id).collect();
        f.rgb = if jfif {
            false
        } else if let Some(t) = adobe {
            t == 0
        } else {
            ids == [b'R', b'G', b'B']
        };
    }
    Ok(f)
}

fn read_frame(seg: &[u8], max_pixels: u64) -> Result<Frame, Refusal> {
    if seg.len() < 6 {
        return Err("short frame header".into());
    }
    if seg[0] != 8 {
        return Err(format!("{}-bit samples are not decoded here", seg[0]));
    }
    let (height, width, nc) = (u16_at(seg, 1)?, u16_at(seg, 3)?, seg[5] as usize);
    if width == 0 || height == 0 {
        return Err("no height in the frame header (DNL) or an empty image".into());
    }
    if width as u64 * height as u64 > max_pixels {
        return Err("image too large".into());
    }
    if nc != 1 && nc != 3 {
        return Err(format!("{nc} components are not decoded here"));
    }
    if seg.len() < 6 + 3 * nc {
        return Err("short frame header".into());
    }
    let mut comps: Vec<Component> = (0..nc)
        .map(|i| {
            let c = &seg[6 + 3 * i..9 + 3 * i];
            Component {
                id: c[0],
                h: (c[1] >> 4) as usize,
                v: (c[1] & 15) as usize,
                tq: c[2] as usize,
                bw: 0,
                bh: 0,
                dw: 0,
                dh: 0,
                coefs: Vec::new(),
                quant: None,
                dc_table: 0,
                ac_table: 0,
            }
        })
        .collect();
    if comps
        .iter()
        .any(|c| !(1..=4).contains(&c.h) || !(1..=4).contains(&c.v) || c.tq > 3)
    {
        return Err("bad sampling factors or table number".into());
    }
    let hmax = comps.iter().map(|c| c.h).max().expect("components");
    let vmax = comps.iter().map(|c| c.v).max().expect("components");
    if comps.iter().any(|c| hmax % c.h != 0 || vmax % c.v != 0) {
        return Err("fractional sampling".into());
    }
    let (mcux, mcuy) = (width.div_ceil(8 * hmax), height.div_ceil(8 * vmax));
    for c in &mut comps {
        c.bw = mcux * c.h;
        c.bh = mcuy * c.v;
        c.dw = (width * c.h).div_ceil(hmax);
        c.dh = (height * c.v).div_ceil(vmax);
        c.coefs = vec![0; c.bw * c.bh * 64];
    }
    Ok(Frame {
        width,
        height,
        comps,
        hmax,
        vmax,
        mcux,
        mcuy,
        rgb: false,
    })
}

/// Decodes one scan whose entropy-coded data starts at `start`; returns where the next marker
/// is.
#[allow(clippy::too_many_arguments)]
fn scan(
    b: &[u8],
    start: usize,
    seg: &[u8],
    f: &mut Frame,
    qt: &[Option<[u16; 64]>; 4],
    dc: &[Option<Huffman>; 4],
    ac: &[Option<Huffman>; 4],
    restart: usize,
) -> Result<usize, Refusal> {
    let ns = *seg.first().ok_or("short scan header")? as usize;
    if ns == 0 || ns > 4 || seg.len() < 4 + 2 * ns {
        return Err("bad scan header".into());
    }
    let (ss, se, a) = (seg[1 + 2 * ns], seg[2 + 2 * ns], seg[3 + 2 * ns]);
    if ss != 0 || se != 63 || a != 0 {
        return Err("not a sequential scan".into());
    }
    let mut members = Vec::with_capacity(ns);
    for i in 0..ns {
        let (id, t) = (seg[1 + 2 * i], seg[2 + 2 * i]);
        let ci = f
            .comps
            .iter()
            .position(|c| c.id == id)
            .ok_or("scan names an unknown component")?;
        if members.contains(&ci) {
            return Err("a component twice in a scan".into());
        }
        let c = &mut f.comps[ci];
        c.dc_table = (t >> 4) as usize;
        c.ac_table = (t & 15) as usize;
        if c.dc_table > 3 || c.ac_table > 3 {
            return Err("bad table number".into());
        }
        if c.quant.is_none() {
            c.quant = Some(qt[c.tq].ok_or("missing quantization table")?);
        }
        members.push(ci);
    }
    let tables: Vec<(&Huffman, &Huffman)> = members
        .iter()
        .map(|&ci| {
            let c = &f.comps[ci];
            match (&dc[c.dc_table], &ac[c.ac_table]) {
                (Some(d), Some(a)) => Ok((d, a)),
                _ => Err("missing Huffman table"),
            }
        })
        .collect::<Result<_, _>>()?;
    // The blocks of each MCU: (component slot, block column, block row) per MCU index.
    let (mcus_x, mcus_y) = if ns == 1 {
        let c = &f.comps[members[0]];
        (c.dw.div_ceil(8), c.dh.div_ceil(8))
    } else {
        let blocks: usize = members
            .iter()
            .map(|&ci| f.comps[ci].h * f.comps[ci].v)
            .sum();
        if blocks > MAX_BLOCKS_IN_MCU {
            return Err("too many blocks in an MCU".into());
        }
        (f.mcux, f.mcuy)
    };
    let mut bits = Bits::new(b, start);
    let mut pred = vec![0i32; ns];
    let (mut left, mut next_rst) = (restart, 0u8);
    for my in 0..mcus_y {
        for mx in 0..mcus_x {
            if restart > 0 {
                if left == 0 {
                    bits.restart(next_rst)?;
                    next_rst = (next_rst + 1) & 7;
                    pred.iter_mut().for_each(|p| *p = 0);
                    left = restart;
                }
                left -= 1;
            }
            for (slot, &ci) in members.iter().enumerate() {
                let (hb, vb) = if ns == 1 {
                    (1, 1)
                } else {
                    (f.comps[ci].h, f.comps[ci].v)
                };
                for v in 0..vb {
                    for h in 0..hb {
                        let c = &mut f.comps[ci];
                        let (bx, by) = (mx * hb + h, my * vb + v);
                        let at = (by * c.bw + bx) * 64;
                        let block = (&mut c.coefs[at..at + 64]).try_into().expect("64");
                        decode_block(&mut bits, tables[slot], &mut pred[slot], block)?;
                        bits.check_not_past_end()?;
                    }
                }
            }
        }
    }
    // The next marker: where the bits stopped, else after any bytes left in the scan.
    let mut p = bits.pos;
    loop {
        match (b.get(p), b.get(p + 1)) {
            (Some(0xff), Some(&m)) if m != 0 && !(0xd0..=0xd7).contains(&m) => return Ok(p),
            (Some(_), _) => p += 1,
            (None, _) => return Err(corrupt("no marker after a scan")),
        }
    }
}

fn decode_block(
    bits: &mut Bits,
    (dc, ac): (&Huffman, &Huffman),
    pred: &mut i32,
    block: &mut [i16; 64],
) -> Result<(), Refusal> {
    block.fill(0);
    let s = bits.symbol(dc)? as u32;
    if s > 16 {
        return Err(corrupt("bad DC difference"));
    }
    *pred = pred.wrapping_add(bits.signed(s));
    block[0] = *pred as i16;
    let mut k = 1;
    while k < 64 {
        let rs = bits.symbol(ac)?;
        let (r, s) = ((rs >> 4) as usize, (rs & 15) as u32);
        if s != 0 {
            k += r;
            if k > 63 {
                return Err(corrupt("an AC coefficient past the 63rd"));
            }
            block[NATURAL[k]] = bits.signed(s) as i16;
            k += 1;
        } else if r == 15 {
            k += 16;
            if k > 64 {
                return Err(corrupt("a run of zeros past the 63rd coefficient"));
            }
        } else {
            break;
        }
    }
    Ok(())
}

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
fn inverse_dct(coefs: &[i16], quant: &[u16; 64], bw: usize, bh: usize) -> Vec<u8> {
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
fn inverse_dct_reduced(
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

/// A component brought to the output's `w x h` as libjpeg-turbo's jdsample.c does with fancy
/// upsampling on, rows in parallel.
fn upsample(p: &Plane, w: usize, h: usize) -> Vec<u8> {
    let mut out = vec![0u8; w * h];
    out.par_chunks_mut(w.max(1))
        .enumerate()
        .for_each_init(Vec::new, |line, (y, o)| upsample_row(p, y, o, line));
    out
}

/// Row `y` of [`upsample`] into `o` (the output's width); `line` is scratch.
fn upsample_row(p: &Plane, y: usize, o: &mut [u8], line: &mut Vec<u8>) {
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
    fn ycc_row / ycc_row_generic(y: &[u8], cb: &[u8], cr: &[u8], out: &mut [u8]) -> () {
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

    fn fixture(name: &str) -> Vec<u8> {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/jpeg");
        std::fs::read(dir.join(name)).unwrap()
    }

    /// The offset of marker `FF m`'s segment length.
    fn segment(b: &[u8], m: u8) -> usize {
        b.windows(2).position(|w| w == [0xff, m]).unwrap() + 2
    }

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

    #[test]
    fn huffman_tables_decode_their_codes_and_over_full_ones_are_refused() {
        // Lengths 1, 2, 3, 3 (codes 0, 10, 110, 111) and one of 12 bits after a gap.
        let mut counts = [0u8; 16];
        counts[0] = 1;
        counts[1] = 1;
        counts[2] = 1;
        let t = Huffman::new(&counts, &[7, 8, 9]).unwrap();
        // 0 | 10 | 110 | 0 -> 7 8 9 7, then zeros past the end.
        let data = [0b0101_1000u8];
        let mut bits = Bits::new(&data, 0);
        let got: Vec<u8> = (0..4).map(|_| bits.symbol(&t).unwrap()).collect();
        assert_eq!(got, [7, 8, 9, 7]);
        counts[11] = 1;
        let t = Huffman::new(&counts, &[7, 8, 9, 42]).unwrap();
        // 111 then 000000000 -> the 12-bit code 1110_0000_0000.
        let data = [0b1110_0000u8, 0];
        assert_eq!(Bits::new(&data, 0).symbol(&t).unwrap(), 42);
        // 111 1xxx...: no code.
        let data = [0b1111_0000u8, 0];
        assert!(Bits::new(&data, 0).symbol(&t).is_err());
        // Five codes of length 1, or three of length 1: more than the length has.
        let mut counts = [0u8; 16];
        counts[0] = 5;
        assert!(Huffman::new(&counts, &[1, 2, 3, 4, 5]).is_err());
        counts[0] = 3;
        assert!(Huffman::new(&counts, &[1, 2, 3]).is_err());
    }

    #[test]
    fn what_is_not_decoded_here_is_refused_with_its_reason() {
        let e = decode(&fixture("420-progressive.jpg"), Output::Native, 1 << 30).unwrap_err();
        assert!(e.contains("SOF2"), "{e}");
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
        let mut fractional = good.clone();
        // Chroma 3 x 1 against luma 2 x 2.
        fractional[sof + 2 + 6 + 3 + 1] = 0x31;
        assert!(decode(&fractional, Output::Native, 1 << 30).is_err());
    }

    #[test]
    fn broken_entropy_coded_data_is_refused_not_decoded_to_garbage() {
        for name in ["420-restart.jpg", "411.jpg", "gray.jpg", "420-large.jpg"] {
            let good = fixture(name);
            decode(&good, Output::Native, 1 << 30).unwrap();
            let sos = segment(&good, 0xda);
            let data = sos + u16_at(&good, sos).unwrap();
            let eoi = good.len() - 2;
            assert_eq!(&good[eoi..], &[0xff, 0xd9]);
            // Cut anywhere inside the scan, the end marker still after it: refused.
            for cut in (data..eoi - 8).step_by(7) {
                let mut bad = good[..cut].to_vec();
                bad.extend([0xff, 0xd9]);
                let e = decode(&bad, Output::Native, 1 << 30).unwrap_err();
                assert!(
                    e.contains("ends inside a block") || e.contains("restart marker missing"),
                    "{name} cut at {cut}: {e}"
                );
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
    fn a_coefficient_past_the_63rd_is_refused() {
        // One luminance block: DC category 0, then AC run 15 size 1 four times (k = 1 + 16 * 4
        // = 65 > 63). Huffman tables with one code each make the bits trivial.
        let dc = Huffman::new(&[1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0], &[0]).unwrap();
        let ac = Huffman::new(&[1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0], &[0xf1]).unwrap();
        // DC: code 0 (category 0); then (code 0, one sign bit 1) per AC symbol.
        let bytes = [
            0b0010_1010u8,
            0b1010_1010,
            0b1010_1010,
            0xaa,
            0xaa,
            0xaa,
            0xff,
            0xd9,
        ];
        let mut bits = Bits::new(&bytes, 0);
        let mut block = [0i16; 64];
        let e = decode_block(&mut bits, (&dc, &ac), &mut 0, &mut block).unwrap_err();
        assert!(e.contains("past the 63rd"), "{e}");
    }

    #[test]
    fn corrupt_and_cut_files_give_an_answer_never_a_panic() {
        for name in ["420-restart.jpg", "411.jpg", "gray.jpg"] {
            let good = fixture(name);
            let want = decode(&good, Output::Native, 1 << 30).unwrap();
            let mut state = 99u64;
            let mut ok = 0;
            for i in 0..good.len() {
                for flip in [0xffu8, 0x01, 0x80] {
                    let mut bad = good.clone();
                    bad[i] ^= flip;
                    if let Ok(d) = decode(&bad, Output::Native, 1 << 30) {
                        assert_eq!(
                            d.data.len(),
                            d.width as usize * d.height as usize * d.channels
                        );
                        ok += 1;
                    }
                }
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                let mut bad = good.clone();
                bad[i] = (state >> 56) as u8;
                let _ = decode(&bad, Output::Gray, 1 << 30);
                let _ = decode(&good[..i], Output::Native, 1 << 30);
            }
            // Most single flips land in entropy-coded data and still decode (to other pixels).
            assert!(
                ok > good.len(),
                "{name}: {ok} of {} decoded",
                3 * good.len()
            );
            assert_eq!(decode(&good, Output::Native, 1 << 30).unwrap(), want);
        }
    }
}
