//! Commands killed (SIGKILL) at several moments, then run again to the end: no temporary file
//! is left behind, and the outputs are byte-identical to an uninterrupted run's
//! (`localize`'s own kill test is in tests/localize.rs).

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use common::images::{save_png, texture, warp};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_clustergnn"));
    c.stdout(Stdio::null()).stderr(Stdio::null());
    c
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A fresh folder for the test `name` (emptied if an earlier run left it) with [`photos`] in
/// it: the folder and the images' folder.
fn fresh_with_photos(name: &str) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("cgnn-kill-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let images = photos(&dir);
    (dir, images)
}

/// Six procedural views of one texture.
fn photos(dir: &Path) -> PathBuf {
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    let img = texture(400, 300, 17);
    for k in 0..6 {
        let t = k as f64;
        let h = [
            [1.0 + 0.02 * t, 0.03 * t, 4.0 * t],
            [-0.02 * t, 1.0 - 0.01 * t, 3.0 * t],
            [0.00002 * t, 0.0, 1.0],
        ];
        save_png(&warp(&img, &h, 400, 300), &images.join(format!("v{k}.png")));
    }
    images
}

/// Every file under `dir` a killed writer may leave: hidden temporaries, writer claims,
/// journals.
fn leftovers(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()) {
        let name = e.file_name().unwrap().to_string_lossy().to_string();
        if e.is_dir() {
            out.extend(leftovers(&e));
        } else if name.starts_with('.') || name.ends_with("-journal") {
            out.push(e);
        }
    }
    out
}

/// Every file under `dir` by its path relative to it, with its bytes.
fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()) {
        if e.is_dir() {
            out.extend(
                files(&e)
                    .into_iter()
                    .map(|(p, b)| (Path::new(e.file_name().unwrap()).join(p), b)),
            );
        } else {
            out.push((
                PathBuf::from(e.file_name().unwrap()),
                std::fs::read(&e).unwrap(),
            ));
        }
    }
    out.sort();
    out
}

/// Runs `cmd` to the end and returns how long it took.
fn timed(mut cmd: Command) -> Duration {
    let t = std::time::Instant::now();
    assert!(cmd.status().unwrap().success());
    t.elapsed()
}

/// Starts `cmd` and kills it after each of `fractions` of `total` in turn.
fn kill_at(mut cmd: impl FnMut() -> Command, total: Duration, fractions: &[f64]) {
    for &f in fractions {
        let mut child = cmd().spawn().unwrap();
        std::thread::sleep(total.mul_f64(f));
        let _ = child.kill();
        let _ = child.wait();
    }
}

#[test]
fn killed_match_pairs_and_export_colmap_rerun_to_the_same_bytes() {
    let (dir, images) = fresh_with_photos("coll");
    let match_pairs = |out: &Path| {
        let mut c = bin();
        c.args([
            "match-pairs",
            "--images",
            s(&images),
            "--exhaustive",
            "--out",
            s(out),
        ]);
        c
    };
    let export = |out: &Path, db: &Path| {
        let mut c = bin();
        c.args(["export-colmap", "--images", s(&images), "--matches", s(out)])
            .args(["--database", s(db), "--two-view-geometries"]);
        c
    };
    let (clean, killed) = (dir.join("clean"), dir.join("killed"));
    let total = timed(match_pairs(&clean));
    eprintln!("match-pairs: {total:?}");
    kill_at(|| match_pairs(&killed), total, &[0.1, 0.3, 0.5, 0.7, 0.9]);
    assert!(match_pairs(&killed).status().unwrap().success());
    assert_eq!(leftovers(&killed), Vec::<PathBuf>::new());
    assert!(
        files(&killed) == files(&clean),
        "match-pairs: other bytes after the kills"
    );

    let (db_clean, db_killed) = (dir.join("clean.db"), dir.join("killed.db"));
    let total = timed(export(&clean, &db_clean));
    eprintln!("export-colmap: {total:?}");
    kill_at(|| export(&killed, &db_killed), total, &[0.2, 0.5, 0.8]);
    // A kill after the rename leaves a whole database: replace it as a user would.
    let mut again = export(&killed, &db_killed);
    if db_killed.exists() {
        again.arg("--overwrite");
    }
    assert!(again.status().unwrap().success());
    assert_eq!(leftovers(&dir), Vec::<PathBuf>::new());
    assert!(
        std::fs::read(&db_killed).unwrap() == std::fs::read(&db_clean).unwrap(),
        "export-colmap: another database after the kills"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_killed_training_run_resumes_to_the_same_model() {
    let (dir, images) = fresh_with_photos("train");
    let cache = dir.join("cache");
    let prepared = bin()
        .args(["prepare", "--images", s(&images), "--out", s(&cache)])
        .args([
            "--pairs-per-image",
            "2",
            "--size",
            "160x120",
            "--max-keypoints",
            "64",
        ])
        .status()
        .unwrap();
    assert!(prepared.success());
    let train = |out: &Path, resume: bool| {
        let mut c = bin();
        c.args([
            "train",
            "--config",
            "clustergnn-small",
            "--cache",
            s(&cache),
        ])
        .args(["--out", s(out), "--steps", "12", "--batch", "2"])
        .args(["--checkpoint-seconds", "0", "--val-every", "4"]);
        if resume {
            c.arg("--resume");
        }
        c
    };
    let (clean, killed) = (dir.join("clean"), dir.join("killed"));
    let total = timed(train(&clean, false));
    eprintln!("train: {total:?}");
    // The first kill lands before any checkpoint; each later run resumes and is killed again.
    kill_at(
        || train(&killed, killed.join("log.csv").exists()),
        total,
        &[0.05, 0.3, 0.3, 0.3, 0.3],
    );
    let done = train(&killed, killed.join("log.csv").exists())
        .status()
        .unwrap();
    assert!(done.success());
    assert_eq!(leftovers(&killed), Vec::<PathBuf>::new());
    let model = |d: &Path| std::fs::read(d.join("model.safetensors")).unwrap();
    assert!(
        model(&killed) == model(&clean),
        "another model after the kills"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_second_writer_with_other_settings_is_refused_while_the_first_runs() {
    let (dir, images) = fresh_with_photos("two");
    let out = dir.join("out");
    let match_pairs = |matcher: &str| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_clustergnn"));
        c.args([
            "match-pairs",
            "--images",
            s(&images),
            "--exhaustive",
            "--out",
            s(&out),
        ])
        .args(["--features", "sift", "--matcher", matcher])
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
        c
    };
    let first = match_pairs("clustergnn-sift").spawn().unwrap();
    // Until the first has claimed the folder.
    let claimed = || {
        std::fs::read_dir(&out).is_ok_and(|d| {
            d.filter_map(|e| e.ok())
                .any(|e| e.file_name().to_string_lossy().starts_with(".writer-"))
        })
    };
    let t = std::time::Instant::now();
    while !claimed() && t.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let second = match_pairs("nn").output().unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    let first = first.wait_with_output().unwrap();
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    assert_eq!(second.status.code(), Some(1), "{err}");
    assert!(
        err.contains("being written by another run with other matcher settings"),
        "{err}"
    );
    // The folder holds the first run's results only, and no claim.
    assert_eq!(leftovers(&out), Vec::<PathBuf>::new());
    for f in std::fs::read_dir(out.join("matches")).unwrap() {
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(f.unwrap().path()).unwrap()).unwrap();
        assert!(
            v["made_from"]["matcher"]
                .as_str()
                .unwrap()
                .starts_with("clustergnn")
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
