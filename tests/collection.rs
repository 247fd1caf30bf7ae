//! match-pairs and export-colmap on procedurally generated images.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::images::{save_png, texture, warp};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_clustergnn"))
}

fn setup(tag: &str) -> (common::TempDir, PathBuf) {
    let dir = common::TempDir::new(&format!("coll-{tag}"));
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    let img = texture(360, 280, 9);
    save_png(&img, &images.join("a.png"));
    let h1 = [[0.95, 0.05, 10.0], [-0.04, 0.97, 6.0], [0.0, 0.0, 1.0]];
    let h2 = [[1.05, -0.08, -8.0], [0.06, 1.02, -4.0], [0.0001, 0.0, 1.0]];
    save_png(&warp(&img, &h1, 360, 280), &images.join("b.png"));
    save_png(&warp(&img, &h2, 360, 280), &images.join("c.png"));
    (dir, images)
}

fn run(args: &[&str]) -> (bool, String, String) {
    let o = bin().args(args).output().unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn match_pairs_resumes_shards_and_exports_to_colmap() {
    let (dir, images) = setup("main");
    let out = dir.join("out");
    // Two shards split the three exhaustive pairs without overlap.
    let (ok, o1, e) = run(&[
        "match-pairs",
        "--images",
        s(&images),
        "--exhaustive",
        "--shard",
        "0/2",
        "--out",
        s(&out),
    ]);
    assert!(ok, "{e}");
    assert!(o1.starts_with("2 pairs matched"), "{o1}");
    let (ok, o2, _) = run(&[
        "match-pairs",
        "--images",
        s(&images),
        "--exhaustive",
        "--shard",
        "1/2",
        "--out",
        s(&out),
    ]);
    assert!(ok && o2.starts_with("1 pairs matched"), "{o2}");
    assert_eq!(std::fs::read_dir(out.join("matches")).unwrap().count(), 3);
    // Features were computed once per image.
    assert_eq!(std::fs::read_dir(out.join("features")).unwrap().count(), 3);
    let (ok, o3, _) = run(&[
        "match-pairs",
        "--images",
        s(&images),
        "--exhaustive",
        "--out",
        s(&out),
    ]);
    assert!(
        ok && o3.starts_with("0 pairs matched, 3 already done"),
        "{o3}"
    );

    let db = dir.join("database.db");
    let (ok, _, e) = run(&[
        "export-colmap",
        "--images",
        s(&images),
        "--matches",
        s(&out),
        "--database",
        s(&db),
        "--two-view-geometries",
    ]);
    assert!(ok, "{e}");
    let conn = rusqlite::Connection::open(&db).unwrap();
    let count = |t: &str| {
        conn.query_row(&format!("SELECT COUNT(*) FROM {t}"), [], |r| {
            r.get::<_, i64>(0)
        })
        .unwrap()
    };
    assert_eq!(count("images"), 3);
    assert_eq!(count("cameras"), 3);
    assert_eq!(count("keypoints"), 3);
    assert_eq!(count("matches"), 3);
    assert!(count("two_view_geometries") >= 2);
    // pair_id rule: a (1) with c (3).
    let rows: i64 = conn
        .query_row(
            "SELECT rows FROM matches WHERE pair_id = ?1",
            [2147483647i64 + 3],
            |r| r.get(0),
        )
        .unwrap();
    assert!(rows > 20, "{rows} matches between a and c");
    // Keypoints are in COLMAP's pixel-corner convention (ours + 0.5).
    let (n, blob): (i64, Vec<u8>) = conn
        .query_row(
            "SELECT rows, data FROM keypoints WHERE image_id = 1",
            [],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )
        .unwrap();
    assert_eq!(blob.len() as i64, n * 8);
    let feats = std::fs::read_dir(out.join("features"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with("a-"))
        .unwrap();
    let (f, _) = clustergnn::features::load_features(&feats).unwrap();
    let x0 = f32::from_le_bytes(blob[0..4].try_into().unwrap());
    assert!((x0 - (f.keypoints[0][0] + 0.5)).abs() < 1e-6);
    drop(conn);
    // An existing database is kept unless --overwrite.
    let (ok, _, e) = run(&[
        "export-colmap",
        "--images",
        s(&images),
        "--matches",
        s(&out),
        "--database",
        s(&db),
    ]);
    assert!(!ok && e.contains("--overwrite"), "{e}");
    let (ok, _, _) = run(&[
        "export-colmap",
        "--images",
        s(&images),
        "--matches",
        s(&out),
        "--database",
        s(&db),
        "--overwrite",
    ]);
    assert!(ok);
}

#[test]
fn a_pairs_file_naming_a_missing_image_is_an_error_with_its_line() {
    let (dir, images) = setup("pairs");
    let pairs = dir.join("pairs.txt");
    let match_pairs = || {
        run(&[
            "match-pairs",
            "--images",
            s(&images),
            "--pairs",
            s(&pairs),
            "--out",
            s(&dir.join("o")),
        ])
    };
    std::fs::write(&pairs, "a.png b.png\nb.png nothere.png\n").unwrap();
    let (ok, _, e) = match_pairs();
    assert!(!ok);
    assert!(e.contains("line 2") && e.contains("nothere.png"), "{e}");
    // Extra columns are refused, as localize's reader of the same format refuses them.
    std::fs::write(&pairs, "a.png b.png 0.93 extra\n").unwrap();
    let (ok, _, e) = match_pairs();
    assert!(!ok);
    assert!(e.contains("line 1") && e.contains("not 4 fields"), "{e}");
    assert!(!dir.join("o").exists());
    let (ok, _, e) = run(&[
        "match-pairs",
        "--images",
        s(&images),
        "--exhaustive",
        "--shard",
        "3/2",
        "--out",
        s(&dir.join("o")),
    ]);
    assert!(!ok && e.contains("shard"), "{e}");
}

#[test]
fn retrieval_pairs_images_of_one_scene_and_describes_only_new_images() {
    let dir = std::env::temp_dir().join(format!("cgnn-coll-retr-{}", std::process::id()));
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    // Two scenes of two views each: overlapping crops of one texture (a warp would leave
    // black borders that all warped views share). Names interleaved: name order is no hint.
    let crop = |img: &clustergnn::GrayImage, x0: u32, y0: u32| clustergnn::GrayImage {
        width: 320,
        height: 240,
        data: (0..240 * 320)
            .map(|i| img.data[((y0 + i / 320) * img.width + x0 + i % 320) as usize])
            .collect(),
    };
    let scenes = [texture(420, 300, 9), texture(420, 300, 31)];
    for (img, names) in scenes
        .iter()
        .zip([["a0.png", "b1.png"], ["a1.png", "b0.png"]])
    {
        save_png(&crop(img, 0, 0), &images.join(names[0]));
        save_png(&crop(img, 50, 30), &images.join(names[1]));
    }
    let vocab = dir.join("vocab.safetensors");
    let (ok, o, e) = run(&[
        "vocabulary",
        "--features",
        "sift",
        "--images",
        s(&images),
        "--clusters",
        "8",
        "--out",
        s(&vocab),
    ]);
    assert!(
        ok && o.contains("8 clusters of 128 sift descriptors"),
        "{o}{e}"
    );
    // An existing vocabulary is kept unless --overwrite.
    let (ok, _, e) = run(&[
        "vocabulary",
        "--features",
        "sift",
        "--images",
        s(&images),
        "--out",
        s(&vocab),
    ]);
    assert!(!ok && e.contains("--overwrite"), "{e}");

    let out = dir.join("out");
    let retrieve = || {
        run(&[
            "match-pairs",
            "--features",
            "sift",
            "--images",
            s(&images),
            "--retrieval",
            "1",
            "--vocabulary",
            s(&vocab),
            "--out",
            s(&out),
        ])
    };
    let (ok, o, e) = retrieve();
    assert!(ok, "{e}");
    assert!(o.contains("4 images described, 0 reused, 2 pairs"), "{o}");
    let pairs = std::fs::read_to_string(out.join("pairs-retrieval.txt")).unwrap();
    assert_eq!(pairs, "a0.png b1.png\na1.png b0.png\n");
    assert_eq!(std::fs::read_dir(out.join("matches")).unwrap().count(), 2);

    // A fifth image (a third view of scene 0): only it is described, the old pairs stay done.
    save_png(&crop(&scenes[0], 100, 60), &images.join("c.png"));
    let (ok, o, e) = retrieve();
    assert!(ok, "{e}");
    assert!(o.contains("1 images described, 4 reused"), "{o}");
    let pairs = std::fs::read_to_string(out.join("pairs-retrieval.txt")).unwrap();
    assert!(
        pairs
            .lines()
            .any(|l| l == "a0.png c.png" || l == "b1.png c.png"),
        "{pairs}"
    );
    assert!(o.contains("already done"), "{o}");

    // The shipped SIFT vocabulary needs no file; features of another space are refused.
    let (ok, o, e) = run(&[
        "match-pairs",
        "--features",
        "sift",
        "--images",
        s(&images),
        "--retrieval",
        "2",
        "--out",
        s(&dir.join("out2")),
    ]);
    assert!(ok, "{e}");
    assert!(o.contains("5 images described"), "{o}");
    let (ok, _, e) = run(&[
        "match-pairs",
        "--features",
        "sift",
        "--images",
        s(&images),
        "--retrieval",
        "2",
        "--root-sift",
        "--vocabulary",
        s(&vocab),
        "--out",
        s(&dir.join("out3")),
    ]);
    assert!(!ok && e.contains("sift-root"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn results_whose_inputs_changed_are_redone_never_exported_stale() {
    let (dir, images) = setup("stale");
    let out = dir.join("out");
    let match_into = |folder: &Path, extra: &[&str]| {
        let mut args = vec![
            "match-pairs",
            "--features",
            "sift",
            "--images",
            s(&images),
            "--exhaustive",
        ];
        args.extend_from_slice(&["--out", s(folder)]);
        args.extend_from_slice(extra);
        let (ok, o, e) = run(&args);
        assert!(ok, "{e}");
        o
    };
    let match_pairs = |extra: &[&str]| match_into(&out, extra);
    let export = |name: &str| {
        let db = dir.join(name);
        run(&[
            "export-colmap",
            "--features",
            "sift",
            "--images",
            s(&images),
            "--matches",
            s(&out),
            "--database",
            s(&db),
        ])
    };
    assert!(match_pairs(&[]).starts_with("3 pairs matched"));
    let record = out.join("matches").join("a.png__b.png.json");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&record).unwrap()).unwrap();
    let made_from = &v["made_from"];
    assert!(made_from["features0"].is_string() && made_from["features1"].is_string());
    assert!(
        made_from["matcher"]
            .as_str()
            .unwrap()
            .starts_with("clustergnn weights")
    );
    // Another image in b.png's place: its two pairs are matched again, the third is reused.
    save_png(&texture(360, 280, 4), &images.join("b.png"));
    let o = match_pairs(&[]);
    assert!(o.starts_with("2 pairs matched, 1 already done"), "{o}");
    let fresh = dir.join("fresh");
    match_into(&fresh, &[]);
    for pair in [
        "a.png__b.png.json",
        "a.png__c.png.json",
        "b.png__c.png.json",
    ] {
        let read = |d: &Path| std::fs::read(d.join("matches").join(pair)).unwrap();
        assert!(
            read(&out) == read(&fresh),
            "{pair} differs from a fresh run's"
        );
    }
    let (ok, _, e) = export("db1.db");
    assert!(ok, "{e}");
    // Another matcher, or other options of it: everything again.
    assert!(match_pairs(&["--matcher", "nn"]).starts_with("3 pairs matched"));
    assert!(match_pairs(&["--matcher", "nn"]).starts_with("0 pairs matched, 3 already done"));
    assert!(match_pairs(&["--matcher", "nn", "--ratio", "0.9"]).starts_with("3 pairs matched"));
    // An image changed after matching: export refuses the records rather than writing them
    // against keypoints they do not index.
    save_png(&texture(360, 280, 5), &images.join("c.png"));
    let (ok, _, e) = export("db2.db");
    assert!(
        !ok && e.contains("made from other features of c.png"),
        "{e}"
    );
    assert!(!dir.join("db2.db").exists());
    // A record of an older version (no made_from) is redone by match-pairs, refused by export.
    match_pairs(&["--matcher", "nn", "--ratio", "0.9"]);
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&record).unwrap()).unwrap();
    v.as_object_mut().unwrap().remove("made_from");
    std::fs::write(&record, serde_json::to_vec(&v).unwrap()).unwrap();
    let (ok, _, e) = export("db3.db");
    assert!(
        !ok && e.contains("does not record what it was made from"),
        "{e}"
    );
    let o = match_pairs(&["--matcher", "nn", "--ratio", "0.9"]);
    assert!(o.starts_with("1 pairs matched, 2 already done"), "{o}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `match-pairs --rotations 4` with one photo turned by half a turn: each record says the turn
/// at which its matches were found (half a turn for the pairs with that photo as image 1), a
/// rerun reuses the records, and a run without the search redoes them.
#[test]
fn match_pairs_with_rotations_records_each_pair_s_turn() {
    let (dir, images) = setup("rotations");
    let c = clustergnn::image::load_gray(&images.join("c.png")).unwrap();
    save_png(&c.quarter_turned(2), &images.join("c.png"));
    let out = dir.join("out");
    let args = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = ["match-pairs", "--images", s(&images), "--exhaustive"]
            .iter()
            .chain(&["--out", s(&out)])
            .map(|s| s.to_string())
            .collect();
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let go = |extra: &[&str]| {
        let a = args(extra);
        let (ok, o, e) = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(ok, "{e}");
        o
    };
    assert!(go(&["--rotations", "4"]).starts_with("3 pairs matched"));
    let record = |a: &str, b: &str| -> clustergnn::collection::PairMatches {
        let f = out
            .join("matches")
            .join(clustergnn::collection::pair_file(a, b));
        serde_json::from_slice(&std::fs::read(f).unwrap()).unwrap()
    };
    assert_eq!(record("a.png", "b.png").turn_degrees, Some(0.0));
    for a in ["a.png", "b.png"] {
        let r = record(a, "c.png");
        assert_eq!(r.turn_degrees, Some(180.0), "{a} - c.png");
        assert!(
            r.matches.len() > 30,
            "{a} - c.png: {} matches",
            r.matches.len()
        );
    }
    assert!(go(&["--rotations", "4"]).starts_with("0 pairs matched, 3 already done"));
    assert!(go(&[]).starts_with("3 pairs matched"));
    assert_eq!(record("a.png", "c.png").turn_degrees, None);
}
