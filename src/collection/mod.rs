//! Matching a collection of images: pair lists (file, exhaustive, sequential), resumable and
//! shardable matching, and export to a COLMAP database.

#[cfg(feature = "colmap")]
pub mod colmap;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::features::Extractor;
use crate::matchers::Matcher;

pub use crate::io::list_images;

/// Which pairs to match.
#[derive(Debug, Clone, PartialEq)]
pub enum PairSpec {
    /// A file of `NAME0 NAME1` lines (names relative to the images folder).
    File(PathBuf),
    /// Every pair.
    Exhaustive,
    /// Each image with the next `w` images in name order (video).
    Sequential(usize),
}

/// The pairs of `spec` over `names`, as index pairs (i < j not required for files).
pub fn make_pairs(spec: &PairSpec, names: &[String], images: &Path) -> Result<Vec<(usize, usize)>> {
    let n = names.len();
    match spec {
        PairSpec::Exhaustive => Ok((0..n)
            .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
            .collect()),
        PairSpec::Sequential(w) => Ok((0..n)
            .flat_map(|i| (i + 1..(i + 1 + w).min(n)).map(move |j| (i, j)))
            .collect()),
        PairSpec::File(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
            let mut out = Vec::new();
            // A pair listed twice (in either order) is matched once: COLMAP keys pairs without
            // order.
            let mut seen = std::collections::HashSet::new();
            for (ln, line) in text.lines().enumerate() {
                let line = line.trim();
                if line.is_empty() || line.starts_with('#') {
                    continue;
                }
                let bad = |m: String| {
                    Error::InvalidInput(format!("{} line {}: {m}", path.display(), ln + 1))
                };
                let f: Vec<&str> = line.split_whitespace().collect();
                if f.len() < 2 {
                    return Err(bad("expected two image names".into()));
                }
                let find = |name: &str| {
                    names.iter().position(|x| x == name).ok_or_else(|| {
                        bad(format!(
                            "image {} does not exist",
                            images.join(name).display()
                        ))
                    })
                };
                let (i, j) = (find(f[0])?, find(f[1])?);
                if i == j {
                    return Err(bad(format!("pairs the image {} with itself", f[0])));
                }
                if seen.insert((i.min(j), i.max(j))) {
                    out.push((i, j));
                } else {
                    tracing::warn!(
                        "{} line {}: the pair is listed already; skipped",
                        path.display(),
                        ln + 1
                    );
                }
            }
            Ok(out)
        }
    }
}

/// The file of a `match-pairs` folder that records its extractor and options: the matches index
/// those features, so resuming or exporting with other features is refused.
pub const FEATURES_RECORD: &str = "features.json";

/// Checks `dir`'s [`FEATURES_RECORD`] against `features`; with `write`, records them when the
/// folder has none yet (a new run).
pub fn check_features_record(dir: &Path, features: &Extractor, write: bool) -> Result<()> {
    let path = dir.join(FEATURES_RECORD);
    let want: std::collections::BTreeMap<String, String> =
        features.metadata().into_iter().collect();
    match std::fs::read(&path) {
        Ok(bytes) => {
            let have: std::collections::BTreeMap<String, String> = serde_json::from_slice(&bytes)
                .map_err(|e| {
                Error::InvalidInput(format!("{} is corrupt ({e})", path.display()))
            })?;
            if have != want {
                return Err(Error::InvalidInput(format!(
                    "{} was matched with other features ({} {}); give the same feature options (this run: {} {})",
                    dir.display(),
                    have.get("extractor").map_or("?", |s| s.as_str()),
                    have.get("options").map_or("?", |s| s.as_str()),
                    want["extractor"],
                    want["options"],
                )));
            }
            Ok(())
        }
        Err(_) if write => crate::io::write_atomic(
            &path,
            &serde_json::to_vec_pretty(&want).expect("serializes"),
        ),
        Err(_) => Err(Error::InvalidInput(format!(
            "{} has no {FEATURES_RECORD}: it does not say which features its matches index (match it again with `match-pairs`)",
            dir.display()
        ))),
    }
}

/// The matches of one image pair, as `match-pairs` stores them.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PairMatches {
    pub image0: String,
    pub image1: String,
    pub matches: Vec<[usize; 2]>,
    pub scores: Vec<f32>,
}

impl PairMatches {
    /// Checks the record against the features it indexes (`len0`, `len1` keypoints): every
    /// index in range, one score per match, scores finite, no keypoint matched twice.
    pub fn validate(&self, len0: usize, len1: usize, file: &Path) -> Result<()> {
        let bad = |m: &str| Err(Error::InvalidInput(format!("{}: {m}", file.display())));
        if self.scores.len() != self.matches.len() {
            return bad("not one score per match");
        }
        if self.matches.iter().any(|&[a, b]| a >= len0 || b >= len1) {
            return bad("match indices beyond the features");
        }
        if self.scores.iter().any(|s| !s.is_finite()) {
            return bad("scores that are not finite");
        }
        let mut seen0 = std::collections::HashSet::new();
        let mut seen1 = std::collections::HashSet::new();
        if !self
            .matches
            .iter()
            .all(|&[a, b]| seen0.insert(a) && seen1.insert(b))
        {
            return bad("a keypoint matched twice");
        }
        Ok(())
    }
}

/// File name of a pair's matches (path separators replaced).
pub fn pair_file(name0: &str, name1: &str) -> String {
    format!(
        "{}__{}.json",
        name0.replace(['/', '\\'], "%"),
        name1.replace(['/', '\\'], "%")
    )
}

/// Settings of a collection run.
pub struct CollectionOptions {
    pub images: PathBuf,
    pub out: PathBuf,
    pub pairs: PairSpec,
    pub features: Extractor,
    /// (I, N): this process matches the pairs whose index is I modulo N.
    pub shard: (usize, usize),
}

/// Matches every pair of the spec that belongs to this shard and has no result yet: features
/// once per image in `out/features/`, matches in `out/matches/`. Returns (matched now, skipped as
/// done). `progress(done, total)` is called after each pair.
pub fn match_collection(
    opts: &CollectionOptions,
    matcher: &dyn Matcher,
    mut progress: impl FnMut(usize, usize),
) -> Result<(usize, usize)> {
    let (shard, shards) = opts.shard;
    if shards == 0 || shard >= shards {
        return Err(Error::InvalidInput(format!(
            "shard {shard}/{shards}: need 0 <= I < N"
        )));
    }
    let names = list_images(&opts.images)?;
    let pairs: Vec<(usize, usize)> = make_pairs(&opts.pairs, &names, &opts.images)?
        .into_iter()
        .enumerate()
        .filter(|(k, _)| k % shards == shard)
        .map(|(_, p)| p)
        .collect();
    let mdir = opts.out.join("matches");
    std::fs::create_dir_all(&mdir).map_err(|e| Error::io(&mdir, e))?;
    let fdir = opts.out.join("features");
    check_features_record(&opts.out, &opts.features, true)?;
    for d in [&mdir, &fdir] {
        crate::io::remove_stale_temps(d);
    }
    let (mut done, mut skipped) = (0, 0);
    for (k, &(i, j)) in pairs.iter().enumerate() {
        let file = mdir.join(pair_file(&names[i], &names[j]));
        if file.exists() {
            skipped += 1;
        } else {
            let f0 = opts
                .features
                .extract_file_cached(&opts.images.join(&names[i]), Some(&fdir))?;
            let f1 = opts
                .features
                .extract_file_cached(&opts.images.join(&names[j]), Some(&fdir))?;
            let m = matcher.match_features(&f0, &f1)?;
            let pairs = m.pairs();
            let r = PairMatches {
                image0: names[i].clone(),
                image1: names[j].clone(),
                matches: pairs.iter().map(|&(a, b, _)| [a, b]).collect(),
                scores: pairs.iter().map(|&(_, _, s)| s).collect(),
            };
            crate::io::write_atomic(&file, &serde_json::to_vec(&r).expect("serializes"))?;
            done += 1;
        }
        progress(k + 1, pairs.len());
    }
    Ok((done, skipped))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn match_records_are_checked_against_their_features() {
        let file = Path::new("x.json");
        let ok = PairMatches {
            image0: "a".into(),
            image1: "b".into(),
            matches: vec![[0, 2], [3, 1]],
            scores: vec![0.5, 0.25],
        };
        assert!(ok.validate(4, 3, file).is_ok());
        let refused = |m: PairMatches, needle: &str| {
            let e = m.validate(4, 3, file).unwrap_err().to_string();
            assert!(e.contains(needle), "{e}");
        };
        refused(
            PairMatches {
                matches: vec![[4, 0]],
                scores: vec![0.5],
                ..ok.clone()
            },
            "beyond the features",
        );
        // An index that a 32-bit column would wrap into range is still out of range.
        refused(
            PairMatches {
                matches: vec![[(1usize << 32) + 1, 0]],
                scores: vec![0.5],
                ..ok.clone()
            },
            "beyond the features",
        );
        refused(
            PairMatches {
                matches: vec![[0, 2], [0, 1]],
                ..ok.clone()
            },
            "matched twice",
        );
        refused(
            PairMatches {
                scores: vec![0.5],
                ..ok.clone()
            },
            "one score per match",
        );
        refused(
            PairMatches {
                scores: vec![0.5, f32::INFINITY],
                ..ok.clone()
            },
            "not finite",
        );
    }
}
