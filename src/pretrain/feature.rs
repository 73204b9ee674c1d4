//! The feature loss L2^f of the pre-training objective (supp. "Pre-training Loss", Eq. 24 in
//! the seed's numbering: L = L1 + L2 + L_ssim + L2^f): the view representation of a target
//! view — the Separate-Then-United fusion of its splatted image I_g and feature map F_g and
//! of its NeRF embedding f_n, exactly as the `fuse` stage computes it for one view — against
//! the CLIP embedding of the view's ground truth (`clip_targets`).
//!
//! The paper's L2^f "constrains cosine similarity": here the view representation is
//! L2-normalised and L2^f = ‖v̂ − t‖² = 2 − 2·cos(v, t), t being the (normalised) CLIP target.
//!
//! Gradients reach the Gaussian model through I_g (the splat op, then CLIP's vision tower with
//! its weights frozen: candle-transformers' forward, which has a backward) and through F_g
//! (the feature Gaussians share the image Gaussians' geometry; their descriptors, read off
//! M_t, are constants), and train the fusion networks and the NeRF branch, whose weights are
//! written beside the model's (`fusion.safetensors`, `volume.safetensors`).
//! `branches` picks the ablation: `united`, `image` (the 3DGS branch only) or `feature` (the
//! NeRF branch only; the Gaussians then learn from the image loss alone).
//!
//! One difference from the `fuse` stage: there I_g is rounded to 8 bits before CLIP's
//! preprocessing (CLIP sees an image); here it is not (rounding has no gradient).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, bail, Result};
use arrow::array::{Array, FixedSizeListArray, Float32Array, StringArray, UInt32Array};
use candle_core::{Device, Tensor, Var};

use super::data::ViewSet;
use crate::dataset::feature_cloud::{EpisodeCloud, FeatureCloud, FeatureCloudEpisodes};
use crate::dataset::{self, column, open_part};
use crate::encoder::clip::{l2_normalise, ClipVision};
use crate::encoder::preprocess::{CLIP_MEAN, CLIP_STD};
use crate::fusion::{Branches, FusionNet};
use crate::geometry::Intrinsics;
use crate::render::splat::op::splat_render;
use crate::render::splat::{SplatCamera, SplatSettings};
use crate::render::volume::network::RenderPath;
use crate::render::volume::{sampling, CloudIndex, RayGrid, Samples, VolumeNet, VolumeSettings};

/// Packed splat parameters before the features: mean 3, quaternion 4, scales 3, opacity 1.
const GEOMETRY: usize = 11;

/// What the feature loss needs of one target view.
pub struct FeatureView {
    /// The CLIP embedding of its ground truth.
    pub target: Vec<f32>,
    pub rays: RayGrid,
    pub samples: Samples,
}

/// What it needs of one step: M_t and the descriptors of its feature Gaussians (N × D).
pub struct FeatureScene {
    pub cloud: FeatureCloud,
    pub descriptors: Tensor,
}

/// Parallel to a [`ViewSet`]: `scenes[i]` and `views[j]` belong to its `scenes[i]` and
/// `views[j]`.
pub struct FeatureSet {
    pub scenes: Vec<FeatureScene>,
    pub views: Vec<FeatureView>,
}

/// The networks the feature loss trains, with its settings.
pub struct FeatureLoss {
    pub clip: ClipVision,
    pub fusion: FusionNet,
    pub volume: VolumeNet,
    pub volume_settings: VolumeSettings,
    /// The fusion's and the NeRF branch's variables, named `fusion.NAME` and `volume.NAME`.
    pub vars: Vec<(String, Var)>,
    pub branches: Branches,
    pub weight: f64,
    /// Side of F_g (fuse.fusion.feature_size).
    pub feature_size: usize,
    pub data: FeatureSet,
}

impl FeatureLoss {
    /// Trainable copies of `fusion` and `volume`; `data` read by [`load`].
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        clip: ClipVision,
        fusion: &FusionNet,
        volume: &VolumeNet,
        volume_settings: &VolumeSettings,
        branches: Branches,
        weight: f64,
        feature_size: usize,
        data: FeatureSet,
    ) -> Result<FeatureLoss> {
        let (fusion, fv) = fusion.trainable()?;
        let (volume, vv) = volume.trainable()?;
        let mut vars: Vec<(String, Var)> = fv.into_iter().map(|(n, v)| (format!("fusion.{n}"), v)).collect();
        if branches != Branches::Image {
            vars.extend(vv.into_iter().map(|(n, v)| (format!("volume.{n}"), v)));
        }
        Ok(FeatureLoss {
            clip,
            fusion,
            volume,
            volume_settings: volume_settings.clone(),
            vars,
            branches,
            weight,
            feature_size,
            data,
        })
    }

    /// L2^f of target view `view` (of scene `scene`) from the model's packed image Gaussians
    /// (N × (11 + 3)) and the view's camera.
    pub fn view_loss(
        &self,
        packed: &Tensor,
        scene: usize,
        view: usize,
        camera: &SplatCamera,
        splat: &SplatSettings,
    ) -> Result<Tensor> {
        let s = &self.data.scenes[scene];
        let v = &self.data.views[view];
        let (mut tokens, mut maps, mut nerf) = (None, None, None);
        if self.branches != Branches::Feature {
            // φg1: CLIP on I_g rendered at its input size (square, the same field of view),
            // normalised as CLIPImageProcessor does.
            let side = self.clip.config.image;
            let rgb = splat_render(packed, &camera.resized(side as u32), splat)?.narrow(2, 0, 3)?;
            let mean = Tensor::new(&CLIP_MEAN, &Device::Cpu)?.reshape((3, 1, 1))?;
            let std = Tensor::new(&CLIP_STD, &Device::Cpu)?.reshape((3, 1, 1))?;
            let pixels = rgb.permute((2, 0, 1))?.broadcast_sub(&mean)?.broadcast_div(&std)?.unsqueeze(0)?;
            tokens = Some(self.clip.forward(&pixels.contiguous()?)?.last_hidden);
            // F_g: the feature Gaussians, the image Gaussians' geometry with M's descriptors.
            let d = s.descriptors.dim(1)?;
            let fpacked = Tensor::cat(&[&packed.narrow(1, 0, GEOMETRY)?, &s.descriptors], 1)?;
            let f = splat_render(&fpacked, &camera.resized(self.feature_size as u32), splat)?.narrow(2, 0, d)?;
            maps = Some(f.permute((2, 0, 1))?.unsqueeze(0)?.contiguous()?);
        }
        if self.branches != Branches::Image {
            let rendered = self.volume.render_rays_with(&s.cloud, &v.samples, &v.rays, RenderPath::Autograd)?;
            nerf = Some(self.volume.embed_views(&rendered.features)?);
        }
        let view = self.fusion.views(tokens.as_ref(), maps.as_ref(), nerf.as_ref(), self.branches)?;
        let target = Tensor::from_vec(v.target.clone(), (1, v.target.len()), &Device::Cpu)?;
        Ok((l2_normalise(&view)? - target)?.sqr()?.sum_all()?)
    }

    /// Writes the trained fusion networks and NeRF branch into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        self.fusion.save(&dir.join("fusion.safetensors"))?;
        if self.branches != Branches::Image {
            self.volume.save(&dir.join("volume.safetensors"))?;
        }
        Ok(())
    }
}

/// Reads what the feature loss needs for `set` from `root`: M_t of every step
/// (`feature_cloud`) and the CLIP target of every view (`clip_targets`); computes the
/// descriptors and each view's rays and samples (constants of training).
pub fn load(root: &Path, set: &ViewSet, volume: &VolumeSettings, descriptor_neighbours: usize) -> Result<FeatureSet> {
    let dir = |name: &str| -> Result<std::path::PathBuf> {
        let d = root.join(name);
        if crate::pipeline::manifest::Manifest::read(&d)?.is_none() {
            bail!(
                "{}: the {name} dataset is missing or unfinished; the feature loss (pretrain.train.loss.feature) \
                 needs the encode and targets stages in the pipeline",
                d.display()
            );
        }
        Ok(d)
    };
    // M of every episode the views use.
    let episodes: std::collections::BTreeSet<&str> = set.scenes.iter().map(|s| s.episode_id.as_str()).collect();
    let mut clouds: BTreeMap<String, EpisodeCloud> = BTreeMap::new();
    for part in crate::inspect::parts(&dir("feature_cloud")?)? {
        let mut reader = FeatureCloudEpisodes::open(&part)?;
        for &e in &episodes {
            let c = reader.episode(e)?;
            if !c.steps.is_empty() {
                clouds.insert(e.to_string(), c);
            }
        }
    }
    let step_clouds: Vec<FeatureCloud> = set
        .scenes
        .iter()
        .map(|s| {
            let c = clouds.get(&s.episode_id).ok_or_else(|| {
                anyhow!("{}: no feature-cloud rows of episode {}", root.join("feature_cloud").display(), s.episode_id)
            })?;
            Ok(c.at_step(s.step))
        })
        .collect::<Result<_>>()?;
    // One KD-tree per step, for its descriptors and every view's samples.
    let indexes: Vec<CloudIndex> = step_clouds.iter().map(CloudIndex::new).collect();
    let mut descriptors = Vec::with_capacity(set.scenes.len());
    for (s, index) in set.scenes.iter().zip(&indexes) {
        let desc = crate::stages::fuse::descriptors(&s.means, index, descriptor_neighbours, volume.query_radius);
        descriptors.push(Tensor::from_vec(desc, (s.means.len(), index.cloud.width), &Device::Cpu)?);
    }
    // The CLIP targets, keyed as renders are.
    let mut targets: BTreeMap<(String, u32, u32, u32), Vec<f32>> = BTreeMap::new();
    let spec = dataset::spec("clip_targets")?;
    for part in crate::inspect::parts(&dir("clip_targets")?)? {
        for batch in open_part(&part, spec, 1024)? {
            let batch = batch?;
            let ids = column::<StringArray>(&batch, "episode_id", &part)?;
            let u = |n: &str| column::<UInt32Array>(&batch, n, &part);
            let (steps, tg, views) = (u("step")?, u("target")?, u("view")?);
            let emb = column::<FixedSizeListArray>(&batch, "embedding", &part)?;
            for r in 0..batch.num_rows() {
                let e = emb.value(r);
                let e = e.as_any().downcast_ref::<Float32Array>().expect("schema checked");
                targets.insert(
                    (ids.value(r).to_string(), steps.value(r), tg.value(r), views.value(r)),
                    e.values().to_vec(),
                );
            }
        }
    }
    let mut views = Vec::with_capacity(set.views.len());
    for v in &set.views {
        let sc = &set.scenes[v.scene];
        let key = (sc.episode_id.clone(), sc.step, v.target, v.view);
        let target = targets.remove(&key).ok_or_else(|| {
            anyhow!(
                "{}: no CLIP target of episode {} step {} target {} view {} (rerun the targets stage)",
                root.join("clip_targets").display(),
                key.0,
                key.1,
                key.2,
                key.3
            )
        })?;
        let cam: (crate::geometry::Pose, Intrinsics) = (v.pose, v.intrinsics);
        let rays = RayGrid::new(&[cam], volume.rays);
        let samples = sampling::sample_rays(&indexes[v.scene], &rays, volume);
        views.push(FeatureView { target, rays, samples });
    }
    drop(indexes);
    let scenes = step_clouds
        .into_iter()
        .zip(descriptors)
        .map(|(cloud, descriptors)| FeatureScene { cloud, descriptors })
        .collect();
    Ok(FeatureSet { scenes, views })
}
