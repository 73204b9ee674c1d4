//! The pre-training loop: a batch of target views per step, each rendered from the model's
//! Gaussians of its step's P′ through the differentiable splatter, the image loss against
//! the simulator's ground truth, AdamW with gradient clipping; checkpoints, the step log and
//! validation on held-out houses against the analytic initialiser on the same views.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor, Var};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use super::checkpoint::{self, CheckpointInfo};
use super::data::{StepScene, ViewSet};
use super::feature::FeatureLoss;
use super::log::{self, StepRow, ValidationRow};
use super::loss::{image_loss, LossWeights};
use super::optim::{AdamW, ParamsAdamW};
use crate::render::splat::op::{splat_render, unpack};
use crate::render::splat::{self, SplatSettings};

/// A network that regresses image Gaussians from primitives.
pub trait GaussianRegressor {
    /// The trainable tensors, named as in its weights file.
    fn named_vars(&self) -> Vec<(String, Var)>;
    /// Its settings, recorded in checkpoints and weights files.
    fn config_json(&self) -> serde_json::Value;
    /// Packed N × (11 + 3) image Gaussians (see `splat::op`) from positions and colours
    /// (N × 3 each, colours in [0, 1]).
    fn image_gaussians(&self, xyz: &Tensor, rgb: &Tensor) -> candle_core::Result<Tensor>;
}

/// `[pretrain]` settings that shape the optimisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSettings {
    /// Optimiser steps.
    pub steps: u64,
    /// Target views per step (the paper's batch 4).
    pub batch: usize,
    /// AdamW learning rate (the paper's 1e-4) and decoupled weight decay (PyTorch's default).
    pub lr: f64,
    pub weight_decay: f64,
    /// Global gradient-norm clip (HNR's 5); 0 turns it off.
    pub clip_grad_norm: f64,
    pub loss: LossWeights,
    /// Steps between checkpoints and between validations (both also after the last step).
    pub checkpoint_every: u64,
    pub validate_every: u64,
    /// Seeds the batches: the views of step s come from (seed, s) alone.
    pub seed: u64,
    /// Which kinds of `renders` views are targets: "random" (unvisited candidates at a
    /// random heading, supp. B.2), "candidate", "holdout".
    pub target_kinds: Vec<String>,
    /// Which branches make the view representation of the feature loss (the ablations):
    /// united, image (3DGS only) or feature (NeRF only). Used when `loss.feature` > 0.
    pub branches: crate::fusion::Branches,
}

impl Default for TrainSettings {
    fn default() -> Self {
        TrainSettings {
            steps: 200,
            batch: 4,
            lr: 1e-4,
            weight_decay: 0.01,
            clip_grad_norm: 5.0,
            loss: LossWeights::default(),
            checkpoint_every: 25,
            validate_every: 50,
            seed: 0,
            target_kinds: vec!["random".to_string()],
            branches: crate::fusion::Branches::United,
        }
    }
}

/// Files of a training run, all in one directory.
pub struct RunFiles {
    pub dir: PathBuf,
}

impl RunFiles {
    pub fn checkpoint(&self) -> PathBuf {
        self.dir.join("checkpoint.safetensors")
    }
    pub fn weights(&self) -> PathBuf {
        self.dir.join("model.safetensors")
    }
    pub fn steps_log(&self) -> PathBuf {
        self.dir.join("train_log.parquet")
    }
    pub fn validation_log(&self) -> PathBuf {
        self.dir.join("validation.parquet")
    }
}

/// The views of optimiser step `step` (1-based): `batch` distinct views drawn from
/// (seed, step) alone, so a resumed run draws what an uninterrupted one would.
pub fn batch_views(seed: u64, step: u64, n_views: usize, batch: usize) -> Vec<usize> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut picked = rand::seq::index::sample(&mut rng, n_views, batch.min(n_views)).into_vec();
    picked.sort_unstable();
    picked
}

fn scene_tensors(s: &StepScene) -> candle_core::Result<(Tensor, Tensor)> {
    let n = s.means.len();
    let xyz = Tensor::from_vec(s.means.concat(), (n, 3), &Device::Cpu)?;
    let rgb = Tensor::from_vec(s.colours.concat(), (n, 3), &Device::Cpu)?;
    Ok((xyz, rgb))
}

/// Mean PSNR / SSIM of the model's renders and of the analytic renders over `views`.
pub fn validate(
    model: &dyn GaussianRegressor,
    set: &ViewSet,
    splat: &SplatSettings,
    step: u64,
) -> Result<ValidationRow> {
    let (mut p, mut s, mut ap, mut as_) = (0.0, 0.0, 0.0, 0.0);
    let mut last_scene = usize::MAX;
    let mut gaussians = None;
    for v in &set.views {
        if v.scene != last_scene {
            let (xyz, rgb) = scene_tensors(&set.scenes[v.scene])?;
            let packed = model.image_gaussians(&xyz, &rgb)?.detach();
            gaussians = Some(unpack(&packed.flatten_all()?.to_vec1::<f32>()?, packed.dim(1)?)?);
            last_scene = v.scene;
        }
        let g = gaussians.as_ref().expect("set above");
        let img = splat::render_view(g, &v.camera, splat);
        let (w, h) = (v.camera.width as usize, v.camera.height as usize);
        p += crate::metrics::psnr(&img.colour, &v.ground_truth).min(100.0);
        s += crate::metrics::ssim(&img.colour, &v.ground_truth, w, h, 3);
        ap += crate::metrics::psnr(&v.analytic, &v.ground_truth).min(100.0);
        as_ += crate::metrics::ssim(&v.analytic, &v.ground_truth, w, h, 3);
    }
    let n = set.views.len() as f64;
    Ok(ValidationRow {
        step,
        views: set.views.len() as u64,
        psnr: p / n,
        ssim: s / n,
        analytic_psnr: ap / n,
        analytic_ssim: as_ / n,
    })
}

/// What a finished (or stopped) run reached.
pub struct TrainOutcome {
    pub steps_done: u64,
    pub resumed_from: Option<u64>,
    pub last_validation: Option<ValidationRow>,
}

/// Trains `model` on `train`, validating on `held_out`, writing into `files.dir`. A
/// checkpoint there is resumed from (it must have been made with the same model settings);
/// `stop_after` ends the run early after that many steps of this invocation (for tests and
/// time-limited jobs), with a checkpoint.
#[allow(clippy::too_many_arguments)]
pub fn train(
    model: &dyn GaussianRegressor,
    train: &ViewSet,
    held_out: Option<&ViewSet>,
    settings: &TrainSettings,
    splat: &SplatSettings,
    files: &RunFiles,
    settings_json: &serde_json::Value,
    stop_after: Option<u64>,
) -> Result<TrainOutcome> {
    train_with(model, None, train, held_out, settings, splat, files, settings_json, stop_after)
}

/// [`train`] with the feature loss L2^f (its data must be `train`'s).
#[allow(clippy::too_many_arguments)]
pub fn train_with(
    model: &dyn GaussianRegressor,
    feature: Option<&FeatureLoss>,
    train: &ViewSet,
    held_out: Option<&ViewSet>,
    settings: &TrainSettings,
    splat: &SplatSettings,
    files: &RunFiles,
    settings_json: &serde_json::Value,
    stop_after: Option<u64>,
) -> Result<TrainOutcome> {
    std::fs::create_dir_all(&files.dir).with_context(|| format!("creating {}", files.dir.display()))?;
    if settings.batch == 0 || settings.steps == 0 {
        bail!("pretrain: steps and batch must be at least 1");
    }
    let params = ParamsAdamW { lr: settings.lr, weight_decay: settings.weight_decay, ..Default::default() };
    let mut vars = model.named_vars();
    if let Some(f) = feature {
        if f.data.views.len() != train.views.len() {
            bail!("pretrain: the feature loss's data is not the training set's");
        }
        vars.extend(f.vars.iter().cloned());
    }
    let mut opt = AdamW::new(vars, params)?;
    let config = model.config_json();
    let mut wall = 0.0;
    let mut rows: Vec<StepRow> = Vec::new();
    let mut validations: Vec<ValidationRow> = Vec::new();
    let mut resumed_from = None;
    if files.checkpoint().exists() {
        let info = checkpoint::load(&files.checkpoint(), &mut opt, &config)?;
        if &info.settings != settings_json {
            bail!(
                "{}: made with other [pretrain] settings; continue with the same settings, or remove {} to start over",
                files.checkpoint().display(),
                files.dir.display()
            );
        }
        wall = info.wall_s;
        if files.steps_log().exists() {
            rows = log::read_steps(&files.steps_log())?.into_iter().filter(|r| r.step <= info.step).collect();
        }
        if files.validation_log().exists() {
            validations =
                log::read_validations(&files.validation_log())?.into_iter().filter(|r| r.step <= info.step).collect();
        }
        resumed_from = Some(info.step);
    }
    let start = opt.step_t as u64;
    if start >= settings.steps && files.weights().exists() {
        // Finished: nothing to redo, nothing rewritten.
        return Ok(TrainOutcome { steps_done: start, resumed_from, last_validation: validations.last().cloned() });
    }
    let end = match stop_after {
        Some(n) => (start + n).min(settings.steps),
        None => settings.steps,
    };
    let clip = (settings.clip_grad_norm > 0.0).then_some(settings.clip_grad_norm);
    let mut progress = crate::progress::Progress::new("pretrain", settings.steps, "steps");
    progress.inc(start);
    let save = |opt: &AdamW, step: u64, wall: f64, rows: &[StepRow], validations: &[ValidationRow]| -> Result<()> {
        log::write_steps(&files.steps_log(), rows)?;
        log::write_validations(&files.validation_log(), validations)?;
        let info = CheckpointInfo { step, seed: settings.seed, wall_s: wall, settings: settings_json.clone() };
        checkpoint::save(&files.checkpoint(), opt, &info, &config)
    };
    for step in start + 1..=end {
        let t0 = Instant::now();
        let picked = batch_views(settings.seed, step, train.views.len(), settings.batch);
        let mut total: Option<Tensor> = None;
        let (mut l1, mut l2, mut ss, mut psnr, mut fl) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for &i in &picked {
            let v = &train.views[i];
            let (xyz, rgb) = scene_tensors(&train.scenes[v.scene])?;
            let packed = model.image_gaussians(&xyz, &rgb)?;
            let out = splat_render(&packed, &v.camera, splat)?;
            let rendered = out.narrow(2, 0, 3)?;
            let (h, w) = (v.camera.height as usize, v.camera.width as usize);
            let target = Tensor::from_vec(v.ground_truth.clone(), (h, w, 3), &Device::Cpu)?;
            let loss = image_loss(&rendered, &target, &settings.loss)?;
            l1 += loss.l1;
            l2 += loss.l2;
            ss += loss.ssim;
            psnr += 10.0 * (1.0 / loss.l2.max(1e-10)).log10();
            let mut view_total = loss.total;
            if let Some(f) = feature {
                let lf = f.view_loss(&packed, v.scene, i, &v.camera, splat)?;
                fl += lf.to_scalar::<f32>()? as f64;
                view_total = (view_total + (lf * f.weight)?)?;
            }
            total = Some(match total {
                Some(t) => (t + view_total)?,
                None => view_total,
            });
        }
        let k = picked.len() as f64;
        let total = (total.expect("batch is not empty") / k)?;
        let value = total.to_scalar::<f32>()? as f64;
        if !value.is_finite() {
            bail!("pretrain: step {step}: the loss is {value}; lower [pretrain] lr or check the inputs");
        }
        let grads = total.backward()?;
        let grad_norm = opt.step(&grads, clip)?;
        wall += t0.elapsed().as_secs_f64();
        rows.push(StepRow {
            step,
            loss: value,
            l1: l1 / k,
            l2: l2 / k,
            ssim: ss / k,
            psnr: psnr / k,
            feature: fl / k,
            lr: settings.lr,
            grad_norm,
            wall_s: wall,
        });
        let last = step == end;
        if let Some(h) = held_out {
            if step % settings.validate_every.max(1) == 0 || (last && end == settings.steps) {
                validations.push(validate(model, h, splat, step)?);
            }
        }
        if step % settings.checkpoint_every.max(1) == 0 || last {
            save(&opt, step, wall, &rows, &validations)?;
        }
        progress.inc(1);
    }
    progress.finish();
    if end == settings.steps {
        // The model's own variables: the feature loss's networks are written by it, apart.
        checkpoint::save_weights(&files.weights(), &model.named_vars(), &config)?;
        if let Some(f) = feature {
            f.save(&files.dir)?;
        }
    }
    Ok(TrainOutcome { steps_done: end, resumed_from, last_validation: validations.last().cloned() })
}
