//! Synthetic training pairs from single photos: a random homography (seeded), the warped second
//! view, crops of a fixed size, and independent photometric changes of each view.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::geometry::{self, Mat3, apply_h, invert, mat_mul};
use crate::image::GrayImage;

/// Ranges of the random homography.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HomographyRanges {
    /// In-plane rotation, degrees (uniform in +-).
    pub max_rotation_deg: f64,
    /// Scale range.
    pub scale: (f64, f64),
    /// Perspective: corner displacement as a fraction of the crop size (uniform in +-).
    pub perspective: f64,
    /// Translation as a fraction of the crop size (uniform in +-).
    pub translation: f64,
    /// Draws whose second view overlaps the first by less than this fraction are rejected.
    pub min_overlap: f64,
}

impl Default for HomographyRanges {
    fn default() -> Self {
        Self {
            max_rotation_deg: 45.0,
            scale: (0.6, 1.5),
            perspective: 0.15,
            translation: 0.15,
            min_overlap: 0.5,
        }
    }
}

/// Homography from four point correspondences (exact).
fn four_point(src: &[[f64; 2]; 4], dst: &[[f64; 2]; 4]) -> Option<Mat3> {
    geometry::homography_dlt(src, dst)
}

/// A random homography mapping view-0 pixels of a `w x h` crop to view-1 pixels: rotation and
/// scale about the center, translation, then a perspective distortion of the corners.
pub fn random_homography(rng: &mut impl Rng, w: u32, h: u32, r: &HomographyRanges) -> Mat3 {
    let (w, h) = (w as f64, h as f64);
    let (cx, cy) = (w / 2.0, h / 2.0);
    let a = rng
        .gen_range(-r.max_rotation_deg..=r.max_rotation_deg)
        .to_radians();
    // Log-uniform scale.
    let s = rng.gen_range(r.scale.0.ln()..=r.scale.1.ln()).exp();
    let tx = rng.gen_range(-r.translation..=r.translation) * w;
    let ty = rng.gen_range(-r.translation..=r.translation) * h;
    let similarity = [
        [
            s * a.cos(),
            -s * a.sin(),
            cx + tx - s * (a.cos() * cx - a.sin() * cy),
        ],
        [
            s * a.sin(),
            s * a.cos(),
            cy + ty - s * (a.sin() * cx + a.cos() * cy),
        ],
        [0.0, 0.0, 1.0],
    ];
    let corners = [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]];
    let mut moved = corners;
    for c in &mut moved {
        c[0] += rng.gen_range(-r.perspective..=r.perspective) * w;
        c[1] += rng.gen_range(-r.perspective..=r.perspective) * h;
    }
    let persp = four_point(&corners, &moved).unwrap_or(similarity);
    mat_mul(&similarity, &persp)
}

/// Fraction of view-1 pixels (on a grid) whose preimage under `h` falls inside view 0.
pub fn overlap(h: &Mat3, w: u32, hh: u32) -> f64 {
    let Some(hi) = invert(h) else { return 0.0 };
    let mut inside = 0;
    let n = 20;
    for i in 0..n {
        for j in 0..n {
            let p = [
                (i as f64 + 0.5) / n as f64 * w as f64,
                (j as f64 + 0.5) / n as f64 * hh as f64,
            ];
            let q = apply_h(&hi, p);
            inside += (q[0] >= 0.0 && q[1] >= 0.0 && q[0] < w as f64 && q[1] < hh as f64) as usize;
        }
    }
    inside as f64 / (n * n) as f64
}

/// Bilinear sample of `img` at (x, y); None outside.
fn sample(img: &GrayImage, x: f64, y: f64) -> Option<f32> {
    if x < 0.0 || y < 0.0 || x > (img.width - 1) as f64 || y > (img.height - 1) as f64 {
        return None;
    }
    let (x0, y0) = (x.floor() as u32, y.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(img.width - 1), (y0 + 1).min(img.height - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let p = |xx: u32, yy: u32| img.data[(yy * img.width + xx) as usize];
    Some(
        (1.0 - fy) * ((1.0 - fx) * p(x0, y0) + fx * p(x1, y0))
            + fy * ((1.0 - fx) * p(x0, y1) + fx * p(x1, y1)),
    )
}

/// The view of `photo` seen through `to_photo` (view pixel -> photo pixel), `w x h`, black
/// outside the photo.
pub fn render(photo: &GrayImage, to_photo: &Mat3, w: u32, h: u32) -> GrayImage {
    let mut data = vec![0f32; (w * h) as usize];
    for y in 0..h {
        for x in 0..w {
            let q = apply_h(to_photo, [x as f64, y as f64]);
            if let Some(v) = sample(photo, q[0], q[1]) {
                data[(y * w + x) as usize] = v;
            }
        }
    }
    GrayImage {
        width: w,
        height: h,
        data,
    }
}

/// Photometric changes: brightness, contrast, gamma, Gaussian noise, box blur, JPEG.
pub fn photometric(img: &mut GrayImage, rng: &mut impl Rng) {
    let brightness = rng.gen_range(-30.0..30.0f32);
    let contrast = rng.gen_range(0.7..1.3f32);
    let gamma = rng.gen_range(0.7..1.4f32);
    for v in &mut img.data {
        let x = ((*v - 128.0) * contrast + 128.0 + brightness).clamp(0.0, 255.0);
        *v = 255.0 * (x / 255.0).powf(gamma);
    }
    if rng.gen_bool(0.5) {
        let sigma = rng.gen_range(1.0..6.0f32);
        let normal = Normal::new(0.0f32, sigma).expect("valid sigma");
        for v in &mut img.data {
            *v = (*v + normal.sample(rng)).clamp(0.0, 255.0);
        }
    }
    if rng.gen_bool(0.3) {
        box_blur3(img);
    }
    if rng.gen_bool(0.5) {
        let quality = rng.gen_range(30..95u8);
        jpeg_round_trip(img, quality);
    }
}

fn box_blur3(img: &mut GrayImage) {
    let (w, h) = (img.width as i64, img.height as i64);
    let src = img.data.clone();
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            let mut n = 0.0;
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (xx, yy) = (x + dx, y + dy);
                    if xx >= 0 && yy >= 0 && xx < w && yy < h {
                        s += src[(yy * w + xx) as usize];
                        n += 1.0;
                    }
                }
            }
            img.data[(y * w + x) as usize] = s / n;
        }
    }
}

fn jpeg_round_trip(img: &mut GrayImage, quality: u8) {
    let bytes: Vec<u8> = img
        .data
        .iter()
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
        .collect();
    let mut out = Vec::new();
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality);
    if image::ImageEncoder::write_image(
        enc,
        &bytes,
        img.width,
        img.height,
        image::ExtendedColorType::L8,
    )
    .is_err()
    {
        return;
    }
    if let Ok(dec) = image::load_from_memory(&out) {
        img.data = dec
            .to_luma8()
            .into_raw()
            .into_iter()
            .map(f32::from)
            .collect();
    }
}

/// A synthetic pair: two views and the homography from view-0 to view-1 pixels.
#[derive(Debug, Clone)]
pub struct SyntheticPair {
    pub view0: GrayImage,
    pub view1: GrayImage,
    pub h: Mat3,
}

/// Makes a pair from `photo` with crops of `w x h`: view 0 is a random crop (the photo is first
/// scaled so that it covers the crop), view 1 the photo seen through a random homography of
/// view 0's frame, drawn again until the overlap is at least `ranges.min_overlap` (at most 50
/// draws). Deterministic in `seed`.
pub fn make_pair(
    photo: &GrayImage,
    w: u32,
    h: u32,
    ranges: &HomographyRanges,
    seed: u64,
) -> SyntheticPair {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // View 0: scale the photo to cover w x h (at least), random offset.
    let s = (w as f64 / photo.width as f64)
        .max(h as f64 / photo.height as f64)
        .max(0.5);
    let span_x = (photo.width as f64 * s - w as f64).max(0.0);
    let span_y = (photo.height as f64 * s - h as f64).max(0.0);
    let (ox, oy) = (rng.gen_range(0.0..=span_x), rng.gen_range(0.0..=span_y));
    // view-0 pixel -> photo pixel
    let v0_to_photo = [
        [1.0 / s, 0.0, ox / s],
        [0.0, 1.0 / s, oy / s],
        [0.0, 0.0, 1.0],
    ];
    let mut hm = random_homography(&mut rng, w, h, ranges);
    for _ in 0..50 {
        if overlap(&hm, w, h) >= ranges.min_overlap {
            break;
        }
        hm = random_homography(&mut rng, w, h, ranges);
    }
    let hi = invert(&hm).expect("a drawn homography is invertible");
    let mut view0 = render(photo, &v0_to_photo, w, h);
    let mut view1 = render(photo, &mat_mul(&v0_to_photo, &hi), w, h);
    photometric(&mut view0, &mut rng);
    photometric(&mut view1, &mut rng);
    SyntheticPair {
        view0,
        view1,
        h: hm,
    }
}
