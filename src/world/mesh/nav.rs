//! The navigable floor of a mesh world on the start's storey, as a [`NavMap`] grid: geodesic
//! distances then come from [`NavMap::shortest_path`] and
//! [`crate::sim::navmap::polyline_length`], as for the procedural houses.
//!
//! Each cell casts a vertical ray down from just below the surface over the start (its
//! ceiling). Surfaces facing down on the way (a ceiling, a door lintel, a table's underside)
//! are passed; the first surface facing up is the cell's floor. It is walkable when it lies
//! within a step of the start's floor, its slope is within the limit, nothing is above it for
//! an agent's height, and it is not the bottom of a solid (a down-facing face at the same
//! height: a wall standing on the floor, as in closed meshes such as our exports). The
//! walkable cells are then eroded by the agent's radius and only those joined to the start
//! are kept, like habitat's navmesh islands.
//!
//! Facing is read from the triangle's winding (counter-clockwise is the front, as glTF and
//! PLY writers do); a file wound the other way finds no floor and says so.

use anyhow::{bail, Result};
use rayon::prelude::*;

use super::MeshScene;
use crate::sim::navmap::NavMap;

/// The agent the floor is cast for. The defaults are habitat-sim's navmesh settings
/// (`NavMeshSettings`: cell 0.05 m, height 1.5 m, radius 0.1 m, climb 0.2 m, slope 45°).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavParams {
    /// Grid cell size in metres.
    pub cell: f64,
    /// Head room the agent needs above the floor.
    pub agent_height: f64,
    /// Clearance it keeps from anything it cannot stand on.
    pub agent_radius: f64,
    /// Steepest floor it stands on, in degrees from horizontal.
    pub max_slope_deg: f64,
    /// How far above or below the start's floor another cell's floor may be (habitat's
    /// `agent_max_climb`).
    pub step_height: f64,
}

impl Default for NavParams {
    fn default() -> Self {
        NavParams { cell: 0.05, agent_height: 1.5, agent_radius: 0.1, max_slope_deg: 45.0, step_height: 0.2 }
    }
}

/// Grids of more cells than this are refused (a unit mix-up, millimetres for metres).
const MAX_CELLS: usize = 100_000_000;
/// Hits closer than this along a ray are one surface (coincident faces of touching solids).
const SAME_SURFACE: f64 = 1e-6;
/// Rays start this far off the surfaces they leave.
const LIFT: f64 = 1e-3;

/// The navigable grid of `scene` for the storey of `start` (a floor point, as Habitat and
/// R2R-CE give agent positions).
pub fn nav_grid(scene: &MeshScene, params: &NavParams, start: [f64; 3]) -> Result<NavMap> {
    let p = params;
    for (name, v) in [("cell", p.cell), ("agent_height", p.agent_height), ("step_height", p.step_height)] {
        if !(v.is_finite() && v > 0.0) {
            bail!("nav grid: {name} must be a positive number of metres, not {v}");
        }
    }
    if !(p.agent_radius.is_finite() && p.agent_radius >= 0.0) {
        bail!("nav grid: agent_radius must be 0 or more metres, not {}", p.agent_radius);
    }
    if !(p.max_slope_deg > 0.0 && p.max_slope_deg < 90.0) {
        bail!("nav grid: max_slope_deg must be between 0 and 90 degrees, not {}", p.max_slope_deg);
    }
    let Some((lo, hi)) = scene.bounds() else { bail!("nav grid: the scene has no triangles") };
    let (sx, sy, sz) = (start[0], start[1], start[2]);
    let where_ = format!("({sx:.3}, {sy:.3}, {sz:.3})");
    let min_up = p.max_slope_deg.to_radians().cos();
    let up_facing = |tri: u32| {
        let n = scene.triangle_normal(tri);
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        len > 0.0 && n[1] > 0.0 && n[1] >= min_up * len
    };
    let faces_down = |tri: u32| scene.triangle_normal(tri)[1] < 0.0;

    // The start's floor: the first up-facing surface within a step above or below it.
    let top = sy + p.step_height;
    let floor = scene
        .hits_along([sx, top, sz], [0.0, -1.0, 0.0], 0.0, 2.0 * p.step_height)
        .into_iter()
        .find(|h| !faces_down(h.triangle))
        .map(|h| top - h.t);
    let Some(floor) = floor else {
        bail!("nav grid: no floor within {} m above or below the start {where_}", p.step_height)
    };
    // Rays start just below the surface over the start, or an agent's height up without one.
    let origin_y = match scene.intersect([sx, floor + LIFT, sz], [0.0, 1.0, 0.0], 0.0, f64::INFINITY) {
        Some(h) if h.t > 2.0 * LIFT => floor + h.t,
        _ => sy + p.agent_height,
    };
    let lowest = floor - p.step_height;

    let cell = p.cell;
    let (x0, z0) = (lo[0], lo[2]);
    let nx = (((hi[0] - x0) / cell).ceil() as usize).max(1);
    let nz = (((hi[2] - z0) / cell).ceil() as usize).max(1);
    if nx.saturating_mul(nz) > MAX_CELLS {
        bail!("nav grid: {nx} x {nz} cells of {cell} m is too many (is the scene in metres?)");
    }
    let walkable_at = |x: f64, z: f64| -> bool {
        let o = [x, origin_y, z];
        let hits = scene.hits_along(o, [0.0, -1.0, 0.0], 0.0, origin_y - lowest + LIFT);
        let mut k = 0;
        while k < hits.len() {
            // One surface: every hit within SAME_SURFACE of the first.
            let t = hits[k].t;
            let group: Vec<u32> =
                hits[k..].iter().take_while(|h| h.t - t <= SAME_SURFACE).map(|h| h.triangle).collect();
            k += group.len();
            let any_up = group.iter().any(|&i| scene.triangle_normal(i)[1] > 0.0);
            if !any_up {
                // An underside (ceiling, lintel): the floor is further down.
                continue;
            }
            if group.iter().any(|&i| faces_down(i)) {
                // The bottom of a solid standing on this floor: inside a wall.
                return false;
            }
            let y = origin_y - t;
            if (y - floor).abs() > p.step_height || !group.iter().any(|&i| up_facing(i)) {
                return false;
            }
            return scene.intersect([x, y + LIFT, z], [0.0, 1.0, 0.0], 0.0, p.agent_height - LIFT).is_none();
        }
        false
    };
    let mut flags = vec![false; nx * nz];
    flags.par_chunks_mut(nx).enumerate().for_each(|(j, row)| {
        for (i, f) in row.iter_mut().enumerate() {
            *f = walkable_at(x0 + (i as f64 + 0.5) * cell, z0 + (j as f64 + 0.5) * cell);
        }
    });
    let flags = erode(&flags, nx, nz, cell, p.agent_radius);
    let mut map = NavMap::from_flags(x0, z0, cell, nx, nz, flags);
    let Some((si, sj)) = map.cell_of(sx, sz) else {
        bail!("nav grid: the start {where_} is outside the scene's bounds")
    };
    if map.keep_component_of(si, sj) == 0 {
        bail!(
            "nav grid: the start {where_} is not navigable (no head room of {} m, or within {} m of an obstacle)",
            p.agent_height,
            p.agent_radius
        );
    }
    Ok(map)
}

/// Clears every cell whose centre is closer than `radius` to a blocked cell's square (cells
/// outside the grid count as blocked).
fn erode(flags: &[bool], nx: usize, nz: usize, cell: f64, radius: f64) -> Vec<bool> {
    if radius <= 0.0 {
        return flags.to_vec();
    }
    let reach = (radius / cell).ceil() as i64 + 1;
    let offsets: Vec<(i64, i64)> = (-reach..=reach)
        .flat_map(|dj| (-reach..=reach).map(move |di| (di, dj)))
        .filter(|&(di, dj)| {
            let gap = |d: i64| ((d.abs() as f64) - 0.5).max(0.0) * cell;
            let (gx, gz) = (gap(di), gap(dj));
            (di, dj) != (0, 0) && (gx * gx + gz * gz).sqrt() < radius
        })
        .collect();
    let mut out = vec![false; nx * nz];
    out.par_chunks_mut(nx).enumerate().for_each(|(j, row)| {
        for (i, o) in row.iter_mut().enumerate() {
            *o = flags[j * nx + i]
                && offsets.iter().all(|&(di, dj)| {
                    let (a, b) = (i as i64 + di, j as i64 + dj);
                    a >= 0 && b >= 0 && a < nx as i64 && b < nz as i64 && flags[b as usize * nx + a as usize]
                });
        }
    });
    out
}
