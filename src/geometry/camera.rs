//! Cameras as COLMAP names them (`src/colmap/sensor/models.h`): a model, the image size and
//! the model's parameters, in COLMAP's pixel convention (the top-left pixel's centre at
//! (0.5, 0.5)).
//!
//! Every model COLMAP writes is known by its id, name and parameter count, so that any sparse
//! model can be read and written back; projection and undistortion (what the absolute pose
//! needs) exist for the five models of perspective cameras: SIMPLE_PINHOLE, PINHOLE,
//! SIMPLE_RADIAL, RADIAL and OPENCV. The distortion of normalized coordinates `(u, v)`, with
//! `r2 = u^2 + v^2`, is COLMAP's:
//!
//! - SIMPLE_RADIAL `f, cx, cy, k`: `(u, v) (1 + k r2)`;
//! - RADIAL `f, cx, cy, k1, k2`: `(u, v) (1 + k1 r2 + k2 r2^2)`;
//! - OPENCV `fx, fy, cx, cy, k1, k2, p1, p2`: the radial factor `1 + k1 r2 + k2 r2^2`, plus the
//!   tangential `2 p1 u v + p2 (r2 + 2 u^2)` and `p1 (r2 + 2 v^2) + 2 p2 u v`.
//!
//! Undistortion inverts the distortion by Newton's method, as COLMAP's `IterativeUndistortion`
//! (at most 100 steps, stopping below 1e-10 in normalized coordinates).

use crate::error::{Error, Result};

/// COLMAP's camera models: id, name, parameter count, in COLMAP's order.
const MODELS: [(u32, &str, usize); 12] = [
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
];

/// A COLMAP camera model, by its id (`0..=11`, see [`CameraModel::name`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CameraModel(u32);

impl CameraModel {
    pub const SIMPLE_PINHOLE: Self = Self(0);
    pub const PINHOLE: Self = Self(1);
    pub const SIMPLE_RADIAL: Self = Self(2);
    pub const RADIAL: Self = Self(3);
    pub const OPENCV: Self = Self(4);

    /// The model of COLMAP id `id`.
    pub fn from_id(id: u32) -> Result<Self> {
        MODELS
            .iter()
            .find(|m| m.0 == id)
            .map(|m| Self(m.0))
            .ok_or_else(|| Error::InvalidInput(format!("unknown COLMAP camera model id {id}")))
    }

    /// The model COLMAP names `name` (e.g. `SIMPLE_RADIAL`).
    pub fn from_name(name: &str) -> Result<Self> {
        MODELS
            .iter()
            .find(|m| m.1 == name)
            .map(|m| Self(m.0))
            .ok_or_else(|| {
                let known: Vec<&str> = MODELS.iter().map(|m| m.1).collect();
                Error::InvalidInput(format!(
                    "unknown COLMAP camera model {name:?} (known: {})",
                    known.join(", ")
                ))
            })
    }

    pub fn id(self) -> u32 {
        self.0
    }

    pub fn name(self) -> &'static str {
        MODELS[self.0 as usize].1
    }

    /// How many parameters the model has.
    pub fn num_params(self) -> usize {
        MODELS[self.0 as usize].2
    }

    /// Whether [`Camera::project`] and [`Camera::undistort`] support the model.
    pub fn is_perspective(self) -> bool {
        self.0 <= 4
    }
}

impl std::fmt::Display for CameraModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A camera: its model, image size in pixels and parameters (COLMAP's order).
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub model: CameraModel,
    pub width: u64,
    pub height: u64,
    pub params: Vec<f64>,
}

impl Camera {
    /// A camera, checked: the model's parameter count, finite parameters, positive focal
    /// lengths for the perspective models.
    pub fn new(model: CameraModel, width: u64, height: u64, params: Vec<f64>) -> Result<Self> {
        let c = Self {
            model,
            width,
            height,
            params,
        };
        c.check()?;
        Ok(c)
    }

    /// The checks of [`Camera::new`].
    pub fn check(&self) -> Result<()> {
        let m = self.model;
        if self.params.len() != m.num_params() {
            return Err(Error::InvalidInput(format!(
                "a {m} camera has {} parameters, not {}",
                m.num_params(),
                self.params.len()
            )));
        }
        if let Some(v) = self.params.iter().find(|v| !v.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "{m} camera parameter {v} is not finite"
            )));
        }
        if m.is_perspective() {
            let (fx, fy) = self.focals();
            if !(fx > 0.0 && fy > 0.0) {
                return Err(Error::InvalidInput(format!(
                    "{m} camera focal length {fx}, {fy} is not positive"
                )));
            }
        }
        Ok(())
    }

    /// The focal lengths `(fx, fy)` in pixels (both the one focal length of the SIMPLE_ and
    /// RADIAL models). Meaningful for the perspective models only.
    pub fn focals(&self) -> (f64, f64) {
        let p = &self.params;
        match self.model {
            CameraModel::PINHOLE | CameraModel::OPENCV => (p[0], p[1]),
            _ => (p[0], p[0]),
        }
    }

    /// The principal point in pixels (perspective models).
    pub fn principal_point(&self) -> (f64, f64) {
        let p = &self.params;
        match self.model {
            CameraModel::PINHOLE | CameraModel::OPENCV => (p[2], p[3]),
            _ => (p[1], p[2]),
        }
    }

    /// The intrinsic matrix without distortion (perspective models).
    pub fn k(&self) -> super::Mat3 {
        let ((fx, fy), (cx, cy)) = (self.focals(), self.principal_point());
        [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    }

    /// This camera at another resolution of its images, as COLMAP's `Camera::Rescale` makes
    /// it: focal lengths and principal point scaled (one focal length by the mean of the two
    /// factors), distortion kept. None for a model that is not perspective, or unless
    /// `width` x `height` keeps this camera's aspect ratio (to within the rounding of a pixel).
    pub fn rescaled(&self, width: u64, height: u64) -> Option<Camera> {
        if !self.model.is_perspective() || [self.width, self.height, width, height].contains(&0) {
            return None;
        }
        let (sx, sy) = (
            width as f64 / self.width as f64,
            height as f64 / self.height as f64,
        );
        // Rounding a scaled size moves each factor by at most half a pixel over its side.
        let slack = 1.0 / width.min(height) as f64 + 1.0 / self.width.min(self.height) as f64;
        if (sx / sy - 1.0).abs() > slack {
            return None;
        }
        let mut params = self.params.clone();
        match self.model {
            CameraModel::PINHOLE | CameraModel::OPENCV => {
                params[0] *= sx;
                params[1] *= sy;
                params[2] *= sx;
                params[3] *= sy;
            }
            _ => {
                params[0] *= (sx + sy) / 2.0;
                params[1] *= sx;
                params[2] *= sy;
            }
        }
        Some(Camera {
            model: self.model,
            width,
            height,
            params,
        })
    }

    /// An error unless the pose solver can use this camera.
    pub fn require_perspective(&self) -> Result<()> {
        self.check()?;
        if self.model.is_perspective() {
            Ok(())
        } else {
            Err(Error::InvalidInput(format!(
                "camera model {} is not supported for pose estimation (supported: \
                 SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV)",
                self.model
            )))
        }
    }

    /// The distortion of normalized coordinates: the distorted `(u, v)`.
    fn distort(&self, u: f64, v: f64) -> (f64, f64) {
        let p = &self.params;
        let r2 = u * u + v * v;
        match self.model {
            CameraModel::SIMPLE_RADIAL => {
                let s = 1.0 + p[3] * r2;
                (u * s, v * s)
            }
            CameraModel::RADIAL => {
                let s = 1.0 + p[3] * r2 + p[4] * r2 * r2;
                (u * s, v * s)
            }
            CameraModel::OPENCV => {
                let (k1, k2, p1, p2) = (p[4], p[5], p[6], p[7]);
                let s = 1.0 + k1 * r2 + k2 * r2 * r2;
                let uv = u * v;
                (
                    u * s + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u * u),
                    v * s + p1 * (r2 + 2.0 * v * v) + 2.0 * p2 * uv,
                )
            }
            _ => (u, v),
        }
    }

    fn has_distortion(&self) -> bool {
        matches!(
            self.model,
            CameraModel::SIMPLE_RADIAL | CameraModel::RADIAL | CameraModel::OPENCV
        )
    }

    /// The pixel of a point in camera coordinates; None behind the camera (or on its plane)
    /// or for a model that is not perspective.
    pub fn project(&self, x: [f64; 3]) -> Option<[f64; 2]> {
        if x[2].is_nan() || x[2] <= 0.0 || !self.model.is_perspective() {
            return None;
        }
        let (u, v) = self.distort(x[0] / x[2], x[1] / x[2]);
        let ((fx, fy), (cx, cy)) = (self.focals(), self.principal_point());
        let q = [fx * u + cx, fy * v + cy];
        q.iter().all(|c| c.is_finite()).then_some(q)
    }

    /// The normalized, undistorted coordinates `(x / z, y / z)` of the ray through a pixel;
    /// None for a model that is not perspective or where Newton's method does not converge.
    pub fn undistort(&self, pixel: [f64; 2]) -> Option<[f64; 2]> {
        if !self.model.is_perspective() {
            return None;
        }
        let ((fx, fy), (cx, cy)) = (self.focals(), self.principal_point());
        let d = [(pixel[0] - cx) / fx, (pixel[1] - cy) / fy];
        if !d.iter().all(|c| c.is_finite()) {
            return None;
        }
        if !self.has_distortion() {
            return Some(d);
        }
        // Newton on distort(x) = d, with a central-difference Jacobian.
        let mut x = d;
        for _ in 0..100 {
            let (gu, gv) = self.distort(x[0], x[1]);
            let r = [gu - d[0], gv - d[1]];
            if r[0].abs() < 1e-10 && r[1].abs() < 1e-10 {
                return Some(x);
            }
            let h = 1e-7 * (1.0 + x[0].abs().max(x[1].abs()));
            let (au, av) = self.distort(x[0] + h, x[1]);
            let (bu, bv) = self.distort(x[0] - h, x[1]);
            let (cu, cv) = self.distort(x[0], x[1] + h);
            let (eu, ev) = self.distort(x[0], x[1] - h);
            let j = [
                [(au - bu) / (2.0 * h), (cu - eu) / (2.0 * h)],
                [(av - bv) / (2.0 * h), (cv - ev) / (2.0 * h)],
            ];
            let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
            if !det.is_finite() || det.abs() <= 1e-15 {
                return None;
            }
            x[0] -= (j[1][1] * r[0] - j[0][1] * r[1]) / det;
            x[1] -= (-j[1][0] * r[0] + j[0][0] * r[1]) / det;
            if !x.iter().all(|c| c.is_finite()) {
                return None;
            }
        }
        let (gu, gv) = self.distort(x[0], x[1]);
        ((gu - d[0]).abs() < 1e-6 && (gv - d[1]).abs() < 1e-6).then_some(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rescaled_camera_projects_to_the_scaled_pixels() {
        for c in cameras() {
            let (w, h) = (c.width / 2, c.height / 2);
            let r = c.rescaled(w, h).unwrap();
            assert_eq!((r.width, r.height), (w, h));
            for x in [[0.1, -0.2, 1.0], [-0.3, 0.25, 2.0], [0.0, 0.0, 3.0]] {
                let (p, q) = (c.project(x).unwrap(), r.project(x).unwrap());
                assert!((q[0] - p[0] / 2.0).abs() < 1e-9 && (q[1] - p[1] / 2.0).abs() < 1e-9);
            }
            // Rounded sizes of a third are a scaled copy; another aspect ratio is not.
            let (w3, h3) = (
                (c.width as f64 / 3.0).round() as u64,
                (c.height as f64 / 3.0).round() as u64,
            );
            assert!(c.rescaled(w3, h3).is_some());
            assert!(c.rescaled(c.width, c.width).is_none());
            assert!(c.rescaled(c.height, c.width).is_none());
        }
    }

    fn cameras() -> Vec<Camera> {
        vec![
            Camera::new(
                CameraModel::SIMPLE_PINHOLE,
                640,
                480,
                vec![500.0, 320.0, 240.0],
            )
            .unwrap(),
            Camera::new(
                CameraModel::PINHOLE,
                640,
                480,
                vec![500.0, 520.0, 321.0, 239.0],
            )
            .unwrap(),
            Camera::new(
                CameraModel::SIMPLE_RADIAL,
                640,
                480,
                vec![500.0, 320.0, 240.0, -0.1],
            )
            .unwrap(),
            Camera::new(
                CameraModel::RADIAL,
                640,
                480,
                vec![500.0, 320.0, 240.0, 0.05, -0.02],
            )
            .unwrap(),
            Camera::new(
                CameraModel::OPENCV,
                640,
                480,
                vec![500.0, 510.0, 320.0, 240.0, -0.2, 0.05, 0.001, -0.002],
            )
            .unwrap(),
        ]
    }

    #[test]
    fn undistort_inverts_project() {
        for cam in cameras() {
            for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4), (0.6, 0.45)] {
                let q = cam.project([x * 2.0, y * 2.0, 2.0]).unwrap();
                let n = cam.undistort(q).unwrap();
                assert!(
                    (n[0] - x).abs() < 1e-9 && (n[1] - y).abs() < 1e-9,
                    "{cam:?} {n:?}"
                );
            }
        }
    }

    #[test]
    fn distortion_moves_pixels_as_colmap_defines_it() {
        // SIMPLE_RADIAL with k = -0.1: (0.5, 0) -> 0.5 (1 - 0.025) = 0.4875 -> 500 * 0.4875 + 320.
        let cam = &cameras()[2];
        let q = cam.project([0.5, 0.0, 1.0]).unwrap();
        assert!((q[0] - 563.75).abs() < 1e-9 && (q[1] - 240.0).abs() < 1e-12);
        // OPENCV's tangential terms: at (0.1, 0.2), du = 2 p1 u v + p2 (r2 + 2 u^2).
        let cam = &cameras()[4];
        let (u, v) = (0.1, 0.2);
        let r2: f64 = 0.05;
        let s = 1.0 - 0.2 * r2 + 0.05 * r2 * r2;
        let du = u * s + 2.0 * 0.001 * u * v - 0.002 * (r2 + 2.0 * u * u);
        let q = cam.project([u, v, 1.0]).unwrap();
        assert!((q[0] - (500.0 * du + 320.0)).abs() < 1e-9);
    }

    #[test]
    fn bad_cameras_are_refused() {
        assert!(Camera::new(CameraModel::PINHOLE, 1, 1, vec![1.0, 2.0, 3.0]).is_err());
        assert!(Camera::new(CameraModel::SIMPLE_PINHOLE, 1, 1, vec![0.0, 2.0, 3.0]).is_err());
        assert!(Camera::new(CameraModel::SIMPLE_PINHOLE, 1, 1, vec![f64::NAN, 2.0, 3.0]).is_err());
        let fisheye = CameraModel::from_name("OPENCV_FISHEYE").unwrap();
        let cam = Camera::new(fisheye, 10, 10, vec![1.0; 8]).unwrap();
        let e = cam.require_perspective().unwrap_err().to_string();
        assert!(
            e.contains("OPENCV_FISHEYE") && e.contains("not supported"),
            "{e}"
        );
        assert!(CameraModel::from_id(12).is_err());
        assert!(CameraModel::from_name("PINHOLEX").is_err());
        assert_eq!(CameraModel::from_id(4).unwrap().name(), "OPENCV");
        // Behind the camera: no pixel.
        assert!(cameras()[0].project([0.0, 0.0, -1.0]).is_none());
    }
}
