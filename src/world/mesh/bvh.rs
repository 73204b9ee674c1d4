//! Ray–triangle intersection and the bounding-volume hierarchy over a mesh's triangles.
//!
//! The hierarchy is written here rather than taken from a crate: the ray casters we could use
//! (obvhs, bvh) work in f32, and the mesh worlds are checked against the box ray caster of the
//! simulator, which works in f64, to 1e-4 relative depth at room scale and exactly on shared
//! edges. A compact binned-SAH build and a near-first traversal in f64 are ~250 lines.
//!
//! Intersection follows Woop, Benthin and Wald, "Watertight Ray/Triangle Intersection"
//! (JCGT 2013): the triangle is sheared into the ray's frame and tested with 2D edge
//! functions. An edge shared by two triangles is evaluated from the same two transformed
//! vertices in both (the products commute, so the values are exact negatives), so a ray
//! through a shared edge or vertex hits at least one of them: nothing leaks through a closed
//! mesh. (The paper's fallback to double precision for edge values of exactly zero is for
//! f32; here everything is f64 already, and a zero counts as inside for both triangles.)
//!
//! Box tests are made conservative as in Ize, "Robust BVH Ray Traversal" (JCGT 2013): the
//! far slab distance is scaled up by a few ulps so rounding never culls a box the ray grazes.

/// A ray's nearest triangle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshHit {
    /// Ray parameter of the hit: with a direction of camera z = 1, the planar depth.
    pub t: f64,
    pub triangle: u32,
    /// Weights of the triangle's three vertices at the hit (they sum to 1).
    pub barycentrics: [f64; 3],
}

/// What the watertight test needs of a ray, computed once per ray.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Ray {
    o: [f64; 3],
    inv: [f64; 3],
    k: [usize; 3],
    shear: [f64; 3],
}

impl Ray {
    pub(crate) fn new(o: [f64; 3], d: [f64; 3]) -> Ray {
        // The dimension where the direction is largest becomes z; x and y follow it
        // cyclically and swap when d_z < 0 so the triangle's winding is preserved.
        let a = [d[0].abs(), d[1].abs(), d[2].abs()];
        let kz = if a[0] >= a[1] && a[0] >= a[2] {
            0
        } else if a[1] >= a[2] {
            1
        } else {
            2
        };
        let mut kx = (kz + 1) % 3;
        let mut ky = (kx + 1) % 3;
        if d[kz] < 0.0 {
            std::mem::swap(&mut kx, &mut ky);
        }
        Ray {
            o,
            inv: [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]],
            k: [kx, ky, kz],
            shear: [d[kx] / d[kz], d[ky] / d[kz], 1.0 / d[kz]],
        }
    }

    /// Hit parameter and barycentrics of the triangle, when the ray meets it (either side).
    #[inline]
    pub(crate) fn triangle(&self, v0: &[f64; 3], v1: &[f64; 3], v2: &[f64; 3]) -> Option<(f64, [f64; 3])> {
        let [kx, ky, kz] = self.k;
        let [sx, sy, sz] = self.shear;
        let o = &self.o;
        let a = [v0[0] - o[0], v0[1] - o[1], v0[2] - o[2]];
        let b = [v1[0] - o[0], v1[1] - o[1], v1[2] - o[2]];
        let c = [v2[0] - o[0], v2[1] - o[1], v2[2] - o[2]];
        let (ax, ay) = (a[kx] - sx * a[kz], a[ky] - sy * a[kz]);
        let (bx, by) = (b[kx] - sx * b[kz], b[ky] - sy * b[kz]);
        let (cx, cy) = (c[kx] - sx * c[kz], c[ky] - sy * c[kz]);
        let u = cx * by - cy * bx;
        let v = ax * cy - ay * cx;
        let w = bx * ay - by * ax;
        if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
            return None;
        }
        let det = u + v + w;
        if det == 0.0 {
            return None;
        }
        let t = (u * (sz * a[kz]) + v * (sz * b[kz]) + w * (sz * c[kz])) / det;
        Some((t, [u / det, v / det, w / det]))
    }

    /// Entry parameter into a box, if the ray meets it within [t_min, t_max].
    #[inline]
    fn enters(&self, min: &[f64; 3], max: &[f64; 3], t_min: f64, t_max: f64) -> Option<f64> {
        let mut t0 = t_min;
        let mut t1 = t_max;
        for a in 0..3 {
            let ta = (min[a] - self.o[a]) * self.inv[a];
            let tb = (max[a] - self.o[a]) * self.inv[a];
            let (lo, hi) = if ta < tb { (ta, tb) } else { (tb, ta) };
            // NaN (0·∞ on a slab plane) falls through max/min and keeps the other bound.
            t0 = t0.max(lo);
            t1 = t1.min(hi * ROBUST_FAR);
        }
        (t0 <= t1).then_some(t0)
    }
}

/// 1 + 2γ₃ rounded up (Ize 2013): covers the rounding of the slab distances.
const ROBUST_FAR: f64 = 1.0 + 4.0 * f64::EPSILON;

/// An inner node's children are `first` and `first + 1`; a leaf's triangles are
/// `order[first..first + count]`.
#[derive(Debug, Clone, Copy)]
struct Node {
    min: [f64; 3],
    max: [f64; 3],
    first: u32,
    count: u32,
}

#[derive(Debug, Clone, Default)]
pub(crate) struct Bvh {
    nodes: Vec<Node>,
    order: Vec<u32>,
}

const BINS: usize = 16;
/// Beyond this depth a node becomes a leaf, so the traversal stack below never overflows.
const MAX_DEPTH: usize = 60;
const STACK: usize = 64;
/// Leaves at most this large may be kept when no split pays off.
const MAX_LEAF: usize = 8;

type Tri = [[f64; 3]; 3];

fn tri_bounds(t: &Tri) -> ([f64; 3], [f64; 3]) {
    let mut lo = t[0];
    let mut hi = t[0];
    for p in &t[1..] {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

fn area(lo: &[f64; 3], hi: &[f64; 3]) -> f64 {
    let e = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    if e[0] < 0.0 {
        return 0.0;
    }
    e[0] * e[1] + e[1] * e[2] + e[2] * e[0]
}

fn grow(lo: &mut [f64; 3], hi: &mut [f64; 3], blo: &[f64; 3], bhi: &[f64; 3]) {
    for a in 0..3 {
        lo[a] = lo[a].min(blo[a]);
        hi[a] = hi[a].max(bhi[a]);
    }
}

const EMPTY_LO: [f64; 3] = [f64::INFINITY; 3];
const EMPTY_HI: [f64; 3] = [f64::NEG_INFINITY; 3];

impl Bvh {
    /// Binned SAH build (Wald 2007) over triangles given by `vertex(i)`.
    pub(crate) fn build(count: usize, triangle: impl Fn(usize) -> Tri) -> Bvh {
        if count == 0 {
            return Bvh::default();
        }
        let bounds: Vec<([f64; 3], [f64; 3])> = (0..count).map(|i| tri_bounds(&triangle(i))).collect();
        let centre = |i: u32| {
            let (lo, hi) = &bounds[i as usize];
            [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])]
        };
        let mut order: Vec<u32> = (0..count as u32).collect();
        let mut nodes = vec![Node { min: EMPTY_LO, max: EMPTY_HI, first: 0, count: 0 }];
        // (node, first, count, depth)
        let mut work = vec![(0usize, 0usize, count, 0usize)];
        while let Some((node, first, n, depth)) = work.pop() {
            let (mut lo, mut hi) = (EMPTY_LO, EMPTY_HI);
            let (mut clo, mut chi) = (EMPTY_LO, EMPTY_HI);
            for &i in &order[first..first + n] {
                let (blo, bhi) = &bounds[i as usize];
                grow(&mut lo, &mut hi, blo, bhi);
                let c = centre(i);
                grow(&mut clo, &mut chi, &c, &c);
            }
            nodes[node].min = lo;
            nodes[node].max = hi;
            let leaf = |nodes: &mut Vec<Node>| {
                nodes[node].first = first as u32;
                nodes[node].count = n as u32;
            };
            if n <= 2 || depth >= MAX_DEPTH {
                leaf(&mut nodes);
                continue;
            }
            // Best split over all axes: (cost, axis, bin boundary).
            let mut best = (f64::INFINITY, usize::MAX, 0usize);
            for axis in 0..3 {
                let extent = chi[axis] - clo[axis];
                if extent <= 0.0 {
                    continue;
                }
                let scale = BINS as f64 / extent;
                let mut bins = [(EMPTY_LO, EMPTY_HI, 0usize); BINS];
                for &i in &order[first..first + n] {
                    let b = (((centre(i)[axis] - clo[axis]) * scale) as usize).min(BINS - 1);
                    let (blo, bhi) = &bounds[i as usize];
                    grow(&mut bins[b].0, &mut bins[b].1, blo, bhi);
                    bins[b].2 += 1;
                }
                // Sweep from the right, then from the left, summing area × count.
                let mut right_cost = [0.0; BINS];
                let (mut rlo, mut rhi, mut rn) = (EMPTY_LO, EMPTY_HI, 0usize);
                for b in (1..BINS).rev() {
                    grow(&mut rlo, &mut rhi, &bins[b].0, &bins[b].1);
                    rn += bins[b].2;
                    right_cost[b] = area(&rlo, &rhi) * rn as f64;
                }
                let (mut llo, mut lhi, mut ln) = (EMPTY_LO, EMPTY_HI, 0usize);
                for b in 1..BINS {
                    grow(&mut llo, &mut lhi, &bins[b - 1].0, &bins[b - 1].1);
                    ln += bins[b - 1].2;
                    if ln == 0 || ln == n {
                        continue;
                    }
                    let cost = area(&llo, &lhi) * ln as f64 + right_cost[b];
                    if cost < best.0 {
                        best = (cost, axis, b);
                    }
                }
            }
            let parent_area = area(&lo, &hi);
            // Traversal costs about as much as one triangle test.
            let split_cost = 1.0 + best.0 / parent_area.max(f64::MIN_POSITIVE);
            let no_split = best.1 == usize::MAX;
            if ((no_split || split_cost >= n as f64) && n <= MAX_LEAF) || (no_split && chi == clo) {
                // No split pays off, or none separates anything (all centres coincide).
                leaf(&mut nodes);
                continue;
            }
            let mid = if no_split {
                // Centres spread but binning found no split: halve along the widest axis.
                let axis = (0..3).max_by(|&a, &b| (chi[a] - clo[a]).total_cmp(&(chi[b] - clo[b]))).unwrap_or(0);
                order[first..first + n].sort_by(|&i, &j| centre(i)[axis].total_cmp(&centre(j)[axis]));
                first + n / 2
            } else {
                let (axis, b) = (best.1, best.2);
                let scale = BINS as f64 / (chi[axis] - clo[axis]);
                let slice = &mut order[first..first + n];
                let mut left = 0;
                for k in 0..slice.len() {
                    let bin = (((centre(slice[k])[axis] - clo[axis]) * scale) as usize).min(BINS - 1);
                    if bin < b {
                        slice.swap(k, left);
                        left += 1;
                    }
                }
                first + left
            };
            let child = nodes.len();
            nodes.push(Node { min: EMPTY_LO, max: EMPTY_HI, first: 0, count: 0 });
            nodes.push(Node { min: EMPTY_LO, max: EMPTY_HI, first: 0, count: 0 });
            nodes[node].first = child as u32;
            nodes[node].count = 0;
            work.push((child, first, mid - first, depth + 1));
            work.push((child + 1, mid, first + n - mid, depth + 1));
        }
        Bvh { nodes, order }
    }

    /// Nearest hit with t in (t_min, t_max). Equal parameters go to the lower triangle index,
    /// so the answer does not depend on the visiting order.
    pub(crate) fn intersect(
        &self,
        ray: &Ray,
        t_min: f64,
        t_max: f64,
        triangle: impl Fn(u32) -> Tri,
    ) -> Option<MeshHit> {
        let mut best: Option<MeshHit> = None;
        let mut limit = t_max;
        self.visit(ray, t_min, &mut limit, |i, limit| {
            let [a, b, c] = triangle(i);
            if let Some((t, bary)) = ray.triangle(&a, &b, &c) {
                let closer = t < *limit || (t == *limit && best.is_some_and(|h| i < h.triangle));
                if t > t_min && closer {
                    *limit = t;
                    best = Some(MeshHit { t, triangle: i, barycentrics: bary });
                }
            }
        });
        best
    }

    /// Every hit with t in (t_min, t_max), in no particular order.
    pub(crate) fn all_hits(
        &self,
        ray: &Ray,
        t_min: f64,
        t_max: f64,
        triangle: impl Fn(u32) -> Tri,
        out: &mut Vec<MeshHit>,
    ) {
        let mut limit = t_max;
        self.visit(ray, t_min, &mut limit, |i, limit| {
            let [a, b, c] = triangle(i);
            if let Some((t, bary)) = ray.triangle(&a, &b, &c) {
                if t > t_min && t < *limit {
                    out.push(MeshHit { t, triangle: i, barycentrics: bary });
                }
            }
        });
    }

    /// Calls `test(triangle, limit)` for the triangles of every leaf the ray enters before
    /// `limit`, nearer children first; `test` may lower `limit`.
    #[inline]
    fn visit(&self, ray: &Ray, t_min: f64, limit: &mut f64, mut test: impl FnMut(u32, &mut f64)) {
        let Some(root) = self.nodes.first() else { return };
        // Boxes are tested against a limit a few ulps long, so a triangle hit an ulp nearer
        // than the current one (two triangles meeting at an edge) is never culled by the
        // rounding of its box's entry distance.
        let reach = |l: f64| l + l.abs() * (4.0 * f64::EPSILON);
        let Some(t0) = ray.enters(&root.min, &root.max, t_min, reach(*limit)) else { return };
        let mut stack = [(0u32, 0.0f64); STACK];
        stack[0] = (0, t0);
        let mut sp = 1;
        while sp > 0 {
            sp -= 1;
            let (id, entry) = stack[sp];
            if entry > reach(*limit) {
                continue;
            }
            let node = &self.nodes[id as usize];
            if node.count > 0 {
                let (first, n) = (node.first as usize, node.count as usize);
                for &i in &self.order[first..first + n] {
                    test(i, limit);
                }
                continue;
            }
            let (l, r) = (node.first, node.first + 1);
            let (ln, rn) = (&self.nodes[l as usize], &self.nodes[r as usize]);
            let tl = ray.enters(&ln.min, &ln.max, t_min, reach(*limit));
            let tr = ray.enters(&rn.min, &rn.max, t_min, reach(*limit));
            match (tl, tr) {
                (Some(a), Some(b)) => {
                    let (near, far) = if a <= b { ((l, a), (r, b)) } else { ((r, b), (l, a)) };
                    stack[sp] = far;
                    stack[sp + 1] = near;
                    sp += 2;
                }
                (Some(a), None) => {
                    stack[sp] = (l, a);
                    sp += 1;
                }
                (None, Some(b)) => {
                    stack[sp] = (r, b);
                    sp += 1;
                }
                (None, None) => {}
            }
        }
    }

    pub(crate) fn bounds(&self) -> Option<([f64; 3], [f64; 3])> {
        self.nodes.first().map(|n| (n.min, n.max))
    }

    pub(crate) fn node_count(&self) -> usize {
        self.nodes.len()
    }
}

/// Nearest hit by testing every triangle, with the same tie rule as the hierarchy.
pub(crate) fn brute_force(
    ray: &Ray,
    count: usize,
    t_min: f64,
    t_max: f64,
    triangle: impl Fn(u32) -> Tri,
) -> Option<MeshHit> {
    let mut best: Option<MeshHit> = None;
    let mut limit = t_max;
    for i in 0..count as u32 {
        let [a, b, c] = triangle(i);
        if let Some((t, bary)) = ray.triangle(&a, &b, &c) {
            // Ascending index order: an equal t never replaces an earlier (lower) triangle.
            if t > t_min && t < limit {
                limit = t;
                best = Some(MeshHit { t, triangle: i, barycentrics: bary });
            }
        }
    }
    best
}
