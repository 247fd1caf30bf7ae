//! The training cache: synthetic pairs with their SIFT features and homographies, one shard per
//! photo (`train/<i>.safetensors` or `val/<i>.safetensors`), written once and resumable.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use crate::data::synthetic::{self, HomographyRanges};
use crate::error::{Error, Result};
use crate::features::sift::{self, SiftOptions};
use crate::geometry::Mat3;
use crate::types::Features;

/// One cached pair.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedPair {
    pub f0: Features,
    pub f1: Features,
    pub h: Mat3,
}

/// Settings of `prepare`.
#[derive(Debug, Clone)]
pub struct PrepareOptions {
    pub images: PathBuf,
    pub out: PathBuf,
    pub pairs_per_image: usize,
    pub size: (u32, u32),
    pub sift: SiftOptions,
    /// Ranges of the random homographies.
    pub ranges: HomographyRanges,
    pub seed: u64,
    /// Every `val_every`-th photo (by name order) is held out for validation.
    pub val_every: usize,
}

/// Shard path of photo `i`.
pub fn shard_path(out: &Path, i: usize, val_every: usize) -> PathBuf {
    let split = if val_every > 0 && i.is_multiple_of(val_every) {
        "val"
    } else {
        "train"
    };
    out.join(split).join(format!("{i:05}.safetensors"))
}

/// The file of a cache folder that records what its shards were made from.
pub const PREPARE_RECORD: &str = "prepare.json";

/// A fingerprint of the photos a cache is made from: their names, in order (a shard's index is
/// its photo's), and their contents.
pub(crate) fn photos_fingerprint(images: &Path, names: &[String]) -> Result<String> {
    let mut h = crate::io::FNV_OFFSET;
    for n in names {
        let path = images.join(n);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        h = crate::io::fnv1a(h, n.bytes().chain([0]));
        h = crate::io::fnv1a(
            h,
            crate::io::fnv1a(crate::io::FNV_OFFSET, bytes).to_le_bytes(),
        );
    }
    Ok(format!("{h:016x}"))
}

/// The [`PREPARE_RECORD`] entries of the synthetic pairs' recipe.
pub(crate) fn synthetic_record(
    pairs_per_image: usize,
    size: (u32, u32),
    ranges: &HomographyRanges,
    seed: u64,
    val_every: usize,
) -> [(String, String); 5] {
    [
        ("pairs_per_image".to_string(), pairs_per_image.to_string()),
        ("size".to_string(), format!("{}x{}", size.0, size.1)),
        ("ranges".to_string(), format!("{ranges:?}")),
        ("seed".to_string(), seed.to_string()),
        ("val_every".to_string(), val_every.to_string()),
    ]
}

/// Checks `out`'s [`PREPARE_RECORD`] against `record` (the settings and photos that decide every
/// shard), or writes it for a new cache. Resuming a cache made from other settings or other
/// photos would mix two recipes (or serve a replaced photo's stale pairs), and a folder that
/// holds files but no record is not a cache of this version: both are refused.
pub(crate) fn check_prepare_record(out: &Path, record: &BTreeMap<String, String>) -> Result<()> {
    let path = out.join(PREPARE_RECORD);
    match std::fs::read(&path) {
        Ok(bytes) => {
            let have: BTreeMap<String, String> = serde_json::from_slice(&bytes)
                .map_err(|e| Error::InvalidInput(format!("{} is corrupt ({e})", path.display())))?;
            let differ: Vec<&str> = record
                .keys()
                .chain(have.keys())
                .filter(|k| have.get(*k) != record.get(*k))
                .map(String::as_str)
                .collect::<std::collections::BTreeSet<_>>()
                .into_iter()
                .collect();
            if !differ.is_empty() {
                return Err(Error::InvalidInput(format!(
                    "{} was prepared from other settings or photos (differing: {}); prepare into \
                     a new output folder (option `out`), or delete this one",
                    out.display(),
                    differ.join(", ")
                )));
            }
            Ok(())
        }
        Err(_) => {
            let occupied = std::fs::read_dir(out).is_ok_and(|mut d| d.next().is_some());
            if occupied {
                return Err(Error::InvalidInput(format!(
                    "{} is not empty and has no {PREPARE_RECORD}: not a cache this version can \
                     resume; prepare into a new output folder (option `out`)",
                    out.display()
                )));
            }
            std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
            crate::io::write_atomic(
                &path,
                &serde_json::to_vec_pretty(record).expect("serializes"),
            )
        }
    }
}

/// Makes the cache; photos whose shard exists are skipped (resume), after checking that the
/// cache was made from the same settings and photos ([`PREPARE_RECORD`]). Returns (written,
/// skipped).
pub fn prepare(
    o: &PrepareOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<(usize, usize)> {
    let names = crate::io::list_images(&o.images)?;
    let mut record: BTreeMap<String, String> = o.sift.metadata().into_iter().collect();
    record.extend(synthetic_record(
        o.pairs_per_image,
        o.size,
        &o.ranges,
        o.seed,
        o.val_every,
    ));
    record.extend([
        ("kind".to_string(), "sift".to_string()),
        ("photos".to_string(), photos_fingerprint(&o.images, &names)?),
    ]);
    check_prepare_record(&o.out, &record)?;
    let spec = Synthetic {
        images: &o.images,
        out: &o.out,
        names: &names,
        pairs_per_image: o.pairs_per_image,
        size: o.size,
        ranges: &o.ranges,
        seed: o.seed,
        val_every: o.val_every,
        shard: (0, 1),
    };
    write_synthetic_shards(
        &spec,
        |p| {
            Ok(CachedPair {
                f0: sift::extract(&p.view0, &o.sift)?,
                f1: sift::extract(&p.view1, &o.sift)?,
                h: p.h,
            })
        },
        write_shard,
        |i| progress(i, names.len()),
    )
}

/// The synthetic half of a cache: its photos and how their pairs are drawn.
pub(crate) struct Synthetic<'a> {
    pub images: &'a Path,
    pub out: &'a Path,
    /// The photos, by name order (a shard's index is its photo's).
    pub names: &'a [String],
    pub pairs_per_image: usize,
    pub size: (u32, u32),
    pub ranges: &'a HomographyRanges,
    pub seed: u64,
    pub val_every: usize,
    /// This job's share (I, N): the photos whose index is I modulo N.
    pub shard: (usize, usize),
}

/// Writes the shard of every photo of `s` that has none yet (resume): its pairs drawn in
/// parallel, each with its own seed (so the order of work does not change the result), each
/// turned into a record by `make`, all written by `write(path, records, photo name)`.
/// `progress(i + 1)` after photo `i`. Returns (written, skipped).
pub(crate) fn write_synthetic_shards<P: Send>(
    s: &Synthetic,
    make: impl Fn(&synthetic::SyntheticPair) -> Result<P> + Sync,
    write: impl Fn(&Path, &[P], &str) -> Result<()>,
    mut progress: impl FnMut(usize),
) -> Result<(usize, usize)> {
    let (part, parts) = (s.shard.0, s.shard.1.max(1));
    let (mut written, mut skipped) = (0, 0);
    for (i, name) in s.names.iter().enumerate() {
        if i % parts != part {
            continue;
        }
        let path = shard_path(s.out, i, s.val_every);
        if path.exists() {
            skipped += 1;
            progress(i + 1);
            continue;
        }
        let photo = crate::image::load_gray(&s.images.join(name))?;
        let pairs = (0..s.pairs_per_image)
            .into_par_iter()
            .map(|k| {
                let seed = s.seed.wrapping_mul(0x9e3779b97f4a7c15) ^ ((i as u64) << 20) ^ k as u64;
                make(&synthetic::make_pair(
                    &photo, s.size.0, s.size.1, s.ranges, seed,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        std::fs::create_dir_all(path.parent().expect("has a parent"))
            .map_err(|e| Error::io(&path, e))?;
        write(&path, &pairs, name)?;
        written += 1;
        progress(i + 1);
    }
    Ok((written, skipped))
}

fn write_shard(path: &Path, pairs: &[CachedPair], source: &str) -> Result<()> {
    let dev = Device::Cpu;
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    for (k, p) in pairs.iter().enumerate() {
        push_features(&mut tensors, k, &p.f0, &p.f1)?;
        let h: Vec<f64> = p.h.iter().flatten().copied().collect();
        tensors.push((format!("{k}.h"), Tensor::from_vec(h, (3, 3), &dev)?));
    }
    let meta: HashMap<String, String> = [
        ("pairs".to_string(), pairs.len().to_string()),
        ("source".to_string(), source.to_string()),
    ]
    .into();
    let bytes = crate::weights::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), meta)
        .map_err(|e| Error::InvalidInput(format!("cannot serialize a shard: {e}")))?;
    crate::io::write_atomic(path, &bytes)
}

/// Refuses a folder that is not a cache of `prepare` of `kind` (`sift`, `distill`), with what
/// it is instead.
pub(crate) fn check_cache_kind(cache: &Path, kind: &str) -> Result<()> {
    let record = cache.join(PREPARE_RECORD);
    let what = match std::fs::read(&record) {
        Err(_) if !cache.is_dir() => format!("{} does not exist", cache.display()),
        Err(_) => format!("{} has no {PREPARE_RECORD}", cache.display()),
        Ok(b) => match serde_json::from_slice::<BTreeMap<String, String>>(&b) {
            Ok(r) if r.get("kind").map(String::as_str) == Some(kind) => return Ok(()),
            Ok(r) => format!(
                "{} is a cache of `prepare --features {}`",
                cache.display(),
                r.get("extractor").map_or("?", String::as_str)
            ),
            Err(e) => format!("{} is corrupt ({e})", record.display()),
        },
    };
    let make = if kind == "sift" {
        "`clustergnn prepare` makes a SIFT cache for `train`"
    } else {
        "`clustergnn prepare --features disk|aliked` makes one for `distill`"
    };
    Err(Error::InvalidInput(format!(
        "not a training cache: {what}; {make}"
    )))
}

/// The shard files of a split folder in name order: `*.safetensors`, without the hidden
/// temporary files of an interrupted atomic write (`.<name>.tmp<pid>`).
pub(crate) fn shard_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = match std::fs::read_dir(dir) {
        Ok(rd) => rd
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| {
                p.extension().is_some_and(|x| x == "safetensors")
                    && !p
                        .file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with('.'))
            })
            .collect(),
        Err(_) => return vec![],
    };
    files.sort();
    files
}

/// Reads every shard of a split (`train` or `val`), in name order; a folder that is not a SIFT
/// cache of `prepare` is refused, naming what it is.
pub fn load_split(cache: &Path, split: &str) -> Result<Vec<CachedPair>> {
    check_cache_kind(cache, "sift")?;
    let dir = cache.join(split);
    let files = shard_files(&dir);
    let mut out = Vec::new();
    for f in files {
        let bytes = std::fs::read(&f).map_err(|e| Error::io(&f, e))?;
        let bad = |m: String| Error::InvalidInput(format!("cache shard {}: {m}", f.display()));
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let n: usize = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("pairs"))
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| bad("no pair count".into()))?;
        let map = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| bad(e.to_string()))?;
        let get = |name: String| {
            map.get(&name)
                .cloned()
                .ok_or_else(|| bad(format!("no {name}")))
        };
        for k in 0..n {
            let (f0, f1) = read_features(&map, k, &bad)?;
            let h = get(format!("{k}.h"))?.to_vec2::<f64>()?;
            out.push(CachedPair {
                f0,
                f1,
                h: [
                    [h[0][0], h[0][1], h[0][2]],
                    [h[1][0], h[1][1], h[1][2]],
                    [h[2][0], h[2][1], h[2][2]],
                ],
            });
        }
    }
    Ok(out)
}

/// Appends pair `k`'s features as shard tensors (`<k>.keypoints0`, `.scores0`,
/// `.descriptors0`, `.size0`, and the same with 1).
pub(crate) fn push_features(
    tensors: &mut Vec<(String, Tensor)>,
    k: usize,
    f0: &Features,
    f1: &Features,
) -> Result<()> {
    let dev = Device::Cpu;
    for (tag, f) in [("0", f0), ("1", f1)] {
        let t = f.to_tensors(&dev)?;
        tensors.push((format!("{k}.keypoints{tag}"), t.keypoints));
        tensors.push((format!("{k}.scores{tag}"), t.scores));
        tensors.push((format!("{k}.descriptors{tag}"), t.descriptors));
        tensors.push((
            format!("{k}.size{tag}"),
            Tensor::new(&[f.image_size.0, f.image_size.1], &dev)?,
        ));
    }
    Ok(())
}

/// Reads pair `k`'s features written by [`push_features`], checked by
/// [`Features::validate`]; `bad` makes the error of a missing or damaged entry.
pub(crate) fn read_features(
    map: &HashMap<String, Tensor>,
    k: usize,
    bad: &dyn Fn(String) -> Error,
) -> Result<(Features, Features)> {
    let get = |name: String| {
        map.get(&name)
            .cloned()
            .ok_or_else(|| bad(format!("no {name}")))
    };
    let feat = |tag: &str| -> Result<Features> {
        let kp = get(format!("{k}.keypoints{tag}"))?.to_vec2::<f32>()?;
        let d = get(format!("{k}.descriptors{tag}"))?;
        let size = get(format!("{k}.size{tag}"))?.to_vec1::<u32>()?;
        if d.rank() != 2 || size.len() != 2 {
            return Err(bad(format!("pair {k}: misshapen features")));
        }
        let f = Features {
            keypoints: kp.into_iter().map(|r| [r[0], r[1]]).collect(),
            scores: get(format!("{k}.scores{tag}"))?.to_vec1()?,
            descriptors: d.flatten_all()?.to_vec1()?,
            descriptor_dim: d.dim(1)?,
            image_size: (size[0], size[1]),
        };
        f.validate(&format!("pair {k} view {tag}"))
            .map_err(|e| bad(e.to_string()))?;
        Ok(f)
    };
    Ok((feat("0")?, feat("1")?))
}
