//! Where `unitedvln splat` looks from, and which part holds an episode: so one command
//! renders a meaningful view of a pipeline's output without hand-written cameras.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::StringArray;

use super::SplatCamera;
use crate::dataset::trajectories::read_step_context;
use crate::dataset::{self, column, part_name};
use crate::pipeline::manifest::Manifest;
use crate::pipeline::shard_of;
use crate::sim::Rig;

/// The part of a sharded dataset that holds `episode`: the manifest's shard count and the
/// episode's shard (the same rule every stage uses), else the one part there is.
pub fn episode_part(dataset_dir: &Path, dataset_name: &str, episode: Option<&str>) -> Result<PathBuf> {
    let parts = crate::inspect::parts(dataset_dir)?;
    match (Manifest::read(dataset_dir)?, episode) {
        (Some(m), Some(e)) => {
            let p = dataset_dir.join(part_name(shard_of(e, m.shards), m.shards));
            if !p.exists() {
                bail!("{}: the part that would hold episode {e} is missing ({})", dataset_dir.display(), p.display());
            }
            Ok(p)
        }
        (_, _) if parts.len() == 1 => Ok(parts[0].clone()),
        (_, None) => bail!(
            "{} holds {} parts: name the episode with --episode (some of its episodes: {})",
            dataset_dir.display(),
            parts.len(),
            episode_ids(&parts, dataset_name, 5)?.join(", ")
        ),
        (None, Some(e)) => {
            for p in &parts {
                if episode_ids(std::slice::from_ref(p), dataset_name, usize::MAX)?.iter().any(|id| id == e) {
                    return Ok(p.clone());
                }
            }
            bail!("{}: no part holds episode {e}", dataset_dir.display())
        }
    }
}

/// Up to `n` distinct episode ids of the parts, in order of appearance.
pub fn episode_ids(parts: &[PathBuf], dataset_name: &str, n: usize) -> Result<Vec<String>> {
    let spec = dataset::spec(dataset_name)?;
    let mut out: Vec<String> = Vec::new();
    for p in parts {
        for batch in dataset::open_part(p, spec, 1 << 16)? {
            let batch = batch?;
            let ids = column::<StringArray>(&batch, "episode_id", p)?;
            for id in ids.iter().flatten() {
                if out.last().is_none_or(|l| l != id) && !out.iter().any(|o| o == id) {
                    out.push(id.to_string());
                    if out.len() >= n {
                        return Ok(out);
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Cameras of a recorded step: `Recorded` is the agent's own panorama at that step, as the
/// simulator rendered it; `Candidates` is a panorama at every candidate waypoint of the
/// step, at camera height and the agent's heading (what the render stage renders).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepViews {
    Recorded,
    Candidates,
}

/// The cameras of one step, each with a label saying what it is.
pub fn step_cameras(
    trajectories: &Path,
    episode: &str,
    step: u32,
    which: StepViews,
) -> Result<Vec<(String, SplatCamera)>> {
    let part = if trajectories.is_dir() {
        episode_part(trajectories, "trajectories", Some(episode))?
    } else {
        trajectories.to_path_buf()
    };
    let ctx = read_step_context(&part)?
        .into_iter()
        .find(|s| s.episode_id == episode && s.step == step)
        .ok_or_else(|| anyhow!("{}: no step {step} of episode {episode}", part.display()))?;
    let (_, first_pose, intr) =
        ctx.views.first().copied().ok_or_else(|| anyhow!("{}: step without views", part.display()))?;
    Ok(match which {
        StepViews::Recorded => ctx
            .views
            .iter()
            .map(|(v, pose, intr)| (format!("recorded view {v}"), SplatCamera::from_pose(pose, intr)))
            .collect(),
        StepViews::Candidates => {
            if ctx.candidates.is_empty() {
                bail!("{}: step {step} of episode {episode} has no candidate waypoints", part.display());
            }
            let rig = Rig {
                intrinsics: intr,
                views: ctx.views.len() as u32,
                camera_height: first_pose.translation.y - ctx.agent_position[1],
                max_depth: f64::INFINITY,
            };
            let mut out = Vec::new();
            for (k, c) in ctx.candidates.iter().enumerate() {
                for v in 0..rig.views {
                    let pose = rig.pose(c.position, ctx.agent_heading, v);
                    out.push((
                        format!("candidate {k} ({:.2} m at {:.0}°), view {v}", c.distance, c.angle.to_degrees()),
                        SplatCamera::from_pose(&pose, &intr),
                    ));
                }
            }
            out
        }
    })
}

/// The `trajectories` dataset beside a `gaussians` dataset or part of the same root.
pub fn sibling_trajectories(gaussians: &Path) -> Result<PathBuf> {
    let dir = if gaussians.is_dir() {
        gaussians.to_path_buf()
    } else {
        gaussians.parent().unwrap_or(Path::new(".")).to_path_buf()
    };
    let root = dir.parent().unwrap_or(Path::new("."));
    let t = root.join("trajectories");
    if !t.is_dir() {
        return Err(anyhow!("no trajectories dataset at {}", t.display()))
            .context("the recorded and candidate cameras come from trajectories: pass --trajectories DIR");
    }
    Ok(t)
}
