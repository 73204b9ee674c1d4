//! The discrete half of the renderer: which samples of each ray are rendered and which
//! points of M each one aggregates (supp. A.3).
//!
//! - *Search*: a sample with no point of M within R̂ is skipped. Each ray is marched with
//!   the KD-tree's nearest-point distance d as the bound: a sample at distance d > R̂
//!   proves every sample within d − R̂ further along the ray empty too (triangle
//!   inequality), so whole stretches of empty space cost one query. The answer is the exact
//!   one (the bound only skips questions), so skipped samples are exactly those with no
//!   neighbour within R̂.
//! - *Query*: the K nearest points within R (kiddo), ordered by (distance, index), ties
//!   to the lower index exactly as a brute-force search has them (the tree's own K-nearest
//!   search may drop a duplicate point with the lower index at the K-th place, so the ball
//!   of the K-th distance is collected whole and sorted in f64). Along a ray, a sample
//!   after one with K neighbours searches only the ball of radius (that sample's K-th
//!   distance + the distance between the two): by the triangle inequality it holds K
//!   points, so one radius search of a ball barely wider than the answer replaces a
//!   K-nearest search of the ball of R.
//! - Each neighbour k of a sample p gets Eq. 9's weight c_k = s_k·w_k/Σw, w_k =
//!   1/‖h_k − p‖, and the geometric code φ1 reads: (h_k − p in the view's camera frame,
//!   sin and cos of θ_k − ψ with ψ the ray's yaw, s_k).
//!
//! Distances and weights are f64 (from the f32 cloud); the KD-tree proposes candidates in f32.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::rays::{sample_depths, RayGrid};
use super::{Sampling, VolumeSettings};
use crate::dataset::feature_cloud::FeatureCloud;

/// Distances below this (metres) count as this in w = 1/‖h − p‖, so a sample that lands on
/// a point gets a large finite weight rather than an infinite one.
pub const MIN_DISTANCE: f64 = 1e-3;

/// δ of the last sample of a ray in HNR's variant (its code's 1e10: the last sample takes
/// whatever transmittance is left).
pub const HNR_LAST_DELTA: f64 = 1e10;

/// Points of M with a KD-tree over their positions.
pub struct CloudIndex<'a> {
    pub cloud: &'a FeatureCloud,
    tree: Option<ImmutableKdTree<f32, 3>>,
    /// (sin θ, cos θ) of each point, so θ − ψ per neighbour is two products.
    direction: Vec<(f64, f64)>,
}

impl<'a> CloudIndex<'a> {
    pub fn new(cloud: &'a FeatureCloud) -> Self {
        let tree = if cloud.is_empty() {
            None
        } else {
            Some(ImmutableKdTree::new_from_slice(&cloud.xyz).expect("feature-cloud positions are checked finite"))
        };
        let direction = cloud.theta.iter().map(|&t| (t as f64).sin_cos()).collect();
        CloudIndex { cloud, tree, direction }
    }

    fn distance(&self, i: usize, p: &[f64; 3]) -> f64 {
        let h = self.cloud.xyz[i];
        ((h[0] as f64 - p[0]).powi(2) + (h[1] as f64 - p[1]).powi(2) + (h[2] as f64 - p[2]).powi(2)).sqrt()
    }

    /// Distance from `p` to its nearest point (infinite for an empty cloud).
    pub fn nearest_distance(&self, p: &[f64; 3]) -> f64 {
        let Some(tree) = &self.tree else { return f64::INFINITY };
        let q = [p[0] as f32, p[1] as f32, p[2] as f32];
        let r = tree.query(&q).nearest_one::<SquaredEuclidean<f32>>().execute();
        self.distance(r.item as usize, p)
    }

    /// The `k` nearest points within `radius` of `p` (distance ≤ radius), as (distance,
    /// index) ascending, ties to the lower index: the brute-force answer in f64.
    pub fn nearest_within(&self, p: &[f64; 3], k: usize, radius: f64) -> Vec<(f64, u32)> {
        self.nearest_within_bounded(p, k, radius, radius)
    }

    /// [`CloudIndex::nearest_within`] for a caller that knows `k` points within `bound` of
    /// `p`: the tree searches only that ball.
    pub fn nearest_within_bounded(&self, p: &[f64; 3], k: usize, radius: f64, bound: f64) -> Vec<(f64, u32)> {
        let Some(tree) = &self.tree else { return Vec::new() };
        if k == 0 {
            return Vec::new();
        }
        let q = [p[0] as f32, p[1] as f32, p[2] as f32];
        // The tree measures in f32: its balls get a margin, the answer is decided in f64.
        let ball2 = |d: f64| ((d * (1.0 + 1e-5) + 1e-5).powi(2)) as f32;
        // K + 1 by the tree's f32 distances: every point it leaves out is at least as far as
        // the (K+1)-th in f32, so none can take the K-th place unless the K-th and (K+1)-th
        // are within f32 rounding of each other (duplicate points are).
        let more = NonZeroUsize::new(k + 1).expect("k + 1 > 0");
        let found = tree
            .query(&q)
            .nearest_n::<SquaredEuclidean<f32>>(more)
            .within(ball2(bound.min(radius)))
            .unsorted()
            .execute();
        let mut out = self.by_distance(p, found.iter().map(|r| r.item));
        let scale = p.iter().fold(1.0f64, |m, &x| m.max(x.abs()));
        if out.len() > k && out[k].0 - out[k - 1].0 <= 1e-4 * scale {
            // A possible tie at the K-th place: the ball of the K-th distance, whole.
            let all = tree.query(&q).within::<SquaredEuclidean<f32>>(ball2(out[k - 1].0)).unsorted().execute();
            out = self.by_distance(p, all.iter().map(|r| r.item));
        }
        out.truncate(k);
        out.retain(|&(d, _)| d <= radius);
        out
    }

    /// `points` with their exact distances to `p`, ascending by (distance, index).
    fn by_distance(&self, p: &[f64; 3], points: impl Iterator<Item = u32>) -> Vec<(f64, u32)> {
        let mut out: Vec<(f64, u32)> = points.map(|i| (self.distance(i as usize, p), i)).collect();
        out.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        out
    }
}

/// The samples to render and their neighbours, flattened: sample `i` belongs to slot
/// `slot[i]` = ray · slots + position along the ray.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Samples {
    pub rays: usize,
    /// Slots per ray: the sample count (search-then-query, dense) or HNR's samples per ray.
    pub slots: usize,
    pub slot: Vec<u32>,
    /// Planar depth of each sample.
    pub depth: Vec<f64>,
    /// δ of each sample in α = 1 − exp(−σδ).
    pub delta: Vec<f64>,
    /// Neighbours of sample i at `offsets[i]..offsets[i + 1]`.
    pub offsets: Vec<u32>,
    /// Index into M.
    pub point: Vec<u32>,
    /// c_k = s_k·w_k/Σw (Eq. 9, and Eq. 11 with γ_k = s_k).
    pub weight: Vec<f64>,
    /// φ1's geometric code of each neighbour: [Δx, Δy, Δz (camera frame), sin, cos, s],
    /// computed in f64 and stored as f32.
    pub geometry: Vec<[f32; 6]>,
    /// Samples the search looked at (rays × samples per ray).
    pub searched: usize,
    /// Samples the query ran at.
    pub queried: usize,
}

impl Samples {
    pub fn len(&self) -> usize {
        self.slot.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slot.is_empty()
    }

    pub fn ray_of(&self, sample: usize) -> usize {
        self.slot[sample] as usize / self.slots
    }

    pub fn neighbours(&self, sample: usize) -> std::ops::Range<usize> {
        self.offsets[sample] as usize..self.offsets[sample + 1] as usize
    }
}

/// The samples of one ray, flattened as in [`Samples`] (offsets relative to the ray).
#[derive(Default)]
struct RayPart {
    slot: Vec<u32>,
    depth: Vec<f64>,
    delta: Vec<f64>,
    counts: Vec<u32>,
    point: Vec<u32>,
    weight: Vec<f64>,
    geometry: Vec<[f32; 6]>,
    queried: usize,
}

impl RayPart {
    /// Appends a sample at `position` along ray `r` with its neighbours: Eq. 9's weights and
    /// φ1's geometric codes.
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        index: &CloudIndex,
        rays: &RayGrid,
        r: usize,
        slot: u32,
        depth: f64,
        delta: f64,
        neighbours: &[(f64, u32)],
    ) {
        let cloud = index.cloud;
        let rot = rays.world_to_camera[rays.view_of(r)];
        let (sin_yaw, cos_yaw) = rays.yaw[r].sin_cos();
        let p = rays.point(r, depth);
        self.slot.push(slot);
        self.depth.push(depth);
        self.delta.push(delta);
        self.counts.push(neighbours.len() as u32);
        let total: f64 = neighbours.iter().map(|&(d, _)| 1.0 / d.max(MIN_DISTANCE)).sum();
        for &(d, i) in neighbours {
            let i = i as usize;
            let h = cloud.xyz[i];
            let delta = [h[0] as f64 - p[0], h[1] as f64 - p[1], h[2] as f64 - p[2]];
            let cam = [0, 1, 2].map(|a| rot[a][0] * delta[0] + rot[a][1] * delta[1] + rot[a][2] * delta[2]);
            // sin and cos of θ − ψ.
            let (st, ct) = index.direction[i];
            let (sin_rel, cos_rel) = (st * cos_yaw - ct * sin_yaw, ct * cos_yaw + st * sin_yaw);
            let scale = cloud.scale[i] as f64;
            self.point.push(i as u32);
            self.weight.push(scale / d.max(MIN_DISTANCE) / total);
            self.geometry.push([cam[0], cam[1], cam[2], sin_rel, cos_rel, scale].map(|v| v as f32));
        }
    }
}

/// HNR's density proxy of a sample from its neighbour distances: 1/Σ_K d, a missing
/// neighbour (fewer than K within R, or none at a skipped sample) counting as R.
pub fn hnr_density(distances: &[f64], k: usize, radius: f64) -> f64 {
    let missing = k.saturating_sub(distances.len()) as f64;
    1.0 / (distances.iter().sum::<f64>() + missing * radius)
}

/// Local maxima as `scipy.signal.find_peaks` finds them with no conditions: strictly
/// greater than the left neighbour, then equal for a plateau, then strictly greater than
/// the right one; a plateau's peak is its middle (the left one of two); the ends are never peaks.
pub fn find_peaks(x: &[f64]) -> Vec<usize> {
    let mut peaks = Vec::new();
    if x.len() < 3 {
        return peaks;
    }
    let last = x.len() - 1;
    let mut i = 1;
    while i < last {
        if x[i - 1] < x[i] {
            let mut ahead = i + 1;
            while ahead < last && x[ahead] == x[i] {
                ahead += 1;
            }
            if x[ahead] < x[i] {
                peaks.push((i + ahead - 1) / 2);
                i = ahead;
            }
        }
        i += 1;
    }
    peaks
}

/// HNR's choice of `n` samples of a ray from the density proxy (notes §1.6 step 4):
/// k = max(n/2, n − #peaks) samples of highest density (ties to the nearer sample), then
/// the first n − k peaks by depth, sorted by depth. A sample can be picked twice (a peak
/// is often also among the densest); HNR renders it twice, and so does this.
pub fn hnr_pick(density: &[f64], n: usize) -> Vec<usize> {
    let peaks = find_peaks(density);
    let k = (n / 2).max(n.saturating_sub(peaks.len())).min(density.len());
    let mut order: Vec<usize> = (0..density.len()).collect();
    order.sort_by(|&a, &b| density[b].total_cmp(&density[a]).then(a.cmp(&b)));
    let mut picked: Vec<usize> = order[..k].to_vec();
    picked.extend(peaks.iter().take(n - k));
    picked.sort_unstable();
    picked
}

/// Chooses each ray's samples and their neighbours.
pub fn sample_rays(index: &CloudIndex, rays: &RayGrid, settings: &VolumeSettings) -> Samples {
    let depths = sample_depths(settings.near, settings.far, settings.samples);
    let spacing = if depths.len() > 1 { depths[1] - depths[0] } else { settings.far - settings.near };
    let (k, radius) = (settings.neighbours, settings.query_radius);
    let search = settings.sampling != Sampling::Dense;
    // A neighbour within R proves a point within R̂ when R ≤ R̂.
    let query_settles = settings.query_radius <= settings.search_radius;
    // The next sample of ray `r` after sample `j` that can have a point within R̂, or
    // `None` when `j` itself can (then it is queried).
    let skip_to = |r: usize, j: usize, p: &[f64; 3]| -> Option<usize> {
        if !search {
            return None;
        }
        let d = index.nearest_distance(p);
        if d <= settings.search_radius {
            return None;
        }
        // Samples closer than d − R̂ along the ray are empty too; the margin covers the f32
        // tree returning a point a rounding error farther than the nearest.
        let free = (d - settings.search_radius - 1e-4) / rays.length[r];
        Some(j + ((free / spacing).ceil() as usize).max(1))
    };
    let slots = match settings.sampling {
        Sampling::Hnr => settings.hnr_samples_per_ray,
        _ => depths.len(),
    };
    let parts: Vec<RayPart> = (0..rays.len())
        .into_par_iter()
        .with_min_len(4)
        .map(|r| {
            let mut part = RayPart::default();
            let base = (r * slots) as u32;
            // The last sample with K neighbours and its K-th distance: by the triangle
            // inequality a later sample's K-th distance is at most that plus the distance
            // between them, so its query searches only that ball.
            let mut full: Option<([f64; 3], f64)> = None;
            let query = |p: &[f64; 3], full: &mut Option<([f64; 3], f64)>| {
                let bound = full.map_or(radius, |(q, d)| {
                    d + ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
                });
                let found = index.nearest_within_bounded(p, k, radius, bound);
                if found.len() == k {
                    *full = Some((*p, found[k - 1].0));
                }
                found
            };
            match settings.sampling {
                Sampling::SearchThenQuery | Sampling::Dense => {
                    let mut j = 0;
                    let mut prev_occupied = false;
                    while j < depths.len() {
                        let t = depths[j];
                        let p = rays.point(r, t);
                        // Past an occupied sample the next is likely occupied: query first,
                        // a neighbour within R ≤ R̂ settles the search.
                        let mut neighbours = Vec::new();
                        if search && query_settles && prev_occupied {
                            neighbours = query(&p, &mut full);
                        }
                        if neighbours.is_empty() {
                            if let Some(next) = skip_to(r, j, &p) {
                                j = next;
                                prev_occupied = false;
                                continue;
                            }
                            if !(search && query_settles && prev_occupied) {
                                neighbours = query(&p, &mut full);
                            }
                        }
                        prev_occupied = true;
                        part.queried += 1;
                        part.push(index, rays, r, base + j as u32, t, spacing, &neighbours);
                        j += 1;
                    }
                }
                Sampling::Hnr => {
                    let mut found: Vec<Vec<(f64, u32)>> = vec![Vec::new(); depths.len()];
                    let mut j = 0;
                    while j < depths.len() {
                        let p = rays.point(r, depths[j]);
                        if let Some(next) = skip_to(r, j, &p) {
                            j = next;
                            continue;
                        }
                        part.queried += 1;
                        found[j] = query(&p, &mut full);
                        j += 1;
                    }
                    let density: Vec<f64> = found
                        .iter()
                        .map(|nb| hnr_density(&nb.iter().map(|e| e.0).collect::<Vec<_>>(), k, radius))
                        .collect();
                    let picked = hnr_pick(&density, settings.hnr_samples_per_ray);
                    for (i, &j) in picked.iter().enumerate() {
                        let delta = match picked.get(i + 1) {
                            Some(&next) => depths[next] - depths[j],
                            None => HNR_LAST_DELTA,
                        };
                        part.push(index, rays, r, base + i as u32, depths[j], delta, &found[j]);
                    }
                }
            }
            part
        })
        .collect();

    let mut s = Samples { rays: rays.len(), slots, searched: rays.len() * depths.len(), ..Samples::default() };
    let (n, nnz): (usize, usize) = parts.iter().fold((0, 0), |a, p| (a.0 + p.slot.len(), a.1 + p.point.len()));
    s.slot.reserve(n);
    s.depth.reserve(n);
    s.delta.reserve(n);
    s.offsets.reserve(n + 1);
    s.point.reserve(nnz);
    s.weight.reserve(nnz);
    s.geometry.reserve(nnz);
    s.offsets.push(0);
    for part in parts {
        s.queried += part.queried;
        s.slot.extend(part.slot);
        s.depth.extend(part.depth);
        s.delta.extend(part.delta);
        let mut at = *s.offsets.last().expect("starts with 0");
        for c in part.counts {
            at += c;
            s.offsets.push(at);
        }
        s.point.extend(part.point);
        s.weight.extend(part.weight);
        s.geometry.extend(part.geometry);
    }
    s
}
