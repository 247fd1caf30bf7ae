//! Pictures of matches: both images side by side, a line per match coloured by confidence
//! (green for the lowest to red for the highest confidence of the pair, as in the paper's
//! figure 1), counts written on top.

use std::path::Path;

use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::image::GrayImage;
use crate::types::{Features, Matches};

fn err(e: impl std::fmt::Display) -> Error {
    Error::InvalidInput(format!("cannot draw the matches: {e}"))
}

/// Colour of a confidence in [0, 1]: green (0) to red (1).
pub fn confidence_color(c: f32) -> RGBColor {
    let c = c.clamp(0.0, 1.0);
    RGBColor((255.0 * c) as u8, (255.0 * (1.0 - c)) as u8, 0)
}

/// An error unless `path` names a PNG file, the picture [`draw_matches`] writes (a `.jpg`
/// name would get PNG data).
pub fn check_picture_name(path: &Path) -> Result<()> {
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"))
    {
        return Ok(());
    }
    Err(Error::InvalidInput(format!(
        "the match picture is a PNG; name it NAME.png, not {}",
        path.display()
    )))
}

/// Draws the matches of two images into a PNG at `path` (written atomically, marked as ours:
/// [`crate::io::is_our_png`]).
pub fn draw_matches(
    img0: &GrayImage,
    img1: &GrayImage,
    f0: &Features,
    f1: &Features,
    m: &Matches,
    path: &Path,
) -> Result<()> {
    check_picture_name(path)?;
    crate::plot::register_font();
    let (w, h) = (img0.width + img1.width, img0.height.max(img1.height));
    let mut buf = vec![0u8; (w * h * 3) as usize];
    for (img, x0) in [(img0, 0u32), (img1, img0.width)] {
        for y in 0..img.height {
            for x in 0..img.width {
                let v = img.data[(y * img.width + x) as usize].clamp(0.0, 255.0) as u8;
                let o = ((y * w + x + x0) * 3) as usize;
                buf[o..o + 3].copy_from_slice(&[v, v, v]);
            }
        }
    }
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let pairs = m.pairs();
        // Colours span the confidences present (nearest-neighbour similarities sit near 1).
        let lo = pairs.iter().map(|p| p.2).fold(f32::INFINITY, f32::min);
        let hi = pairs.iter().map(|p| p.2).fold(f32::NEG_INFINITY, f32::max);
        let span = if hi > lo { hi - lo } else { 1.0 };
        for &(i, j, c) in &pairs {
            let c = if hi > lo { (c - lo) / span } else { 1.0 };
            let a = f0.keypoints[i];
            let b = f1.keypoints[j];
            let p0 = (a[0].round() as i32, a[1].round() as i32);
            let p1 = (
                (b[0] + img0.width as f32).round() as i32,
                b[1].round() as i32,
            );
            root.draw(&PathElement::new(
                vec![p0, p1],
                confidence_color(c).stroke_width(1),
            ))
            .map_err(err)?;
        }
        for k in &f0.keypoints {
            root.draw(&Circle::new((k[0] as i32, k[1] as i32), 1, WHITE.filled()))
                .map_err(err)?;
        }
        for k in &f1.keypoints {
            let p = ((k[0] + img0.width as f32) as i32, k[1] as i32);
            root.draw(&Circle::new(p, 1, WHITE.filled())).map_err(err)?;
        }
        let text = format!(
            "{} / {} keypoints, {} matches",
            f0.len(),
            f1.len(),
            pairs.len()
        );
        let size = (h as f64 / 25.0).clamp(12.0, 40.0);
        root.draw(&Rectangle::new(
            [(0, 0), (w as i32, (size * 1.5) as i32)],
            BLACK.mix(0.6).filled(),
        ))
        .map_err(err)?;
        root.draw(&Text::new(
            text,
            (8, (size * 0.2) as i32),
            ("sans-serif", size).into_font().color(&WHITE),
        ))
        .map_err(err)?;
        root.present().map_err(err)?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).ok_or_else(|| err("buffer size"))?;
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(err)?;
    crate::io::write_atomic(path, &crate::io::mark_png(png))
}
