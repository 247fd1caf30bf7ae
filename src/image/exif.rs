//! EXIF fields of a JPEG that the pipeline reads: the orientation, and the focal length in
//! 35 mm terms (a query photo's intrinsics when nothing better is known).

use std::path::Path;

/// The focal length in pixels of a JPEG's EXIF `FocalLengthIn35mmFilm` (a 36 mm wide frame),
/// if it has one.
pub fn exif_focal_px(path: &Path, width: u32, height: u32) -> Option<f64> {
    let bytes = std::fs::read(path).ok()?;
    let f35 = exif_focal_35mm(&bytes)?;
    (f35 > 0.0).then(|| f35 / 36.0 * f64::from(width.max(height)))
}

/// `FocalLengthIn35mmFilm` (tag 0xA405 of the Exif IFD) of a JPEG's APP1 segment.
fn exif_focal_35mm(jpeg: &[u8]) -> Option<f64> {
    let t = Tiff::of_jpeg(jpeg)?;
    let (_, exif_ptr) = t.find(t.u32_at(4)? as usize, 0x8769)?;
    let (kind, value) = t.find(t.u32_at(exif_ptr)? as usize, 0xA405)?;
    match kind {
        3 => t.u16_at(value).map(f64::from),
        4 => t.u32_at(value).map(f64::from),
        _ => None,
    }
}

/// The EXIF orientation (tag 0x0112 of IFD0, 1..8) of a JPEG's APP1 segment, read here for
/// every JPEG we decode (the `image` crate cannot open arithmetic-coded ones).
pub fn exif_orientation(jpeg: &[u8]) -> Option<u8> {
    let t = Tiff::of_jpeg(jpeg)?;
    let (kind, value) = t.find(t.u32_at(4)? as usize, 0x0112)?;
    let o = match kind {
        3 => t.u16_at(value)?,
        _ => return None,
    };
    (1..=8).contains(&o).then_some(o as u8)
}

/// The TIFF structure inside a JPEG's `Exif` APP1 segment.
struct Tiff<'a> {
    t: &'a [u8],
    le: bool,
}

impl<'a> Tiff<'a> {
    /// The first APP1 `Exif` segment before the first scan.
    fn of_jpeg(jpeg: &'a [u8]) -> Option<Self> {
        if jpeg.get(..2)? != [0xFF, 0xD8] {
            return None;
        }
        let mut at = 2;
        while at + 4 <= jpeg.len() {
            if jpeg[at] != 0xFF {
                return None;
            }
            let marker = jpeg[at + 1];
            if marker == 0xDA || marker == 0xD9 {
                return None;
            }
            let len = usize::from(u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]));
            let seg = jpeg.get(at + 4..at + 2 + len)?;
            if marker == 0xE1 && seg.starts_with(b"Exif\0\0") {
                let t = &seg[6..];
                let le = match t.get(..2)? {
                    b"II" => true,
                    b"MM" => false,
                    _ => return None,
                };
                return Some(Tiff { t, le });
            }
            at += 2 + len;
        }
        None
    }

    fn u16_at(&self, o: usize) -> Option<u16> {
        let b = self.t.get(o..o + 2)?;
        Some(if self.le {
            u16::from_le_bytes([b[0], b[1]])
        } else {
            u16::from_be_bytes([b[0], b[1]])
        })
    }

    fn u32_at(&self, o: usize) -> Option<u32> {
        let b = self.t.get(o..o + 4)?;
        let a = [b[0], b[1], b[2], b[3]];
        Some(if self.le {
            u32::from_le_bytes(a)
        } else {
            u32::from_be_bytes(a)
        })
    }

    /// The entry `tag` of the IFD at `o`: its type and the offset of its value field.
    fn find(&self, o: usize, tag: u16) -> Option<(u16, usize)> {
        let n = usize::from(self.u16_at(o)?);
        (0..n.min(512)).find_map(|k| {
            let e = o + 2 + 12 * k;
            (self.u16_at(e)? == tag).then_some((self.u16_at(e + 2)?, e + 8))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exif_focal_of_a_minimal_jpeg_header() {
        // SOI, APP1 "Exif" with a little-endian TIFF: IFD0 with the Exif pointer, the Exif
        // IFD with FocalLengthIn35mmFilm = 28.
        let mut tiff = b"II*\0".to_vec();
        tiff.extend(8u32.to_le_bytes());
        // IFD0 at 8: one entry.
        tiff.extend(1u16.to_le_bytes());
        tiff.extend(0x8769u16.to_le_bytes());
        tiff.extend(4u16.to_le_bytes());
        tiff.extend(1u32.to_le_bytes());
        tiff.extend(26u32.to_le_bytes());
        tiff.extend(0u32.to_le_bytes());
        // Exif IFD at 26.
        tiff.extend(1u16.to_le_bytes());
        tiff.extend(0xA405u16.to_le_bytes());
        tiff.extend(3u16.to_le_bytes());
        tiff.extend(1u32.to_le_bytes());
        tiff.extend(28u16.to_le_bytes());
        tiff.extend(0u16.to_le_bytes());
        tiff.extend(0u32.to_le_bytes());
        let mut seg = b"Exif\0\0".to_vec();
        seg.extend(&tiff);
        let mut jpeg = vec![0xFF, 0xD8, 0xFF, 0xE1];
        jpeg.extend(((seg.len() + 2) as u16).to_be_bytes());
        jpeg.extend(&seg);
        jpeg.extend([0xFF, 0xD9]);
        assert_eq!(exif_focal_35mm(&jpeg), Some(28.0));
        // Cut anywhere: no focal length, never a panic.
        for cut in 0..jpeg.len() {
            let _ = exif_focal_35mm(&jpeg[..cut]);
        }
        assert_eq!(exif_focal_35mm(b"\x89PNG"), None);
    }
}
