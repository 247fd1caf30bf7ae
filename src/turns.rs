//! Matching photos in any orientation: image 1 tried at several in-plane turns, the turn with
//! the most geometric inliers kept.
//!
//! A matcher's positional encoding is upright, and so are most descriptors: a pair whose second
//! photo is turned by 90 or 180 degrees (a drone's return leg, a document, a missing EXIF
//! orientation) gets few matches. The search turns image 1 by `360 k / N` degrees for
//! `k = 0..N` ([`crate::image::turn`]) and matches image 0 against each turned copy:
//! - an extractor whose descriptors turn with the image (SIFT: the registry's
//!   `rotation_invariant`) keeps its keypoints and descriptors, moved into the turned image's
//!   pixels, at any angle;
//! - the others are extracted again on each turned copy ([`Source::Extract`]: at a quarter
//!   turn of a photo turned by a quarter turn, exactly the upright photo's features), or their
//!   keypoints are described again on it ([`Source::Describe`], quarter turns only), which
//!   keeps one keypoint set per image, as a collection needs. (ALIKED-N16rot's descriptors
//!   were measured not to turn: keypoints moved alone, half-turned dev pairs score 0.)
//!
//! The upright turn is matched first, and when its matches are confidently right
//! ([`CONFIDENT_INLIERS`]) nothing else is computed. Otherwise cheap rejection: mutual nearest
//! neighbours of the descriptors (Lowe's ratio [`VOTE_RATIO`]) vote for a turn, each pair of
//! them by the angle its two keypoints' vector turns by between the images; a turn whose votes are below [`KEEP_SHARE`] of the best turn's
//! is not matched. The others are matched by the matcher, and the matches' fundamental-matrix
//! inliers (LO-RANSAC, [`inlier_threshold`]) decide, with a prior for the upright turn
//! ([`UPRIGHT_FACTOR`], [`UPRIGHT_MARGIN`]). Every output stays in image 1's original pixels;
//! the result says which turn won.

use std::path::Path;

use crate::error::{Error, Result};
use crate::features::Extractor;
use crate::image::turn::Turn;
use crate::matchers::Matcher;
use crate::types::{Features, Matches};

/// The most turns a search tries (every 10 degrees).
pub const MAX_TURNS: usize = 36;

/// Lowe's ratio of the nearest-neighbour matches that vote.
pub const VOTE_RATIO: f32 = 0.9;

/// A turn is matched only if its votes reach this share of the best turn's.
pub const KEEP_SHARE: f64 = 0.5;

/// The upright turn is kept unless another has more than `UPRIGHT_FACTOR` times its inliers
/// plus [`UPRIGHT_MARGIN`]: most photos are upright, and on a pair with few matches the
/// inlier counts of the turns differ by chance (SIFT + clustergnn-sift on the dev pose set,
/// whose hardest pairs have 20-40 matches at every turn: without this the search picked a
/// wrong turn on 5 of the 11 upright pairs).
pub const UPRIGHT_FACTOR: f64 = 1.25;

/// See [`UPRIGHT_FACTOR`].
pub const UPRIGHT_MARGIN: f64 = 15.0;

/// The upright turn's matches are taken without trying any other turn when they have at least
/// this many fundamental-matrix inliers and at least [`CONFIDENT_RATIO`] of them are inliers:
/// then the search costs an upright pair one RANSAC. Measured on the dev sets (ALIKED-N16 +
/// clustergnn-aliked, the fundamental matrix by OpenCV's RANSAC at the same threshold): the
/// upright matches of their quarter-turned copies had at most 175 inliers, at ratios of at
/// most 0.46; 11 of the 22 upright pairs pass (ratios 0.65-0.96).
pub const CONFIDENT_INLIERS: usize = 100;

/// See [`CONFIDENT_INLIERS`].
pub const CONFIDENT_RATIO: f64 = 0.6;

/// Pairs of nearest-neighbour matches drawn for the votes, at most.
const VOTE_PAIRS: usize = 4000;

/// How one turn fared.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    /// Image 1's turn, degrees counter-clockwise.
    pub degrees: f64,
    /// The cheap score: nearest-neighbour matches whose pairs agree with this turn (None: not
    /// computed, the upright turn's matches were confident).
    pub votes: Option<f64>,
    /// The matcher's matches and their geometric inliers (None: rejected by the votes).
    pub matches: Option<usize>,
    pub inliers: Option<usize>,
}

/// The matches of the turn that won.
#[derive(Debug, Clone)]
pub struct TurnedMatches {
    /// Indices into image 0's and image 1's (upright) keypoints.
    pub matches: Matches,
    /// The turn of image 1 they were found at (degrees counter-clockwise; 0 upright).
    pub degrees: f64,
    /// The image 1 features the matches index, in its original pixels, when they are not the
    /// upright ones given ([`Source::Extract`] at a turn other than 0).
    pub features1: Option<Features>,
    /// Every turn tried, in the order of the candidates (0, 360 / N, ...).
    pub trials: Vec<Trial>,
}

/// Checks a turn count against an extractor and the way the turned copies are made
/// (`described`: [`Source::Describe`], else [`Source::Extract`]): 1..=[`MAX_TURNS`]; features
/// whose descriptors turn take any count; otherwise DISK and ALIKED extract again at any
/// angle, and everything else (and a search that describes again) needs quarter turns (1, 2
/// or 4).
pub fn check_turns(turns: usize, extractor: &Extractor, described: bool) -> Result<()> {
    if turns == 0 || turns > MAX_TURNS {
        return Err(Error::InvalidInput(format!(
            "rotations must be in 1..={MAX_TURNS} (1: upright only; 4: every quarter turn), got \
             {turns}"
        )));
    }
    let any_angle = extractor.rotation_invariant()
        || (!described && matches!(extractor, Extractor::Disk(..) | Extractor::Aliked(..)));
    if !any_angle && ![1, 2, 4].contains(&turns) {
        let how = if described {
            "its keypoints are described again on each turned copy"
        } else {
            "it is extracted again on each turned copy"
        };
        return Err(Error::InvalidInput(format!(
            "rotations {turns}: the descriptors of `{}` do not turn with the image, and {how}, \
             which takes quarter turns (1, 2 or 4); any count needs features whose descriptors \
             turn (sift)",
            extractor.name()
        )));
    }
    Ok(())
}

/// The inlier threshold of the fundamental matrix that scores a turn: 1/400 of image 1's
/// longer side (2.6 px at 1024 px, 8 px on a 3264 px photo), at least 1 px.
pub fn inlier_threshold(f1: &Features) -> f64 {
    (f1.image_size.0.max(f1.image_size.1) as f64 / 400.0).max(1.0)
}

/// Image 1's features as the turned image shows them: keypoints moved, the size turned, the
/// descriptors given.
pub fn turned_features(f1: &Features, turn: &Turn, descriptors: Vec<f32>) -> Features {
    Features {
        keypoints: f1.keypoints.iter().map(|&k| turn.forward(k)).collect(),
        scores: f1.scores.clone(),
        descriptors,
        descriptor_dim: f1.descriptor_dim,
        image_size: turn.turned_size(),
    }
}

/// Where the turned copies of image 1 come from.
#[derive(Clone, Copy)]
pub enum Source<'a> {
    /// Features extracted again from each turned copy of the file (features once per turn):
    /// at a quarter turn of a photo that was turned by a quarter turn, exactly the upright
    /// photo's features. The winning turn's keypoints are this pair's own
    /// ([`TurnedMatches::features1`]), so results that carry their keypoints (`match`, `eval`)
    /// use it.
    Extract {
        extractor: &'a Extractor,
        image1: &'a Path,
    },
    /// Image 1's upright keypoints, described again on each turned copy
    /// ([`Extractor::describe_turned_cached`]; `cache` keeps the descriptors): the matches
    /// index image 1's one keypoint set, as a collection's records and a COLMAP database
    /// need. Keypoints detected on the photo as it is are less repeatable against an upright
    /// image 0 than the turned copy's, so this finds fewer matches than [`Source::Extract`].
    Describe {
        extractor: &'a Extractor,
        image1: &'a Path,
        cache: Option<&'a Path>,
    },
}

impl Source<'_> {
    fn extractor(&self) -> &Extractor {
        match self {
            Source::Extract { extractor, .. } | Source::Describe { extractor, .. } => extractor,
        }
    }
}

/// One turn's candidate: image 1 as the turned copy shows it, and (when they are not image
/// 1's upright keypoints) the same features in image 1's pixels.
struct Candidate {
    turned: Features,
    upright: Option<Features>,
}

/// Matches `f0` against image 1 (`f1`, its upright features) tried at `turns` turns, the
/// turned copies from `source`; with 1 it is `matcher.match_features(f0, f1)`. `seed` draws the
/// votes' pairs and seeds the RANSAC.
pub fn match_turned(
    matcher: &dyn Matcher,
    f0: &Features,
    f1: &Features,
    source: Source,
    turns: usize,
    seed: u64,
) -> Result<TurnedMatches> {
    let extractor = source.extractor();
    check_turns(turns, extractor, matches!(source, Source::Describe { .. }))?;
    if turns == 1 || f0.is_empty() || f1.is_empty() {
        return Ok(TurnedMatches {
            matches: matcher.match_features(f0, f1)?,
            degrees: 0.0,
            features1: None,
            trials: Vec::new(),
        });
    }
    let degrees: Vec<f64> = (0..turns)
        .map(|k| 360.0 * k as f64 / turns as f64)
        .collect();
    let untried = |d: f64| Trial {
        degrees: d,
        votes: None,
        matches: None,
        inliers: None,
    };
    // The upright turn first: when its matches are confidently right ([`CONFIDENT_INLIERS`]),
    // nothing else is computed.
    let first = matcher.match_features(f0, f1)?;
    let first_inliers = geometric_inliers(f0, f1, &first, seed);
    let mut trials: Vec<Trial> = degrees.iter().map(|&d| untried(d)).collect();
    trials[0].matches = Some(first.len());
    trials[0].inliers = Some(first_inliers);
    if first_inliers >= CONFIDENT_INLIERS
        && first_inliers as f64 >= CONFIDENT_RATIO * first.len() as f64
    {
        tracing::debug!(
            "upright: {first_inliers} inliers of {} matches, no other turn tried",
            first.len()
        );
        return Ok(TurnedMatches {
            matches: first,
            degrees: 0.0,
            features1: None,
            trials,
        });
    }
    let mut candidates = other_turns(source, f1, &degrees[1..])?;
    let votes = vote(
        f0,
        f1,
        &candidates,
        extractor.rotation_invariant(),
        turns,
        seed,
    )?;
    trials[0].votes = Some(votes[0]);
    let best_votes = votes.iter().copied().fold(0.0, f64::max);
    let mut order: Vec<usize> = (1..turns).collect();
    order.sort_by(|&a, &b| votes[b].total_cmp(&votes[a]).then(a.cmp(&b)));
    // The upright turn, matched already, is always a contender, with its prior; the other
    // turns are matched in order of their votes while the votes hold up.
    let mut best = (
        0,
        UPRIGHT_FACTOR * first_inliers as f64 + UPRIGHT_MARGIN,
        first,
    );
    for &k in &order {
        let c = &candidates[k - 1];
        trials[k].votes = Some(votes[k]);
        if votes[k] < KEEP_SHARE * best_votes {
            continue;
        }
        let m = matcher.match_features(f0, &c.turned)?;
        let inliers = geometric_inliers(f0, c.upright.as_ref().unwrap_or(f1), &m, seed);
        trials[k].matches = Some(m.len());
        trials[k].inliers = Some(inliers);
        if inliers as f64 > best.1 {
            best = (k, inliers as f64, m);
        }
    }
    for t in &trials {
        tracing::debug!(
            "turn {} degrees: votes {:?}, matches {:?}, inliers {:?}",
            t.degrees,
            t.votes,
            t.matches,
            t.inliers
        );
    }
    let (k, _, matches) = best;
    let features1 = if k == 0 {
        None
    } else {
        candidates.swap_remove(k - 1).upright
    };
    Ok(TurnedMatches {
        matches,
        degrees: degrees[k],
        features1,
        trials,
    })
}

/// The candidates of the turns `degrees` (none of them upright): image 1 as each turned copy
/// shows it, made as `source` says.
fn other_turns(source: Source, f1: &Features, degrees: &[f64]) -> Result<Vec<Candidate>> {
    let extractor = source.extractor();
    let moved = |d: f64, descriptors: Vec<f32>| {
        let turn = Turn::new(d, f1.image_size);
        Candidate {
            turned: turned_features(f1, &turn, descriptors),
            upright: None,
        }
    };
    match source {
        _ if extractor.rotation_invariant() => Ok(degrees
            .iter()
            .map(|&d| moved(d, f1.descriptors.clone()))
            .collect()),
        Source::Describe { image1, cache, .. } => degrees
            .iter()
            .map(|&d| {
                let q = Turn::new(d, f1.image_size)
                    .quarters()
                    .expect("check_turns allows only quarter turns here");
                Ok(moved(
                    d,
                    extractor.describe_turned_cached(image1, f1, q, cache)?,
                ))
            })
            .collect(),
        Source::Extract { image1, .. } => Ok(extractor
            .extract_file_at_turns(image1, degrees)?
            .into_iter()
            .zip(degrees)
            .map(|(turned, &d)| {
                let turn = Turn::new(d, f1.image_size);
                let upright = Features {
                    keypoints: turned.keypoints.iter().map(|&k| turn.inverse(k)).collect(),
                    image_size: f1.image_size,
                    ..turned.clone()
                };
                Candidate {
                    turned,
                    upright: Some(upright),
                }
            })
            .collect()),
    }
}

/// The votes of every turn, upright first (`f1`) then the `candidates`: nearest-neighbour
/// matches whose pairs agree with the turn ([`votes`]). Descriptors that turn with the image
/// (`invariant`) are the same at every turn: one nearest-neighbour pass.
fn vote(
    f0: &Features,
    f1: &Features,
    candidates: &[Candidate],
    invariant: bool,
    turns: usize,
    seed: u64,
) -> Result<Vec<f64>> {
    let nn = |g: &Features| -> Result<Vec<(usize, usize, f32)>> {
        Ok(crate::matchers::nn::mutual_nn(f0, g, Some(VOTE_RATIO))?.pairs())
    };
    let shared = nn(f1)?;
    let half_step = 180.0 / turns as f64;
    let mut out = vec![votes(f0, f1, &shared, half_step, seed)];
    for c in candidates {
        let own;
        let pairs = if invariant {
            &shared
        } else {
            own = nn(&c.turned)?;
            &own
        };
        out.push(votes(f0, &c.turned, pairs, half_step, seed));
    }
    Ok(out)
}

/// Fundamental-matrix inliers of a pair's matches (LO-RANSAC at [`inlier_threshold`]); 0 with
/// fewer than 8 matches or no consensus.
fn geometric_inliers(f0: &Features, f1: &Features, m: &Matches, seed: u64) -> usize {
    let pairs = m.pairs();
    if pairs.len() < 8 {
        return 0;
    }
    let p = |k: [f32; 2]| [k[0] as f64, k[1] as f64];
    let (p0, p1): (Vec<_>, Vec<_>) = pairs
        .iter()
        .map(|&(i, j, _)| (p(f0.keypoints[i]), p(f1.keypoints[j])))
        .unzip();
    let o = crate::geometry::lo_options(
        inlier_threshold(f1),
        seed,
        crate::geometry::Estimator::LoRansac,
    );
    crate::geometry::lo_ransac_fundamental(&p0, &p1, &o)
        .map_or(0, |e| e.inliers.iter().filter(|&&i| i).count())
}

/// The cheap score of a turn: the share of pairs of nearest-neighbour matches `nn` whose
/// keypoint vector turns by less than `half_step` degrees between image 0 and the turned image
/// 1 (`g`), times the number of matches. Pairs closer than 1 % of image 0's longer side in it
/// are not drawn (their angle is noise).
fn votes(
    f0: &Features,
    g: &Features,
    nn: &[(usize, usize, f32)],
    half_step: f64,
    seed: u64,
) -> f64 {
    let n = nn.len();
    if n < 2 {
        return 0.0;
    }
    let min_len = 0.01 * f0.image_size.0.max(f0.image_size.1) as f64;
    let all = n * (n - 1) / 2;
    let mut state = seed ^ 0x9e37_79b9_7f4a_7c15;
    let mut next = move || {
        // xorshift64*
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        state.wrapping_mul(0x2545_f491_4f6c_dd1d)
    };
    let (mut drawn, mut agree) = (0usize, 0usize);
    let mut judge = |a: usize, b: usize| {
        let (i0, j0, _) = nn[a];
        let (i1, j1, _) = nn[b];
        let (p, q) = (f0.keypoints[i0], f0.keypoints[i1]);
        let (u, v) = (g.keypoints[j0], g.keypoints[j1]);
        let (dx0, dy0) = ((q[0] - p[0]) as f64, (q[1] - p[1]) as f64);
        let (dx1, dy1) = ((v[0] - u[0]) as f64, (v[1] - u[1]) as f64);
        if dx0.hypot(dy0) < min_len || dx1.hypot(dy1) < min_len {
            return;
        }
        let d = (dy1.atan2(dx1) - dy0.atan2(dx0)).to_degrees();
        let d = (d + 180.0).rem_euclid(360.0) - 180.0;
        drawn += 1;
        if d.abs() < half_step {
            agree += 1;
        }
    };
    if all <= VOTE_PAIRS {
        for a in 0..n {
            for b in a + 1..n {
                judge(a, b);
            }
        }
    } else {
        for _ in 0..VOTE_PAIRS {
            let a = (next() % n as u64) as usize;
            let b = (next() % n as u64) as usize;
            if a != b {
                judge(a, b);
            }
        }
    }
    if drawn == 0 {
        return 0.0;
    }
    n as f64 * agree as f64 / drawn as f64
}
