//! Decoding image files, with errors a user can act on.

use std::path::Path;

use super::{GrayImage, MAX_IMAGE_PIXELS, RgbImage, gray, jpeg};
use crate::error::{Error, Result};
use rayon::prelude::*;

/// Decodes an image file, with errors a user can act on: a missing file, something that is not
/// a regular file (a FIFO would block for ever), an image above [`MAX_IMAGE_PIXELS`], a
/// truncated or corrupt file (decoder errors are errors, never a partial image).
/// With `apply_exif`, the EXIF orientation is applied, as OpenCV's `imread`, COLMAP and photo
/// viewers do (keypoints are then in the frame the photo is meant to be seen in); without it,
/// the pixels are taken as stored.
/// JPEGs are decoded by [`jpeg`] alone, which gives libjpeg-turbo's (OpenCV's) pixels for
/// every JPEG libjpeg-turbo decodes, or says why not; other formats by the `image` crate.
pub fn decode(path: &Path, apply_exif: bool) -> Result<image::DynamicImage> {
    match check_image_file(path)? {
        Some(bytes) => jpeg_image(&bytes, jpeg::Output::Native, apply_exif, path),
        None => decode_checked(path, apply_exif),
    }
}

/// A JPEG decoded as libjpeg-turbo decodes it ([`jpeg`]), with its EXIF orientation applied if
/// `apply_exif`; an error naming the file and the reason when it is not decoded.
fn jpeg_image(
    bytes: &[u8],
    output: jpeg::Output,
    apply_exif: bool,
    path: &Path,
) -> Result<image::DynamicImage> {
    let decode = || jpeg::decode(bytes, output, MAX_IMAGE_PIXELS).map(|d| (d, ()));
    Ok(decoded_jpeg(bytes, apply_exif, path, decode)?.0)
}

/// [`jpeg_image`] of what `decode` makes of the JPEG `bytes`, with what else `decode` returns
/// and whether the orientation turned the image by a quarter (its sides swapped). What
/// libjpeg would only have warned about is logged (once per file).
fn decoded_jpeg<X>(
    bytes: &[u8],
    apply_exif: bool,
    path: &Path,
    decode: impl FnOnce() -> std::result::Result<(jpeg::Decoded, X), jpeg::Refusal>,
) -> Result<(image::DynamicImage, X, bool)> {
    let cannot =
        |why: &str| Error::InvalidInput(format!("cannot decode image {}: {why}", path.display()));
    let (d, x) = match crate::io::catch_panics(decode) {
        Ok(Ok(d)) => d,
        Ok(Err(why)) => return Err(cannot(&why)),
        Err(panic) => {
            return Err(cannot(&format!(
                "the JPEG decoder failed ({panic}); please report this file"
            )));
        }
    };
    if !d.warnings.is_empty() {
        tracing::warn!(
            "{}: decoded, as libjpeg does, despite: {}",
            path.display(),
            d.warnings.join("; ")
        );
    }
    let (w, h) = (d.width, d.height);
    let img = match d.channels {
        1 => image::GrayImage::from_raw(w, h, d.data).map(image::DynamicImage::ImageLuma8),
        _ => image::RgbImage::from_raw(w, h, d.data).map(image::DynamicImage::ImageRgb8),
    }
    .ok_or_else(|| cannot("the decoded image has the wrong size"))?;
    let (img, turned) = oriented(img, bytes, apply_exif);
    Ok((img, x, turned))
}

/// [`load_rgb_source`] of a JPEG decoded at a reduced scale (libjpeg's DCT scaling,
/// [`jpeg::decode_reduced`]: 1/2, 1/4 or 1/8, the smallest whose longer side is still at least
/// `long`), with the denominator and the full image's size (EXIF orientation applied to both
/// when `apply_exif`). Other formats, and images too small to reduce, are decoded whole
/// (denominator 1).
pub fn load_rgb_source_reduced(
    path: &Path,
    apply_exif: bool,
    long: u32,
) -> Result<(RgbSource, u32, (u32, u32))> {
    let decode_stage = crate::timings::Stage::start("decode");
    if let Some(bytes) = check_image_file(path)? {
        let decode = || {
            jpeg::decode_reduced(
                &bytes,
                jpeg::Output::Native,
                MAX_IMAGE_PIXELS,
                long as usize,
            )
            .map(|(d, denom, full)| (d, (denom, full)))
        };
        let (img, (denom, (fw, fh)), turned) = decoded_jpeg(&bytes, apply_exif, path, decode)?;
        let full = match turned {
            false => (fw as u32, fh as u32),
            true => (fh as u32, fw as u32),
        };
        return Ok((source_of(img), denom as u32, full));
    }
    drop(decode_stage);
    let src = load_rgb_source(path, apply_exif)?;
    let size = src.size();
    Ok((src, 1, size))
}

/// `img` turned by the EXIF orientation of the JPEG `bytes` if `apply_exif`, and whether that
/// was a quarter turn (the sides swap). The orientation is read once, here.
fn oriented(
    mut img: image::DynamicImage,
    bytes: &[u8],
    apply_exif: bool,
) -> (image::DynamicImage, bool) {
    use image::metadata::Orientation::{self, *};
    let Some(o) = apply_exif
        .then(|| super::exif::exif_orientation(bytes).and_then(Orientation::from_exif))
        .flatten()
    else {
        return (img, false);
    };
    img.apply_orientation(o);
    (
        img,
        matches!(o, Rotate90 | Rotate270 | Rotate90FlipH | Rotate270FlipH),
    )
}

/// Refuses what [`decode`] refuses before decoding: a missing or irregular file, a format not
/// decoded here, a header above [`MAX_IMAGE_PIXELS`].
/// Returns the file's bytes when it is a JPEG (decoded from memory).
fn check_image_file(path: &Path) -> Result<Option<Vec<u8>>> {
    let meta = std::fs::metadata(path)
        .map_err(|_| Error::InvalidInput(format!("image {} does not exist", path.display())))?;
    if !meta.is_file() {
        return Err(Error::InvalidInput(format!(
            "image {} is not a regular file",
            path.display()
        )));
    }
    // A JPEG: read whole, its size and soundness checked by its decoder.
    let mut head = [0u8; 2];
    let is_jpeg = std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head))
        .is_ok()
        && head == [0xff, 0xd8];
    if is_jpeg {
        return Ok(Some(std::fs::read(path).map_err(|e| Error::io(path, e))?));
    }
    refuse_unsupported(path)?;
    if let Ok((w, h)) = reader(path)?.into_dimensions()
        && w as u64 * h as u64 > MAX_IMAGE_PIXELS
    {
        return Err(Error::InvalidInput(format!(
            "image {} is {w} x {h} ({:.0} Mpx), above the {} Mpx this tool decodes; downscale it first",
            path.display(),
            w as f64 * h as f64 / 1e6,
            MAX_IMAGE_PIXELS / 1_000_000
        )));
    }
    Ok(None)
}

/// Camera RAW files by extension (most are TIFF inside, and would decode as their thumbnail).
const RAW_EXTENSIONS: [&str; 16] = [
    "cr2", "cr3", "crw", "nef", "nrw", "arw", "srf", "sr2", "dng", "orf", "rw2", "raf", "pef",
    "srw", "3fr", "iiq",
];

/// Refuses, with what to do instead, the photo formats not decoded here: HEIC/HEIF/AVIF (what
/// phones save), and camera RAW files.
fn refuse_unsupported(path: &Path) -> Result<()> {
    let mut head = [0u8; 16];
    let n = std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read(&mut f, &mut head))
        .unwrap_or(0);
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let brand = (n >= 12 && &head[4..8] == b"ftyp").then(|| &head[8..12]);
    let heif = [
        b"heic", b"heix", b"hevc", b"hevx", b"heim", b"heis", b"hevm", b"hevs", b"mif1", b"msf1",
        b"avif", b"avis",
    ];
    if brand.is_some_and(|b| heif.iter().any(|h| b == *h))
        || ["heic", "heif", "avif"].contains(&ext.as_str())
    {
        return Err(Error::InvalidInput(format!(
            "image {} is HEIC/HEIF/AVIF, which is not decoded here; convert it to JPEG or PNG \
             first (e.g. `heif-convert`, `sips -s format jpeg`, ImageMagick's `magick`), or set \
             the phone to save JPEG (\"Most Compatible\")",
            path.display()
        )));
    }
    let raw_magic = brand == Some(b"crx ")
        || head.starts_with(b"FUJIFILMCCD-RAW")
        || head.starts_with(b"IIU\0")
        || head.starts_with(b"IIRO")
        || head.starts_with(b"IIRS");
    if raw_magic || RAW_EXTENSIONS.contains(&ext.as_str()) {
        return Err(Error::InvalidInput(format!(
            "image {} is a camera RAW file, which is not decoded here; develop it to JPEG, PNG \
             or 16-bit TIFF first (e.g. `darktable-cli`, `rawtherapee-cli`, `dcraw -T`)",
            path.display()
        )));
    }
    Ok(())
}

fn reader(path: &Path) -> Result<image::ImageReader<std::io::BufReader<std::fs::File>>> {
    image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))
}

fn decode_checked(path: &Path, apply_exif: bool) -> Result<image::DynamicImage> {
    let cannot = |e: image::ImageError| {
        Error::InvalidInput(format!(
            "cannot decode image {} ({e}); supported formats include PNG, JPEG, PPM, TIFF, BMP, WebP",
            path.display()
        ))
    };
    let reader = reader(path)?;
    let format = reader.format();
    let mut decoder = reader.into_decoder().map_err(cannot)?;
    let orientation = image::ImageDecoder::orientation(&mut decoder).ok();
    let mut img = image::DynamicImage::from_decoder(decoder).map_err(cannot)?;
    if matches!(
        format,
        Some(image::ImageFormat::Png | image::ImageFormat::Pnm)
    ) {
        img = strip_16(img);
    }
    if let Some(o) = orientation
        && apply_exif
    {
        img.apply_orientation(o);
    }
    if img.width() == 0 || img.height() == 0 {
        return Err(Error::InvalidInput(format!(
            "image {} is empty",
            path.display()
        )));
    }
    Ok(img)
}

/// A 16-bit image as OpenCV's `imread` makes 8 bits of a 16-bit PNG or PNM file: the high byte
/// of each sample (libpng's `png_set_strip_16`). Other images as they are.
fn strip_16(img: image::DynamicImage) -> image::DynamicImage {
    use image::DynamicImage::*;
    fn high<P: image::Pixel<Subpixel = u16>, Q: image::Pixel<Subpixel = u8>>(
        img: image::ImageBuffer<P, Vec<u16>>,
    ) -> image::ImageBuffer<Q, Vec<u8>> {
        let (w, h) = img.dimensions();
        let data = img.into_raw().into_iter().map(|v| (v >> 8) as u8).collect();
        image::ImageBuffer::from_raw(w, h, data).expect("same layout")
    }
    match img {
        ImageLuma16(i) => ImageLuma8(high(i)),
        ImageLumaA16(i) => ImageLumaA8(high(i)),
        ImageRgb16(i) => ImageRgb8(high(i)),
        ImageRgba16(i) => ImageRgba8(high(i)),
        other => other,
    }
}

/// Reads an image file as grayscale (values 0..255), with errors a user can act on, as OpenCV's
/// `imread(path, IMREAD_GRAYSCALE)` reads it (see [`gray`]): SIFT then sees the pixels that
/// `cv2.SIFT` sees on the same file (for JPEGs exactly, through [`jpeg`], unless progressive
/// or otherwise not sequential 8-bit). The EXIF orientation
/// is applied (as `imread` does); [`load_gray_with`] can ignore it.
pub fn load_gray(path: &Path) -> Result<GrayImage> {
    load_gray_with(path, true)
}

/// [`load_gray`], applying the EXIF orientation only with `apply_exif` (false: the pixels as
/// stored, as `cv2.IMREAD_IGNORE_ORIENTATION` reads them).
pub fn load_gray_with(path: &Path, apply_exif: bool) -> Result<GrayImage> {
    if let Some(bytes) = check_image_file(path)? {
        return jpeg_gray(&bytes, apply_exif, path);
    }
    let img = decode_checked(path, apply_exif)?;
    let conversion = if img.color().has_color() {
        gray::Conversion::for_file(&std::fs::read(path).map_err(|e| Error::io(path, e))?)
    } else {
        gray::Conversion::Cv
    };
    Ok(GrayImage {
        width: img.width(),
        height: img.height(),
        data: conversion.apply(&img),
    })
}

/// A JPEG's gray image as OpenCV's `IMREAD_GRAYSCALE` decodes it ([`jpeg::Output::Gray`]: the
/// luma channel of a YCbCr file), with its EXIF orientation applied if `apply_exif`.
fn jpeg_gray(bytes: &[u8], apply_exif: bool, path: &Path) -> Result<GrayImage> {
    let img = jpeg_image(bytes, jpeg::Output::Gray, apply_exif, path)?;
    Ok(GrayImage {
        width: img.width(),
        height: img.height(),
        data: img
            .to_luma8()
            .into_raw()
            .into_iter()
            .map(f32::from)
            .collect(),
    })
}

/// Reads an image file as RGB (0..1), with errors a user can act on: the pixels of OpenCV's
/// `imread` for JPEGs (libjpeg-turbo's, [`super::jpeg`]), which the original networks were run on.
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    load_rgb_with(path, true)
}

/// [`load_rgb`], applying the EXIF orientation only with `apply_exif` (false: the pixels as
/// stored).
pub fn load_rgb_with(path: &Path, apply_exif: bool) -> Result<RgbImage> {
    let src = load_rgb_source(path, apply_exif)?;
    Ok(crate::timings::stage("to planes", || src.into_planes()))
}

/// An image file read for an RGB extractor: its decoded pixels, made into planes (or resized)
/// only when asked, so that a photo resized for the network never exists as full-size floats.
pub fn load_rgb_source(path: &Path, apply_exif: bool) -> Result<RgbSource> {
    let img = crate::timings::stage("decode", || super::decode(path, apply_exif))?;
    Ok(source_of(img))
}

/// A decoded image as an [`RgbSource`]: 8-bit RGB kept as it is, anything else made planes.
fn source_of(img: image::DynamicImage) -> RgbSource {
    match img {
        image::DynamicImage::ImageRgb8(rgb) => RgbSource::Rgb8(rgb),
        other => RgbSource::Planes(planes_of(other)),
    }
}

/// A decoded colour image: 8-bit RGB as most files hold it, or planes of floats.
#[derive(Debug, Clone)]
pub enum RgbSource {
    Rgb8(image::RgbImage),
    Planes(RgbImage),
}

impl RgbSource {
    pub fn size(&self) -> (u32, u32) {
        match self {
            Self::Rgb8(i) => i.dimensions(),
            Self::Planes(i) => (i.width, i.height),
        }
    }

    /// The planes of [`load_rgb_with`].
    pub fn into_planes(self) -> RgbImage {
        match self {
            Self::Rgb8(i) => planes_of(image::DynamicImage::ImageRgb8(i)),
            Self::Planes(i) => i,
        }
    }

    /// `self.into_planes().resized_long(long)`, the same values, read from the 8-bit samples
    /// without making the full-size planes.
    pub fn resized_long(self, long: u32) -> (RgbImage, f32, f32) {
        match self {
            Self::Planes(i) => i.resized_long(long),
            Self::Rgb8(i) => {
                let table = unit_table();
                let (w, h) = i.dimensions();
                let raw = i.as_raw();
                let row_len = 3 * w as usize;
                super::resize::resized_long_of(w, h, long, |c, y, out| {
                    let src = &raw[y * row_len..(y + 1) * row_len];
                    for (o, px) in out.iter_mut().zip(src.chunks_exact(3)) {
                        *o = table[px[c] as usize];
                    }
                })
                .unwrap_or_else(|| (planes_of(image::DynamicImage::ImageRgb8(i)), 1.0, 1.0))
            }
        }
    }
}

/// The `image` crate's f32 value (0..1) of each 8-bit sample.
fn unit_table() -> [f32; 256] {
    let ramp = image::RgbImage::from_fn(256, 1, |x, _| image::Rgb([x as u8; 3]));
    let f = image::DynamicImage::ImageRgb8(ramp).to_rgb32f();
    std::array::from_fn(|v| f.get_pixel(v as u32, 0)[0])
}

/// An image as RGB planes in 0..1: 8-bit RGB (what JPEGs decode to) split in parallel through
/// the `image` crate's own u8 -> f32 values ([`unit_table`]); anything else by the `image` crate.
fn planes_of(img: image::DynamicImage) -> RgbImage {
    let (width, height) = (img.width(), img.height());
    let plane = (width * height) as usize;
    let mut data = vec![0f32; plane * 3];
    if let image::DynamicImage::ImageRgb8(rgb) = &img {
        let table = unit_table();
        let raw = rgb.as_raw();
        let (r, gb) = data.split_at_mut(plane);
        let (g, b) = gb.split_at_mut(plane);
        const ROWS: usize = 1 << 14;
        r.par_chunks_mut(ROWS)
            .zip(g.par_chunks_mut(ROWS))
            .zip(b.par_chunks_mut(ROWS))
            .zip(raw.par_chunks(3 * ROWS))
            .for_each(|(((r, g), b), px)| {
                for (i, px) in px.chunks_exact(3).enumerate() {
                    r[i] = table[px[0] as usize];
                    g[i] = table[px[1] as usize];
                    b[i] = table[px[2] as usize];
                }
            });
        return RgbImage {
            width,
            height,
            data,
        };
    }
    let raw = img.to_rgb32f().into_raw();
    for (p, px) in raw.chunks_exact(3).enumerate() {
        for c in 0..3 {
            data[c * plane + p] = px[c];
        }
    }
    RgbImage {
        width,
        height,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb8_planes_are_the_image_crates_values() {
        // Every byte value in every channel, on an odd size that leaves a partial chunk.
        let (w, h) = (331u32, 103u32);
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            let v = (x * 7 + y * 13) as u8;
            image::Rgb([v, v.wrapping_mul(3), 255 - v])
        });
        let got = planes_of(image::DynamicImage::ImageRgb8(img.clone()));
        // The generic path: the image crate's f32 pixels, split into planes.
        let want = planes_of(image::DynamicImage::ImageRgb32F(
            image::DynamicImage::ImageRgb8(img).to_rgb32f(),
        ));
        assert_eq!((got.width, got.height), (w, h));
        assert_eq!(got.data.len(), want.data.len());
        assert!(
            got.data
                .iter()
                .zip(&want.data)
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
        assert_eq!(got.data[(w * h) as usize], 0.0); // green of (0, 0)
    }

    #[test]
    fn resizing_the_8_bit_source_gives_the_planes_resized() {
        let (w, h) = (203u32, 151u32);
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x * 5 + y) as u8, (x * y) as u8, (y * 9) as u8])
        });
        for long in [64, 150, 203, 300] {
            let src = RgbSource::Rgb8(img.clone());
            let want = src.clone().into_planes().resized_long(long);
            let got = src.resized_long(long);
            assert_eq!((got.0.width, got.0.height), (want.0.width, want.0.height));
            assert_eq!((got.1, got.2), (want.1, want.2), "{long}");
            assert!(
                got.0
                    .data
                    .iter()
                    .zip(&want.0.data)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{long}"
            );
        }
    }
}
