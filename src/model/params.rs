//! Parameter storage: seeded initialization, safetensors save/load with the configuration in the
//! metadata, and the list of trainable variables.
//!
//! Modules are built through a candle `VarBuilder` whose backend is [`ParamSource`]. The backend
//! either draws a fresh seeded initialization (each tensor's stream is seeded by the model seed
//! and the tensor's name, so the order of construction does not matter) or hands out the tensors
//! of a weights file, checking each name and shape. Every tensor handed out is recorded, so the
//! model can be saved, and in training mode each one is a `Var` for the optimizer.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::{Init, VarBuilder, var_builder::SimpleBackend};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::config::ModelConfig;
use crate::error::{Error, Result};

/// Metadata key under which weights files store the model configuration.
pub const CONFIG_KEY: &str = "config";

enum Source {
    Seeded(u64),
    File(HashMap<String, Tensor>),
}

/// The `VarBuilder` backend (see the module documentation).
pub struct ParamSource {
    source: Source,
    trainable: bool,
    recorded: Mutex<Vec<(String, Tensor, Option<Var>)>>,
}

fn name_seed(seed: u64, name: &str) -> u64 {
    // FNV-1a: stable across platforms and Rust versions (unlike DefaultHasher).
    crate::io::fnv1a(
        crate::io::FNV_OFFSET ^ seed.wrapping_mul(0x9e3779b97f4a7c15),
        name.bytes(),
    )
}

/// The seeded counterpart of `Tensor::randn`, which draws from the thread's unseeded generator:
/// normal values of `mean` and `std` in `dtype`, the same for the same seed and shape. For
/// tests and benchmarks, whose inputs must not change from run to run.
pub fn seeded_randn(
    seed: u64,
    mean: f64,
    std: f64,
    shape: impl Into<Shape>,
    dtype: DType,
    dev: &Device,
) -> candle_core::Result<Tensor> {
    let shape = shape.into();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data: Vec<f64> = (0..shape.elem_count())
        .map(|_| {
            let z: f64 = StandardNormal.sample(&mut rng);
            mean + std * z
        })
        .collect();
    Tensor::from_vec(data, shape, dev)?.to_dtype(dtype)
}

fn seeded_init(shape: &Shape, init: Init, seed: u64, dev: &Device) -> candle_core::Result<Tensor> {
    let n = shape.elem_count();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let fan_in = shape.dims().last().copied().unwrap_or(1).max(1) as f64;
    let data: Vec<f32> = match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Randn { mean, stdev } => (0..n)
            .map(|_| {
                let z: f64 = StandardNormal.sample(&mut rng);
                (mean + stdev * z) as f32
            })
            .collect(),
        Init::Uniform { lo, up } => (0..n).map(|_| rng.gen_range(lo..up) as f32).collect(),
        Init::Kaiming { .. } => {
            // candle_nn::linear asks for kaiming-uniform; PyTorch's nn.Linear uses
            // U(-1/sqrt(fan_in), 1/sqrt(fan_in)), which is what we draw.
            let b = 1.0 / fan_in.sqrt();
            (0..n).map(|_| rng.gen_range(-b..b) as f32).collect()
        }
    };
    Tensor::from_vec(data, shape.clone(), dev)
}

impl ParamSource {
    fn record(&self, name: &str, t: Tensor) -> candle_core::Result<Tensor> {
        let (t, var) = if self.trainable {
            let v = Var::from_tensor(&t)?;
            (v.as_tensor().clone(), Some(v))
        } else {
            (t, None)
        };
        self.recorded
            .lock()
            .expect("parameter lock")
            .push((name.to_string(), t.clone(), var));
        Ok(t)
    }
}

impl SimpleBackend for ParamSource {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = match &self.source {
            Source::Seeded(seed) => {
                seeded_init(&s, h, name_seed(*seed, name), dev)?.to_dtype(dtype)?
            }
            Source::File(map) => {
                let t = map.get(name).ok_or_else(|| {
                    candle_core::Error::Msg(format!("tensor `{name}` is missing"))
                })?;
                if t.shape() != &s {
                    return Err(candle_core::Error::Msg(format!(
                        "tensor `{name}` has shape {:?}, the configuration needs {:?}",
                        t.dims(),
                        s.dims()
                    )));
                }
                t.to_dtype(dtype)?.to_device(dev)?
            }
        };
        self.record(name, t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match &self.source {
            Source::File(map) => match map.get(name) {
                Some(t) => self.record(name, t.to_dtype(dtype)?.to_device(dev)?),
                None => Err(candle_core::Error::Msg(format!(
                    "tensor `{name}` is missing"
                ))),
            },
            Source::Seeded(_) => Err(candle_core::Error::Msg(format!(
                "tensor `{name}` has no shape to initialize"
            ))),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        match &self.source {
            Source::File(map) => map.contains_key(name),
            Source::Seeded(_) => true,
        }
    }
}

/// The parameters of a built model: names, tensors, and (in training mode) the variables.
#[derive(Clone, Default)]
pub struct Params {
    pub(crate) entries: Vec<(String, Tensor, Option<Var>)>,
}

impl Params {
    /// Builds a model through `build` with a fresh seeded initialization.
    pub fn init<M>(
        seed: u64,
        trainable: bool,
        dev: &Device,
        build: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
    ) -> Result<(M, Params)> {
        Self::build_from(Source::Seeded(seed), trainable, DType::F32, dev, build)
    }

    /// As [`Params::init`] with another float type (F64 serves the gradient checks).
    pub fn init_dtype<M>(
        seed: u64,
        trainable: bool,
        dtype: DType,
        dev: &Device,
        build: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
    ) -> Result<(M, Params)> {
        Self::build_from(Source::Seeded(seed), trainable, dtype, dev, build)
    }

    /// Builds a model through `build` from named tensors, failing on a missing, misshapen or
    /// unexpected tensor.
    pub fn from_tensors<M>(
        tensors: HashMap<String, Tensor>,
        trainable: bool,
        dev: &Device,
        build: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
    ) -> Result<(M, Params)> {
        let names: Vec<String> = tensors.keys().cloned().collect();
        let (m, params) =
            Self::build_from(Source::File(tensors), trainable, DType::F32, dev, build)?;
        let used: std::collections::HashSet<&str> =
            params.entries.iter().map(|(n, _, _)| n.as_str()).collect();
        let mut extra: Vec<&String> = names
            .iter()
            .filter(|n| !used.contains(n.as_str()))
            .collect();
        extra.sort();
        if let Some(name) = extra.first() {
            return Err(Error::Config(format!(
                "tensor `{name}` is not part of the configured model"
            )));
        }
        Ok((m, params))
    }

    fn build_from<M>(
        source: Source,
        trainable: bool,
        dtype: DType,
        dev: &Device,
        build: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
    ) -> Result<(M, Params)> {
        let backend = std::sync::Arc::new(ParamSource {
            source,
            trainable,
            recorded: Mutex::new(Vec::new()),
        });
        let vb =
            VarBuilder::from_backend(Box::new(SharedSource(backend.clone())), dtype, dev.clone());
        let m = build(vb).map_err(|e| Error::Config(e.to_string()))?;
        let entries = std::mem::take(&mut *backend.recorded.lock().expect("parameter lock"));
        Ok((m, Params { entries }))
    }

    /// The trainable variables with their names (empty unless built with `trainable`).
    pub fn vars(&self) -> Vec<(String, Var)> {
        self.entries
            .iter()
            .filter_map(|(n, _, v)| v.clone().map(|v| (n.clone(), v)))
            .collect()
    }

    /// Current values of all parameters, by name.
    pub fn tensors(&self) -> Vec<(String, Tensor)> {
        self.entries
            .iter()
            .map(|(n, t, v)| {
                (
                    n.clone(),
                    v.as_ref().map_or(t.clone(), |v| v.as_tensor().clone()),
                )
            })
            .collect()
    }

    /// The tensor of one parameter.
    pub fn get(&self, name: &str) -> Option<Tensor> {
        self.tensors()
            .into_iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t)
    }

    /// Total number of scalar parameters.
    pub fn count(&self) -> usize {
        self.entries.iter().map(|(_, t, _)| t.elem_count()).sum()
    }
}

struct SharedSource(std::sync::Arc<ParamSource>);

impl SimpleBackend for SharedSource {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.0.get(s, name, h, dtype, dev)
    }
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.get_unchecked(name, dtype, dev)
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.0.contains_tensor(name)
    }
}

/// Writes `tensors` and the configuration to a safetensors file, atomically (temporary file in
/// the same folder, then rename). `dtype` F16 halves the file; tensors are loaded back as F32.
pub fn save_safetensors(
    path: &Path,
    config: &ModelConfig,
    tensors: &[(String, Tensor)],
    dtype: DType,
) -> Result<()> {
    let metadata: HashMap<String, String> = [
        (CONFIG_KEY.to_string(), config.to_json()),
        ("format".to_string(), "clustergnn".to_string()),
    ]
    .into_iter()
    .collect();
    crate::weights::save_safetensors(path, tensors, metadata, dtype == DType::F16)
}

/// A matcher network's configuration (from the weights' metadata) and its tensors on `dev`.
pub fn config_and_tensors(
    w: &crate::weights::Weights,
    dev: &Device,
) -> Result<(ModelConfig, HashMap<String, Tensor>)> {
    let json = w
        .metadata
        .get(CONFIG_KEY)
        .ok_or_else(|| w.error(format!("no `{CONFIG_KEY}` entry in the metadata")))?;
    let config = ModelConfig::from_json(json).map_err(|e| w.error(e.to_string()))?;
    let tensors = w
        .tensors
        .iter()
        .map(|(n, t)| Ok((n.clone(), t.to_device(dev)?)))
        .collect::<candle_core::Result<HashMap<_, _>>>()?;
    Ok((config, tensors))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_init_is_deterministic_and_name_dependent() {
        let dev = Device::Cpu;
        let a = seeded_init(
            &Shape::from((3, 4)),
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
            7,
            &dev,
        )
        .unwrap();
        let b = seeded_init(
            &Shape::from((3, 4)),
            Init::Randn {
                mean: 0.,
                stdev: 1.,
            },
            7,
            &dev,
        )
        .unwrap();
        assert_eq!(a.to_vec2::<f32>().unwrap(), b.to_vec2::<f32>().unwrap());
        assert_ne!(name_seed(1, "a.weight"), name_seed(1, "b.weight"));
        assert_ne!(name_seed(1, "a.weight"), name_seed(2, "a.weight"));
    }
}
