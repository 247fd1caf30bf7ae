//! Procedural test images: a textured pattern, and its warp by a known homography.

use clustergnn::geometry::{Mat3, apply_h, invert};
use clustergnn::image::GrayImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Random ellipses and rectangles of varied gray levels on a smooth gradient, values 0..255.
pub fn texture(w: u32, h: u32, seed: u64) -> GrayImage {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut data: Vec<f32> = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            100.0 + 40.0 * ((x / 37.0).sin() * (y / 53.0).cos())
        })
        .collect();
    for _ in 0..220 {
        let (cx, cy) = (rng.gen_range(0.0..w as f32), rng.gen_range(0.0..h as f32));
        let (rx, ry) = (rng.gen_range(3.0..18.0f32), rng.gen_range(3.0..18.0f32));
        let v = rng.gen_range(0.0..255.0f32);
        let rect = rng.gen_bool(0.4);
        let (x0, x1) = ((cx - rx).max(0.0) as u32, ((cx + rx) as u32).min(w - 1));
        let (y0, y1) = ((cy - ry).max(0.0) as u32, ((cy + ry) as u32).min(h - 1));
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (dx, dy) = ((x as f32 - cx) / rx, (y as f32 - cy) / ry);
                if rect || dx * dx + dy * dy <= 1.0 {
                    data[(y * w + x) as usize] = v;
                }
            }
        }
    }
    GrayImage {
        width: w,
        height: h,
        data,
    }
}

/// `img` warped by `h` (which maps source pixels to target pixels), bilinear, black outside.
pub fn warp(img: &GrayImage, h: &Mat3, w: u32, hh: u32) -> GrayImage {
    let hi = invert(h).unwrap();
    let mut data = vec![0f32; (w * hh) as usize];
    for y in 0..hh {
        for x in 0..w {
            let s = apply_h(&hi, [x as f64, y as f64]);
            let (sx, sy) = (s[0], s[1]);
            if sx < 0.0 || sy < 0.0 || sx >= (img.width - 1) as f64 || sy >= (img.height - 1) as f64
            {
                continue;
            }
            let (x0, y0) = (sx.floor() as u32, sy.floor() as u32);
            let (fx, fy) = ((sx - x0 as f64) as f32, (sy - y0 as f64) as f32);
            let p = |xx: u32, yy: u32| img.data[(yy * img.width + xx) as usize];
            data[(y * w + x) as usize] = (1.0 - fy) * ((1.0 - fx) * p(x0, y0) + fx * p(x0 + 1, y0))
                + fy * ((1.0 - fx) * p(x0, y0 + 1) + fx * p(x0 + 1, y0 + 1));
        }
    }
    GrayImage {
        width: w,
        height: hh,
        data,
    }
}

/// A moderate homography: rotation, scale, slight perspective and translation.
pub fn test_homography() -> Mat3 {
    let (a, s) = (0.2f64, 0.9);
    [
        [s * a.cos(), -s * a.sin(), 40.0],
        [s * a.sin(), s * a.cos(), -10.0],
        [0.0001, -0.00005, 1.0],
    ]
}

/// Saves a grayscale image as PNG.
pub fn save_png(img: &GrayImage, path: &std::path::Path) {
    let buf = image::GrayImage::from_raw(
        img.width,
        img.height,
        img.data.iter().map(|v| v.clamp(0.0, 255.0) as u8).collect(),
    )
    .unwrap();
    buf.save(path).unwrap();
}

/// The procedural pairs of the DISK and LightGlue fixtures (`scripts/reference_lightglue.py`):
/// textures warped by known homographies, 640 x 480.
pub fn fixture_pairs() -> Vec<(GrayImage, GrayImage, Mat3)> {
    let strong = {
        let (a, s) = (0.5f64, 1.1);
        [
            [s * a.cos(), -s * a.sin(), 150.0],
            [s * a.sin(), s * a.cos(), -120.0],
            [0.0002, 0.0001, 1.0],
        ]
    };
    [(11, test_homography()), (29, strong)]
        .into_iter()
        .map(|(seed, h)| {
            let img0 = texture(640, 480, seed);
            let img1 = warp(&img0, &h, 640, 480);
            (img0, img1, h)
        })
        .collect()
}

/// A JPEG of `w x h` ([`texture`], gray, or as RGB with `rgb`) with an EXIF APP1 segment whose
/// orientation tag is `orientation`.
#[allow(dead_code)]
pub fn jpeg_with_orientation(w: u32, h: u32, orientation: u16, rgb: bool) -> Vec<u8> {
    let img = texture(w, h, 9);
    let gray =
        image::GrayImage::from_raw(w, h, img.data.iter().map(|v| *v as u8).collect()).unwrap();
    let img = match rgb {
        false => image::DynamicImage::ImageLuma8(gray),
        true => image::DynamicImage::ImageRgb8(image::DynamicImage::ImageLuma8(gray).to_rgb8()),
    };
    let mut jpeg = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut jpeg),
        image::ImageFormat::Jpeg,
    )
    .unwrap();
    // TIFF header (little endian), one IFD entry: tag 0x0112 (orientation), SHORT, count 1.
    let mut tiff = b"II*\0\x08\0\0\0\x01\0\x12\x01\x03\0\x01\0\0\0".to_vec();
    tiff.extend(orientation.to_le_bytes());
    tiff.extend([0, 0, 0, 0, 0, 0]);
    let mut app1 = b"Exif\0\0".to_vec();
    app1.extend(tiff);
    let mut out = jpeg[..2].to_vec(); // SOI
    out.extend([0xFF, 0xE1]);
    out.extend(((app1.len() + 2) as u16).to_be_bytes());
    out.extend(app1);
    out.extend(&jpeg[2..]);
    out
}
