//! Arithmetic entropy decoding, as libjpeg-turbo's `jdarith.c` decodes (ITU-T T.81 annex D and
//! F.1.4.4, G.1.3.3): the binary decoder with its probability estimation state machine (table
//! D.2), the statistics bins of each conditioning table, and one block at a time into
//! natural-order coefficients, sequential and progressive. A marker inside the data is legal
//! here: the decoder reads zeros from it on, as the standard says. What libjpeg only warns
//! about and then fills with zeros (a magnitude or spectral overflow) is refused
//! ([`super::CORRUPT`]).

use super::{NATURAL, Refusal, corrupt};
use crate::image::jpeg::huffman::Pass;

/// Table D.2: (Qe, next index after an LPS, next index after an MPS, switch MPS), and the
/// entry 113 of fixed probability 0.5 (T.851) that the sign and refinement bits use.
const STATES: [(u16, u8, u8, u8); 114] = [
    (0x5a1d, 1, 1, 1),
    (0x2586, 14, 2, 0),
    (0x1114, 16, 3, 0),
    (0x080b, 18, 4, 0),
    (0x03d8, 20, 5, 0),
    (0x01da, 23, 6, 0),
    (0x00e5, 25, 7, 0),
    (0x006f, 28, 8, 0),
    (0x0036, 30, 9, 0),
    (0x001a, 33, 10, 0),
    (0x000d, 35, 11, 0),
    (0x0006, 9, 12, 0),
    (0x0003, 10, 13, 0),
    (0x0001, 12, 13, 0),
    (0x5a7f, 15, 15, 1),
    (0x3f25, 36, 16, 0),
    (0x2cf2, 38, 17, 0),
    (0x207c, 39, 18, 0),
    (0x17b9, 40, 19, 0),
    (0x1182, 42, 20, 0),
    (0x0cef, 43, 21, 0),
    (0x09a1, 45, 22, 0),
    (0x072f, 46, 23, 0),
    (0x055c, 48, 24, 0),
    (0x0406, 49, 25, 0),
    (0x0303, 51, 26, 0),
    (0x0240, 52, 27, 0),
    (0x01b1, 54, 28, 0),
    (0x0144, 56, 29, 0),
    (0x00f5, 57, 30, 0),
    (0x00b7, 59, 31, 0),
    (0x008a, 60, 32, 0),
    (0x0068, 62, 33, 0),
    (0x004e, 63, 34, 0),
    (0x003b, 32, 35, 0),
    (0x002c, 33, 9, 0),
    (0x5ae1, 37, 37, 1),
    (0x484c, 64, 38, 0),
    (0x3a0d, 65, 39, 0),
    (0x2ef1, 67, 40, 0),
    (0x261f, 68, 41, 0),
    (0x1f33, 69, 42, 0),
    (0x19a8, 70, 43, 0),
    (0x1518, 72, 44, 0),
    (0x1177, 73, 45, 0),
    (0x0e74, 74, 46, 0),
    (0x0bfb, 75, 47, 0),
    (0x09f8, 77, 48, 0),
    (0x0861, 78, 49, 0),
    (0x0706, 79, 50, 0),
    (0x05cd, 48, 51, 0),
    (0x04de, 50, 52, 0),
    (0x040f, 50, 53, 0),
    (0x0363, 51, 54, 0),
    (0x02d4, 52, 55, 0),
    (0x025c, 53, 56, 0),
    (0x01f8, 54, 57, 0),
    (0x01a4, 55, 58, 0),
    (0x0160, 56, 59, 0),
    (0x0125, 57, 60, 0),
    (0x00f6, 58, 61, 0),
    (0x00cb, 59, 62, 0),
    (0x00ab, 61, 63, 0),
    (0x008f, 61, 32, 0),
    (0x5b12, 65, 65, 1),
    (0x4d04, 80, 66, 0),
    (0x412c, 81, 67, 0),
    (0x37d8, 82, 68, 0),
    (0x2fe8, 83, 69, 0),
    (0x293c, 84, 70, 0),
    (0x2379, 86, 71, 0),
    (0x1edf, 87, 72, 0),
    (0x1aa9, 87, 73, 0),
    (0x174e, 72, 74, 0),
    (0x1424, 72, 75, 0),
    (0x119c, 74, 76, 0),
    (0x0f6b, 74, 77, 0),
    (0x0d51, 75, 78, 0),
    (0x0bb6, 77, 79, 0),
    (0x0a40, 77, 48, 0),
    (0x5832, 80, 81, 1),
    (0x4d1c, 88, 82, 0),
    (0x438e, 89, 83, 0),
    (0x3bdd, 90, 84, 0),
    (0x34ee, 91, 85, 0),
    (0x2eae, 92, 86, 0),
    (0x299a, 93, 87, 0),
    (0x2516, 86, 71, 0),
    (0x5570, 88, 89, 1),
    (0x4ca9, 95, 90, 0),
    (0x44d9, 96, 91, 0),
    (0x3e22, 97, 92, 0),
    (0x3824, 99, 93, 0),
    (0x32b4, 99, 94, 0),
    (0x2e17, 93, 86, 0),
    (0x56a8, 95, 96, 1),
    (0x4f46, 101, 97, 0),
    (0x47e5, 102, 98, 0),
    (0x41cf, 103, 99, 0),
    (0x3c3d, 104, 100, 0),
    (0x375e, 99, 93, 0),
    (0x5231, 105, 102, 0),
    (0x4c0f, 106, 103, 0),
    (0x4639, 107, 104, 0),
    (0x415e, 103, 99, 0),
    (0x5627, 105, 106, 1),
    (0x50e7, 108, 107, 0),
    (0x4b85, 109, 103, 0),
    (0x5597, 110, 109, 0),
    (0x504f, 111, 107, 0),
    (0x5a10, 110, 111, 1),
    (0x5522, 112, 109, 0),
    (0x59eb, 112, 111, 1),
    (0x5a1d, 113, 113, 0),
];

/// Statistics bins: the MPS in the high bit, the state's index in the low seven.
const DC_BINS: usize = 64;
const AC_BINS: usize = 256;

/// How many conditioning tables a file may use (libjpeg's NUM_ARITH_TBLS).
pub(super) const TABLES: usize = 16;

/// A DAC segment's conditioning of one table: DC's lower and upper bounds L and U, AC's Kx.
#[derive(Debug, Clone, Copy)]
pub(super) struct Conditioning {
    pub(super) dc_l: u8,
    pub(super) dc_u: u8,
    pub(super) ac_k: u8,
}

impl Default for Conditioning {
    /// The defaults when no DAC segment is given (L = 0, U = 1, Kx = 5).
    fn default() -> Self {
        Conditioning {
            dc_l: 0,
            dc_u: 1,
            ac_k: 5,
        }
    }
}

/// The arithmetic decoder of one scan.
pub(super) struct ArithScan<'a> {
    data: &'a [u8],
    /// The next byte to read.
    pub(super) pos: usize,
    /// At a marker: zeros are read from here on.
    at_marker: bool,
    /// Whether it read past the end of the file (libjpeg warns, then reads zeros).
    eof: bool,
    c: i64,
    a: i64,
    ct: i32,
    pass: Pass,
    ss: usize,
    se: usize,
    al: u32,
    /// Per component of the scan: DC predictor, DC context, its DC and AC tables.
    pred: Vec<i32>,
    dc_context: Vec<usize>,
    tables: Vec<(usize, usize)>,
    dc_stats: [[u8; DC_BINS]; TABLES],
    ac_stats: [[u8; AC_BINS]; TABLES],
    fixed: u8,
    cond: [Conditioning; TABLES],
}

impl<'a> ArithScan<'a> {
    pub(super) fn new(
        data: &'a [u8],
        start: usize,
        pass: Pass,
        (ss, se, al): (usize, usize, u32),
        tables: Vec<(usize, usize)>,
        cond: [Conditioning; TABLES],
    ) -> Self {
        let n = tables.len();
        let mut s = ArithScan {
            data,
            pos: start,
            at_marker: false,
            eof: false,
            c: 0,
            a: 0,
            ct: -16,
            pass,
            ss,
            se,
            al,
            pred: vec![0; n],
            dc_context: vec![0; n],
            tables,
            dc_stats: [[0; DC_BINS]; TABLES],
            ac_stats: [[0; AC_BINS]; TABLES],
            fixed: 113,
            cond,
        };
        s.restarted(start);
        s
    }

    /// At the start and after a restart marker (read by the caller, which gives where the
    /// data goes on): statistics, predictors and the decoder's registers start over.
    pub(super) fn restarted(&mut self, pos: usize) {
        for (slot, &(dc, ac)) in self.tables.iter().enumerate() {
            if self.pass == Pass::Sequential || self.pass == Pass::DcFirst {
                self.dc_stats[dc] = [0; DC_BINS];
                self.pred[slot] = 0;
                self.dc_context[slot] = 0;
            }
            if self.pass == Pass::Sequential || self.ss > 0 {
                self.ac_stats[ac] = [0; AC_BINS];
            }
        }
        self.c = 0;
        self.a = 0;
        self.ct = -16;
        self.pos = pos;
        self.at_marker = false;
    }

    /// The next byte of the data: FF 00 is FF; at a marker (FF then anything else), zeros
    /// from then on.
    fn byte(&mut self) -> i64 {
        if self.at_marker {
            return 0;
        }
        let Some(&b) = self.data.get(self.pos) else {
            self.at_marker = true;
            self.eof = true;
            return 0;
        };
        if b != 0xff {
            self.pos += 1;
            return b as i64;
        }
        // libjpeg swallows any FF fill bytes after an FF.
        let mut p = self.pos + 1;
        while self.data.get(p) == Some(&0xff) {
            p += 1;
        }
        match self.data.get(p) {
            Some(0) => {
                self.pos = p + 1;
                0xff
            }
            _ => {
                // Left in place for the marker reader (after the fill bytes, as libjpeg).
                self.pos = p - 1;
                self.at_marker = true;
                0
            }
        }
    }

    /// Whether the decoder needed bytes past the end of the file.
    pub(super) fn past_end(&self) -> bool {
        self.eof
    }

    /// jdarith.c's arith_decode: one binary decision with the statistics bin `st`.
    fn decode(&mut self, st: Bin) -> bool {
        while self.a < 0x8000 {
            self.ct -= 1;
            if self.ct < 0 {
                let data = self.byte();
                self.c = (self.c << 8) | data;
                self.ct += 8;
                if self.ct < 0 {
                    self.ct += 1;
                    if self.ct == 0 {
                        self.a = 0x8000;
                    }
                }
            }
            self.a <<= 1;
        }
        let sv = *self.bin(st);
        let (qe, nl, nm, switch) = STATES[(sv & 0x7f) as usize];
        let (qe, nl, nm) = (qe as i64, nl | (switch << 7), nm);
        let mut temp = self.a - qe;
        self.a = temp;
        temp <<= self.ct;
        let mut sv = sv;
        let mut next = None;
        if self.c >= temp {
            self.c -= temp;
            if self.a < qe {
                self.a = qe;
                next = Some((sv & 0x80) ^ nm);
            } else {
                self.a = qe;
                next = Some((sv & 0x80) ^ nl);
                sv ^= 0x80;
            }
        } else if self.a < 0x8000 {
            if self.a < qe {
                next = Some((sv & 0x80) ^ nl);
                sv ^= 0x80;
            } else {
                next = Some((sv & 0x80) ^ nm);
            }
        }
        if let Some(v) = next {
            *self.bin(st) = v;
        }
        sv >> 7 != 0
    }

    fn bin(&mut self, st: Bin) -> &mut u8 {
        match st {
            Bin::Dc(t, i) => &mut self.dc_stats[t][i],
            Bin::Ac(t, i) => &mut self.ac_stats[t][i],
            Bin::Fixed => &mut self.fixed,
        }
    }

    /// Figures F.23 and F.24: a nonzero value's magnitude category from the bins at
    /// `first` (the category's first bit already decoded as `m` = 1 at `st`) and its bits.
    fn magnitude(&mut self, mut m: i32, mut st: Bin, next: Bin) -> Result<i32, Refusal> {
        if m != 0 {
            st = next;
            while self.decode(st) {
                m <<= 1;
                if m == 0x8000 {
                    return Err(corrupt("an arithmetic-coded magnitude overflows"));
                }
                st = st.add(1);
            }
        }
        let mut v = m;
        let st = st.add(14);
        while {
            m >>= 1;
            m != 0
        } {
            if self.decode(st) {
                v |= m;
            }
        }
        Ok(v)
    }

    /// Figure F.19 with F.21-F.24: a DC difference, and the context it leaves.
    fn dc_diff(&mut self, slot: usize) -> Result<i32, Refusal> {
        let tbl = self.tables[slot].0;
        let st = Bin::Dc(tbl, self.dc_context[slot]);
        if !self.decode(st) {
            self.dc_context[slot] = 0;
            return Ok(0);
        }
        let sign = self.decode(st.add(1)) as usize;
        let st = st.add(2 + sign);
        let m = self.decode(st) as i32;
        let v = self.magnitude(m, st, Bin::Dc(tbl, 20))?;
        // Section F.1.4.4.1.2: the conditioning category of the next difference.
        let c = self.cond[tbl];
        self.dc_context[slot] = if m_category(v) < ((1i64 << c.dc_l) >> 1) as i32 {
            0
        } else if m_category(v) > ((1i64 << c.dc_u) >> 1) as i32 {
            12 + sign * 4
        } else {
            4 + sign * 4
        };
        let v = v + 1;
        Ok(if sign == 1 { -v } else { v })
    }

    /// Figure F.20 over the band `ss..=se`: AC coefficients until the end-of-block flag.
    fn ac_values(
        &mut self,
        block: &mut [i16; 64],
        slot: usize,
        (ss, se, al): (usize, usize, u32),
    ) -> Result<(), Refusal> {
        let tbl = self.tables[slot].1;
        let kx = self.cond[tbl].ac_k as usize;
        let mut k = ss;
        while k <= se {
            let mut st = Bin::Ac(tbl, 3 * (k - 1));
            if self.decode(st) {
                break;
            }
            while !self.decode(st.add(1)) {
                st = st.add(3);
                k += 1;
                if k > se {
                    return Err(corrupt("an arithmetic-coded run past the band"));
                }
            }
            let sign = self.decode(Bin::Fixed);
            let st = st.add(2);
            let mut m = self.decode(st) as i32;
            let mut from = st;
            if m != 0 && self.decode(st) {
                m <<= 1;
                from = Bin::Ac(tbl, if k <= kx { 189 } else { 217 });
                while self.decode(from) {
                    m <<= 1;
                    if m == 0x8000 {
                        return Err(corrupt("an arithmetic-coded magnitude overflows"));
                    }
                    from = from.add(1);
                }
            }
            let mut v = m;
            let st = from.add(14);
            while {
                m >>= 1;
                m != 0
            } {
                if self.decode(st) {
                    v |= m;
                }
            }
            let v = v + 1;
            let v = if sign { -v } else { v };
            block[NATURAL[k]] = (v as u32).wrapping_shl(al) as i16;
            k += 1;
        }
        Ok(())
    }

    /// Decodes the next block of the scan's component `slot` into `block`.
    pub(super) fn block(&mut self, slot: usize, block: &mut [i16; 64]) -> Result<(), Refusal> {
        match self.pass {
            Pass::Sequential => {
                block.fill(0);
                let d = self.dc_diff(slot)?;
                self.pred[slot] = self.pred[slot].wrapping_add(d);
                block[0] = self.pred[slot] as i16;
                self.ac_values(block, slot, (1, 63, 0))
            }
            Pass::DcFirst => {
                let d = self.dc_diff(slot)?;
                self.pred[slot] = self.pred[slot].wrapping_add(d);
                block[0] = (self.pred[slot] as u32).wrapping_shl(self.al) as i16;
                Ok(())
            }
            Pass::DcRefine => {
                if self.decode(Bin::Fixed) {
                    block[0] |= (1i32 << self.al) as i16;
                }
                Ok(())
            }
            Pass::AcFirst => self.ac_values(block, 0, (self.ss, self.se, self.al)),
            Pass::AcRefine => self.ac_refine(block),
        }
    }

    /// jdarith.c's decode_mcu_AC_refine.
    fn ac_refine(&mut self, block: &mut [i16; 64]) -> Result<(), Refusal> {
        let tbl = self.tables[0].1;
        let p1 = (1i32 << self.al) as i16;
        let m1 = ((-1i32) << self.al) as i16;
        // The previous stage's end of block.
        let mut kex = self.se;
        while kex > 0 && block[NATURAL[kex]] == 0 {
            kex -= 1;
        }
        let mut k = self.ss;
        while k <= self.se {
            let mut st = Bin::Ac(tbl, 3 * (k - 1));
            if k > kex && self.decode(st) {
                break;
            }
            loop {
                let c = block[NATURAL[k]];
                if c != 0 {
                    if self.decode(st.add(2)) {
                        block[NATURAL[k]] = c.wrapping_add(if c < 0 { m1 } else { p1 });
                    }
                    break;
                }
                if self.decode(st.add(1)) {
                    block[NATURAL[k]] = if self.decode(Bin::Fixed) { m1 } else { p1 };
                    break;
                }
                st = st.add(3);
                k += 1;
                if k > self.se {
                    return Err(corrupt("an arithmetic-coded run past the band"));
                }
            }
            k += 1;
        }
        Ok(())
    }
}

/// The magnitude category's top bit `m` of a decoded magnitude `v` (v = m | lower bits).
fn m_category(v: i32) -> i32 {
    if v == 0 {
        0
    } else {
        1 << (31 - (v as u32).leading_zeros())
    }
}

/// A statistics bin: of a DC or AC conditioning table, or the fixed one.
#[derive(Debug, Clone, Copy)]
enum Bin {
    Dc(usize, usize),
    Ac(usize, usize),
    Fixed,
}

impl Bin {
    fn add(self, k: usize) -> Bin {
        match self {
            Bin::Dc(t, i) => Bin::Dc(t, i + k),
            Bin::Ac(t, i) => Bin::Ac(t, i + k),
            Bin::Fixed => Bin::Fixed,
        }
    }
}
