//! Learned Gaussians (paper Eq. 6–7, supp. A.2): the Pcd U-Net ([`pcd_unet`]) turns the STQ
//! primitives P′ and their colours C′ into descriptors F′ (width D), and the heads ([`heads`])
//! regress rotation, scale and opacity from them. Image Gaussians are {R, S, α, P′, C′}; feature
//! Gaussians carry F′ instead of C′ and are splatted by the same renderer at D channels.
//!
//! # Weights
//!
//! Safetensors, every tensor f32, Linear weights (out, in) as in PyTorch. With L set abstraction
//! levels (`l`), their MLP layers (`j`), L feature propagation levels (`i`, in the order they
//! run, coarsest first) and their layers:
//!
//! ```text
//! unet.sa.{l}.mlp.{j}.weight        (width, in)   in = 3 (relative xyz) + the level's input channels
//! unet.sa.{l}.mlp.{j}.bias          (width)
//! unet.sa.{l}.mlp.{j}.norm.weight   (width)       GroupNorm gain
//! unet.sa.{l}.mlp.{j}.norm.bias     (width)       GroupNorm shift
//! unet.fp.{i}.mlp.{j}.weight        (width, in)   in = coarse channels + skip channels for the first layer
//! unet.fp.{i}.mlp.{j}.bias / .norm.weight / .norm.bias
//! unet.out.weight                   (D, last fp width)
//! unet.out.bias                     (D)
//! heads.{rotation,scale,opacity}.fc1.weight   (hidden, D)
//! heads.{rotation,scale,opacity}.fc1.bias     (hidden)
//! heads.{rotation,scale,opacity}.fc2.weight   (4 | 3 | 1, hidden)
//! heads.{rotation,scale,opacity}.fc2.bias     (4 | 3 | 1)
//! ```
//!
//! [`ModelConfig::tensor_shapes`] lists them all, with shapes, for a config. A checkpoint records
//! the config it was made with as JSON in the safetensors metadata under
//! [`CONFIG_METADATA_KEY`]; [`load_checkpoint`] refuses a file whose tensors do not fit the
//! wanted config (naming the file and the first missing, mis-shaped or unexpected tensor) or
//! whose recorded config differs (naming the first differing setting).
//!
//! `random:SEED` ([`ModelWeights::Random`]) is a seeded initialisation for smoke runs and as the
//! trainer's starting point: ChaCha8 from the seed, tensors drawn in [`ModelConfig::tensor_shapes`]
//! order; Linear weights and biases uniform in ±1/√fan_in (PyTorch's default), GroupNorm gains
//! 1 and shifts 0; the heads' last biases start at the identity rotation (1, 0, 0, 0), the
//! geometric mean of the scale range, and opacity 0.9 (the analytic initialiser's; logit ln 9).

pub mod heads;
pub mod pcd_unet;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use heads::{HeadOutput, Heads, HeadsConfig};
pub use pcd_unet::{PcdUnet, PcdUnetConfig, Plan, SaLevel};

use super::{GaussianInitialiser, GaussianParams};
pub use crate::layers::shape_text;

/// The safetensors metadata key holding the model config as JSON.
pub const CONFIG_METADATA_KEY: &str = "unitedvln.model_config";

/// The whole model's settings (`[model]`): the U-Net and the heads.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    pub unet: PcdUnetConfig,
    pub heads: HeadsConfig,
}

impl ModelConfig {
    pub fn validate(&self) -> Result<()> {
        self.unet.validate()?;
        self.heads.validate()
    }

    /// Every tensor the model reads, with its shape, in the documented order.
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut t = self.unet.tensor_shapes();
        t.extend(self.heads.tensor_shapes(self.unet.descriptor));
        t
    }

    /// The config as the JSON recorded in checkpoints.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a model config serialises")
    }
}

/// "(16, 3)".

/// The first setting where two configs differ, as "unet.sa[0].radius: 0.2 in the file, 0.3 wanted".
pub fn config_difference(file: &ModelConfig, wanted: &ModelConfig) -> Option<String> {
    fn walk(path: &str, a: &serde_json::Value, b: &serde_json::Value) -> Option<String> {
        use serde_json::Value;
        match (a, b) {
            (Value::Object(x), Value::Object(y)) => {
                let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
                keys.sort();
                keys.dedup();
                for k in keys {
                    let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                    match (x.get(k), y.get(k)) {
                        (Some(u), Some(v)) => {
                            if let Some(d) = walk(&p, u, v) {
                                return Some(d);
                            }
                        }
                        (u, v) => {
                            let show = |o: Option<&Value>| o.map(|v| v.to_string()).unwrap_or_else(|| "absent".into());
                            return Some(format!("{p}: {} in the file, {} wanted", show(u), show(v)));
                        }
                    }
                }
                None
            }
            (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
                x.iter().zip(y).enumerate().find_map(|(i, (u, v))| walk(&format!("{path}[{i}]"), u, v))
            }
            _ if a == b => None,
            _ => Some(format!("{path}: {a} in the file, {b} wanted")),
        }
    }
    let a = serde_json::to_value(file).ok()?;
    let b = serde_json::to_value(wanted).ok()?;
    walk("", &a, &b)
}

/// Where the weights come from.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelWeights {
    /// A checkpoint written by [`save_checkpoint`].
    File(PathBuf),
    /// Seeded random weights (module documentation): the right architecture, meaningless Gaussians.
    Random(u64),
}

impl ModelWeights {
    /// `random:SEED` or a path.
    pub fn parse(s: &str) -> Result<ModelWeights> {
        match s.strip_prefix("random:") {
            Some(seed) => Ok(ModelWeights::Random(
                seed.parse().map_err(|_| anyhow!("model weights '{s}': the seed after random: is not an integer"))?,
            )),
            None => Ok(ModelWeights::File(PathBuf::from(s))),
        }
    }

    /// What the manifest records: the path and sha256, or the seed.
    pub fn describe(&self) -> Result<serde_json::Value> {
        Ok(match self {
            ModelWeights::File(p) => {
                serde_json::json!({ "path": p.display().to_string(), "sha256": crate::dataset::io::sha256_file(p)? })
            }
            ModelWeights::Random(seed) => serde_json::json!({
                "random_seed": seed,
                "warning": "random weights: the Gaussians' rotations, scales and opacities are meaningless"
            }),
        })
    }
}

/// The seeded initialisation (module documentation), as f32 tensors by name.
pub fn random_tensors(config: &ModelConfig, seed: u64, device: &Device) -> Result<HashMap<String, Tensor>> {
    config.validate()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = HashMap::new();
    let mut fan_in = 1usize;
    let (smin, smax) = (config.heads.scale_min as f64, config.heads.scale_max as f64);
    for (name, shape) in config.tensor_shapes() {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = if name.ends_with(".norm.weight") {
            vec![1.0; n]
        } else if name.ends_with(".norm.bias") {
            vec![0.0; n]
        } else if name == "heads.rotation.fc2.bias" {
            vec![1.0, 0.0, 0.0, 0.0]
        } else if name == "heads.scale.fc2.bias" {
            vec![(0.5 * (smin.ln() + smax.ln())) as f32; n]
        } else if name == "heads.opacity.fc2.bias" {
            // The analytic initialiser's opacity, 0.9: training starts where it renders.
            vec![9f32.ln(); n]
        } else {
            if name.ends_with(".weight") {
                fan_in = shape[1];
            }
            let bound = 1.0 / (fan_in as f64).sqrt();
            (0..n).map(|_| (bound * (2.0 * rng.random::<f64>() - 1.0)) as f32).collect()
        };
        out.insert(name, Tensor::from_vec(values, shape, device)?);
    }
    Ok(out)
}

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

/// The config recorded in a checkpoint's metadata.
pub fn checkpoint_config(path: &Path) -> Result<ModelConfig> {
    config_in(path, &read_file(path)?)
}

fn config_in(path: &Path, bytes: &[u8]) -> Result<ModelConfig> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| anyhow!("{}: not a readable safetensors file: {e}", path.display()))?;
    let json = meta.metadata().as_ref().and_then(|m| m.get(CONFIG_METADATA_KEY)).ok_or_else(|| {
        anyhow!(
            "{}: no '{CONFIG_METADATA_KEY}' in its metadata, so not a Gaussian-model checkpoint of this tool",
            path.display()
        )
    })?;
    serde_json::from_str(json)
        .map_err(|e| anyhow!("{}: the model config in its metadata does not parse: {e}", path.display()))
}

/// Reads a checkpoint for `config`, as f32 tensors by name. Refuses, naming the file: a missing
/// tensor, a tensor of the wrong shape, a tensor the config does not have (first one in
/// [`ModelConfig::tensor_shapes`] order, then in name order), and a recorded config that differs
/// (the first differing setting).
pub fn load_checkpoint(path: &Path, config: &ModelConfig) -> Result<HashMap<String, Tensor>> {
    config.validate()?;
    let bytes = read_file(path)?;
    let recorded = config_in(path, &bytes)?;
    let hint = match config_difference(&recorded, config) {
        Some(d) => format!("; the file was made with a different model config ({d})"),
        None => String::new(),
    };
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| anyhow!("{}: not a readable safetensors file: {e}", path.display()))?;
    let wanted = config.tensor_shapes();
    for (name, shape) in &wanted {
        match tensors.get(name) {
            None => bail!(
                "{}: missing tensor '{name}' (the model config wants shape {}){hint}",
                path.display(),
                shape_text(shape)
            ),
            Some(t) if t.dims() != shape.as_slice() => bail!(
                "{}: tensor '{name}' has shape {}, the model config wants {}{hint}",
                path.display(),
                shape_text(t.dims()),
                shape_text(shape)
            ),
            Some(_) => {}
        }
    }
    let mut extra: Vec<&String> = tensors.keys().filter(|k| !wanted.iter().any(|(n, _)| n == *k)).collect();
    extra.sort();
    if let Some(name) = extra.first() {
        bail!("{}: tensor '{name}' is not part of the configured model{hint}", path.display());
    }
    if !hint.is_empty() {
        bail!(
            "{}: the tensors fit, but the file was made with a different model config: {}",
            path.display(),
            config_difference(&recorded, config).unwrap_or_default()
        );
    }
    tensors.into_iter().map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?))).collect()
}

/// Writes the model's tensors (f32) with `config` in the metadata, atomically (temporary file,
/// then rename). Refuses a var map that lacks a tensor of the config or has one of another shape.
pub fn save_checkpoint(path: &Path, config: &ModelConfig, varmap: &VarMap) -> Result<()> {
    let vars = varmap.data().lock().map_err(|_| anyhow!("the model's var map is poisoned"))?;
    let mut named: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, shape) in config.tensor_shapes() {
        let v =
            vars.get(&name).ok_or_else(|| anyhow!("saving {}: the model has no tensor '{name}'", path.display()))?;
        if v.dims() != shape.as_slice() {
            bail!(
                "saving {}: tensor '{name}' has shape {}, the config wants {}",
                path.display(),
                shape_text(v.dims()),
                shape_text(&shape)
            );
        }
        let values: Vec<f32> = v.as_tensor().to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        named.push((name, shape, values.iter().flat_map(|x| x.to_le_bytes()).collect()));
    }
    let views = named
        .iter()
        .map(|(n, s, b)| Ok((n.as_str(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)?)))
        .collect::<std::result::Result<Vec<_>, safetensors::SafeTensorError>>()
        .map_err(|e| anyhow!("saving {}: {e}", path.display()))?;
    let meta = HashMap::from([(CONFIG_METADATA_KEY.to_string(), config.to_json())]);
    let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| anyhow!("saving {}: {e}", path.display()))?;
    crate::dataset::io::write_atomic(path, &bytes)
}

/// Trainable variables for `config` from `weights`, in `dtype` on `device` (pass the map to
/// [`VarBuilder::from_varmap`] and [`GaussianModel::new`]; its `all_vars()` go to the optimiser).
pub fn model_varmap(weights: &ModelWeights, config: &ModelConfig, dtype: DType, device: &Device) -> Result<VarMap> {
    let tensors = match weights {
        ModelWeights::File(p) => load_checkpoint(p, config)?,
        ModelWeights::Random(seed) => random_tensors(config, *seed, device)?,
    };
    let varmap = VarMap::new();
    {
        let mut data = varmap.data().lock().map_err(|_| anyhow!("the model's var map is poisoned"))?;
        for (name, t) in tensors {
            data.insert(name, Var::from_tensor(&t.to_device(device)?.to_dtype(dtype)?)?);
        }
    }
    Ok(varmap)
}

/// Descriptors and activated heads, one row per input point.
#[derive(Debug, Clone)]
pub struct ModelOutput {
    /// (N, D) neural descriptors F′.
    pub descriptor: Tensor,
    /// (N, 4) unit quaternions (w, x, y, z).
    pub quats: Tensor,
    /// (N, 3) linear scales in [scale_min, scale_max].
    pub scales: Tensor,
    /// (N, 1) opacities in (0, 1).
    pub opacities: Tensor,
}

/// The Pcd U-Net and its heads.
#[derive(Debug, Clone)]
pub struct GaussianModel {
    pub config: ModelConfig,
    pub unet: PcdUnet,
    pub heads: Heads,
}

impl GaussianModel {
    /// Builds the model on `vb` (tensor names in the module documentation). With a
    /// [`VarBuilder::from_varmap`] over [`model_varmap`] the weights are trainable.
    pub fn new(config: &ModelConfig, vb: VarBuilder) -> Result<GaussianModel> {
        config.validate()?;
        let unet = PcdUnet::new(&config.unet, vb.clone())?;
        let heads = Heads::new(config.unet.descriptor, &config.heads, vb)?;
        Ok(GaussianModel { config: config.clone(), unet, heads })
    }

    /// Loads `weights` for `config` into trainable variables and builds the model on them.
    pub fn load(
        weights: &ModelWeights,
        config: &ModelConfig,
        dtype: DType,
        device: &Device,
    ) -> Result<(GaussianModel, VarMap)> {
        let varmap = model_varmap(weights, config, dtype, device)?;
        let model = GaussianModel::new(config, VarBuilder::from_varmap(&varmap, dtype, device))?;
        Ok((model, varmap))
    }

    /// Sampling, grouping and interpolation of a cloud (reusable while the points stay the same).
    pub fn plan(&self, xyz: &Tensor) -> Result<Plan> {
        self.unet.plan(&pcd_unet::points_of(xyz)?)
    }

    /// (N, 3) xyz in metres and (N, 3) rgb in [0, 1] (same dtype as the weights) → descriptors,
    /// rotations, scales and opacities.
    pub fn forward(&self, xyz: &Tensor, rgb: &Tensor) -> Result<ModelOutput> {
        let plan = self.plan(xyz)?;
        self.forward_planned(&plan, xyz, rgb)
    }

    /// [`GaussianModel::forward`] with a plan made for the same xyz.
    pub fn forward_planned(&self, plan: &Plan, xyz: &Tensor, rgb: &Tensor) -> Result<ModelOutput> {
        let descriptor = self.unet.forward_planned(plan, xyz, rgb)?;
        let h = self.heads.forward(&descriptor)?;
        Ok(ModelOutput { descriptor, quats: h.quats, scales: h.scales, opacities: h.opacities })
    }

    /// Image Gaussians (Eq. 7, 𝒢△) packed for [`crate::render::splat::op::splat_render`]:
    /// N × (11 + 3) = mean (the primitive positions), quaternion, scales, opacity, rgb.
    pub fn packed_image_gaussians(&self, xyz: &Tensor, rgb: &Tensor, out: &ModelOutput) -> Result<Tensor> {
        pack_image_gaussians(xyz, rgb, out)
    }

    /// Feature Gaussians (Eq. 7, 𝒢▽): N × (11 + D), the descriptor in place of the colour.
    pub fn packed_feature_gaussians(&self, xyz: &Tensor, out: &ModelOutput) -> Result<Tensor> {
        pack_feature_gaussians(xyz, out)
    }
}

fn pack(xyz: &Tensor, out: &ModelOutput, features: &Tensor) -> Result<Tensor> {
    let n = xyz.dim(0)?;
    if xyz.dims2()? != (n, 3) || features.dim(0)? != n || out.quats.dim(0)? != n {
        bail!(
            "packing Gaussians: xyz {} and features {} do not match the model output's {} rows",
            shape_text(xyz.dims()),
            shape_text(features.dims()),
            out.quats.dim(0)?
        );
    }
    let dtype = out.quats.dtype();
    let parts =
        [xyz.to_dtype(dtype)?, out.quats.clone(), out.scales.clone(), out.opacities.clone(), features.to_dtype(dtype)?];
    Ok(Tensor::cat(&parts, 1)?.contiguous()?)
}

/// See [`GaussianModel::packed_image_gaussians`].
pub fn pack_image_gaussians(xyz: &Tensor, rgb: &Tensor, out: &ModelOutput) -> Result<Tensor> {
    pack(xyz, out, rgb)
}

/// See [`GaussianModel::packed_feature_gaussians`].
pub fn pack_feature_gaussians(xyz: &Tensor, out: &ModelOutput) -> Result<Tensor> {
    pack(xyz, out, &out.descriptor)
}

/// A loaded model as a [`GaussianInitialiser`] (f32, CPU), for the `gaussians` stage.
pub struct LearnedInitialiser {
    pub model: GaussianModel,
    pub weights: ModelWeights,
    description: String,
    _varmap: VarMap,
}

impl LearnedInitialiser {
    /// `config` None: a file's own recorded config, or the default for `random:SEED`.
    pub fn load(weights: &ModelWeights, config: Option<&ModelConfig>) -> Result<LearnedInitialiser> {
        let config = match (config, weights) {
            (Some(c), _) => c.clone(),
            (None, ModelWeights::File(p)) => checkpoint_config(p)?,
            (None, ModelWeights::Random(_)) => ModelConfig::default(),
        };
        let (model, varmap) = GaussianModel::load(weights, &config, DType::F32, &Device::Cpu)?;
        let source = match weights {
            ModelWeights::File(p) => {
                format!("weights {} (sha256 {})", p.display(), crate::dataset::io::sha256_file(p)?)
            }
            ModelWeights::Random(seed) => format!("random:{seed} weights (meaningless Gaussians, smoke runs only)"),
        };
        let description = format!(
            "learned: Pcd U-Net ({} levels, descriptor {}) with rotation/scale/opacity heads, scale in [{}, {}] m, {source}; config {}",
            config.unet.sa.len(),
            config.unet.descriptor,
            config.heads.scale_min,
            config.heads.scale_max,
            config.to_json()
        );
        Ok(LearnedInitialiser { model, weights: weights.clone(), description, _varmap: varmap })
    }

    /// The model's outputs for one cloud, or the error.
    pub fn try_initialise(&self, points: &[[f32; 3]], colours: &[[u8; 3]]) -> Result<GaussianParams> {
        if points.len() != colours.len() {
            bail!("{} points but {} colours", points.len(), colours.len());
        }
        if points.is_empty() {
            return Ok(GaussianParams::default());
        }
        let n = points.len();
        let dev = Device::Cpu;
        let xyz = Tensor::from_vec(points.iter().flatten().copied().collect::<Vec<f32>>(), (n, 3), &dev)?;
        let rgb: Vec<f32> = colours.iter().flatten().map(|&c| c as f32 / 255.0).collect();
        let rgb = Tensor::from_vec(rgb, (n, 3), &dev)?;
        let out = self.model.forward(&xyz, &rgb)?;
        let q: Vec<f32> = out.quats.flatten_all()?.to_vec1()?;
        let s: Vec<f32> = out.scales.flatten_all()?.to_vec1()?;
        Ok(GaussianParams {
            quats: q.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
            scales: s.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            opacities: out.opacities.flatten_all()?.to_vec1()?,
        })
    }
}

impl GaussianInitialiser for LearnedInitialiser {
    fn describe(&self) -> String {
        self.description.clone()
    }

    /// Panics with the error's message when the forward fails (non-finite points); the trait
    /// has no error path. Use [`LearnedInitialiser::try_initialise`] to handle it.
    fn initialise(&self, points: &[[f32; 3]], colours: &[[u8; 3]]) -> GaussianParams {
        match self.try_initialise(points, colours) {
            Ok(p) => p,
            Err(e) => panic!("learned Gaussian initialiser: {e:#}"),
        }
    }
}
