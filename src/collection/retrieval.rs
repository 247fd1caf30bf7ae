//! Image retrieval for choosing the pairs of a large collection: a global descriptor per image
//! from its local features, VLAD (Jégou et al., CVPR 2010) with intra-normalization (Arandjelović
//! and Zisserman, "All about VLAD", CVPR 2013), over a visual vocabulary fitted by spherical
//! k-means; then, for each image, its `k` most similar images by cosine.
//!
//! - Vocabulary: `clusters` unit centers `c_k` of the (unit) local descriptors of training
//!   photos ([`Vocabulary::fit`], the crate's one k-means: [`spherical_kmeans`]).
//! - VLAD of an image: each unit descriptor `x` joins its nearest center by cosine;
//!   `v_k = sum (x - c_k)` over its members; each `v_k` L2-normalized (intra-normalization: a
//!   burst of similar descriptors, a repeated texture, cannot dominate), the concatenation
//!   L2-normalized. `clusters x dim` values (64 x 128 = 8192 for SIFT or DISK).
//! - Search: exact, the similarity matrix in blocks of queries ([`top_k`]): `n^2 x 8192`
//!   multiply-adds; measured on 2 cores (`examples/retrieval_timing.rs`) 6.5 s for 10^4
//!   images, so about 11 minutes for 10^5 (and 6.6 GB: the descriptors and candle's copy).
//!   Beyond that the field reduces the dimension (PCA-whitening to 256-4096 values) and
//!   searches approximately (an inverted file with product quantization, as faiss does); not
//!   built here.
//! - A collection's global descriptors are kept in a [`GlobalStore`] file next to its
//!   features, keyed by image name and content: adding images computes only theirs.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::features::Extractor;
use crate::model::cluster::{KmeansInit, nearest, spherical_kmeans};
use crate::types::Features;

/// The `network` name in a vocabulary file's metadata.
pub const VOCABULARY_NETWORK: &str = "vlad-vocabulary";

/// The descriptor space of an extractor's features: a vocabulary fitted in one applies only
/// to features of the same space (`sift`, `sift-root`, `disk`, `aliked-n16`, ...).
pub fn descriptor_space(x: &Extractor) -> String {
    match x {
        Extractor::Sift(o) if o.root_sift => "sift-root".to_string(),
        Extractor::Sift(_) => "sift".to_string(),
        Extractor::Disk(..) => "disk".to_string(),
        Extractor::Aliked(net, _) => net.variant.name().to_string(),
        Extractor::Custom(x) => x.name().to_string(),
    }
}

/// The descriptor spaces with a shipped vocabulary (`models/vlad-<space>.safetensors`).
pub fn shipped_spaces() -> Vec<String> {
    let mut out: Vec<String> = crate::pretrained::shipped_dirs()
        .iter()
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flatten()
        .filter_map(|e| {
            let n = e.ok()?.file_name().to_string_lossy().to_string();
            Some(
                n.strip_prefix("vlad-")?
                    .strip_suffix(".safetensors")?
                    .to_string(),
            )
        })
        .collect();
    out.sort();
    out.dedup();
    out
}

/// How a vocabulary was made; stored in its file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VocabularyConfig {
    /// [`descriptor_space`] of the features it was fitted on.
    pub descriptors: String,
    pub clusters: usize,
    pub dim: usize,
    /// Provenance: photos, descriptors used, Lloyd iterations, seed.
    pub images: usize,
    pub samples: usize,
    pub iterations: usize,
    pub seed: u64,
}

/// A visual vocabulary: unit centers, `clusters x dim`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Vocabulary {
    pub config: VocabularyConfig,
    centers: Vec<f32>,
}

/// A seeded choice of at most `n` of `len` indices, in increasing order.
fn sample_indices(len: usize, n: usize, seed: u64) -> Vec<usize> {
    use rand::SeedableRng;
    use rand::seq::SliceRandom;
    if len <= n {
        return (0..len).collect();
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut idx: Vec<usize> = (0..len).collect();
    idx.shuffle(&mut rng);
    idx.truncate(n);
    idx.sort_unstable();
    idx
}

fn unit(row: &[f32]) -> impl Iterator<Item = f32> + '_ {
    let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
    let s = if n > 1e-12 { 1.0 / n } else { 0.0 };
    row.iter().map(move |v| v * s)
}

impl Vocabulary {
    /// Fits `clusters` centers on the descriptors of `features` (all of one [`descriptor_space`]
    /// `descriptors`): at most `per_image` of each image's (a seeded choice), k-means++ then
    /// `iterations` Lloyd steps, cosine assignment.
    pub fn fit(
        features: &[Features],
        descriptors: &str,
        clusters: usize,
        per_image: usize,
        iterations: usize,
        seed: u64,
    ) -> Result<Vocabulary> {
        let dim = features.first().map_or(0, |f| f.descriptor_dim);
        if features.iter().any(|f| f.descriptor_dim != dim) || dim == 0 {
            return Err(Error::InvalidInput(
                "a vocabulary needs features of one descriptor size".into(),
            ));
        }
        if !(1..=65536).contains(&clusters) {
            return Err(Error::InvalidInput(format!(
                "{clusters} clusters: need 1..=65536"
            )));
        }
        let mut x = Vec::new();
        for (i, f) in features.iter().enumerate() {
            for r in sample_indices(f.len(), per_image, seed ^ (i as u64).wrapping_mul(0x9e37)) {
                x.extend(unit(&f.descriptors[r * dim..(r + 1) * dim]));
            }
        }
        let samples = x.len() / dim;
        if samples < clusters {
            return Err(Error::InvalidInput(format!(
                "{samples} descriptors cannot make {clusters} clusters"
            )));
        }
        let c = spherical_kmeans(
            &[&x],
            dim,
            clusters,
            iterations,
            KmeansInit::PlusPlus { seed },
        )?;
        let centers: Vec<f32> = c.chunks_exact(dim).flat_map(unit).collect();
        Ok(Vocabulary {
            config: VocabularyConfig {
                descriptors: descriptors.to_string(),
                clusters,
                dim,
                images: features.len(),
                samples,
                iterations,
                seed,
            },
            centers,
        })
    }

    /// The unit centers, `clusters x dim`, row-major.
    pub fn centers(&self) -> &[f32] {
        &self.centers
    }

    /// Values of a global descriptor: `clusters x dim`.
    pub fn global_dim(&self) -> usize {
        self.config.clusters * self.config.dim
    }

    /// A fingerprint of the centers: global descriptors of two vocabularies never mix.
    pub fn fingerprint(&self) -> String {
        let bytes = self.centers.iter().flat_map(|v| v.to_le_bytes());
        format!(
            "{:016x}",
            crate::io::fnv1a(crate::io::FNV_OFFSET, bytes.collect::<Vec<u8>>())
        )
    }

    /// Writes the vocabulary (f32, config in the metadata), atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let t = Tensor::from_slice(
            &self.centers,
            (self.config.clusters, self.config.dim),
            &Device::Cpu,
        )?;
        let meta = serde_json::json!({
            "network": VOCABULARY_NETWORK,
            "config": self.config,
        });
        let metadata: HashMap<String, String> =
            [(crate::weights::METADATA_KEY.to_string(), meta.to_string())].into();
        crate::weights::save_safetensors(path, &[("centers".to_string(), t)], metadata, false)
    }

    /// Reads a vocabulary file, checked: the config, the centers' shape, finite unit rows.
    pub fn from_file(path: &Path) -> Result<Vocabulary> {
        let (map, meta) = crate::weights::load_safetensors(path)?;
        let bad = |msg: String| Error::Weights {
            path: path.to_path_buf(),
            msg,
        };
        let (network, config) = crate::weights::pretrained_info(&meta, path)?;
        if network != VOCABULARY_NETWORK {
            return Err(bad(format!(
                "these are {network} weights, not a retrieval vocabulary"
            )));
        }
        let config: VocabularyConfig = config
            .ok_or_else(|| bad("no vocabulary configuration".into()))
            .and_then(|c| {
                serde_json::from_value(c).map_err(|e| bad(format!("bad config ({e})")))
            })?;
        if !(1..=65536).contains(&config.clusters) || !(1..=4096).contains(&config.dim) {
            return Err(bad(format!(
                "{} clusters of {} values: out of range",
                config.clusters, config.dim
            )));
        }
        let t = crate::weights::get(&map, "centers", &[config.clusters, config.dim])?;
        let centers: Vec<f32> = t.flatten_all()?.to_vec1()?;
        if centers
            .chunks_exact(config.dim)
            .any(|r| (r.iter().map(|v| v * v).sum::<f32>().sqrt() - 1.0).abs() > 1e-3)
        {
            return Err(bad("centers that are not unit vectors".into()));
        }
        Ok(Vocabulary { config, centers })
    }

    /// The shipped vocabulary of an extractor's descriptor space
    /// (`models/vlad-<space>.safetensors`, see models/MODEL.md), or an error naming the
    /// spaces that have one.
    pub fn shipped(x: &Extractor) -> Result<Vocabulary> {
        let space = descriptor_space(x);
        let file = format!("vlad-{space}.safetensors");
        match crate::pretrained::shipped_path(&file) {
            Ok(p) => Vocabulary::from_file(&p),
            Err(_) => Err(Error::InvalidInput(format!(
                "no shipped retrieval vocabulary for {space} features (models/{file}); shipped: \
                 {}; fit one with `clustergnn vocabulary` and give it as option `vocabulary`",
                shipped_spaces().join(", ")
            ))),
        }
    }

    /// Refuses features of another descriptor space than the vocabulary's.
    pub fn check(&self, x: &Extractor) -> Result<()> {
        let space = descriptor_space(x);
        if space != self.config.descriptors {
            return Err(Error::InvalidInput(format!(
                "the vocabulary was fitted on {} descriptors, these features are {space}",
                self.config.descriptors
            )));
        }
        Ok(())
    }

    /// The VLAD of one image's features (module docs): unit length, or all zeros when the
    /// image has no keypoints.
    pub fn vlad(&self, f: &Features) -> Result<Vec<f32>> {
        let d = self.config.dim;
        if f.descriptor_dim != d && !f.is_empty() {
            return Err(Error::InvalidInput(format!(
                "descriptors of {} values, the vocabulary's have {d}",
                f.descriptor_dim
            )));
        }
        let mut v = vec![0f32; self.global_dim()];
        if f.is_empty() {
            return Ok(v);
        }
        let x: Vec<f32> = f.descriptors.chunks_exact(d).flat_map(unit).collect();
        let a = nearest(&x, d, &self.centers)?;
        for (row, &c) in x.chunks_exact(d).zip(&a) {
            let c = c as usize;
            let center = &self.centers[c * d..(c + 1) * d];
            for ((o, xv), cv) in v[c * d..(c + 1) * d].iter_mut().zip(row).zip(center) {
                *o += xv - cv;
            }
        }
        for block in v.chunks_exact_mut(d) {
            let n = block.iter().map(|x| x * x).sum::<f32>().sqrt();
            if n > 1e-12 {
                block.iter_mut().for_each(|x| *x /= n);
            }
        }
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        if n > 1e-12 {
            v.iter_mut().for_each(|x| *x /= n);
        }
        Ok(v)
    }
}

/// For each row of `global` (`n x dim`, unit rows), its `k` most similar other rows by cosine,
/// most similar first (ties by the lower index): exact, in blocks of queries so that memory
/// stays at about 64 MB of similarities whatever `n`.
pub fn top_k(global: &[f32], dim: usize, k: usize) -> Result<Vec<Vec<(usize, f32)>>> {
    if dim == 0 || !global.len().is_multiple_of(dim) {
        return Err(Error::InvalidInput(format!(
            "{} values are not rows of {dim}",
            global.len()
        )));
    }
    let n = global.len() / dim;
    let k = k.min(n.saturating_sub(1));
    if n == 0 {
        return Ok(Vec::new());
    }
    let dev = Device::Cpu;
    let all = Tensor::from_slice(global, (n, dim), &dev)?;
    let block = (16_000_000 / n).clamp(1, n);
    let mut out = Vec::with_capacity(n);
    let mut row: Vec<(usize, f32)> = Vec::with_capacity(n);
    for start in (0..n).step_by(block) {
        let b = block.min(n - start);
        let q = all.narrow(0, start, b)?;
        let sims: Vec<f32> = q.matmul(&all.t()?)?.flatten_all()?.to_vec1()?;
        for (r, s) in sims.chunks_exact(n).enumerate() {
            let i = start + r;
            row.clear();
            row.extend(s.iter().copied().enumerate().filter(|&(j, _)| j != i));
            let cmp = |a: &(usize, f32), b: &(usize, f32)| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0));
            if k < row.len() && k > 0 {
                row.select_nth_unstable_by(k - 1, cmp);
                row.truncate(k);
            }
            row.sort_by(cmp);
            row.truncate(k);
            out.push(row.clone());
        }
    }
    Ok(out)
}

/// The pairs of a retrieval: each image with each of its neighbours, a pair listed once
/// (as `(min, max)`, in increasing order), as hloc's `pairs_from_retrieval` deduplicates.
pub fn retrieval_pairs(neighbours: &[Vec<(usize, f32)>]) -> Vec<(usize, usize)> {
    let mut set = std::collections::BTreeSet::new();
    for (i, row) in neighbours.iter().enumerate() {
        for &(j, _) in row {
            set.insert((i.min(j), i.max(j)));
        }
    }
    set.into_iter().collect()
}

/// The global descriptors of a collection, stored in one file and reused: an image is looked
/// up by name and content hash, so a replaced image is described again; a store of another
/// vocabulary or other feature settings is not reused.
#[derive(Debug, Clone, Default)]
pub struct GlobalStore {
    /// name -> (content hash, global descriptor).
    entries: HashMap<String, (String, Vec<f32>)>,
}

/// What [`GlobalStore`] files record: vocabulary and features.
fn store_key(vocabulary: &Vocabulary, features: &Extractor) -> String {
    let meta: std::collections::BTreeMap<String, String> =
        features.metadata().into_iter().collect();
    format!(
        "{}|{}",
        vocabulary.fingerprint(),
        serde_json::to_string(&meta).expect("serializes")
    )
}

impl GlobalStore {
    /// The store at `path` when it exists and was made with this vocabulary and these feature
    /// settings; an empty store otherwise (a damaged file is an error: it is not overwritten
    /// silently).
    pub fn load(path: &Path, vocabulary: &Vocabulary, features: &Extractor) -> Result<GlobalStore> {
        if !path.exists() {
            return Ok(GlobalStore::default());
        }
        let bad = |m: &str| {
            Error::InvalidInput(format!(
                "global descriptor store {}: {m} (delete it to describe every image again)",
                path.display()
            ))
        };
        let (map, meta) = crate::weights::read_safetensors(path, "global descriptor store")
            .map_err(|e| bad(&format!("unreadable ({e})")))?;
        if meta.get("key") != Some(&store_key(vocabulary, features)) {
            tracing::info!(
                "{} was made with another vocabulary or other features: describing again",
                path.display()
            );
            return Ok(GlobalStore::default());
        }
        let names: Vec<String> = meta
            .get("names")
            .and_then(|s| serde_json::from_str(s).ok())
            .ok_or_else(|| bad("no image names"))?;
        let hashes: Vec<String> = meta
            .get("hashes")
            .and_then(|s| serde_json::from_str(s).ok())
            .ok_or_else(|| bad("no image hashes"))?;
        let dim = vocabulary.global_dim();
        let values: Vec<f32> = match map.get("global") {
            Some(t) if t.dims() == [names.len(), dim] => t
                .to_dtype(candle_core::DType::F32)?
                .flatten_all()?
                .to_vec1()?,
            None if names.is_empty() => Vec::new(),
            _ => return Err(bad("descriptors do not fit the names")),
        };
        if hashes.len() != names.len() || values.iter().any(|v| !v.is_finite()) {
            return Err(bad("damaged"));
        }
        let entries = names
            .into_iter()
            .zip(hashes)
            .zip(values.chunks_exact(dim.max(1)).map(<[f32]>::to_vec))
            .map(|((n, h), v)| (n, (h, v)))
            .collect();
        Ok(GlobalStore { entries })
    }

    /// Writes the store (names in order), atomically.
    pub fn save(&self, path: &Path, vocabulary: &Vocabulary, features: &Extractor) -> Result<()> {
        let mut names: Vec<&String> = self.entries.keys().collect();
        names.sort();
        let dim = vocabulary.global_dim();
        let values: Vec<f32> = names
            .iter()
            .flat_map(|n| self.entries[*n].1.iter().copied())
            .collect();
        let hashes: Vec<&String> = names.iter().map(|n| &self.entries[*n].0).collect();
        let meta: HashMap<String, String> = [
            ("key".to_string(), store_key(vocabulary, features)),
            (
                "names".to_string(),
                serde_json::to_string(&names).expect("serializes"),
            ),
            (
                "hashes".to_string(),
                serde_json::to_string(&hashes).expect("serializes"),
            ),
        ]
        .into();
        let tensors = if names.is_empty() {
            vec![]
        } else {
            vec![(
                "global".to_string(),
                Tensor::from_vec(values, (names.len(), dim), &Device::Cpu)?,
            )]
        };
        crate::weights::save_safetensors(path, &tensors, meta, false)
    }

    /// The stored descriptor of `name` when its content hash is `hash`.
    pub fn get(&self, name: &str, hash: &str) -> Option<&[f32]> {
        self.entries
            .get(name)
            .filter(|(h, _)| h == hash)
            .map(|(_, v)| v.as_slice())
    }

    pub fn insert(&mut self, name: &str, hash: String, global: Vec<f32>) {
        self.entries.insert(name.to_string(), (hash, global));
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// The largest collection the exact search takes: 10^5 images of 8,192 values are 3.3 GB of
/// descriptors (and as much again for the search's copy), about 11 minutes on 2 cores.
pub const MAX_EXACT_IMAGES: usize = 100_000;

/// The file in a collection's output folder that keeps its global descriptors.
pub const STORE_FILE: &str = "retrieval.safetensors";

/// Settings of [`collection_pairs`].
pub struct RetrievalOptions<'a> {
    pub images: &'a Path,
    pub names: &'a [String],
    pub features: &'a Extractor,
    pub vocabulary: &'a Vocabulary,
    /// Local features are cached here (`match-pairs`' `features/`), so matching reuses them.
    pub feature_cache: &'a Path,
    /// The [`GlobalStore`] file.
    pub store: PathBuf,
    pub k: usize,
}

/// What [`collection_pairs`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct Retrieval {
    pub pairs: Vec<(usize, usize)>,
    pub neighbours: Vec<Vec<(usize, f32)>>,
    /// Images described now, and reused from the store.
    pub described: usize,
    pub reused: usize,
}

/// The retrieval pairs of a collection: each image's global descriptor (from the store when
/// its content is unchanged, else from its cached local features), the store updated, then
/// each image's `k` nearest. `progress(done, total)` after each image.
pub fn collection_pairs(
    o: &RetrievalOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<Retrieval> {
    o.vocabulary.check(o.features)?;
    if o.k == 0 {
        return Err(Error::InvalidInput(
            "retrieval needs at least 1 neighbour per image".into(),
        ));
    }
    if o.names.len() > MAX_EXACT_IMAGES {
        return Err(Error::InvalidInput(format!(
            "{} images: the exact retrieval search takes up to {MAX_EXACT_IMAGES} (its time grows \
             with the square of the count); split the collection, or give pairs from an \
             approximate index (faiss) as option `pairs`",
            o.names.len()
        )));
    }
    let mut store = GlobalStore::load(&o.store, o.vocabulary, o.features)?;
    let dim = o.vocabulary.global_dim();
    let mut global = Vec::with_capacity(o.names.len() * dim);
    let (mut described, mut reused) = (0, 0);
    for (i, name) in o.names.iter().enumerate() {
        let path = o.images.join(name);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let hash = format!("{:016x}", crate::io::fnv1a(crate::io::FNV_OFFSET, bytes));
        if let Some(v) = store.get(name, &hash) {
            global.extend_from_slice(v);
            reused += 1;
        } else {
            let f = o
                .features
                .extract_file_cached(&path, Some(o.feature_cache))?;
            let v = o.vocabulary.vlad(&f)?;
            global.extend_from_slice(&v);
            store.insert(name, hash, v);
            described += 1;
        }
        progress(i + 1, o.names.len());
    }
    if described > 0 {
        store.save(&o.store, o.vocabulary, o.features)?;
    }
    let neighbours = top_k(&global, dim, o.k)?;
    Ok(Retrieval {
        pairs: retrieval_pairs(&neighbours),
        neighbours,
        described,
        reused,
    })
}

/// Writes pairs as `NAME0 NAME1` lines (the `--pairs` format), atomically.
pub fn write_pairs(path: &Path, names: &[String], pairs: &[(usize, usize)]) -> Result<()> {
    let text: String = pairs
        .iter()
        .map(|&(i, j)| format!("{} {}\n", names[i], names[j]))
        .collect();
    crate::io::write_atomic(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// `n` features of `d`-dim descriptors drawn around `modes` (seeded), as one image.
    fn image(n: usize, d: usize, modes: &[Vec<f32>], seed: u64) -> Features {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut desc = Vec::with_capacity(n * d);
        for _ in 0..n {
            let m = &modes[rng.gen_range(0..modes.len())];
            let row: Vec<f32> = m.iter().map(|v| v + rng.gen_range(-0.15..0.15)).collect();
            desc.extend(unit(&row));
        }
        Features {
            keypoints: (0..n).map(|i| [i as f32, 0.0]).collect(),
            scores: vec![1.0; n],
            descriptors: desc,
            descriptor_dim: d,
            image_size: (100, 100),
        }
    }

    fn modes(count: usize, d: usize, seed: u64) -> Vec<Vec<f32>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..count)
            .map(|_| (0..d).map(|_| rng.gen_range(-1.0f32..1.0)).collect())
            .collect()
    }

    fn dot(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    #[test]
    fn vlad_is_unit_and_finds_images_of_the_same_content() {
        let d = 16;
        let all = modes(24, d, 1);
        // Two "scenes": images of one draw from its own 8 modes.
        let (a, b) = (all[..8].to_vec(), all[8..16].to_vec());
        let train: Vec<Features> = (0..6).map(|i| image(300, d, &all, 100 + i)).collect();
        let v = Vocabulary::fit(&train, "sift", 12, 200, 10, 0).unwrap();
        assert_eq!(v.centers().len(), 12 * d);
        for c in v.centers().chunks_exact(d) {
            assert!((dot(c, c) - 1.0).abs() < 1e-4);
        }
        let g: Vec<Vec<f32>> = [(&a, 1), (&a, 2), (&b, 3), (&b, 4)]
            .iter()
            .map(|(m, s)| v.vlad(&image(200, d, m, *s)).unwrap())
            .collect();
        for x in &g {
            assert!((dot(x, x) - 1.0).abs() < 1e-4);
        }
        assert!(dot(&g[0], &g[1]) > dot(&g[0], &g[2]) + 0.2);
        assert!(dot(&g[2], &g[3]) > dot(&g[1], &g[3]) + 0.2);
        // The same descriptors give the same VLAD, in any order.
        let f = image(50, d, &a, 9);
        let mut rev = f.clone();
        rev.descriptors = f
            .descriptors
            .chunks_exact(d)
            .rev()
            .flatten()
            .copied()
            .collect();
        let (x, y) = (v.vlad(&f).unwrap(), v.vlad(&rev).unwrap());
        assert!(x.iter().zip(&y).all(|(p, q)| (p - q).abs() < 1e-5));
        // No keypoints: all zeros (similar to nothing); wrong width: an error.
        let empty = Features {
            keypoints: vec![],
            scores: vec![],
            descriptors: vec![],
            descriptor_dim: d,
            image_size: (10, 10),
        };
        assert!(v.vlad(&empty).unwrap().iter().all(|&z| z == 0.0));
        assert!(v.vlad(&image(5, 8, &modes(2, 8, 3), 1)).is_err());
    }

    #[test]
    fn fitting_is_seeded_and_checks_its_input() {
        let d = 8;
        let m = modes(10, d, 2);
        let train: Vec<Features> = (0..3).map(|i| image(100, d, &m, i)).collect();
        let a = Vocabulary::fit(&train, "disk", 6, 50, 5, 7).unwrap();
        let b = Vocabulary::fit(&train, "disk", 6, 50, 5, 7).unwrap();
        let c = Vocabulary::fit(&train, "disk", 6, 50, 5, 8).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.fingerprint(), b.fingerprint());
        assert_ne!(a.fingerprint(), c.fingerprint());
        assert_eq!(a.config.samples, 150);
        let mixed = vec![train[0].clone(), image(10, 4, &modes(2, 4, 1), 0)];
        assert!(Vocabulary::fit(&mixed, "disk", 2, 50, 5, 0).is_err());
        assert!(Vocabulary::fit(&train, "disk", 1000, 50, 5, 0).is_err());
        assert!(Vocabulary::fit(&train, "disk", 0, 50, 5, 0).is_err());
    }

    #[test]
    fn vocabulary_files_round_trip_and_are_checked() {
        let d = 8;
        let train: Vec<Features> = (0..3).map(|i| image(60, d, &modes(5, d, 4), i)).collect();
        let v = Vocabulary::fit(&train, "sift", 4, 60, 5, 0).unwrap();
        let dir = std::env::temp_dir().join(format!("cgnn-vocab-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("v.safetensors");
        v.save(&p).unwrap();
        assert_eq!(Vocabulary::from_file(&p).unwrap(), v);
        // Centers that are not unit vectors are refused.
        let bad = Vocabulary {
            centers: v.centers.iter().map(|x| x * 2.0).collect(),
            ..v.clone()
        };
        bad.save(&p).unwrap();
        let e = Vocabulary::from_file(&p).unwrap_err().to_string();
        assert!(e.contains("unit"), "{e}");
        // A file of another network is refused by name.
        std::fs::write(&p, b"not a safetensors file").unwrap();
        assert!(Vocabulary::from_file(&p).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn top_k_equals_brute_force_across_blocks() {
        let (n, d, k) = (4100, 3, 5);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut g = Vec::with_capacity(n * d);
        for _ in 0..n {
            let r: Vec<f32> = (0..d).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
            g.extend(unit(&r));
        }
        // Exact duplicates make ties: broken by the lower index.
        let dup: Vec<f32> = g[..d].to_vec();
        g[7 * d..8 * d].copy_from_slice(&dup);
        g[3 * d..4 * d].copy_from_slice(&dup);
        let got = top_k(&g, d, k).unwrap();
        assert_eq!(got.len(), n);
        // 16e6 / 4100 = 3902 queries per block: rows past the first block are checked too.
        for i in [0usize, 1, 3, 7, 2000, 3901, 3902, 4099] {
            let mut want: Vec<(usize, f32)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| (j, dot(&g[i * d..(i + 1) * d], &g[j * d..(j + 1) * d])))
                .collect();
            want.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            let ids: Vec<usize> = got[i].iter().map(|p| p.0).collect();
            let want_ids: Vec<usize> = want[..k].iter().map(|p| p.0).collect();
            // Ties within float error may swap neighbours of equal similarity only.
            for (a, b) in ids.iter().zip(&want_ids) {
                if a != b {
                    let sa = got[i].iter().find(|p| p.0 == *a).unwrap().1;
                    let sb = want.iter().find(|p| p.0 == *b).unwrap().1;
                    assert!((sa - sb).abs() < 1e-5, "row {i}: {ids:?} vs {want_ids:?}");
                }
            }
            assert!(!ids.contains(&i));
        }
        assert_eq!(got[0][0].0, 3, "duplicates: the lower index first");
        assert_eq!(got[0][1].0, 7);
        // More neighbours than images: every other image.
        let small = top_k(&g[..4 * d], d, 10).unwrap();
        assert!(small.iter().all(|r| r.len() == 3));
        assert!(top_k(&g[..5], d, 1).is_err());
    }

    #[test]
    fn pairs_are_listed_once() {
        let nb = vec![
            vec![(1, 0.9), (2, 0.5)],
            vec![(0, 0.9)],
            vec![(0, 0.5), (1, 0.4)],
        ];
        assert_eq!(retrieval_pairs(&nb), vec![(0, 1), (0, 2), (1, 2)]);
    }

    #[test]
    fn the_store_reuses_only_what_it_may() {
        let d = 8;
        let train: Vec<Features> = (0..3).map(|i| image(60, d, &modes(5, d, 4), i)).collect();
        let v = Vocabulary::fit(&train, "sift", 4, 60, 5, 0).unwrap();
        let w = Vocabulary::fit(&train, "sift", 4, 60, 5, 1).unwrap();
        let x = Extractor::Sift(crate::features::sift::SiftOptions::default());
        let y = Extractor::Sift(crate::features::sift::SiftOptions {
            max_keypoints: 10,
            ..Default::default()
        });
        let dir = std::env::temp_dir().join(format!("cgnn-store-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(STORE_FILE);
        let mut s = GlobalStore::load(&p, &v, &x).unwrap();
        assert!(s.is_empty());
        let g = v.vlad(&train[0]).unwrap();
        s.insert("a.png", "h1".into(), g.clone());
        s.insert("b.png", "h2".into(), v.vlad(&train[1]).unwrap());
        s.save(&p, &v, &x).unwrap();
        let back = GlobalStore::load(&p, &v, &x).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back.get("a.png", "h1").unwrap(), g.as_slice());
        // Replaced content, another vocabulary, other feature settings: not reused.
        assert!(back.get("a.png", "other").is_none());
        assert!(GlobalStore::load(&p, &w, &x).unwrap().is_empty());
        assert!(GlobalStore::load(&p, &v, &y).unwrap().is_empty());
        // A damaged store is an error, not silently replaced.
        std::fs::write(&p, b"garbage").unwrap();
        assert!(GlobalStore::load(&p, &v, &x).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
