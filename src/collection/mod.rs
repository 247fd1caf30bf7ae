//! Matching a collection of images: pair lists (file, exhaustive, sequential), resumable and
//! shardable matching, and export to a COLMAP database.

#[cfg(feature = "colmap")]
pub mod colmap;
pub mod retrieval;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::features::Extractor;
use crate::matchers::Matcher;
use crate::types::Features;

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
    /// Each image with its `k` nearest by global descriptor ([`retrieval`]), over the shipped
    /// vocabulary of the features or the one in `vocabulary`; needs the features, so
    /// [`resolve_pairs`] makes these.
    Retrieval {
        k: usize,
        vocabulary: Option<PathBuf>,
    },
}

/// The one grammar of pair specs, for the CLI's `--pairs` and Python's `pairs=` alike:
/// `exhaustive`, `sequential:W`, `retrieval:K` (W, K positive; the vocabulary is set apart),
/// anything else the path of a `NAME0 NAME1` file.
impl std::str::FromStr for PairSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let count = |what: &str, n: &str| -> Result<usize> {
            n.parse::<usize>().ok().filter(|&n| n > 0).ok_or_else(|| {
                Error::InvalidInput(format!("pairs `{what}:{n}`: need a positive count"))
            })
        };
        Ok(match s.split_once(':') {
            _ if s == "exhaustive" => PairSpec::Exhaustive,
            Some(("sequential", w)) => PairSpec::Sequential(count("sequential", w)?),
            Some(("retrieval", k)) => PairSpec::Retrieval {
                k: count("retrieval", k)?,
                vocabulary: None,
            },
            _ if s.is_empty() => {
                return Err(Error::InvalidInput(
                    "pairs: give exhaustive, sequential:W, retrieval:K or a pairs file".into(),
                ));
            }
            _ => PairSpec::File(PathBuf::from(s)),
        })
    }
}

/// The pairs of `spec` over `names`, as index pairs (i < j not required for files).
pub fn make_pairs(spec: &PairSpec, names: &[String], images: &Path) -> Result<Vec<(usize, usize)>> {
    let n = names.len();
    match spec {
        PairSpec::Retrieval { .. } => Err(Error::InvalidInput(
            "retrieval pairs need the images' features: use collection::resolve_pairs".into(),
        )),
        PairSpec::Exhaustive => Ok((0..n)
            .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
            .collect()),
        PairSpec::Sequential(w) => Ok((0..n)
            .flat_map(|i| (i + 1..(i + 1 + w).min(n)).map(move |j| (i, j)))
            .collect()),
        PairSpec::File(path) => {
            let mut out = Vec::new();
            // A pair listed twice (in either order) is matched once: COLMAP keys pairs without
            // order.
            let mut seen = std::collections::HashSet::new();
            for (ln, a, b) in crate::io::read_name_pairs(path, "NAME0 NAME1")? {
                let bad =
                    |m: String| Error::InvalidInput(format!("{} line {ln}: {m}", path.display()));
                let find = |name: &str| {
                    names.iter().position(|x| x == name).ok_or_else(|| {
                        bad(format!(
                            "image {} does not exist",
                            images.join(name).display()
                        ))
                    })
                };
                let (i, j) = (find(&a)?, find(&b)?);
                if i == j {
                    return Err(bad(format!("pairs the image {a} with itself")));
                }
                if seen.insert((i.min(j), i.max(j))) {
                    out.push((i, j));
                } else {
                    tracing::warn!(
                        "{} line {ln}: the pair is listed already; skipped",
                        path.display()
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

/// The extractor's settings as one line, for [`crate::io::WriterLock`].
pub(crate) fn features_settings(features: &Extractor) -> String {
    let m: std::collections::BTreeMap<String, String> = features.metadata().into_iter().collect();
    serde_json::to_string(&m).expect("serializes")
}

/// The matches of one image pair, as `match-pairs` stores them.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PairMatches {
    pub image0: String,
    pub image1: String,
    pub matches: Vec<[usize; 2]>,
    pub scores: Vec<f32>,
    /// What the matches were made from (absent in records of older versions: those are stale).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub made_from: Option<MadeFrom>,
    /// The turn of image 1 (degrees counter-clockwise) at which a turn search found the
    /// matches ([`crate::turns`]); absent when none ran. The matches index image 1's upright
    /// keypoints either way.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turn_degrees: Option<f64>,
}

/// [`crate::io::content_hash`] of features (keypoints, scores, descriptors, their size, the
/// image size): what a pair's matches record of each image's, so that a record whose image has
/// changed since is known for stale.
pub fn features_fingerprint(f: &Features) -> String {
    let mut bytes = Vec::with_capacity(4 * (3 * f.len() + f.descriptors.len()) + 16);
    for v in [
        f.len() as u32,
        f.descriptor_dim as u32,
        f.image_size.0,
        f.image_size.1,
    ] {
        bytes.extend(v.to_le_bytes());
    }
    let values = f.keypoints.iter().flatten().chain(&f.scores);
    for v in values.chain(&f.descriptors) {
        bytes.extend(v.to_le_bytes());
    }
    crate::io::content_hash(&bytes)
}

/// What a pair's matches depend on: both images' features ([`features_fingerprint`], which
/// changes with the image, the extractor and its options) and the matcher
/// ([`Matcher::fingerprint`]: its weights, configuration and options).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct MadeFrom {
    pub features0: String,
    pub features1: String,
    pub matcher: String,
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
        if !crate::types::one_to_one(&self.matches) {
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
    /// Image 1 of each pair tried at this many turns ([`crate::turns`], its keypoints
    /// described again on each turned copy, [`crate::turns::Source::Describe`]); 1: upright.
    pub turns: usize,
}

/// The file of a `match-pairs` folder where retrieval writes the pairs it chose.
pub const RETRIEVAL_PAIRS: &str = "pairs-retrieval.txt";

/// The images of the collection (name order) and the pairs of its spec, as indices into them.
/// Retrieval ([`PairSpec::Retrieval`]) extracts the features of every image into
/// `out/features/` (matching reuses them), keeps the global descriptors in
/// `out/`[`retrieval::STORE_FILE`] (a rerun on a grown collection describes only the new
/// images) and writes the pairs it chose to `out/`[`RETRIEVAL_PAIRS`]; `progress(done, total)`
/// after each image described.
pub fn resolve_pairs(
    opts: &CollectionOptions,
    progress: impl FnMut(usize, usize),
) -> Result<ResolvedPairs> {
    let names = list_images(&opts.images)?;
    let PairSpec::Retrieval { k, vocabulary } = &opts.pairs else {
        let pairs = make_pairs(&opts.pairs, &names, &opts.images)?;
        return Ok(ResolvedPairs {
            names,
            pairs,
            described: 0,
            reused: 0,
        });
    };
    let vocabulary = match vocabulary {
        Some(p) => retrieval::Vocabulary::from_file(p)?,
        None => retrieval::Vocabulary::shipped(&opts.features)?,
    };
    vocabulary.check(&opts.features)?;
    let _lock = crate::io::WriterLock::acquire(
        &opts.out,
        &[("features", &features_settings(&opts.features))],
    )?;
    check_features_record(&opts.out, &opts.features, true)?;
    let r = retrieval::collection_pairs(
        &retrieval::RetrievalOptions {
            images: &opts.images,
            names: &names,
            features: &opts.features,
            vocabulary: &vocabulary,
            feature_cache: &opts.out.join("features"),
            store: opts.out.join(retrieval::STORE_FILE),
            k: *k,
        },
        progress,
    )?;
    retrieval::write_pairs(&opts.out.join(RETRIEVAL_PAIRS), &names, &r.pairs)?;
    Ok(ResolvedPairs {
        names,
        pairs: r.pairs,
        described: r.described,
        reused: r.reused,
    })
}

/// What [`resolve_pairs`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedPairs {
    /// The collection's images, in name order.
    pub names: Vec<String>,
    /// Pairs as indices into `names`.
    pub pairs: Vec<(usize, usize)>,
    /// Retrieval only: images whose global descriptor was computed now, and reused.
    pub described: usize,
    pub reused: usize,
}

/// Matches every pair of the spec that belongs to this shard and has no result yet: features
/// once per image in `out/features/`, matches in `out/matches/`. Returns (matched now, skipped as
/// done). `progress(done, total)` is called after each pair.
pub fn match_collection(
    opts: &CollectionOptions,
    matcher: &dyn Matcher,
    progress: impl FnMut(usize, usize),
) -> Result<(usize, usize)> {
    check_shard(opts.shard)?;
    let r = resolve_pairs(opts, |_, _| {})?;
    match_resolved(opts, &r.names, &r.pairs, matcher, progress)
}

fn check_shard((shard, shards): (usize, usize)) -> Result<()> {
    if shards == 0 || shard >= shards {
        return Err(Error::InvalidInput(format!(
            "shard {shard}/{shards}: need 0 <= I < N"
        )));
    }
    Ok(())
}

/// Extracts the features of the images `names` (of `opts.images`) into `out/features/`, where
/// matching finds them: an image whose features are there already is not extracted again.
/// Returns how many were extracted now. Lets a distributed run extract each image once
/// before its matching shards start.
pub fn extract_collection(
    opts: &CollectionOptions,
    names: &[String],
    mut progress: impl FnMut(usize, usize),
) -> Result<usize> {
    let _lock = crate::io::WriterLock::acquire(
        &opts.out,
        &[("features", &features_settings(&opts.features))],
    )?;
    check_features_record(&opts.out, &opts.features, true)?;
    let fdir = opts.out.join("features");
    let mut computed = 0;
    for (k, name) in names.iter().enumerate() {
        let (_, now) = opts
            .features
            .extract_file_cached_status(&opts.images.join(name), Some(&fdir))?;
        computed += usize::from(now);
        progress(k + 1, names.len());
    }
    Ok(computed)
}

/// [`match_collection`] on pairs already resolved ([`resolve_pairs`]): this shard's share of
/// `pairs` (index modulo N) that has no result yet.
pub fn match_resolved(
    opts: &CollectionOptions,
    names: &[String],
    pairs: &[(usize, usize)],
    matcher: &dyn Matcher,
    mut progress: impl FnMut(usize, usize),
) -> Result<(usize, usize)> {
    check_shard(opts.shard)?;
    crate::turns::check_turns(opts.turns, &opts.features, true)?;
    let (shard, shards) = opts.shard;
    if let Some(&(i, j)) = pairs.iter().find(|&&(i, j)| i.max(j) >= names.len()) {
        return Err(Error::InvalidInput(format!(
            "pair ({i}, {j}) beyond the {} images",
            names.len()
        )));
    }
    let pairs: Vec<(usize, usize)> = pairs
        .iter()
        .enumerate()
        .filter(|(k, _)| k % shards == shard)
        .map(|(_, &p)| p)
        .collect();
    let mut matcher_fingerprint = matcher.fingerprint();
    if opts.turns > 1 {
        matcher_fingerprint += &format!(" rotations {} (described)", opts.turns);
    }
    let features_settings = features_settings(&opts.features);
    let _lock = crate::io::WriterLock::acquire(
        &opts.out,
        &[
            ("features", &features_settings),
            ("matcher", &matcher_fingerprint),
        ],
    )?;
    let mdir = opts.out.join("matches");
    std::fs::create_dir_all(&mdir).map_err(|e| Error::io(&mdir, e))?;
    let fdir = opts.out.join("features");
    check_features_record(&opts.out, &opts.features, true)?;
    for d in [&mdir, &fdir] {
        crate::io::remove_stale_temps(d);
    }
    let mut memo = FeatureMemo {
        opts,
        names,
        dir: &fdir,
        known: HashMap::new(),
        recent: Vec::new(),
    };
    let (mut done, mut skipped) = (0, 0);
    for (k, &(i, j)) in pairs.iter().enumerate() {
        let file = mdir.join(pair_file(&names[i], &names[j]));
        let ((fp0, n0), (fp1, n1)) = (memo.fingerprint(i)?, memo.fingerprint(j)?);
        let made_from = MadeFrom {
            features0: fp0,
            features1: fp1,
            matcher: matcher_fingerprint.clone(),
        };
        // A record is reused only when it was made from these features with this matcher;
        // otherwise (an image changed, another matcher or options, an older or damaged
        // record) the pair is matched again.
        let current = std::fs::read(&file)
            .ok()
            .and_then(|b| serde_json::from_slice::<PairMatches>(&b).ok())
            .is_some_and(|r| {
                r.made_from.as_ref() == Some(&made_from) && r.validate(n0, n1, &file).is_ok()
            });
        if current {
            skipped += 1;
        } else {
            let (f0, f1) = (memo.features(i)?, memo.features(j)?);
            let image1 = opts.images.join(&names[j]);
            let source = crate::turns::Source::Describe {
                extractor: &opts.features,
                image1: &image1,
                cache: Some(&fdir),
            };
            let t = crate::turns::match_turned(matcher, &f0, &f1, source, opts.turns, 0)?;
            let pairs = t.matches.pairs();
            let r = PairMatches {
                image0: names[i].clone(),
                image1: names[j].clone(),
                matches: pairs.iter().map(|&(a, b, _)| [a, b]).collect(),
                scores: pairs.iter().map(|&(_, _, s)| s).collect(),
                made_from: Some(made_from),
                turn_degrees: (opts.turns > 1).then_some(t.degrees),
            };
            crate::io::write_atomic(&file, &serde_json::to_vec(&r).expect("serializes"))?;
            done += 1;
        }
        progress(k + 1, pairs.len());
    }
    Ok((done, skipped))
}

/// The features of a collection's images as its pairs need them: every image's fingerprint
/// and keypoint count once per run, the features themselves of the few images last used
/// (pairs come grouped by image).
struct FeatureMemo<'a> {
    opts: &'a CollectionOptions,
    names: &'a [String],
    dir: &'a Path,
    known: HashMap<usize, (String, usize)>,
    recent: Vec<(usize, Arc<Features>)>,
}

impl FeatureMemo<'_> {
    fn features(&mut self, i: usize) -> Result<Arc<Features>> {
        if let Some((_, f)) = self.recent.iter().find(|(k, _)| *k == i) {
            return Ok(f.clone());
        }
        let f = Arc::new(
            self.opts
                .features
                .extract_file_cached(&self.opts.images.join(&self.names[i]), Some(self.dir))?,
        );
        self.known.insert(i, (features_fingerprint(&f), f.len()));
        self.recent.push((i, f.clone()));
        if self.recent.len() > 4 {
            self.recent.remove(0);
        }
        Ok(f)
    }

    fn fingerprint(&mut self, i: usize) -> Result<(String, usize)> {
        if !self.known.contains_key(&i) {
            self.features(i)?;
        }
        Ok(self.known[&i].clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_specs_parse_by_one_grammar() {
        assert_eq!(
            "exhaustive".parse::<PairSpec>().unwrap(),
            PairSpec::Exhaustive
        );
        assert_eq!(
            "sequential:4".parse::<PairSpec>().unwrap(),
            PairSpec::Sequential(4)
        );
        assert_eq!(
            "retrieval:20".parse::<PairSpec>().unwrap(),
            PairSpec::Retrieval {
                k: 20,
                vocabulary: None
            }
        );
        assert_eq!(
            "pairs.txt".parse::<PairSpec>().unwrap(),
            PairSpec::File(PathBuf::from("pairs.txt"))
        );
        for bad in [
            "sequential:0",
            "sequential:x",
            "retrieval:",
            "retrieval:-3",
            "",
        ] {
            let e = bad.parse::<PairSpec>().unwrap_err().to_string();
            assert!(e.contains("pairs"), "{bad}: {e}");
        }
    }

    #[test]
    fn match_records_are_checked_against_their_features() {
        let file = Path::new("x.json");
        let ok = PairMatches {
            image0: "a".into(),
            image1: "b".into(),
            matches: vec![[0, 2], [3, 1]],
            scores: vec![0.5, 0.25],
            made_from: None,
            turn_degrees: None,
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
