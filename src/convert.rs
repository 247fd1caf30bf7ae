//! Conversion of the pretrained PyTorch checkpoints (DISK, LightGlue) into safetensors files
//! that the Rust networks load, checked by building the networks from them.

use std::collections::HashMap;
use std::path::Path;

use candle_core::Tensor;

use crate::error::Result;
use crate::features::disk::Disk;
use crate::model::lightglue::{LightGlue, LightGlueConfig};
use crate::weights::{self, PretrainedKind};

/// Converts a PyTorch checkpoint to safetensors with its configuration in the metadata, after
/// checking that the network builds from it. Returns the number of tensors.
pub fn convert(input: &Path, kind: PretrainedKind, out: &Path, half: bool) -> Result<usize> {
    let key = match kind {
        PretrainedKind::Disk => Some("extractor"),
        PretrainedKind::LightGlueDisk => None,
    };
    let tensors = weights::read_pth(input, key)?;
    let map: HashMap<String, Tensor> = tensors.iter().cloned().collect();
    // One metadata entry (a JSON object with sorted keys), so the file is byte-identical
    // from run to run.
    let mut info = serde_json::Map::new();
    let source = input
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    info.insert("source".into(), source.into());
    match kind {
        PretrainedKind::Disk => {
            Disk::from_tensors(&map)?;
            info.insert("network".into(), "disk".into());
        }
        PretrainedKind::LightGlueDisk => {
            let config = LightGlueConfig::disk();
            LightGlue::from_tensors(config.clone(), &map)?;
            info.insert("network".into(), "lightglue".into());
            info.insert(
                "config".into(),
                serde_json::to_value(&config).expect("config serializes"),
            );
        }
    }
    let meta = HashMap::from([(
        weights::METADATA_KEY.to_string(),
        serde_json::Value::Object(info).to_string(),
    )]);
    weights::save_safetensors(out, &tensors, meta, half)?;
    Ok(tensors.len())
}
