//! Worlds: what the stages ask of a source of observations. A world has an id, renders
//! RGB-D at a pose where it can, and knows where an agent can walk (for candidate waypoints
//! and geodesic distances). `simulate` and the ground truth of `render` go through
//! [`World`] and nothing else, so every kind of world feeds the same datasets.
//!
//! Two kinds are built here: the embedded simulator's procedural houses and triangle-mesh
//! scenes (habitat's `data/scene_datasets` files: Matterport3D GLBs, ScanNet PLYs, OBJ).
//! Posed RGB-D captures ([`capture`]) hold recorded frames only; they are read by their own
//! reader, not rendered.

pub mod capture;
pub mod mesh;
pub mod simulator;
pub mod vlnce;

use std::path::PathBuf;
use std::sync::Mutex;

use anyhow::{anyhow, bail, Result};

use crate::geometry::{Intrinsics, Pose};
use crate::pipeline::{PipelineConfig, UpAxisChoice, WorldKind};
use crate::sim::navmap::NavMap;
use crate::sim::{self, candidates, Candidate, House, Rig, View};
use mesh::{MeshOptions, MeshScene, NavParams, UpAxis};

/// One scene the stages observe.
pub enum World {
    /// A procedural house of the embedded simulator (exact ground truth at any pose).
    House(Box<House>),
    /// A triangle-mesh scene; its nav grids are cast per storey on first use.
    Mesh(MeshWorld),
    /// A posed RGB-D capture: recorded frames only, no new poses, no navigability.
    Capture(CaptureWorld),
}

pub struct CaptureWorld {
    pub index: capture::CaptureIndex,
    pub holdout_every: usize,
}

impl CaptureWorld {
    /// Frame `k` is held out: frames N−1, 2N−1, … of every N.
    pub fn is_held_out(&self, k: usize) -> bool {
        self.holdout_every > 0 && k % self.holdout_every == self.holdout_every - 1
    }

    /// The frames that are steps of the capture's episode, in order.
    pub fn step_frames(&self) -> Vec<usize> {
        (0..self.index.frames.len()).filter(|&k| !self.is_held_out(k)).collect()
    }

    pub fn held_out_frames(&self) -> Vec<usize> {
        (0..self.index.frames.len()).filter(|&k| self.is_held_out(k)).collect()
    }
}

/// The episode and scene id of a capture: its id with `/` (7-Scenes' `chess/seq-01`) as `-`.
pub fn capture_episode_id(index: &capture::CaptureIndex) -> String {
    index.id.replace(['/', '\\'], "-")
}

/// Habitat heading of a camera's forward axis projected on the floor (0 looks along −Z).
pub fn camera_heading(pose: &Pose) -> f64 {
    let f = pose.rotation * nalgebra::Vector3::z();
    crate::geometry::heading_of(f.x, f.z)
}

/// Opens the pipeline's capture.
pub fn open_capture(cfg: &PipelineConfig) -> Result<CaptureWorld> {
    let c = &cfg.capture;
    let options = capture::CaptureOptions {
        depth_scale: (c.depth_scale > 0.0).then_some(c.depth_scale),
        invalid_depth: (c.invalid_depth >= 0).then_some(c.invalid_depth as u16),
        intrinsics: (c.intrinsics.len() == 6).then(|| Intrinsics {
            fx: c.intrinsics[0],
            fy: c.intrinsics[1],
            cx: c.intrinsics[2],
            cy: c.intrinsics[3],
            width: c.intrinsics[4] as u32,
            height: c.intrinsics[5] as u32,
        }),
    };
    let index = capture::CaptureIndex::open(&c.path, &options).map_err(|e| anyhow!("capture.path: {e:#}"))?;
    if index.frames.is_empty() {
        bail!("capture.path: {} holds no frames with a finite pose", c.path.display());
    }
    Ok(CaptureWorld { index, holdout_every: c.holdout_every as usize })
}

pub struct MeshWorld {
    pub path: PathBuf,
    pub scene: MeshScene,
    nav_params: NavParams,
    /// (floor height of the storey, its grid).
    storeys: Mutex<Vec<(f64, std::sync::Arc<NavMap>)>>,
}

/// Floors this close in height are one storey (stairs and ramps aside, storeys of a house
/// are metres apart; floor noise of a scan is centimetres).
const STOREY_TOLERANCE: f64 = 0.5;

impl MeshWorld {
    /// The nav grid of the storey whose floor is at `position`.
    pub fn nav_at(&self, position: [f64; 3]) -> Result<std::sync::Arc<NavMap>> {
        let mut storeys = self.storeys.lock().expect("nav grid lock");
        if let Some((_, nav)) = storeys.iter().find(|(y, _)| (y - position[1]).abs() < STOREY_TOLERANCE) {
            return Ok(nav.clone());
        }
        let nav = std::sync::Arc::new(
            mesh::nav_grid(&self.scene, &self.nav_params, position)
                .map_err(|e| anyhow!("{}: {e:#}", self.path.display()))?,
        );
        storeys.push((position[1], nav.clone()));
        Ok(nav)
    }
}

impl World {
    /// Renders one RGB-D view; depth beyond `max_depth` reads 0.
    pub fn render_view(&self, pose: &Pose, intr: &Intrinsics, max_depth: f64) -> Result<View> {
        match self {
            World::House(h) => Ok(sim::render_view(&h.scene, pose, intr, max_depth)),
            World::Mesh(m) => Ok(m.scene.render_view(pose, intr, max_depth)),
            World::Capture(c) => {
                bail!("capture {}: a capture holds recorded frames only and cannot render new poses", c.index.id)
            }
        }
    }

    /// Renders every view of the rig's panorama at an agent pose.
    pub fn render_panorama(&self, rig: &Rig, agent_position: [f64; 3], agent_heading: f64) -> Result<Vec<View>> {
        match self {
            World::House(h) => Ok(sim::render_panorama(&h.scene, rig, agent_position, agent_heading)),
            World::Mesh(_) | World::Capture(_) => (0..rig.views)
                .map(|v| self.render_view(&rig.pose(agent_position, agent_heading, v), &rig.intrinsics, rig.max_depth))
                .collect(),
        }
    }

    /// The geodesic distance (metres): the shortest walkable floor path between two points
    /// on the nav map of `from`'s storey, as VLN-CE measures distance to goal. None where no
    /// path joins them (a point off the map) and in a capture, which has no nav map.
    pub fn geodesic_distance(&self, from: [f64; 3], to: [f64; 3]) -> Result<Option<f64>> {
        let path = |nav: &NavMap| {
            nav.shortest_path((from[0], from[2]), (to[0], to[2])).map(|p| crate::sim::navmap::polyline_length(&p))
        };
        match self {
            World::House(h) => Ok(path(&h.nav)),
            World::Mesh(m) => Ok(path(&*m.nav_at(from)?)),
            World::Capture(_) => Ok(None),
        }
    }

    /// Candidate waypoints around an agent pose (the CWP-style rule of [`sim::candidates`]
    /// on the world's nav grid at the agent's storey).
    pub fn candidates(&self, position: [f64; 3], heading: f64, min: f64, max: f64) -> Result<Vec<Candidate>> {
        match self {
            World::House(h) => Ok(candidates(&h.nav, position, heading, min, max)),
            World::Mesh(m) => Ok(candidates(&*m.nav_at(position)?, position, heading, min, max)),
            World::Capture(_) => Ok(Vec::new()),
        }
    }
}

/// The settings that decide what a world renders and where its agent can walk, for the
/// config hashes of the stages that observe it (a simulator pipeline's hash does not move
/// when an unused `[world]` key does).
pub fn world_config(cfg: &PipelineConfig) -> serde_json::Value {
    match cfg.world.kind {
        WorldKind::Simulator => serde_json::json!({ "simulator": cfg.simulator }),
        WorldKind::Mesh => {
            serde_json::json!({ "world": cfg.world, "candidates": [cfg.simulator.candidate_min, cfg.simulator.candidate_max] })
        }
        WorldKind::Capture => serde_json::json!({ "capture": cfg.capture }),
    }
}

/// The capture, or the scenes folder of a mesh world, is there (episode files are checked
/// by `episodes`).
pub fn preflight(cfg: &PipelineConfig) -> Result<()> {
    if cfg.world.kind == WorldKind::Capture && !cfg.capture.path.exists() {
        bail!(
            "capture.path: {} does not exist (a transforms.json, or a 7-Scenes / BundleFusion folder)",
            cfg.capture.path.display()
        );
    }
    if cfg.world.kind == WorldKind::Mesh && !cfg.world.scenes_dir.is_dir() {
        bail!(
            "world.scenes_dir: {} is not a folder (habitat's data/scene_datasets: scene ids such as mp3d/<scan>/<scan>.glb are found under it)",
            cfg.world.scenes_dir.display()
        );
    }
    Ok(())
}

/// The file of a mesh scene: `scenes_dir/<scene id>`.
pub fn scene_file(cfg: &PipelineConfig, scene_id: &str) -> PathBuf {
    cfg.world.scenes_dir.join(scene_id)
}

/// The up axis a mesh scene is read with.
pub fn up_axis(cfg: &PipelineConfig, scene_id: &str) -> UpAxis {
    match cfg.world.up_axis {
        UpAxisChoice::Auto => UpAxis::default_for_scene_id(scene_id),
        UpAxisChoice::Y => UpAxis::Y,
        UpAxisChoice::Z => UpAxis::Z,
    }
}

/// The world a shard is observing: one at a time, so memory is bounded by the largest
/// scene (an MP3D mesh with its textures is hundreds of MB), not by the number of scenes
/// a shard visits. Episode ids sort scene by scene (`{split}-{scan}-{id}` for VLN-CE,
/// `{house}-epNNN` for the simulator), and every stage walks its part in id order, so each
/// scene is built once per split and shard.
pub struct Worlds<'a> {
    cfg: &'a PipelineConfig,
    current: Option<(String, World)>,
}

impl<'a> Worlds<'a> {
    pub fn new(cfg: &'a PipelineConfig) -> Self {
        Worlds { cfg, current: None }
    }

    /// The world of a scene id; an error says why the id names no world of this pipeline.
    pub fn get(&mut self, scene_id: &str) -> Result<&World> {
        if self.current.as_ref().is_none_or(|(id, _)| id != scene_id) {
            // Drop the previous world before building the next: never two scenes at once.
            self.current = None;
            self.current = Some((scene_id.to_string(), build(self.cfg, scene_id)?));
        }
        Ok(&self.current.as_ref().expect("built above").1)
    }
}

fn build(cfg: &PipelineConfig, scene_id: &str) -> Result<World> {
    match cfg.world.kind {
        WorldKind::Capture => {
            let c = open_capture(cfg)?;
            let id = capture_episode_id(&c.index);
            if id != scene_id {
                bail!(
                    "scene '{scene_id}' is not this pipeline's capture ({id}, capture.path = {})",
                    cfg.capture.path.display()
                );
            }
            Ok(World::Capture(c))
        }
        WorldKind::Simulator => {
            let k = simulator::scene_index(cfg, scene_id).ok_or_else(|| {
                anyhow!(
                    "scene '{scene_id}' is not one of this pipeline's simulator scenes (simulator.seed = {}, scenes = {})",
                    cfg.simulator.seed,
                    cfg.simulator.scenes
                )
            })?;
            Ok(World::House(Box::new(simulator::scene_house(cfg, k))))
        }
        WorldKind::Mesh => {
            let path = scene_file(cfg, scene_id);
            if !path.is_file() {
                bail!("scene '{scene_id}': no scene file at {} (world.scenes_dir + scene id)", path.display());
            }
            let scene = MeshScene::load(&path, &MeshOptions { up_axis: up_axis(cfg, scene_id) })?;
            let w = &cfg.world;
            let nav_params = NavParams {
                cell: w.nav_cell,
                agent_height: w.agent_height,
                agent_radius: w.agent_radius,
                max_slope_deg: w.max_slope_deg,
                step_height: w.step_height,
            };
            Ok(World::Mesh(MeshWorld { path, scene, nav_params, storeys: Mutex::new(Vec::new()) }))
        }
    }
}
