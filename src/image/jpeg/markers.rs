//! The marker layer, as libjpeg-turbo's `jdmarker.c` and `jdinput.c` read it: the segments
//! (tables, frame, scans, restart intervals, the colour-space hints of JFIF and Adobe
//! segments), each scan handed to its entropy decoder MCU by MCU with its restart markers, and
//! the rules for bytes where a marker belongs (skipped with a warning, as libjpeg does).

use super::arith::{self, ArithScan, Conditioning};
use super::huffman::{Huffman, HuffmanScan, Pass};
use super::{NATURAL, Refusal, corrupt};

/// The most blocks one interleaved MCU may hold (libjpeg's `D_MAX_BLOCKS_IN_MCU`).
const MAX_BLOCKS_IN_MCU: usize = 10;

#[derive(Debug, Clone)]
pub(super) struct Component {
    pub(super) id: u8,
    pub(super) h: usize,
    pub(super) v: usize,
    tq: usize,
    /// Blocks allocated per row and rows of blocks (whole MCUs).
    pub(super) bw: usize,
    pub(super) bh: usize,
    /// The component's own size in samples (libjpeg's `downsampled_width` / `_height`).
    pub(super) dw: usize,
    pub(super) dh: usize,
    /// Coefficients, 64 per block, natural order.
    pub(super) coefs: Vec<i16>,
    /// The quantization table latched at the component's first scan (None: never in a scan,
    /// and then its coefficients stay zero, as libjpeg's do).
    pub(super) quant: Option<[u16; 64]>,
    /// Progressive files: the point transform each coefficient was last coded with, -1 if
    /// never (libjpeg's `coef_bits`).
    pub(super) coef_bits: [i8; 64],
}

impl Component {
    /// Blocks of the component that hold image data (libjpeg's `width_in_blocks`,
    /// `height_in_blocks`).
    pub(super) fn blocks(&self) -> (usize, usize) {
        (self.dw.div_ceil(8), self.dh.div_ceil(8))
    }
}

/// How the file's components are coded (libjpeg's `jpeg_color_space`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum ColorSpace {
    Gray,
    YCbCr,
    Rgb,
    Cmyk,
    Ycck,
}

/// A JPEG's frame and coefficients after its scans.
pub(super) struct Frame {
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) comps: Vec<Component>,
    pub(super) hmax: usize,
    pub(super) vmax: usize,
    pub(super) mcux: usize,
    pub(super) mcuy: usize,
    pub(super) progressive: bool,
    arithmetic: bool,
    pub(super) color: ColorSpace,
    /// What libjpeg would have warned about on the way, none of which changes a pixel.
    pub(super) warnings: Vec<String>,
}

fn u16_at(b: &[u8], i: usize) -> Result<usize, Refusal> {
    match b.get(i..i + 2) {
        Some(s) => Ok(u16::from_be_bytes([s[0], s[1]]) as usize),
        None => Err("segment past the end of the file".into()),
    }
}

/// The tables in force, as the segments before a scan left them.
struct Tables {
    qt: [Option<[u16; 64]>; 4],
    dc: [Option<Huffman>; 4],
    ac: [Option<Huffman>; 4],
    cond: [Conditioning; arith::TABLES],
    restart: usize,
}

/// The next marker at or after `pos` (libjpeg's next_marker): bytes that are not a marker are
/// skipped and counted, FF fill bytes swallowed. Returns the marker's code and the position
/// after it, or None at the end of the data.
fn next_marker(b: &[u8], mut pos: usize, discarded: &mut usize) -> Option<(u8, usize)> {
    loop {
        while *b.get(pos)? != 0xff {
            *discarded += 1;
            pos += 1;
        }
        while *b.get(pos)? == 0xff {
            pos += 1;
        }
        let code = *b.get(pos)?;
        pos += 1;
        if code != 0 {
            return Some((code, pos));
        }
        *discarded += 2;
    }
}

fn note_discarded(warnings: &mut Vec<String>, discarded: &mut usize, code: u8) {
    if *discarded > 0 {
        warnings.push(format!(
            "{discarded} extraneous bytes before marker 0x{code:02x}"
        ));
        *discarded = 0;
    }
}

/// Reads the markers and decodes every scan's coefficients.
pub(super) fn parse(b: &[u8], max_pixels: u64) -> Result<Frame, Refusal> {
    if !b.starts_with(&[0xff, 0xd8]) {
        return Err("not a JPEG".into());
    }
    let mut t = Tables {
        qt: [None; 4],
        dc: Default::default(),
        ac: Default::default(),
        cond: [Conditioning::default(); arith::TABLES],
        restart: 0,
    };
    let (mut frame, mut jfif, mut adobe) = (None::<Frame>, false, None);
    let mut warnings = Vec::new();
    // OpenCV takes a file for a JPEG by its first three bytes (FF D8 FF).
    if b.get(2) != Some(&0xff) {
        return Err(corrupt("no marker after the start-of-image marker"));
    }
    let (mut pos, mut discarded, mut scans) = (2, 0usize, 0);
    loop {
        let Some((marker, after)) = next_marker(b, pos, &mut discarded) else {
            // libjpeg warns of a premature end and goes on as if the end marker were there: the
            // same pixels when the image is whole, invented ones when it is not.
            let f = frame.as_ref().ok_or("a truncated JPEG: no frame")?;
            if !f.complete() {
                return Err(corrupt(
                    "a truncated JPEG: the file ends before its image does (copy or export it again)",
                ));
            }
            warnings.push("no end-of-image marker".into());
            break;
        };
        note_discarded(&mut warnings, &mut discarded, marker);
        pos = after;
        match marker {
            // libjpeg's JERR_NO_SOS: an end before any scan (a file of tables only).
            0xd9 if scans == 0 => return Err("no scan: the file has no image data".into()),
            0xd9 => break,
            // Restart markers between scans, and TEM: no segment; libjpeg passes them over.
            0xd0..=0xd7 | 0x01 => continue,
            0xd8 => return Err("a second start-of-image marker".into()),
            _ => {}
        }
        let len = u16_at(b, pos)?;
        if len < 2 {
            return Err("bad segment length".into());
        }
        let seg = b
            .get(pos + 2..pos + len)
            .ok_or_else(|| corrupt("a truncated JPEG: a segment runs past the end of the file"))?;
        match marker {
            0xdb => read_dqt(seg, &mut t.qt)?,
            0xc4 => read_dht(seg, &mut t.dc, &mut t.ac)?,
            0xcc => read_dac(seg, &mut t.cond)?,
            0xdd => {
                if len != 4 {
                    return Err("bad DRI segment".into());
                }
                t.restart = u16_at(seg, 0)?;
            }
            0xe0 => jfif |= seg.len() >= 14 && seg.starts_with(b"JFIF\0"),
            0xee if seg.len() >= 12 && seg.starts_with(b"Adobe") => adobe = Some(seg[11]),
            0xe1..=0xef | 0xfe | 0xdc => {}
            0xc0..=0xc3 | 0xc5..=0xc7 | 0xc8..=0xcb | 0xcd..=0xcf => {
                if frame.is_some() {
                    return Err("two frames".into());
                }
                frame = Some(read_frame(marker, seg, max_pixels)?);
            }
            0xda => {
                let f = frame.as_mut().ok_or("scan before the frame")?;
                let (next, unused) = scan(b, pos + len, seg, f, &mut t)?;
                // Bytes of the scan's data that no block used count, as in libjpeg, with any
                // junk before the next marker.
                discarded += unused;
                warnings.append(&mut f.warnings);
                pos = next;
                scans += 1;
                if scans == 1 && !f.progressive && f.comps.iter().all(|c| c.quant.is_some()) {
                    // A single-scan file: libjpeg has the image, and reads what follows only in
                    // jpeg_finish_decompress, whose errors OpenCV's imread ignores.
                    if let Err(why) = tail(b, pos, &mut discarded, &mut warnings) {
                        warnings.push(format!("{why} after the image (ignored, as OpenCV does)"));
                    }
                    break;
                }
                continue;
            }
            m => return Err(format!("an unknown marker 0x{m:02x}")),
        }
        pos += len;
    }
    let mut f = frame.ok_or("no frame")?;
    f.color = color_space(&f, jfif, adobe, &mut warnings);
    f.warnings = warnings;
    Ok(f)
}

/// The markers after a single-scan file's scan, up to the end marker: segments skipped,
/// junk before a marker and a missing end marker warned about; a second scan, a segment cut
/// short or a second start-of-image an error (which the caller only warns about).
fn tail(
    b: &[u8],
    mut pos: usize,
    discarded: &mut usize,
    warnings: &mut Vec<String>,
) -> Result<(), Refusal> {
    loop {
        let Some((marker, after)) = next_marker(b, pos, discarded) else {
            warnings.push("no end-of-image marker".into());
            return Ok(());
        };
        note_discarded(warnings, discarded, marker);
        pos = after;
        match marker {
            0xd9 => return Ok(()),
            0xd0..=0xd7 | 0x01 => continue,
            0xda => return Err("a second scan in a single-scan file".into()),
            0xd8 => return Err("a second start-of-image marker".into()),
            _ => {}
        }
        let len = u16_at(b, pos)?;
        if len < 2 || pos + len > b.len() {
            return Err(format!("a bad segment (marker 0x{marker:02x})"));
        }
        pos += len;
    }
}

/// libjpeg's default_decompress_parms: the colour space from the JFIF and Adobe segments, else
/// from the component ids.
fn color_space(f: &Frame, jfif: bool, adobe: Option<u8>, w: &mut Vec<String>) -> ColorSpace {
    match f.comps.len() {
        1 => ColorSpace::Gray,
        3 => {
            let ids: Vec<u8> = f.comps.iter().map(|c| c.id).collect();
            if jfif {
                ColorSpace::YCbCr
            } else if let Some(t) = adobe {
                match t {
                    0 => ColorSpace::Rgb,
                    1 => ColorSpace::YCbCr,
                    t => {
                        w.push(format!(
                            "unknown Adobe colour transform {t}; taken as YCbCr"
                        ));
                        ColorSpace::YCbCr
                    }
                }
            } else if ids == [b'R', b'G', b'B'] {
                ColorSpace::Rgb
            } else {
                ColorSpace::YCbCr
            }
        }
        _ => match adobe {
            None | Some(0) => ColorSpace::Cmyk,
            Some(2) => ColorSpace::Ycck,
            Some(t) => {
                w.push(format!("unknown Adobe colour transform {t}; taken as YCCK"));
                ColorSpace::Ycck
            }
        },
    }
}

fn read_dqt(mut s: &[u8], qt: &mut [Option<[u16; 64]>; 4]) -> Result<(), Refusal> {
    while !s.is_empty() {
        let (pq, tq) = ((s[0] >> 4) as usize, (s[0] & 15) as usize);
        let size = if pq == 0 { 64 } else { 128 };
        if tq > 3 || pq > 1 || s.len() < 1 + size {
            return Err("bad quantization table".into());
        }
        let mut q = [0u16; 64];
        for (k, &n) in NATURAL[..64].iter().enumerate() {
            q[n] = if pq == 0 {
                s[1 + k] as u16
            } else {
                u16::from_be_bytes([s[1 + 2 * k], s[2 + 2 * k]])
            };
        }
        qt[tq] = Some(q);
        s = &s[1 + size..];
    }
    Ok(())
}

fn read_dht(
    mut s: &[u8],
    dc: &mut [Option<Huffman>; 4],
    ac: &mut [Option<Huffman>; 4],
) -> Result<(), Refusal> {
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
    Ok(())
}

/// DAC: arithmetic conditioning (jdmarker.c's get_dac).
fn read_dac(s: &[u8], cond: &mut [Conditioning; arith::TABLES]) -> Result<(), Refusal> {
    if !s.len().is_multiple_of(2) {
        return Err("bad DAC segment".into());
    }
    for p in s.chunks_exact(2) {
        let (index, val) = (p[0] as usize, p[1]);
        match index {
            0..arith::TABLES => {
                let (l, u) = (val & 15, val >> 4);
                if l > u {
                    return Err("bad DAC value".into());
                }
                cond[index].dc_l = l;
                cond[index].dc_u = u;
            }
            // Any Kx, as libjpeg takes it (it is only compared with coefficient indices).
            arith::TABLES..32 => cond[index - arith::TABLES].ac_k = val,
            _ => return Err("bad DAC table index".into()),
        }
    }
    Ok(())
}

fn read_frame(marker: u8, seg: &[u8], max_pixels: u64) -> Result<Frame, Refusal> {
    let (progressive, arithmetic) = match marker {
        0xc0 | 0xc1 => (false, false),
        0xc2 => (true, false),
        0xc9 => (false, true),
        0xca => (true, true),
        0xc3 | 0xcb => {
            return Err(
                "a lossless JPEG (SOF3 / SOF11) is not decoded here; convert it to a PNG or TIFF"
                    .into(),
            );
        }
        m => {
            return Err(format!(
                "a hierarchical JPEG (SOF{}), which libjpeg does not decode either",
                m - 0xc0
            ));
        }
    };
    if seg.len() < 6 {
        return Err("short frame header".into());
    }
    if seg[0] != 8 {
        return Err(format!(
            "a {}-bit JPEG is not decoded here (8-bit samples only); convert it to a 16-bit PNG or TIFF",
            seg[0]
        ));
    }
    let (height, width, nc) = (u16_at(seg, 1)?, u16_at(seg, 3)?, seg[5] as usize);
    if width == 0 || height == 0 {
        return Err("no height in the frame header (DNL) or an empty image".into());
    }
    if width as u64 * height as u64 > max_pixels {
        return Err(format!(
            "{width} x {height} ({:.0} Mpx): too large, above the {:.0} Mpx this tool decodes; \
             downscale it first",
            width as f64 * height as f64 / 1e6,
            max_pixels as f64 / 1e6
        ));
    }
    if !matches!(nc, 1 | 3 | 4) {
        return Err(format!(
            "{nc} components (1, 3 or 4 are decoded: gray, colour, CMYK)"
        ));
    }
    // libjpeg's get_sof: the length must be the components' exactly.
    if seg.len() != 6 + 3 * nc {
        return Err("bad frame header length".into());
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
                coef_bits: [-1; 64],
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
        progressive,
        arithmetic,
        color: ColorSpace::Gray,
        warnings: Vec::new(),
    })
}

impl Frame {
    /// Whether every coefficient the file can give has been given: each component in a scan,
    /// and in a progressive file every coefficient refined to its last bit.
    fn complete(&self) -> bool {
        self.comps.iter().all(|c| {
            c.quant.is_some() && (!self.progressive || c.coef_bits.iter().all(|&b| b == 0))
        })
    }
}

/// The entropy decoder of a scan.
enum Decoder<'a> {
    Huffman(HuffmanScan<'a>),
    Arith(Box<ArithScan<'a>>),
}

/// Decodes one scan whose entropy-coded data starts at `start`; returns where to look for the
/// next marker and how many whole bytes before it the decoder read and did not use.
fn scan(
    b: &[u8],
    start: usize,
    seg: &[u8],
    f: &mut Frame,
    t: &mut Tables,
) -> Result<(usize, usize), Refusal> {
    let ns = *seg.first().ok_or("short scan header")? as usize;
    if ns == 0 || ns > 4 || seg.len() != 4 + 2 * ns {
        return Err("bad scan header".into());
    }
    let (ss, se) = (seg[1 + 2 * ns] as usize, seg[2 + 2 * ns] as usize);
    let (ah, al) = ((seg[3 + 2 * ns] >> 4) as u32, (seg[3 + 2 * ns] & 15) as u32);
    let mut members = Vec::with_capacity(ns);
    let mut tables = Vec::with_capacity(ns);
    for i in 0..ns {
        let (id, tb) = (seg[1 + 2 * i], seg[2 + 2 * i]);
        let ci = f
            .comps
            .iter()
            .position(|c| c.id == id)
            .ok_or("scan names an unknown component")?;
        if members.contains(&ci) {
            return Err("a component twice in a scan".into());
        }
        let (dc, ac) = ((tb >> 4) as usize, (tb & 15) as usize);
        let c = &mut f.comps[ci];
        if c.quant.is_none() {
            c.quant = Some(t.qt[c.tq].ok_or("missing quantization table")?);
        }
        members.push(ci);
        tables.push((dc, ac));
    }
    let pass = if f.progressive {
        // jdphuff.c / jdarith.c: the scan's parameters must make sense (an error), and follow
        // the components' progression so far (only a warning).
        let bad = if ss == 0 {
            se != 0
        } else {
            se < ss || se > 63 || ns != 1
        } || (ah != 0 && al + 1 != ah)
            || al > 13;
        if bad {
            return Err(format!(
                "an invalid progressive scan (Ss {ss}, Se {se}, Ah {ah}, Al {al})"
            ));
        }
        for &ci in &members {
            let bits = &mut f.comps[ci].coef_bits;
            if ss > 0 && bits[0] < 0 {
                f.warnings
                    .push("an AC scan before the component's DC scan".into());
            }
            for b in &mut bits[ss..=se] {
                if ah as i8 != (*b).max(0) {
                    f.warnings
                        .push("a scan out of the progression's order".into());
                }
                *b = al as i8;
            }
        }
        match (ss == 0, ah == 0) {
            (true, true) => Pass::DcFirst,
            (true, false) => Pass::DcRefine,
            (false, true) => Pass::AcFirst,
            (false, false) => Pass::AcRefine,
        }
    } else {
        if ss != 0 || se != 63 || ah != 0 || al != 0 {
            f.warnings
                .push("a sequential scan with progressive parameters".into());
        }
        Pass::Sequential
    };
    // The MCUs: one block each in a scan of one component (that component's blocks, not the
    // frame's padding), else whole interleaved MCUs.
    let (mcus_x, mcus_y) = if ns == 1 {
        f.comps[members[0]].blocks()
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
    let band = (ss, se, al);
    let mut dec = if f.arithmetic {
        Decoder::Arith(Box::new(ArithScan::new(
            b,
            start,
            pass,
            band,
            tables.clone(),
            t.cond,
        )))
    } else {
        Decoder::Huffman(HuffmanScan::new(b, start, pass, band, ns))
    };
    // The tables the pass reads (jdhuff.c, jdphuff.c, jdarith.c): a number past the last
    // table is an error only there; a Huffman table the file never defined is the standard one.
    let (dc_used, ac_used) = match pass {
        Pass::Sequential => (true, true),
        Pass::DcFirst => (true, false),
        Pass::DcRefine => (f.arithmetic, false),
        Pass::AcFirst | Pass::AcRefine => (false, true),
    };
    for &(dc, ac) in &tables {
        if f.arithmetic {
            for (used, n) in [(dc_used && ah == 0, dc), (ac_used, ac)] {
                if used && n >= arith::TABLES {
                    return Err(format!(
                        "a scan uses arithmetic table {n}, of {}",
                        arith::TABLES
                    ));
                }
            }
            continue;
        }
        for (used, set, n, is_ac) in [
            (dc_used, &mut t.dc, dc, false),
            (ac_used, &mut t.ac, ac, true),
        ] {
            if used && set.get(n).is_none_or(Option::is_none) {
                let standard = (n < 4).then(|| Huffman::standard(is_ac, n)).flatten();
                let table = standard.ok_or_else(|| {
                    format!("a scan uses Huffman table {n}, which the file never defines")
                })?;
                set[n] = Some(table);
            }
        }
        if dc_used && !t.dc[dc].as_ref().is_some_and(Huffman::fits_dc) {
            return Err("bad Huffman table (a DC symbol above 15)".into());
        }
    }
    let huff: Vec<(Option<&Huffman>, Option<&Huffman>)> = tables
        .iter()
        .map(|&(dc, ac)| {
            (
                t.dc.get(dc).and_then(Option::as_ref),
                t.ac.get(ac).and_then(Option::as_ref),
            )
        })
        .collect();
    let restart = t.restart;
    let (mut left, mut next_rst) = (restart, 0u8);
    let mut discarded = 0usize;
    for my in 0..mcus_y {
        for mx in 0..mcus_x {
            if restart > 0 {
                if left == 0 {
                    let from = match &dec {
                        Decoder::Huffman(h) => {
                            let (unused, p) = h.bits.leftover();
                            discarded += unused;
                            p
                        }
                        Decoder::Arith(a) => a.pos,
                    };
                    let at = match next_marker(b, from, &mut discarded) {
                        Some((m, at)) if m == 0xd0 + next_rst => at,
                        _ => return Err(corrupt("restart marker missing or out of order")),
                    };
                    note_discarded(&mut f.warnings, &mut discarded, 0xd0 + next_rst);
                    match &mut dec {
                        Decoder::Huffman(h) => h.restarted(at),
                        Decoder::Arith(a) => a.restarted(at),
                    }
                    next_rst = (next_rst + 1) & 7;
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
                        match &mut dec {
                            Decoder::Huffman(d) => d.block(slot, huff[slot], block)?,
                            Decoder::Arith(d) => d.block(slot, block)?,
                        }
                    }
                }
            }
        }
    }
    // Where the next marker is: after the bytes the decoder read (and, for Huffman, those it
    // read ahead and never used).
    Ok(match dec {
        Decoder::Huffman(h) => {
            let (unused, p) = h.bits.leftover();
            (p, unused)
        }
        Decoder::Arith(a) => {
            if a.past_end() {
                return Err(corrupt(
                    "a truncated JPEG: the arithmetic-coded data runs past the end of the file",
                ));
            }
            (a.pos, 0)
        }
    })
}
