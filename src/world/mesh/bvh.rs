//! Ray–triangle intersection and the bounding-volume hierarchy over a mesh's triangles.
//!
//! The hierarchy is written here rather than taken from a crate: the ray casters we could use
//! (obvhs, bvh) work in f32, and the mesh worlds are checked against the box ray caster of the
//! simulator, which works in f64, to 1e-4 relative depth at room scale and exactly on shared
//! edges. A binned-SAH build, collapsed into a 4-wide tree, and a near-first traversal.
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
//! Boxes are stored as f32 rounded outward (each contains its triangles' exact bounds, half
//! the memory of f64) and tested in f64, so the box test stays the f64 one, only on slightly
//! larger boxes; the triangle test is always the exact f64 one above. Every triangle the ray
//! meets in range is therefore found, and the answer is the brute-force loop's exactly.

/// A ray's nearest triangle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshHit {
    /// Ray parameter of the hit: with a direction of camera z = 1, the planar depth.
    pub t: f64,
    pub triangle: u32,
    /// Weights of the triangle's three vertices at the hit (they sum to 1).
    pub barycentrics: [f64; 3],
}

/// What the watertight test and the box test need of a ray, computed once per ray.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Ray {
    o: [f64; 3],
    inv: [f64; 3],
    k: [usize; 3],
    shear: [f64; 3],
    /// Per axis, the row of [`Node4::b`] holding the slab plane the ray enters (min when the
    /// direction is positive, max when negative) and the one it leaves.
    near: [usize; 3],
    far: [usize; 3],
}

/// A triangle the ray meets, before the divisions by the determinant that only the nearest
/// one needs.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    t: f64,
    uvw: [f64; 3],
    det: f64,
}

impl Candidate {
    #[inline]
    fn barycentrics(&self) -> [f64; 3] {
        [self.uvw[0] / self.det, self.uvw[1] / self.det, self.uvw[2] / self.det]
    }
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
        let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
        // The sign of 1/d, not d: a direction of −0 gives −∞ and enters through the max plane.
        let negative = |a: usize| inv[a].is_sign_negative() as usize;
        Ray {
            o,
            inv,
            k: [kx, ky, kz],
            shear: [d[kx] / d[kz], d[ky] / d[kz], 1.0 / d[kz]],
            near: std::array::from_fn(|a| a + 3 * negative(a)),
            far: std::array::from_fn(|a| a + 3 * (1 - negative(a))),
        }
    }

    /// Hit parameter and barycentrics of the triangle, when the ray meets it (either side).
    #[inline]
    pub(crate) fn triangle(&self, v0: &[f64; 3], v1: &[f64; 3], v2: &[f64; 3]) -> Option<(f64, [f64; 3])> {
        self.candidate(v0, v1, v2).map(|c| (c.t, c.barycentrics()))
    }

    #[inline(always)]
    fn candidate(&self, v0: &[f64; 3], v1: &[f64; 3], v2: &[f64; 3]) -> Option<Candidate> {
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
        Some(Candidate { t, uvw: [u, v, w], det })
    }

    /// Entry parameters into a node's four child boxes and which of them the ray meets
    /// within [t_min, t_max].
    #[inline(always)]
    fn enters4(&self, node: &Node4, t_min: f64, t_max: f64) -> ([f64; 4], [bool; 4]) {
        let mut t0 = [t_min; 4];
        let mut t1 = [t_max; 4];
        for a in 0..3 {
            let (o, inv) = (self.o[a], self.inv[a]);
            let (near, far) = (&node.b[self.near[a]], &node.b[self.far[a]]);
            for k in 0..4 {
                let tn = (near[k] as f64 - o) * inv;
                let tf = (far[k] as f64 - o) * inv * ROBUST_FAR;
                // Written as selects so a NaN (0·∞: the ray lies in a slab plane) keeps the
                // other bound, and so they compile to maxpd/minpd.
                t0[k] = if tn > t0[k] { tn } else { t0[k] };
                t1[k] = if tf < t1[k] { tf } else { t1[k] };
            }
        }
        (t0, std::array::from_fn(|k| t0[k] <= t1[k]))
    }
}

/// 1 + 2γ₃ rounded up (Ize 2013): covers the rounding of the slab distances.
const ROBUST_FAR: f64 = 1.0 + 4.0 * f64::EPSILON;

/// A node of the binary tree the build makes: an inner node's children are `first` and
/// `first + 1`; a leaf's triangles are `order[first..first + count]`.
#[derive(Debug, Clone, Copy)]
struct Node {
    min: [f64; 3],
    max: [f64; 3],
    first: u32,
    count: u32,
}

/// A node of the 4-wide tree the traversal walks: up to four children's boxes side by side,
/// so one pass of vector arithmetic tests them all. 128 bytes, two cache lines.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Node4 {
    /// Rows min x, y, z, max x, y, z; a column per child; f32 rounded outward. An unused
    /// slot is empty (min +∞, max −∞) and no ray enters it.
    b: [[f32; 4]; 6],
    /// Low 32 bits: an inner child's index in `nodes`, or a leaf's first triangle in leaf
    /// order; high 32 bits: a leaf's number of triangles, 0 for an inner child or an unused
    /// slot.
    link: [u64; 4],
}

const EMPTY_NODE4: Node4 = Node4 {
    b: [
        [f32::INFINITY; 4],
        [f32::INFINITY; 4],
        [f32::INFINITY; 4],
        [f32::NEG_INFINITY; 4],
        [f32::NEG_INFINITY; 4],
        [f32::NEG_INFINITY; 4],
    ],
    link: [0; 4],
};

#[derive(Debug, Clone, Default)]
pub(crate) struct Bvh {
    nodes: Vec<Node4>,
    /// Triangle ids in leaf order: leaves hold ranges of it.
    order: Vec<u32>,
    /// The corners of `order[k]` at k: a leaf's triangles are read from one contiguous run.
    corners: Vec<Tri>,
    /// Exact bounds of every triangle.
    bounds: Option<([f64; 3], [f64; 3])>,
}

const BINS: usize = 16;
/// Beyond this depth a node becomes a leaf; the 4-wide tree is no deeper than the binary one.
const MAX_DEPTH: usize = 60;
/// A node pushes at most three children and goes on into the fourth, on a path of at most
/// MAX_DEPTH + 1 nodes.
const STACK: usize = 3 * (MAX_DEPTH + 1) + 1;
/// Cost of visiting a node in the SAH, in triangle tests.
const TRAVERSAL_COST: f64 = 2.0;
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

use crate::geometry::{f32_down, f32_up};
use std::mem::MaybeUninit;

const EMPTY_LO: [f64; 3] = [f64::INFINITY; 3];
const EMPTY_HI: [f64; 3] = [f64::NEG_INFINITY; 3];

/// Binned SAH build (Wald 2007) of a binary hierarchy over `count` (> 0) triangles given by
/// `triangle(i)`; the 4-wide one is collapsed from it.
fn build_binary(count: usize, triangle: impl Fn(usize) -> Tri) -> (Vec<Node>, Vec<u32>) {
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
        // Visiting a 4-wide node costs about two triangle tests: measured on the 1.1 M-triangle
        // house, this gives 40 % fewer nodes than 1 and casts a few % faster.
        let split_cost = TRAVERSAL_COST + best.0 / parent_area.max(f64::MIN_POSITIVE);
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
    (nodes, order)
}

/// Collapses the binary tree into a 4-wide one: each 4-wide node takes a binary node's
/// children and keeps opening the inner one of largest surface area until it has four
/// (the usual greedy collapse), so leaves stay the binary tree's leaves.
fn collapse(bin: &[Node]) -> Vec<Node4> {
    let mut nodes = vec![EMPTY_NODE4];
    let mut work = vec![(0usize, 0usize)];
    while let Some((b, n4)) = work.pop() {
        let root = &bin[b];
        let mut kids: Vec<usize> =
            if root.count > 0 { vec![b] } else { vec![root.first as usize, root.first as usize + 1] };
        while kids.len() < 4 {
            let open = (0..kids.len()).filter(|&k| bin[kids[k]].count == 0).max_by(|&x, &y| {
                area(&bin[kids[x]].min, &bin[kids[x]].max).total_cmp(&area(&bin[kids[y]].min, &bin[kids[y]].max))
            });
            let Some(k) = open else { break };
            let first = bin[kids[k]].first as usize;
            kids[k] = first;
            kids.push(first + 1);
        }
        for (slot, &kid) in kids.iter().enumerate() {
            let node = &bin[kid];
            for a in 0..3 {
                nodes[n4].b[a][slot] = f32_down(node.min[a]);
                nodes[n4].b[a + 3][slot] = f32_up(node.max[a]);
            }
            if node.count > 0 {
                nodes[n4].link[slot] = node.first as u64 | (node.count as u64) << 32;
            } else {
                let child = nodes.len();
                nodes.push(EMPTY_NODE4);
                nodes[n4].link[slot] = child as u64;
                work.push((kid, child));
            }
        }
    }
    nodes
}

impl Bvh {
    /// Binned SAH build over triangles given by `triangle(i)`, collapsed to 4-wide nodes.
    pub(crate) fn build(count: usize, triangle: impl Fn(usize) -> Tri) -> Bvh {
        if count == 0 {
            return Bvh::default();
        }
        let (bin, order) = build_binary(count, &triangle);
        let nodes = collapse(&bin);
        let corners = order.iter().map(|&i| triangle(i as usize)).collect();
        Bvh { nodes, order, corners, bounds: Some((bin[0].min, bin[0].max)) }
    }

    /// Nearest hit with t in (t_min, t_max). Equal parameters go to the lower triangle index,
    /// so the answer does not depend on the visiting order.
    pub(crate) fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<MeshHit> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has the feature the function was compiled for.
            return unsafe { self.intersect_avx2(ray, t_min, t_max) };
        }
        self.nearest(ray, t_min, t_max)
    }

    /// [`Bvh::nearest`] compiled for AVX2, where the four boxes' f64 slab distances fit one
    /// register instead of two. The same operations in the same order: the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn intersect_avx2(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<MeshHit> {
        self.nearest(ray, t_min, t_max)
    }

    /// [`Bvh::intersect`] for the baseline instruction set (tests call it to check that
    /// build where the CPU has AVX2).
    #[inline(always)]
    pub(crate) fn nearest(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<MeshHit> {
        let mut nearest = Nearest { ray, t_min, best: None };
        self.visit(ray, t_min, t_max, &mut nearest);
        nearest.best.map(|(triangle, hit)| MeshHit { t: hit.t, triangle, barycentrics: hit.barycentrics() })
    }

    /// Every hit with t in (t_min, t_max), in no particular order.
    pub(crate) fn all_hits(&self, ray: &Ray, t_min: f64, t_max: f64, out: &mut Vec<MeshHit>) {
        self.visit(ray, t_min, t_max, &mut AllHits { ray, t_min, out });
    }

    /// Calls `leaf.test` for the triangles (by leaf-order position) of every leaf the ray
    /// enters before the limit, nearer boxes first; the test may lower the limit.
    #[inline(always)]
    fn visit(&self, ray: &Ray, t_min: f64, t_max: f64, leaf: &mut impl Leaf) {
        let mut limit = t_max;
        let limit = &mut limit;
        if self.nodes.is_empty() {
            return;
        }
        // Boxes are tested against a limit a few ulps long, so a triangle hit an ulp nearer
        // than the current one (two triangles meeting at an edge) is never culled by the
        // rounding of its box's entry distance.
        let reach = |l: f64| l + l.abs() * (4.0 * f64::EPSILON);
        // Entry parameters and links of the boxes still to visit, in separate arrays so each
        // load reads what one store wrote (a 16-byte load of two 8-byte stores stalls). Left
        // uninitialised: filling them for every ray cost 7 % of the cast.
        let mut stack_t = [const { MaybeUninit::<f64>::uninit() }; STACK];
        let mut stack_link = [const { MaybeUninit::<u64>::uninit() }; STACK];
        let mut sp = 0;
        // The root's box is its children's.
        let mut link = 0u64;
        'visit: loop {
            let (child, count) = (link as u32 as usize, (link >> 32) as usize);
            if count > 0 {
                for k in child..child + count {
                    leaf.test(self, k, limit);
                }
            } else {
                let node = &self.nodes[child];
                let (t0, hit) = ray.enters4(node, t_min, reach(*limit));
                // The children met, farthest first.
                let mut keys = [0.0f64; 4];
                let mut links = [0u64; 4];
                let mut m = 0;
                for k in 0..4 {
                    // Link 0 (the root) marks an unused slot: its empty box is never entered
                    // by a ray of numbers, but one with a NaN would loop back to the root.
                    if hit[k] && node.link[k] != 0 {
                        let mut j = m;
                        while j > 0 && keys[j - 1] < t0[k] {
                            keys[j] = keys[j - 1];
                            links[j] = links[j - 1];
                            j -= 1;
                        }
                        keys[j] = t0[k];
                        links[j] = node.link[k];
                        m += 1;
                    }
                }
                if m > 0 {
                    // Into the nearest now; the others wait, nearer ones on top.
                    for j in 0..m - 1 {
                        stack_t[sp].write(keys[j]);
                        stack_link[sp].write(links[j]);
                        sp += 1;
                    }
                    link = links[m - 1];
                    continue 'visit;
                }
            }
            loop {
                if sp == 0 {
                    return;
                }
                sp -= 1;
                // SAFETY: entries below sp were written by the pushes above.
                if unsafe { stack_t[sp].assume_init() } <= reach(*limit) {
                    link = unsafe { stack_link[sp].assume_init() };
                    continue 'visit;
                }
            }
        }
    }

    pub(crate) fn bounds(&self) -> Option<([f64; 3], [f64; 3])> {
        self.bounds
    }

    /// Nodes of the 4-wide tree.
    pub(crate) fn node_count(&self) -> usize {
        self.nodes.len()
    }
}

/// What the traversal does with a leaf's triangles: a trait rather than a closure so the test
/// is inlined into the traversal loop (a closure was left out of line, 15 % of the cast).
trait Leaf {
    /// Tests the triangle at leaf-order position k; may lower `limit`.
    fn test(&mut self, bvh: &Bvh, k: usize, limit: &mut f64);
}

/// The nearest hit; equal t goes to the lower triangle index.
struct Nearest<'a> {
    ray: &'a Ray,
    t_min: f64,
    best: Option<(u32, Candidate)>,
}

impl Leaf for Nearest<'_> {
    #[inline(always)]
    fn test(&mut self, bvh: &Bvh, k: usize, limit: &mut f64) {
        let [a, b, c] = &bvh.corners[k];
        if let Some(hit) = self.ray.candidate(a, b, c) {
            let i = bvh.order[k];
            let t = hit.t;
            let closer = t < *limit || (t == *limit && self.best.is_some_and(|(j, _)| i < j));
            if t > self.t_min && closer {
                *limit = t;
                self.best = Some((i, hit));
            }
        }
    }
}

/// Every hit in range.
struct AllHits<'a> {
    ray: &'a Ray,
    t_min: f64,
    out: &'a mut Vec<MeshHit>,
}

impl Leaf for AllHits<'_> {
    #[inline(always)]
    fn test(&mut self, bvh: &Bvh, k: usize, limit: &mut f64) {
        let [a, b, c] = &bvh.corners[k];
        if let Some(hit) = self.ray.candidate(a, b, c) {
            if hit.t > self.t_min && hit.t < *limit {
                self.out.push(MeshHit { t: hit.t, triangle: bvh.order[k], barycentrics: hit.barycentrics() });
            }
        }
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
