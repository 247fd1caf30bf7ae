//! Python bindings of `clustergnn` (the `clustergnn._clustergnn` extension module): feature
//! extraction, matching and two-view geometry on numpy arrays. The Python package
//! (`python/clustergnn/__init__.py`) wraps these in the API users know from LightGlue and
//! kornia; everything here is thin conversion plus validation, the work is the Rust library's.
//!
//! Every entry point releases the GIL while the library works, and every library error becomes
//! a Python exception: `ValueError` for bad input, `OSError` for files, `RuntimeError` else.

use std::path::PathBuf;

use clustergnn::collection::{self, PairSpec};
use clustergnn::features::ExtractorSettings;
use clustergnn::geometry::{self, Estimator};
use clustergnn::{
    Error, Extractor, Features, GrayImage, Matcher, MatcherOptions, RgbImage, matchers,
};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2,
    PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn to_py(e: Error) -> PyErr {
    match e {
        Error::InvalidInput(m) => PyValueError::new_err(m),
        e @ (Error::Config(_) | Error::Weights { .. }) => PyValueError::new_err(e.to_string()),
        e @ Error::Io { .. } => PyOSError::new_err(e.to_string()),
        other => PyRuntimeError::new_err(other.to_string()),
    }
}

fn bad(m: impl Into<String>) -> PyErr {
    PyValueError::new_err(m.into())
}

/// Features as a dict of numpy arrays: keypoints (N, 2) f32, scores (N,) f32, descriptors
/// (N, D) f32, image_size (2,) i64 as (W, H); and `extractor`, the registry name of the
/// extractor that made them (which matchers check).
fn features_to_dict<'py>(
    py: Python<'py>,
    f: Features,
    extractor: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("extractor", extractor)?;
    let n = f.len();
    let kp: Vec<f32> = f.keypoints.iter().flatten().copied().collect();
    d.set_item("keypoints", kp.into_pyarray(py).reshape([n, 2])?)?;
    d.set_item("scores", f.scores.into_pyarray(py))?;
    let dim = f.descriptor_dim;
    d.set_item(
        "descriptors",
        f.descriptors.into_pyarray(py).reshape([n, dim])?,
    )?;
    d.set_item(
        "image_size",
        vec![f.image_size.0 as i64, f.image_size.1 as i64].into_pyarray(py),
    )?;
    Ok(d)
}

/// An extractor by name (`sift`, `disk`, `aliked`, `aliked-n16rot`, `aliked-n32`,
/// `aliked-t16`, or one registered) with its settings, as the CLI's `--features` and its
/// options: built once (networks loaded once), used for any number of images.
#[pyclass(module = "clustergnn._clustergnn", frozen)]
struct RawExtractor {
    inner: Extractor,
}

#[pymethods]
impl RawExtractor {
    #[new]
    #[pyo3(signature = (features=clustergnn::features::registry::DEFAULT, max_keypoints=clustergnn::features::DEFAULT_MAX_KEYPOINTS, resize=None, root_sift=false, contrast_threshold=None, ignore_exif=false, reduced_decode=false))]
    fn new(
        features: &str,
        max_keypoints: usize,
        resize: Option<u32>,
        root_sift: bool,
        contrast_threshold: Option<f64>,
        ignore_exif: bool,
        reduced_decode: bool,
    ) -> PyResult<Self> {
        let s = ExtractorSettings {
            max_keypoints,
            resize,
            root_sift,
            apply_exif: !ignore_exif,
            contrast_threshold,
            reduced_decode,
        };
        Ok(Self {
            inner: Extractor::named(features, &s).map_err(to_py)?,
        })
    }

    /// The extractor's registry name.
    #[getter]
    fn name(&self) -> &'static str {
        self.inner.name()
    }

    /// Features of an image in memory: (H, W) gray or (H, W, 3) RGB, float32 values in 0..255
    /// (the Python side converts uint8 and [0, 1] floats). DISK and ALIKED see the colours,
    /// SIFT the gray.
    fn extract_array<'py>(
        &self,
        py: Python<'py>,
        image: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let shape = image.shape().to_vec();
        let (h, w, rgb) = match shape[..] {
            [h, w] => (h, w, false),
            [h, w, 3] => (h, w, true),
            _ => {
                return Err(bad(format!(
                    "the image must be (H, W) or (H, W, 3), got {shape:?}"
                )));
            }
        };
        if h == 0 || w == 0 {
            return Err(bad(format!("the image is empty ({h} x {w})")));
        }
        let a = image.as_array();
        if a.iter().any(|v| !v.is_finite()) {
            return Err(bad("the image holds NaN or infinite values"));
        }
        let width = u32::try_from(w).map_err(|_| bad("the image is too wide"))?;
        let height = u32::try_from(h).map_err(|_| bad("the image is too tall"))?;
        let f = if rgb {
            // Channel-major, 0..1, as the library's RGB images.
            let mut data = Vec::with_capacity(3 * h * w);
            for c in 0..3 {
                data.extend(
                    a.index_axis(numpy::ndarray::Axis(2), c)
                        .iter()
                        .map(|v| v / 255.0),
                );
            }
            let img = RgbImage {
                width,
                height,
                data,
            };
            py.allow_threads(|| self.inner.extract_rgb(&img))
        } else {
            let img = GrayImage {
                width,
                height,
                data: a.iter().copied().collect(),
            };
            py.allow_threads(|| self.inner.extract(&img))
        };
        features_to_dict(py, f.map_err(to_py)?, self.inner.name())
    }

    /// Features of an image file (EXIF orientation applied unless the extractor ignores it).
    fn extract_file<'py>(&self, py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
        let f = py
            .allow_threads(|| self.inner.extract_file(&path))
            .map_err(to_py)?;
        features_to_dict(py, f, self.inner.name())
    }
}

/// Features from numpy arrays, validated as the library validates its files.
fn features_from(
    keypoints: PyReadonlyArray2<'_, f32>,
    scores: PyReadonlyArray1<'_, f32>,
    descriptors: PyReadonlyArray2<'_, f32>,
    image_size: (u32, u32),
    what: &str,
) -> PyResult<Features> {
    let ks = keypoints.shape();
    if ks[1] != 2 {
        return Err(bad(format!(
            "{what}: keypoints must be (N, 2), got ({}, {})",
            ks[0], ks[1]
        )));
    }
    let n = ks[0];
    let ds = descriptors.shape();
    if ds[0] != n {
        return Err(bad(format!(
            "{what}: {} descriptors for {n} keypoints (descriptors are (N, D))",
            ds[0]
        )));
    }
    if scores.len() != n {
        return Err(bad(format!(
            "{what}: {} scores for {n} keypoints",
            scores.len()
        )));
    }
    let kp = keypoints.as_array();
    let f = Features {
        keypoints: (0..n).map(|i| [kp[[i, 0]], kp[[i, 1]]]).collect(),
        scores: scores.as_array().iter().copied().collect(),
        descriptors: descriptors.as_array().iter().copied().collect(),
        descriptor_dim: ds[1],
        image_size,
    };
    f.validate(what).map_err(to_py)?;
    Ok(f)
}

/// `matches0` (N,) with -1 for unmatched, `scores0` (N,).
type MatchOut<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<f32>>);

/// A matcher by name (`clustergnn-sift`, `clustergnn-disk`, `lightglue-disk`,
/// `lightglue-aliked`, `nn`) or weights file.
#[pyclass(module = "clustergnn._clustergnn", frozen)]
struct RawMatcher {
    inner: Box<dyn Matcher>,
    name: String,
}

#[pymethods]
impl RawMatcher {
    #[new]
    #[pyo3(signature = (name, ratio=None, threshold=None, dense=false))]
    fn new(
        py: Python<'_>,
        name: &str,
        ratio: Option<f32>,
        threshold: Option<f32>,
        dense: bool,
    ) -> PyResult<Self> {
        let o = MatcherOptions {
            ratio,
            threshold,
            dense,
            clusters: None,
        };
        let inner = py
            .allow_threads(|| matchers::load(name, &o))
            .map_err(to_py)?;
        Ok(Self {
            inner,
            name: name.to_string(),
        })
    }

    #[getter]
    fn name(&self) -> &str {
        &self.name
    }

    /// The descriptor size the matcher expects (None: any).
    #[getter]
    fn descriptor_dim(&self) -> Option<usize> {
        self.inner.descriptor_dim()
    }

    /// The kind of features the matcher was trained on (`sift`, `disk`, `aliked`; None: any).
    #[getter]
    fn trained_on(&self) -> Option<String> {
        matchers::trained_on(&self.name).map(|k| k.to_string())
    }

    /// Matches two images' features; returns (matches0 (N,) i64 with -1, scores0 (N,) f32).
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (kp0, sc0, desc0, size0, kp1, sc1, desc1, size1, extractor0=None, extractor1=None))]
    fn match_arrays<'py>(
        &self,
        py: Python<'py>,
        kp0: PyReadonlyArray2<'py, f32>,
        sc0: PyReadonlyArray1<'py, f32>,
        desc0: PyReadonlyArray2<'py, f32>,
        size0: (u32, u32),
        kp1: PyReadonlyArray2<'py, f32>,
        sc1: PyReadonlyArray1<'py, f32>,
        desc1: PyReadonlyArray2<'py, f32>,
        size1: (u32, u32),
        extractor0: Option<&str>,
        extractor1: Option<&str>,
    ) -> PyResult<MatchOut<'py>> {
        let f0 = features_from(kp0, sc0, desc0, size0, "image 0")?;
        let f1 = features_from(kp1, sc1, desc1, size1, "image 1")?;
        for (f, extractor, what) in [(&f0, extractor0, "image 0"), (&f1, extractor1, "image 1")] {
            if let Some(d) = self.inner.descriptor_dim()
                && f.descriptor_dim != d
                && !f.is_empty()
            {
                return Err(bad(format!(
                    "{what}: {}-d descriptors, but `{}` takes {d}-d ones",
                    f.descriptor_dim, self.name
                )));
            }
            // Features that name their extractor are checked; a matcher trained on one kind
            // cannot check those that do not, so it refuses them.
            match (extractor, matchers::trained_on(&self.name)) {
                (Some(e), _) => matchers::check_extractor(&self.name, e).map_err(|e| match e {
                    Error::InvalidInput(m) => bad(format!("{what}: {m}")),
                    e => to_py(e),
                })?,
                (None, Some(kind)) => {
                    return Err(bad(format!(
                        "{what}: the features do not say which extractor made them, and `{}` \
                         was trained on {kind} features only; add 'extractor': '{kind}' to the \
                         dict if they are (clustergnn.extract's carry it; hloc.read_features \
                         takes features=)",
                        self.name
                    )));
                }
                (None, None) => {}
            }
        }
        let m = py
            .allow_threads(|| self.inner.match_features(&f0, &f1))
            .map_err(to_py)?;
        let m0: Vec<i64> = m
            .matches0
            .iter()
            .map(|j| j.map_or(-1, |j| j as i64))
            .collect();
        Ok((m0.into_pyarray(py), m.scores0.into_pyarray(py)))
    }
}

fn points(a: &PyReadonlyArrayDyn<'_, f64>, what: &str) -> PyResult<Vec<[f64; 2]>> {
    rows(a, what)
}

/// The rows of an (N, C) array (only the conversion: what the values may be is the library's
/// to check).
fn rows<const C: usize>(a: &PyReadonlyArrayDyn<'_, f64>, what: &str) -> PyResult<Vec<[f64; C]>> {
    let s = a.shape();
    if s.len() != 2 || s[1] != C {
        return Err(bad(format!("{what} must be (N, {C}), got shape {s:?}")));
    }
    let v = a.as_array();
    Ok((0..s[0])
        .map(|i| std::array::from_fn(|j| v[[i, j]]))
        .collect())
}

fn mat3(a: &PyReadonlyArrayDyn<'_, f64>, what: &str) -> PyResult<geometry::Mat3> {
    let s = a.shape();
    if s != [3, 3] {
        return Err(bad(format!("{what} must be 3 x 3, got shape {s:?}")));
    }
    let v = a.as_array();
    Ok([0, 1, 2].map(|i| [0, 1, 2].map(|j| v[[i, j]])))
}

fn estimator(name: &str) -> PyResult<Estimator> {
    name.parse().map_err(to_py)
}

type Model<'py> = Option<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<bool>>)>;

type Fit =
    fn(Estimator, &[[f64; 2]], &[[f64; 2]], f64, u64) -> Option<geometry::Estimate<geometry::Mat3>>;

/// A 3 x 3 model of pixel correspondences by `fit`: the arrays checked, the GIL released.
fn fit_model<'py>(
    py: Python<'py>,
    p0: PyReadonlyArrayDyn<'py, f64>,
    p1: PyReadonlyArrayDyn<'py, f64>,
    threshold: f64,
    seed: u64,
    estimator: &str,
    fit: Fit,
) -> PyResult<Model<'py>> {
    let (a, b) = (points(&p0, "p0")?, points(&p1, "p1")?);
    geometry::check_correspondences(&a, &b, threshold).map_err(to_py)?;
    let e = self::estimator(estimator)?;
    let Some(r) = py.allow_threads(|| fit(e, &a, &b, threshold, seed)) else {
        return Ok(None);
    };
    let flat: Vec<f64> = r.model.iter().flatten().copied().collect();
    let h = flat.into_pyarray(py).reshape([3, 3])?;
    Ok(Some((h, r.inliers.into_pyarray(py))))
}

/// Homography `p1 ~ H p0` from (N, 2) pixel arrays; (H, inlier mask) or None.
#[pyfunction]
#[pyo3(signature = (p0, p1, threshold=3.0, seed=0, estimator="lo-ransac"))]
fn find_homography<'py>(
    py: Python<'py>,
    p0: PyReadonlyArrayDyn<'py, f64>,
    p1: PyReadonlyArrayDyn<'py, f64>,
    threshold: f64,
    seed: u64,
    estimator: &str,
) -> PyResult<Model<'py>> {
    let fit: Fit = geometry::estimate_homography_with;
    fit_model(py, p0, p1, threshold, seed, estimator, fit)
}

/// Fundamental matrix `x1^T F x0 = 0` from (N, 2) pixel arrays; (F, inlier mask) or None.
#[pyfunction]
#[pyo3(signature = (p0, p1, threshold=1.0, seed=0, estimator="lo-ransac"))]
fn find_fundamental<'py>(
    py: Python<'py>,
    p0: PyReadonlyArrayDyn<'py, f64>,
    p1: PyReadonlyArrayDyn<'py, f64>,
    threshold: f64,
    seed: u64,
    estimator: &str,
) -> PyResult<Model<'py>> {
    let fit: Fit = geometry::estimate_fundamental_with;
    fit_model(py, p0, p1, threshold, seed, estimator, fit)
}

type PoseOut<'py> = Option<(
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
)>;

/// Relative pose `X1 = R X0 + t` (|t| = 1) from (N, 2) pixel arrays and intrinsics;
/// (R, t, inlier mask) or None.
#[pyfunction]
#[pyo3(signature = (p0, p1, k0, k1, threshold=1.0, seed=0, estimator="lo-ransac"))]
#[allow(clippy::too_many_arguments)]
fn find_pose<'py>(
    py: Python<'py>,
    p0: PyReadonlyArrayDyn<'py, f64>,
    p1: PyReadonlyArrayDyn<'py, f64>,
    k0: PyReadonlyArrayDyn<'py, f64>,
    k1: PyReadonlyArrayDyn<'py, f64>,
    threshold: f64,
    seed: u64,
    estimator: &str,
) -> PyResult<PoseOut<'py>> {
    let (a, b) = (points(&p0, "p0")?, points(&p1, "p1")?);
    geometry::check_correspondences(&a, &b, threshold).map_err(to_py)?;
    let (ka, kb) = (mat3(&k0, "K0")?, mat3(&k1, "K1")?);
    geometry::check_intrinsics(&ka, "K0").map_err(to_py)?;
    geometry::check_intrinsics(&kb, "K1").map_err(to_py)?;
    let e = self::estimator(estimator)?;
    let r = py.allow_threads(|| geometry::estimate_pose_with(e, &a, &b, &ka, &kb, threshold, seed));
    let Some(r) = r else {
        return Ok(None);
    };
    let flat: Vec<f64> = r.model.r.iter().flatten().copied().collect();
    Ok(Some((
        flat.into_pyarray(py).reshape([3, 3])?,
        r.model.t.to_vec().into_pyarray(py),
        r.inliers.into_pyarray(py),
    )))
}

type AbsoluteOut<'py> = Option<(
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyDict>,
)>;

/// The absolute pose `x_cam = R X + t` of pixels (N, 2) (COLMAP's convention: the top-left
/// pixel's centre at (0.5, 0.5)) and world points (N, 3) seen by a COLMAP camera (`model`,
/// `width`, `height`, `params`): (R, t, inlier mask, info) or None.
#[pyfunction]
#[pyo3(signature = (points2d, points3d, model, width, height, params, threshold=12.0, seed=0, refine=true, min_iterations=1000, max_iterations=100000))]
#[allow(clippy::too_many_arguments)]
fn absolute_pose<'py>(
    py: Python<'py>,
    points2d: PyReadonlyArrayDyn<'py, f64>,
    points3d: PyReadonlyArrayDyn<'py, f64>,
    model: &str,
    width: u64,
    height: u64,
    params: Vec<f64>,
    threshold: f64,
    seed: u64,
    refine: bool,
    min_iterations: usize,
    max_iterations: usize,
) -> PyResult<AbsoluteOut<'py>> {
    let p2 = points(&points2d, "points2D")?;
    let p3 = rows::<3>(&points3d, "points3D")?;
    geometry::check_finite(&p2, "points2D").map_err(to_py)?;
    geometry::check_finite(&p3, "points3D").map_err(to_py)?;
    let model = geometry::CameraModel::from_name(model).map_err(to_py)?;
    let camera = geometry::Camera::new(model, width, height, params).map_err(to_py)?;
    let o = geometry::AbsolutePoseOptions {
        threshold,
        seed,
        refine,
        min_iterations,
        max_iterations,
        ..Default::default()
    };
    let r = py
        .allow_threads(|| geometry::absolute_pose(&p2, &p3, &camera, &o))
        .map_err(to_py)?;
    let Some(r) = r else {
        return Ok(None);
    };
    let info = PyDict::new(py);
    info.set_item("num_inliers", r.num_inliers)?;
    info.set_item("iterations", r.iterations)?;
    info.set_item("mean_error", r.mean_error)?;
    info.set_item("qvec", geometry::rotation_to_quaternion(&r.pose.r).to_vec())?;
    let flat: Vec<f64> = r.pose.r.iter().flatten().copied().collect();
    Ok(Some((
        flat.into_pyarray(py).reshape([3, 3])?,
        r.pose.t.to_vec().into_pyarray(py),
        r.inliers.into_pyarray(py),
        info,
    )))
}

/// Reads the COLMAP model in `src` (binary or text, checked) and writes it into `dst` as
/// `format` (`"bin"` or `"txt"`); returns (cameras, images, points3D) counts.
#[pyfunction]
fn convert_model(src: PathBuf, dst: PathBuf, format: &str) -> PyResult<(usize, usize, usize)> {
    use clustergnn::colmap_model::{self, ModelFormat};
    let f = match format {
        "bin" => ModelFormat::Binary,
        "txt" => ModelFormat::Text,
        other => {
            return Err(bad(format!(
                "format must be \"bin\" or \"txt\", not {other:?}"
            )));
        }
    };
    let rec = colmap_model::read_model(&src).map_err(to_py)?;
    colmap_model::write_model(&rec, &dst, f).map_err(to_py)?;
    Ok((rec.cameras.len(), rec.images.len(), rec.points3d.len()))
}

/// `localize`: the queries (a folder of images or a list file) localized against the COLMAP
/// model in `model`, whose images are in `images`; writes hloc's results to `out` and the log
/// beside it. `pairs`: hloc's pairs file instead of retrieval of `retrieval` images. Returns
/// (localized, not localized, processed now, skipped as done).
/// An hloc pairs file as (line, name0, name1) tuples, by the grammar of every command that
/// reads one (two names a line; blank lines and `#` comments skipped).
#[pyfunction]
fn read_name_pairs(path: PathBuf) -> PyResult<Vec<(usize, String, String)>> {
    clustergnn::io::read_name_pairs(&path, "NAME0 NAME1").map_err(to_py)
}

#[pyfunction]
#[pyo3(signature = (extractor, model, images, queries, out, matcher, retrieval=20, pairs=None, query_cameras=None, covisibility_clustering=false, threshold=12.0, seed=0, work=None, shard=(0, 1), vocabulary=None, save_correspondences=false, min_inliers=None, min_inlier_ratio=None, rotations=1))]
#[allow(clippy::too_many_arguments)]
fn localize(
    py: Python<'_>,
    extractor: &RawExtractor,
    model: PathBuf,
    images: PathBuf,
    queries: PathBuf,
    out: PathBuf,
    matcher: &RawMatcher,
    retrieval: usize,
    pairs: Option<PathBuf>,
    query_cameras: Option<PathBuf>,
    covisibility_clustering: bool,
    threshold: f64,
    seed: u64,
    work: Option<PathBuf>,
    shard: (usize, usize),
    vocabulary: Option<PathBuf>,
    save_correspondences: bool,
    min_inliers: Option<usize>,
    min_inlier_ratio: Option<f64>,
    rotations: usize,
) -> PyResult<(usize, usize, usize, usize)> {
    use clustergnn::localize::{self as loc, LocalizeOptions, ReferenceSpec};
    let ex = extractor.inner.clone();
    let qs = loc::read_queries(&queries, query_cameras.as_deref()).map_err(to_py)?;
    let references = match pairs {
        Some(p) => ReferenceSpec::Pairs(p),
        None => ReferenceSpec::Retrieval {
            k: retrieval,
            vocabulary,
        },
    };
    let work = work.unwrap_or_else(|| loc::default_work(&out));
    let o = LocalizeOptions {
        model,
        images,
        queries: qs,
        features: ex,
        matcher_label: matcher.name.clone(),
        references,
        pose: geometry::AbsolutePoseOptions {
            threshold,
            seed,
            ..Default::default()
        },
        covisibility: covisibility_clustering,
        out,
        work,
        shard,
        save_correspondences,
        gate: loc::PoseGate {
            min_inliers: min_inliers.unwrap_or(loc::PoseGate::default().min_inliers),
            min_inlier_ratio: min_inlier_ratio.unwrap_or(loc::PoseGate::default().min_inlier_ratio),
        },
        turns: rotations,
    };
    let s = py
        .allow_threads(|| loc::localize(&o, matcher.inner.as_ref(), |_, _| {}))
        .map_err(to_py)?;
    Ok((s.localized, s.failed, s.processed, s.skipped))
}

/// A collection's settings from the Python arguments. `pairs`: `exhaustive`, `sequential:W`,
/// `retrieval:K` or the path of a `NAME0 NAME1` file.
fn collection(
    images: PathBuf,
    out: PathBuf,
    pairs: &str,
    features: Extractor,
    shard: (usize, usize),
    vocabulary: Option<PathBuf>,
    turns: usize,
) -> PyResult<collection::CollectionOptions> {
    let mut spec: PairSpec = pairs.parse().map_err(to_py)?;
    match &mut spec {
        PairSpec::Retrieval { vocabulary: v, .. } => *v = vocabulary,
        _ if vocabulary.is_some() => {
            return Err(bad(format!(
                "a vocabulary is for retrieval pairs (retrieval:K), not `{pairs}`"
            )));
        }
        _ => {}
    }
    Ok(collection::CollectionOptions {
        images,
        out,
        pairs: spec,
        features,
        shard,
        turns,
    })
}

/// The pairs of a collection as (name0, name1), by the rules of `match_collection` (retrieval
/// extracts every image's features into `out/features/` and writes `out/pairs-retrieval.txt`).
#[pyfunction]
#[pyo3(signature = (extractor, images, out, pairs="exhaustive", vocabulary=None))]
fn collection_pairs(
    py: Python<'_>,
    extractor: &RawExtractor,
    images: PathBuf,
    out: PathBuf,
    pairs: &str,
    vocabulary: Option<PathBuf>,
) -> PyResult<Vec<(String, String)>> {
    let o = self::collection(
        images,
        out,
        pairs,
        extractor.inner.clone(),
        (0, 1),
        vocabulary,
        1,
    )?;
    let r = py
        .allow_threads(|| collection::resolve_pairs(&o, |_, _| {}))
        .map_err(to_py)?;
    Ok(r.pairs
        .iter()
        .map(|&(i, j)| (r.names[i].clone(), r.names[j].clone()))
        .collect())
}

/// Extracts the features of `names` (files in `images`) into `out/features/`, where
/// `match_collection` finds them; returns how many were extracted now (the others were there).
#[pyfunction]
fn extract_collection(
    py: Python<'_>,
    extractor: &RawExtractor,
    images: PathBuf,
    out: PathBuf,
    names: Vec<String>,
) -> PyResult<usize> {
    let o = self::collection(
        images,
        out,
        "exhaustive",
        extractor.inner.clone(),
        (0, 1),
        None,
        1,
    )?;
    py.allow_threads(|| collection::extract_collection(&o, &names, |_, _| {}))
        .map_err(to_py)
}

/// `match-pairs`: matches this shard's share (I, N) of the collection's pairs that have no
/// result in `out/matches/` yet (one JSON file per pair, written atomically); returns
/// (matched now, skipped as done).
#[pyfunction]
#[pyo3(signature = (extractor, images, out, matcher, pairs="exhaustive", shard=(0, 1), vocabulary=None, rotations=1))]
#[allow(clippy::too_many_arguments)]
fn match_collection(
    py: Python<'_>,
    extractor: &RawExtractor,
    images: PathBuf,
    out: PathBuf,
    matcher: &RawMatcher,
    pairs: &str,
    shard: (usize, usize),
    vocabulary: Option<PathBuf>,
    rotations: usize,
) -> PyResult<(usize, usize)> {
    let o = self::collection(
        images,
        out,
        pairs,
        extractor.inner.clone(),
        shard,
        vocabulary,
        rotations,
    )?;
    py.allow_threads(|| collection::match_collection(&o, matcher.inner.as_ref(), |_, _| {}))
        .map_err(to_py)
}

/// Two image files matched as `clustergnn match` does: features of both, then the matcher,
/// with image 1 tried at `rotations` in-plane turns (`clustergnn::turns`; 1: upright only).
/// Returns (features0, features1, matches0 (N,) i64 with -1, scores0 (N,) f32, the turn of
/// image 1 in degrees); image 1's features are those the matches index, in its original
/// pixels.
#[pyfunction]
#[pyo3(signature = (extractor, matcher, image0, image1, rotations=1, seed=0))]
#[allow(clippy::type_complexity)]
fn match_files<'py>(
    py: Python<'py>,
    extractor: &RawExtractor,
    matcher: &RawMatcher,
    image0: PathBuf,
    image1: PathBuf,
    rotations: usize,
    seed: u64,
) -> PyResult<(
    Bound<'py, PyDict>,
    Bound<'py, PyDict>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<f32>>,
    f64,
)> {
    let e = &extractor.inner;
    let (f0, f1, t) = py
        .allow_threads(|| -> clustergnn::Result<_> {
            clustergnn::turns::check_turns(rotations, e, false)?;
            matchers::check_extractor(&matcher.name, e.name())?;
            let f = e.extract_files(&[&image0, &image1])?;
            let [f0, f1]: [Features; 2] = f.try_into().expect("two images, two feature sets");
            let source = clustergnn::turns::Source::Extract {
                extractor: e,
                image1: &image1,
            };
            let t = clustergnn::turns::match_turned(
                matcher.inner.as_ref(),
                &f0,
                &f1,
                source,
                rotations,
                seed,
            )?;
            Ok((f0, f1, t))
        })
        .map_err(to_py)?;
    let m0: Vec<i64> = t
        .matches
        .matches0
        .iter()
        .map(|m| m.map_or(-1, |j| j as i64))
        .collect();
    let name = e.name();
    let f1 = t.features1.unwrap_or(f1);
    Ok((
        features_to_dict(py, f0, name)?,
        features_to_dict(py, f1, name)?,
        m0.into_pyarray(py),
        t.matches.scores0.into_pyarray(py),
        t.degrees,
    ))
}

/// Tunes this process's allocator for the library's tensor work (glibc: no trimming, heap
/// allocations up to 32 MB; `clustergnn::alloc::tune_allocator`, which the CLI applies at
/// start). Worth it in processes that do nothing else, such as Dask workers (whose nanny sets
/// `MALLOC_TRIM_THRESHOLD_=65536`); freed memory then stays in the process. Returns whether
/// the settings were applied.
#[pyfunction]
fn tune_allocator() -> bool {
    clustergnn::alloc::tune_allocator()
}

/// The image files of a folder (by extension), sorted, as names relative to it.
#[pyfunction]
fn list_images(images: PathBuf) -> PyResult<Vec<String>> {
    collection::list_images(&images).map_err(to_py)
}

/// The names of the known matchers and the features each was trained on.
#[pyfunction]
fn matcher_names() -> Vec<(String, Option<String>)> {
    matchers::REGISTRY
        .iter()
        .map(|e| (e.name.to_string(), e.features.map(|f| f.name().to_string())))
        .collect()
}

/// The default matcher of an extractor (`sift`, `disk`, `aliked`, `aliked-n32`, ...).
#[pyfunction]
fn default_matcher(features: &str) -> PyResult<String> {
    Ok(matchers::default_for_extractor(features)
        .map_err(to_py)?
        .name
        .to_string())
}

/// The extractors' names, in the registry's order.
#[pyfunction]
fn extractor_names() -> Vec<String> {
    clustergnn::features::registry::names()
        .into_iter()
        .map(str::to_string)
        .collect()
}

#[pymodule]
fn _clustergnn(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(read_name_pairs, m)?)?;
    m.add_function(wrap_pyfunction!(find_homography, m)?)?;
    m.add_function(wrap_pyfunction!(find_fundamental, m)?)?;
    m.add_function(wrap_pyfunction!(find_pose, m)?)?;
    m.add_function(wrap_pyfunction!(absolute_pose, m)?)?;
    m.add_function(wrap_pyfunction!(convert_model, m)?)?;
    m.add_function(wrap_pyfunction!(localize, m)?)?;
    m.add_function(wrap_pyfunction!(matcher_names, m)?)?;
    m.add_function(wrap_pyfunction!(default_matcher, m)?)?;
    m.add_function(wrap_pyfunction!(extractor_names, m)?)?;
    m.add("DEFAULT_FEATURES", clustergnn::features::registry::DEFAULT)?;
    m.add(
        "DEFAULT_MAX_KEYPOINTS",
        clustergnn::features::DEFAULT_MAX_KEYPOINTS,
    )?;
    m.add_function(wrap_pyfunction!(collection_pairs, m)?)?;
    m.add_function(wrap_pyfunction!(list_images, m)?)?;
    m.add_function(wrap_pyfunction!(tune_allocator, m)?)?;
    m.add_function(wrap_pyfunction!(extract_collection, m)?)?;
    m.add_function(wrap_pyfunction!(match_collection, m)?)?;
    m.add_function(wrap_pyfunction!(match_files, m)?)?;
    m.add_class::<RawMatcher>()?;
    m.add_class::<RawExtractor>()?;
    Ok(())
}
