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
/// JPEGs are decoded by [`jpeg`], which gives libjpeg-turbo's (OpenCV's) pixels, when it can
/// (sequential 8-bit files); others by the `image` crate.
pub fn decode(path: &Path, apply_exif: bool) -> Result<image::DynamicImage> {
    if let Some(bytes) = check_image_file(path)?
        && let Some(img) = jpeg_image(&bytes, jpeg::Output::Native, apply_exif, path)?
    {
        return Ok(img);
    }
    decode_checked(path, apply_exif)
}

/// A JPEG decoded as libjpeg-turbo decodes it ([`jpeg`]), with its EXIF orientation applied if
/// `apply_exif`; None when that decoder does not decode such files (the caller decodes it
/// another way); an error when its entropy-coded data is broken ([`jpeg::CORRUPT`]), which a
/// lenient decoder would turn into garbage.
fn jpeg_image(
    bytes: &[u8],
    output: jpeg::Output,
    apply_exif: bool,
    path: &Path,
) -> Result<Option<image::DynamicImage>> {
    let decode = || jpeg::decode(bytes, output, MAX_IMAGE_PIXELS).map(|d| (d, ()));
    Ok(decoded_jpeg(bytes, apply_exif, path, decode)?.map(|(img, ..)| img))
}

/// [`jpeg_image`] of what `decode` makes of the JPEG `bytes`, with what else `decode` returns
/// and whether the orientation turned the image by a quarter (its sides swapped).
fn decoded_jpeg<X>(
    bytes: &[u8],
    apply_exif: bool,
    path: &Path,
    decode: impl FnOnce() -> std::result::Result<(jpeg::Decoded, X), jpeg::Refusal>,
) -> Result<Option<(image::DynamicImage, X, bool)>> {
    let (d, x) = match crate::io::catch_panics(decode) {
        Ok(Ok(d)) => d,
        Ok(Err(why)) if why.starts_with(jpeg::CORRUPT) => {
            return Err(Error::InvalidInput(format!(
                "cannot decode image {}: {why}",
                path.display()
            )));
        }
        Ok(Err(why)) => {
            tracing::debug!("JPEG decoded by the image crate: {why}");
            return Ok(None);
        }
        Err(panic) => {
            tracing::warn!("JPEG decoder failed ({panic}); decoding with the image crate");
            return Ok(None);
        }
    };
    let img = match d.channels {
        1 => image::GrayImage::from_raw(d.width, d.height, d.data)
            .map(image::DynamicImage::ImageLuma8),
        _ => {
            image::RgbImage::from_raw(d.width, d.height, d.data).map(image::DynamicImage::ImageRgb8)
        }
    };
    Ok(img.map(|img| {
        let (img, turned) = oriented(img, bytes, apply_exif);
        (img, x, turned)
    }))
}

/// [`load_rgb_source`] of a JPEG decoded at a reduced scale (libjpeg's DCT scaling,
/// [`jpeg::decode_reduced`]: 1/2, 1/4 or 1/8, the smallest whose longer side is still at least
/// `long`), with the denominator and the full image's size (EXIF orientation applied to both
/// when `apply_exif`). Files that [`jpeg`] does not decode, and images too small to reduce, are
/// decoded whole (denominator 1).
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
        if let Some((img, (denom, (fw, fh)), turned)) =
            decoded_jpeg(&bytes, apply_exif, path, decode)?
        {
            let full = match turned {
                false => (fw as u32, fh as u32),
                true => (fh as u32, fw as u32),
            };
            return Ok((source_of(img), denom as u32, full));
        }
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
    use image::metadata::Orientation::*;
    let Some(o) = apply_exif
        .then(|| {
            let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
                .with_guessed_format()
                .ok()?;
            image::ImageDecoder::orientation(&mut reader.into_decoder().ok()?).ok()
        })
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

/// `img` turned by the EXIF orientation of the JPEG `bytes` if `apply_exif`.
fn with_jpeg_orientation(
    img: image::DynamicImage,
    bytes: &[u8],
    apply_exif: bool,
) -> image::DynamicImage {
    oriented(img, bytes, apply_exif).0
}

/// Refuses what [`decode`] refuses before decoding: a missing or irregular file, a truncated
/// JPEG, a header above [`MAX_IMAGE_PIXELS`].
/// Returns the file's bytes when it is a JPEG (read whole for the truncation check).
fn check_image_file(path: &Path) -> Result<Option<Vec<u8>>> {
    let meta = std::fs::metadata(path)
        .map_err(|_| Error::InvalidInput(format!("image {} does not exist", path.display())))?;
    if !meta.is_file() {
        return Err(Error::InvalidInput(format!(
            "image {} is not a regular file",
            path.display()
        )));
    }
    // A JPEG cut short decodes "successfully" with the rest of the image gray: refuse it.
    let mut head = [0u8; 2];
    let is_jpeg = std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head))
        .is_ok()
        && head == [0xff, 0xd8];
    let jpeg = match is_jpeg {
        true => Some(std::fs::read(path).map_err(|e| Error::io(path, e))?),
        false => None,
    };
    if jpeg.as_deref().is_some_and(gray::jpeg_truncated) {
        return Err(Error::InvalidInput(format!(
            "image {} is a truncated JPEG (no end-of-image marker after its last scan); \
             copy or export it again",
            path.display()
        )));
    }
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
    Ok(jpeg)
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
    let mut decoder = reader(path)?.into_decoder().map_err(cannot)?;
    let orientation = image::ImageDecoder::orientation(&mut decoder).ok();
    let mut img = image::DynamicImage::from_decoder(decoder).map_err(cannot)?;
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
    if let Some(bytes) = check_image_file(path)?
        && let Some(g) = jpeg_gray(&bytes, apply_exif, path)?
    {
        return Ok(g);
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

/// A JPEG's luma channel (libjpeg's grayscale output, [`jpeg`]; zune-jpeg's luma for the files
/// that decoder refuses), with its EXIF orientation applied if `apply_exif`; None when neither
/// decodes it (the caller then decodes it the usual way, with the usual errors).
fn jpeg_gray(bytes: &[u8], apply_exif: bool, path: &Path) -> Result<Option<GrayImage>> {
    let img = match jpeg_image(bytes, jpeg::Output::Gray, apply_exif, path)? {
        Some(img) => img,
        None => {
            let Some((w, h, luma)) = gray::jpeg_luma(bytes) else {
                return Ok(None);
            };
            let Some(img) = image::GrayImage::from_raw(w, h, luma) else {
                return Ok(None);
            };
            with_jpeg_orientation(image::DynamicImage::ImageLuma8(img), bytes, apply_exif)
        }
    };
    if img.width() == 0 || img.height() == 0 {
        return Ok(None);
    }
    Ok(Some(GrayImage {
        width: img.width(),
        height: img.height(),
        data: img
            .to_luma8()
            .into_raw()
            .into_iter()
            .map(f32::from)
            .collect(),
    }))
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
