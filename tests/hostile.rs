//! Hostile inputs against the binary, one test per class of the reliability probe: each asserts a
//! non-zero exit and a message that says what is wrong (never a panic, a hang or a silent
//! success).

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use common::images::{jpeg_with_orientation, save_png, test_homography, texture, warp};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_clustergnn"))
}

/// A fresh folder for one test, removed when the test ends (also when it fails).
fn workdir(tag: &str) -> common::TempDir {
    common::TempDir::new(&format!("hostile-{tag}"))
}

/// Runs `cmd` and asserts exit code 1 (a user error, not a panic's 101) with `needle` in the
/// message.
fn refused(cmd: &mut Command, needle: &str) -> Output {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {err}");
    assert!(err.contains(needle), "`{needle}` not in: {err}");
    assert!(!err.contains("panicked"), "{err}");
    out
}

/// A procedural pair and a homography pairs file naming it.
fn pair_file(dir: &Path) -> PathBuf {
    let img = texture(320, 240, 3);
    save_png(&img, &dir.join("a.png"));
    save_png(
        &warp(&img, &test_homography(), 320, 240),
        &dir.join("b.png"),
    );
    let h = test_homography();
    let nums: Vec<String> = h.iter().flatten().map(|v| format!("{v:.12}")).collect();
    let p = dir.join("pairs.txt");
    std::fs::write(&p, format!("a.png b.png {}\n", nums.join(" "))).unwrap();
    p
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn options_out_of_range_are_refused_before_any_work() {
    let dir = workdir("options");
    let (a, b) = (dir.join("a.png"), dir.join("b.png"));
    save_png(&texture(64, 64, 1), &a);
    save_png(&texture(64, 64, 2), &b);
    let m = |extra: &[&str]| {
        let mut c = bin();
        c.args(["match", s(&a), s(&b)]).args(extra);
        c
    };
    refused(&mut m(&["--threshold", "2"]), "[0, 1)");
    refused(&mut m(&["--threshold", "NaN"]), "[0, 1)");
    refused(&mut m(&["--matcher", "nn", "--ratio", "NaN"]), "(0, 1]");
    refused(
        &mut m(&["--matcher", "nn", "--threshold", "0.2"]),
        "`--threshold` is not one that `nn` takes",
    );
    // SIFT's option, on SIFT (on ALIKED, the default, it is refused as not ALIKED's).
    refused(
        &mut m(&["--features", "sift", "--contrast-threshold", "NaN"]),
        "(0, 1]",
    );
    refused(
        &mut m(&["--features", "sift", "--contrast-threshold", "0"]),
        "(0, 1]",
    );
    refused(
        &mut m(&["--features", "disk", "--contrast-threshold", "0.02"]),
        "option of SIFT",
    );
    // clap's own range checks: exit 2 is clap's usage error, also with a message.
    let out = m(&["--max-keypoints", "0"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--max-keypoints"));
    let out = bin()
        .args(["prepare", "--images", s(&dir), "--out", s(&dir.join("c"))])
        .args(["--size", "0x0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("16..=4096"));
    refused(
        bin()
            .args(["train", "--config", "clustergnn-small", "--cache", s(&dir)])
            .args(["--out", s(&dir.join("run")), "--lr", "NaN"]),
        "--lr NaN",
    );
}

#[test]
fn images_that_would_hang_or_exhaust_memory_are_refused_quickly() {
    let dir = workdir("images");
    let ok = dir.join("ok.png");
    save_png(&texture(64, 64, 1), &ok);
    // A 12000 x 9000 (108 Mpx) image: only its header is read.
    let big = dir.join("big.ppm");
    let mut bytes = b"P6\n12000 9000\n255\n".to_vec();
    bytes.extend(std::iter::repeat_n(0u8, 1000));
    std::fs::write(&big, bytes).unwrap();
    let t = Instant::now();
    refused(bin().args(["match", s(&big), s(&ok)]), "108 Mpx");
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    // A FIFO would block a reader for ever.
    #[cfg(unix)]
    {
        let fifo = dir.join("fifo.png");
        let made = Command::new("mkfifo").arg(&fifo).status();
        if made.is_ok_and(|s| s.success()) {
            refused(
                bin().args(["match", s(&fifo), s(&ok)]),
                "not a regular file",
            );
        }
    }
    refused(
        bin().args(["match", s(&dir.join("missing.png")), s(&ok)]),
        "does not exist",
    );
}

#[test]
fn eval_never_resumes_over_results_it_cannot_trust() {
    let dir = workdir("eval");
    let pairs = pair_file(&dir);
    let out = dir.join("out");
    let eval = |matcher: &str| {
        let mut c = bin();
        c.args(["eval", "--dataset", s(&pairs), "--out", s(&out)])
            .args([
                "--features",
                "sift",
                "--matcher",
                matcher,
                "--max-keypoints",
                "300",
            ]);
        c
    };
    assert!(eval("nn").output().unwrap().status.success());
    // Another matcher over the same results folder: refused, not labelled with the new name.
    refused(&mut eval("clustergnn-sift"), "with matcher `nn`");
    // A result whose match indexes a keypoint that does not exist: refused, not a panic.
    let r = out.join("0.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&r).unwrap()).unwrap();
    v["matches"][0][0] = serde_json::json!(1_000_000);
    std::fs::write(&r, serde_json::to_vec(&v).unwrap()).unwrap();
    refused(&mut eval("nn"), "matches beyond the keypoints");
    // Keypoints at 1e30, one match repeated: refused by `eval` and by `score` alike.
    let good = {
        assert!(eval("nn").arg("--force").output().unwrap().status.success());
        std::fs::read(&r).unwrap()
    };
    type Edit = fn(&mut serde_json::Value);
    let edits: [(&str, Edit); 2] = [
        ("beyond 1000000 px", |v| {
            v["keypoints0"][0][0] = serde_json::json!(1e30)
        }),
        ("matched twice", |v| {
            let first = v["matches"][0].clone();
            let m = v["matches"].as_array_mut().unwrap();
            m.extend(std::iter::repeat_n(first, 500));
            let sc = v["scores"].as_array_mut().unwrap();
            sc.extend(std::iter::repeat_n(serde_json::json!(0.5), 500));
        }),
    ];
    for (needle, edit) in edits {
        let mut v: serde_json::Value = serde_json::from_slice(&good).unwrap();
        edit(&mut v);
        std::fs::write(&r, serde_json::to_vec(&v).unwrap()).unwrap();
        refused(&mut eval("nn"), needle);
        refused(
            bin().args(["score", "--dataset", s(&pairs), "--results", s(&out)]),
            needle,
        );
    }
    // --force recomputes.
    assert!(eval("nn").arg("--force").output().unwrap().status.success());
}

#[test]
fn collection_pairs_of_an_image_with_itself_are_refused_and_repeats_matched_once() {
    let dir = workdir("pairs");
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    let img = texture(200, 150, 4);
    save_png(&img, &images.join("a.png"));
    save_png(
        &warp(&img, &test_homography(), 200, 150),
        &images.join("b.png"),
    );
    let pairs = dir.join("pairs.txt");
    std::fs::write(&pairs, "a.png a.png\n").unwrap();
    let run = |out: &str| {
        let mut c = bin();
        c.args(["match-pairs", "--images", s(&images), "--pairs", s(&pairs)])
            .args(["--out", s(&dir.join(out)), "--matcher", "nn"]);
        c
    };
    refused(&mut run("o1"), "with itself");
    std::fs::write(&pairs, "a.png b.png\nb.png a.png\na.png b.png\n").unwrap();
    let out = run("o2").output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("1 pairs matched"));
    // Exporting (or resuming) with other feature options would pair these match indices with
    // other keypoints: refused.
    let export = |extra: &[&str]| {
        let mut c = bin();
        c.args([
            "export-colmap",
            "--images",
            s(&images),
            "--matches",
            s(&dir.join("o2")),
        ])
        .args(["--database", s(&dir.join("db.sqlite"))])
        .args(extra);
        c
    };
    refused(&mut export(&["--max-keypoints", "100"]), "other features");
    refused(run("o2").args(["--max-keypoints", "100"]), "other features");
    let out = export(&[]).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A record copied under another pair's file name is named, not fed to SQLite; so is a
    // second record of one pair (in the other order).
    let mdir = dir.join("o2/matches");
    let record = mdir.join("a.png__b.png.json");
    let reversed = mdir.join("b.png__a.png.json");
    std::fs::copy(&record, &reversed).unwrap();
    let db = dir.join("db.sqlite");
    let before = std::fs::read(&db).unwrap();
    refused(&mut export(&["--overwrite"]), "a record under another name");
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&record).unwrap()).unwrap();
    let (a, b) = (v["image0"].clone(), v["image1"].clone());
    (v["image0"], v["image1"]) = (b, a);
    let m = &mut v["made_from"];
    let (f0, f1) = (m["features0"].clone(), m["features1"].clone());
    (m["features0"], m["features1"]) = (f1, f0);
    for pair in v["matches"].as_array_mut().unwrap() {
        pair.as_array_mut().unwrap().reverse();
    }
    std::fs::write(&reversed, v.to_string()).unwrap();
    refused(&mut export(&["--overwrite"]), "both hold the matches");
    assert_eq!(std::fs::read(&db).unwrap(), before);
}

#[test]
fn output_paths_are_checked_first_and_os_errors_named_once() {
    let dir = workdir("paths");
    let ok = dir.join("ok.png");
    save_png(&texture(64, 64, 1), &ok);
    let missing = dir.join("no/such/folder/m.json");
    refused(
        bin().args(["match", s(&ok), s(&ok), "--out", s(&missing)]),
        "does not exist",
    );
    let out = refused(
        bin().args([
            "eval",
            "--dataset",
            s(&dir.join("none.txt")),
            "--out",
            s(&dir),
        ]),
        "none.txt",
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.matches("os error").count(), 1, "{err}");
}

#[test]
fn no_output_replaces_an_input_or_a_file_of_the_users() {
    let dir = workdir("over-inputs");
    let pairs = pair_file(&dir);
    let (a, b) = (dir.join("a.png"), dir.join("b.png"));
    let originals = [std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap()];
    let linked = dir.join("linked.png");
    std::fs::hard_link(&a, &linked).unwrap();
    let via_dots = dir.join("sub/../a.png");
    std::fs::create_dir_all(dir.join("sub")).unwrap();
    for (option, path) in [
        ("--out", &a),
        ("--viz", &b),
        ("--out", &linked),
        ("--viz", &via_dots),
    ] {
        // Never, not even when asked to overwrite.
        for extra in [&[][..], &["--overwrite"][..]] {
            refused(
                bin()
                    .args(["match", s(&a), s(&b), option, s(path)])
                    .args(extra),
                "is an input",
            );
        }
    }
    refused(bin().args(["extract", s(&a), "--out", s(&a)]), "`--out` ");
    let unchanged = [std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap()];
    assert!(unchanged == originals, "an input was changed");
    // A file of the user's is replaced only with --overwrite; our own outputs always.
    let notes = dir.join("notes.json");
    std::fs::write(&notes, b"my notes").unwrap();
    refused(
        bin().args(["match", s(&a), s(&b), "--out", s(&notes)]),
        "was not written by clustergnn",
    );
    assert_eq!(std::fs::read(&notes).unwrap(), b"my notes");
    let (m, v) = (dir.join("m.json"), dir.join("v.png"));
    for _ in 0..2 {
        let run = bin()
            .args(["match", s(&a), s(&b), "--out", s(&m), "--viz", s(&v)])
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
    }
    // A picture named as a JPEG would get PNG data: refused, nothing written.
    let jpg = dir.join("v.jpg");
    refused(
        bin().args(["match", s(&a), s(&b), "--viz", s(&jpg)]),
        "name it NAME.png",
    );
    assert!(!jpg.exists());
    let photo = dir.join("photo.png");
    std::fs::copy(&a, &photo).unwrap();
    refused(
        bin().args(["match", s(&a), s(&b), "--viz", s(&photo)]),
        "was not written by clustergnn",
    );
    refused(
        bin().args(["extract", s(&a), "--out", s(&m)]),
        "--overwrite",
    );
    let run = bin()
        .args(["match", s(&a), s(&b), "--out", s(&notes), "--overwrite"])
        .output()
        .unwrap();
    assert!(run.status.success());
    // eval into a folder of the user's: refused before anything is written.
    let theirs = dir.join("theirs");
    std::fs::create_dir_all(&theirs).unwrap();
    std::fs::write(theirs.join("summary.md"), b"# my summary").unwrap();
    refused(
        bin().args(["eval", "--dataset", s(&pairs), "--out", s(&theirs)]),
        "no run.json",
    );
    assert_eq!(
        std::fs::read(theirs.join("summary.md")).unwrap(),
        b"# my summary"
    );
    assert_eq!(std::fs::read_dir(&theirs).unwrap().count(), 1);
    // A run.json of the user's (not an evaluation's) does not make the folder eval's.
    std::fs::write(theirs.join("run.json"), br#"{"my run": 1}"#).unwrap();
    refused(
        bin().args(["eval", "--dataset", s(&pairs), "--out", s(&theirs)]),
        "no run.json of an evaluation",
    );
    assert_eq!(
        std::fs::read(theirs.join("run.json")).unwrap(),
        br#"{"my run": 1}"#
    );
    assert_eq!(
        std::fs::read(theirs.join("summary.md")).unwrap(),
        b"# my summary"
    );
    assert_eq!(std::fs::read_dir(&theirs).unwrap().count(), 2);
}

#[test]
fn values_that_mean_nothing_are_refused_not_ignored() {
    let dir = workdir("values");
    let (a, b) = (dir.join("a.png"), dir.join("b.png"));
    save_png(&texture(64, 64, 1), &a);
    save_png(&texture(64, 64, 2), &b);
    for r in ["1", "8", "31"] {
        refused(
            bin().args(["match", s(&a), s(&b), "--resize", r]),
            "leaves nothing to detect",
        );
    }
    let cache = dir.join("cache");
    let run = bin()
        .args(["prepare", "--images", s(&dir), "--out", s(&cache)])
        .args([
            "--pairs-per-image",
            "1",
            "--size",
            "64x48",
            "--max-keypoints",
            "32",
        ])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let train = |extra: &[&str]| {
        let mut c = bin();
        c.args([
            "train",
            "--config",
            "clustergnn-small",
            "--cache",
            s(&cache),
        ])
        .args(["--out", s(&dir.join("run"))])
        .args(extra);
        c
    };
    refused(&mut train(&["--steps", "0"]), "untrained model");
    refused(&mut train(&["--lr-decay-steps", "0"]), "every N >= 1 steps");
    assert!(!dir.join("run").exists());
    // An option that only means something with another: clap's usage error (exit 2).
    let out = bin()
        .args(["export-colmap", "--images", s(&dir), "--matches", s(&dir)])
        .args(["--database", s(&dir.join("db.db")), "--estimator", "prosac"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--two-view-geometries"), "{err}");
}

#[test]
fn distill_from_weights_of_another_network_names_them() {
    let dir = workdir("init");
    let cache = dir.join("cache");
    std::fs::create_dir_all(&cache).unwrap();
    std::fs::write(
        cache.join("prepare.json"),
        r#"{"kind": "distill", "extractor": "disk"}"#,
    )
    .unwrap();
    let a = dir.join("a.png");
    save_png(&texture(64, 64, 1), &a);
    let feats = dir.join("a.safetensors");
    let run = bin()
        .args(["extract", s(&a), "--out", s(&feats)])
        .output()
        .unwrap();
    assert!(run.status.success());
    refused(
        bin()
            .args([
                "distill",
                "--cache",
                s(&cache),
                "--out",
                s(&dir.join("run")),
            ])
            .args(["--init", s(&feats)]),
        "this is a feature file",
    );
    assert!(!dir.join("run").exists());
}

#[test]
fn degenerate_ground_truth_and_unbounded_configurations_are_refused() {
    use clustergnn::data::pairs::parse_pairs;
    let base = Path::new(".");
    let zero_h = "a.png b.png 0 0 0 0 0 0 0 0 0";
    let e = parse_pairs(zero_h, base, "t").err().unwrap().to_string();
    assert!(e.contains("singular"), "{e}");
    let k = "500 0 320 0 500 240 0 0 1";
    let t = |r: &str| format!("a.png b.png 0 0 {k} {k} {r}");
    let good = t("1 0 0 0.1 0 1 0 0 0 0 1 0 0 0 0 1");
    assert!(parse_pairs(&good, base, "t").is_ok());
    let scaled = t("2 0 0 0.1 0 2 0 0 0 0 2 0 0 0 0 1");
    let e = parse_pairs(&scaled, base, "t").err().unwrap().to_string();
    assert!(e.contains("not a rotation"), "{e}");
    let zero_k = good.replacen("500 0 320", "0 0 320", 1);
    let e = parse_pairs(&zero_k, base, "t").err().unwrap().to_string();
    assert!(e.contains("K0 is not an intrinsic matrix"), "{e}");

    let preset = clustergnn::ModelConfig::preset("clustergnn-small").unwrap();
    let mut c = preset.clone();
    c.dim = 1 << 40;
    assert!(c.validate().err().unwrap().to_string().contains("dim"));
    let mut c = preset.clone();
    c.head = clustergnn::HeadKind::Sinkhorn {
        iterations: 1_000_000_000_000,
    };
    assert!(
        c.validate()
            .err()
            .unwrap()
            .to_string()
            .contains("iterations")
    );
    assert!(
        "sinkhorn:1000000000000"
            .parse::<clustergnn::HeadKind>()
            .is_err()
    );
    // The same through the command line: refused before any allocation or data loading.
    let dir = workdir("config");
    let mut v: serde_json::Value = serde_json::from_str(&preset.to_json()).unwrap();
    v["dim"] = serde_json::json!(1u64 << 40);
    let file = dir.join("huge.json");
    std::fs::write(&file, v.to_string()).unwrap();
    refused(
        bin()
            .args(["train", "--config", s(&file), "--cache", s(&dir)])
            .args(["--out", s(&dir.join("run"))]),
        "dim",
    );
}

#[test]
fn exif_orientation_is_applied_as_opencv_does() {
    let dir = workdir("exif");
    let p = dir.join("rotated.jpg");
    std::fs::write(&p, jpeg_with_orientation(120, 80, 6, false)).unwrap();
    let g = clustergnn::image::load_gray(&p).unwrap();
    assert_eq!(
        (g.width, g.height),
        (80, 120),
        "orientation 6 turns the image by 90 degrees"
    );
    // Ignored on request (the library's flag, and the CLI's, which records it).
    let g = clustergnn::image::load_gray_with(&p, false).unwrap();
    assert_eq!((g.width, g.height), (120, 80));
    let rgb = clustergnn::load_rgb_with(&p, false).unwrap();
    assert_eq!((rgb.width, rgb.height), (120, 80));
    assert_eq!(clustergnn::load_rgb(&p).unwrap().width, 80);
    for (flag, size) in [(None, (80, 120)), (Some("--ignore-exif"), (120, 80))] {
        let out = dir.join(format!("f{}.safetensors", flag.is_some()));
        let mut cmd = bin();
        cmd.args(["extract", s(&p), "--out", s(&out)]);
        cmd.args(flag);
        assert!(cmd.output().unwrap().status.success());
        let (f, meta) = clustergnn::load_features(&out).unwrap();
        assert_eq!(f.image_size, size, "{flag:?}");
        assert_eq!(
            meta["options"].contains("\"apply_exif\":false"),
            flag.is_some()
        );
    }
    std::fs::write(&p, jpeg_with_orientation(120, 80, 1, false)).unwrap();
    let g = clustergnn::image::load_gray(&p).unwrap();
    assert_eq!((g.width, g.height), (120, 80));
}

#[test]
fn cached_features_of_another_extractor_version_are_extracted_again() {
    use clustergnn::features::Extractor;
    use clustergnn::features::sift::SiftOptions;
    let dir = workdir("cache-version");
    let (img, cache) = (dir.join("photo.png"), dir.join("features"));
    let e: Extractor = SiftOptions::default().into();
    save_png(&texture(200, 150, 3), &img);
    let fresh = e.extract_file_cached(&img, Some(&cache)).unwrap();
    let file = std::fs::read_dir(&cache)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let (_, meta) = clustergnn::load_features(&file).unwrap();
    assert_eq!(meta["extractor_version"], e.version());
    assert!(meta["written_by"].starts_with("clustergnn "));
    // The same file as an older SIFT would have written it: other keypoints, version 1.
    let other = e.extract(&texture(200, 150, 4)).unwrap();
    let mut old = meta.clone();
    old.insert("extractor_version".into(), "1".into());
    clustergnn::save_features(&file, &other, &old).unwrap();
    assert_eq!(e.extract_file_cached(&img, Some(&cache)).unwrap(), fresh);
    // Recorded with the right version, the same file would have been served.
    clustergnn::save_features(&file, &other, &meta).unwrap();
    assert_eq!(e.extract_file_cached(&img, Some(&cache)).unwrap(), other);
}

#[test]
fn a_replaced_image_is_extracted_again_not_served_from_the_cache() {
    use clustergnn::features::Extractor;
    use clustergnn::features::sift::SiftOptions;
    let dir = workdir("cache");
    let (img, cache) = (dir.join("photo.png"), dir.join("features"));
    let e: Extractor = SiftOptions::default().into();
    save_png(&texture(200, 150, 1), &img);
    let first = e.extract_file_cached(&img, Some(&cache)).unwrap();
    assert_eq!(e.extract_file_cached(&img, Some(&cache)).unwrap(), first);
    // The same name, other content: the cache entry (keyed by path and options) is stale.
    save_png(&texture(200, 150, 2), &img);
    let second = e.extract_file_cached(&img, Some(&cache)).unwrap();
    assert_ne!(second, first);
    assert_eq!(second, e.extract_file(&img).unwrap());
}

#[test]
fn cached_features_whose_contents_are_impossible_are_extracted_again() {
    let dir = workdir("forged");
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    let img = texture(200, 150, 5);
    save_png(&img, &images.join("a.png"));
    save_png(
        &warp(&img, &test_homography(), 200, 150),
        &images.join("b.png"),
    );
    let out = dir.join("out");
    let run = || {
        let o = bin()
            .args([
                "match-pairs",
                "--images",
                s(&images),
                "--exhaustive",
                "--out",
                s(&out),
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run();
    let file = std::fs::read_dir(out.join("features"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with("a-"))
        .unwrap();
    let original = std::fs::read(&file).unwrap();
    let (f, meta) = clustergnn::features::load_features(&file).unwrap();
    // The metadata intact, the contents impossible: a keypoint outside the image, an all-zero
    // descriptor, no keypoints, every keypoint at one pixel, a score that is not a number.
    // Each is extracted again, the file rewritten as it was.
    let forgeries: [fn(&mut clustergnn::Features); 5] = [
        |f| f.keypoints[0] = [5000.0, 5000.0],
        |f| {
            let d = f.descriptor_dim;
            f.descriptors[..d].iter_mut().for_each(|v| *v = 0.0)
        },
        |f| {
            f.keypoints.clear();
            f.scores.clear();
            f.descriptors.clear();
        },
        |f| f.keypoints.iter_mut().for_each(|k| *k = [10.0, 20.0]),
        |f| f.scores[0] = f32::NAN,
    ];
    for forge in forgeries {
        let mut bad = f.clone();
        forge(&mut bad);
        clustergnn::features::save_features(&file, &bad, &meta).unwrap();
        assert_ne!(std::fs::read(&file).unwrap(), original);
        run();
        assert_eq!(std::fs::read(&file).unwrap(), original);
    }
}

#[test]
fn truncated_jpegs_are_refused_not_half_decoded() {
    let dir = workdir("trunc-jpeg");
    let full = jpeg_with_orientation(120, 80, 1, false);
    let (a, cut) = (dir.join("a.jpg"), dir.join("cut.jpg"));
    std::fs::write(&a, &full).unwrap();
    std::fs::write(&cut, &full[..full.len() * 2 / 3]).unwrap();
    assert!(clustergnn::image::load_gray(&a).is_ok());
    refused(
        bin().args(["match", s(&a), s(&cut), "--out", s(&dir.join("m.json"))]),
        "truncated JPEG",
    );
    // The RGB path (DISK's) refuses it too.
    let e = clustergnn::image::load_rgb(&cut).unwrap_err();
    assert!(e.to_string().contains("truncated JPEG"), "{e}");
}

#[test]
fn retrieval_vocabularies_and_stores_that_are_not_what_they_claim_are_refused() {
    let dir = workdir("retrieval");
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    pair_file(&images);
    std::fs::remove_file(images.join("pairs.txt")).unwrap();
    let run = |vocab: &Path, out: &str| {
        let mut c = bin();
        c.args(["match-pairs", "--images", s(&images), "--retrieval", "1"])
            .args([
                "--features",
                "sift",
                "--vocabulary",
                s(vocab),
                "--out",
                s(&dir.join(out)),
            ]);
        c
    };
    // Not a safetensors file; a truncated vocabulary; weights of a network, not a vocabulary.
    let garbage = dir.join("garbage.safetensors");
    std::fs::write(&garbage, b"\x10\0\0\0\0\0\0\0{\"a\": 1}").unwrap();
    refused(&mut run(&garbage, "o1"), "garbage.safetensors");
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/vlad-sift.safetensors");
    let bytes = std::fs::read(&shipped).unwrap();
    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    refused(&mut run(&cut, "o2"), "cut.safetensors");
    let other = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/clustergnn-disk.safetensors");
    refused(&mut run(&other, "o3"), "not a retrieval vocabulary");
    // A damaged global-descriptor store is an error that says how to recover, not replaced.
    let out = dir.join("o4");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("retrieval.safetensors"), b"damaged").unwrap();
    refused(&mut run(&shipped, "o4"), "delete it");
    // Retrieval with one image: no pairs, no error.
    let one = dir.join("one");
    std::fs::create_dir_all(&one).unwrap();
    std::fs::copy(images.join("a.png"), one.join("a.png")).unwrap();
    let o = bin()
        .args([
            "match-pairs",
            "--images",
            s(&one),
            "--retrieval",
            "3",
            "--out",
        ])
        .arg(dir.join("o5"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("0 pairs"));
}
