//! The embedded simulator's worlds: which houses a pipeline's `[simulator]` section makes,
//! and the episodes planned in them. Planning is cheap (floor plans and grid paths), so the
//! `episodes` stage plans every scene on every shard and the stages after it rebuild the
//! houses the same way from the same config.

use anyhow::{anyhow, Result};

use crate::pipeline::PipelineConfig;
use crate::sim::{self, sample_episode, Episode, House};

/// One planned episode of a simulator scene.
#[derive(Debug, Clone)]
pub struct PlannedEpisode {
    pub episode_id: String,
    pub scene_id: String,
    pub episode: Episode,
}

/// The house of scene `k` of the config's simulator.
pub fn scene_house(cfg: &PipelineConfig, k: u32) -> House {
    House::generate(sim::scene_seed(cfg.simulator.seed, k), &cfg.house_params())
}

/// Index of a scene id among the config's simulator scenes.
pub fn scene_index(cfg: &PipelineConfig, scene_id: &str) -> Option<u32> {
    (0..cfg.simulator.scenes as u32).find(|&k| sim::scene_id(cfg.simulator.seed, k) == scene_id)
}

/// The episodes of one scene, in id order.
pub fn plan_scene(cfg: &PipelineConfig, k: u32, house: &House) -> Result<Vec<PlannedEpisode>> {
    let scene_id = sim::scene_id(cfg.simulator.seed, k);
    let params = cfg.episode_params();
    let mut out = Vec::new();
    for j in 0..cfg.simulator.episodes_per_scene as u32 {
        // A few seeds per episode slot: a small house can fail to fit a path in max_steps.
        let episode = (0..64u32)
            .find_map(|attempt| sample_episode(house, sim::scene_seed(house.seed, 1000 + j * 64 + attempt), &params))
            .ok_or_else(|| {
                anyhow!(
                    "scene {scene_id}: no episode fits simulator.max_steps = {} (raise it)",
                    cfg.simulator.max_steps
                )
            })?;
        out.push(PlannedEpisode { episode_id: sim::episode_id(&scene_id, j), scene_id: scene_id.clone(), episode });
    }
    Ok(out)
}
