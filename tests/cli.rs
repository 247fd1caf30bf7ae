//! The binary on procedurally generated images: outputs, and errors a user will hit.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::images::{save_png, test_homography, texture, warp};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_clustergnn"))
}

/// Runs `cmd` and asserts that it succeeded (its stderr in the message otherwise).
fn succeeded(cmd: &mut Command) -> std::process::Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn workdir(tag: &str) -> common::TempDir {
    common::TempDir::new(&format!("cli-{tag}"))
}

fn pair(dir: &std::path::Path) -> (PathBuf, PathBuf) {
    let img = texture(400, 300, 5);
    let (a, b) = (dir.join("a.png"), dir.join("b.png"));
    save_png(&img, &a);
    save_png(&warp(&img, &test_homography(), 400, 300), &b);
    (a, b)
}

/// Fraction of the JSON's matches that `h` maps to within `px` pixels.
fn fraction_correct(json: &serde_json::Value, h: &[[f64; 3]; 3], px: f64) -> f64 {
    let point = |v: &serde_json::Value, i: u64| {
        let p = &v[i as usize];
        (p[0].as_f64().unwrap(), p[1].as_f64().unwrap())
    };
    let matches = json["matches"].as_array().unwrap();
    let good = matches
        .iter()
        .filter(|m| {
            let (x, y) = point(&json["keypoints0"], m[0].as_u64().unwrap());
            let (u, v) = point(&json["keypoints1"], m[1].as_u64().unwrap());
            let w = h[2][0] * x + h[2][1] * y + h[2][2];
            let px_ = (h[0][0] * x + h[0][1] * y + h[0][2]) / w;
            let py_ = (h[1][0] * x + h[1][1] * y + h[1][2]) / w;
            (px_ - u).hypot(py_ - v) < px
        })
        .count();
    good as f64 / matches.len().max(1) as f64
}

#[test]
fn match_with_the_shipped_model_writes_correct_matches_and_a_picture() {
    let dir = workdir("match");
    let (a, b) = pair(&dir);
    // Nothing named: the default pipeline (ALIKED-N16 + its shipped default matcher).
    let out = succeeded(
        bin()
            .args(["match", a.to_str().unwrap(), b.to_str().unwrap()])
            .args([
                "--out",
                dir.join("m.json").to_str().unwrap(),
                "--viz",
                dir.join("m.png").to_str().unwrap(),
            ]),
    );
    let summary = String::from_utf8_lossy(&out.stdout);
    assert!(summary.contains("matches"), "{summary}");
    let default =
        clustergnn::matchers::default_for_extractor(clustergnn::features::registry::DEFAULT)
            .unwrap()
            .name;
    assert_eq!(default, "clustergnn-aliked");
    assert!(summary.contains(default), "{summary}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("m.json")).unwrap()).unwrap();
    let matches = json["matches"].as_array().unwrap();
    assert!(matches.len() > 20, "{} matches", matches.len());
    assert_eq!(matches.len(), json["scores"].as_array().unwrap().len());
    let k0 = json["keypoints0"].as_array().unwrap().len();
    assert!(
        matches
            .iter()
            .all(|m| (m[0].as_u64().unwrap() as usize) < k0)
    );
    // The trained model's matches agree with the homography that made the pair.
    let correct = fraction_correct(&json, &test_homography(), 3.0);
    assert!(correct > 0.8, "{correct} of the matches within 3 px");
    let png = image::open(dir.join("m.png")).unwrap();
    assert_eq!((png.width(), png.height()), (800, 300));
    // Not blank: the picture has coloured (match line) pixels.
    let rgb = png.to_rgb8();
    assert!(rgb.pixels().any(|p| p[0] != p[1] || p[1] != p[2]));
}

#[test]
fn match_timings_list_each_stage_once_with_its_calls() {
    let dir = workdir("timings");
    let (a, b) = pair(&dir);
    let out = succeeded(bin().args([
        "match",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--timings",
    ]));
    let text = String::from_utf8_lossy(&out.stdout);
    // label -> (seconds, calls), for the table's lines.
    let rows: Vec<(String, f64, u32)> = text
        .lines()
        .skip_while(|l| !l.starts_with("stage"))
        .skip(1)
        .map(|l| {
            // The label fills the first 38 columns; then seconds, calls, share, peak.
            let (label, rest) = l.split_at(38);
            let f: Vec<&str> = rest.split_whitespace().collect();
            (
                label.trim_end().to_string(),
                f[0].parse().unwrap(),
                f[1].parse().unwrap(),
            )
        })
        .collect();
    let get = |label: &str| {
        rows.iter()
            .find(|r| r.0 == label)
            .unwrap_or_else(|| panic!("no `{label}` in\n{text}"))
            .clone()
    };
    // Two images, each decoded and run through the network once; one matcher call.
    assert_eq!(get("  decode").2, 2, "{text}");
    assert_eq!(get("  resize").2, 2, "{text}");
    assert_eq!(get("    block1").2, 2, "{text}");
    assert_eq!(get("features").2, 1, "{text}");
    assert_eq!(get("matching").2, 1, "{text}");
    // The extractor's weights load first; the matcher's while the images are decoded.
    assert_eq!(get("load models").2, 1, "{text}");
    assert_eq!(get("  load models").2, 1, "{text}");
    // A stage holds its sub-stages' time.
    let aliked = get("  aliked").1;
    let parts: f64 = ["block1", "block2", "block3", "block4", "descriptors"]
        .iter()
        .map(|s| get(&format!("    {s}")).1)
        .sum();
    assert!(
        parts <= aliked + 1e-3 && aliked <= get("features").1 + 1e-3,
        "{text}"
    );
    // Without the flag, no table.
    let plain = bin()
        .args(["match", a.to_str().unwrap(), b.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!String::from_utf8_lossy(&plain.stdout).contains("stage"));
}

/// `match --rotations 4` on a pair whose second image is turned by half a turn: the search
/// finds the turn, says so, records it, and the matches (image 1's keypoints in the turned
/// file's own pixels) follow the homography composed with the turn, as the upright pair's do.
#[test]
fn match_with_rotations_finds_a_half_turn_and_keeps_the_file_s_pixels() {
    use clustergnn::image::turn::Turn;
    let dir = workdir("rotations");
    let img = texture(400, 300, 5);
    let h = test_homography();
    let (a, b) = (dir.join("a.png"), dir.join("b-turned.png"));
    save_png(&img, &a);
    save_png(&warp(&img, &h, 400, 300).quarter_turned(2), &b);
    let run = |extra: &[&str], out: &str| {
        succeeded(
            bin()
                .args(["match", a.to_str().unwrap(), b.to_str().unwrap()])
                .args(["--out", dir.join(out).to_str().unwrap()])
                .args(extra),
        )
    };
    let upright = run(&[], "upright.json");
    let searched = run(&["--rotations", "4"], "searched.json");
    let said = String::from_utf8_lossy(&searched.stdout);
    assert!(said.contains("image 1 turned 180 degrees"), "{said}");
    assert!(!String::from_utf8_lossy(&upright.stdout).contains("turned"));
    let read = |f: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.join(f)).unwrap()).unwrap()
    };
    let (u, r) = (read("upright.json"), read("searched.json"));
    assert_eq!(r["turn_degrees"].as_f64(), Some(180.0));
    assert!(u.get("turn_degrees").is_none());
    // The truth from image 0 to the turned file: the warp, then the half turn.
    let t = Turn::new(180.0, (400, 300));
    let (o, x, y) = (
        t.forward([0.0, 0.0]),
        t.forward([1.0, 0.0]),
        t.forward([0.0, 1.0]),
    );
    let turn = [
        [(x[0] - o[0]) as f64, (y[0] - o[0]) as f64, o[0] as f64],
        [(x[1] - o[1]) as f64, (y[1] - o[1]) as f64, o[1] as f64],
        [0.0, 0.0, 1.0],
    ];
    let truth = clustergnn::geometry::mat_mul(&turn, &h);
    let correct = fraction_correct(&r, &truth, 3.0);
    let n = r["matches"].as_array().unwrap().len();
    assert!(
        n > 100 && correct > 0.8,
        "{n} matches, {correct} within 3 px"
    );
    assert!(
        fraction_correct(&u, &truth, 3.0) * (u["matches"].as_array().unwrap().len() as f64) < 20.0
    );
    // Counts the search cannot run are refused before any work.
    let (a, b) = (a.to_str().unwrap(), b.to_str().unwrap());
    fails_with(
        &["match", a, b, "--rotations", "0"],
        1,
        "rotations must be in 1..=36",
    );
    fails_with(
        &["match", a, b, "--rotations", "37"],
        1,
        "rotations must be in 1..=36",
    );
}

fn fails_with(args: &[&str], code: i32, needle: &str) {
    let out = bin().args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{args:?}: {err}");
    assert!(err.contains(needle), "{args:?}: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn user_errors_are_messages_with_exit_code_1() {
    let dir = workdir("errors");
    let (a, _) = pair(&dir);
    let a = a.to_str().unwrap();
    fails_with(&["match", a, "/nonexistent/x.png"], 1, "does not exist");
    let bad = dir.join("bad.png");
    std::fs::write(&bad, b"garbage").unwrap();
    fails_with(&["match", a, bad.to_str().unwrap()], 1, "cannot decode");
    let model = dir.join("bad.safetensors");
    std::fs::write(&model, b"garbage").unwrap();
    fails_with(
        &["match", a, a, "--matcher", model.to_str().unwrap()],
        1,
        "not a safetensors file",
    );
    fails_with(&["match", a, a, "--matcher", "nope"], 1, "unknown matcher");
    fails_with(&["match", a, a, "--ratio", "0.8"], 1, "--ratio");
    // An output that cannot be written is a user error naming the path.
    fails_with(
        &["match", a, a, "--out", "/nonexistent-dir/m.json"],
        1,
        "/nonexistent-dir/m.json",
    );
    let pairs = dir.join("pairs.txt");
    std::fs::write(&pairs, "a.png b.png 1 0 0\n").unwrap();
    fails_with(
        &[
            "eval",
            "--dataset",
            pairs.to_str().unwrap(),
            "--out",
            dir.join("r").to_str().unwrap(),
        ],
        1,
        "line 1",
    );
    // localize: a model folder that is not one, a bad threshold.
    let q = dir.to_str().unwrap();
    let res = dir.join("loc.txt");
    let res = res.to_str().unwrap();
    let loc = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = [
            "localize",
            "--model",
            q,
            "--images",
            q,
            "--queries",
            q,
            "--out",
            res,
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let args = loc(&[]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    fails_with(&args, 1, "not a COLMAP sparse model");
    let args = loc(&["--threshold-px=-3"]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    fails_with(&args, 1, "positive number of pixels");
    assert!(!std::path::Path::new(res).exists());
    std::fs::write(&pairs, "a.png missing.png 1 0 0 0 1 0 0 0 1\n").unwrap();
    fails_with(
        &[
            "eval",
            "--dataset",
            pairs.to_str().unwrap(),
            "--out",
            dir.join("r").to_str().unwrap(),
        ],
        1,
        "does not exist",
    );
}

#[test]
fn eval_resumes_and_scores_a_known_homography() {
    let dir = workdir("eval");
    let (a, b) = pair(&dir);
    let h = test_homography();
    let line = format!(
        "{} {} {}\n",
        a.file_name().unwrap().to_str().unwrap(),
        b.file_name().unwrap().to_str().unwrap(),
        h.iter()
            .flatten()
            .map(|v| v.to_string())
            .collect::<Vec<_>>()
            .join(" ")
    );
    std::fs::write(dir.join("pairs.txt"), line).unwrap();
    let run = || {
        bin()
            .args([
                "eval",
                "--dataset",
                dir.join("pairs.txt").to_str().unwrap(),
                "--matcher",
                "nn",
                "--ratio",
                "0.8",
            ])
            .args(["--out", dir.join("res").to_str().unwrap()])
            .output()
            .unwrap()
    };
    let out = run();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("res/summary.json")).unwrap()).unwrap();
    // A synthetic warp is recovered to within 3 px.
    assert!(s["per_pair"][0]["error"].as_f64().unwrap() < 3.0, "{s}");
    assert!(dir.join("res/summary.md").exists());
    // Resume: an existing per-pair file is used as it is (here, emptied of its matches)...
    let mut r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("res/0.json")).unwrap()).unwrap();
    r["matches"] = serde_json::json!([]);
    r["scores"] = serde_json::json!([]);
    std::fs::write(dir.join("res/0.json"), serde_json::to_vec(&r).unwrap()).unwrap();
    assert!(run().status.success());
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("res/summary.json")).unwrap()).unwrap();
    assert_eq!(s["mean_matches"].as_f64().unwrap(), 0.0);
    assert!(
        s["per_pair"][0]["error"].is_null(),
        "no matches is a failed (infinite) estimate"
    );
    // ...unless --force.
    let out = bin()
        .args([
            "eval",
            "--dataset",
            dir.join("pairs.txt").to_str().unwrap(),
            "--matcher",
            "nn",
            "--ratio",
            "0.8",
            "--force",
        ])
        .args(["--out", dir.join("res").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success());
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("res/summary.json")).unwrap()).unwrap();
    assert!(s["mean_matches"].as_f64().unwrap() > 20.0);
}

#[test]
fn pretrained_networks_that_are_missing_say_how_to_fetch_them() {
    let dir = workdir("fetch");
    let (a, b) = pair(&dir);
    for args in [
        vec!["--features", "disk", "--matcher", "nn"],
        vec!["--features", "disk", "--matcher", "lightglue-disk"],
    ] {
        let out = bin()
            .env("CLUSTERGNN_MODELS", dir.join("empty"))
            .args(["match", a.to_str().unwrap(), b.to_str().unwrap()])
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains("scripts/fetch-weights.sh"), "{err}");
    }
    // A built-in matcher on features it was not trained for is refused before any work.
    let out = bin()
        .args(["match", a.to_str().unwrap(), b.to_str().unwrap()])
        .args(["--matcher", "lightglue-disk"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("`--features` (`disk`)"));
    let out = bin()
        .args(["match", a.to_str().unwrap(), b.to_str().unwrap()])
        .args(["--matcher", "nn", "--dense"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
}

#[test]
fn score_of_eval_results_reproduces_the_eval_summary() {
    let dir = workdir("score");
    pair(&dir); // a.png and b.png, named by the pairs file
    let h = test_homography();
    let flat: Vec<String> = h.iter().flatten().map(|v| format!("{v}")).collect();
    let pairs = dir.join("pairs.txt");
    std::fs::write(
        &pairs,
        format!("a.png b.png {}\nb.png a.png {}\n", flat.join(" "), {
            let hi = clustergnn::geometry::invert(&h).unwrap();
            hi.iter()
                .flatten()
                .map(|v| format!("{v}"))
                .collect::<Vec<_>>()
                .join(" ")
        }),
    )
    .unwrap();
    let out = dir.join("eval");
    let st = bin()
        .args([
            "eval",
            "--dataset",
            pairs.to_str().unwrap(),
            "--matcher",
            "nn",
        ])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let read = |p: PathBuf| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let evaluated = read(out.join("summary.json"));
    std::fs::remove_file(out.join("summary.json")).unwrap();
    let st = bin()
        .args([
            "score",
            "--dataset",
            pairs.to_str().unwrap(),
            "--label",
            "nn",
        ])
        .args(["--results", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    assert_eq!(read(out.join("summary.json")), evaluated);
    // Every estimator finds the procedural pair's homography; one that is not the default
    // is named in the label.
    for (estimator, label) in [
        ("ransac", "nn [ransac]"),
        ("lo-ransac", "nn"),
        ("prosac", "nn [prosac]"),
    ] {
        let st = bin()
            .args([
                "score",
                "--dataset",
                pairs.to_str().unwrap(),
                "--label",
                "nn",
            ])
            .args(["--results", out.to_str().unwrap(), "--estimator", estimator])
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        let s = read(out.join("summary.json"));
        assert_eq!(s["matcher"], label);
        for p in s["per_pair"].as_array().unwrap() {
            let e = p["error"].as_f64().unwrap();
            assert!(e < 3.0, "{estimator}: corner error {e}");
        }
    }
    let score = |dataset: &Path, results: &Path| {
        bin()
            .args(["score", "--dataset", dataset.to_str().unwrap()])
            .args(["--results", results.to_str().unwrap()])
            .output()
            .unwrap()
    };
    // Against a pairs file that is not the one eval made them for (pose pairs of the same
    // images): refused, naming it, and the summaries unchanged.
    let summary = std::fs::read(out.join("summary.md")).unwrap();
    let k = "100 0 50 0 100 40 0 0 1";
    let pose = dir.join("pose.txt");
    std::fs::write(
        &pose,
        format!("a.png b.png 0 0 {k} {k} 1 0 0 0.5 0 1 0 0 0 0 1 0 0 0 0 1\n"),
    )
    .unwrap();
    let st = score(&pose, &out);
    assert_eq!(st.status.code(), Some(1));
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("another pairs file"), "{err}");
    assert_eq!(std::fs::read(out.join("summary.md")).unwrap(), summary);
    // Results of another tool (no run.json) whose keypoints lie outside the pair's images are
    // not these pairs' results.
    let other = dir.join("other");
    std::fs::create_dir_all(&other).unwrap();
    for i in 0..2 {
        std::fs::copy(
            out.join(format!("{i}.json")),
            other.join(format!("{i}.json")),
        )
        .unwrap();
    }
    let far = serde_json::json!({"keypoints0": [[5000.0, 10.0]], "keypoints1": [[1.0, 1.0]],
        "matches": [[0, 0]], "scores": [1.0]});
    std::fs::write(other.join("1.json"), far.to_string()).unwrap();
    let st = score(&pairs, &other);
    assert_eq!(st.status.code(), Some(1));
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(
        err.contains("lies outside") && err.contains("line 2"),
        "{err}"
    );
    assert!(!other.join("summary.json").exists());
    // A summary.md of the user's in the results folder is not replaced.
    std::fs::copy(out.join("1.json"), other.join("1.json")).unwrap();
    std::fs::write(other.join("summary.md"), "my notes\n").unwrap();
    let st = score(&pairs, &other);
    assert_eq!(st.status.code(), Some(1));
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("not a summary"), "{err}");
    assert_eq!(
        std::fs::read_to_string(other.join("summary.md")).unwrap(),
        "my notes\n"
    );
    std::fs::remove_file(other.join("summary.md")).unwrap();
    assert!(score(&pairs, &other).status.success());
    // A result whose matches point past its keypoints is refused.
    let bad = serde_json::json!({"keypoints0": [[0.0, 0.0]], "keypoints1": [[1.0, 1.0]],
        "matches": [[0, 5]], "scores": [1.0]});
    std::fs::write(out.join("1.json"), bad.to_string()).unwrap();
    let st = bin()
        .args(["score", "--dataset", pairs.to_str().unwrap()])
        .args(["--results", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(st.status.code(), Some(1));
}
