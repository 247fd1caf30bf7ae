//! Conversion of the pretrained PyTorch checkpoints (DISK, LightGlue) into safetensors files
//! that the Rust networks load, checked by building the networks from them.

use std::collections::HashMap;
use std::path::Path;

use candle_core::Tensor;

use crate::error::Result;
use crate::features::aliked::{Aliked, AlikedVariant};
use crate::features::disk::Disk;
use crate::model::lightglue::{LightGlue, LightGlueConfig};
use crate::pretrained::PretrainedKind;
use crate::weights;

/// Converts a PyTorch checkpoint to safetensors with its configuration in the metadata, after
/// checking that the network builds from it. Returns the number of tensors.
pub fn convert(input: &Path, kind: PretrainedKind, out: &Path, half: bool) -> Result<usize> {
    let key = match kind {
        PretrainedKind::Disk => Some("extractor"),
        _ => None,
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
        kind if AlikedVariant::of_weights(kind).is_some() => {
            let variant = AlikedVariant::of_weights(kind).expect("an ALIKED kind");
            // The state dict must be this variant's: a wrong one is named, with the one it is.
            if let Err(e) = Aliked::from_tensors(variant, &map) {
                use AlikedVariant as V;
                let fits = [V::T16, V::N16, V::N32]
                    .into_iter()
                    .find(|v| Aliked::from_tensors(*v, &map).is_ok());
                return Err(crate::error::Error::Weights {
                    path: input.to_path_buf(),
                    msg: match fits {
                        Some(v) => format!(
                            "these are not {} weights but {}'s (option `network`: {})",
                            variant.name(),
                            v.name(),
                            v.name()
                        ),
                        None => format!("these are not {} weights ({e})", variant.name()),
                    },
                });
            }
            info.insert("network".into(), "aliked".into());
            info.insert(
                "config".into(),
                serde_json::json!({ "variant": variant.name() }),
            );
        }
        _ => {
            // LightGlue-DISK or LightGlue-ALIKED: the same network on 128-d descriptors.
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
