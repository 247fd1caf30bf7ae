//! The distillation cache (`prepare --features disk|aliked`): synthetic homography pairs of the
//! training photos and real pairs of one scene, their features, labels and the teacher's
//! targets, written in shards and read back by split.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use crate::data::synthetic::HomographyRanges;
use crate::error::{Error, Result};
use crate::features::Extractor;
use crate::geometry::Mat3;
use crate::image::{RgbImage, load_rgb_with};
use crate::model::lightglue::{LightGlue, TeacherTargets};
use crate::types::Features;

use super::{RECORD_EXTRACTOR, TEACHER_MIN_PROBABILITY};

/// One training pair: features, the homography when it is synthetic, the teacher's targets.
#[derive(Debug, Clone, PartialEq)]
pub struct DistillPair {
    pub f0: Features,
    pub f1: Features,
    pub h: Option<Mat3>,
    pub teacher: TeacherTargets,
}

/// Settings of `prepare --features disk|aliked`.
pub struct DistillPrepare {
    pub images: PathBuf,
    pub out: PathBuf,
    pub pairs_per_image: usize,
    pub size: (u32, u32),
    pub ranges: HomographyRanges,
    pub seed: u64,
    /// Every `val_every`-th photo (by name order) is held out for validation.
    pub val_every: usize,
    /// Real pairs (file names in `images`) with the teacher as their only target.
    pub real_pairs: Vec<(String, String)>,
    /// This job's share (I, N): photos and real pairs whose index is I modulo N.
    pub shard: (usize, usize),
}

/// Consecutive photos (name order) that share the prefix before `__` and whose prefix is one of
/// `scenes`: the real pairs of the multi-view folders of the training photos.
pub fn consecutive_pairs(names: &[String], scenes: &[&str]) -> Vec<(String, String)> {
    let prefix = |n: &str| n.split("__").next().unwrap_or("").to_string();
    names
        .windows(2)
        .filter(|w| {
            let p = prefix(&w[0]);
            p == prefix(&w[1]) && scenes.iter().any(|s| p.starts_with(s))
        })
        .map(|w| (w[0].clone(), w[1].clone()))
        .collect()
}

/// The features of a distillation cache: `synthetic` runs on the crops of the synthetic pairs,
/// `real` on the photos of the real pairs (DISK / ALIKED; the two may differ in size only).
pub struct DistillFeatures<'a> {
    pub synthetic: &'a Extractor,
    pub real: &'a Extractor,
}

/// Makes the cache: `train/<i>.safetensors` and `val/<i>.safetensors` per photo (synthetic
/// pairs) and `real/<k>.safetensors` per real pair. Existing shards are kept (resume); a
/// shard is written under a temporary name and renamed, so a killed run leaves none half
/// written; a cache made from other settings or photos is refused
/// ([`crate::train::cache::PREPARE_RECORD`]). Returns (written, skipped).
pub fn prepare(
    o: &DistillPrepare,
    features: DistillFeatures,
    teacher: &LightGlue,
    mut progress: impl FnMut(usize, usize),
) -> Result<(usize, usize)> {
    let names = crate::io::list_images(&o.images)?;
    if names.is_empty() {
        return Err(Error::InvalidInput(format!(
            "no images in {}",
            o.images.display()
        )));
    }
    let (synth, real_x) = (features.synthetic, features.real);
    if synth.name() != real_x.name() || synth.name() == "sift" {
        return Err(Error::InvalidInput(format!(
            "a distillation cache takes DISK or ALIKED features, one kind for both its synthetic \
             and real pairs (got {} and {})",
            synth.name(),
            real_x.name()
        )));
    }
    // The synthetic extractor's metadata under its keys (a DISK cache's record is as before);
    // the real pairs' settings only where they differ.
    let mut record: std::collections::BTreeMap<String, String> =
        synth.metadata().into_iter().collect();
    if real_x.metadata() != synth.metadata() {
        record.insert(
            "real_options".to_string(),
            serde_json::to_string(
                &real_x
                    .metadata()
                    .into_iter()
                    .collect::<std::collections::BTreeMap<_, _>>(),
            )
            .expect("serializes"),
        );
    }
    let real: Vec<String> = o
        .real_pairs
        .iter()
        .map(|(a, b)| format!("{a} {b}"))
        .collect();
    record.extend(crate::train::cache::synthetic_record(
        o.pairs_per_image,
        o.size,
        &o.ranges,
        o.seed,
        o.val_every,
    ));
    record.extend([
        ("kind".to_string(), "distill".to_string()),
        ("real_pairs".to_string(), real.join(", ")),
        (
            "teacher_min_probability".to_string(),
            TEACHER_MIN_PROBABILITY.to_string(),
        ),
        (
            "photos".to_string(),
            crate::train::cache::photos_fingerprint(&o.images, &names)?,
        ),
    ]);
    crate::train::cache::check_prepare_record(&o.out, &record)?;
    let total = names.len() + o.real_pairs.len();
    let teach = |f0: Features, f1: Features, h: Option<Mat3>| -> Result<DistillPair> {
        let teacher = teacher.teacher_targets(&f0, &f1, TEACHER_MIN_PROBABILITY)?;
        Ok(DistillPair { f0, f1, h, teacher })
    };
    let (part, parts) = (o.shard.0, o.shard.1.max(1));
    let spec = crate::train::cache::Synthetic {
        images: &o.images,
        out: &o.out,
        names: &names,
        pairs_per_image: o.pairs_per_image,
        size: o.size,
        ranges: &o.ranges,
        seed: o.seed,
        val_every: o.val_every,
        shard: (part, parts),
    };
    let (mut written, mut skipped) = crate::train::cache::write_synthetic_shards(
        &spec,
        |p| {
            let f0 = synth.extract_rgb(&RgbImage::from_gray(&p.view0))?;
            let f1 = synth.extract_rgb(&RgbImage::from_gray(&p.view1))?;
            teach(f0, f1, Some(p.h))
        },
        write_shard,
        |i| progress(i, total),
    )?;
    for (k, (a, b)) in o.real_pairs.iter().enumerate() {
        let path = o.out.join("real").join(format!("{k:05}.safetensors"));
        if k % parts != part {
            continue;
        }
        if path.exists() {
            skipped += 1;
            progress(names.len() + k + 1, total);
            continue;
        }
        let load = |n: &str| load_rgb_with(&o.images.join(n), real_x.apply_exif());
        let f0 = real_x.extract_rgb(&load(a)?)?;
        let f1 = real_x.extract_rgb(&load(b)?)?;
        write_shard(&path, &[teach(f0, f1, None)?], &format!("{a} {b}"))?;
        written += 1;
        progress(names.len() + k + 1, total);
    }
    Ok((written, skipped))
}

/// The extractor (`disk`, `aliked`) a distillation cache was prepared with, from its
/// [`crate::train::cache::PREPARE_RECORD`]: it decides the teacher and the student's features.
pub fn cache_extractor(cache: &Path) -> Result<String> {
    let path = cache.join(crate::train::cache::PREPARE_RECORD);
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let record: std::collections::BTreeMap<String, String> = serde_json::from_slice(&bytes)
        .map_err(|e| Error::InvalidInput(format!("{} is corrupt ({e})", path.display())))?;
    match record.get(RECORD_EXTRACTOR).map(String::as_str) {
        Some(x @ ("disk" | "aliked")) => Ok(x.to_string()),
        other => Err(Error::InvalidInput(format!(
            "{} names no DISK or ALIKED extractor ({other:?}): not a cache of `prepare \
             --features disk|aliked`",
            path.display()
        ))),
    }
}

/// Writes pairs as one safetensors shard (atomically).
pub fn write_shard(path: &Path, pairs: &[DistillPair], source: &str) -> Result<()> {
    let dev = Device::Cpu;
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    for (k, p) in pairs.iter().enumerate() {
        crate::train::cache::push_features(&mut tensors, k, &p.f0, &p.f1)?;
        if let Some(h) = &p.h {
            let h: Vec<f64> = h.iter().flatten().copied().collect();
            tensors.push((format!("{k}.h"), Tensor::from_vec(h, (3, 3), &dev)?));
        }
        let t = &p.teacher;
        let e = t.entries.len();
        let ij: Vec<u32> = t.entries.iter().flat_map(|&(i, j, _)| [i, j]).collect();
        let pr: Vec<f32> = t.entries.iter().map(|e| e.2).collect();
        tensors.push((
            format!("{k}.teacher_ij"),
            Tensor::from_vec(ij, (e, 2), &dev)?,
        ));
        tensors.push((format!("{k}.teacher_p"), Tensor::from_vec(pr, e, &dev)?));
        tensors.push((
            format!("{k}.teacher_z0"),
            Tensor::from_slice(&t.z0, t.z0.len(), &dev)?,
        ));
        tensors.push((
            format!("{k}.teacher_z1"),
            Tensor::from_slice(&t.z1, t.z1.len(), &dev)?,
        ));
    }
    let meta: HashMap<String, String> = [
        ("pairs".to_string(), pairs.len().to_string()),
        ("source".to_string(), source.to_string()),
        ("kind".to_string(), "distill".to_string()),
    ]
    .into();
    let bytes = crate::weights::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), meta)
        .map_err(|e| Error::InvalidInput(format!("cannot serialize a shard: {e}")))?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    crate::io::write_atomic(path, &bytes)
}

/// Reads every shard of a split (`train`, `val` or `real`), in name order; the shards are
/// checked (sizes, indices in range, finite values), so a damaged cache is an error.
pub fn load_split(cache: &Path, split: &str) -> Result<Vec<DistillPair>> {
    crate::train::cache::check_cache_kind(cache, "distill")?;
    let dir = cache.join(split);
    let files = crate::train::cache::shard_files(&dir);
    let mut out = Vec::new();
    for f in files {
        let (map, meta) = crate::weights::read_safetensors(&f, "cache shard")?;
        let bad = |m: String| Error::InvalidInput(format!("cache shard {}: {m}", f.display()));
        if meta.get("kind").map(String::as_str) != Some("distill") {
            return Err(bad(
                "not a distillation shard (made by `prepare --features disk|aliked`)".into(),
            ));
        }
        let n: usize = meta
            .get("pairs")
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| bad("no pair count".into()))?;
        let get = |name: String| {
            map.get(&name)
                .cloned()
                .ok_or_else(|| bad(format!("no {name}")))
        };
        for k in 0..n {
            let (f0, f1) = crate::train::cache::read_features(&map, k, &bad)?;
            let h = match map.get(&format!("{k}.h")) {
                Some(h) => {
                    let h = h.to_vec2::<f64>()?;
                    Some([
                        [h[0][0], h[0][1], h[0][2]],
                        [h[1][0], h[1][1], h[1][2]],
                        [h[2][0], h[2][1], h[2][2]],
                    ])
                }
                None => None,
            };
            let ij = get(format!("{k}.teacher_ij"))?
                .flatten_all()?
                .to_vec1::<u32>()?;
            let p = get(format!("{k}.teacher_p"))?.to_vec1::<f32>()?;
            let z0 = get(format!("{k}.teacher_z0"))?.to_vec1::<f32>()?;
            let z1 = get(format!("{k}.teacher_z1"))?.to_vec1::<f32>()?;
            if ij.len() != 2 * p.len() || z0.len() != f0.len() || z1.len() != f1.len() {
                return Err(bad(format!(
                    "pair {k}: teacher targets do not fit the features"
                )));
            }
            let entries: Vec<(u32, u32, f32)> = ij
                .chunks_exact(2)
                .zip(&p)
                .map(|(c, &p)| (c[0], c[1], p))
                .collect();
            if entries.iter().any(|&(i, j, p)| {
                i as usize >= f0.len() || j as usize >= f1.len() || !(0.0..=1.0).contains(&p)
            }) || z0.iter().chain(&z1).any(|z| !z.is_finite())
            {
                return Err(bad(format!("pair {k}: teacher targets out of range")));
            }
            out.push(DistillPair {
                f0,
                f1,
                h,
                teacher: TeacherTargets { entries, z0, z1 },
            });
        }
    }
    Ok(out)
}
