//! Search-Then-Query sampling (paper §3.2, Eq. 4–5): from the dense point cloud B_t to the
//! sparse primitives P′.
//!
//! 1. *Search*: an occupancy grid over the points (voxels holding at least
//!    `occupancy_min_points` points are occupied); a KD-tree over the occupied voxel
//!    centres; keep the points whose squared distance to the nearest occupied centre is
//!    below ε² (Eq. 4). This drops isolated points away from any well-observed surface.
//! 2. *Query*: for the kept points, the K nearest neighbours and the density
//!    1/Σ_j D_ij over them (D = Euclidean distance, the point itself excluded); keep
//!    Γ (density at or above the `density_quantile` quantile) ∪ Λ (peaks: density at
//!    least that of each of its K neighbours) (Eq. 5).

use std::collections::HashMap;
use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StqParams {
    /// Only points within this distance of the agent's camera are sampled, metres.
    pub radius: f64,
    /// Occupancy voxel edge, metres.
    pub voxel: f64,
    /// Points a voxel needs to count as occupied.
    pub occupancy_min_points: u32,
    /// ε of Eq. 4, metres.
    pub epsilon: f64,
    /// K of the density query.
    pub k: usize,
    /// Γ keeps densities at or above this quantile of the step's densities.
    pub density_quantile: f64,
}

impl Default for StqParams {
    fn default() -> Self {
        StqParams { radius: 10.0, voxel: 0.1, occupancy_min_points: 4, epsilon: 0.1, k: 16, density_quantile: 0.9 }
    }
}

/// The sampled subset of the input points.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StqResult {
    /// Indices into the input, ascending.
    pub keep: Vec<usize>,
    /// Density of each kept point.
    pub density: Vec<f32>,
    /// Member of Γ (density selection).
    pub dense: Vec<bool>,
    /// Member of Λ (local density maximum).
    pub peak: Vec<bool>,
    /// Points that passed the occupancy search (Eq. 4).
    pub searched: usize,
    /// The density threshold of Γ.
    pub threshold: f32,
}

fn voxel_key(p: &[f32; 3], size: f64) -> (i32, i32, i32) {
    ((p[0] as f64 / size).floor() as i32, (p[1] as f64 / size).floor() as i32, (p[2] as f64 / size).floor() as i32)
}

/// Centres of the occupied voxels, in key order.
pub fn occupied_centres(points: &[[f32; 3]], params: &StqParams) -> Vec<[f32; 3]> {
    let mut counts: HashMap<(i32, i32, i32), u32> = HashMap::new();
    for p in points {
        *counts.entry(voxel_key(p, params.voxel)).or_default() += 1;
    }
    let mut keys: Vec<(i32, i32, i32)> =
        counts.into_iter().filter(|&(_, c)| c >= params.occupancy_min_points).map(|(k, _)| k).collect();
    keys.sort_unstable();
    let s = params.voxel;
    keys.into_iter()
        .map(|(i, j, k)| [((i as f64 + 0.5) * s) as f32, ((j as f64 + 0.5) * s) as f32, ((k as f64 + 0.5) * s) as f32])
        .collect()
}

/// Density 1/Σ_j D_ij over the K nearest neighbours of each point (itself excluded), and
/// the neighbour indices. Returns (densities, neighbours row-major N × K).
pub fn densities(points: &[[f32; 3]], k: usize) -> (Vec<f32>, Vec<u32>) {
    let n = points.len();
    if n == 0 {
        return (Vec::new(), Vec::new());
    }
    let k = k.min(n - 1);
    if k == 0 {
        return (vec![f32::INFINITY; n], Vec::new());
    }
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice_parallel(points).expect("finite points");
    let q = NonZeroUsize::new(k + 1).expect("k + 1 > 0");
    let rows: Vec<(f32, Vec<u32>)> = points
        .par_iter()
        .enumerate()
        .with_min_len(512)
        .map(|(i, p)| {
            let found = tree.query(p).nearest_n::<SquaredEuclidean<f32>>(q).unsorted().execute();
            // Drop the point itself; with exact duplicates it may not come first.
            let mut nb: Vec<(f32, u32)> = found.iter().map(|r| (r.distance, r.item)).collect();
            match nb.iter().position(|&(_, it)| it as usize == i) {
                Some(pos) => {
                    nb.remove(pos);
                }
                None => {
                    nb.pop();
                }
            }
            let sum: f64 = nb.iter().map(|&(d2, _)| (d2 as f64).sqrt()).sum();
            ((1.0 / sum) as f32, nb.into_iter().map(|(_, it)| it).collect())
        })
        .collect();
    let mut dens = Vec::with_capacity(n);
    let mut nbrs = Vec::with_capacity(n * k);
    for (d, nb) in rows {
        dens.push(d);
        nbrs.extend(nb);
    }
    (dens, nbrs)
}

/// The `q` quantile (lower value at floor(q·(n−1))) of finite-or-infinite densities.
pub fn quantile(values: &[f32], q: f64) -> f32 {
    if values.is_empty() {
        return f32::INFINITY;
    }
    let mut v = values.to_vec();
    let idx = ((q.clamp(0.0, 1.0)) * (v.len() - 1) as f64).floor() as usize;
    let (_, nth, _) = v.select_nth_unstable_by(idx, |a, b| a.total_cmp(b));
    *nth
}

/// Search-Then-Query over `points` (already restricted to the radius by the caller).
pub fn search_then_query(points: &[[f32; 3]], params: &StqParams) -> StqResult {
    let centres = occupied_centres(points, params);
    if centres.is_empty() {
        return StqResult::default();
    }
    let grid: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(&centres).expect("finite centres");
    let eps2 = (params.epsilon * params.epsilon) as f32;
    let occupied: std::collections::HashSet<(i32, i32, i32)> =
        centres.iter().map(|c| voxel_key(c, params.voxel)).collect();
    let searched: Vec<usize> = points
        .par_iter()
        .enumerate()
        .with_min_len(1024)
        .filter(|(_, p)| {
            // A point in an occupied voxel is at most its distance to that voxel's centre from
            // the nearest centre: when that is already below ε, the tree is not needed.
            let key = voxel_key(p, params.voxel);
            if occupied.contains(&key) {
                let s = params.voxel;
                let own = [0, 1, 2].map(|a| {
                    let k = [key.0, key.1, key.2][a];
                    (p[a] - ((k as f64 + 0.5) * s) as f32).powi(2)
                });
                if own[0] + own[1] + own[2] < eps2 {
                    return true;
                }
            }
            grid.query(*p).nearest_one::<SquaredEuclidean<f32>>().execute().distance < eps2
        })
        .map(|(i, _)| i)
        .collect();
    let sub: Vec<[f32; 3]> = searched.iter().map(|&i| points[i]).collect();
    let (dens, nbrs) = densities(&sub, params.k);
    let k = if sub.is_empty() { 0 } else { params.k.min(sub.len() - 1) };
    let threshold = quantile(&dens, params.density_quantile);
    let mut out = StqResult { searched: sub.len(), threshold, ..StqResult::default() };
    for (s, &i) in searched.iter().enumerate() {
        let dense = dens[s] >= threshold;
        let peak = nbrs[s * k..(s + 1) * k].iter().all(|&j| dens[s] >= dens[j as usize]);
        if dense || peak {
            out.keep.push(i);
            out.density.push(dens[s]);
            out.dense.push(dense);
            out.peak.push(peak);
        }
    }
    out
}
