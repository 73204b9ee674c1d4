//! The radius window of the incremental sampler: which points of B_t lie within `radius` of
//! the step's camera centre, and which enter and leave it as the camera moves.
//!
//! A pass testing every point of B_t each step would grow with the episode (Σ_t |B_t| over
//! it). The points are kept in coarse buckets with the box their coordinates span instead: a
//! bucket whose box lies wholly inside (or wholly outside) the step's sphere holds only
//! points inside (outside) it, so when its count of points in the window already says so,
//! its points are not looked at. Only the buckets the sphere's surface cuts, and the step's
//! new points, are tested point by point. On the default pipeline every bucket stays inside
//! and a step costs its new points and a pass over a few hundred buckets.

use rayon::prelude::*;

use super::grid::clone_with_spare;
use super::{voxel_key, within_radius, CellMap};

/// Points of B_t that share one bucket, and the box their coordinates (as f64) span.
struct Bucket {
    ids: Vec<u32>,
    /// How many of `ids` are in the window.
    inside: usize,
    lo: [f64; 3],
    hi: [f64; 3],
}

/// A copy whose list keeps its spare capacity (see [`RadiusWindow`]'s `Clone`).
impl Clone for Bucket {
    fn clone(&self) -> Self {
        Bucket { ids: clone_with_spare(&self.ids), inside: self.inside, lo: self.lo, hi: self.hi }
    }
}

impl Bucket {
    fn new() -> Self {
        Bucket { ids: Vec::new(), inside: 0, lo: [f64::INFINITY; 3], hi: [f64::NEG_INFINITY; 3] }
    }

    /// Bounds on [`within_radius`]'s squared distance from `centre` to any point of the
    /// bucket. Each axis term is the one `within_radius` computes for the box corner nearest
    /// (farthest) on that axis; rounded subtraction, squaring and addition are monotonic, so
    /// the computed distance of every point lies within these bounds, with no margin needed.
    fn d2_bounds(&self, centre: &[f64; 3]) -> (f64, f64) {
        let (mut near, mut far) = (0.0, 0.0);
        for ((&lo, &hi), &c) in self.lo.iter().zip(&self.hi).zip(centre) {
            let (to_lo, to_hi) = ((lo - c).powi(2), (hi - c).powi(2));
            near += if lo <= c && c <= hi { 0.0 } else { to_lo.min(to_hi) };
            far += to_lo.max(to_hi);
        }
        (near, far)
    }
}

/// Which points of B_t are in the window, with the buckets that save testing most of them.
pub struct RadiusWindow {
    radius: f64,
    edge: f64,
    /// Whether each point of B_t was within the radius at the last step.
    inside: Vec<bool>,
    buckets: Vec<Bucket>,
    bucket_of_cell: CellMap<(i32, i32, i32), usize>,
    /// Points with a coordinate that is not finite: no box bounds their distance, so they are
    /// tested every step (there are none in a valid point cloud).
    unbounded: Vec<u32>,
}

/// A copy whose lists keep their spare capacity, so the copy's next step costs what the
/// original's would (see `IncrementalStq`'s `Clone`).
impl Clone for RadiusWindow {
    fn clone(&self) -> Self {
        RadiusWindow {
            radius: self.radius,
            edge: self.edge,
            inside: clone_with_spare(&self.inside),
            buckets: self.buckets.clone(),
            bucket_of_cell: self.bucket_of_cell.clone(),
            unbounded: clone_with_spare(&self.unbounded),
        }
    }
}

impl RadiusWindow {
    pub fn new(radius: f64) -> Self {
        // An eighth of the radius: the buckets the sphere's surface cuts hold a small part of
        // the points within it, and a house of a few hundred square metres has a few hundred
        // buckets to look at per step.
        let edge = (radius / 8.0).clamp(0.25, 64.0);
        RadiusWindow {
            radius,
            edge,
            inside: Vec::new(),
            buckets: Vec::new(),
            bucket_of_cell: CellMap::default(),
            unbounded: Vec::new(),
        }
    }

    /// Moves the window to `centre` over B_t = `xyz`, whose points from `self`'s last step on
    /// are new. Returns the points that enter and that leave it, each ascending.
    pub fn step(&mut self, xyz: &[[f32; 3]], centre: &[f64; 3]) -> (Vec<u32>, Vec<u32>) {
        let (radius, r2) = (self.radius, self.radius * self.radius);
        let old = self.inside.len();
        let RadiusWindow { inside, buckets, unbounded, .. } = self;
        // The old points that may have crossed the sphere: those of buckets it can cut, and
        // of buckets whose count disagrees with where their box now lies.
        let inside_ref = &*inside;
        let crossed = |ids: &[u32]| -> Vec<u32> {
            ids.iter()
                .copied()
                .filter(|&i| within_radius(&xyz[i as usize], centre, radius) != inside_ref[i as usize])
                .collect()
        };
        let mut changed: Vec<u32> = buckets
            .par_iter_mut()
            .with_min_len(8)
            .flat_map_iter(|b| {
                let (near, far) = b.d2_bounds(centre);
                let settled = (far <= r2 && b.inside == b.ids.len()) || (near > r2 && b.inside == 0);
                let changed = if settled { Vec::new() } else { crossed(&b.ids) };
                for &i in &changed {
                    // A change flips the point's flag: entering if it was outside.
                    if inside_ref[i as usize] {
                        b.inside -= 1;
                    } else {
                        b.inside += 1;
                    }
                }
                changed
            })
            .collect();
        changed.extend(crossed(unbounded));
        changed.par_sort_unstable();
        let (mut entering, leaving): (Vec<u32>, Vec<u32>) = changed.iter().partition(|&&i| !inside[i as usize]);
        for &i in &changed {
            inside[i as usize] = !inside[i as usize];
        }
        // The new points: each tested, all after the old ones in index order.
        let new_inside: Vec<bool> =
            xyz[old..].par_iter().with_min_len(4096).map(|p| within_radius(p, centre, radius)).collect();
        inside.extend_from_slice(&new_inside);
        entering.extend((old..xyz.len()).filter(|&i| new_inside[i - old]).map(|i| i as u32));
        self.add(xyz, old);
        (entering, leaving)
    }

    /// Puts the points `xyz[from..]` (their window flags already set) into their buckets.
    fn add(&mut self, xyz: &[[f32; 3]], from: usize) {
        let edge = self.edge;
        // Consecutive points mostly share a bucket (they come from one view): the map is
        // looked up only when the bucket changes.
        let mut last: Option<((i32, i32, i32), usize)> = None;
        for (i, p) in xyz.iter().enumerate().skip(from) {
            if !p.iter().all(|v| v.is_finite()) {
                self.unbounded.push(i as u32);
                continue;
            }
            let cell = voxel_key(p, edge);
            let b = match last {
                Some((c, b)) if c == cell => b,
                _ => {
                    let next = self.buckets.len();
                    let b = *self.bucket_of_cell.entry(cell).or_insert(next);
                    if b == next {
                        self.buckets.push(Bucket::new());
                    }
                    last = Some((cell, b));
                    b
                }
            };
            let bucket = &mut self.buckets[b];
            bucket.ids.push(i as u32);
            bucket.inside += self.inside[i] as usize;
            for ((lo, hi), &v) in bucket.lo.iter_mut().zip(&mut bucket.hi).zip(p) {
                *lo = lo.min(v as f64);
                *hi = hi.max(v as f64);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// Over steps that add points and move the centre, every point's flag, and the points that
    /// enter and leave, are those a test of every point gives, including points on the
    /// sphere's surface to the bit, points far away, and a point that is not finite.
    #[test]
    fn the_window_matches_testing_every_point() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let radius = 2.0;
        let mut window = RadiusWindow::new(radius);
        let mut xyz: Vec<[f32; 3]> = Vec::new();
        let mut was = Vec::new();
        for t in 0..12 {
            let centre = [rng.random_range(-3.0..3.0), rng.random_range(-1.0..1.0), 0.25 * t as f64];
            for _ in 0..2000 {
                xyz.push([rng.random_range(-6.0..6.0), rng.random_range(-4.0..4.0), rng.random_range(-1.0..4.0)]);
            }
            // Points exactly on the surface along an axis, and just off it.
            for d in [radius, radius - 1e-6, radius + 1e-6] {
                xyz.push([(centre[0] + d) as f32, centre[1] as f32, centre[2] as f32]);
            }
            if t == 3 {
                xyz.push([f32::NAN, 0.0, 0.0]);
            }
            let (entering, leaving) = window.step(&xyz, &centre);
            let now: Vec<bool> = xyz.iter().map(|p| within_radius(p, &centre, radius)).collect();
            let want_in: Vec<u32> =
                (0..xyz.len()).filter(|&i| now[i] && !was.get(i).copied().unwrap_or(false)).map(|i| i as u32).collect();
            let want_out: Vec<u32> = (0..was.len()).filter(|&i| was[i] && !now[i]).map(|i| i as u32).collect();
            assert_eq!(entering, want_in, "step {t}: entering");
            assert_eq!(leaving, want_out, "step {t}: leaving");
            assert!((0..xyz.len()).all(|i| window.inside[i] == now[i]), "step {t}: flags");
            was = now;
        }
        assert!(window.buckets.len() > 8, "the points span several buckets");
    }

    /// A copy steps as the original does.
    #[test]
    fn a_copy_steps_as_the_original() {
        let mut rng = ChaCha8Rng::seed_from_u64(29);
        let mut window = RadiusWindow::new(1.5);
        let mut xyz: Vec<[f32; 3]> =
            (0..3000).map(|_| [rng.random_range(-4.0..4.0), 0.0, rng.random_range(-4.0..4.0)]).collect();
        window.step(&xyz, &[0.0, 0.0, 0.0]);
        let mut copy = window.clone();
        xyz.extend((0..500).map(|_| [rng.random_range(-4.0f32..4.0), 0.5, 0.0]));
        assert_eq!(window.step(&xyz, &[1.0, 0.0, 1.0]), copy.step(&xyz, &[1.0, 0.0, 1.0]));
    }
}
