//! Scene geometry for the embedded simulator: axis-aligned boxes and vertical cylinders,
//! a bounding-volume hierarchy over them, and the ray caster.

use super::texture::Material;

/// A solid the ray caster can hit. Everything is axis-aligned, so intersections are exact
/// and tests can compare against closed forms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// An axis-aligned box.
    Box { min: [f64; 3], max: [f64; 3] },
    /// A capped cylinder with a vertical axis through (x, z), from y0 to y1.
    Cylinder { x: f64, z: f64, radius: f64, y0: f64, y1: f64 },
}

impl Shape {
    pub fn bounds(&self) -> Aabb {
        match *self {
            Shape::Box { min, max } => Aabb { min, max },
            Shape::Cylinder { x, z, radius, y0, y1 } => {
                Aabb { min: [x - radius, y0, z - radius], max: [x + radius, y1, z + radius] }
            }
        }
    }

    /// Nearest hit with parameter in (t_min, t_max): (t, outward normal).
    pub fn intersect(&self, o: [f64; 3], d: [f64; 3], t_min: f64, t_max: f64) -> Option<(f64, [f64; 3])> {
        match *self {
            Shape::Box { min, max } => intersect_box(&min, &max, o, d, t_min, t_max),
            Shape::Cylinder { x, z, radius, y0, y1 } => intersect_cylinder(x, z, radius, y0, y1, o, d, t_min, t_max),
        }
    }
}

fn intersect_box(
    min: &[f64; 3],
    max: &[f64; 3],
    o: [f64; 3],
    d: [f64; 3],
    t_min: f64,
    t_max: f64,
) -> Option<(f64, [f64; 3])> {
    let mut t0 = t_min;
    let mut t1 = t_max;
    let mut axis = usize::MAX;
    let mut sign = 0.0;
    for a in 0..3 {
        if d[a] == 0.0 {
            if o[a] < min[a] || o[a] > max[a] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[a];
        let (mut ta, mut tb) = ((min[a] - o[a]) * inv, (max[a] - o[a]) * inv);
        // Entering through the min face has an outward normal of -axis.
        let mut s = -1.0;
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
            s = 1.0;
        }
        if ta > t0 {
            t0 = ta;
            axis = a;
            sign = s;
        }
        if tb < t1 {
            t1 = tb;
        }
        if t0 > t1 {
            return None;
        }
    }
    // A ray starting inside the box (axis unset) sees its back faces: not a visible hit.
    if axis == usize::MAX {
        return None;
    }
    let mut n = [0.0; 3];
    n[axis] = sign;
    Some((t0, n))
}

#[allow(clippy::too_many_arguments)]
fn intersect_cylinder(
    cx: f64,
    cz: f64,
    r: f64,
    y0: f64,
    y1: f64,
    o: [f64; 3],
    d: [f64; 3],
    t_min: f64,
    t_max: f64,
) -> Option<(f64, [f64; 3])> {
    let mut best: Option<(f64, [f64; 3])> = None;
    let mut consider = |t: f64, n: [f64; 3]| {
        if t > t_min && t < t_max && best.is_none_or(|(bt, _)| t < bt) {
            best = Some((t, n));
        }
    };
    // Side: |(o + t d - c)_xz|² = r².
    let (ox, oz) = (o[0] - cx, o[2] - cz);
    let a = d[0] * d[0] + d[2] * d[2];
    if a > 0.0 {
        let b = ox * d[0] + oz * d[2];
        let c = ox * ox + oz * oz - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let y = o[1] + t * d[1];
            if y >= y0 && y <= y1 {
                consider(t, [(ox + t * d[0]) / r, 0.0, (oz + t * d[2]) / r]);
            }
        }
    }
    // Caps.
    if d[1] != 0.0 {
        for (yc, ny) in [(y0, -1.0), (y1, 1.0)] {
            let t = (yc - o[1]) / d[1];
            // Only the cap facing the ray is visible from outside.
            if ny * d[1] >= 0.0 {
                continue;
            }
            let (px, pz) = (ox + t * d[0], oz + t * d[2]);
            if px * px + pz * pz <= r * r {
                consider(t, [0.0, ny, 0.0]);
            }
        }
    }
    best
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Aabb {
    fn empty() -> Self {
        Aabb { min: [f64::INFINITY; 3], max: [f64::NEG_INFINITY; 3] }
    }
    fn grow(&mut self, b: &Aabb) {
        for a in 0..3 {
            self.min[a] = self.min[a].min(b.min[a]);
            self.max[a] = self.max[a].max(b.max[a]);
        }
    }
    fn centre(&self, a: usize) -> f64 {
        0.5 * (self.min[a] + self.max[a])
    }
    /// Entry parameter of the ray into the box, if it enters before `t_max`.
    #[inline]
    fn hit(&self, o: &[f64; 3], inv: &[f64; 3], t_max: f64) -> Option<f64> {
        let mut t0 = 0.0f64;
        let mut t1 = t_max;
        for a in 0..3 {
            let ta = (self.min[a] - o[a]) * inv[a];
            let tb = (self.max[a] - o[a]) * inv[a];
            let (lo, hi) = if ta < tb { (ta, tb) } else { (tb, ta) };
            // NaN (0·∞ on a face plane) falls through max/min and keeps the other bound.
            t0 = t0.max(lo);
            t1 = t1.min(hi);
        }
        (t0 <= t1).then_some(t0)
    }
}

/// One solid with its surface material.
#[derive(Debug, Clone)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
}

/// What a ray hit.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    pub normal: [f64; 3],
    pub object: usize,
}

impl Node {
    fn bounds(&self) -> &Aabb {
        match self {
            Node::Leaf { bounds, .. } | Node::Inner { bounds, .. } => bounds,
        }
    }
}

#[derive(Debug, Clone)]
enum Node {
    Leaf { bounds: Aabb, first: usize, count: usize },
    Inner { bounds: Aabb, left: usize, right: usize },
}

/// Objects with a BVH over them, and their lighting.
#[derive(Debug, Clone)]
pub struct Scene {
    pub objects: Vec<Object>,
    /// Unit vector towards the directional light.
    pub light: [f64; 3],
    pub ambient: f64,
    order: Vec<usize>,
    nodes: Vec<Node>,
}

const LEAF_SIZE: usize = 2;

impl Scene {
    /// Shaded colour and hit parameter of a ray, or None when it leaves the scene.
    pub fn trace(&self, o: [f64; 3], d: [f64; 3], t_max: f64) -> Option<(f64, [f64; 3])> {
        let hit = self.intersect(o, d, 1e-6, t_max)?;
        let p = [o[0] + hit.t * d[0], o[1] + hit.t * d[1], o[2] + hit.t * d[2]];
        let mat = &self.objects[hit.object].material;
        Some((hit.t, super::texture::shade(mat.albedo(p, hit.normal), hit.normal, self.light, self.ambient)))
    }

    pub fn new(objects: Vec<Object>, light: [f64; 3], ambient: f64) -> Self {
        let bounds: Vec<Aabb> = objects.iter().map(|o| o.shape.bounds()).collect();
        let mut order: Vec<usize> = (0..objects.len()).collect();
        let mut nodes = Vec::new();
        if !objects.is_empty() {
            build(&bounds, &mut order, 0, objects.len(), &mut nodes);
        }
        Scene { objects, light, ambient, order, nodes }
    }

    /// The same answer as [`Scene::intersect`] by testing every object: the reference the
    /// BVH is checked and benchmarked against.
    pub fn intersect_linear(&self, o: [f64; 3], d: [f64; 3], t_min: f64, t_max: f64) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut limit = t_max;
        for (idx, obj) in self.objects.iter().enumerate() {
            if let Some((t, normal)) = obj.shape.intersect(o, d, t_min, limit) {
                limit = t;
                best = Some(Hit { t, normal, object: idx });
            }
        }
        best
    }

    /// Nearest hit along `o + t d` with t in (t_min, t_max).
    pub fn intersect(&self, o: [f64; 3], d: [f64; 3], t_min: f64, t_max: f64) -> Option<Hit> {
        if self.nodes.is_empty() {
            return None;
        }
        let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
        self.nodes[0].bounds().hit(&o, &inv, t_max)?;
        let mut best: Option<Hit> = None;
        let mut limit = t_max;
        // (node, entry parameter): a node whose box is entered past the best hit is skipped.
        let mut stack = [(0usize, 0.0f64); 64];
        let mut sp = 1;
        while sp > 0 {
            sp -= 1;
            let (node, entry) = stack[sp];
            if entry > limit {
                continue;
            }
            match self.nodes[node] {
                Node::Leaf { first, count, .. } => {
                    for &idx in &self.order[first..first + count] {
                        if let Some((t, normal)) = self.objects[idx].shape.intersect(o, d, t_min, limit) {
                            limit = t;
                            best = Some(Hit { t, normal, object: idx });
                        }
                    }
                }
                Node::Inner { left, right, .. } => {
                    // Visit the nearer child first so the far one is often culled by `limit`;
                    // a child is pushed only if its box is entered before the current hit.
                    let tl = self.nodes[left].bounds().hit(&o, &inv, limit);
                    let tr = self.nodes[right].bounds().hit(&o, &inv, limit);
                    match (tl, tr) {
                        (Some(a), Some(b)) => {
                            let (near, far) = if a <= b { ((left, a), (right, b)) } else { ((right, b), (left, a)) };
                            stack[sp] = far;
                            stack[sp + 1] = near;
                            sp += 2;
                        }
                        (Some(a), None) => {
                            stack[sp] = (left, a);
                            sp += 1;
                        }
                        (None, Some(b)) => {
                            stack[sp] = (right, b);
                            sp += 1;
                        }
                        (None, None) => {}
                    }
                }
            }
        }
        best
    }
}

fn build(bounds: &[Aabb], order: &mut [usize], first: usize, count: usize, nodes: &mut Vec<Node>) -> usize {
    let mut b = Aabb::empty();
    for &i in &order[first..first + count] {
        b.grow(&bounds[i]);
    }
    let me = nodes.len();
    if count <= LEAF_SIZE {
        nodes.push(Node::Leaf { bounds: b, first, count });
        return me;
    }
    // Median split along the axis where the centres spread most.
    let mut axis = 0;
    let mut spread = -1.0;
    for a in 0..3 {
        let (lo, hi) = order[first..first + count].iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &i| {
            let c = bounds[i].centre(a);
            (lo.min(c), hi.max(c))
        });
        if hi - lo > spread {
            spread = hi - lo;
            axis = a;
        }
    }
    order[first..first + count]
        .sort_by(|&i, &j| bounds[i].centre(axis).total_cmp(&bounds[j].centre(axis)).then(i.cmp(&j)));
    nodes.push(Node::Leaf { bounds: b, first, count }); // placeholder, replaced below
    let half = count / 2;
    let left = build(bounds, order, first, half, nodes);
    let right = build(bounds, order, first + half, count - half, nodes);
    nodes[me] = Node::Inner { bounds: b, left, right };
    me
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::texture::Material;

    fn boxed(min: [f64; 3], max: [f64; 3]) -> Object {
        Object { shape: Shape::Box { min, max }, material: Material::flat([0.5; 3]) }
    }

    #[test]
    fn bvh_matches_brute_force() {
        let mut objects = Vec::new();
        for i in 0..40 {
            let x = (i % 7) as f64 * 1.3;
            let z = (i / 7) as f64 * 1.1;
            if i % 3 == 0 {
                objects.push(Object {
                    shape: Shape::Cylinder { x, z, radius: 0.3, y0: 0.0, y1: 1.0 + (i % 4) as f64 * 0.2 },
                    material: Material::flat([0.5; 3]),
                });
            } else {
                objects.push(boxed([x, 0.0, z], [x + 0.5, 0.4 + i as f64 * 0.05, z + 0.6]));
            }
        }
        let scene = Scene::new(objects.clone(), [0.0, 1.0, 0.0], 0.5);
        for k in 0..500 {
            let a = k as f64 * 0.137;
            let o = [3.0 + a.sin(), 2.5, -2.0 + a.cos()];
            let d = [a.cos() * 0.7, -0.3 - 0.2 * (a * 3.0).sin(), 0.9 + 0.3 * a.sin()];
            let fast = scene.intersect(o, d, 1e-9, 100.0).map(|h| h.t);
            let slow = scene.intersect_linear(o, d, 1e-9, 100.0).map(|h| h.t);
            assert_eq!(fast, slow, "ray {k}");
        }
    }

    #[test]
    fn cylinder_side_and_cap() {
        let s = Shape::Cylinder { x: 0.0, z: 0.0, radius: 1.0, y0: 0.0, y1: 2.0 };
        let (t, n) = s.intersect([-5.0, 1.0, 0.0], [1.0, 0.0, 0.0], 0.0, 100.0).unwrap();
        assert!((t - 4.0).abs() < 1e-12 && (n[0] + 1.0).abs() < 1e-12);
        let (t, n) = s.intersect([0.2, 5.0, 0.1], [0.0, -1.0, 0.0], 0.0, 100.0).unwrap();
        assert!((t - 3.0).abs() < 1e-12 && (n[1] - 1.0).abs() < 1e-12);
    }
}
