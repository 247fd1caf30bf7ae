//! Huffman entropy decoding, as libjpeg-turbo's `jdhuff.c` (sequential) and `jdphuff.c`
//! (progressive: spectral selection and successive approximation) decode: the bit reader over
//! a scan's entropy-coded bytes, the tables, and one block at a time into natural-order
//! coefficients. Where libjpeg only warns and invents data (a code that is no code, bits
//! needed past a marker), the block is refused instead ([`super::CORRUPT`]).

use super::{NATURAL, Refusal, corrupt};

/// A Huffman table: a 9-bit lookahead table for short codes, the canonical code ranges for
/// longer ones (libjpeg's `maxcode` / `valoffset`).
#[derive(Debug, Clone)]
pub(super) struct Huffman {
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
    pub(super) fn new(counts: &[u8; 16], values: &[u8]) -> Result<Self, Refusal> {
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

/// Annex K.3's tables (what encoders write by default), as (counts, values): DC luminance, DC
/// chrominance, AC luminance, AC chrominance.
const STD_DC_COUNTS: [[u8; 16]; 2] = [
    [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0],
    [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0],
];
const STD_AC_COUNTS: [[u8; 16]; 2] = [
    [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 125],
    [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 119],
];
const STD_AC_VALUES: [[u8; 162]; 2] = [
    [
        0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61,
        0x07, 0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1, 0x15, 0x52,
        0xd1, 0xf0, 0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0a, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x25,
        0x26, 0x27, 0x28, 0x29, 0x2a, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45,
        0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64,
        0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x83,
        0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99,
        0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6,
        0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3,
        0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe1, 0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8,
        0xe9, 0xea, 0xf1, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
    ],
    [
        0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61,
        0x71, 0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09, 0x23, 0x33,
        0x52, 0xf0, 0x15, 0x62, 0x72, 0xd1, 0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25, 0xf1, 0x17, 0x18,
        0x19, 0x1a, 0x26, 0x27, 0x28, 0x29, 0x2a, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44,
        0x45, 0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63,
        0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a,
        0x82, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97,
        0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4,
        0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca,
        0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7,
        0xe8, 0xe9, 0xea, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
    ],
];

impl Huffman {
    /// Annex K.3's table `tbl` (0: luminance, 1: chrominance), which libjpeg-turbo takes for
    /// a table a scan uses and the file never defined (Motion-JPEG frames define none); None
    /// for tables 2 and 3, which have no standard one.
    pub(super) fn standard(ac: bool, tbl: usize) -> Option<Huffman> {
        let t = match (ac, tbl) {
            (false, 0 | 1) => Huffman::new(
                &STD_DC_COUNTS[tbl],
                &std::array::from_fn::<u8, 12, _>(|i| i as u8),
            ),
            (true, 0 | 1) => Huffman::new(&STD_AC_COUNTS[tbl], &STD_AC_VALUES[tbl]),
            _ => return None,
        };
        Some(t.expect("the standard tables are valid"))
    }

    /// Whether every symbol is a DC magnitude category (0..15), as libjpeg requires of a
    /// table used for DC coefficients.
    pub(super) fn fits_dc(&self) -> bool {
        self.values.iter().all(|&v| v <= 15)
    }
}

/// The entropy-coded bits of a scan: bytes with `FF 00` unstuffed; at a marker (or the end of
/// the data) it stops and supplies zero bits, as libjpeg does. Unlike libjpeg, which warns and
/// goes on, a block that needed those zero bits is refused ([`Bits::check_not_past_end`]): the
/// scan was cut, or a marker stands inside it.
pub(super) struct Bits<'a> {
    data: &'a [u8],
    pub(super) pos: usize,
    acc: u64,
    n: u32,
    at_marker: bool,
    /// How many of the `n` bits in `acc` (its lowest ones) are zeros supplied past the data.
    padding: u32,
}

impl<'a> Bits<'a> {
    pub(super) fn new(data: &'a [u8], pos: usize) -> Self {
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
    pub(super) fn get(&mut self, k: u32) -> u32 {
        if k == 0 {
            return 0;
        }
        let v = self.peek(k);
        self.consume(k);
        v
    }

    pub(super) fn symbol(&mut self, t: &Huffman) -> Result<u8, Refusal> {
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
    pub(super) fn signed(&mut self, s: u32) -> i32 {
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
    pub(super) fn check_not_past_end(&self) -> Result<(), Refusal> {
        if self.n < self.padding {
            Err(corrupt(if self.pos >= self.data.len() {
                "a truncated JPEG: the file ends inside its entropy-coded data (copy or export \
                 it again)"
            } else {
                "a marker inside a scan: the entropy-coded data ends inside a block"
            }))
        } else {
            Ok(())
        }
    }

    /// Whole bytes read into the accumulator and never used (libjpeg counts them among the
    /// bytes it discards before the next marker), and the position of the first byte not read.
    pub(super) fn leftover(&self) -> (usize, usize) {
        (((self.n - self.padding.min(self.n)) / 8) as usize, self.pos)
    }

    /// Starts over at `pos` (after a restart marker): nothing buffered.
    pub(super) fn reset(&mut self, pos: usize) {
        self.acc = 0;
        self.n = 0;
        self.padding = 0;
        self.pos = pos;
        self.at_marker = false;
    }
}

/// What a scan codes (`jdphuff.c`'s four kinds of progressive scan, and the sequential one).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Pass {
    Sequential,
    DcFirst,
    DcRefine,
    AcFirst,
    AcRefine,
}

/// The Huffman decoder of one scan: its bit reader, pass, spectral band and point transform,
/// each component's DC predictor and the end-of-band run.
pub(super) struct HuffmanScan<'a> {
    pub(super) bits: Bits<'a>,
    pass: Pass,
    ss: usize,
    se: usize,
    al: u32,
    pred: Vec<i32>,
    eobrun: u32,
}

impl<'a> HuffmanScan<'a> {
    pub(super) fn new(
        data: &'a [u8],
        start: usize,
        pass: Pass,
        (ss, se, al): (usize, usize, u32),
        components: usize,
    ) -> Self {
        HuffmanScan {
            bits: Bits::new(data, start),
            pass,
            ss,
            se,
            al,
            pred: vec![0; components],
            eobrun: 0,
        }
    }

    /// At a restart marker (read by the caller): predictors and run start over.
    pub(super) fn restarted(&mut self, pos: usize) {
        self.bits.reset(pos);
        self.pred.iter_mut().for_each(|p| *p = 0);
        self.eobrun = 0;
    }

    /// Decodes the next block of the scan's component `slot` into `block`, then refuses it if
    /// it needed bits past the data.
    pub(super) fn block(
        &mut self,
        slot: usize,
        (dc, ac): (Option<&Huffman>, Option<&Huffman>),
        block: &mut [i16; 64],
    ) -> Result<(), Refusal> {
        let missing = || "a scan uses a Huffman table that was never defined".to_string();
        match self.pass {
            Pass::Sequential => decode_block(
                &mut self.bits,
                (dc.ok_or_else(missing)?, ac.ok_or_else(missing)?),
                &mut self.pred[slot],
                block,
            )?,
            Pass::DcFirst => {
                let s = self.bits.symbol(dc.ok_or_else(missing)?)? as u32;
                let diff = dc_diff(&mut self.bits, s)?;
                self.pred[slot] = self.pred[slot].wrapping_add(diff);
                block[0] = (self.pred[slot] as u32).wrapping_shl(self.al) as i16;
            }
            Pass::DcRefine => {
                if self.bits.get(1) != 0 {
                    block[0] |= (1i32 << self.al) as i16;
                }
            }
            Pass::AcFirst => self.ac_first(ac.ok_or_else(missing)?, block)?,
            Pass::AcRefine => self.ac_refine(ac.ok_or_else(missing)?, block)?,
        }
        self.bits.check_not_past_end()
    }

    /// jdphuff.c's decode_mcu_AC_first: the band's first bits, or one block of an end-of-band
    /// run.
    fn ac_first(&mut self, ac: &Huffman, block: &mut [i16; 64]) -> Result<(), Refusal> {
        if self.eobrun > 0 {
            self.eobrun -= 1;
            return Ok(());
        }
        let mut k = self.ss;
        while k <= self.se {
            let rs = self.bits.symbol(ac)?;
            let (r, s) = ((rs >> 4) as usize, (rs & 15) as u32);
            if s != 0 {
                k += r;
                let v = self.bits.signed(s);
                block[NATURAL[k]] = (v as u32).wrapping_shl(self.al) as i16;
            } else if r == 15 {
                k += 15;
            } else {
                self.eobrun = 1 << r;
                if r > 0 {
                    self.eobrun += self.bits.get(r as u32);
                }
                self.eobrun -= 1;
                break;
            }
            k += 1;
        }
        Ok(())
    }

    /// jdphuff.c's decode_mcu_AC_refine: one more bit of the band's known coefficients, and
    /// the coefficients that become nonzero at this bit.
    fn ac_refine(&mut self, ac: &Huffman, block: &mut [i16; 64]) -> Result<(), Refusal> {
        let p1 = (1i32 << self.al) as i16;
        let m1 = ((-1i32) << self.al) as i16;
        let bits = &mut self.bits;
        let refine = |bits: &mut Bits, c: &mut i16| {
            if bits.get(1) != 0 && (*c & p1) == 0 {
                *c = c.wrapping_add(if *c >= 0 { p1 } else { m1 });
            }
        };
        let mut k = self.ss;
        if self.eobrun == 0 {
            while k <= self.se {
                let rs = bits.symbol(ac)?;
                let (mut r, s) = ((rs >> 4) as i32, rs & 15);
                let mut value = 0i16;
                if s != 0 {
                    if s != 1 {
                        return Err(corrupt("a refinement code of more than one bit"));
                    }
                    value = if bits.get(1) != 0 { p1 } else { m1 };
                } else if r != 15 {
                    self.eobrun = 1 << r;
                    if r > 0 {
                        self.eobrun += bits.get(r as u32);
                    }
                    break;
                }
                // Past the already-nonzero coefficients (each gets its correction bit) and r
                // still-zero ones.
                while k <= self.se {
                    let c = &mut block[NATURAL[k]];
                    if *c != 0 {
                        refine(bits, c);
                    } else {
                        r -= 1;
                        if r < 0 {
                            break;
                        }
                    }
                    k += 1;
                }
                if value != 0 {
                    block[NATURAL[k]] = value;
                }
                k += 1;
            }
        }
        if self.eobrun > 0 {
            while k <= self.se {
                let c = &mut block[NATURAL[k]];
                if *c != 0 {
                    refine(bits, c);
                }
                k += 1;
            }
            self.eobrun -= 1;
        }
        Ok(())
    }
}

/// A DC difference of category `s` (jdhuff.c: DC tables hold categories 0..15 only).
#[inline]
fn dc_diff(bits: &mut Bits, s: u32) -> Result<i32, Refusal> {
    if s > 15 {
        return Err(corrupt("a DC difference of more than 15 bits"));
    }
    Ok(bits.signed(s))
}

/// One block of a sequential scan (jdhuff.c's decode_mcu): the DC difference, then the AC
/// coefficients in zigzag order. A run past the 63rd coefficient lands on the 63rd, as in
/// libjpeg (its natural-order table has 16 extra entries for that), which decodes such a
/// file without a warning.
pub(super) fn decode_block(
    bits: &mut Bits,
    (dc, ac): (&Huffman, &Huffman),
    pred: &mut i32,
    block: &mut [i16; 64],
) -> Result<(), Refusal> {
    block.fill(0);
    let s = bits.symbol(dc)? as u32;
    *pred = pred.wrapping_add(dc_diff(bits, s)?);
    block[0] = *pred as i16;
    let mut k = 1;
    while k < 64 {
        let rs = bits.symbol(ac)?;
        let (r, s) = ((rs >> 4) as usize, (rs & 15) as u32);
        if s != 0 {
            k += r;
            block[NATURAL[k]] = bits.signed(s) as i16;
        } else if r == 15 {
            k += 15;
        } else {
            break;
        }
        k += 1;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn a_run_past_the_63rd_coefficient_lands_on_the_63rd_as_in_libjpeg() {
        // One block: DC category 0, then AC run 15 size 1 four times (k = 16, 32, 48, then
        // 64, past the end). Tables with one code each make the bits trivial.
        let one =
            |v: u8| Huffman::new(&[1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0], &[v]).unwrap();
        let (dc, ac) = (one(0), one(0xf1));
        // DC: code 0; then (code 0, sign bit 1: +1) per AC symbol.
        let bytes = [0b0010_1010u8, 0b1000_0000, 0, 0, 0xff, 0xd9];
        let mut bits = Bits::new(&bytes, 0);
        let mut block = [0i16; 64];
        decode_block(&mut bits, (&dc, &ac), &mut 0, &mut block).unwrap();
        let set: Vec<usize> = (0..64).filter(|&i| block[i] != 0).collect();
        assert_eq!(set, [NATURAL[16], NATURAL[32], NATURAL[48], 63]);
        assert!(block.iter().all(|&v| v == 0 || v == 1));
    }
}
