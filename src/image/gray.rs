//! Grayscale decoding as OpenCV's `imread(path, IMREAD_GRAYSCALE)` does it, so that SIFT sees
//! the same pixels as `cv2.SIFT` on the same file:
//! - JPEG: libjpeg's grayscale output (the luma channel, no color round trip), exactly as
//!   libjpeg-turbo gives it ([`super::jpeg`]);
//! - PNG: libpng's `png_set_rgb_to_gray(0.299, 0.587)`: 15-bit weights 9797, 19234, 3737,
//!   truncated, and when the file declares a gamma (gAMA, sRGB, or an sRGB ICC profile) the
//!   sum taken in linear light through libpng's 8-bit gamma tables;
//! - anything else: `cvtColor(COLOR_RGB2GRAY)` (14-bit weights 4899, 9617, 1868, rounded).
//!
//! Gray images are taken as they are (8 bits).

use image::DynamicImage;

/// How a color image becomes gray.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Conversion {
    /// OpenCV's `cvtColor`.
    Cv,
    /// libpng without gamma.
    Png,
    /// libpng through gamma tables: `to_linear[v]`, then `from_linear[weighted sum]`.
    PngGamma {
        to_linear: Box<[u8; 256]>,
        from_linear: Box<[u8; 256]>,
    },
}

/// OpenCV's 8-bit RGB to gray: `(4899 R + 9617 G + 1868 B + 2^13) >> 14`.
#[inline]
pub fn rgb_to_gray(r: u8, g: u8, b: u8) -> u8 {
    ((r as u32 * 4899 + g as u32 * 9617 + b as u32 * 1868 + (1 << 13)) >> 14) as u8
}

/// libpng's weighted sum with its 15-bit weights for 0.299 and 0.587 (blue takes the rest).
#[inline]
fn png_sum(r: u8, g: u8, b: u8) -> u32 {
    r as u32 * 9797 + g as u32 * 19234 + b as u32 * 3737
}

/// libpng's `png_gamma_8bit_correct`: `floor(255 (v / 255)^(g / 1e5) + 0.5)`, 0 and 255 kept.
fn gamma_table(g: u32) -> Box<[u8; 256]> {
    let mut t = Box::new([0u8; 256]);
    for (v, out) in t.iter_mut().enumerate() {
        *out = if v == 0 || v == 255 {
            v as u8
        } else {
            (255.0 * (v as f64 / 255.0).powf(g as f64 * 1e-5) + 0.5).floor() as u8
        };
    }
    t
}

/// libpng's `png_reciprocal` of a gamma in units of 1e-5.
fn reciprocal(g: u32) -> u32 {
    (1e10 / g as f64 + 0.5).floor() as u32
}

impl Conversion {
    /// The conversion libpng applies to a PNG whose file gamma is `gamma` (units of 1e-5;
    /// None or within 5 % of 1: no gamma tables).
    fn png(gamma: Option<u32>) -> Self {
        match gamma {
            Some(g) if g > 0 && !(95_000..=105_000).contains(&g) => {
                let screen = reciprocal(g);
                Conversion::PngGamma {
                    to_linear: gamma_table(reciprocal(g)),
                    from_linear: gamma_table(reciprocal(screen)),
                }
            }
            _ => Conversion::Png,
        }
    }

    /// The conversion for a file's bytes (by signature and, for PNG, its chunks).
    pub fn for_file(bytes: &[u8]) -> Self {
        if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            Conversion::png(png_gamma(bytes))
        } else {
            Conversion::Cv
        }
    }

    #[inline]
    fn gray(&self, r: u8, g: u8, b: u8) -> u8 {
        match self {
            Conversion::Cv => rgb_to_gray(r, g, b),
            Conversion::Png => (png_sum(r, g, b) >> 15) as u8,
            Conversion::PngGamma {
                to_linear,
                from_linear,
            } => {
                if r == g && r == b {
                    r
                } else {
                    let (r, g, b) = (
                        to_linear[r as usize],
                        to_linear[g as usize],
                        to_linear[b as usize],
                    );
                    from_linear[((png_sum(r, g, b) + 16384) >> 15).min(255) as usize]
                }
            }
        }
    }

    /// The gray pixels of a decoded image, values 0..255.
    pub fn apply(&self, img: &DynamicImage) -> Vec<f32> {
        if img.color().has_color() {
            img.to_rgb8()
                .pixels()
                .map(|p| self.gray(p.0[0], p.0[1], p.0[2]) as f32)
                .collect()
        } else {
            img.to_luma8()
                .into_raw()
                .into_iter()
                .map(f32::from)
                .collect()
        }
    }
}

/// The file gamma a PNG declares before its image data, as libpng reads it: an sRGB chunk or
/// an ICC profile that names sRGB give 45455; else a gAMA chunk's value.
fn png_gamma(bytes: &[u8]) -> Option<u32> {
    let (mut pos, mut gama, mut srgb) = (8usize, None, false);
    while pos + 12 <= bytes.len() {
        let len = u32::from_be_bytes(bytes[pos..pos + 4].try_into().ok()?) as usize;
        let kind = &bytes[pos + 4..pos + 8];
        let data = bytes.get(pos + 8..pos + 8 + len)?;
        match kind {
            b"IDAT" | b"IEND" => break,
            b"gAMA" if len == 4 => gama = Some(u32::from_be_bytes(data.try_into().ok()?)),
            b"sRGB" => srgb = true,
            b"iCCP" => {
                // name, NUL, compression method, zlib stream.
                if let Some(nul) = data.iter().position(|&c| c == 0)
                    && let Some(z) = data.get(nul + 2..)
                    && let Ok(profile) =
                        miniz_oxide::inflate::decompress_to_vec_zlib_with_limit(z, 1 << 20)
                    && profile.windows(4).any(|w| w == b"sRGB")
                {
                    srgb = true;
                }
            }
            _ => {}
        }
        pos += 12 + len;
    }
    if srgb { Some(45455) } else { gama }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opencv_weights_round_and_libpng_weights_truncate() {
        assert_eq!(rgb_to_gray(255, 255, 255), 255);
        assert_eq!(rgb_to_gray(0, 0, 0), 0);
        // 0.299 * 100 + 0.587 * 50 + 0.114 * 200 = 82.05.
        assert_eq!(rgb_to_gray(100, 50, 200), 82);
        // The weights sum to 2^15, so gray stays gray.
        assert_eq!(Conversion::Png.gray(255, 255, 255), 255);
        assert_eq!(Conversion::Png.gray(9, 9, 9), 9);
        assert_eq!(Conversion::Png.gray(100, 50, 200), 82);
        // 0.598: OpenCV rounds up, libpng truncates.
        assert_eq!(rgb_to_gray(2, 0, 0), 1);
        assert_eq!(Conversion::Png.gray(2, 0, 0), 0);
    }

    #[test]
    fn gamma_tables_are_libpng_s() {
        let c = Conversion::png(Some(45455));
        let Conversion::PngGamma {
            to_linear,
            from_linear,
        } = &c
        else {
            panic!("sRGB gamma is significant");
        };
        // 255 (128 / 255)^2.19998 = 55.9 -> 56; 255 (56 / 255)^0.45455 = 128.3 -> 128.
        assert_eq!(to_linear[128], 56);
        assert_eq!(from_linear[56], 128);
        assert_eq!(c.gray(7, 7, 7), 7);
        assert_eq!(Conversion::png(Some(100_000)), Conversion::Png);
    }

    #[test]
    fn png_chunks_declare_gamma() {
        let chunk = |kind: &[u8], data: &[u8]| {
            let mut c = (data.len() as u32).to_be_bytes().to_vec();
            c.extend_from_slice(kind);
            c.extend_from_slice(data);
            c.extend_from_slice(&[0; 4]);
            c
        };
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        png.extend(chunk(b"IHDR", &[0; 13]));
        png.extend(chunk(b"gAMA", &50_000u32.to_be_bytes()));
        assert_eq!(png_gamma(&png), Some(50_000));
        let mut icc = b"profile\0\0".to_vec();
        icc.extend(miniz_oxide::deflate::compress_to_vec_zlib(
            b"....desc sRGB IEC61966-2.1",
            6,
        ));
        png.extend(chunk(b"iCCP", &icc));
        png.extend(chunk(b"IDAT", &[1, 2, 3]));
        png.extend(chunk(b"gAMA", &1u32.to_be_bytes()));
        assert_eq!(png_gamma(&png), Some(45455));
        assert!(matches!(
            Conversion::for_file(&png),
            Conversion::PngGamma { .. }
        ));
        assert_eq!(Conversion::for_file(b"\xff\xd8\xff"), Conversion::Cv);
    }
}
