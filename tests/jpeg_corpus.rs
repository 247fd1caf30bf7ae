//! The JPEG corpora of `scripts/jpeg_corpus.py`, made with the reference tools (libjpeg-turbo's
//! cjpeg and jpegtran, Pillow, libturbojpeg) in every coding, sampling and restart layout, plus
//! seeded cuts and byte flips of them, and every JPEG under `../shared/data`: our decoder must
//! give OpenCV's `imread` values exactly (at 1, 1/2, 1/4 and 1/8, colour and gray), and refuse
//! only what OpenCV refuses or what libjpeg warns about as corrupt. Needs cjpeg, jpegtran,
//! djpeg (libjpeg-turbo-progs) and Python with cv2 and PIL; skips with a message without them
//! (CI installs them). Also the other formats of `scripts/image_formats.py` (PNG, TIFF, WebP,
//! BMP, PNM in their bit depths) against `imread`.

use std::path::Path;
use std::process::Command;

fn have(cmd: &str, args: &[&str]) -> bool {
    Command::new(cmd)
        .args(args)
        .output()
        .is_ok_and(|o| o.status.success())
}

#[test]
fn every_jpeg_of_the_reference_tools_decodes_to_opencv_s_values() {
    let tools = have("cjpeg", &["-version"])
        && have("jpegtran", &["-version"])
        && have("djpeg", &["-version"])
        && have("python3", &["-c", "import cv2, PIL, numpy"]);
    if !tools {
        eprintln!(
            "skipping: needs cjpeg, jpegtran, djpeg (libjpeg-turbo-progs) and python3 with \
             opencv-python-headless, Pillow and numpy"
        );
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = crate::common::TempDir::new("jpeg-corpus");
    let mut cmd = Command::new("python3");
    cmd.arg(root.join("scripts/jpeg_corpus.py"))
        .args(["all", "--binary", env!("CARGO_BIN_EXE_clustergnn")])
        .arg(&*dir);
    let shared = root.join("../shared/data");
    if shared.is_dir() {
        cmd.arg("--shared").arg(&shared);
    } else {
        eprintln!("no ../shared/data: the corpora only");
    }
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    // The counts, for the log.
    println!("{stdout}");
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
            .lines()
            .filter(|l| !l.starts_with("Corrupt JPEG data") && !l.starts_with("Premature end"))
            .collect::<Vec<_>>()
            .join("\n")
    );
    // The corpora were made and checked, not skipped.
    for label in ["conformance: files ", "corrupt: files "] {
        assert!(stdout.contains(label), "{stdout}");
    }
    assert!(stdout.contains("values differing 0"), "{stdout}");
}

#[test]
fn the_other_formats_decode_to_opencv_s_values() {
    if !have("python3", &["-c", "import cv2, PIL, numpy"]) {
        eprintln!("skipping: needs python3 with opencv-python-headless, Pillow and numpy");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new("python3")
        .arg(root.join("scripts/image_formats.py"))
        .args(["--binary", env!("CARGO_BIN_EXE_clustergnn")])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Every format was made and compared.
    for name in [
        "png-16.png",
        "png-interlaced.png",
        "tiff-lzw.tif",
        "webp-lossless.webp",
        "pgm-16.pgm",
    ] {
        assert!(stdout.contains(name), "{name}: {stdout}");
    }
}
