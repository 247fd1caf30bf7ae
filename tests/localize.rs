//! Visual localization end to end on a procedural scene: a textured plane rendered from known
//! cameras, a reference model built from the references' SIFT keypoints (each lifted to the
//! plane), then `localize` of two held-out views, whose poses must come back within tolerance.
//! Also: resuming, redoing a changed query, refusing an output over an input, "not localized"
//! lines instead of made-up poses.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use clustergnn::colmap_model::{self, Image, ModelFormat, Point2D, Point3D, Reconstruction};
use clustergnn::features::{Extractor, ExtractorSettings};
use clustergnn::geometry::{
    AbsolutePoseOptions, Camera, CameraModel, Pose, camera_center, mat_vec, quaternion_to_rotation,
    rotation_error_deg, rotation_to_quaternion, transpose,
};
use clustergnn::localize::{self, LocalizeOptions, Query, ReferenceSpec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const W: u32 = 400;
const H: u32 = 300;
const F: f64 = 320.0;

/// Gaussian blobs on the plane z = 0 (positions, radius, amplitude), over a smooth ramp.
fn blobs() -> Vec<(f64, f64, f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    (0..900)
        .map(|_| {
            (
                rng.gen_range(-3.0..3.0),
                rng.gen_range(-3.0..3.0),
                rng.gen_range(0.02..0.12),
                rng.gen_range(-110.0..110.0),
            )
        })
        .collect()
}

fn texture(b: &[(f64, f64, f64, f64)], x: f64, y: f64) -> f64 {
    let mut v = 128.0 + 20.0 * (1.3 * x).sin() * (0.9 * y).cos();
    for &(bx, by, r, a) in b {
        let d2 = (x - bx).powi(2) + (y - by).powi(2);
        if d2 < 9.0 * r * r {
            v += a * (-d2 / (2.0 * r * r)).exp();
        }
    }
    v.clamp(0.0, 255.0)
}

/// A camera at `centre` looking at `target` on the plane (world to camera).
fn look_at(centre: [f64; 3], target: [f64; 3]) -> Pose {
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let unit = |a: [f64; 3]| {
        let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        [a[0] / n, a[1] / n, a[2] / n]
    };
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let z = unit(sub(target, centre));
    let x = unit(cross(z, [0.0, 1.0, 0.0]));
    let y = cross(z, x);
    let r = [x, y, z];
    let rc = mat_vec(&r, centre);
    Pose {
        r,
        t: [-rc[0], -rc[1], -rc[2]],
    }
}

fn camera() -> Camera {
    Camera::new(
        CameraModel::SIMPLE_PINHOLE,
        u64::from(W),
        u64::from(H),
        vec![F, f64::from(W) / 2.0, f64::from(H) / 2.0],
    )
    .unwrap()
}

/// The plane point seen at COLMAP pixel `q` by `pose` (None if the ray misses it).
fn on_plane(pose: &Pose, q: [f64; 2]) -> Option<[f64; 3]> {
    let cam = camera();
    let n = cam.undistort(q)?;
    let rt = transpose(&pose.r);
    let c = camera_center(pose);
    let d = mat_vec(&rt, [n[0], n[1], 1.0]);
    let s = -c[2] / d[2];
    (s > 0.0).then(|| [c[0] + s * d[0], c[1] + s * d[1], 0.0])
}

/// Renders the plane from `pose` (2 x 2 samples a pixel) into a PNG.
fn render(pose: &Pose, b: &[(f64, f64, f64, f64)], path: &Path) {
    let mut img = image::GrayImage::new(W, H);
    for v in 0..H {
        for u in 0..W {
            let mut acc = 0.0;
            for (du, dv) in [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)] {
                let q = [f64::from(u) + du, f64::from(v) + dv];
                acc += on_plane(pose, q).map_or(0.0, |p| texture(b, p[0], p[1]));
            }
            img.put_pixel(u, v, image::Luma([(acc / 4.0).round() as u8]));
        }
    }
    img.save(path).unwrap();
}

struct Scene {
    dir: PathBuf,
    refs: Vec<(String, Pose)>,
    queries: Vec<(String, Pose)>,
}

fn extractor() -> Extractor {
    Extractor::named(
        "sift",
        &ExtractorSettings {
            max_keypoints: 1500,
            ..Default::default()
        },
    )
    .unwrap()
}

/// Renders the views and writes the reference model (every reference keypoint on the plane a
/// 3-D point of its own).
fn build(name: &str) -> Scene {
    let dir = std::env::temp_dir().join(format!("cgnn-localize-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for d in ["images", "queries", "model"] {
        std::fs::create_dir_all(dir.join(d)).unwrap();
    }
    let b = blobs();
    let mut refs = Vec::new();
    for k in 0..6 {
        let a = k as f64 * 1.05;
        let centre = [1.6 * a.cos(), 1.6 * a.sin(), -4.0];
        refs.push((format!("ref{k}.png"), look_at(centre, [0.0, 0.0, 0.0])));
    }
    let queries = vec![
        (
            "q0.png".to_string(),
            look_at([0.9, -0.6, -3.6], [0.2, 0.1, 0.0]),
        ),
        (
            "q1.png".to_string(),
            look_at([-1.0, 1.1, -4.3], [-0.1, 0.2, 0.0]),
        ),
    ];
    for (n, p) in &refs {
        render(p, &b, &dir.join("images").join(n));
    }
    for (n, p) in &queries {
        render(p, &b, &dir.join("queries").join(n));
    }
    let x = extractor();
    let mut rec = Reconstruction::default();
    rec.cameras.insert(1, camera());
    let mut next = 1u64;
    for (id, (n, pose)) in refs.iter().enumerate() {
        let f = x.extract_file(&dir.join("images").join(n)).unwrap();
        let id = id as u32 + 1;
        let mut points2d = Vec::new();
        for (k, kp) in f.keypoints.iter().enumerate() {
            let q = [f64::from(kp[0]) + 0.5, f64::from(kp[1]) + 0.5];
            let pid = on_plane(pose, q).map(|xyz| {
                rec.points3d.insert(
                    next,
                    Point3D {
                        xyz,
                        rgb: [128; 3],
                        error: 0.0,
                        track: vec![(id, k as u32)],
                    },
                );
                next += 1;
                next - 1
            });
            points2d.push(Point2D {
                xy: q,
                point3d_id: pid,
            });
        }
        rec.images.insert(
            id,
            Image {
                qvec: rotation_to_quaternion(&pose.r),
                tvec: pose.t,
                camera_id: 1,
                name: n.clone(),
                points2d,
            },
        );
    }
    colmap_model::write_model(&rec, &dir.join("model"), ModelFormat::Binary).unwrap();
    Scene { dir, refs, queries }
}

fn options(s: &Scene, references: ReferenceSpec, cameras: bool) -> LocalizeOptions {
    LocalizeOptions {
        model: s.dir.join("model"),
        images: s.dir.join("images"),
        queries: s
            .queries
            .iter()
            .map(|(n, _)| Query {
                name: n.clone(),
                path: s.dir.join("queries").join(n),
                camera: cameras.then(camera),
            })
            .collect(),
        features: extractor(),
        matcher_label: "nn".into(),
        references,
        pose: AbsolutePoseOptions::default(),
        covisibility: false,
        out: s.dir.join("results.txt"),
        work: s.dir.join("work"),
        shard: (0, 1),
        save_correspondences: false,
        gate: Default::default(),
        turns: 1,
    }
}

/// name -> pose of a results file.
fn results(path: &Path) -> BTreeMap<String, Pose> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let t: Vec<&str> = l.split_whitespace().collect();
            assert_eq!(t.len(), 8, "{l}");
            let v: Vec<f64> = t[1..].iter().map(|s| s.parse().unwrap()).collect();
            let r = quaternion_to_rotation([v[0], v[1], v[2], v[3]]);
            (
                t[0].to_string(),
                Pose {
                    r,
                    t: [v[4], v[5], v[6]],
                },
            )
        })
        .collect()
}

#[test]
fn localizes_held_out_views_of_a_procedural_scene() {
    let s = build("e2e");
    let matcher = clustergnn::matchers::load("nn", &Default::default()).unwrap();
    let o = options(
        &s,
        ReferenceSpec::Retrieval {
            k: 3,
            vocabulary: None,
        },
        true,
    );
    let summary = localize::localize(&o, matcher.as_ref(), |_, _| {}).unwrap();
    assert_eq!(
        (summary.processed, summary.localized, summary.failed),
        (2, 2, 0)
    );
    let got = results(&o.out);
    for (n, truth) in &s.queries {
        let p = &got[n];
        let (c, ct) = (camera_center(p), camera_center(truth));
        let d = ((c[0] - ct[0]).powi(2) + (c[1] - ct[1]).powi(2) + (c[2] - ct[2]).powi(2)).sqrt();
        let rot = rotation_error_deg(&p.r, &truth.r);
        assert!(rot < 0.5 && d < 0.03, "{n}: {rot} deg, {d} units off");
    }
    // The log names the retrieved images and the stage times.
    let log = std::fs::read_to_string(localize::log_path(&o.out)).unwrap();
    assert_eq!(log.lines().count(), 2);
    let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    assert_eq!(first["retrieved"].as_array().unwrap().len(), 3);
    assert_eq!(first["intrinsics"], "given");
    assert!(first["inliers"].as_u64().unwrap() >= 20);
    // A rerun does nothing and writes the same bytes.
    let before = std::fs::read(&o.out).unwrap();
    let again = localize::localize(&o, matcher.as_ref(), |_, _| {}).unwrap();
    assert_eq!((again.processed, again.skipped), (0, 2));
    assert_eq!(std::fs::read(&o.out).unwrap(), before);
    // Asked for the correspondences, a rerun redoes the queries that have none saved; the saved
    // 2D-3D give the logged pose again, and then a rerun is done.
    let mut o = o;
    o.save_correspondences = true;
    let saving = localize::localize(&o, matcher.as_ref(), |_, _| {}).unwrap();
    assert_eq!((saving.processed, saving.skipped), (2, 0));
    assert_eq!(std::fs::read(&o.out).unwrap(), before);
    let rec = colmap_model::read_model(&o.model).unwrap();
    let logged: Vec<serde_json::Value> = std::fs::read_to_string(localize::log_path(&o.out))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    for (n, _) in &s.queries {
        let file = localize::correspondences_file(&o.work, n);
        let c: localize::SavedCorrespondences =
            serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
        let r = logged.iter().find(|r| r["name"] == n.as_str()).unwrap();
        assert_eq!(
            c.points2d.len() as u64,
            r["correspondences"].as_u64().unwrap()
        );
        assert_eq!(c.points3d.len(), c.point3d_ids.len());
        for (x, id) in c.points3d.iter().zip(&c.point3d_ids) {
            assert_eq!(&rec.points3d[id].xyz, x);
        }
        let cam = Camera {
            model: clustergnn::geometry::CameraModel::from_name(&c.camera_model).unwrap(),
            width: c.width,
            height: c.height,
            params: c.camera_params.clone(),
        };
        let est = clustergnn::geometry::absolute_pose(
            &c.points2d,
            &c.points3d,
            &cam,
            &AbsolutePoseOptions::default(),
        )
        .unwrap()
        .unwrap();
        assert_eq!(est.num_inliers as u64, r["inliers"].as_u64().unwrap());
        assert!(rotation_error_deg(&est.pose.r, &results(&o.out)[n].r) < 1e-9);
    }
    let again = localize::localize(&o, matcher.as_ref(), |_, _| {}).unwrap();
    assert_eq!((again.processed, again.skipped), (0, 2));
    // A query whose content changed is redone (here: replaced by a reference view, so that its
    // pose becomes that reference's).
    std::fs::copy(s.dir.join("images/ref2.png"), s.dir.join("queries/q1.png")).unwrap();
    let redo = localize::localize(&o, matcher.as_ref(), |_, _| {}).unwrap();
    assert_eq!((redo.processed, redo.skipped), (1, 1));
    let p = &results(&o.out)["q1.png"];
    assert!(rotation_error_deg(&p.r, &s.refs[2].1.r) < 0.5);
    // Without given intrinsics: hloc's guess, recorded as such (the pose is still found,
    // with the wrong focal length).
    let mut o2 = options(
        &s,
        ReferenceSpec::Retrieval {
            k: 3,
            vocabulary: None,
        },
        false,
    );
    o2.out = s.dir.join("guess.txt");
    localize::localize(&o2, matcher.as_ref(), |_, _| {}).unwrap();
    let log = std::fs::read_to_string(localize::log_path(&o2.out)).unwrap();
    assert!(log.contains("\"intrinsics\":\"guess\""), "{log}");
    std::fs::remove_dir_all(&s.dir).ok();
}

#[test]
fn bad_inputs_get_errors_or_not_localized_lines() {
    let s = build("bad");
    let matcher = clustergnn::matchers::load("nn", &Default::default()).unwrap();
    // An output over an input is refused, and the input is intact.
    let mut o = options(
        &s,
        ReferenceSpec::Retrieval {
            k: 2,
            vocabulary: None,
        },
        true,
    );
    o.out = s.dir.join("queries/q0.png");
    let before = std::fs::read(&o.out).unwrap();
    let e = localize::localize(&o, matcher.as_ref(), |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("is an input"), "{e}");
    assert_eq!(std::fs::read(&o.out).unwrap(), before);
    // A pairs file with no pair for q1: q1 is not localized (no line), q0 is.
    let pairs = s.dir.join("pairs.txt");
    std::fs::write(&pairs, "q0.png ref0.png\nq0.png ref1.png\n").unwrap();
    let o = options(&s, ReferenceSpec::Pairs(pairs.clone()), true);
    let r = localize::localize(&o, matcher.as_ref(), |_, _| {}).unwrap();
    assert_eq!((r.localized, r.failed), (1, 1));
    let got = results(&o.out);
    assert!(got.contains_key("q0.png") && !got.contains_key("q1.png"));
    let log = std::fs::read_to_string(localize::log_path(&o.out)).unwrap();
    assert!(log.contains("no reference image retrieved"), "{log}");
    // A pair naming an image the model lacks.
    std::fs::write(&pairs, "q0.png nothere.png\n").unwrap();
    let e = localize::localize(&o, matcher.as_ref(), |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("nothere.png") && e.contains("not an image of the model"),
        "{e}"
    );
    // Features that are not the model's 2-D points (other settings than the model's).
    std::fs::write(&pairs, "q0.png ref0.png\n").unwrap();
    let mut o = options(&s, ReferenceSpec::Pairs(pairs.clone()), true);
    o.features = Extractor::named(
        "sift",
        &ExtractorSettings {
            max_keypoints: 50,
            ..Default::default()
        },
    )
    .unwrap();
    o.work = s.dir.join("work50");
    let e = localize::localize(&o, matcher.as_ref(), |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("not the model's") && e.contains("ref0.png"),
        "{e}"
    );
    // A model folder missing a file.
    std::fs::remove_file(s.dir.join("model/images.bin")).unwrap();
    let o = options(&s, ReferenceSpec::Pairs(pairs), true);
    let e = localize::localize(&o, matcher.as_ref(), |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("images.bin"), "{e}");
    std::fs::remove_dir_all(&s.dir).ok();
}

/// Every file under `dir` (recursively) whose name marks a temporary file of ours.
fn temporaries(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p
                .file_name()
                .is_some_and(|n| n.to_string_lossy().contains(".tmp"))
            {
                out.push(p);
            }
        }
    }
    out
}

/// `clustergnn localize` killed (SIGKILL) at several moments, then run to the end: no
/// temporary file is left, and the results are byte-identical to an uninterrupted run's.
/// `clustergnn localize` of the scene in `d` (its model, images and `queries.txt`) into `out`:
/// SIFT, nearest-neighbour matching, 3 retrieved references.
fn localize_command(d: &Path, out: &Path) -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_clustergnn"));
    c.args(["localize", "--matcher", "nn", "--features", "sift"])
        .args(["--max-keypoints", "1500", "--retrieval", "3", "--model"])
        .arg(d.join("model"))
        .arg("--images")
        .arg(d.join("images"))
        .arg("--queries")
        .arg(d.join("queries.txt"))
        .arg("--out")
        .arg(out);
    c
}

#[test]
fn a_killed_localize_resumes_to_the_same_results() {
    let s = build("kill");
    // Eight queries: the two views under four names each, with their camera in the list.
    let cam = camera();
    let mut list = String::new();
    for k in 0..4 {
        for (n, _) in &s.queries {
            let name = format!("{k}-{n}");
            std::fs::copy(
                s.dir.join("queries").join(n),
                s.dir.join("queries").join(&name),
            )
            .unwrap();
            list += &format!(
                "queries/{name} SIMPLE_PINHOLE {} {} {} {} {}\n",
                cam.width, cam.height, cam.params[0], cam.params[1], cam.params[2]
            );
        }
    }
    std::fs::write(s.dir.join("queries.txt"), list).unwrap();
    let run = |out: &str| {
        let mut c = localize_command(&s.dir, &s.dir.join(out));
        c.stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null());
        c
    };
    let status = run("clean.txt").status().unwrap();
    assert!(status.success());
    for wait_ms in [150, 400, 800, 1500, 2500] {
        let mut child = run("killed.txt").spawn().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(wait_ms));
        let _ = child.kill();
        let _ = child.wait();
    }
    assert!(run("killed.txt").status().unwrap().success());
    assert_eq!(temporaries(&s.dir), Vec::<PathBuf>::new());
    let clean = std::fs::read(s.dir.join("clean.txt")).unwrap();
    assert_eq!(clean.iter().filter(|&&b| b == b'\n').count(), 8);
    assert_eq!(std::fs::read(s.dir.join("killed.txt")).unwrap(), clean);
    std::fs::remove_dir_all(&s.dir).ok();
}

#[test]
fn localize_never_replaces_its_inputs_or_a_file_of_the_user_s() {
    let s = build("outputs");
    let cam = camera();
    let list: String = s
        .queries
        .iter()
        .map(|(n, _)| {
            format!(
                "queries/{n} SIMPLE_PINHOLE {} {} {} {} {}\n",
                cam.width, cam.height, cam.params[0], cam.params[1], cam.params[2]
            )
        })
        .collect();
    let d = &s.dir;
    std::fs::write(d.join("queries.txt"), &list).unwrap();
    let run = |out: &Path, extra: &[&str]| localize_command(d, out).args(extra).output().unwrap();
    // Onto the query list: refused, the list unchanged.
    let o = run(&d.join("queries.txt"), &[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("is an input"), "{err}");
    assert_eq!(
        std::fs::read_to_string(d.join("queries.txt")).unwrap(),
        list
    );
    // Onto a file of the user's: refused unless --overwrite, the file unchanged.
    let mine = d.join("mine.txt");
    std::fs::write(&mine, "my notes\n").unwrap();
    let o = run(&mine, &[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("not written by clustergnn"), "{err}");
    assert_eq!(std::fs::read_to_string(&mine).unwrap(), "my notes\n");
    // A results file of the same format that localize did not write (no log of its records
    // beside it) is the user's too.
    let theirs = d.join("theirs.txt");
    std::fs::write(&theirs, "q.png 1 0 0 0 0 0 0\n").unwrap();
    assert!(!run(&theirs, &[]).status.success());
    assert_eq!(
        std::fs::read_to_string(&theirs).unwrap(),
        "q.png 1 0 0 0 0 0 0\n"
    );
    // A work folder that is a file: named as such, the file unchanged.
    let o = run(&d.join("r.txt"), &["--work", mine.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("is a file, not a folder"), "{err}");
    assert_eq!(std::fs::read_to_string(&mine).unwrap(), "my notes\n");
    // With --overwrite it is replaced; then the run's own results are resumed without it.
    assert!(run(&mine, &["--overwrite"]).status.success());
    let first = std::fs::read_to_string(&mine).unwrap();
    assert!(first.lines().count() >= 1, "{first}");
    let again = run(&mine, &[]);
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    assert_eq!(std::fs::read_to_string(&mine).unwrap(), first);
    std::fs::remove_dir_all(d).ok();
}

/// The record of query `name` in the log of `out`.
fn logged(out: &Path, name: &str) -> serde_json::Value {
    std::fs::read_to_string(localize::log_path(out))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .find(|r| r["name"] == name)
        .unwrap_or_else(|| panic!("no record of {name}"))
}

#[test]
fn a_pose_that_means_nothing_is_not_reported() {
    let s = build("gate");
    let matcher = clustergnn::matchers::load("nn", &Default::default()).unwrap();
    let pairs = s.dir.join("pairs.txt");
    let mut lines = String::new();
    for q in [
        "q0.png",
        "q1.png",
        "other.png",
        "thumb.png",
        "scaled.png",
        "turned.png",
    ] {
        for r in ["ref0.png", "ref1.png", "ref2.png"] {
            lines += &format!("{q} {r}\n");
        }
    }
    std::fs::write(&pairs, lines).unwrap();
    // A photo of another place: another texture, seen as q0 sees the scene's.
    let b: Vec<_> = blobs().iter().map(|&(x, y, r, a)| (y, -x, r, -a)).collect();
    render(&s.queries[0].1, &b, &s.dir.join("queries/other.png"));
    // A 16 x 12 thumbnail of q0, with no intrinsics.
    let q0 = image::open(s.dir.join("queries/q0.png")).unwrap();
    q0.resize_exact(16, 12, image::imageops::FilterType::Triangle)
        .save(s.dir.join("queries/thumb.png"))
        .unwrap();
    for n in ["scaled.png", "turned.png"] {
        std::fs::copy(s.dir.join("queries/q0.png"), s.dir.join("queries").join(n)).unwrap();
    }
    let mut o = options(&s, ReferenceSpec::Pairs(pairs), true);
    let query = |name: &str, camera: Option<Camera>| Query {
        name: name.into(),
        path: s.dir.join("queries").join(name),
        camera,
    };
    // The camera of half-size images (rescaled), and one of another aspect ratio.
    let full = camera();
    let mut half = full.clone();
    (half.width, half.height) = (u64::from(W) / 2, u64::from(H) / 2);
    half.params = full.params.iter().map(|v| v / 2.0).collect();
    let mut turned = full.clone();
    (turned.width, turned.height) = (u64::from(H), u64::from(W));
    o.queries.extend([
        query("other.png", Some(full.clone())),
        query("thumb.png", None),
        query("scaled.png", Some(half)),
        query("turned.png", Some(turned)),
    ]);
    // With the gate open, the unrelated photo gets the estimator's pose...
    o.gate = localize::PoseGate {
        min_inliers: 0,
        min_inlier_ratio: 0.0,
    };
    o.out = s.dir.join("open.txt");
    localize::localize(&o, matcher.as_ref(), |_, _| {}).unwrap();
    let other = logged(&o.out, "other.png");
    let (inliers, all) = (
        other["inliers"].as_u64().unwrap(),
        other["correspondences"].as_u64().unwrap(),
    );
    let true_q = logged(&o.out, "q0.png");
    assert!(
        true_q["inliers"].as_u64().unwrap() > 100 && inliers < 30 && inliers * 4 < all,
        "true {true_q}, other {other}"
    );
    // ...which the default gate refuses, with the reason; the true queries keep theirs.
    o.gate = localize::PoseGate::default();
    o.out = s.dir.join("results.txt");
    let r = localize::localize(&o, matcher.as_ref(), |_, _| {}).unwrap();
    let got = results(&o.out);
    assert_eq!(
        got.keys().map(String::as_str).collect::<Vec<_>>(),
        ["q0.png", "q1.png", "scaled.png"],
        "{r:?}"
    );
    let reason = |n: &str| {
        logged(&o.out, n)["reason"]
            .as_str()
            .unwrap_or("")
            .to_string()
    };
    let why = reason("other.png");
    assert!(
        why.contains(&format!("{inliers} inliers among {all}")) && why.contains("min_inlier"),
        "{why}"
    );
    assert!(
        reason("thumb.png").contains("16 x 12 pixels") && reason("thumb.png").contains("threshold"),
        "{}",
        reason("thumb.png")
    );
    let why = reason("turned.png");
    assert!(
        why.contains("300 x 400") && why.contains("not a scaled copy"),
        "{why}"
    );
    // The camera of half-size images, rescaled, is the full camera: the same pose as q0's.
    let scaled = logged(&o.out, "scaled.png");
    let params: Vec<f64> = serde_json::from_value(scaled["camera_params"].clone()).unwrap();
    assert_eq!(params, full.params);
    assert!(rotation_error_deg(&got["scaled.png"].r, &got["q0.png"].r) < 1e-9);
    // A gate above the true queries' inliers refuses them too, naming the option.
    o.gate.min_inliers = 1_000_000;
    o.out = s.dir.join("strict.txt");
    let r = localize::localize(&o, matcher.as_ref(), |_, _| {}).unwrap();
    assert_eq!(r.localized, 0);
    assert!(reason_in(&o.out, "q0.png").contains("fewer than the 1000000"));
    assert_eq!(std::fs::read_to_string(&o.out).unwrap(), "");
    std::fs::remove_dir_all(&s.dir).ok();
}

fn reason_in(out: &Path, name: &str) -> String {
    logged(out, name)["reason"]
        .as_str()
        .unwrap_or("")
        .to_string()
}

#[test]
fn a_corrupt_model_and_a_concurrent_run_with_other_settings_are_named() {
    let s = build("claims");
    let matcher = clustergnn::matchers::load("nn", &Default::default()).unwrap();
    let retrieval = ReferenceSpec::Retrieval {
        k: 2,
        vocabulary: None,
    };
    // Another run holds the work folder with other localization settings: refused, nothing
    // written.
    let o = options(&s, retrieval.clone(), true);
    let other =
        clustergnn::io::WriterLock::acquire(&o.work, &[("localization", "another threshold")])
            .unwrap();
    let e = localize::localize(&o, matcher.as_ref(), |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("other localization settings"), "{e}");
    assert!(!o.out.exists());
    drop(other);
    localize::localize(&o, matcher.as_ref(), |_, _| {}).unwrap();
    // A model whose 3-D points are not finite is named corrupt, with the point and field.
    let rec = colmap_model::read_model(&o.model).unwrap();
    let dir = s.dir.join("model");
    let bytes = std::fs::read(dir.join("points3D.bin")).unwrap();
    // write_model refuses such a model, so the file is patched: each point's X after its id.
    let mut patched = bytes;
    let mut at = 8;
    for p in rec.points3d.values() {
        patched[at + 8..at + 16].copy_from_slice(&f64::NAN.to_le_bytes());
        at += 8 + 24 + 3 + 8 + 8 + 8 * p.track.len();
    }
    std::fs::write(dir.join("points3D.bin"), &patched).unwrap();
    let e = localize::localize(&o, matcher.as_ref(), |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("points3D") && e.contains("not finite") && e.contains("corrupt"),
        "{e}"
    );
    std::fs::remove_dir_all(&s.dir).ok();
}
