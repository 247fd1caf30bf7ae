//! Pair lists of the two evaluation protocols. Paths are relative to the pairs file; blank lines
//! and lines starting with `#` are skipped; malformed lines are an error with the line number.
//!
//! - homography: `IMG0 IMG1 h11 h12 h13 h21 h22 h23 h31 h32 h33`, H maps IMG0 pixels to IMG1;
//! - pose (SuperGlue): `IMG0 IMG1 ROT0 ROT1 K0(9) K1(9) T_0to1(16)`, row-major, T maps camera-0
//!   to camera-1 coordinates.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::geometry::Mat3;

/// Ground truth of one pair.
#[derive(Debug, Clone, PartialEq)]
pub enum GroundTruth {
    Homography(Mat3),
    Pose {
        k0: Mat3,
        k1: Mat3,
        r: Mat3,
        t: [f64; 3],
    },
}

/// One line of a pairs file.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    /// 0-based index among the pairs (skipped lines not counted).
    pub index: usize,
    /// 1-based line number in the file.
    pub line: usize,
    pub image0: PathBuf,
    pub image1: PathBuf,
    pub truth: GroundTruth,
}

/// Which protocol a pairs file follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    Homography,
    Pose,
}

fn mat3(v: &[f64]) -> Mat3 {
    [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]
}

/// Parses a pairs file's text; `base` is the folder image paths are relative to. The protocol is
/// told by the number of fields of the first pair line (11: homography, 38: pose).
pub fn parse_pairs(text: &str, base: &Path, origin: &str) -> Result<(Protocol, Vec<Pair>)> {
    let mut protocol = None;
    let mut pairs = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |m: String| Error::InvalidInput(format!("{origin} line {}: {m}", i + 1));
        let fields: Vec<&str> = line.split_whitespace().collect();
        let p = *protocol.get_or_insert(match fields.len() {
            11 => Protocol::Homography,
            38 => Protocol::Pose,
            n => {
                return Err(bad(format!(
                    "{n} fields; a homography line has 11 (IMG0 IMG1 h11..h33), a pose line 38 \
                     (IMG0 IMG1 ROT0 ROT1 K0(9) K1(9) T_0to1(16))"
                )));
            }
        });
        let want = if p == Protocol::Homography { 11 } else { 38 };
        if fields.len() != want {
            return Err(bad(format!(
                "{} fields, expected {want} like the first line",
                fields.len()
            )));
        }
        let nums = fields[2..]
            .iter()
            .map(|f| {
                f.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| bad(format!("`{f}` is not a number")))
            })
            .collect::<Result<Vec<f64>>>()?;
        let truth = match p {
            Protocol::Homography => {
                let h = mat3(&nums);
                if det3(&h).abs() < 1e-12 * frobenius(&h).powi(3).max(f64::MIN_POSITIVE) {
                    return Err(bad(
                        "the homography is singular (not an invertible mapping)".into(),
                    ));
                }
                GroundTruth::Homography(h)
            }
            Protocol::Pose => {
                if nums[0] != 0.0 || nums[1] != 0.0 {
                    return Err(bad(format!(
                        "ROT0 ROT1 are {} {}: turned images (SuperGlue's EXIF rotations) are not \
                         evaluated here; give the pair with 0 0 and the images as stored",
                        nums[0], nums[1]
                    )));
                }
                let t = &nums[20..36];
                if t[12..] != [0.0, 0.0, 0.0, 1.0] {
                    return Err(bad("the last row of T_0to1 is not 0 0 0 1".into()));
                }
                let (k0, k1) = (mat3(&nums[2..11]), mat3(&nums[11..20]));
                for (k, name) in [(&k0, "K0"), (&k1, "K1")] {
                    let upper =
                        k[1][0] == 0.0 && k[2][0] == 0.0 && k[2][1] == 0.0 && k[2][2] == 1.0;
                    if !(k[0][0] > 0.0 && k[1][1] > 0.0 && upper) {
                        return Err(bad(format!(
                            "{name} is not an intrinsic matrix (positive focal lengths, last row 0 0 1)"
                        )));
                    }
                }
                let r = [[t[0], t[1], t[2]], [t[4], t[5], t[6]], [t[8], t[9], t[10]]];
                let orthogonal = (0..3).all(|a| {
                    (0..3).all(|b| {
                        let dot: f64 = (0..3).map(|i| r[i][a] * r[i][b]).sum();
                        (dot - if a == b { 1.0 } else { 0.0 }).abs() < 1e-3
                    })
                });
                if !orthogonal || (det3(&r) - 1.0).abs() > 1e-3 {
                    return Err(bad("the rotation of T_0to1 is not a rotation matrix".into()));
                }
                let norm = (t[3] * t[3] + t[7] * t[7] + t[11] * t[11]).sqrt();
                if norm < 1e-12 {
                    return Err(bad(
                        "the translation of T_0to1 is zero: a relative pose with no direction \
                         of motion cannot be scored (the translation error is an angle)"
                            .into(),
                    ));
                }
                GroundTruth::Pose {
                    k0,
                    k1,
                    r,
                    t: [t[3], t[7], t[11]],
                }
            }
        };
        pairs.push(Pair {
            index: pairs.len(),
            line: i + 1,
            image0: base.join(fields[0]),
            image1: base.join(fields[1]),
            truth,
        });
    }
    let protocol =
        protocol.ok_or_else(|| Error::InvalidInput(format!("{origin} lists no pairs")))?;
    Ok((protocol, pairs))
}

fn det3(m: &Mat3) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

fn frobenius(m: &Mat3) -> f64 {
    m.iter().flatten().map(|v| v * v).sum::<f64>().sqrt()
}

/// Reads a pairs file.
pub fn read_pairs(path: &Path) -> Result<(Protocol, Vec<Pair>)> {
    let text = crate::io::read_text(path)?;
    let base = path.parent().unwrap_or(Path::new("."));
    parse_pairs(&text, base, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_both_formats_and_names_bad_lines() {
        let h = "# comment\n\na.png b.png 1 0 5 0 1 0 0 0 1\n";
        let (p, pairs) = parse_pairs(h, Path::new("/d"), "h.txt").unwrap();
        assert_eq!(p, Protocol::Homography);
        assert_eq!(pairs[0].line, 3);
        assert_eq!(pairs[0].image1, Path::new("/d/b.png"));
        assert_eq!(
            pairs[0].truth,
            GroundTruth::Homography([[1., 0., 5.], [0., 1., 0.], [0., 0., 1.]])
        );
        let k = "500 0 320 0 500 240 0 0 1";
        let t = "1 0 0 0.5 0 1 0 0 0 0 1 0 0 0 0 1";
        let pose = format!("a.jpg b.jpg 0 0 {k} {k} {t}\n");
        let (p, pairs) = parse_pairs(&pose, Path::new("."), "p.txt").unwrap();
        assert_eq!(p, Protocol::Pose);
        match &pairs[0].truth {
            GroundTruth::Pose { t, k0, .. } => {
                assert_eq!(*t, [0.5, 0.0, 0.0]);
                assert_eq!(k0[0][2], 320.0);
            }
            _ => panic!(),
        }
        let e = parse_pairs("a b 1 2 3\n", Path::new("."), "x.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.txt line 1"), "{e}");
        let e = parse_pairs(
            &format!("{h}a.png b.png 1 0 5 0 1 0 0 0 x\n"),
            Path::new("."),
            "h.txt",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("line 4") && e.contains("`x`"), "{e}");
        let e = parse_pairs(&format!("{h}a b 1 1\n"), Path::new("."), "h.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 4"), "{e}");
        assert!(parse_pairs("# nothing\n", Path::new("."), "e.txt").is_err());
        // SuperGlue's rotation fields are refused, not read and ignored.
        let turned = format!("a.jpg b.jpg 0 1 {k} {k} {t}\n");
        let e = parse_pairs(&turned, Path::new("."), "p.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("ROT0 ROT1 are 0 1"), "{e}");
        // A relative pose with no translation has no direction to score.
        let still = format!("a.jpg b.jpg 0 0 {k} {k} 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n");
        let e = parse_pairs(&format!("{pose}{still}"), Path::new("."), "p.txt")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("line 2") && e.contains("translation of T_0to1 is zero"),
            "{e}"
        );
    }
}
