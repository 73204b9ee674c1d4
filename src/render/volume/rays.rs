//! The coarse ray grid of each view: `side × side` rays through the centres of equal
//! image cells (pixel-centre convention), each sampled at planar depths.

use crate::geometry::{heading_of, Intrinsics, Pose};

/// The rays of a set of views, ray `view · side² + row · side + col`.
#[derive(Debug, Clone, PartialEq)]
pub struct RayGrid {
    pub side: u32,
    pub views: usize,
    /// Camera centre of each view (world).
    pub origin: Vec<[f64; 3]>,
    /// World→camera (OpenCV) rotation of each view, row-major.
    pub world_to_camera: Vec<[[f64; 3]; 3]>,
    /// World direction of each ray scaled so its camera z is 1: the point at parameter t
    /// has planar depth t.
    pub direction: Vec<[f64; 3]>,
    /// Unit world direction of each ray (φ2's view direction).
    pub unit: Vec<[f64; 3]>,
    /// World length of `direction`: metres per metre of planar depth.
    pub length: Vec<f64>,
    /// World yaw of each ray (Habitat heading), the angle feature directions θ are taken
    /// relative to.
    pub yaw: Vec<f64>,
}

impl RayGrid {
    /// `side × side` rays per camera: ray (row a, column b) passes through image position
    /// ((b + ½)·W/side, (a + ½)·H/side), the centre of its cell; with side = W that is
    /// the pixel centre.
    pub fn new(cameras: &[(Pose, Intrinsics)], side: u32) -> RayGrid {
        let mut g = RayGrid {
            side,
            views: cameras.len(),
            origin: Vec::new(),
            world_to_camera: Vec::new(),
            direction: Vec::new(),
            unit: Vec::new(),
            length: Vec::new(),
            yaw: Vec::new(),
        };
        for (pose, intr) in cameras {
            let o = pose.translation;
            g.origin.push([o.x, o.y, o.z]);
            let r = pose.rotation.inverse();
            let m = r.matrix();
            g.world_to_camera.push([0, 1, 2].map(|i| [0, 1, 2].map(|j| m[(i, j)])));
            for a in 0..side {
                for b in 0..side {
                    let u = (b as f64 + 0.5) * intr.width as f64 / side as f64;
                    let v = (a as f64 + 0.5) * intr.height as f64 / side as f64;
                    let d = pose.rotation * intr.ray_direction(u, v);
                    let n = d.norm();
                    g.direction.push([d.x, d.y, d.z]);
                    g.unit.push([d.x / n, d.y / n, d.z / n]);
                    g.length.push(n);
                    g.yaw.push(heading_of(d.x, d.z));
                }
            }
        }
        g
    }

    pub fn len(&self) -> usize {
        self.direction.len()
    }

    pub fn is_empty(&self) -> bool {
        self.direction.is_empty()
    }

    pub fn per_view(&self) -> usize {
        (self.side * self.side) as usize
    }

    pub fn view_of(&self, ray: usize) -> usize {
        ray / self.per_view()
    }

    /// World point of ray `ray` at planar depth `t`.
    #[inline]
    pub fn point(&self, ray: usize, t: f64) -> [f64; 3] {
        let o = self.origin[self.view_of(ray)];
        let d = self.direction[ray];
        [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]]
    }
}

/// Planar depths of the uniform samples: `count` values from `near` to `far` inclusive
/// (numpy's `linspace`, as HNR's code).
pub fn sample_depths(near: f64, far: f64, count: usize) -> Vec<f64> {
    match count {
        0 => Vec::new(),
        1 => vec![near],
        n => (0..n).map(|j| near + (far - near) * j as f64 / (n - 1) as f64).collect(),
    }
}
