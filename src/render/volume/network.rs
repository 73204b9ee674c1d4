//! The networks of the NeRF branch (φ1, φ2, φ3 of Eq. 8–11 and the view encoder φf of
//! Eq. 13) on candle, every op with a backward, and volume compositing.
//!
//! With N_f the feature width of M, C the rendered feature width:
//! - φ1(f_k, g_k) = W_f·f_k + W_p·g_k + b_1 ∈ R^C, g_k = [Δx, Δy, Δz, sin, cos, s] the
//!   neighbour's geometric code ([`super::sampling`]). HNR adds a Linear(6→D)+LayerNorm
//!   embedding of the same code to the feature; φ1 is that without the LayerNorm and with a
//!   projection of the feature to C, so it is affine and Eq. 9's weighted sum moves inside
//!   it: f′ = W_f·(Σ c_k f_k) + W_p·(Σ c_k g_k) + b_1·Σ c_k, computed as a sparse product
//!   of the per-point projections W_f·f (each point of M projected once, not once per
//!   neighbour).
//! - φ2(f′, v): an MLP on [f′, v] (v the ray's unit world direction), ReLU hidden layers,
//!   a linear output r ∈ R^C. Compositing is linear, so the rendered feature
//!   Σ_j w_j r_j = W_out·(Σ_j w_j a_j) + b_out·Σ_j w_j is taken on the last hidden layer
//!   a_j: the same numbers, with the widest product done once per ray, not per sample.
//! - φ3: per neighbour, σ_k = softplus(u·ReLU(W_3·f_{q,h,k} + b_3) + c), and Eq. 11
//!   σ = Σ_k γ_k·(w_k/Σw)·σ_k with γ_k = s_k, so density uses Eq. 9's weights c_k
//!   (γ is undefined in the paper; the scale is the one per-point size M carries, and a
//!   sample with no neighbour gets σ = 0 exactly). W_3·f_{q,h,k} = (W_3W_f)f_k + (W_3W_p)g_k
//!   + W_3b_1 is again taken from per-point projections.
//! - α_j = 1 − exp(−σ_jδ_j), T_j = exp(−Σ_{i<j} σ_iδ_i), w_j = T_jα_j (front to back).
//! - φf: a pre-LayerNorm transformer encoder over the side² ray tokens of a view and a
//!   class token, with learned position embeddings; the class token's final LayerNorm, then
//!   a linear head, is the NeRF view embedding f_n.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use candle_core::{DType, Device, Tensor, Var, D};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::rays::RayGrid;
use super::sampling::Samples;
use super::sparse::SparseRows;
use crate::dataset::feature_cloud::FeatureCloud;
use crate::layers::{layer_norm, linear, seeded_tensors, shape_text, Init};

/// Sizes of the networks (`[fuse.volume.network]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VolumeNetConfig {
    /// Width of M's features (768: CLIP ViT-B/16 hidden tokens; 512 when projected).
    pub feature: usize,
    /// C: width of φ1's output, of the radiance r, of the rendered feature map and of φf.
    pub width: usize,
    /// Width of φ2's hidden layers.
    pub radiance_hidden: usize,
    /// Number of φ2's hidden layers (at least 1).
    pub radiance_layers: usize,
    /// Width of φ3's hidden layer.
    pub density_hidden: usize,
    /// Transformer layers of φf.
    pub view_layers: usize,
    /// Attention heads of φf (must divide `width`).
    pub view_heads: usize,
    /// Width of φf's feed-forward layers.
    pub view_mlp: usize,
    /// Width of the view embedding f_n (512: CLIP ViT-B/16's image embedding, the target).
    pub embedding: usize,
}

impl Default for VolumeNetConfig {
    fn default() -> Self {
        VolumeNetConfig {
            feature: 768,
            width: 128,
            radiance_hidden: 64,
            radiance_layers: 2,
            density_hidden: 16,
            view_layers: 2,
            view_heads: 4,
            view_mlp: 256,
            embedding: 512,
        }
    }
}

impl VolumeNetConfig {
    pub fn check(&self) -> Result<()> {
        crate::pipeline::config::at_least_one(
            "fuse.volume.network",
            &[
                ("feature", self.feature),
                ("width", self.width),
                ("radiance_hidden", self.radiance_hidden),
                ("radiance_layers", self.radiance_layers),
                ("density_hidden", self.density_hidden),
                ("view_heads", self.view_heads),
                ("view_mlp", self.view_mlp),
                ("embedding", self.embedding),
            ],
        )?;
        if self.width % self.view_heads != 0 {
            bail!("fuse.volume.network: width {} is not a multiple of view_heads {}", self.width, self.view_heads);
        }
        Ok(())
    }

    /// Every tensor of the networks with its shape, for a ray grid of `side × side`: these
    /// are the names a safetensors file must hold.
    pub fn tensor_shapes(&self, side: u32) -> Vec<(String, Vec<usize>)> {
        self.tensors(side).into_iter().map(|(n, s, _)| (n, s)).collect()
    }

    fn tensors(&self, side: u32) -> Vec<(String, Vec<usize>, Init)> {
        let (c, h, h3) = (self.width, self.radiance_hidden, self.density_hidden);
        let tokens = (side * side) as usize + 1;
        let mut t: Vec<(String, Vec<usize>, Init)> = Vec::new();
        let linear = |t: &mut Vec<(String, Vec<usize>, Init)>, name: &str, out: usize, inp: usize| {
            t.push((format!("{name}.weight"), vec![out, inp], Init::Uniform(inp)));
            t.push((format!("{name}.bias"), vec![out], Init::Uniform(inp)));
        };
        t.push(("phi1.feature.weight".into(), vec![c, self.feature], Init::Uniform(self.feature)));
        t.push(("phi1.position.weight".into(), vec![c, 6], Init::Uniform(6)));
        t.push(("phi1.bias".into(), vec![c], Init::Uniform(self.feature)));
        for l in 0..self.radiance_layers {
            let inp = if l == 0 { c + 3 } else { h };
            linear(&mut t, &format!("phi2.layers.{l}"), h, inp);
        }
        linear(&mut t, "phi2.out", c, h);
        linear(&mut t, "phi3.hidden", h3, c);
        linear(&mut t, "phi3.out", 1, h3);
        t.push(("phi_f.class_token".into(), vec![c], Init::Normal(0.02)));
        t.push(("phi_f.position_embedding".into(), vec![tokens, c], Init::Normal(0.02)));
        for l in 0..self.view_layers {
            let p = format!("phi_f.layers.{l}");
            for norm in ["norm1", "norm2"] {
                t.push((format!("{p}.{norm}.weight"), vec![c], Init::Ones));
                t.push((format!("{p}.{norm}.bias"), vec![c], Init::Zeros));
            }
            linear(&mut t, &format!("{p}.attention.qkv"), 3 * c, c);
            linear(&mut t, &format!("{p}.attention.out"), c, c);
            linear(&mut t, &format!("{p}.mlp.fc1"), self.view_mlp, c);
            linear(&mut t, &format!("{p}.mlp.fc2"), c, self.view_mlp);
        }
        t.push(("phi_f.norm.weight".into(), vec![c], Init::Ones));
        t.push(("phi_f.norm.bias".into(), vec![c], Init::Zeros));
        linear(&mut t, "phi_f.head", self.embedding, c);
        t
    }
}

/// The rays as rendered: tensors, so a loss on them backpropagates to the weights.
pub struct RenderedRays {
    /// (rays × C): the feature map F_f, ray order of the [`RayGrid`].
    pub features: Tensor,
    /// (rays × 1): Σ_j w_j, how much of the ray the feature cloud covers.
    pub opacity: Tensor,
    /// (rays × slots): w_j of every slot (0 where no sample was rendered).
    pub weights: Tensor,
}

/// The weights of the NeRF branch.
pub struct VolumeNet {
    pub config: VolumeNetConfig,
    pub side: u32,
    tensors: HashMap<String, Tensor>,
    /// The tensors are variables (built by [`VolumeNet::trainable`]): render through
    /// candle's ops so a loss backpropagates.
    trainable: bool,
}

/// How [`VolumeNet::render_rays`] evaluates φ1–φ3 and compositing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RenderPath {
    /// Fused loops over samples and neighbours in f32 (inference: f32 weights that are not
    /// variables). The same equations in the same factorised form, without the
    /// (neighbours × width) intermediates; φ2's later layers stay one product each.
    Fused,
    /// candle ops end to end, each with a backward (training, and f64).
    Autograd,
}

impl VolumeNet {
    /// Seeded random weights (deterministic: ChaCha8 from the seed, in the order of
    /// [`VolumeNetConfig::tensor_shapes`]). For smoke runs and tests: the features mean nothing.
    pub fn random(config: &VolumeNetConfig, side: u32, seed: u64, dtype: DType) -> Result<VolumeNet> {
        config.check()?;
        let tensors = seeded_tensors(config.tensors(side), seed, dtype)?;
        Ok(VolumeNet { config: config.clone(), side, tensors, trainable: false })
    }

    /// From named tensors; every tensor of [`VolumeNetConfig::tensor_shapes`] must be there
    /// with its shape (extra tensors are ignored).
    pub fn from_tensors(
        config: &VolumeNetConfig,
        side: u32,
        mut given: HashMap<String, Tensor>,
        dtype: DType,
        origin: &str,
    ) -> Result<VolumeNet> {
        config.check()?;
        let mut tensors = HashMap::new();
        for (name, shape) in config.tensor_shapes(side) {
            let t = given.remove(&name).ok_or_else(|| {
                anyhow!(
                    "{origin}: missing tensor '{name}' (shape {}); the sizes come from [fuse.volume]",
                    shape_text(&shape)
                )
            })?;
            if t.dims() != shape.as_slice() {
                bail!(
                    "{origin}: tensor '{name}' has shape {}, the configured network wants {}",
                    shape_text(t.dims()),
                    shape_text(&shape)
                );
            }
            tensors.insert(name, t.to_dtype(dtype)?);
        }
        Ok(VolumeNet { config: config.clone(), side, tensors, trainable: false })
    }

    /// A safetensors file with the names of [`VolumeNetConfig::tensor_shapes`].
    pub fn load(path: &Path, config: &VolumeNetConfig, side: u32, dtype: DType) -> Result<VolumeNet> {
        let given = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| anyhow!("{}: not a readable safetensors file: {e}", path.display()))?;
        Self::from_tensors(config, side, given, dtype, &path.display().to_string())
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        candle_core::safetensors::save(&self.tensors, path).with_context(|| format!("writing {}", path.display()))
    }

    /// A copy whose tensors are trainable variables, and the variables by name.
    pub fn trainable(&self) -> Result<(VolumeNet, Vec<(String, Var)>)> {
        let mut tensors = HashMap::new();
        let mut vars = Vec::new();
        for (name, _) in self.config.tensor_shapes(self.side) {
            let v = Var::from_tensor(&self.tensors[&name])?;
            tensors.insert(name.clone(), v.as_tensor().clone());
            vars.push((name, v));
        }
        Ok((VolumeNet { config: self.config.clone(), side: self.side, tensors, trainable: true }, vars))
    }

    /// Every tensor by name.
    pub fn tensors(&self) -> &HashMap<String, Tensor> {
        &self.tensors
    }

    pub fn tensor(&self, name: &str) -> &Tensor {
        self.tensors.get(name).unwrap_or_else(|| panic!("internal: no volume tensor {name}"))
    }

    pub fn dtype(&self) -> DType {
        self.tensor("phi1.bias").dtype()
    }

    fn linear(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        Ok(linear(x, self.tensor(&format!("{name}.weight")), self.tensor(&format!("{name}.bias")))?)
    }

    fn data(&self, values: Vec<f64>, shape: (usize, usize)) -> Result<Tensor> {
        Ok(Tensor::from_vec(values, shape, &Device::Cpu)?.to_dtype(self.dtype())?)
    }

    /// The path [`VolumeNet::render_rays`] takes: fused for f32 weights that are not
    /// variables, autograd otherwise.
    pub fn default_path(&self) -> RenderPath {
        if !self.trainable && self.dtype() == DType::F32 {
            RenderPath::Fused
        } else {
            RenderPath::Autograd
        }
    }

    /// Eq. 8–11 and compositing for every sample of every ray of every view in one pass.
    pub fn render_rays(&self, cloud: &FeatureCloud, samples: &Samples, rays: &RayGrid) -> Result<RenderedRays> {
        self.render_rays_with(cloud, samples, rays, self.default_path())
    }

    pub fn render_rays_with(
        &self,
        cloud: &FeatureCloud,
        samples: &Samples,
        rays: &RayGrid,
        path: RenderPath,
    ) -> Result<RenderedRays> {
        if cloud.width != self.config.feature {
            bail!(
                "the feature cloud's features are {} wide, fuse.volume.network.feature is {}",
                cloud.width,
                self.config.feature
            );
        }
        match path {
            RenderPath::Fused => {
                if self.dtype() != DType::F32 {
                    bail!("the fused volume renderer runs f32 weights only");
                }
                self.render_fused(cloud, samples, rays)
            }
            RenderPath::Autograd => self.render_autograd(cloud, samples, rays),
        }
    }

    /// Points of M that some sample aggregates (each once), their features as a
    /// (U × feature) tensor, and each neighbour's row in it.
    fn used_points(&self, cloud: &FeatureCloud, samples: &Samples) -> Result<(Tensor, Vec<u32>)> {
        let mut compact = vec![u32::MAX; cloud.len()];
        let mut used: Vec<u32> = Vec::new();
        for &i in &samples.point {
            if compact[i as usize] == u32::MAX {
                compact[i as usize] = used.len() as u32;
                used.push(i);
            }
        }
        let mut feats = Vec::with_capacity(used.len() * cloud.width);
        for &i in &used {
            feats.extend_from_slice(cloud.feature(i as usize));
        }
        let feats = Tensor::from_vec(feats, (used.len(), cloud.width), &Device::Cpu)?.to_dtype(self.dtype())?;
        Ok((feats, samples.point.iter().map(|&i| compact[i as usize]).collect()))
    }

    fn values(&self, name: &str) -> Result<Vec<f32>> {
        Ok(self.tensor(name).flatten_all()?.to_vec1()?)
    }

    /// The fused inference path. Per sample: φ2's first layer from per-point projections
    /// (W2a·W_f·f of each point, once) summed with Eq. 9's weights, and σ from φ3 per
    /// neighbour; then φ2's later layers as products over all samples; then compositing per
    /// ray and the output layer per ray.
    fn render_fused(&self, cloud: &FeatureCloud, samples: &Samples, rays: &RayGrid) -> Result<RenderedRays> {
        let cfg = &self.config;
        let (c, h2, h3) = (cfg.width, cfg.radiance_hidden, cfg.density_hidden);
        let s_count = samples.len();
        let (feats, rows) = self.used_points(cloud, samples)?;
        let w_f = self.tensor("phi1.feature.weight");
        let w_p = self.tensor("phi1.position.weight");
        let b_1 = self.tensor("phi1.bias").unsqueeze(1)?;
        let first = self.tensor("phi2.layers.0.weight");
        let w2a = first.narrow(1, 0, c)?;
        let w_3 = self.tensor("phi3.hidden.weight");
        // Per point: [W2a·W_f·f, W_3·W_f·f] (U × (h2 + h3)).
        let combined = Tensor::cat(&[&w2a.matmul(w_f)?, &w_3.matmul(w_f)?], 0)?;
        let width = h2 + h3;
        let per_point: Vec<f32> = feats.matmul(&combined.t()?)?.flatten_all()?.to_vec1()?;
        let flat = |t: Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_vec1()?) };
        let geo2 = flat(w2a.matmul(w_p)?)?; // (h2 × 6)
        let geo3 = flat(w_3.matmul(w_p)?)?; // (h3 × 6)
        let const2 = flat(w2a.matmul(&b_1)?)?; // (h2): W2a·b_1, times Σc
        let const3: Vec<f32> =
            flat(w_3.matmul(&b_1)?)?.iter().zip(self.values("phi3.hidden.bias")?).map(|(a, b)| a + b).collect();
        let w2v = flat(first.narrow(1, c, 3)?.contiguous()?)?; // (h2 × 3)
        let b2 = self.values("phi2.layers.0.bias")?;
        let u3 = self.values("phi3.out.weight")?;
        let b3o = self.values("phi3.out.bias")?[0];

        let mut hidden = vec![0f32; s_count * h2];
        let mut sigma = vec![0f32; s_count];
        // (6 × h3), so the per-neighbour product runs along h3 (vectorised).
        let geo3t: Vec<f32> = (0..6).flat_map(|a| (0..h3).map(move |k| (a, k))).map(|(a, k)| geo3[k * 6 + a]).collect();
        hidden.par_chunks_mut(h2).zip(sigma.par_iter_mut()).enumerate().with_min_len(256).for_each_init(
            || vec![0f32; h3],
            |pre, (s, (h, sig))| {
                let mut gs = [0f32; 6];
                let mut cs = 0f32;
                let mut density = 0f32;
                for e in samples.neighbours(s) {
                    let w = samples.weight[e] as f32;
                    let g = &samples.geometry[e];
                    let row = &per_point[rows[e] as usize * width..][..width];
                    for (a, &x) in h.iter_mut().zip(&row[..h2]) {
                        *a += w * x;
                    }
                    for a in 0..6 {
                        gs[a] += w * g[a];
                    }
                    cs += w;
                    for ((p, &x), &k) in pre.iter_mut().zip(&row[h2..]).zip(&const3) {
                        *p = x + k;
                    }
                    for a in 0..6 {
                        let ga = g[a];
                        for (p, &m) in pre.iter_mut().zip(&geo3t[a * h3..(a + 1) * h3]) {
                            *p += ga * m;
                        }
                    }
                    let o = b3o + relu_dot(pre, &u3);
                    density += w * (o.max(0.0) + (-o.abs()).exp().ln_1p());
                }
                *sig = density;
                let v = rays.unit[samples.ray_of(s)];
                for k in 0..h2 {
                    let gk = &geo2[k * 6..k * 6 + 6];
                    let mut x = h[k] + cs * const2[k] + b2[k];
                    for a in 0..6 {
                        x += gk[a] * gs[a];
                    }
                    for a in 0..3 {
                        x += w2v[k * 3 + a] * v[a] as f32;
                    }
                    h[k] = x.max(0.0);
                }
            },
        );
        // φ2's later layers: one product over all samples each, bias and ReLU in place (a
        // broadcast add and a ReLU as candle ops would be two more passes over S × h2).
        let mut hidden = hidden;
        for l in 1..cfg.radiance_layers {
            let w = self.tensor(&format!("phi2.layers.{l}.weight"));
            let b = self.values(&format!("phi2.layers.{l}.bias"))?;
            let x = Tensor::from_vec(hidden, (s_count, h2), &Device::Cpu)?;
            hidden = x.matmul(&w.t()?)?.flatten_all()?.to_vec1()?;
            hidden.par_chunks_mut(h2).with_min_len(1024).for_each(|row| {
                for (a, &bias) in row.iter_mut().zip(&b) {
                    *a = (*a + bias).max(0.0);
                }
            });
        }
        let h_last = cfg.radiance_hidden;

        // Front-to-back compositing per ray; samples are stored ray by ray, in depth order.
        let (rays_n, slots) = (samples.rays, samples.slots);
        let mut starts = vec![0usize; rays_n + 1];
        for s in 0..s_count {
            starts[samples.ray_of(s) + 1] += 1;
        }
        for r in 0..rays_n {
            starts[r + 1] += starts[r];
        }
        let mut composited = vec![0f32; rays_n * h_last];
        let mut opacity = vec![0f32; rays_n];
        let mut weights = vec![0f32; rays_n * slots];
        composited
            .par_chunks_mut(h_last)
            .zip(opacity.par_iter_mut())
            .zip(weights.par_chunks_mut(slots))
            .enumerate()
            .for_each(|(r, ((f, acc), wr))| {
                let mut before = 0f64;
                for s in starts[r]..starts[r + 1] {
                    let optical = sigma[s] as f64 * samples.delta[s];
                    let w = ((-before).exp() * (1.0 - (-optical).exp())) as f32;
                    before += optical;
                    wr[samples.slot[s] as usize - r * slots] = w;
                    *acc += w;
                    for (a, &x) in f.iter_mut().zip(&hidden[s * h_last..(s + 1) * h_last]) {
                        *a += w * x;
                    }
                }
            });
        let composited = Tensor::from_vec(composited, (rays_n, h_last), &Device::Cpu)?;
        let opacity = Tensor::from_vec(opacity, (rays_n, 1), &Device::Cpu)?;
        let w_out = self.tensor("phi2.out.weight");
        let b_out = self.tensor("phi2.out.bias");
        let features = composited.matmul(&w_out.t()?)?.add(&opacity.broadcast_mul(&b_out.unsqueeze(0)?)?)?;
        let weights = Tensor::from_vec(weights, (rays_n, slots), &Device::Cpu)?;
        Ok(RenderedRays { features, opacity, weights })
    }

    /// Every step a candle op with a backward: the training path.
    fn render_autograd(&self, cloud: &FeatureCloud, samples: &Samples, rays: &RayGrid) -> Result<RenderedRays> {
        let cfg = &self.config;
        let (s_count, nnz) = (samples.len(), samples.point.len());
        // Points of M that some sample aggregates, projected by W_f once each.
        let (feats, neighbour_points) = self.used_points(cloud, samples)?;
        let used_count = feats.dim(0)?;
        let w_f = self.tensor("phi1.feature.weight");
        let w_p = self.tensor("phi1.position.weight");
        let b_1 = self.tensor("phi1.bias");
        let projected = feats.matmul(&w_f.t()?)?; // (U × C)
        let aggregate =
            SparseRows::new(used_count, samples.offsets.clone(), neighbour_points.clone(), samples.weight.clone());

        // Eq. 9: f′ = W_f Σc f + W_p Σc g + b_1 Σc.
        let mut sum_geometry = vec![0f64; s_count * 6];
        let mut sum_weight = vec![0f64; s_count];
        for s in 0..s_count {
            for e in samples.neighbours(s) {
                let c = samples.weight[e];
                sum_weight[s] += c;
                for a in 0..6 {
                    sum_geometry[s * 6 + a] += c * samples.geometry[e][a] as f64;
                }
            }
        }
        let sum_geometry = self.data(sum_geometry, (s_count, 6))?;
        let sum_weight = self.data(sum_weight, (s_count, 1))?;
        let f_prime = (aggregate.apply(&projected)? + sum_geometry.matmul(&w_p.t()?)?)?
            .add(&sum_weight.broadcast_mul(&b_1.unsqueeze(0)?)?)?;

        // φ2's hidden layers on [f′, v].
        let mut view = Vec::with_capacity(s_count * 3);
        for s in 0..s_count {
            view.extend_from_slice(&rays.unit[samples.ray_of(s)]);
        }
        let mut hidden = Tensor::cat(&[&f_prime, &self.data(view, (s_count, 3))?], 1)?;
        for l in 0..cfg.radiance_layers {
            hidden = self.linear(&hidden, &format!("phi2.layers.{l}"))?.relu()?;
        }

        // φ3 per neighbour, from per-point projections (Eq. 11).
        let w_3 = self.tensor("phi3.hidden.weight");
        let b_3 = self.tensor("phi3.hidden.bias");
        let point_term = projected.matmul(&w_3.t()?)?; // (U × H3)
        let geometry_matrix = w_3.matmul(w_p)?; // (H3 × 6)
        let constant = (w_3.matmul(&b_1.unsqueeze(1)?)?.squeeze(1)? + b_3)?;
        let flat: Vec<f32> = samples.geometry.iter().flatten().copied().collect();
        let geometry = Tensor::from_vec(flat, (nnz, 6), &Device::Cpu)?.to_dtype(self.dtype())?;
        let gather = SparseRows::gather(used_count, neighbour_points, vec![1.0; nnz]);
        let pre = (gather.apply(&point_term)? + geometry.matmul(&geometry_matrix.t()?)?)?.broadcast_add(&constant)?;
        let logit = self.linear(&pre.relu()?, "phi3.out")?;
        let per_neighbour = softplus(&logit)?; // (NNZ × 1)
        let identity: Vec<u32> = (0..nnz as u32).collect();
        let sigma =
            SparseRows::new(nnz, samples.offsets.clone(), identity, samples.weight.clone()).apply(&per_neighbour)?;

        // Compositing over each ray's slots.
        let (rays_n, slots) = (samples.rays, samples.slots);
        let mut slot_offsets = vec![0u32; rays_n * slots + 1];
        for &slot in &samples.slot {
            slot_offsets[slot as usize + 1] += 1;
        }
        for i in 0..rays_n * slots {
            slot_offsets[i + 1] += slot_offsets[i];
        }
        let into_slots = SparseRows::new(s_count, slot_offsets, (0..s_count as u32).collect(), samples.delta.clone());
        let optical = into_slots.apply(&sigma)?.reshape((rays_n, slots))?; // σδ per slot
        let strict_upper =
            (Tensor::triu2(slots, self.dtype(), &Device::Cpu)? - Tensor::eye(slots, self.dtype(), &Device::Cpu)?)?;
        let before = optical.matmul(&strict_upper)?; // Σ_{i<j} σ_i δ_i
        let transmittance = before.neg()?.exp()?;
        let alpha = (1.0 - optical.neg()?.exp()?)?;
        let weights = (transmittance * alpha)?;
        let from_slots = SparseRows::gather(rays_n * slots, samples.slot.clone(), vec![1.0; s_count]);
        let sample_weight = from_slots.apply(&weights.reshape((rays_n * slots, 1))?)?; // (S × 1)
        let mut ray_offsets = vec![0u32; rays_n + 1];
        for s in 0..s_count {
            ray_offsets[samples.ray_of(s) + 1] += 1;
        }
        for r in 0..rays_n {
            ray_offsets[r + 1] += ray_offsets[r];
        }
        let per_ray = SparseRows::new(s_count, ray_offsets, (0..s_count as u32).collect(), vec![1.0; s_count]);
        let composited = per_ray.apply(&hidden.broadcast_mul(&sample_weight)?)?; // (R × H)
        let opacity = per_ray.apply(&sample_weight)?; // (R × 1)
        let w_out = self.tensor("phi2.out.weight");
        let b_out = self.tensor("phi2.out.bias");
        let features = composited.matmul(&w_out.t()?)?.add(&opacity.broadcast_mul(&b_out.unsqueeze(0)?)?)?;
        Ok(RenderedRays { features, opacity, weights })
    }

    /// φf: the view embedding f_n of each view from its (side² × C) rendered feature map;
    /// `features` is (views · side² × C) in ray order. Returns (views × embedding).
    pub fn embed_views(&self, features: &Tensor) -> Result<Tensor> {
        let cfg = &self.config;
        let c = cfg.width;
        let tokens = (self.side * self.side) as usize;
        let views = features.dim(0)? / tokens;
        if views * tokens != features.dim(0)? {
            bail!("internal: {} rays are not whole views of {tokens}", features.dim(0)?);
        }
        let grid = features.reshape((views, tokens, c))?;
        let class = self.tensor("phi_f.class_token").reshape((1, 1, c))?.broadcast_as((views, 1, c))?;
        let mut x = Tensor::cat(&[&class.contiguous()?, &grid], 1)?
            .broadcast_add(&self.tensor("phi_f.position_embedding").unsqueeze(0)?)?;
        let n = tokens + 1;
        let heads = cfg.view_heads;
        let dh = c / heads;
        for l in 0..cfg.view_layers {
            let p = format!("phi_f.layers.{l}");
            let y = self.layer_norm(&x, &format!("{p}.norm1"))?;
            let qkv = self.linear(&y, &format!("{p}.attention.qkv"))?; // (V, N, 3C)
            let split = |k: usize| -> Result<Tensor> {
                Ok(qkv.narrow(2, k * c, c)?.reshape((views, n, heads, dh))?.transpose(1, 2)?.contiguous()?)
            };
            let (q, k, v) = (split(0)?, split(1)?, split(2)?);
            let scores = (q.matmul(&k.t()?)? / (dh as f64).sqrt())?;
            let attention = candle_nn::ops::softmax(&scores, D::Minus1)?;
            let mixed = attention.matmul(&v)?.transpose(1, 2)?.contiguous()?.reshape((views, n, c))?;
            x = (x + self.linear(&mixed, &format!("{p}.attention.out"))?)?;
            let y = self.layer_norm(&x, &format!("{p}.norm2"))?;
            let y = self.linear(&self.linear(&y, &format!("{p}.mlp.fc1"))?.gelu_erf()?, &format!("{p}.mlp.fc2"))?;
            x = (x + y)?;
        }
        let x = self.layer_norm(&x, "phi_f.norm")?;
        let class_out = x.narrow(1, 0, 1)?.squeeze(1)?;
        self.linear(&class_out, "phi_f.head")
    }

    /// LayerNorm over the last dimension (eps 1e-5) from differentiable ops.
    fn layer_norm(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        Ok(layer_norm(x, self.tensor(&format!("{name}.weight")), self.tensor(&format!("{name}.bias")))?)
    }
}

/// Σ ReLU(p_i)·u_i in four interleaved partial sums: a sequential f32 sum cannot be
/// vectorised (its order is fixed), this one can, and its order is fixed too.
#[inline]
fn relu_dot(p: &[f32], u: &[f32]) -> f32 {
    let mut lanes = [0f32; 4];
    let (pc, uc) = (p.chunks_exact(4), u.chunks_exact(4));
    let tail: f32 = pc.remainder().iter().zip(uc.remainder()).map(|(p, u)| p.max(0.0) * u).sum();
    for (p, u) in pc.zip(uc) {
        for l in 0..4 {
            lanes[l] += p[l].max(0.0) * u[l];
        }
    }
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]) + tail
}

/// softplus(x) = max(x, 0) + log(1 + exp(−|x|)), stable for any x.
fn softplus(x: &Tensor) -> Result<Tensor> {
    Ok((x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?)
}
