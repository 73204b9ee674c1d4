//! `unitedvln pretrain`: trains the Gaussian branch (the Pcd U-Net and its heads,
//! `crate::gaussians::learned`) on a pipeline's own output, with held-out houses for
//! validation.
//!
//! The pipeline file's `[pretrain]` section sets it up: the training houses are the
//! pipeline's own (its `[simulator]` seed), the held-out houses the same pipeline with
//! `held_out_seed` (other houses, other episodes). Both roots are run first (finished parts
//! are skipped, as `run` does); the run writes into ROOT/pretrain/: `checkpoint.safetensors`
//! (every `checkpoint_every` steps), `train_log.parquet`, `validation.parquet`, and at the
//! end `model.safetensors` (what `gaussians.weights` takes).

pub mod checkpoint;
pub mod data;
pub mod feature;
pub mod log;
pub mod loss;
pub mod optim;
pub mod train;

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::gaussians::learned::{model_varmap, GaussianModel, ModelConfig, ModelWeights};
use crate::pipeline::{PipelineConfig, RunOptions};
use train::{GaussianRegressor, RunFiles, TrainOutcome, TrainSettings};

/// `[pretrain]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainConfig {
    /// Simulator seed of the held-out houses (validation). Must differ from `simulator.seed`.
    pub held_out_seed: u64,
    /// Houses generated with that seed (each with `simulator.episodes_per_scene` episodes).
    pub held_out_scenes: i64,
    /// The starting weights: `random:SEED` or a weights file.
    pub init: String,
    /// `[pretrain.train]`: steps, batch, learning rate, loss weights, checkpoints, seed.
    pub train: TrainSettings,
    /// `[pretrain.model]`: the U-Net's and heads' settings.
    pub model: ModelConfig,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            held_out_seed: 1_000_003,
            held_out_scenes: 1,
            init: "random:0".to_string(),
            train: TrainSettings::default(),
            model: ModelConfig::default(),
        }
    }
}

/// The model as the trainer sees it.
pub struct TrainableModel {
    pub model: GaussianModel,
    pub config: ModelConfig,
    pub vars: Vec<(String, Var)>,
}

impl TrainableModel {
    pub fn new(config: &ModelConfig, init: &str) -> Result<Self> {
        config.validate()?;
        let varmap = model_varmap(&ModelWeights::parse(init)?, config, DType::F32, &Device::Cpu)?;
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let model = GaussianModel::new(config, vb)?;
        let mut vars: Vec<(String, Var)> =
            varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(TrainableModel { model, config: config.clone(), vars })
    }
}

impl GaussianRegressor for TrainableModel {
    fn named_vars(&self) -> Vec<(String, Var)> {
        self.vars.clone()
    }
    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.config).expect("a model config serialises")
    }
    fn image_gaussians(&self, xyz: &Tensor, rgb: &Tensor) -> candle_core::Result<Tensor> {
        let out = self.model.forward(xyz, rgb).map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
        self.model.packed_image_gaussians(xyz, rgb, &out).map_err(|e| candle_core::Error::Msg(format!("{e:#}")))
    }
}

/// The held-out pipeline: the same settings with the held-out seed and house count, its
/// root beside the training root.
pub fn held_out_config(cfg: &PipelineConfig, root: &Path) -> Result<(PipelineConfig, PathBuf)> {
    let p = &cfg.pretrain;
    if p.held_out_seed == cfg.simulator.seed {
        bail!(
            "pretrain.held_out_seed is simulator.seed ({}): held-out houses must come from another seed",
            p.held_out_seed
        );
    }
    let mut held = cfg.clone();
    held.simulator.seed = p.held_out_seed;
    held.simulator.scenes = p.held_out_scenes;
    held.validate()?;
    let name = root.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| "root".into());
    Ok((held, root.with_file_name(format!("{name}-held-out"))))
}

/// Runs both pipelines (skipping finished parts), then trains. `stop_after` ends this
/// invocation after that many steps, with a checkpoint (a later call resumes).
pub fn run(cfg: &PipelineConfig, root: &Path, stop_after: Option<u64>) -> Result<TrainOutcome> {
    let p = &cfg.pretrain;
    for needed in ["gaussians", "render"] {
        if !cfg.pipeline.stages.iter().any(|s| s.as_str() == needed) {
            bail!("pretrain needs the pipeline to run the {needed} stage (pipeline.stages)");
        }
    }
    if cfg.gaussians.initialiser != crate::gaussians::InitialiserKind::Analytic {
        bail!(
            "pretrain measures the learned Gaussians against the analytic initialiser's renders: leave \
             gaussians.initialiser analytic in the pretrain pipeline"
        );
    }
    if cfg.render.random_targets == 0 && p.train.target_kinds.iter().any(|k| k == "random") {
        bail!("pretrain trains on random target views: set render.random_targets (1 to 3) in the pipeline");
    }
    if p.train.loss.feature > 0.0 {
        check_feature_settings(cfg)?;
    }
    let (held_cfg, held_root) = held_out_config(cfg, root)?;
    let model = TrainableModel::new(&p.model, &p.init)?;
    let opts = RunOptions::default();
    tracing::info!("pretrain: training houses into {}", root.display());
    crate::pipeline::run_pipeline(cfg, root, &opts)?;
    tracing::info!("pretrain: held-out houses into {}", held_root.display());
    crate::pipeline::run_pipeline(&held_cfg, &held_root, &opts)?;
    let train_set = data::load(root, &p.train.target_kinds)?;
    let held = data::load(&held_root, &p.train.target_kinds)?;
    tracing::info!(
        "pretrain: {} training views over {} steps, {} held-out views",
        train_set.views.len(),
        train_set.scenes.len(),
        held.views.len()
    );
    let splat = crate::render::splat::SplatSettings { alpha_max: cfg.render.alpha_max, ..Default::default() };
    let files = RunFiles { dir: root.join("pretrain") };
    // A checkpoint records everything that shapes the trajectory.
    let mut settings_json = serde_json::json!({ "train": p.train, "init": p.init, "held_out_seed": p.held_out_seed });
    let feature = if p.train.loss.feature > 0.0 {
        settings_json["fuse"] = serde_json::to_value(&cfg.fuse)?;
        settings_json["encoder"] = cfg.encoder.manifest_config();
        Some(feature_loss(cfg, root, &train_set)?)
    } else {
        None
    };
    train::train_with(
        &model,
        feature.as_ref(),
        &train_set,
        Some(&held),
        &p.train,
        &splat,
        &files,
        &settings_json,
        stop_after,
    )
}

/// What the feature loss needs of the pipeline, checked before anything runs.
fn check_feature_settings(cfg: &PipelineConfig) -> Result<()> {
    cfg.fuse.check(cfg)?;
    for needed in ["encode", "targets"] {
        if !cfg.pipeline.stages.iter().any(|s| s.as_str() == needed) {
            bail!("pretrain.train.loss.feature needs the {needed} stage in pipeline.stages (M and the CLIP targets)");
        }
    }
    if cfg.fuse.fusion.output != cfg.encoder.model.projection {
        bail!(
            "pretrain.train.loss.feature: the view representation (fuse.fusion.output = {}) is compared with CLIP \
             targets of encoder.model.projection = {} values: make them equal",
            cfg.fuse.fusion.output,
            cfg.encoder.model.projection
        );
    }
    Ok(())
}

/// The feature loss of a run: CLIP (frozen; the differentiable forward), the fusion
/// networks and the NeRF branch of `[fuse]` (their weights as the starting point), and the
/// training set's feature clouds and CLIP targets.
pub fn feature_loss(cfg: &PipelineConfig, root: &Path, set: &data::ViewSet) -> Result<feature::FeatureLoss> {
    use anyhow::Context;
    let p = &cfg.pretrain;
    let f = &cfg.fuse;
    check_feature_settings(cfg)?;
    let clip = crate::encoder::clip::ClipVision::load_with(
        &cfg.encoder.resolved_weights()?,
        &cfg.encoder.model,
        crate::encoder::clip::Forward::Autograd,
    )?;
    let inputs = crate::fusion::FusionInputs {
        image_hidden: cfg.encoder.model.hidden,
        feature_channels: cfg.encoder.feature_size(),
        nerf_embedding: f.volume.network.embedding,
    };
    let fusion = match crate::encoder::Weights::parse(&f.weights)? {
        crate::encoder::Weights::Random(seed) => crate::fusion::FusionNet::random(&f.fusion, inputs, seed, DType::F32)?,
        crate::encoder::Weights::File(w) => crate::fusion::FusionNet::load(&w, &f.fusion, inputs, DType::F32)
            .with_context(|| format!("fuse.weights: {}", w.display()))?,
    };
    let volume = crate::render::volume::VolumeRenderer::new(&f.volume).context("fuse.volume.weights")?.net;
    let data = feature::load(root, set, &f.volume, f.descriptor_neighbours)?;
    feature::FeatureLoss::new(
        clip,
        &fusion,
        &volume,
        &f.volume,
        p.train.branches,
        p.train.loss.feature,
        f.fusion.feature_size,
        data,
    )
}
