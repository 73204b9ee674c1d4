//! CLIP's vision tower on candle with a hand-built config (ViT-B/16 by default), Hugging
//! Face tensor names, and the visual projection. Two forwards over the same weights:
//! [`Forward::Fused`] ([`super::vision_tower`], what the pipeline runs) and
//! [`Forward::Reference`], candle-transformers' `ClipVisionTransformer`, kept to check the
//! fused one against and for anyone who wants the stock model.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use candle_core::{DType, Device, IndexOp, Tensor, D};
use candle_nn::{Module, VarBuilder};
use candle_transformers::models::clip::text_model::Activation;
use candle_transformers::models::clip::vision_model::{ClipVisionConfig, ClipVisionTransformer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::vision_tower::VisionTower;
use crate::layers::shape_text;

/// Architecture of the vision tower.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClipConfig {
    pub hidden: usize,
    pub intermediate: usize,
    pub layers: usize,
    pub heads: usize,
    pub patch: usize,
    pub image: usize,
    pub projection: usize,
}

impl Default for ClipConfig {
    /// openai/clip-vit-base-patch16.
    fn default() -> Self {
        ClipConfig { hidden: 768, intermediate: 3072, layers: 12, heads: 12, patch: 16, image: 224, projection: 512 }
    }
}

impl ClipConfig {
    pub fn grid(&self) -> usize {
        self.image / self.patch
    }

    fn vision(&self) -> ClipVisionConfig {
        ClipVisionConfig {
            embed_dim: self.hidden,
            activation: Activation::QuickGelu,
            intermediate_size: self.intermediate,
            num_hidden_layers: self.layers,
            num_attention_heads: self.heads,
            projection_dim: self.projection,
            num_channels: 3,
            image_size: self.image,
            patch_size: self.patch,
        }
    }

    /// Every tensor the model reads, with its shape (Hugging Face names, `pre_layrnorm`
    /// typo included).
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let (d, f, p) = (self.hidden, self.intermediate, self.patch);
        let tokens = self.grid() * self.grid() + 1;
        let mut t = vec![
            ("vision_model.embeddings.class_embedding".to_string(), vec![d]),
            ("vision_model.embeddings.patch_embedding.weight".to_string(), vec![d, 3, p, p]),
            ("vision_model.embeddings.position_embedding.weight".to_string(), vec![tokens, d]),
            ("vision_model.pre_layrnorm.weight".to_string(), vec![d]),
            ("vision_model.pre_layrnorm.bias".to_string(), vec![d]),
        ];
        for l in 0..self.layers {
            let pre = format!("vision_model.encoder.layers.{l}");
            for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                t.push((format!("{pre}.self_attn.{proj}.weight"), vec![d, d]));
                t.push((format!("{pre}.self_attn.{proj}.bias"), vec![d]));
            }
            for ln in ["layer_norm1", "layer_norm2"] {
                t.push((format!("{pre}.{ln}.weight"), vec![d]));
                t.push((format!("{pre}.{ln}.bias"), vec![d]));
            }
            t.push((format!("{pre}.mlp.fc1.weight"), vec![f, d]));
            t.push((format!("{pre}.mlp.fc1.bias"), vec![f]));
            t.push((format!("{pre}.mlp.fc2.weight"), vec![d, f]));
            t.push((format!("{pre}.mlp.fc2.bias"), vec![d]));
        }
        t.push(("vision_model.post_layernorm.weight".to_string(), vec![d]));
        t.push(("vision_model.post_layernorm.bias".to_string(), vec![d]));
        t.push(("visual_projection.weight".to_string(), vec![self.projection, d]));
        t
    }
}

/// Where the weights come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Weights {
    /// A Hugging Face `model.safetensors` (only `vision_model.*` and `visual_projection.weight` are read).
    File(PathBuf),
    /// Seeded random weights: the right architecture, meaningless features (smoke runs, tests).
    Random(u64),
}

impl Weights {
    /// `random:SEED` or a path.
    pub fn parse(s: &str) -> Result<Weights> {
        match s.strip_prefix("random:") {
            Some(seed) => Ok(Weights::Random(
                seed.parse().map_err(|_| anyhow!("encoder weights '{s}': the seed after random: is not an integer"))?,
            )),
            None => Ok(Weights::File(PathBuf::from(s))),
        }
    }

    /// What the manifest records: the path and sha256, or the seed.
    pub fn describe(&self) -> Result<serde_json::Value> {
        Ok(match self {
            Weights::File(p) => {
                serde_json::json!({ "path": p.display().to_string(), "sha256": crate::dataset::io::sha256_file(p)? })
            }
            Weights::Random(seed) => {
                serde_json::json!({ "random_seed": seed, "warning": "random weights: features are meaningless" })
            }
        })
    }
}

/// Which patch features the grid holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PatchFeatures {
    /// Last-layer patch tokens (hidden-sized; the paper's default).
    Hidden,
    /// Post-layernorm and visual projection of the patch tokens (projection-sized; as HNR).
    Projected,
}

pub struct ClipOutput {
    /// (B, 1 + G², hidden): the last layer's tokens, class token first (HF `last_hidden_state`).
    pub last_hidden: Tensor,
    /// (B, hidden): post-layernorm class token (HF `pooler_output`).
    pub pooled: Tensor,
    /// (B, projection): visual projection of `pooled` (HF `image_embeds`, not normalised).
    pub image_embeds: Tensor,
}

/// Which implementation of the vision tower runs (`unitedvln embed --forward`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Forward {
    /// The fused inference forward the pipeline runs (bias and residual inside the matrix products, one-pass softmax and GELU).
    #[default]
    Fused,
    /// candle-transformers' `ClipVisionTransformer`, op for op.
    Reference,
    /// Every op with a backward (gradients reach the pixels; for training through a frozen CLIP).
    Autograd,
}

impl Forward {
    /// The name `--forward` takes.
    pub fn name(self) -> &'static str {
        match self {
            Forward::Fused => "fused",
            Forward::Reference => "reference",
            Forward::Autograd => "autograd",
        }
    }
}

enum Tower {
    Fused(VisionTower),
    /// The fused forward's arithmetic as wgpu kernels ([`super::gpu_tower`]).
    Gpu(Box<super::gpu_tower::GpuTower>),
    Autograd(super::autograd_tower::AutogradTower),
    /// candle-transformers' model keeps its post-layernorm private; the projected patch grid
    /// needs it, so it is loaded a second time beside the model.
    Reference(ClipVisionTransformer, candle_nn::LayerNorm),
}

impl Tower {
    /// CLIP's post-layernorm over the last dimension, the same one the pooled output used.
    fn post_layernorm(&self, x: &Tensor) -> Result<Tensor> {
        Ok(match self {
            Tower::Fused(t) => t.post_layernorm(x)?,
            Tower::Gpu(t) => t.post_layernorm(x)?,
            Tower::Autograd(t) => t.post_layernorm(x)?,
            Tower::Reference(_, ln) => ln.forward(x)?,
        })
    }
}

pub struct ClipVision {
    pub config: ClipConfig,
    tower: Tower,
    projection: candle_nn::Linear,
    pub device: Device,
}

fn random_tensors(config: &ClipConfig, seed: u64, device: &Device) -> Result<HashMap<String, Tensor>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = HashMap::new();
    for (name, shape) in config.tensor_shapes() {
        let n: usize = shape.iter().product();
        let gain = name.ends_with("norm1.weight")
            || name.ends_with("norm2.weight")
            || name.ends_with("layernorm.weight")
            || name.ends_with("layrnorm.weight");
        let values: Vec<f32> = (0..n)
            .map(|_| {
                // Box–Muller from two uniforms, σ = 0.02 (the HF initialiser's scale).
                let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
                let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                (if gain { 1.0 } else { 0.0 } + 0.02 * z) as f32
            })
            .collect();
        out.insert(name, Tensor::from_vec(values, shape, device)?);
    }
    Ok(out)
}

/// Checks that a weights file has every tensor with the right shape; errors name the path
/// and the first missing or mis-shaped tensor.
pub fn check_weights(path: &Path, config: &ClipConfig) -> Result<()> {
    // SAFETY: the file is only read; mapping it is how candle loads safetensors.
    let st = unsafe { candle_core::safetensors::MmapedSafetensors::new(path) }
        .map_err(|e| anyhow!("{}: not a readable safetensors file: {e}", path.display()))?;
    let hint = "the model size comes from [encoder.model] in a pipeline, and for embed from --config or a \
                config.json beside the weights (default ViT-B/16)";
    for (name, shape) in config.tensor_shapes() {
        let t = st.get(&name).map_err(|_| {
            anyhow!("{}: missing tensor '{name}' (want shape {}); {hint}", path.display(), shape_text(&shape))
        })?;
        if t.shape() != shape.as_slice() {
            bail!(
                "{}: tensor '{name}' has shape {}, the configured model wants {}; {hint}",
                path.display(),
                shape_text(t.shape()),
                shape_text(&shape)
            );
        }
    }
    Ok(())
}

/// (768, 3, 16, 16).

impl ClipConfig {
    /// The vision tower's size from a Hugging Face `config.json` (CLIPModel, with
    /// `vision_config` and a top-level `projection_dim`, or CLIPVisionModelWithProjection).
    /// Keys the file leaves out take transformers' CLIPVisionConfig defaults, as there.
    pub fn from_hf_json(text: &str, origin: &str) -> Result<ClipConfig> {
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| anyhow!("{origin}: not valid JSON: {e}"))?;
        let vision = v.get("vision_config").unwrap_or(&v);
        let get = |key: &str, default: usize| -> Result<usize> {
            match vision.get(key).or_else(|| v.get(key)) {
                None => Ok(default),
                Some(x) => {
                    x.as_u64().map(|n| n as usize).ok_or_else(|| anyhow!("{origin}: {key} is not a whole number"))
                }
            }
        };
        if let Some(act) = vision.get("hidden_act").and_then(|a| a.as_str()) {
            if act != "quick_gelu" {
                bail!("{origin}: hidden_act is {act}; this encoder implements CLIP's quick_gelu");
            }
        }
        Ok(ClipConfig {
            hidden: get("hidden_size", 768)?,
            intermediate: get("intermediate_size", 3072)?,
            layers: get("num_hidden_layers", 12)?,
            heads: get("num_attention_heads", 12)?,
            patch: get("patch_size", 32)?,
            image: get("image_size", 224)?,
            projection: get("projection_dim", 512)?,
        })
    }

    /// `embed`'s model size: `--config` (a JSON object in our names, or the path of a
    /// Hugging Face config.json), else a config.json beside the weights file, else ViT-B/16.
    /// Returns the config and where it came from.
    pub fn resolve(arg: Option<&str>, weights: &Weights) -> Result<(ClipConfig, String)> {
        if let Some(a) = arg {
            let t = a.trim_start();
            if t.starts_with('{') {
                if let Ok(c) = serde_json::from_str::<ClipConfig>(t) {
                    return Ok((c, "--config".to_string()));
                }
                return Ok((Self::from_hf_json(t, "--config")?, "--config".to_string()));
            }
            let p = Path::new(a);
            let text = std::fs::read_to_string(p).with_context(|| format!("--config: reading {}", p.display()))?;
            return Ok((Self::from_hf_json(&text, &p.display().to_string())?, p.display().to_string()));
        }
        if let Weights::File(w) = weights {
            let beside = w.with_file_name("config.json");
            if beside.is_file() {
                let text = std::fs::read_to_string(&beside).with_context(|| format!("reading {}", beside.display()))?;
                return Ok((Self::from_hf_json(&text, &beside.display().to_string())?, beside.display().to_string()));
            }
        }
        Ok((ClipConfig::default(), "the ViT-B/16 default".to_string()))
    }
}

impl ClipVision {
    /// Loads the fused forward (what the pipeline runs).
    pub fn load(weights: &Weights, config: &ClipConfig) -> Result<ClipVision> {
        Self::load_with(weights, config, Forward::Fused)
    }

    /// Loads the fused forward on the device `choice` names: `cpu`, `gpu` (any wgpu
    /// adapter, lavapipe included; an error without one) or `auto` (a hardware adapter when
    /// there is one, else the CPU).
    pub fn load_on(weights: &Weights, config: &ClipConfig, choice: crate::gpu::DeviceChoice) -> Result<ClipVision> {
        use crate::gpu::{open_device, DeviceChoice};
        let opened = match choice {
            DeviceChoice::Cpu => None,
            DeviceChoice::Gpu => Some(open_device("unitedvln clip", true)?),
            DeviceChoice::Auto => match open_device("unitedvln clip", false) {
                Ok(d) => Some(d),
                Err(e) => {
                    crate::gpu::say_once(format!("encoding on the CPU: {e:#}"));
                    None
                }
            },
        };
        let mut enc = Self::load_with(weights, config, Forward::Fused)?;
        if let Some(opened) = opened {
            let Tower::Fused(cpu) = enc.tower else { unreachable!("load_with(Fused) gives the fused tower") };
            let gpu = super::gpu_tower::GpuTower::new(cpu, config, opened)?;
            let a = gpu.adapter();
            crate::gpu::say_once(format!("encoding on GPU adapter {} ({}, {})", a.name, a.backend, a.driver));
            enc.tower = Tower::Gpu(Box::new(gpu));
        }
        Ok(enc)
    }

    /// Caps the GPU tower's submissions at `images` images (tests of the chunking; no
    /// effect on the CPU forwards).
    pub fn limit_gpu_chunk(&mut self, images: usize) {
        if let Tower::Gpu(t) = &mut self.tower {
            t.limit_chunk(images);
        }
    }

    /// What encodes, for the manifest: {"device": "cpu"} or the adapter.
    pub fn describe_device(&self) -> serde_json::Value {
        match &self.tower {
            Tower::Gpu(t) => t.adapter().manifest(),
            _ => serde_json::json!({ "device": "cpu" }),
        }
    }

    pub fn load_with(weights: &Weights, config: &ClipConfig, forward: Forward) -> Result<ClipVision> {
        if config.hidden % config.heads != 0 || config.image % config.patch != 0 {
            bail!("encoder config: hidden must be a multiple of heads and image of patch");
        }
        let device = Device::Cpu;
        let vb = match weights {
            Weights::File(p) => {
                check_weights(p, config)?;
                // SAFETY: as above.
                unsafe { VarBuilder::from_mmaped_safetensors(&[p], DType::F32, &device) }
                    .with_context(|| format!("loading {}", p.display()))?
            }
            Weights::Random(seed) => {
                VarBuilder::from_tensors(random_tensors(config, *seed, &device)?, DType::F32, &device)
            }
        };
        let tower = match forward {
            Forward::Fused => Tower::Fused(VisionTower::new(vb.pp("vision_model"), config)?),
            Forward::Autograd => {
                Tower::Autograd(super::autograd_tower::AutogradTower::new(vb.pp("vision_model"), config)?)
            }
            Forward::Reference => Tower::Reference(
                ClipVisionTransformer::new(vb.pp("vision_model"), &config.vision())?,
                candle_nn::layer_norm(config.hidden, 1e-5, vb.pp("vision_model.post_layernorm"))?,
            ),
        };
        let projection = candle_nn::linear_no_bias(config.hidden, config.projection, vb.pp("visual_projection"))?;
        Ok(ClipVision { config: config.clone(), tower, projection, device })
    }

    /// Runs a normalised (B, 3, image, image) batch.
    ///
    /// The batch is cut into slices of [`FORWARD_SLICE`] images, encoded side by side by
    /// the threads of the current rayon pool, each slice in a single-threaded pool of its
    /// own. candle's matrix products gain little from a second thread at these sizes, so
    /// slices in parallel scale where one big forward does not (BENCHMARKS.md). The slicing does not
    /// depend on the thread count, so outputs are the same bits with any number of threads.
    pub fn forward(&self, pixels: &Tensor) -> Result<ClipOutput> {
        self.forward_sliced(pixels, FORWARD_SLICE)
    }

    /// [`ClipVision::forward`] with slices of `slice` images (0: the whole batch at once).
    pub fn forward_sliced(&self, pixels: &Tensor, slice: usize) -> Result<ClipOutput> {
        let n = pixels.dim(0)?;
        // The GPU tower cuts the batch into its own chunks.
        if slice == 0 || n <= slice || matches!(self.tower, Tower::Gpu(_)) {
            return self.forward_whole(pixels);
        }
        let slices = n.div_ceil(slice);
        let threads = rayon::current_num_threads().max(1);
        let workers = threads.min(slices);
        let inner = (threads / workers).max(1);
        let pools = (0..workers)
            .map(|_| rayon::ThreadPoolBuilder::new().num_threads(inner).build())
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| anyhow!("encoder thread pool: {e}"))?;
        let next = std::sync::atomic::AtomicUsize::new(0);
        // Workers take the next slice until none is left; slices are put back in order.
        let mut done: Vec<(usize, Result<ClipOutput>)> = std::thread::scope(|scope| {
            let handles: Vec<_> = pools
                .iter()
                .map(|pool| {
                    let next = &next;
                    scope.spawn(move || {
                        let mut mine = Vec::new();
                        loop {
                            let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            if k >= slices {
                                return mine;
                            }
                            let (start, len) = (k * slice, slice.min(n - k * slice));
                            mine.push((k, pool.install(|| self.forward_whole(&pixels.narrow(0, start, len)?))));
                        }
                    })
                })
                .collect();
            handles.into_iter().flat_map(|h| h.join().expect("encoder worker panicked")).collect()
        });
        done.sort_by_key(|(k, _)| *k);
        let parts: Vec<ClipOutput> = done.into_iter().map(|(_, out)| out).collect::<Result<_>>()?;
        let cat = |f: fn(&ClipOutput) -> &Tensor| -> Result<Tensor> {
            Ok(Tensor::cat(&parts.iter().map(f).collect::<Vec<_>>(), 0)?)
        };
        Ok(ClipOutput {
            last_hidden: cat(|o| &o.last_hidden)?,
            pooled: cat(|o| &o.pooled)?,
            image_embeds: cat(|o| &o.image_embeds)?,
        })
    }

    fn forward_whole(&self, pixels: &Tensor) -> Result<ClipOutput> {
        let (last_hidden, pooled) = match &self.tower {
            Tower::Fused(t) => t.forward(pixels)?,
            Tower::Gpu(t) => t.forward(pixels)?,
            Tower::Autograd(t) => t.forward(pixels)?,
            Tower::Reference(m, _) => {
                let states = m.output_hidden_states(pixels)?;
                // output_hidden_states: every layer's output, then the pooled class token.
                let pooled = states.last().ok_or_else(|| anyhow!("no outputs"))?.clone();
                (states[states.len() - 2].clone(), pooled)
            }
        };
        let image_embeds = self.projection.forward(&pooled)?;
        Ok(ClipOutput { last_hidden, pooled, image_embeds })
    }

    /// (B, G, G, C) patch features, row-major over the patch grid.
    pub fn patch_grid(&self, out: &ClipOutput, kind: PatchFeatures) -> Result<Tensor> {
        let g = self.config.grid();
        let tokens = out.last_hidden.i((.., 1.., ..))?;
        let feats = match kind {
            PatchFeatures::Hidden => tokens,
            PatchFeatures::Projected => self.projection.forward(&self.tower.post_layernorm(&tokens)?)?,
        };
        let (b, _, c) = feats.dims3()?;
        Ok(feats.reshape((b, g, g, c))?)
    }

    /// Row-major f32 pixels (B × 3 × image × image) as a tensor.
    pub fn batch(&self, pixels: Vec<f32>, n: usize) -> Result<Tensor> {
        let s = self.config.image;
        Ok(Tensor::from_vec(pixels, (n, 3, s, s), &self.device)?)
    }
}

/// Images per slice of [`ClipVision::forward`]: 3 cuts a 12-view panorama into 4 slices
/// (balanced over 1, 2 or 4 threads) of 591 token rows per matrix product, as fast per
/// thread as one forward over the whole batch (BENCHMARKS.md; with the reference forward,
/// slices of 2 were 25 % slower).
pub const FORWARD_SLICE: usize = 3;

/// L2-normalises the rows of a (B, C) tensor.
pub fn l2_normalise(x: &Tensor) -> Result<Tensor> {
    let norm = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?;
    Ok(x.broadcast_div(&norm)?)
}

/// A short fingerprint of a config, for manifests.
pub fn config_id(c: &ClipConfig) -> String {
    hex::encode(&Sha256::digest(serde_json::to_string(c).unwrap_or_default().as_bytes())[..8])
}
