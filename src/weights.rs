//! Weights file formats: reading `.pth` files (the zip format of torch >= 1.6, which candle
//! reads, and the legacy pickle stream that DISK's checkpoint still uses) and safetensors files
//! with the network's configuration in the metadata. Which weights exist and where they live is
//! [`crate::pretrained`]'s; `crate::convert` builds the networks to check a conversion. This
//! module depends on no network.

use std::collections::HashMap;
use std::io::{Cursor, Read};
use std::path::Path;

use candle_core::pickle::{Object, Stack};
use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};

/// Every tensor of a `.pth` state dict, by name, in f32; `key` selects a nested dict (DISK's
/// checkpoint keeps its weights under `extractor`).
pub fn read_pth(path: &Path, key: Option<&str>) -> Result<Vec<(String, Tensor)>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |msg: String| Error::Weights {
        path: path.to_path_buf(),
        msg,
    };
    let malformed = |e: String| bad(format!("not a readable PyTorch checkpoint ({e})"));
    let tensors = if bytes.starts_with(b"PK") {
        crate::io::catch_panics(|| candle_core::pickle::read_all_with_key(path, key))
            .map_err(malformed)?
            .map_err(|e| bad(e.to_string()))?
    } else {
        crate::io::catch_panics(|| read_legacy(&bytes, key))
            .map_err(malformed)?
            .map_err(bad)?
    };
    if tensors.is_empty() {
        return Err(bad("no tensors found (not a PyTorch state dict?)".into()));
    }
    let mut out = tensors
        .into_iter()
        .map(|(n, t)| Ok((n, t.to_dtype(DType::F32)?)))
        .collect::<Result<Vec<_>>>()?;
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// The pre-1.6 `torch.save` format: pickles of the magic number, protocol version and system
/// information, the object itself (storages as persistent ids), the list of storage keys, then
/// each storage as an i64 element count followed by its raw little-endian data.
fn read_legacy(
    bytes: &[u8],
    key: Option<&str>,
) -> std::result::Result<Vec<(String, Tensor)>, String> {
    let mut r = Cursor::new(bytes);
    fn next(r: &mut Cursor<&[u8]>, what: &str) -> std::result::Result<Object, String> {
        let mut stack = Stack::empty();
        stack
            .read_loop(r)
            .map_err(|e| format!("cannot read the {what} ({e})"))?;
        stack
            .finalize()
            .map_err(|e| format!("cannot read the {what} ({e})"))
    }
    // The magic number is a 10-byte long (candle's pickle reader holds 8), so it is matched
    // as bytes: PROTO 2, LONG1 10 bytes, STOP.
    const MAGIC: [u8; 15] = [
        0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19, b'.',
    ];
    if !bytes.starts_with(&MAGIC) {
        return Err("not a PyTorch file (neither a zip archive nor the legacy format)".into());
    }
    r.set_position(MAGIC.len() as u64);
    next(&mut r, "protocol version")?;
    next(&mut r, "system information")?;
    let mut obj = next(&mut r, "state dict")?;
    let keys = next(&mut r, "storage keys")?;
    if let Some(key) = key {
        obj = match obj {
            Object::Dict(kv) => kv
                .into_iter()
                .find(|(k, _)| *k == Object::Unicode(key.to_owned()))
                .map(|(_, v)| v)
                .ok_or_else(|| format!("no `{key}` entry"))?,
            _ => return Err(format!("no `{key}` entry: the file is not a dict")),
        };
    }
    let keys: Vec<String> = match keys {
        Object::List(k) | Object::Tuple(k) => k
            .into_iter()
            .map(|k| k.unicode().map_err(|o| format!("bad storage key {o:?}")))
            .collect::<std::result::Result<_, _>>()?,
        other => return Err(format!("bad storage key list {other:?}")),
    };
    // Storages follow in the order of `keys`.
    let mut storages: HashMap<String, (usize, usize)> = HashMap::new();
    let mut pos = r.position() as usize;
    let infos = tensor_infos(obj)?;
    for k in &keys {
        let mut n = [0u8; 8];
        (&bytes[pos.min(bytes.len())..])
            .read_exact(&mut n)
            .map_err(|_| "truncated storage".to_string())?;
        let count = i64::from_le_bytes(n) as usize;
        let size = infos
            .iter()
            .find(|i| i.path.trim_start_matches('/') == k)
            .map(|i| i.dtype.size_in_bytes())
            .unwrap_or(4);
        pos += 8;
        if pos + count * size > bytes.len() {
            return Err("truncated storage".into());
        }
        storages.insert(k.clone(), (pos, count * size));
        pos += count * size;
    }
    let mut out = Vec::new();
    for info in infos {
        let k = info.path.trim_start_matches('/');
        let &(start, len) = storages
            .get(k)
            .ok_or_else(|| format!("tensor {} has no storage {k}", info.name))?;
        let layout = &info.layout;
        if !layout.is_contiguous() {
            return Err(format!("tensor {} is not contiguous", info.name));
        }
        let esize = info.dtype.size_in_bytes();
        let off = layout.start_offset();
        let need = layout.shape().elem_count() * esize;
        if off + need > len {
            return Err(format!("tensor {} runs past its storage", info.name));
        }
        let data = &bytes[start + off..start + off + need];
        let t = Tensor::from_raw_buffer(data, info.dtype, layout.dims(), &Device::Cpu)
            .map_err(|e| e.to_string())?;
        out.push((info.name, t));
    }
    Ok(out)
}

fn tensor_infos(obj: Object) -> std::result::Result<Vec<candle_core::pickle::TensorInfo>, String> {
    let kv = match obj {
        Object::Dict(kv) => kv,
        // OrderedDict pickles as a reduce of the class, then its items.
        Object::Build { args, .. } | Object::Reduce { args, .. } => match *args {
            Object::Dict(kv) => kv,
            _ => return Err("the state dict is not a dict".into()),
        },
        _ => return Err("the state dict is not a dict".into()),
    };
    let mut infos = Vec::new();
    for (name, value) in kv {
        if let Ok(Some(info)) = value.into_tensor_info(name, Path::new("")) {
            infos.push(info);
        }
    }
    Ok(infos)
}

/// `safetensors::serialize` with its header's keys in sorted order (the metadata is a
/// `HashMap`, which the crate writes in a random order): the same tensors and metadata give the
/// same bytes, run after run, so that outputs can be diffed and caches keyed on their content.
pub fn serialize<'a, V: safetensors::View + 'a>(
    tensors: impl IntoIterator<Item = (&'a str, V)>,
    metadata: HashMap<String, String>,
) -> std::result::Result<Vec<u8>, safetensors::SafeTensorError> {
    let bytes = safetensors::serialize(tensors, Some(metadata))?;
    Ok(sorted_header(&bytes).unwrap_or(bytes))
}

/// `bytes` (a safetensors file) with its JSON header rewritten with sorted keys (serde_json's
/// maps are ordered), padded with spaces to 8 bytes as the format asks; None if it does not parse.
fn sorted_header(bytes: &[u8]) -> Option<Vec<u8>> {
    let n = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?) as usize;
    let header: serde_json::Value = serde_json::from_slice(bytes.get(8..8 + n)?).ok()?;
    let mut text = serde_json::to_vec(&header).ok()?;
    while text.len() % 8 != 0 {
        text.push(b' ');
    }
    let mut out = Vec::with_capacity(bytes.len() + 8);
    out.extend((text.len() as u64).to_le_bytes());
    out.extend(text);
    out.extend(&bytes[8 + n..]);
    Some(out)
}

/// Writes `tensors` as a safetensors file (f32, or f16 with `half`) with `metadata`, atomically.
pub fn save_safetensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: HashMap<String, String>,
    half: bool,
) -> Result<()> {
    let dtype = if half { DType::F16 } else { DType::F32 };
    let conv = tensors
        .iter()
        .map(|(n, t)| Ok((n.clone(), t.to_dtype(dtype)?.contiguous()?)))
        .collect::<Result<Vec<_>>>()?;
    let bytes = serialize(conv.iter().map(|(n, t)| (n.as_str(), t)), metadata).map_err(|e| {
        Error::Weights {
            path: path.to_path_buf(),
            msg: format!("cannot serialize the tensors ({e})"),
        }
    })?;
    crate::io::write_atomic(path, &bytes)
}

/// The tensors (as stored) and the metadata of a safetensors file; `what` names the file in
/// errors ("weights", "feature file").
pub fn read_safetensors(
    path: &Path,
    what: &str,
) -> Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    read_safetensors_bytes(&bytes, path, what)
}

/// As [`read_safetensors`], from bytes in memory (`label` names them in errors).
pub fn read_safetensors_bytes(
    bytes: &[u8],
    label: &Path,
    what: &str,
) -> Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let bad = |msg: String| match what {
        "weights" => Error::Weights {
            path: label.to_path_buf(),
            msg,
        },
        _ => Error::InvalidInput(format!("{what} {}: {msg}", label.display())),
    };
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let map = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
        .map_err(|e| bad(e.to_string()))?;
    Ok((map, metadata))
}

/// The tensors of `map` in f32, refusing any NaN or infinite value (a corrupted or diverged
/// file would otherwise give silently wrong matches).
pub fn finite_f32(map: HashMap<String, Tensor>, label: &Path) -> Result<HashMap<String, Tensor>> {
    map.into_iter()
        .map(|(n, t)| {
            let t = t.to_dtype(DType::F32)?;
            let bad = with_f32(&t, |v| v.iter().filter(|v| !v.is_finite()).count())?;
            if bad > 0 {
                return Err(Error::Weights {
                    path: label.to_path_buf(),
                    msg: format!("tensor `{n}` has {bad} NaN or infinite values"),
                });
            }
            Ok((n, t))
        })
        .collect()
}

/// The metadata of a safetensors file (reads only its header), and the header's length.
pub fn read_safetensors_metadata(path: &Path) -> Result<(usize, HashMap<String, String>)> {
    use std::io::Read;
    let bad = |msg: String| Error::Weights {
        path: path.to_path_buf(),
        msg,
    };
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .map_err(|_| bad("not a safetensors file (shorter than its header)".into()))?;
    let n = u64::from_le_bytes(len);
    if n > 100_000_000 {
        return Err(bad(format!("a header of {n} bytes is not plausible")));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)
        .map_err(|_| bad("not a safetensors file (truncated header)".into()))?;
    let v: serde_json::Value = serde_json::from_slice(&header)
        .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
    let meta = v
        .get("__metadata__")
        .and_then(|m| serde_json::from_value(m.clone()).ok())
        .unwrap_or_default();
    Ok((n as usize, meta))
}

/// A weights file's content: its tensors in f32 (every value finite) and its metadata, with the
/// file's name for errors. Networks are built from this, never from a path.
#[derive(Debug, Clone)]
pub struct Weights {
    pub tensors: HashMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
    /// The file (or what the bytes came from), as errors name it.
    pub label: std::path::PathBuf,
    /// [`crate::io::content_hash`] of the file's bytes: what results made with these weights
    /// record of them.
    pub hash: String,
}

impl Weights {
    /// Weights from the bytes of a safetensors file (the built-in model); `label` names them.
    pub fn from_bytes(bytes: &[u8], label: &Path) -> Result<Self> {
        let (map, metadata) = read_safetensors_bytes(bytes, label, "weights")?;
        Ok(Self {
            tensors: finite_f32(map, label)?,
            metadata,
            label: label.to_path_buf(),
            hash: crate::io::content_hash(bytes),
        })
    }

    /// The `network` and `config` of converted weights' metadata ([`pretrained_info`]).
    pub fn network(&self) -> Result<(String, Option<serde_json::Value>)> {
        pretrained_info(&self.metadata, &self.label)
    }

    /// An error about these weights.
    pub fn error(&self, msg: impl Into<String>) -> Error {
        Error::Weights {
            path: self.label.clone(),
            msg: msg.into(),
        }
    }
}

/// [`crate::io::content_hash`] of named tensors in the order given (each name's bytes, then
/// its values as f32): what results made with weights in memory (a trainer's, a state dict's)
/// record of them, where there is no file to hash.
/// Tensors of another dtype contribute their names only. Streamed: no copy of all the weights.
pub fn tensors_hash<'a>(tensors: impl IntoIterator<Item = (&'a str, &'a Tensor)>) -> String {
    let tensors: Vec<(&str, &Tensor)> = tensors.into_iter().collect();
    let len: usize = tensors
        .iter()
        .map(|(name, t)| {
            name.len()
                + if t.dtype() == DType::F32 {
                    4 * t.elem_count()
                } else {
                    0
                }
        })
        .sum();
    let mut h = crate::io::ContentHasher::new(len);
    for (name, t) in tensors {
        h.update(name.as_bytes());
        if t.dtype() == DType::F32 {
            let _ = with_f32(t, |v| {
                #[cfg(target_endian = "little")]
                // SAFETY: f32 has no padding and any byte is a valid u8: the slice's 4 len
                // bytes, which on a little-endian target are its values' to_le_bytes.
                h.update(unsafe {
                    std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), 4 * v.len())
                });
                #[cfg(not(target_endian = "little"))]
                for chunk in v.chunks(4096) {
                    let bytes: Vec<u8> = chunk.iter().flat_map(|x| x.to_le_bytes()).collect();
                    h.update(&bytes);
                }
            });
        }
    }
    h.finish()
}

/// Runs `f` on the values of an f32 tensor on the CPU, borrowed where they are contiguous (as
/// loaded tensors are), else copied.
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (candle_core::Storage::Cpu(cpu), Some((a, b))) =
            (&*storage, layout.contiguous_offsets())
            && let Ok(v) = cpu.as_slice::<f32>()
        {
            return Ok(f(&v[a..b]));
        }
    }
    Ok(f(&t.flatten_all()?.to_vec1::<f32>()?))
}

/// Opens a safetensors weights file: the one place where weights files are read.
pub fn open(path: &Path) -> Result<Weights> {
    if path.is_dir() {
        return Err(Error::Weights {
            path: path.to_path_buf(),
            msg: "a folder, not a weights file".into(),
        });
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Weights::from_bytes(&bytes, path)
}

/// [`open`], as the tensors and the metadata.
pub fn load_safetensors(path: &Path) -> Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let w = open(path)?;
    Ok((w.tensors, w.metadata))
}

/// A tensor of a loaded weight map, checked for shape, with a message naming what is missing.
pub fn get(map: &HashMap<String, Tensor>, name: &str, shape: &[usize]) -> Result<Tensor> {
    let t = map
        .get(name)
        .ok_or_else(|| Error::InvalidInput(format!("weights have no tensor `{name}`")))?;
    if t.dims() != shape {
        return Err(Error::InvalidInput(format!(
            "weights: `{name}` has shape {:?}, expected {shape:?}",
            t.dims()
        )));
    }
    Ok(t.clone())
}

/// The metadata entry of converted weights: `{"network": ..., "source": ..., "config": ...}`.
pub const METADATA_KEY: &str = "clustergnn";

/// The `network` and `config` of converted weights' metadata.
pub fn pretrained_info(
    meta: &HashMap<String, String>,
    path: &Path,
) -> Result<(String, Option<serde_json::Value>)> {
    let bad = |m: &str| Error::Weights {
        path: path.to_path_buf(),
        msg: m.to_string(),
    };
    // What the file is instead, when it says so: the advice to convert is for PyTorch's.
    let missing = if meta.contains_key("config") {
        "these are a ClusterGNN matcher model's weights (`clustergnn train`), not this kind"
    } else if meta.contains_key("extractor") {
        "this is a feature file (`clustergnn extract`), not weights"
    } else {
        "no clustergnn metadata (PyTorch weights are converted with `clustergnn convert`)"
    };
    let v: serde_json::Value = meta
        .get(METADATA_KEY)
        .ok_or_else(|| bad(missing))
        .and_then(|s| serde_json::from_str(s).map_err(|_| bad("bad metadata")))?;
    let network = v["network"]
        .as_str()
        .ok_or_else(|| bad("metadata names no network"))?
        .to_string();
    Ok((network, v.get("config").cloned()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensors_hash_is_the_names_then_the_values_little_endian() {
        let a = Tensor::from_vec(vec![1.5f32, -0.0, f32::MIN_POSITIVE], 3, &Device::Cpu).unwrap();
        // Not contiguous: the transposed view is hashed in its logical order.
        let b = Tensor::from_vec(
            (0..6).map(|i| i as f32 * 0.25).collect::<Vec<_>>(),
            (2, 3),
            &Device::Cpu,
        )
        .unwrap()
        .t()
        .unwrap();
        let ints = Tensor::from_vec(vec![7u32, 8], 2, &Device::Cpu).unwrap();
        let mut bytes = b"a".to_vec();
        bytes.extend(
            [1.5f32, -0.0, f32::MIN_POSITIVE]
                .iter()
                .flat_map(|v| v.to_le_bytes()),
        );
        bytes.extend(b"b");
        bytes.extend(
            [0.0f32, 0.75, 0.25, 1.0, 0.5, 1.25]
                .iter()
                .flat_map(|v| v.to_le_bytes()),
        );
        bytes.extend(b"ints");
        assert_eq!(
            tensors_hash([("a", &a), ("b", &b), ("ints", &ints)]),
            crate::io::content_hash(&bytes)
        );
    }

    #[test]
    fn a_folder_or_a_file_of_another_kind_is_named_for_what_it_is() {
        let e = open(&std::env::temp_dir()).unwrap_err().to_string();
        assert!(e.contains("a folder, not a weights file"), "{e}");
        let p = Path::new("m.safetensors");
        let model: HashMap<String, String> = [("config".to_string(), "{}".to_string())].into();
        let e = pretrained_info(&model, p).unwrap_err().to_string();
        assert!(
            e.contains("ClusterGNN matcher model") && !e.contains("convert"),
            "{e}"
        );
        let feats: HashMap<String, String> = [("extractor".to_string(), "sift".to_string())].into();
        let e = pretrained_info(&feats, p).unwrap_err().to_string();
        assert!(e.contains("a feature file"), "{e}");
        let e = pretrained_info(&HashMap::new(), p).unwrap_err().to_string();
        assert!(e.contains("clustergnn convert"), "{e}");
    }

    #[test]
    fn serialized_bytes_do_not_depend_on_the_metadata_map_order() {
        let t = Tensor::arange(0f32, 6.0, &Device::Cpu).unwrap();
        let u = Tensor::arange(0f32, 3.0, &Device::Cpu).unwrap();
        let keys: Vec<String> = (0..24).map(|i| format!("key{i:02}")).collect();
        // Two maps of the same entries, filled in opposite orders (and each with its own
        // random hasher): the files must still be the same bytes.
        let a: HashMap<String, String> = keys.iter().map(|k| (k.clone(), k.repeat(2))).collect();
        let b: HashMap<String, String> = keys
            .iter()
            .rev()
            .map(|k| (k.clone(), k.repeat(2)))
            .collect();
        let bytes_a = serialize([("t", &t), ("u", &u)], a.clone()).unwrap();
        let bytes_b = serialize([("u", &u), ("t", &t)], b).unwrap();
        assert_eq!(bytes_a, bytes_b);
        let n = u64::from_le_bytes(bytes_a[..8].try_into().unwrap()) as usize;
        assert_eq!(n % 8, 0, "the header is padded to 8 bytes");
        // And the file is still a safetensors file with the same content.
        let (map, meta) = read_safetensors_bytes(&bytes_a, Path::new("x"), "weights").unwrap();
        assert_eq!(meta, a);
        assert_eq!(
            map["t"].to_vec1::<f32>().unwrap(),
            vec![0., 1., 2., 3., 4., 5.]
        );
        assert_eq!(map["u"].to_vec1::<f32>().unwrap(), vec![0., 1., 2.]);
    }

    #[test]
    fn weights_with_nan_or_infinity_are_refused_by_name() {
        let dir = std::env::temp_dir().join(format!("cgnn-nan-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("w.safetensors");
        let dev = Device::Cpu;
        let good = Tensor::from_slice(&[1f32, 2.0], 2, &dev).unwrap();
        for (bad, half) in [(f32::NAN, false), (f32::INFINITY, true)] {
            let t = Tensor::from_slice(&[0.5f32, bad, 1.0], 3, &dev).unwrap();
            let tensors = vec![("a".to_string(), good.clone()), ("b.weight".to_string(), t)];
            save_safetensors(&p, &tensors, HashMap::new(), half).unwrap();
            let e = load_safetensors(&p).err().unwrap().to_string();
            assert!(e.contains("`b.weight` has 1 NaN or infinite"), "{e}");
        }
        let tensors = vec![("a".to_string(), good)];
        save_safetensors(&p, &tensors, HashMap::new(), false).unwrap();
        assert_eq!(load_safetensors(&p).unwrap().0.len(), 1);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A legacy-format file written by hand: the reader recovers names, shapes and values.
    #[test]
    fn reads_a_legacy_pickle() {
        // Built with `torch.save({'extractor': {'a.w': torch.arange(6.).view(2, 3)}}, f,
        // _use_new_zipfile_serialization=False)` and transcribed opcode by opcode.
        fn pickle(body: &[u8]) -> Vec<u8> {
            let mut v = vec![0x80, 2];
            v.extend_from_slice(body);
            v.push(b'.');
            v
        }
        fn unicode(s: &str) -> Vec<u8> {
            let mut v = vec![b'X'];
            v.extend_from_slice(&(s.len() as u32).to_le_bytes());
            v.extend_from_slice(s.as_bytes());
            v
        }
        fn global(m: &str, c: &str) -> Vec<u8> {
            format!("c{m}\n{c}\n").into_bytes()
        }
        let mut f = Vec::new();
        f.extend(pickle(&[
            0x8a, 10, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19,
        ]));
        f.extend(pickle(&[b'M', 0xe9, 0x03]));
        f.extend(pickle(b"}"));
        // {'extractor': {'a.w': _rebuild_tensor_v2(pers('storage', FloatStorage, '0', 'cpu', 6, None), 0, (2, 3), (3, 1), False, OrderedDict())}}
        let mut body = vec![b'}'];
        body.extend(unicode("extractor"));
        body.push(b'}');
        body.extend(unicode("a.w"));
        body.extend(global("torch._utils", "_rebuild_tensor_v2"));
        body.push(b'(');
        body.push(b'(');
        body.extend(unicode("storage"));
        body.extend(global("torch", "FloatStorage"));
        body.extend(unicode("0"));
        body.extend(unicode("cpu"));
        body.extend([b'K', 6, b'N', b't', b'Q']);
        body.extend([
            b'K', 0, b'K', 2, b'K', 3, 0x86, b'K', 3, b'K', 1, 0x86, 0x89,
        ]);
        body.extend(global("collections", "OrderedDict"));
        body.extend([b')', b'R', b't', b'R', b's', b's']);
        f.extend(pickle(&body));
        let mut keys = vec![b']', b'('];
        keys.extend(unicode("0"));
        keys.push(b'e');
        f.extend(pickle(&keys));
        f.extend(6i64.to_le_bytes());
        for i in 0..6 {
            f.extend((i as f32).to_le_bytes());
        }
        let t = read_legacy(&f, Some("extractor")).unwrap();
        assert_eq!(t.len(), 1);
        assert_eq!(t[0].0, "a.w");
        assert_eq!(
            t[0].1.to_vec2::<f32>().unwrap(),
            vec![vec![0.0, 1.0, 2.0], vec![3.0, 4.0, 5.0]]
        );
        assert!(read_legacy(&f[..f.len() - 4], Some("extractor")).is_err());
        assert!(read_legacy(&f, Some("other")).is_err());
    }
}
