//! Export to a COLMAP SQLite database (COLMAP 3.8 schema): cameras, images, keypoints,
//! descriptors, matches, and optionally two-view geometries from our RANSAC.
//!
//! Conventions: COLMAP's keypoints put the top-left pixel's corner at (0, 0), ours its center,
//! so 0.5 is added; descriptors are stored as COLMAP's uint8 SIFT (`min(512 d, 255)` of the
//! L2-normalized descriptor); `pair_id = 2147483647 * id0 + id1` with `id0 < id1` (matches are
//! swapped when needed). One SIMPLE_RADIAL camera per image with `f = 1.2 max(w, h)`.
//! The database is written into a temporary file in one transaction and renamed into place, so
//! an interrupted export leaves no half-written database.

use std::path::Path;

use rusqlite::{Connection, params};

use super::{PairMatches, list_images};
use crate::error::{Error, Result};
use crate::features::Extractor;
use crate::geometry;

const SCHEMA: &str = "
CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, model INTEGER NOT NULL,
  width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB, prior_focal_length INTEGER NOT NULL);
CREATE TABLE images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT NOT NULL UNIQUE,
  camera_id INTEGER NOT NULL, prior_qw REAL, prior_qx REAL, prior_qy REAL, prior_qz REAL,
  prior_tx REAL, prior_ty REAL, prior_tz REAL,
  CONSTRAINT image_id_check CHECK(image_id >= 0 and image_id < 2147483647),
  FOREIGN KEY(camera_id) REFERENCES cameras(camera_id));
CREATE TABLE keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL,
  data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE descriptors (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL,
  data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE matches (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB);
CREATE TABLE two_view_geometries (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
  cols INTEGER NOT NULL, data BLOB, config INTEGER NOT NULL, F BLOB, E BLOB, H BLOB, qvec BLOB, tvec BLOB);
CREATE UNIQUE INDEX index_name ON images(name);
";

/// COLMAP's pair id of two image ids.
pub fn pair_id(a: i64, b: i64) -> i64 {
    let (a, b) = if a < b { (a, b) } else { (b, a) };
    2147483647 * a + b
}

fn blob_f64(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn sql(e: rusqlite::Error) -> Error {
    Error::InvalidInput(format!("COLMAP database: {e}"))
}

/// Settings of an export.
pub struct ExportOptions<'a> {
    pub images: &'a Path,
    /// The `match-pairs` output folder (features/ and matches/).
    pub matches: &'a Path,
    pub database: &'a Path,
    pub features: Extractor,
    pub overwrite: bool,
    /// Also write two-view geometries: the inliers of a fundamental matrix (1 px Sampson error,
    /// seed 0) by `estimator`, config UNCALIBRATED.
    pub two_view: bool,
    pub estimator: geometry::Estimator,
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportSummary {
    pub images: usize,
    pub pairs: usize,
    pub matches: usize,
    pub verified_pairs: usize,
}

/// Writes the COLMAP database (see the module documentation).
pub fn export(o: &ExportOptions) -> Result<ExportSummary> {
    if o.database.exists() && !o.overwrite {
        return Err(Error::InvalidInput(format!(
            "{} exists; set option `overwrite` to replace it",
            o.database.display()
        )));
    }
    let names = list_images(o.images)?;
    // A killed export's database and journal (its process gone) are removed; the new one is
    // written beside under a name of this process's, then renamed.
    crate::io::remove_stale_temps_of(o.database);
    let tmp = crate::io::temp_path(o.database)?;
    let result = write_db(o, &names, &tmp);
    match result {
        Ok(s) => {
            std::fs::rename(&tmp, o.database).map_err(|e| Error::io(o.database, e))?;
            Ok(s)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

fn write_db(o: &ExportOptions, names: &[String], path: &Path) -> Result<ExportSummary> {
    let mut conn = Connection::open(path).map_err(sql)?;
    let tx = conn.transaction().map_err(sql)?;
    tx.execute_batch(SCHEMA).map_err(sql)?;
    let fdir = o.matches.join("features");
    super::check_features_record(o.matches, &o.features, false)?;
    let mut feats = Vec::with_capacity(names.len());
    for (k, name) in names.iter().enumerate() {
        let id = k as i64 + 1;
        let f = o
            .features
            .extract_file_cached(&o.images.join(name), Some(&fdir))?;
        let (w, h) = f.image_size;
        let focal = 1.2 * w.max(h) as f64;
        let params_blob = blob_f64(&[focal, w as f64 / 2.0, h as f64 / 2.0, 0.0]);
        tx.execute(
            "INSERT INTO cameras (camera_id, model, width, height, params, prior_focal_length) VALUES (?1, 2, ?2, ?3, ?4, 0)",
            params![id, w, h, params_blob],
        )
        .map_err(sql)?;
        tx.execute(
            "INSERT INTO images (image_id, name, camera_id) VALUES (?1, ?2, ?1)",
            params![id, name],
        )
        .map_err(sql)?;
        let kp: Vec<u8> = f
            .keypoints
            .iter()
            .flat_map(|k| [k[0] + 0.5, k[1] + 0.5])
            .flat_map(f32::to_le_bytes)
            .collect();
        tx.execute(
            "INSERT INTO keypoints (image_id, rows, cols, data) VALUES (?1, ?2, 2, ?3)",
            params![id, f.len(), kp],
        )
        .map_err(sql)?;
        let desc: Vec<u8> = f
            .descriptors
            .iter()
            .map(|d| (d * 512.0).round().clamp(0.0, 255.0) as u8)
            .collect();
        tx.execute(
            "INSERT INTO descriptors (image_id, rows, cols, data) VALUES (?1, ?2, ?3, ?4)",
            params![id, f.len(), f.descriptor_dim, desc],
        )
        .map_err(sql)?;
        feats.push(f);
    }
    let fingerprints: Vec<String> = feats.iter().map(super::features_fingerprint).collect();
    let mdir = o.matches.join("matches");
    let mut files: Vec<_> = std::fs::read_dir(&mdir)
        .map_err(|e| Error::io(&mdir, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    let mut s = ExportSummary {
        images: names.len(),
        pairs: 0,
        matches: 0,
        verified_pairs: 0,
    };
    let mut exported = std::collections::HashMap::new();
    for file in files {
        let bytes = std::fs::read(&file).map_err(|e| Error::io(&file, e))?;
        let pm: PairMatches = serde_json::from_slice(&bytes).map_err(|e| {
            Error::InvalidInput(format!("{} is not a match file ({e})", file.display()))
        })?;
        let find = |n: &str| {
            names.iter().position(|x| x == n).ok_or_else(|| {
                Error::InvalidInput(format!(
                    "{} names image {n}, which is not in the images folder",
                    file.display()
                ))
            })
        };
        let (i, j) = (find(&pm.image0)?, find(&pm.image1)?);
        // A record is its pair's by its file name (a copy under another pair's name would
        // put its matches on the wrong images), and a pair has one record.
        let expected = super::pair_file(&pm.image0, &pm.image1);
        if file
            .file_name()
            .is_none_or(|n| n.to_string_lossy() != expected)
        {
            return Err(Error::InvalidInput(format!(
                "{}: holds the matches of {} and {} (fields image0, image1), whose file is \
                 {expected}: a record under another name; remove it, or run match-pairs again",
                file.display(),
                pm.image0,
                pm.image1
            )));
        }
        let key = (i.min(j), i.max(j));
        if let Some(first) = exported.insert(key, file.clone()) {
            return Err(Error::InvalidInput(format!(
                "{} and {} both hold the matches of {} and {} (one pair in either order): \
                 remove one of them",
                first.display(),
                file.display(),
                pm.image0,
                pm.image1
            )));
        }
        // Matches index the features they were made from: of an image changed since, or of
        // other feature options, they would be written against keypoints they do not index.
        let stale = |image: &str| {
            Err(Error::InvalidInput(format!(
                "{}: made from other features of {image} than it has now (the image or the \
                 feature options changed since it was matched); run match-pairs again",
                file.display()
            )))
        };
        match &pm.made_from {
            None => {
                return Err(Error::InvalidInput(format!(
                    "{}: does not record what it was made from (an older version wrote it); \
                     run match-pairs again",
                    file.display()
                )));
            }
            Some(m) if m.features0 != fingerprints[i] => return stale(&pm.image0),
            Some(m) if m.features1 != fingerprints[j] => return stale(&pm.image1),
            Some(_) => {}
        }
        pm.validate(feats[i].len(), feats[j].len(), &file)?;
        let (id0, id1) = (i as i64 + 1, j as i64 + 1);
        // Oriented so that the first column is the smaller image id; most confident first
        // for PROSAC.
        let mut order: Vec<usize> = (0..pm.matches.len()).collect();
        if o.estimator == geometry::Estimator::Prosac {
            order.sort_by(|&a, &b| pm.scores[b].total_cmp(&pm.scores[a]));
        }
        let m: Vec<[u32; 2]> = order
            .iter()
            .map(|&k| pm.matches[k])
            .map(|[a, b]| {
                if id0 < id1 {
                    [a as u32, b as u32]
                } else {
                    [b as u32, a as u32]
                }
            })
            .collect();
        let (lo, hi) = if id0 < id1 { (i, j) } else { (j, i) };
        let blob: Vec<u8> = m.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        let pid = pair_id(id0, id1);
        tx.execute(
            "INSERT INTO matches (pair_id, rows, cols, data) VALUES (?1, ?2, 2, ?3)",
            params![pid, m.len(), blob],
        )
        .map_err(sql)?;
        s.pairs += 1;
        s.matches += m.len();
        if o.two_view {
            let p = |f: &crate::types::Features, k: u32| {
                let q = f.keypoints[k as usize];
                [q[0] as f64, q[1] as f64]
            };
            let p0: Vec<[f64; 2]> = m.iter().map(|&[a, _]| p(&feats[lo], a)).collect();
            let p1: Vec<[f64; 2]> = m.iter().map(|&[_, b]| p(&feats[hi], b)).collect();
            if let Some(e) = geometry::estimate_fundamental_with(o.estimator, &p0, &p1, 1.0, 0) {
                let inl: Vec<u8> = m
                    .iter()
                    .zip(&e.inliers)
                    .filter(|(_, ok)| **ok)
                    .flat_map(|(pair, _)| {
                        pair.iter()
                            .flat_map(|v| v.to_le_bytes())
                            .collect::<Vec<_>>()
                    })
                    .collect();
                let count = inl.len() / 8;
                if count >= 15 {
                    let f: Vec<f64> = e.model.iter().flatten().copied().collect();
                    tx.execute(
                        "INSERT INTO two_view_geometries (pair_id, rows, cols, data, config, F, E, H, qvec, tvec)
                         VALUES (?1, ?2, 2, ?3, 3, ?4, ?5, ?6, ?7, ?8)",
                        params![
                            pid,
                            count,
                            inl,
                            blob_f64(&f),
                            blob_f64(&[0.0; 9]),
                            blob_f64(&[0.0; 9]),
                            blob_f64(&[1.0, 0.0, 0.0, 0.0]),
                            blob_f64(&[0.0; 3])
                        ],
                    )
                    .map_err(sql)?;
                    s.verified_pairs += 1;
                }
            }
        }
    }
    tx.commit().map_err(sql)?;
    Ok(s)
}
