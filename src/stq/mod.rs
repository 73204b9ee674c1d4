//! Search-Then-Query sampling (paper §3.2, Eq. 4–5): from the dense point cloud B_t to the
//! sparse primitives P′.
//!
//! 1. *Search*: an occupancy grid over the points (voxels holding at least
//!    `occupancy_min_points` points are occupied); keep the points whose squared distance
//!    to the nearest occupied centre is below ε² (Eq. 4), scanning the voxels within ε.
//!    This drops isolated points away from any well-observed surface.
//! 2. *Query*: for the kept points, the K nearest neighbours and the density
//!    1/Σ_j D_ij over them (D = Euclidean distance, the point itself excluded); keep
//!    Γ (density at or above the `density_quantile` quantile) ∪ Λ (peaks: density at
//!    least that of each of its K neighbours) (Eq. 5). The K nearest are the first K by
//!    (d² in f32, index), so ties do not depend on the search structure.
//!
//! [`search_then_query`] samples one B_t from scratch; [`IncrementalStq`] follows an
//! episode step by step with the same output at every step.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

mod grid;
mod incremental;
mod window;

/// Hash maps keyed by grid cells and voxels: FxHash, far cheaper than SipHash for small
/// integer keys, and deterministic.
pub(crate) type CellMap<K, V> = rustc_hash::FxHashMap<K, V>;
pub(crate) type CellSet<K> = rustc_hash::FxHashSet<K>;

pub use grid::PointGrid;
pub use incremental::IncrementalStq;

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

/// The occupancy voxel of a point.
pub fn voxel_key(p: &[f32; 3], size: f64) -> (i32, i32, i32) {
    (floor_i32(p[0] as f64 / size), floor_i32(p[1] as f64 / size), floor_i32(p[2] as f64 / size))
}

/// `v.floor() as i32` (saturating, NaN to 0), without the libm call that `floor` is on the
/// x86-64 baseline (SSE4.1's rounding instruction is not in it): grid and voxel keys take
/// several per point, per query and per merge.
#[inline(always)]
pub fn floor_i32(v: f64) -> i32 {
    // Clamped so the i64 arithmetic cannot overflow; NaN passes through and truncates to 0.
    let v = v.clamp(-4.0e9, 4.0e9);
    let t = v as i64;
    (t - ((t as f64) > v) as i64).clamp(i32::MIN as i64, i32::MAX as i64) as i32
}

fn voxel_centre(key: (i32, i32, i32), s: f64) -> [f32; 3] {
    [((key.0 as f64 + 0.5) * s) as f32, ((key.1 as f64 + 0.5) * s) as f32, ((key.2 as f64 + 0.5) * s) as f32]
}

/// Squared distance in f32, summed in axis order: the one distance every STQ comparison uses,
/// so the from-scratch and incremental paths agree to the bit.
#[inline]
pub fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

/// Whether a point of B_t is within `radius` of the step's camera centre (in f64).
#[inline]
pub fn within_radius(p: &[f32; 3], centre: &[f64; 3], radius: f64) -> bool {
    let d2 = (p[0] as f64 - centre[0]).powi(2) + (p[1] as f64 - centre[1]).powi(2) + (p[2] as f64 - centre[2]).powi(2);
    d2 <= radius * radius
}

/// Eq. 4: whether the squared distance from `p` to the nearest occupied voxel centre is
/// below ε². Scans the voxels that can hold such a centre, own voxel first (it decides
/// almost every point on an observed surface).
pub fn near_occupied(p: &[f32; 3], params: &StqParams, occupied: impl Fn(&(i32, i32, i32)) -> bool) -> bool {
    let s = params.voxel;
    let eps2 = (params.epsilon * params.epsilon) as f32;
    let key = voxel_key(p, s);
    if occupied(&key) && d2(p, &voxel_centre(key, s)) < eps2 {
        return true;
    }
    eq4_neighbourhood(key, params).any(|v| v != key && occupied(&v) && d2(p, &voxel_centre(v, s)) < eps2)
}

/// The voxels whose centres can be within ε of a point in voxel `key` (a cube around it).
/// The incremental sampler re-tests the points of these voxels around every voxel whose
/// occupied state flipped, so both paths must use this one neighbourhood.
pub(crate) fn eq4_neighbourhood(key: (i32, i32, i32), params: &StqParams) -> impl Iterator<Item = (i32, i32, i32)> {
    // A centre `m` voxels away along an axis is at least (|m| − ½)·s away; one more voxel
    // of margin covers rounding.
    let reach = (params.epsilon / params.voxel + 0.5).floor() as i32 + 1;
    (-reach..=reach).flat_map(move |i| {
        (-reach..=reach).flat_map(move |j| (-reach..=reach).map(move |k| (key.0 + i, key.1 + j, key.2 + k)))
    })
}

/// How many points each voxel holds.
fn voxel_counts(points: &[[f32; 3]], params: &StqParams) -> CellMap<(i32, i32, i32), u32> {
    let mut counts: CellMap<(i32, i32, i32), u32> = CellMap::default();
    for p in points {
        *counts.entry(voxel_key(p, params.voxel)).or_default() += 1;
    }
    counts
}

/// Density 1/Σ_j D_ij of a point from its neighbours' squared distances, summed in f64 in
/// the canonical order (ascending (d², index)).
pub fn density_of(neighbours: &[(f32, u32)]) -> f32 {
    if neighbours.is_empty() {
        return f32::INFINITY;
    }
    // The roots two at a time (SSE2's `sqrtpd`; each lane rounds as one `sqrtsd` does: the
    // root is correctly rounded either way), summed in list order as one at a time would be.
    // Every rewritten list takes K roots: for K = 16, about 60 ns a list one at a time and
    // 35 ns two at a time on the benchmark machine (a loop over 1,000 lists).
    // -0.0, where `Sum` for f64 starts.
    let mut sum = -0.0f64;
    let mut pairs = neighbours.chunks_exact(2);
    for pair in &mut pairs {
        let roots = sqrt_pair(pair[0].0 as f64, pair[1].0 as f64);
        sum += roots[0];
        sum += roots[1];
    }
    if let [(q, _)] = pairs.remainder() {
        sum += (*q as f64).sqrt();
    }
    (1.0 / sum) as f32
}

/// The correctly rounded square roots of `a` and `b`, in one instruction where there is one
/// (LLVM leaves the pair as two `sqrtsd`).
#[inline(always)]
fn sqrt_pair(a: f64, b: f64) -> [f64; 2] {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_set_pd, _mm_sqrt_pd, _mm_storeu_pd};
        let mut out = [0f64; 2];
        // SAFETY: SSE2 is part of the x86-64 baseline; `out` holds the two lanes stored.
        unsafe { _mm_storeu_pd(out.as_mut_ptr(), _mm_sqrt_pd(_mm_set_pd(b, a))) };
        out
    }
    #[cfg(not(target_arch = "x86_64"))]
    [a.sqrt(), b.sqrt()]
}

/// Density over the K nearest neighbours of each point (itself excluded), and the neighbour
/// indices. The K nearest are canonical: the first K by (d² as f32, index), whatever order
/// kiddo returns equal distances in. Returns (densities, neighbours row-major N × k) with
/// k = min(K, N − 1).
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
    let rows: Vec<(f32, Vec<u32>)> = points
        .par_iter()
        .enumerate()
        .with_min_len(512)
        .map(|(i, _)| {
            let nb = canonical_nearest(&tree, points, i, k);
            (density_of(&nb), nb.into_iter().map(|(_, it)| it).collect())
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

/// The first `k` of the other points by (d², index). Asks kiddo for more candidates until
/// the k-th is strictly closer than every point kiddo left out (kiddo's own distance may
/// differ from `d2` in the last bits, hence the margin).
fn canonical_nearest(tree: &ImmutableKdTree<f32, 3>, points: &[[f32; 3]], i: usize, k: usize) -> Vec<(f32, u32)> {
    let n = points.len();
    let p = &points[i];
    let mut m = (k + 1).min(n);
    loop {
        let q = NonZeroUsize::new(m).expect("m > 0");
        let found = tree.query(p).nearest_n::<SquaredEuclidean<f32>>(q).unsorted().execute();
        let mut nb: Vec<(f32, u32)> = found
            .iter()
            .filter(|r| r.item as usize != i)
            .map(|r| (d2(p, &points[r.item as usize]), r.item as u32))
            .collect();
        nb.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        if m == n {
            nb.truncate(k);
            return nb;
        }
        let left_out = found.iter().map(|r| r.distance).fold(0f32, f32::max) as f64;
        if nb.len() >= k && left_out > 1e-30 && (nb[k - 1].0 as f64) < left_out * (1.0 - 1e-5) {
            nb.truncate(k);
            return nb;
        }
        m = (2 * m).min(n);
    }
}

/// The `q` quantile (lower value at floor(q·(n−1))) of finite-or-infinite densities, in
/// `f32::total_cmp`'s order.
pub fn quantile(values: &[f32], q: f64) -> f32 {
    if values.is_empty() {
        return f32::INFINITY;
    }
    let idx = ((q.clamp(0.0, 1.0)) * (values.len() - 1) as f64).floor() as usize;
    if values.len() < 1 << 18 {
        return nth_value(values.to_vec(), idx);
    }
    // A long episode's survivors run to millions: a parallel histogram of the top 16 bits of
    // the order key finds the bin holding rank `idx`, and only that bin is selected in (one
    // select over a copy of everything was single-threaded and the slowest part of sampling).
    const BINS: usize = 1 << 16;
    let bin_of = |x: f32| (order_key(x) >> 16) as usize;
    // One histogram per thread's share (a finer split would allocate one per piece).
    let share = values.len().div_ceil(rayon::current_num_threads());
    let hist = values
        .par_chunks(share)
        .fold(
            || vec![0u32; BINS],
            |mut h, chunk| {
                for &x in chunk {
                    h[bin_of(x)] += 1;
                }
                h
            },
        )
        .reduce(
            || vec![0u32; BINS],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    *x += y;
                }
                a
            },
        );
    let mut below = 0usize;
    let mut bin = 0;
    for (b, &count) in hist.iter().enumerate() {
        if below + count as usize > idx {
            bin = b;
            break;
        }
        below += count as usize;
    }
    let inside: Vec<f32> = values.par_iter().with_min_len(1 << 14).filter(|&&x| bin_of(x) == bin).copied().collect();
    nth_value(inside, idx - below)
}

/// The `idx`-th smallest of `v` in `total_cmp`'s order.
fn nth_value(mut v: Vec<f32>, idx: usize) -> f32 {
    let (_, nth, _) = v.select_nth_unstable_by(idx, |a, b| a.total_cmp(b));
    *nth
}

/// A u32 whose unsigned order is `f32::total_cmp`'s order of `x`.
fn order_key(x: f32) -> u32 {
    let b = x.to_bits();
    if b >> 31 == 1 {
        !b
    } else {
        b | 0x8000_0000
    }
}

/// Search-Then-Query over `points` (already restricted to the radius by the caller).
pub fn search_then_query(points: &[[f32; 3]], params: &StqParams) -> StqResult {
    let occupied: CellSet<(i32, i32, i32)> = voxel_counts(points, params)
        .into_iter()
        .filter(|&(_, c)| c >= params.occupancy_min_points)
        .map(|(k, _)| k)
        .collect();
    if occupied.is_empty() {
        return StqResult::default();
    }
    let searched: Vec<usize> = points
        .par_iter()
        .enumerate()
        .with_min_len(1024)
        .filter(|(_, p)| near_occupied(p, params, |v| occupied.contains(v)))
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

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// `floor_i32` is `floor() as i32` on integers, halves and their neighbours, the i32
    /// range's ends, huge values, infinities, NaN and random values of every magnitude.
    #[test]
    fn floor_i32_matches_floor() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut values = vec![0.0, -0.0, f64::INFINITY, f64::NEG_INFINITY, f64::NAN, 1e300, -1e300, 4.0e9, -4.0e9];
        for base in [0.0, 0.5, 1.0, 2.0, 3.5, 1e6, 2147483647.0, 2147483648.0, 2147483646.5, 4294967296.0] {
            for sign in [1.0, -1.0] {
                let b: f64 = sign * base;
                values.extend([b, b.next_up(), b.next_down()]);
            }
        }
        for _ in 0..10_000 {
            values.push(f64::from_bits(rng.random::<u64>()));
            values.push(rng.random_range(-1e4..1e4));
        }
        for v in values {
            assert_eq!(floor_i32(v), v.floor() as i32, "{v:e}");
        }
    }

    /// The paired roots give the bits of one root at a time summed in order (`Sum`, as before
    /// the pairs), for lists of every length from 0 to 33 (odd and even) of d² spread over
    /// many magnitudes, with zeros of both signs and lists of -0.0 alone.
    #[test]
    fn density_of_matches_one_root_at_a_time() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for len in 0..34 {
            for _ in 0..200 {
                // Mostly positive d², some zeros of either sign; some lists all -0.0.
                let all_negative_zero = rng.random_bool(0.05);
                let nb: Vec<(f32, u32)> = (0..len)
                    .map(|j| {
                        let d2 = match rng.random_range(0..40) {
                            _ if all_negative_zero => -0.0,
                            0 => 0.0,
                            1 => -0.0,
                            _ => 10f32.powf(rng.random_range(-9.0..3.0)),
                        };
                        (d2, j)
                    })
                    .collect();
                let sum: f64 = nb.iter().map(|&(q, _)| (q as f64).sqrt()).sum();
                let want = if nb.is_empty() { f32::INFINITY } else { (1.0 / sum) as f32 };
                assert_eq!(density_of(&nb).to_bits(), want.to_bits(), "{nb:?}");
            }
        }
    }

    /// The histogram path against one select over everything, on values with many exact
    /// ties, infinities, negative values and NaN, above and below the size that takes it.
    #[test]
    fn quantile_matches_one_select() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for n in [1, 2, 1000, (1 << 18) + 17, 700_000] {
            let values: Vec<f32> = (0..n)
                .map(|_| match rng.random_range(0..10) {
                    0 => f32::INFINITY,
                    1 => (rng.random_range(0..20) as f32) * 0.25,
                    2 => -rng.random_range(0.0f32..3.0),
                    3 if n > 2 => f32::NAN,
                    _ => rng.random_range(0.0f32..1e4).sqrt(),
                })
                .collect();
            for q in [0.0, 0.1, 0.5, 0.9, 0.999, 1.0] {
                let idx = (q * (n - 1) as f64).floor() as usize;
                let want = nth_value(values.clone(), idx);
                let got = quantile(&values, q);
                assert_eq!(got.to_bits(), want.to_bits(), "n {n}, q {q}");
            }
        }
    }
}
