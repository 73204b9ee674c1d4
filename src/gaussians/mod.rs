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

/// Settings of the analytic initialiser (`[gaussians]` in the pipeline TOML).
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
