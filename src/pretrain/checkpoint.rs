//! Training checkpoints: weights, AdamW moments, the step and what the run was made with,
//! in one safetensors file written atomically.
//!
//! Tensors: `model.<name>` (the weights, named as in the model's weights file),
//! `adam.m.<name>` and `adam.v.<name>` (the moments). Metadata: `unitedvln.checkpoint`
//! (JSON: step, seed, the pre-training settings) and `unitedvln.model_config` (the model's
//! settings, as in a weights file). The data order and every random draw of a step are
//! derived from (seed, step), so the step is the whole RNG state.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use candle_core::{Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use super::optim::AdamW;
use crate::dataset::io::write_atomic;

pub const META_CHECKPOINT: &str = "unitedvln.checkpoint";
pub const META_MODEL_CONFIG: &str = "unitedvln.model_config";

/// What a checkpoint records beside the tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointInfo {
    /// Optimiser steps done.
    pub step: u64,
    pub seed: u64,
    /// Wall time spent training up to this step, over all resumptions (seconds).
    pub wall_s: f64,
    /// The `[pretrain]` settings of the run.
    pub settings: serde_json::Value,
}

/// Writes the checkpoint atomically.
pub fn save(path: &Path, opt: &AdamW, info: &CheckpointInfo, model_config: &serde_json::Value) -> Result<()> {
    let mut tensors: Vec<(String, Tensor)> = Vec::with_capacity(opt.vars.len() * 3);
    for v in &opt.vars {
        tensors.push((format!("model.{}", v.name), v.var.as_tensor().clone()));
        tensors.push((format!("adam.m.{}", v.name), v.first_moment.as_tensor().clone()));
        tensors.push((format!("adam.v.{}", v.name), v.second_moment.as_tensor().clone()));
    }
    let meta: HashMap<String, String> = [
        (META_CHECKPOINT.to_string(), serde_json::to_string(info)?),
        (META_MODEL_CONFIG.to_string(), serde_json::to_string(model_config)?),
    ]
    .into();
    let bytes = safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), Some(meta))
        .map_err(|e| anyhow!("{}: serialising the checkpoint: {e}", path.display()))?;
    write_atomic(path, &bytes)
}

/// Writes the model's weights alone (what `gaussians.weights` takes), atomically.
pub fn save_weights(path: &Path, vars: &[(String, Var)], model_config: &serde_json::Value) -> Result<()> {
    let meta: HashMap<String, String> = [(META_MODEL_CONFIG.to_string(), serde_json::to_string(model_config)?)].into();
    let bytes = safetensors::serialize(vars.iter().map(|(n, v)| (n.as_str(), v.as_tensor())), Some(meta))
        .map_err(|e| anyhow!("{}: serialising the weights: {e}", path.display()))?;
    write_atomic(path, &bytes)
}

/// Restores weights, moments and step from a checkpoint into `opt` (whose tensors must all
/// be there with the same shapes) and returns what it records. A checkpoint made with other
/// model settings is refused before anything is touched.
pub fn load(path: &Path, opt: &mut AdamW, model_config: &serde_json::Value) -> Result<CheckpointInfo> {
    let bytes = std::fs::read(path).with_context(|| format!("reading checkpoint {}", path.display()))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| anyhow!("{}: not a safetensors checkpoint: {e}", path.display()))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let info: CheckpointInfo = match meta.get(META_CHECKPOINT) {
        Some(s) => serde_json::from_str(s).with_context(|| format!("{}: {META_CHECKPOINT}", path.display()))?,
        None => bail!("{}: not a training checkpoint (no {META_CHECKPOINT} metadata)", path.display()),
    };
    if let Some(s) = meta.get(META_MODEL_CONFIG) {
        let theirs: serde_json::Value =
            serde_json::from_str(s).with_context(|| format!("{}: {META_MODEL_CONFIG}", path.display()))?;
        if &theirs != model_config {
            bail!("{}: made with other model settings ({}) than this run's ({})", path.display(), theirs, model_config);
        }
    }
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| anyhow!("{}: reading tensors: {e}", path.display()))?;
    let get = |name: &str, like: &Tensor| -> Result<Tensor> {
        let t = tensors.get(name).ok_or_else(|| anyhow!("{}: tensor {name} is missing", path.display()))?;
        if t.dims() != like.dims() || t.dtype() != like.dtype() {
            bail!(
                "{}: tensor {name} is {} {}, the model needs {} {}",
                path.display(),
                t.dtype().as_str(),
                shape_words(t.dims()),
                like.dtype().as_str(),
                shape_words(like.dims())
            );
        }
        Ok(t.clone())
    };
    // Check everything before setting anything.
    let mut restored = Vec::with_capacity(opt.vars.len());
    for v in &opt.vars {
        let w = v.var.as_tensor();
        restored.push((
            get(&format!("model.{}", v.name), w)?,
            get(&format!("adam.m.{}", v.name), w)?,
            get(&format!("adam.v.{}", v.name), w)?,
        ));
    }
    for (v, (w, m, s)) in opt.vars.iter().zip(restored) {
        v.var.set(&w)?;
        v.first_moment.set(&m)?;
        v.second_moment.set(&s)?;
    }
    opt.step_t = info.step as usize;
    Ok(info)
}

fn shape_words(dims: &[usize]) -> String {
    if dims.is_empty() {
        "a scalar".to_string()
    } else {
        dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(" × ")
    }
}
