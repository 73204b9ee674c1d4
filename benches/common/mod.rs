//! The benchmark episode: one episode of scene 0 of the default pipeline, `n` steps.

use unitedvln::pipeline::PipelineConfig;
use unitedvln::sim::episode::step_headings;
use unitedvln::sim::House;
use unitedvln::stages::project::simulated_step_points;
use unitedvln::world::simulator::{plan_scene, scene_house};

/// A step: camera centre, new points, their colours.
pub type Step = ([f64; 3], Vec<[f32; 3]>, Vec<[u8; 3]>);

/// `n` positions evenly spaced along the polyline through `pts`.
fn along(pts: &[[f64; 3]], n: usize) -> Vec<[f64; 3]> {
    let seg: Vec<f64> =
        pts.windows(2).map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][2] - w[0][2]).powi(2)).sqrt()).collect();
    let total: f64 = seg.iter().sum();
    (0..n)
        .map(|i| {
            let mut s = total * i as f64 / (n - 1) as f64;
            for (k, &l) in seg.iter().enumerate() {
                if s <= l || k == seg.len() - 1 {
                    let f = if l > 0.0 { (s / l).min(1.0) } else { 0.0 };
                    return [0, 1, 2].map(|a| pts[k][a] + f * (pts[k + 1][a] - pts[k][a]));
                }
                s -= l;
            }
            unreachable!("a polyline has a segment")
        })
        .collect()
}

/// The longest planned episode of scene 0 with `simulator.max_steps = n`; a house too small
/// for `n` waypoints 2 m apart gets its path walked in `n` evenly spaced steps instead.
/// Returns a description and the steps.
#[allow(dead_code)]
pub fn episode(cfg: &mut PipelineConfig, n: usize) -> (String, Vec<Step>) {
    let rig = cfg.rig();
    let (what, house, poses) = episode_poses(cfg, n);
    let steps = poses.iter().map(|&(p, h)| simulated_step_points(&house.scene, &rig, p, h)).collect();
    (what, steps)
}

/// The agent poses (floor position, heading) of [`episode`]'s steps, with the house and a
/// description.
pub fn episode_poses(cfg: &mut PipelineConfig, n: usize) -> (String, House, Vec<([f64; 3], f64)>) {
    cfg.simulator.max_steps = n as i64;
    let house = scene_house(cfg, 0);
    let ep = plan_scene(cfg, 0, &house)
        .unwrap()
        .into_iter()
        .map(|p| p.episode)
        .max_by(|a, b| a.geodesic_distance.total_cmp(&b.geodesic_distance))
        .unwrap();
    let planned = ep.waypoints.len();
    let waypoints = if planned == n { ep.waypoints.clone() } else { along(&ep.waypoints, n) };
    let headings = step_headings(ep.headings[0], &waypoints);
    let what = format!("episode: {planned} planned waypoints, {n} steps over {:.1} m", ep.geodesic_distance);
    (what, house, waypoints.into_iter().zip(headings).collect())
}
