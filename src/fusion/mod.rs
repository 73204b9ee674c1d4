//! The Separate-Then-United fusion networks of UnitedVLN (Eq. 12–14, §3.3) on candle, every
//! op with a backward: from a future view's splatted image tokens, splatted feature map and
//! NeRF view embedding to a view representation, and from a node's views to its future node.
//!
//! Per view v (a batch of V views; W = `width`, O = `output`):
//! - φg1(I_g): the `image_tokens` (V, T, image_hidden), CLIP's vision tower's last hidden
//!   state of the splatted image, class token first. The caller runs the frozen CLIP tower
//!   (Hugging Face weights, [`crate::encoder`]); none of its tensors is here.
//! - φg2(F_g): a small ViT over the splatted feature map `feature_maps` (V, D, S, S), channels
//!   first: patch embedding (a convolution with D input channels, kernel = stride = `patch`,
//!   with bias; S must be `feature_size`, a multiple of `patch`), a class token before the
//!   patch tokens (row-major patch order, as CLIP), learned position embeddings, `layers`
//!   pre-LN transformer layers (x += MHSA(LN(x)); x += fc2(quick_gelu(fc1(LN(x)))), `heads`
//!   heads, as CLIP), and a final LN: (V, (S/patch)² + 1, W).
//! - CA (Eq. 12): multi-head cross-attention (`attention_heads` heads), queries from φg1's
//!   tokens, q₀ = Linear(LN(φg1)) (image_hidden → W), keys and values from φg2's tokens;
//!   softmax(q Wq · (k Wk)ᵀ / √(W/heads)) · v Wv per head, heads concatenated, an output
//!   projection, and a residual onto q₀. f_g^rf = LN(CA's class-token row, row 0) → Linear
//!   (W → O).
//!   Only row 0 of CA's output is read, and CA mixes keys, not queries, so only φg1's class
//!   token reaches f_g^rf: the forward computes the query row of the class token alone (the
//!   same numbers as the full CA's row 0; `tests/fusion.rs` checks it against a reference
//!   that computes every row). The patch tokens of `image_tokens` get zero gradient.
//! - f_n (Eq. 13): the NeRF branch's view embedding `nerf` (V, nerf_embedding), from
//!   [`crate::render::volume::network::VolumeNet::embed_views`] → Linear (nerf_embedding → O).
//! - The view representation ([`FusionNet::views`], (V, O)): the paper "aggregates" f_g^rf
//!   and f_n without saying how; here the aggregation is their **sum**,
//!   `Linear(f_g^rf) + Linear(f_n)` ([`Branches::United`]). [`Branches::Image`] is the 3DGS
//!   term alone (F_g still enters through CA), [`Branches::Feature`] the NeRF term alone; a
//!   branch that is off needs no inputs and uses none of its weights.
//! - The future node ([`FusionNet::future_nodes`]): the mean over a node's views (12 in the
//!   paper; any count ≥ 1), then Linear (O → O): (N, V, O) → (N, O). Not normalised.
//!
//! LayerNorms are over the last dimension with ε = 1e-5 (CLIP's), built from differentiable
//! ops as in [`crate::render::volume::network`]; softmax is `candle_nn::ops::softmax` (the
//! composed one: `softmax_last_dim` has no backward); quick_gelu(x) = x·σ(1.702x). Works in
//! f32 and f64.
//!
//! # Tensors
//! A safetensors file holds exactly these (L = `layers`, i < L, G = feature_size / patch,
//! H = image_hidden, E = nerf_embedding, M = `mlp`; every Linear `X` is `X.weight` (out, in)
//! and `X.bias` (out), every LayerNorm `X` is `X.weight` and `X.bias`):
//! ```text
//! feature_encoder.patch.weight                (W, D, patch, patch)
//! feature_encoder.patch.bias                  (W)
//! feature_encoder.class_token                 (W)
//! feature_encoder.position_embedding          (G² + 1, W)
//! feature_encoder.layers.{i}.norm1.*          LayerNorm (W)
//! feature_encoder.layers.{i}.attn.{q,k,v,out}.*  Linear W → W
//! feature_encoder.layers.{i}.norm2.*          LayerNorm (W)
//! feature_encoder.layers.{i}.mlp.fc1.*        Linear W → M
//! feature_encoder.layers.{i}.mlp.fc2.*        Linear M → W
//! feature_encoder.norm.*                      LayerNorm (W)
//! cross_attention.query_norm.*                LayerNorm (H)
//! cross_attention.query_in.*                  Linear H → W
//! cross_attention.{q,k,v,out}.*               Linear W → W
//! image_norm.*                                LayerNorm (W)
//! image_out.*                                 Linear W → O
//! nerf_out.*                                  Linear E → O
//! future.*                                    Linear O → O
//! ```
//! [`FusionNet::tensor_shapes`] lists them with shapes, in the order [`FusionNet::random`]
//! draws them. [`FusionNet::save`] writes them in the network's dtype with the config and the
//! input sizes as JSON in the metadata ([`CONFIG_METADATA_KEY`], [`INPUTS_METADATA_KEY`]);
//! [`FusionNet::load`] refuses, naming the file, a missing tensor, one of another shape, one
//! the network does not have, and a file made with other settings (naming the first).
//!
//! `random(seed)`: ChaCha8 from the seed; Linear weights and biases and the patch
//! convolution U(±1/√fan_in) (PyTorch's default), LayerNorms 1 and 0, the class token and
//! the position embeddings N(0, 0.02²).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use candle_core::{DType, Device, Tensor, Var, D};
use serde::{Deserialize, Serialize};

use crate::layers::{layer_norm, linear, quick_gelu, seeded_tensors, shape_text, Init};

/// The safetensors metadata key holding the [`FusionConfig`] as JSON.
pub const CONFIG_METADATA_KEY: &str = "unitedvln.fusion_config";
/// The safetensors metadata key holding the [`FusionInputs`] as JSON.
pub const INPUTS_METADATA_KEY: &str = "unitedvln.fusion_inputs";

/// Sizes of the fusion networks (`[fuse.fusion]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionConfig {
    /// S: side of the splatted feature map F_g.
    pub feature_size: usize,
    /// Patch side of φg2's patch embedding (must divide `feature_size`).
    pub patch: usize,
    /// W: width of φg2 and of the cross-attention.
    pub width: usize,
    /// Transformer layers of φg2 (0: patch embedding, position embeddings and the final LN only).
    pub layers: usize,
    /// Self-attention heads of φg2 (must divide `width`).
    pub heads: usize,
    /// Width of φg2's feed-forward layers.
    pub mlp: usize,
    /// Heads of the cross-attention CA (must divide `width`).
    pub attention_heads: usize,
    /// O: width of the view representation and of the future node.
    pub output: usize,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            feature_size: 28,
            patch: 4,
            width: 256,
            layers: 2,
            heads: 4,
            mlp: 512,
            attention_heads: 4,
            output: 512,
        }
    }
}

impl FusionConfig {
    pub fn check(&self) -> Result<()> {
        crate::pipeline::config::at_least_one(
            "fuse.fusion",
            &[
                ("feature_size", self.feature_size),
                ("patch", self.patch),
                ("width", self.width),
                ("heads", self.heads),
                ("mlp", self.mlp),
                ("attention_heads", self.attention_heads),
                ("output", self.output),
            ],
        )?;
        if !self.feature_size.is_multiple_of(self.patch) {
            bail!(
                "fuse.fusion.feature_size {} is not a multiple of fuse.fusion.patch {}",
                self.feature_size,
                self.patch
            );
        }
        for (name, h) in [("heads", self.heads), ("attention_heads", self.attention_heads)] {
            if !self.width.is_multiple_of(h) {
                bail!("fuse.fusion.width {} is not a multiple of fuse.fusion.{name} {h}", self.width);
            }
        }
        Ok(())
    }

    /// Patches per side of F_g.
    pub fn grid(&self) -> usize {
        self.feature_size / self.patch
    }

    /// φg2's tokens: the class token and the patches.
    pub fn tokens(&self) -> usize {
        self.grid() * self.grid() + 1
    }
}

/// Which terms make the view representation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Branches {
    /// The 3DGS term f_g^rf alone (CA of the image tokens over φg2(F_g)).
    Image,
    /// The NeRF term alone (from f_n).
    Feature,
    /// Their sum.
    United,
}

impl Branches {
    /// The setting's word (`fuse.branches`).
    pub fn as_str(&self) -> &'static str {
        match self {
            Branches::Image => "image",
            Branches::Feature => "feature",
            Branches::United => "united",
        }
    }
}

/// The sizes the caller's other networks fix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionInputs {
    /// Width of CLIP's hidden tokens (768 for ViT-B/16).
    pub image_hidden: usize,
    /// D: channels of the splatted feature map F_g.
    pub feature_channels: usize,
    /// Width of the NeRF view embedding f_n.
    pub nerf_embedding: usize,
}

impl FusionInputs {
    pub fn check(&self) -> Result<()> {
        for (name, v) in [
            ("image_hidden", self.image_hidden),
            ("feature_channels", self.feature_channels),
            ("nerf_embedding", self.nerf_embedding),
        ] {
            if v == 0 {
                bail!("fusion network inputs: {name} must be at least 1");
            }
        }
        Ok(())
    }
}

fn specs(config: &FusionConfig, inputs: FusionInputs) -> Vec<(String, Vec<usize>, Init)> {
    let (w, o, p) = (config.width, config.output, config.patch);
    let d = inputs.feature_channels;
    let mut t: Vec<(String, Vec<usize>, Init)> = Vec::new();
    let linear = |t: &mut Vec<(String, Vec<usize>, Init)>, name: &str, out: usize, inp: usize| {
        t.push((format!("{name}.weight"), vec![out, inp], Init::Uniform(inp)));
        t.push((format!("{name}.bias"), vec![out], Init::Uniform(inp)));
    };
    let norm = |t: &mut Vec<(String, Vec<usize>, Init)>, name: &str, width: usize| {
        t.push((format!("{name}.weight"), vec![width], Init::Ones));
        t.push((format!("{name}.bias"), vec![width], Init::Zeros));
    };
    let fan_in = d * p * p;
    t.push(("feature_encoder.patch.weight".into(), vec![w, d, p, p], Init::Uniform(fan_in)));
    t.push(("feature_encoder.patch.bias".into(), vec![w], Init::Uniform(fan_in)));
    t.push(("feature_encoder.class_token".into(), vec![w], Init::Normal(0.02)));
    t.push(("feature_encoder.position_embedding".into(), vec![config.tokens(), w], Init::Normal(0.02)));
    for l in 0..config.layers {
        let pre = format!("feature_encoder.layers.{l}");
        norm(&mut t, &format!("{pre}.norm1"), w);
        for proj in ["q", "k", "v", "out"] {
            linear(&mut t, &format!("{pre}.attn.{proj}"), w, w);
        }
        norm(&mut t, &format!("{pre}.norm2"), w);
        linear(&mut t, &format!("{pre}.mlp.fc1"), config.mlp, w);
        linear(&mut t, &format!("{pre}.mlp.fc2"), w, config.mlp);
    }
    norm(&mut t, "feature_encoder.norm", w);
    norm(&mut t, "cross_attention.query_norm", inputs.image_hidden);
    linear(&mut t, "cross_attention.query_in", w, inputs.image_hidden);
    for proj in ["q", "k", "v", "out"] {
        linear(&mut t, &format!("cross_attention.{proj}"), w, w);
    }
    norm(&mut t, "image_norm", w);
    linear(&mut t, "image_out", o, w);
    linear(&mut t, "nerf_out", o, inputs.nerf_embedding);
    linear(&mut t, "future", o, o);
    t
}

fn check_dtype(dtype: DType) -> Result<()> {
    match dtype {
        DType::F32 | DType::F64 => Ok(()),
        other => bail!("the fusion network runs in f32 or f64, not {}", other.as_str()),
    }
}

/// "fuse.fusion.width: 8 in the file, 16 wanted" for the first setting that differs.
fn difference(prefix: &str, file: &serde_json::Value, wanted: &serde_json::Value) -> Option<String> {
    use serde_json::Value;
    match (file, wanted) {
        (Value::Object(x), Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter().find_map(|k| {
                let show = |o: Option<&Value>| o.map(|v| v.to_string()).unwrap_or_else(|| "absent".into());
                match (x.get(k), y.get(k)) {
                    (Some(a), Some(b)) if a == b => None,
                    (a, b) => Some(format!("{prefix}.{k}: {} in the file, {} wanted", show(a), show(b))),
                }
            })
        }
        _ if file == wanted => None,
        _ => Some(format!("{prefix}: {file} in the file, {wanted} wanted")),
    }
}

/// The fusion networks' weights: φg2, CA, the two output projections and the future-node
/// projection.
pub struct FusionNet {
    pub config: FusionConfig,
    pub inputs: FusionInputs,
    tensors: HashMap<String, Tensor>,
}

impl std::fmt::Debug for FusionNet {
    /// The settings and the dtype, not the weights.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FusionNet")
            .field("config", &self.config)
            .field("inputs", &self.inputs)
            .field("dtype", &self.dtype())
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

impl FusionNet {
    /// Every tensor with its shape: the names a safetensors file must hold (see the module doc).
    pub fn tensor_shapes(config: &FusionConfig, inputs: FusionInputs) -> Vec<(String, Vec<usize>)> {
        specs(config, inputs).into_iter().map(|(n, s, _)| (n, s)).collect()
    }

    /// Seeded random weights (deterministic: ChaCha8 from the seed, drawn in
    /// [`FusionNet::tensor_shapes`] order, in f64 then cast to `dtype`).
    pub fn random(config: &FusionConfig, inputs: FusionInputs, seed: u64, dtype: DType) -> Result<FusionNet> {
        config.check()?;
        inputs.check()?;
        check_dtype(dtype)?;
        let tensors = seeded_tensors(specs(config, inputs), seed, dtype)?;
        Ok(FusionNet { config: config.clone(), inputs, tensors })
    }

    /// From named tensors: every tensor of [`FusionNet::tensor_shapes`] must be there with its
    /// shape, and no other. `origin` names where they came from in errors.
    pub fn from_tensors(
        config: &FusionConfig,
        inputs: FusionInputs,
        mut given: HashMap<String, Tensor>,
        dtype: DType,
        origin: &str,
    ) -> Result<FusionNet> {
        Self::from_tensors_hinted(config, inputs, &mut given, dtype, origin, "")
    }

    fn from_tensors_hinted(
        config: &FusionConfig,
        inputs: FusionInputs,
        given: &mut HashMap<String, Tensor>,
        dtype: DType,
        origin: &str,
        hint: &str,
    ) -> Result<FusionNet> {
        config.check()?;
        inputs.check()?;
        check_dtype(dtype)?;
        let mut tensors = HashMap::new();
        for (name, shape) in Self::tensor_shapes(config, inputs) {
            let t = given.remove(&name).ok_or_else(|| {
                anyhow!(
                    "{origin}: missing tensor '{name}' (the fusion config wants shape {}){hint}",
                    shape_text(&shape)
                )
            })?;
            if t.dims() != shape.as_slice() {
                bail!(
                    "{origin}: tensor '{name}' has shape {}, the fusion config wants {}{hint}",
                    shape_text(t.dims()),
                    shape_text(&shape)
                );
            }
            tensors.insert(name, t.to_dtype(dtype)?);
        }
        let mut extra: Vec<&String> = given.keys().collect();
        extra.sort();
        if let Some(name) = extra.first() {
            bail!("{origin}: tensor '{name}' is not part of the configured fusion network{hint}");
        }
        Ok(FusionNet { config: config.clone(), inputs, tensors })
    }

    /// A safetensors file written by [`FusionNet::save`] for this config and these inputs.
    pub fn load(path: &Path, config: &FusionConfig, inputs: FusionInputs, dtype: DType) -> Result<FusionNet> {
        config.check()?;
        inputs.check()?;
        let origin = path.display().to_string();
        let bytes = std::fs::read(path).with_context(|| format!("reading {origin}"))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| anyhow!("{origin}: not a readable safetensors file: {e}"))?;
        let recorded = |key: &str| -> Result<serde_json::Value> {
            let json = meta.metadata().as_ref().and_then(|m| m.get(key)).ok_or_else(|| {
                anyhow!("{origin}: no '{key}' in its metadata, so not a fusion network saved by this tool")
            })?;
            serde_json::from_str(json).map_err(|e| anyhow!("{origin}: the '{key}' in its metadata does not parse: {e}"))
        };
        let file_config = recorded(CONFIG_METADATA_KEY)?;
        let file_inputs = recorded(INPUTS_METADATA_KEY)?;
        let (want_config, want_inputs) = (serde_json::to_value(config)?, serde_json::to_value(inputs)?);
        let differs = difference("fuse.fusion", &file_config, &want_config)
            .or_else(|| difference("fusion inputs", &file_inputs, &want_inputs));
        let hint =
            differs.as_ref().map(|d| format!("; the file was made with other settings ({d})")).unwrap_or_default();
        let mut given = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| anyhow!("{origin}: not a readable safetensors file: {e}"))?;
        let net = Self::from_tensors_hinted(config, inputs, &mut given, dtype, &origin, &hint)?;
        if let Some(d) = differs {
            bail!("{origin}: the tensors fit, but the file was made with other settings: {d}");
        }
        Ok(net)
    }

    /// Writes the tensors in the network's dtype, with the config and the input sizes in the
    /// metadata, atomically (a temporary file, then a rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let meta = HashMap::from([
            (CONFIG_METADATA_KEY.to_string(), serde_json::to_string(&self.config)?),
            (INPUTS_METADATA_KEY.to_string(), serde_json::to_string(&self.inputs)?),
        ]);
        let named: Vec<(String, &Tensor)> = Self::tensor_shapes(&self.config, self.inputs)
            .into_iter()
            .map(|(n, _)| (n.clone(), self.tensor(&n)))
            .collect();
        let bytes = safetensors::serialize(named, Some(meta)).map_err(|e| anyhow!("saving {}: {e}", path.display()))?;
        crate::dataset::io::write_atomic(path, &bytes)
    }

    /// A copy whose tensors are trainable variables, and the variables by name (in
    /// [`FusionNet::tensor_shapes`] order).
    pub fn trainable(&self) -> Result<(FusionNet, Vec<(String, Var)>)> {
        let mut tensors = HashMap::new();
        let mut vars = Vec::new();
        for (name, _) in Self::tensor_shapes(&self.config, self.inputs) {
            let v = Var::from_tensor(self.tensor(&name))?;
            tensors.insert(name.clone(), v.as_tensor().clone());
            vars.push((name, v));
        }
        Ok((FusionNet { config: self.config.clone(), inputs: self.inputs, tensors }, vars))
    }

    /// Every tensor by name.
    pub fn tensors(&self) -> &HashMap<String, Tensor> {
        &self.tensors
    }

    /// One tensor by name; panics on a name that is not in [`FusionNet::tensor_shapes`].
    pub fn tensor(&self, name: &str) -> &Tensor {
        self.tensors.get(name).unwrap_or_else(|| panic!("internal: no fusion tensor {name}"))
    }

    pub fn dtype(&self) -> DType {
        self.tensor("future.bias").dtype()
    }

    /// The view representations (V, output) of V views; see the module doc. The inputs a
    /// branch that is on needs must be given ((V, T, image_hidden) `image_tokens` and
    /// (V, D, S, S) `feature_maps` for the 3DGS term, (V, nerf_embedding) `nerf` for the NeRF
    /// term), in the network's dtype; those of a branch that is off are not read.
    pub fn views(
        &self,
        image_tokens: Option<&Tensor>,
        feature_maps: Option<&Tensor>,
        nerf: Option<&Tensor>,
        branches: Branches,
    ) -> Result<Tensor> {
        let needed = |t: Option<&Tensor>, name: &str| -> Result<Tensor> {
            t.cloned()
                .ok_or_else(|| anyhow!("fusion views: branches = {} needs {name}, none was given", branches.as_str()))
        };
        let image = |views: Option<usize>| -> Result<Tensor> {
            let tokens = needed(image_tokens, "image_tokens")?;
            let maps = needed(feature_maps, "feature_maps")?;
            let hidden = ("image_hidden", Some(self.inputs.image_hidden));
            let v = self.check_input("image_tokens", &tokens, &[("V", views), ("T", None), hidden])?;
            let (channels, s) = (Some(self.inputs.feature_channels), Some(self.config.feature_size));
            let want = [("V", Some(v)), ("D", channels), ("feature_size", s), ("feature_size", s)];
            self.check_input("feature_maps", &maps, &want)?;
            self.image_term(&tokens, &maps)
        };
        match branches {
            Branches::Image => image(None),
            Branches::Feature => self.nerf_term(&needed(nerf, "nerf")?, None),
            Branches::United => {
                let f = self.nerf_term(&needed(nerf, "nerf")?, None)?;
                Ok((image(Some(f.dim(0)?))? + f)?)
            }
        }
    }

    /// The future nodes (N, output) of N nodes from their views' representations
    /// (N, V, output), V ≥ 1: the mean over views, then the `future` projection. Not normalised.
    pub fn future_nodes(&self, views: &Tensor) -> Result<Tensor> {
        self.check_input(
            "future_nodes views",
            views,
            &[("N", None), ("V", None), ("output", Some(self.config.output))],
        )?;
        self.linear(&views.mean(1)?, "future")
    }

    /// Checks the rank, the sizes (`(label, Some(size))` fixed, `(label, None)` any size ≥ 1;
    /// every size must be ≥ 1) and the dtype of an input; returns its first size.
    fn check_input(&self, name: &str, t: &Tensor, want: &[(&str, Option<usize>)]) -> Result<usize> {
        let dims = t.dims();
        let fits = |(d, (_, w)): (&usize, &(&str, Option<usize>))| *d > 0 && w.is_none_or(|w| w == *d);
        if dims.len() != want.len() || !dims.iter().zip(want).all(fits) {
            let wanted: Vec<String> = want
                .iter()
                .map(|(label, w)| w.map(|w| format!("{label} = {w}")).unwrap_or_else(|| format!("{label} ≥ 1")))
                .collect();
            bail!("fusion: {name} has shape {}, wanted ({})", shape_text(dims), wanted.join(", "));
        }
        if t.dtype() != self.dtype() {
            bail!("fusion: {name} is {}, the network is {}", t.dtype().as_str(), self.dtype().as_str());
        }
        Ok(dims[0])
    }

    /// Linear (out, in) weight and (out) bias on the last dimension of any (…, in) tensor.
    fn linear(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        Ok(linear(x, self.tensor(&format!("{name}.weight")), self.tensor(&format!("{name}.bias")))?)
    }

    /// LayerNorm over the last dimension (ε 1e-5) from differentiable ops.
    fn layer_norm(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        Ok(layer_norm(x, self.tensor(&format!("{name}.weight")), self.tensor(&format!("{name}.bias")))?)
    }

    /// Multi-head attention of `queries` (V, Nq, W) over `keys_values` (V, Nk, W) with the
    /// `{prefix}.{q,k,v,out}` projections: (V, Nq, W).
    fn attention(&self, queries: &Tensor, keys_values: &Tensor, prefix: &str, heads: usize) -> Result<Tensor> {
        let (views, nq, w) = queries.dims3()?;
        let nk = keys_values.dim(1)?;
        let dh = w / heads;
        let split = |x: Tensor, n: usize| -> Result<Tensor> {
            Ok(x.reshape((views, n, heads, dh))?.transpose(1, 2)?.contiguous()?)
        };
        let q = split(self.linear(queries, &format!("{prefix}.q"))?, nq)?;
        let k = split(self.linear(keys_values, &format!("{prefix}.k"))?, nk)?;
        let v = split(self.linear(keys_values, &format!("{prefix}.v"))?, nk)?;
        let scores = (q.matmul(&k.t()?.contiguous()?)? / (dh as f64).sqrt())?;
        let weights = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let mixed = weights.matmul(&v)?.transpose(1, 2)?.contiguous()?.reshape((views, nq, w))?;
        self.linear(&mixed, &format!("{prefix}.out"))
    }

    /// φg2: (V, D, S, S) feature maps → (V, G² + 1, W) tokens, class token first.
    fn encode_features(&self, maps: &Tensor) -> Result<Tensor> {
        let cfg = &self.config;
        let (views, d, _, _) = maps.dims4()?;
        let (p, g, w) = (cfg.patch, cfg.grid(), cfg.width);
        // The convolution with kernel = stride = patch is a product over each patch's
        // (D, p, p) values; patches row-major, as the convolution's output flattened.
        let patches = maps.reshape((views, d, g, p, g, p))?.permute((0, 2, 4, 1, 3, 5))?.contiguous()?.reshape((
            views,
            g * g,
            d * p * p,
        ))?;
        let kernel = self.tensor("feature_encoder.patch.weight").reshape((w, d * p * p))?;
        let patches =
            patches.broadcast_matmul(&kernel.t()?)?.broadcast_add(self.tensor("feature_encoder.patch.bias"))?;
        let class = self.tensor("feature_encoder.class_token").reshape((1, 1, w))?.broadcast_as((views, 1, w))?;
        let mut x = Tensor::cat(&[&class.contiguous()?, &patches], 1)?
            .broadcast_add(&self.tensor("feature_encoder.position_embedding").unsqueeze(0)?)?;
        for l in 0..cfg.layers {
            let pre = format!("feature_encoder.layers.{l}");
            let y = self.layer_norm(&x, &format!("{pre}.norm1"))?;
            x = (&x + self.attention(&y, &y, &format!("{pre}.attn"), cfg.heads)?)?;
            let y = self.layer_norm(&x, &format!("{pre}.norm2"))?;
            let y = quick_gelu(&self.linear(&y, &format!("{pre}.mlp.fc1"))?)?;
            x = (&x + self.linear(&y, &format!("{pre}.mlp.fc2"))?)?;
        }
        self.layer_norm(&x, "feature_encoder.norm")
    }

    /// The 3DGS term: Linear(LN(CA(φg1, φg2, φg2)[row 0])), (V, O). Only the class token's
    /// query row is computed: the other rows of CA do not reach row 0.
    fn image_term(&self, image_tokens: &Tensor, maps: &Tensor) -> Result<Tensor> {
        let keys_values = self.encode_features(maps)?;
        let class = image_tokens.narrow(1, 0, 1)?;
        let queries =
            self.linear(&self.layer_norm(&class, "cross_attention.query_norm")?, "cross_attention.query_in")?;
        let attended =
            (&queries + self.attention(&queries, &keys_values, "cross_attention", self.config.attention_heads)?)?;
        let f_rf = attended.squeeze(1)?;
        self.linear(&self.layer_norm(&f_rf, "image_norm")?, "image_out")
    }

    /// The NeRF term Linear(f_n), (V, O); `views` the count the other term has, if any.
    fn nerf_term(&self, nerf: &Tensor, views: Option<usize>) -> Result<Tensor> {
        self.check_input("nerf", nerf, &[("V", views), ("nerf_embedding", Some(self.inputs.nerf_embedding))])?;
        self.linear(nerf, "nerf_out")
    }
}
