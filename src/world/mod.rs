//! Worlds: what the stages ask of a source of observations. A world has an id, renders
//! RGB-D at a pose where it can, and knows where an agent can walk (for candidate waypoints
//! and geodesic distances). `simulate` and the ground truth of `render` go through
//! [`World`] and nothing else, so every kind of world feeds the same datasets.

pub mod capture;
pub mod simulator;
pub mod vlnce;

use std::collections::BTreeMap;

use anyhow::{anyhow, Result};

use crate::geometry::{Intrinsics, Pose};
use crate::pipeline::PipelineConfig;
use crate::sim::navmap::NavMap;
use crate::sim::{self, candidates, Candidate, House, Rig, View};

/// One scene the stages observe.
pub enum World {
    /// A procedural house of the embedded simulator (exact ground truth at any pose).
    House(Box<House>),
}

impl World {
    /// Renders one RGB-D view; depth beyond `max_depth` reads 0.
    pub fn render_view(&self, pose: &Pose, intr: &Intrinsics, max_depth: f64) -> Result<View> {
        match self {
            World::House(h) => Ok(sim::render_view(&h.scene, pose, intr, max_depth)),
        }
    }

    /// Renders every view of the rig's panorama at an agent pose.
    pub fn render_panorama(&self, rig: &Rig, agent_position: [f64; 3], agent_heading: f64) -> Result<Vec<View>> {
        match self {
            World::House(h) => Ok(sim::render_panorama(&h.scene, rig, agent_position, agent_heading)),
        }
    }

    /// Where the agent can stand, when the world knows.
    pub fn nav(&self) -> Option<&NavMap> {
        match self {
            World::House(h) => Some(&h.nav),
        }
    }

    /// Candidate waypoints around an agent pose (the CWP-style rule of [`sim::candidates`]);
    /// none where the world has no navigability.
    pub fn candidates(&self, position: [f64; 3], heading: f64, min: f64, max: f64) -> Vec<Candidate> {
        self.nav().map(|nav| candidates(nav, position, heading, min, max)).unwrap_or_default()
    }
}

/// The worlds of one pipeline, built on first use and kept for the rest of the shard.
pub struct Worlds<'a> {
    cfg: &'a PipelineConfig,
    built: BTreeMap<String, World>,
}

impl<'a> Worlds<'a> {
    pub fn new(cfg: &'a PipelineConfig) -> Self {
        Worlds { cfg, built: BTreeMap::new() }
    }

    /// The world of a scene id; an error says why the id names no world of this pipeline.
    pub fn get(&mut self, scene_id: &str) -> Result<&World> {
        if !self.built.contains_key(scene_id) {
            let world = build(self.cfg, scene_id)?;
            self.built.insert(scene_id.to_string(), world);
        }
        Ok(&self.built[scene_id])
    }
}

fn build(cfg: &PipelineConfig, scene_id: &str) -> Result<World> {
    let k = simulator::scene_index(cfg, scene_id).ok_or_else(|| {
        anyhow!(
            "scene '{scene_id}' is not one of this pipeline's simulator scenes (simulator.seed = {}, scenes = {})",
            cfg.simulator.seed,
            cfg.simulator.scenes
        )
    })?;
    Ok(World::House(Box::new(simulator::scene_house(cfg, k))))
}
