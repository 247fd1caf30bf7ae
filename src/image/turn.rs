//! In-plane turns of an image: the pixel map of a turn and quarter turns of pixel planes.
//!
//! Pixel (0, 0) is the centre of the top-left pixel, x right, y down. A turn by `a` degrees is
//! counter-clockwise as the picture is shown: `p' = R (p - c) + c'` with
//! `R = [[cos a, sin a], [-sin a, cos a]]`, `c` and `c'` the centres `((w - 1) / 2, (h - 1) / 2)`
//! of the image and of the turned image. The turned image of a quarter turn is the image's
//! pixels permuted (numpy's `rot90` with `k` quarter turns); of any other angle, the bounding
//! box of the turned picture. `scripts/turned_pairs.py` turns images by the same map.

use super::{GrayImage, RgbImage};

/// A turn of an image of `size` (width, height) pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Turn {
    /// Degrees, counter-clockwise on screen, in [0, 360).
    pub degrees: f64,
    /// The upright image's (width, height).
    pub size: (u32, u32),
}

impl Turn {
    /// The turn by `degrees` (any value; taken modulo 360) of an image of `size`.
    pub fn new(degrees: f64, size: (u32, u32)) -> Self {
        Self {
            degrees: degrees.rem_euclid(360.0),
            size,
        }
    }

    /// The number of quarter turns (0..4) when the angle is a multiple of 90 degrees.
    pub fn quarters(&self) -> Option<u8> {
        let k = self.degrees / 90.0;
        ((k - k.round()).abs() < 1e-9).then(|| (k.round() as i64).rem_euclid(4) as u8)
    }

    fn cos_sin(&self) -> (f64, f64) {
        match self.quarters() {
            Some(0) => (1.0, 0.0),
            Some(1) => (0.0, 1.0),
            Some(2) => (-1.0, 0.0),
            Some(3) => (0.0, -1.0),
            _ => {
                let a = self.degrees.to_radians();
                (a.cos(), a.sin())
            }
        }
    }

    /// The turned image's (width, height).
    pub fn turned_size(&self) -> (u32, u32) {
        let (w, h) = self.size;
        match self.quarters() {
            Some(q) if q % 2 == 1 => (h, w),
            Some(_) => (w, h),
            None => {
                let (c, s) = self.cos_sin();
                let (w, h) = (w as f64, h as f64);
                let side = |v: f64| (v - 1e-9).ceil().max(1.0) as u32;
                (
                    side(w * c.abs() + h * s.abs()),
                    side(w * s.abs() + h * c.abs()),
                )
            }
        }
    }

    fn centres(&self) -> ([f64; 2], [f64; 2]) {
        let (w, h) = self.size;
        let (tw, th) = self.turned_size();
        let c = |w: u32, h: u32| [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0];
        (c(w, h), c(tw, th))
    }

    /// A point of the upright image in the turned image's pixels.
    pub fn forward(&self, p: [f32; 2]) -> [f32; 2] {
        let (c, s) = self.cos_sin();
        let ([cx, cy], [tx, ty]) = self.centres();
        let (dx, dy) = (p[0] as f64 - cx, p[1] as f64 - cy);
        [
            (c * dx + s * dy + tx) as f32,
            (-s * dx + c * dy + ty) as f32,
        ]
    }

    /// A point of the turned image in the upright image's pixels.
    pub fn inverse(&self, p: [f32; 2]) -> [f32; 2] {
        let (c, s) = self.cos_sin();
        let ([cx, cy], [tx, ty]) = self.centres();
        let (dx, dy) = (p[0] as f64 - tx, p[1] as f64 - ty);
        [(c * dx - s * dy + cx) as f32, (s * dx + c * dy + cy) as f32]
    }
}

/// The source pixel (x, y) of the turned plane's pixel (tx, ty), for `q` quarter turns of a
/// `w x h` plane.
fn quarter_source(q: u8, w: usize, h: usize, tx: usize, ty: usize) -> (usize, usize) {
    match q % 4 {
        0 => (tx, ty),
        1 => (w - 1 - ty, tx),
        2 => (w - 1 - tx, h - 1 - ty),
        _ => (ty, h - 1 - tx),
    }
}

/// `planes` planes of `w x h` values, turned by `q` quarter turns.
fn turn_planes(data: &[f32], planes: usize, w: usize, h: usize, q: u8) -> Vec<f32> {
    let (tw, th) = if q % 2 == 1 { (h, w) } else { (w, h) };
    let mut out = vec![0f32; data.len()];
    for p in 0..planes {
        let (src, dst) = (&data[p * w * h..], &mut out[p * w * h..(p + 1) * w * h]);
        for ty in 0..th {
            for tx in 0..tw {
                let (x, y) = quarter_source(q, w, h, tx, ty);
                dst[ty * tw + tx] = src[y * w + x];
            }
        }
    }
    out
}

/// A `w x h` image of `planes` planes turned by `q` quarter turns: (width, height, values).
fn quarter_turned(w: u32, h: u32, data: &[f32], planes: usize, q: u8) -> (u32, u32, Vec<f32>) {
    let out = turn_planes(data, planes, w as usize, h as usize, q);
    if q % 2 == 1 { (h, w, out) } else { (w, h, out) }
}

impl RgbImage {
    /// The image turned by `q` quarter turns counter-clockwise (its pixels permuted).
    pub fn quarter_turned(&self, q: u8) -> RgbImage {
        let (width, height, data) = quarter_turned(self.width, self.height, &self.data, 3, q);
        RgbImage {
            width,
            height,
            data,
        }
    }
}

impl GrayImage {
    /// The image turned by `q` quarter turns counter-clockwise (its pixels permuted).
    pub fn quarter_turned(&self, q: u8) -> GrayImage {
        let (width, height, data) = quarter_turned(self.width, self.height, &self.data, 1, q);
        GrayImage {
            width,
            height,
            data,
        }
    }
}

impl RgbImage {
    /// The image turned by `turn` (made for this image's size) onto the turned image's
    /// bounding box: bilinear, 0 outside the picture. A quarter turn permutes the pixels
    /// instead ([`RgbImage::quarter_turned`]).
    pub fn turned(&self, turn: &Turn) -> RgbImage {
        if let Some(q) = turn.quarters() {
            return self.quarter_turned(q);
        }
        let (w, h) = (self.width as usize, self.height as usize);
        let (tw, th) = turn.turned_size();
        let (tw, th) = (tw as usize, th as usize);
        let plane = w * h;
        let mut data = vec![0f32; 3 * tw * th];
        for ty in 0..th {
            for tx in 0..tw {
                let [x, y] = turn.inverse([tx as f32, ty as f32]);
                if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32) {
                    continue;
                }
                let (x0, y0) = ((x as usize).min(w - 1), (y as usize).min(h - 1));
                let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                let (fx, fy) = (x - x0 as f32, y - y0 as f32);
                for c in 0..3 {
                    let p = &self.data[c * plane..(c + 1) * plane];
                    let top = p[y0 * w + x0] * (1.0 - fx) + p[y0 * w + x1] * fx;
                    let bottom = p[y1 * w + x0] * (1.0 - fx) + p[y1 * w + x1] * fx;
                    data[c * tw * th + ty * tw + tx] = top * (1.0 - fy) + bottom * fy;
                }
            }
        }
        RgbImage {
            width: tw as u32,
            height: th as u32,
            data,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_quarter_turn_moves_each_pixel_where_the_map_says() {
        let (w, h) = (5u32, 3u32);
        let img = GrayImage {
            width: w,
            height: h,
            data: (0..w * h).map(|v| v as f32).collect(),
        };
        for q in 0..4u8 {
            let t = Turn::new(90.0 * q as f64, (w, h));
            let turned = img.quarter_turned(q);
            assert_eq!((turned.width, turned.height), t.turned_size());
            for y in 0..h {
                for x in 0..w {
                    let [tx, ty] = t.forward([x as f32, y as f32]);
                    let (tx, ty) = (tx.round() as u32, ty.round() as u32);
                    assert_eq!(
                        turned.data[(ty * turned.width + tx) as usize],
                        img.data[(y * w + x) as usize],
                        "q {q}, pixel ({x}, {y})"
                    );
                }
            }
        }
        // One quarter turn counter-clockwise: the top-right pixel goes to the top-left.
        let t = Turn::new(90.0, (w, h));
        assert_eq!(t.forward([4.0, 0.0]), [0.0, 0.0]);
    }

    #[test]
    fn a_turn_by_any_angle_samples_the_picture_where_the_map_says() {
        let (w, h) = (40u32, 30u32);
        let plane: Vec<f32> = (0..w * h)
            .map(|i| ((i % w) * 3 + (i / w) * 7) as f32)
            .collect();
        let img = RgbImage {
            width: w,
            height: h,
            data: [plane.clone(), plane.clone(), plane].concat(),
        };
        let t = Turn::new(30.0, (w, h));
        let turned = img.turned(&t);
        assert_eq!((turned.width, turned.height), t.turned_size());
        // The values are linear in x and y, so bilinear sampling is exact inside.
        let [x, y] = t.forward([12.0, 9.0]);
        let (tx, ty) = (x.round() as usize, y.round() as usize);
        let [sx, sy] = t.inverse([tx as f32, ty as f32]);
        let v = turned.data[ty * turned.width as usize + tx];
        assert!((v - (3.0 * sx + 7.0 * sy)).abs() < 1e-3, "{v}");
        // Outside the picture: 0 (the bounding box's corners).
        assert_eq!(turned.data[0], 0.0);
    }

    #[test]
    fn forward_and_inverse_undo_each_other_at_any_angle() {
        for deg in [0.0, 33.0, 90.0, 145.5, 180.0, 270.0, -30.0, 400.0] {
            let t = Turn::new(deg, (640, 480));
            for p in [[0.0f32, 0.0], [639.0, 479.0], [123.4, 300.2]] {
                let back = t.inverse(t.forward(p));
                assert!((back[0] - p[0]).abs() < 1e-3 && (back[1] - p[1]).abs() < 1e-3);
                // The turned point lies in the turned image.
                let [x, y] = t.forward(p);
                let (tw, th) = t.turned_size();
                assert!(x > -0.51 && y > -0.51 && x < tw as f32 - 0.49 && y < th as f32 - 0.49);
            }
        }
        let t = Turn::new(45.0, (100, 100));
        assert_eq!(t.turned_size(), (142, 142));
        // Lengths are kept: a turn is rigid.
        let (a, b) = (t.forward([10.0, 20.0]), t.forward([40.0, 60.0]));
        assert!(((a[0] - b[0]).hypot(a[1] - b[1]) - 50.0).abs() < 1e-3);
    }
}
