//! Image Gaussians from the STQ primitives P′ and their colours C′ (paper Eq. 6).
//!
//! The parameters come from a [`GaussianInitialiser`]. The analytic one here is what runs
//! without trained weights; the learned Pcd U-Net with its rotation / scale / opacity heads
//! (normalise, exp, sigmoid) implements the same trait.

pub mod learned;

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Per-Gaussian parameters an initialiser produces.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianParams {
    /// (w, x, y, z), unit length.
    pub quats: Vec<[f32; 4]>,
    /// Linear scales.
    pub scales: Vec<[f32; 3]>,
    pub opacities: Vec<f32>,
}

/// Regresses rotation, scale and opacity for each primitive.
pub trait GaussianInitialiser: Sync {
    /// Recorded in the manifest.
    fn describe(&self) -> String;
    fn initialise(&self, points: &[[f32; 3]], colours: &[[u8; 3]]) -> GaussianParams;
}

/// Which initialiser sets the rotation, scale and opacity of the rendered Gaussians.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InitialiserKind {
    #[default]
    Analytic,
    /// The trained Pcd U-Net and heads (`gaussians.weights`), regressed by `render` for each
    /// step's P′_t: the `gaussians` dataset keeps the analytic values (stored once per
    /// interval), because learned values change at every step for every primitive and
    /// storing them would grow with the square of the episode length.
    Learned,
}

/// `[gaussians]` in the pipeline TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaussiansConfig {
    pub initialiser: InitialiserKind,
    /// Learned: a weights file written by `unitedvln pretrain` (model.safetensors) or
    /// `random:SEED` (smoke runs).
    pub weights: String,
    /// The analytic initialiser's settings.
    pub neighbours: usize,
    pub scale_min: f32,
    pub scale_max: f32,
    pub opacity: f32,
}

impl Default for GaussiansConfig {
    fn default() -> Self {
        let a = AnalyticInitialiser::default();
        GaussiansConfig {
            initialiser: InitialiserKind::Analytic,
            weights: String::new(),
            neighbours: a.neighbours,
            scale_min: a.scale_min,
            scale_max: a.scale_max,
            opacity: a.opacity,
        }
    }
}

impl GaussiansConfig {
    /// The analytic initialiser (what the `gaussians` stage always runs).
    pub fn analytic(&self) -> AnalyticInitialiser {
        AnalyticInitialiser {
            neighbours: self.neighbours,
            scale_min: self.scale_min,
            scale_max: self.scale_max,
            opacity: self.opacity,
        }
    }

    /// The learned weights `render` regresses with, when the initialiser is learned.
    pub fn learned_weights(&self) -> anyhow::Result<Option<learned::ModelWeights>> {
        match self.initialiser {
            InitialiserKind::Analytic => Ok(None),
            InitialiserKind::Learned if self.weights.is_empty() => anyhow::bail!(
                "gaussians.initialiser is learned but gaussians.weights is not set: name a weights file from \
                 `unitedvln pretrain` (ROOT/pretrain/model.safetensors) or random:SEED"
            ),
            InitialiserKind::Learned => Ok(Some(learned::ModelWeights::parse(&self.weights)?)),
        }
    }
}

impl GaussianInitialiser for GaussiansConfig {
    fn describe(&self) -> String {
        self.analytic().describe()
    }
    fn initialise(&self, points: &[[f32; 3]], colours: &[[u8; 3]]) -> GaussianParams {
        self.analytic().initialise(points, colours)
    }
}

/// Settings of the analytic initialiser.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AnalyticInitialiser {
    /// Neighbours whose mean distance sets the scale.
    pub neighbours: usize,
    pub scale_min: f32,
    pub scale_max: f32,
    pub opacity: f32,
}

impl Default for AnalyticInitialiser {
    fn default() -> Self {
        AnalyticInitialiser { neighbours: 3, scale_min: 0.005, scale_max: 0.2, opacity: 0.9 }
    }
}

/// Mean distance from each point to its `k` nearest other points (0 for a lone point).
pub fn mean_neighbour_distance(points: &[[f32; 3]], k: usize) -> Vec<f32> {
    let n = points.len();
    let k = k.min(n.saturating_sub(1));
    if k == 0 {
        return vec![0.0; n];
    }
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(points).expect("finite points");
    let q = NonZeroUsize::new(k + 1).expect("k + 1 > 0");
    points
        .par_iter()
        .enumerate()
        .with_min_len(512)
        .map(|(i, p)| {
            let mut found: Vec<(f32, u32)> = tree
                .query(p)
                .nearest_n::<SquaredEuclidean<f32>>(q)
                .execute()
                .iter()
                .map(|r| (r.distance, r.item))
                .collect();
            match found.iter().position(|&(_, it)| it as usize == i) {
                Some(pos) => {
                    found.remove(pos);
                }
                None => {
                    found.pop();
                }
            }
            (found.iter().map(|&(d2, _)| (d2 as f64).sqrt()).sum::<f64>() / k as f64) as f32
        })
        .collect()
}

impl GaussianInitialiser for AnalyticInitialiser {
    fn describe(&self) -> String {
        format!(
            "analytic: isotropic scale = mean distance to {} nearest, clamped to [{}, {}] m; identity rotation; opacity {}",
            self.neighbours, self.scale_min, self.scale_max, self.opacity
        )
    }

    fn initialise(&self, points: &[[f32; 3]], _colours: &[[u8; 3]]) -> GaussianParams {
        let d = mean_neighbour_distance(points, self.neighbours);
        GaussianParams {
            quats: vec![[1.0, 0.0, 0.0, 0.0]; points.len()],
            scales: d.iter().map(|&s| [s.clamp(self.scale_min, self.scale_max); 3]).collect(),
            opacities: vec![self.opacity; points.len()],
        }
    }
}
