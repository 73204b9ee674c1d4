//! The embedded simulator: procedural houses, a ray caster that renders RGB-D views at any
//! pose, episodes with reference paths and instructions, and candidate waypoints.
//!
//! It stands in for Habitat on Matterport3D/HM3D so the whole pipeline runs with nothing
//! installed, and it gives exact ground truth at any viewpoint for the render stages.

pub mod episode;
pub mod house;
pub mod navmap;
pub mod scene;
pub mod texture;

use nalgebra::Vector3;
use rayon::prelude::*;

use crate::geometry::{view_heading, Intrinsics, Pose};
pub use episode::{candidates, sample_episode, Candidate, Episode, EpisodeParams};
pub use house::{House, HouseParams};
pub use scene::{Object, Scene, Shape};

/// One rendered RGB-D view.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// Row-major, width·height·3.
    pub rgb: Vec<u8>,
    /// Planar depth in metres; 0 where nothing was hit within the maximum depth.
    pub depth: Vec<f32>,
}

/// The camera rig of the agent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rig {
    pub intrinsics: Intrinsics,
    pub views: u32,
    /// Camera height above the agent's floor position.
    pub camera_height: f64,
    pub max_depth: f64,
}

impl Rig {
    pub fn pose(&self, agent_position: [f64; 3], agent_heading: f64, view: u32) -> Pose {
        let p = Vector3::new(agent_position[0], agent_position[1] + self.camera_height, agent_position[2]);
        Pose::from_heading(p, view_heading(agent_heading, view, self.views))
    }
}

/// Renders one view. Surfaces farther than `max_depth` read depth 0 (no measurement), so
/// nothing downstream mistakes the clip distance for a surface.
pub fn render_view(scene: &Scene, pose: &Pose, intr: &Intrinsics, max_depth: f64) -> View {
    let (w, h) = (intr.width as usize, intr.height as usize);
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0f32; w * h];
    rgb.par_chunks_mut(w * 3).zip(depth.par_chunks_mut(w)).enumerate().for_each(|(i, (rgb_row, depth_row))| {
        render_row(scene, pose, intr, max_depth, i, rgb_row, depth_row);
    });
    View { rgb, depth }
}

fn render_row(
    scene: &Scene,
    pose: &Pose,
    intr: &Intrinsics,
    max_depth: f64,
    i: usize,
    rgb_row: &mut [u8],
    depth_row: &mut [f32],
) {
    let o = pose.translation;
    for j in 0..intr.width as usize {
        // Direction with camera z = 1, so the hit parameter is the planar depth.
        let d_cam = intr.ray_direction(j as f64 + 0.5, i as f64 + 0.5);
        let d = pose.rotation * d_cam;
        // Trace a little past the maximum so the cut is decided on depth, not on t_max.
        match scene.trace([o.x, o.y, o.z], [d.x, d.y, d.z], max_depth * 1.5 + 1.0) {
            Some((t, c)) => {
                for k in 0..3 {
                    rgb_row[3 * j + k] = (c[k].clamp(0.0, 1.0) * 255.0).round() as u8;
                }
                depth_row[j] = if t <= max_depth { t as f32 } else { 0.0 };
            }
            None => {
                rgb_row[3 * j..3 * j + 3].fill(0);
                depth_row[j] = 0.0;
            }
        }
    }
}

/// Renders all views of the panorama at an agent pose (rows of every view in parallel).
pub fn render_panorama(scene: &Scene, rig: &Rig, agent_position: [f64; 3], agent_heading: f64) -> Vec<View> {
    let intr = rig.intrinsics;
    let (w, h) = (intr.width as usize, intr.height as usize);
    let poses: Vec<Pose> = (0..rig.views).map(|v| rig.pose(agent_position, agent_heading, v)).collect();
    let mut rgb = vec![0u8; rig.views as usize * w * h * 3];
    let mut depth = vec![0f32; rig.views as usize * w * h];
    rgb.par_chunks_mut(w * 3).zip(depth.par_chunks_mut(w)).enumerate().for_each(|(row, (rgb_row, depth_row))| {
        let (v, i) = (row / h, row % h);
        render_row(scene, &poses[v], &intr, rig.max_depth, i, rgb_row, depth_row);
    });
    (0..rig.views as usize)
        .map(|v| View {
            rgb: rgb[v * w * h * 3..(v + 1) * w * h * 3].to_vec(),
            depth: depth[v * w * h..(v + 1) * w * h].to_vec(),
        })
        .collect()
}

/// Seed of scene `k` of a simulator seed (SplitMix64 of both, so scenes are independent).
pub fn scene_seed(seed: u64, k: u32) -> u64 {
    let mut z = seed.wrapping_add((k as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

pub fn scene_id(seed: u64, k: u32) -> String {
    format!("simhouse-{seed}-{k:03}")
}

pub fn episode_id(scene_id: &str, j: u32) -> String {
    format!("{scene_id}-ep{j:03}")
}
