//! COLMAP sparse models: `cameras`, `images` and `points3D`, in COLMAP's binary (`.bin`) and
//! text (`.txt`) formats (`src/colmap/scene/reconstruction_io.cc`), read and written.
//!
//! Poses are COLMAP's: `cam_from_world`, a unit quaternion `(qw, qx, qy, qz)` and a
//! translation, `x_cam = R X + t`; 2-D points in COLMAP's pixel convention (the top-left
//! pixel's centre at (0.5, 0.5)); a 2-D point without a 3-D point has none (`-1` in the text
//! files, `u64::MAX` in the binary ones). Newer COLMAP's `rigs` and `frames` files are not read
//! (a model of single cameras needs neither) and not written.
//!
//! Reading checks what a model must hold together: every image's camera exists, every 2-D
//! point's 3-D point exists, every track element names an existing image and one of its 2-D
//! points; counts in binary headers are checked against the file's size before anything is
//! allocated. Writing is atomic per file (a temporary file renamed into place).

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{Error, Result};
use crate::geometry::{Camera, CameraModel, Mat3, Pose, quaternion_to_rotation};

/// A 2-D point of an image and its 3-D point, if it has one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point2D {
    pub xy: [f64; 2],
    pub point3d_id: Option<u64>,
}

/// A registered image: its pose (`cam_from_world`), camera, file name and 2-D points.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// `(qw, qx, qy, qz)`.
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
    pub points2d: Vec<Point2D>,
}

impl Image {
    pub fn rotation(&self) -> Mat3 {
        quaternion_to_rotation(self.qvec)
    }

    /// The pose `x_cam = R X + t`.
    pub fn pose(&self) -> Pose {
        Pose {
            r: self.rotation(),
            t: self.tvec,
        }
    }
}

/// A 3-D point, its colour, reprojection error and track `(image_id, point2D_idx)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub error: f64,
    pub track: Vec<(u32, u32)>,
}

/// A sparse model: cameras, images and points by id.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reconstruction {
    pub cameras: BTreeMap<u32, Camera>,
    pub images: BTreeMap<u32, Image>,
    pub points3d: BTreeMap<u64, Point3D>,
}

/// The two file formats of a model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelFormat {
    Binary,
    Text,
}

impl ModelFormat {
    fn ext(self) -> &'static str {
        match self {
            ModelFormat::Binary => "bin",
            ModelFormat::Text => "txt",
        }
    }
}

const FILES: [&str; 3] = ["cameras", "images", "points3D"];
const INVALID: u64 = u64::MAX;

fn bad(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::InvalidInput(format!("COLMAP model file {}: {msg}", path.display()))
}

/// Inserts a record under a new id; an error naming `what` where the id is there already.
fn insert_new<K: Ord + std::fmt::Display + Copy, V>(
    out: &mut BTreeMap<K, V>,
    id: K,
    value: V,
    path: &Path,
    what: &str,
) -> Result<()> {
    if out.insert(id, value).is_some() {
        return Err(bad(path, format!("{what} {id} appears twice")));
    }
    Ok(())
}

impl Reconstruction {
    /// The image of a file name.
    pub fn image_by_name(&self, name: &str) -> Option<(u32, &Image)> {
        self.images
            .iter()
            .find(|(_, im)| im.name == name)
            .map(|(id, im)| (*id, im))
    }

    /// The consistency checks of reading (see the module).
    pub fn check(&self) -> Result<()> {
        for (id, c) in &self.cameras {
            c.check()
                .map_err(|e| Error::InvalidInput(format!("camera {id}: {e}")))?;
        }
        for (id, im) in &self.images {
            if !self.cameras.contains_key(&im.camera_id) {
                return Err(Error::InvalidInput(format!(
                    "image {id} ({}) names camera {}, which the model does not have",
                    im.name, im.camera_id
                )));
            }
            let norm = im.qvec.iter().map(|v| v * v).sum::<f64>().sqrt();
            let finite = im.tvec.iter().all(|v| v.is_finite());
            if !(norm.is_finite() && (norm - 1.0).abs() < 1e-3 && finite) {
                return Err(Error::InvalidInput(format!(
                    "image {id} ({}) has no valid pose (quaternion {:?}, translation {:?})",
                    im.name, im.qvec, im.tvec
                )));
            }
            for (k, p) in im.points2d.iter().enumerate() {
                if let Some(pid) = p.point3d_id
                    && !self.points3d.contains_key(&pid)
                {
                    return Err(Error::InvalidInput(format!(
                        "image {id} ({}) point {k} names 3-D point {pid}, which the model \
                         does not have",
                        im.name
                    )));
                }
            }
        }
        for (pid, p) in &self.points3d {
            if !p.xyz.iter().all(|v| v.is_finite()) {
                return Err(Error::InvalidInput(format!(
                    "3-D point {pid} of points3D has the position (X, Y, Z) = {:?}, which is \
                     not finite: the model is corrupt",
                    p.xyz
                )));
            }
            for &(image, idx) in &p.track {
                let ok = self
                    .images
                    .get(&image)
                    .is_some_and(|im| (idx as usize) < im.points2d.len());
                if !ok {
                    return Err(Error::InvalidInput(format!(
                        "3-D point {pid}'s track names image {image} point {idx}, which the \
                         model does not have"
                    )));
                }
            }
        }
        Ok(())
    }
}

/// Which format a model folder holds: binary where all three `.bin` files are there, else
/// text where all three `.txt` are; else an error naming what is missing.
pub fn detect_format(dir: &Path) -> Result<ModelFormat> {
    if !dir.is_dir() {
        return Err(Error::InvalidInput(format!(
            "COLMAP model {} is not a folder",
            dir.display()
        )));
    }
    for f in [ModelFormat::Binary, ModelFormat::Text] {
        if FILES
            .iter()
            .all(|n| dir.join(format!("{n}.{}", f.ext())).is_file())
        {
            return Ok(f);
        }
    }
    let missing: Vec<String> = [ModelFormat::Binary, ModelFormat::Text]
        .iter()
        .flat_map(|f| {
            FILES
                .iter()
                .map(move |n| format!("{n}.{}", f.ext()))
                .filter(|n| !dir.join(n).is_file())
        })
        .collect();
    Err(Error::InvalidInput(format!(
        "{} is not a COLMAP sparse model: it lacks {} (a model holds cameras, images and \
         points3D, all .bin or all .txt)",
        dir.display(),
        missing.join(", ")
    )))
}

/// Reads the model in `dir` (binary or text, see [`detect_format`]) and checks it.
pub fn read_model(dir: &Path) -> Result<Reconstruction> {
    let format = detect_format(dir)?;
    let path = |n: &str| dir.join(format!("{n}.{}", format.ext()));
    let read = |p: &Path| std::fs::read(p).map_err(|e| Error::io(p, e));
    let rec = match format {
        ModelFormat::Binary => Reconstruction {
            cameras: read_cameras_bin(&path("cameras"), &read(&path("cameras"))?)?,
            images: read_images_bin(&path("images"), &read(&path("images"))?)?,
            points3d: read_points_bin(&path("points3D"), &read(&path("points3D"))?)?,
        },
        ModelFormat::Text => {
            let text = |p: &Path| -> Result<String> {
                String::from_utf8(read(p)?).map_err(|_| bad(p, "is not UTF-8 text"))
            };
            Reconstruction {
                cameras: read_cameras_txt(&path("cameras"), &text(&path("cameras"))?)?,
                images: read_images_txt(&path("images"), &text(&path("images"))?)?,
                points3d: read_points_txt(&path("points3D"), &text(&path("points3D"))?)?,
            }
        }
    };
    rec.check()
        .map_err(|e| Error::InvalidInput(format!("COLMAP model {}: {e}", dir.display())))?;
    Ok(rec)
}

/// Writes the model into `dir` (created if needed) in `format`, each file atomically.
pub fn write_model(rec: &Reconstruction, dir: &Path, format: ModelFormat) -> Result<()> {
    rec.check()?;
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let files: [Vec<u8>; 3] = match format {
        ModelFormat::Binary => [cameras_bin(rec), images_bin(rec), points_bin(rec)],
        ModelFormat::Text => [
            cameras_txt(rec).into_bytes(),
            images_txt(rec).into_bytes(),
            points_txt(rec).into_bytes(),
        ],
    };
    for (name, bytes) in FILES.iter().zip(files) {
        crate::io::write_atomic(&dir.join(format!("{name}.{}", format.ext())), &bytes)?;
    }
    Ok(())
}

// ---------------------------------------------------------------- binary

/// A little-endian reader that never reads past the end.
struct Reader<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let Some(end) = end else {
            return Err(bad(
                self.path,
                format!("ends at byte {} inside a record", self.bytes.len()),
            ));
        };
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().unwrap_or([0; 4]),
        ))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().unwrap_or([0; 8]),
        ))
    }
    fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(
            self.take(8)?.try_into().unwrap_or([0; 8]),
        ))
    }
    fn left(&self) -> usize {
        self.bytes.len() - self.at
    }
    /// A count of records of at least `min_size` bytes each, checked against what is left.
    fn count(&mut self, what: &str, min_size: usize) -> Result<usize> {
        let n = self.u64()?;
        if n > (self.left() / min_size.max(1)) as u64 {
            return Err(bad(
                self.path,
                format!(
                    "claims {n} {what}, more than its {} remaining bytes can hold",
                    self.left()
                ),
            ));
        }
        Ok(n as usize)
    }
    fn end(&self) -> Result<()> {
        if self.left() == 0 {
            Ok(())
        } else {
            Err(bad(
                self.path,
                format!("has {} bytes after its last record", self.left()),
            ))
        }
    }
}

fn read_cameras_bin(path: &Path, bytes: &[u8]) -> Result<BTreeMap<u32, Camera>> {
    let mut r = Reader { path, bytes, at: 0 };
    let n = r.count("cameras", 24)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = r.u32()?;
        let model = CameraModel::from_id(r.u32()?).map_err(|e| bad(path, e))?;
        let (width, height) = (r.u64()?, r.u64()?);
        let params = (0..model.num_params())
            .map(|_| r.f64())
            .collect::<Result<Vec<_>>>()?;
        let camera = Camera {
            model,
            width,
            height,
            params,
        };
        insert_new(&mut out, id, camera, path, "camera")?;
    }
    r.end()?;
    Ok(out)
}

fn read_images_bin(path: &Path, bytes: &[u8]) -> Result<BTreeMap<u32, Image>> {
    let mut r = Reader { path, bytes, at: 0 };
    let n = r.count("images", 64 + 1 + 8)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = r.u32()?;
        let qvec = [r.f64()?, r.f64()?, r.f64()?, r.f64()?];
        let tvec = [r.f64()?, r.f64()?, r.f64()?];
        let camera_id = r.u32()?;
        let mut name = Vec::new();
        loop {
            match r.u8()? {
                0 => break,
                c => name.push(c),
            }
        }
        let name = String::from_utf8(name)
            .map_err(|_| bad(path, format!("image {id}'s name is not UTF-8")))?;
        let k = r.count("2-D points", 24)?;
        let mut points2d = Vec::with_capacity(k);
        for _ in 0..k {
            let xy = [r.f64()?, r.f64()?];
            let p = r.u64()?;
            points2d.push(Point2D {
                xy,
                point3d_id: (p != INVALID).then_some(p),
            });
        }
        let image = Image {
            qvec,
            tvec,
            camera_id,
            name,
            points2d,
        };
        insert_new(&mut out, id, image, path, "image")?;
    }
    r.end()?;
    Ok(out)
}

fn read_points_bin(path: &Path, bytes: &[u8]) -> Result<BTreeMap<u64, Point3D>> {
    let mut r = Reader { path, bytes, at: 0 };
    let n = r.count("3-D points", 8 + 24 + 3 + 8 + 8)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = r.u64()?;
        let xyz = [r.f64()?, r.f64()?, r.f64()?];
        let rgb = [r.u8()?, r.u8()?, r.u8()?];
        let error = r.f64()?;
        let k = r.count("track elements", 8)?;
        let track = (0..k)
            .map(|_| Ok((r.u32()?, r.u32()?)))
            .collect::<Result<Vec<_>>>()?;
        let point = Point3D {
            xyz,
            rgb,
            error,
            track,
        };
        insert_new(&mut out, id, point, path, "3-D point")?;
    }
    r.end()?;
    Ok(out)
}

fn cameras_bin(rec: &Reconstruction) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend((rec.cameras.len() as u64).to_le_bytes());
    for (id, c) in &rec.cameras {
        b.extend(id.to_le_bytes());
        b.extend(c.model.id().to_le_bytes());
        b.extend(c.width.to_le_bytes());
        b.extend(c.height.to_le_bytes());
        for p in &c.params {
            b.extend(p.to_le_bytes());
        }
    }
    b
}

fn images_bin(rec: &Reconstruction) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend((rec.images.len() as u64).to_le_bytes());
    for (id, im) in &rec.images {
        b.extend(id.to_le_bytes());
        for v in im.qvec.iter().chain(&im.tvec) {
            b.extend(v.to_le_bytes());
        }
        b.extend(im.camera_id.to_le_bytes());
        b.extend(im.name.as_bytes());
        b.push(0);
        b.extend((im.points2d.len() as u64).to_le_bytes());
        for p in &im.points2d {
            b.extend(p.xy[0].to_le_bytes());
            b.extend(p.xy[1].to_le_bytes());
            b.extend(p.point3d_id.unwrap_or(INVALID).to_le_bytes());
        }
    }
    b
}

fn points_bin(rec: &Reconstruction) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend((rec.points3d.len() as u64).to_le_bytes());
    for (id, p) in &rec.points3d {
        b.extend(id.to_le_bytes());
        for v in &p.xyz {
            b.extend(v.to_le_bytes());
        }
        b.extend(p.rgb);
        b.extend(p.error.to_le_bytes());
        b.extend((p.track.len() as u64).to_le_bytes());
        for (image, idx) in &p.track {
            b.extend(image.to_le_bytes());
            b.extend(idx.to_le_bytes());
        }
    }
    b
}

// ---------------------------------------------------------------- text

/// The data lines of a text file (comments and blank lines dropped), with their numbers.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_start_matches('\u{feff}').trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn parse<T: std::str::FromStr>(
    path: &Path,
    line: usize,
    what: &str,
    tok: Option<&str>,
) -> Result<T> {
    let tok = tok.ok_or_else(|| bad(path, format!("line {line}: {what} is missing")))?;
    tok.parse()
        .map_err(|_| bad(path, format!("line {line}: {what} {tok:?} is not a number")))
}

fn read_cameras_txt(path: &Path, text: &str) -> Result<BTreeMap<u32, Camera>> {
    let mut out = BTreeMap::new();
    for (ln, line) in data_lines(text) {
        let mut t = line.split_whitespace();
        let id: u32 = parse(path, ln, "CAMERA_ID", t.next())?;
        let model = t
            .next()
            .ok_or_else(|| bad(path, format!("line {ln}: MODEL is missing")))?;
        let model =
            CameraModel::from_name(model).map_err(|e| bad(path, format!("line {ln}: {e}")))?;
        let width = parse(path, ln, "WIDTH", t.next())?;
        let height = parse(path, ln, "HEIGHT", t.next())?;
        let params = t
            .map(|v| parse(path, ln, "a parameter", Some(v)))
            .collect::<Result<Vec<f64>>>()?;
        if params.len() != model.num_params() {
            return Err(bad(
                path,
                format!(
                    "line {ln}: a {model} camera has {} parameters, not {}",
                    model.num_params(),
                    params.len()
                ),
            ));
        }
        let camera = Camera {
            model,
            width,
            height,
            params,
        };
        insert_new(&mut out, id, camera, path, &format!("line {ln}: camera"))?;
    }
    Ok(out)
}

fn read_images_txt(path: &Path, text: &str) -> Result<BTreeMap<u32, Image>> {
    let mut out = BTreeMap::new();
    // Comments are dropped but blank lines are not: an image's second line may be empty.
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_start_matches('\u{feff}').trim()))
        .filter(|(_, l)| !l.starts_with('#'))
        .peekable();
    while let Some((ln, line)) = lines.next() {
        if line.is_empty() {
            continue;
        }
        let mut t = line
            .splitn(10, char::is_whitespace)
            .filter(|s| !s.is_empty());
        let id: u32 = parse(path, ln, "IMAGE_ID", t.next())?;
        let mut v = [0.0; 7];
        for (k, name) in ["QW", "QX", "QY", "QZ", "TX", "TY", "TZ"]
            .iter()
            .enumerate()
        {
            v[k] = parse(path, ln, name, t.next())?;
        }
        let camera_id = parse(path, ln, "CAMERA_ID", t.next())?;
        // The name is the rest of the line (it may hold spaces).
        let name = t
            .next()
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .ok_or_else(|| bad(path, format!("line {ln}: NAME is missing")))?
            .to_string();
        let (pln, points) = lines.next().unwrap_or((ln + 1, ""));
        let tok: Vec<&str> = points.split_whitespace().collect();
        if !tok.len().is_multiple_of(3) {
            return Err(bad(
                path,
                format!("line {pln}: 2-D points come as X Y POINT3D_ID triples"),
            ));
        }
        let mut points2d = Vec::with_capacity(tok.len() / 3);
        for c in tok.chunks(3) {
            let xy = [
                parse(path, pln, "X", Some(c[0]))?,
                parse(path, pln, "Y", Some(c[1]))?,
            ];
            let p: i64 = parse(path, pln, "POINT3D_ID", Some(c[2]))?;
            points2d.push(Point2D {
                xy,
                point3d_id: (p >= 0).then_some(p as u64),
            });
        }
        let image = Image {
            qvec: [v[0], v[1], v[2], v[3]],
            tvec: [v[4], v[5], v[6]],
            camera_id,
            name,
            points2d,
        };
        insert_new(&mut out, id, image, path, &format!("line {ln}: image"))?;
    }
    Ok(out)
}

fn read_points_txt(path: &Path, text: &str) -> Result<BTreeMap<u64, Point3D>> {
    let mut out = BTreeMap::new();
    for (ln, line) in data_lines(text) {
        let mut t = line.split_whitespace();
        let id: u64 = parse(path, ln, "POINT3D_ID", t.next())?;
        let xyz = [
            parse(path, ln, "X", t.next())?,
            parse(path, ln, "Y", t.next())?,
            parse(path, ln, "Z", t.next())?,
        ];
        let rgb = [
            parse(path, ln, "R", t.next())?,
            parse(path, ln, "G", t.next())?,
            parse(path, ln, "B", t.next())?,
        ];
        let error = parse(path, ln, "ERROR", t.next())?;
        let rest: Vec<&str> = t.collect();
        if !rest.len().is_multiple_of(2) {
            return Err(bad(
                path,
                format!("line {ln}: the track comes as IMAGE_ID POINT2D_IDX pairs"),
            ));
        }
        let track = rest
            .chunks(2)
            .map(|c| {
                Ok((
                    parse(path, ln, "IMAGE_ID", Some(c[0]))?,
                    parse(path, ln, "POINT2D_IDX", Some(c[1]))?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let point = Point3D {
            xyz,
            rgb,
            error,
            track,
        };
        insert_new(&mut out, id, point, path, &format!("line {ln}: 3-D point"))?;
    }
    Ok(out)
}

/// A float as Rust prints it: the shortest text that reads back to the same bits.
fn num(v: f64) -> String {
    format!("{v}")
}

fn cameras_txt(rec: &Reconstruction) -> String {
    let mut s = String::from(
        "# Camera list with one line of data per camera:\n\
         #   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
    );
    s += &format!("# Number of cameras: {}\n", rec.cameras.len());
    for (id, c) in &rec.cameras {
        s += &format!("{id} {} {} {}", c.model, c.width, c.height);
        for p in &c.params {
            s += " ";
            s += &num(*p);
        }
        s += "\n";
    }
    s
}

fn images_txt(rec: &Reconstruction) -> String {
    let observed: usize = rec
        .images
        .values()
        .map(|i| i.points2d.iter().filter(|p| p.point3d_id.is_some()).count())
        .sum();
    let mut s = String::from(
        "# Image list with two lines of data per image:\n\
         #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
         #   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    let mean = if rec.images.is_empty() {
        0.0
    } else {
        observed as f64 / rec.images.len() as f64
    };
    s += &format!(
        "# Number of images: {}, mean observations per image: {mean}\n",
        rec.images.len()
    );
    for (id, im) in &rec.images {
        s += &id.to_string();
        for v in im.qvec.iter().chain(&im.tvec) {
            s += " ";
            s += &num(*v);
        }
        s += &format!(" {} {}\n", im.camera_id, im.name);
        let pts: Vec<String> = im
            .points2d
            .iter()
            .map(|p| {
                let id = p.point3d_id.map_or("-1".to_string(), |v| v.to_string());
                format!("{} {} {id}", num(p.xy[0]), num(p.xy[1]))
            })
            .collect();
        s += &pts.join(" ");
        s += "\n";
    }
    s
}

fn points_txt(rec: &Reconstruction) -> String {
    let mut s = String::from(
        "# 3D point list with one line of data per point:\n\
         #   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
    );
    let mean = if rec.points3d.is_empty() {
        0.0
    } else {
        rec.points3d.values().map(|p| p.track.len()).sum::<usize>() as f64
            / rec.points3d.len() as f64
    };
    s += &format!(
        "# Number of points: {}, mean track length: {mean}\n",
        rec.points3d.len()
    );
    for (id, p) in &rec.points3d {
        s += &format!(
            "{id} {} {} {} {} {} {} {}",
            num(p.xyz[0]),
            num(p.xyz[1]),
            num(p.xyz[2]),
            p.rgb[0],
            p.rgb[1],
            p.rgb[2],
            num(p.error)
        );
        for (image, idx) in &p.track {
            s += &format!(" {image} {idx}");
        }
        s += "\n";
    }
    s
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small model: two cameras, three images, points seen by two or three of them.
    pub(crate) fn small_model() -> Reconstruction {
        let mut rec = Reconstruction::default();
        rec.cameras.insert(
            1,
            Camera::new(
                CameraModel::SIMPLE_RADIAL,
                640,
                480,
                vec![500.5, 320.0, 240.0, -0.01],
            )
            .unwrap(),
        );
        rec.cameras.insert(
            7,
            Camera::new(
                CameraModel::OPENCV,
                800,
                600,
                vec![600.0, 601.0, 400.0, 300.0, 0.1, -0.01, 1e-4, 2e-4],
            )
            .unwrap(),
        );
        let q = |a: f64| {
            let (s, c) = (a / 2.0).sin_cos();
            [c, 0.0, s, 0.0]
        };
        for (id, cam, name) in [
            (1u32, 1u32, "a.jpg"),
            (2, 7, "sub dir/b c.png"),
            (5, 1, "c.jpg"),
        ] {
            rec.images.insert(
                id,
                Image {
                    qvec: q(0.1 * id as f64),
                    tvec: [0.1 * id as f64, -0.2, 1.0 / 3.0],
                    camera_id: cam,
                    name: name.into(),
                    points2d: Vec::new(),
                },
            );
        }
        for pid in 0..6u64 {
            let mut track = Vec::new();
            for &image in &[1u32, 2, 5] {
                if (pid + image as u64).is_multiple_of(3) && image == 5 {
                    continue;
                }
                let im = rec.images.get_mut(&image).unwrap();
                track.push((image, im.points2d.len() as u32));
                im.points2d.push(Point2D {
                    xy: [10.5 + pid as f64 * 0.1, 20.25 + image as f64],
                    point3d_id: Some(pid * 10 + 3),
                });
            }
            rec.points3d.insert(
                pid * 10 + 3,
                Point3D {
                    xyz: [pid as f64, 1.0 / (pid as f64 + 1.0), -2.5],
                    rgb: [pid as u8 * 40, 7, 255],
                    error: 0.1 * pid as f64,
                    track,
                },
            );
        }
        // 2-D points without a 3-D point.
        rec.images.get_mut(&2).unwrap().points2d.push(Point2D {
            xy: [1.0, 2.0],
            point3d_id: None,
        });
        rec
    }

    #[test]
    fn round_trips_in_both_formats() {
        let rec = small_model();
        let dir = std::env::temp_dir().join(format!("cgnn-colmap-{}", std::process::id()));
        for format in [ModelFormat::Binary, ModelFormat::Text] {
            let d = dir.join(format.ext());
            write_model(&rec, &d, format).unwrap();
            assert_eq!(detect_format(&d).unwrap(), format);
            let back = read_model(&d).unwrap();
            assert_eq!(back, rec, "{format:?}");
            // Written again: the same bytes.
            let d2 = dir.join(format!("{}2", format.ext()));
            write_model(&back, &d2, format).unwrap();
            for n in FILES {
                let f = format!("{n}.{}", format.ext());
                assert_eq!(
                    std::fs::read(d.join(&f)).unwrap(),
                    std::fs::read(d2.join(&f)).unwrap()
                );
            }
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn broken_models_are_named() {
        let dir = std::env::temp_dir().join(format!("cgnn-colmap-bad-{}", std::process::id()));
        let rec = small_model();
        write_model(&rec, &dir, ModelFormat::Binary).unwrap();
        // A missing file.
        std::fs::remove_file(dir.join("points3D.bin")).unwrap();
        let e = read_model(&dir).unwrap_err().to_string();
        assert!(
            e.contains("points3D.bin") && e.contains("not a COLMAP sparse model"),
            "{e}"
        );
        // A truncated file.
        let bytes = points_bin(&rec);
        std::fs::write(dir.join("points3D.bin"), &bytes[..bytes.len() - 3]).unwrap();
        let e = read_model(&dir).unwrap_err().to_string();
        assert!(
            e.contains("points3D.bin") && e.contains("claims 3 track elements"),
            "{e}"
        );
        // Every cut: an error, never a panic.
        for cut in 0..bytes.len() {
            std::fs::write(dir.join("points3D.bin"), &bytes[..cut]).unwrap();
            assert!(read_model(&dir).is_err());
        }
        // A count no file could hold: refused before allocating.
        let mut huge = bytes.clone();
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        std::fs::write(dir.join("points3D.bin"), &huge).unwrap();
        let e = read_model(&dir).unwrap_err().to_string();
        assert!(e.contains("claims"), "{e}");
        // A 2-D point naming a 3-D point that does not exist.
        let mut broken = rec.clone();
        broken.points3d.remove(&3);
        std::fs::write(dir.join("points3D.bin"), points_bin(&broken)).unwrap();
        let e = read_model(&dir).unwrap_err().to_string();
        assert!(
            e.contains("3-D point 3") && e.contains("does not have"),
            "{e}"
        );
        // An unknown camera model id.
        let mut cams = cameras_bin(&rec);
        cams[12..16].copy_from_slice(&99u32.to_le_bytes());
        std::fs::write(dir.join("points3D.bin"), &bytes).unwrap();
        std::fs::write(dir.join("cameras.bin"), &cams).unwrap();
        let e = read_model(&dir).unwrap_err().to_string();
        assert!(e.contains("camera model id 99"), "{e}");
        // Text: a bad number names its line.
        let t = dir.join("txt");
        write_model(&rec, &t, ModelFormat::Text).unwrap();
        let cams = cameras_txt(&rec).replace("500.5", "5x0");
        std::fs::write(t.join("cameras.txt"), cams).unwrap();
        let e = read_model(&t).unwrap_err().to_string();
        assert!(
            e.contains("cameras.txt") && e.contains("line 4") && e.contains("5x0"),
            "{e}"
        );
        // An id given twice.
        let dup = cameras_txt(&rec).lines().nth(3).unwrap().to_string();
        std::fs::write(t.join("cameras.txt"), cameras_txt(&rec) + &dup).unwrap();
        let e = read_model(&t).unwrap_err().to_string();
        assert!(e.contains("line 6: camera 1 appears twice"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
