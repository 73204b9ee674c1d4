//! Cameras, poses and the pinhole projection shared by every stage (paper Eq. 1).
//!
//! Frames:
//! - world: Habitat's (right-handed, +Y up, metres; the agent looks along -Z at heading 0);
//! - camera: OpenCV (x right, y down, z forward). Every pose this crate stores or passes is
//!   camera(OpenCV)-to-world. The single conversion from Habitat's camera convention
//!   (x right, y up, z backward) is [`HABITAT_CAMERA_TO_OPENCV`].
//!
//! Pixels: column `u`, row `v`, pixel `(j, i)` has its centre at `(j + 0.5, i + 0.5)`.
//! Depth is planar (camera z) in metres.

use nalgebra::{Matrix3, Matrix4, Point3, Rotation3, Vector3};

/// Flips y and z: maps Habitat camera axes (x right, y up, z back) to OpenCV (x right,
/// y down, z forward). It is its own inverse.
pub const HABITAT_CAMERA_TO_OPENCV: [f64; 3] = [1.0, -1.0, -1.0];

/// The largest f32 at most x: a bound rounded outwards, so f32 tests against it keep every
/// value the f64 bound keeps.
pub fn f32_down(x: f64) -> f32 {
    let y = x as f32;
    if y as f64 > x {
        y.next_down()
    } else {
        y
    }
}

/// The smallest f32 at least x.
pub fn f32_up(x: f64) -> f32 {
    let y = x as f32;
    if (y as f64) < x {
        y.next_up()
    } else {
        y
    }
}

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl Intrinsics {
    /// Square pixels, principal point at the image centre, horizontal field of view in degrees.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Self {
        let fx = (width as f64 / 2.0) / (hfov_deg.to_radians() / 2.0).tan();
        Intrinsics { fx, fy: fx, cx: width as f64 / 2.0, cy: height as f64 / 2.0, width, height }
    }

    pub fn hfov_deg(&self) -> f64 {
        (2.0 * (self.width as f64 / (2.0 * self.fx)).atan()).to_degrees()
    }

    /// The camera-frame direction through pixel position `(u, v)`, scaled so its z is 1:
    /// a hit at parameter `t` along it has planar depth `t`.
    #[inline]
    pub fn ray_direction(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Camera-frame point of pixel position `(u, v)` at planar depth `depth` (K⁻¹·[u v 1]ᵀ·d).
    #[inline]
    pub fn unproject(&self, u: f64, v: f64, depth: f64) -> Point3<f64> {
        Point3::from(self.ray_direction(u, v) * depth)
    }

    /// Pixel position and planar depth of a camera-frame point; `None` behind the camera.
    #[inline]
    pub fn project(&self, p: &Point3<f64>) -> Option<(f64, f64, f64)> {
        if p.z <= 0.0 {
            return None;
        }
        Some((self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy, p.z))
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }
}

/// A rigid camera(OpenCV)-to-world transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
}

impl Pose {
    pub fn new(rotation: Rotation3<f64>, translation: Vector3<f64>) -> Self {
        Pose { rotation, translation }
    }

    /// The camera of a Habitat agent: at `position` (world), looking horizontally at
    /// `heading` radians (counter-clockwise about +Y seen from above; 0 looks along -Z).
    pub fn from_heading(position: Vector3<f64>, heading: f64) -> Self {
        let habitat_cam_to_world = Rotation3::from_axis_angle(&Vector3::y_axis(), heading);
        let [a, b, c] = HABITAT_CAMERA_TO_OPENCV;
        let flip = Rotation3::from_matrix_unchecked(Matrix3::from_diagonal(&Vector3::new(a, b, c)));
        Pose { rotation: habitat_cam_to_world * flip, translation: position }
    }

    pub fn camera_to_world(&self, p: &Point3<f64>) -> Point3<f64> {
        self.rotation * p + self.translation
    }

    pub fn world_to_camera(&self, p: &Point3<f64>) -> Point3<f64> {
        self.rotation.inverse() * (p - self.translation)
    }

    /// Camera origin in the world.
    pub fn origin(&self) -> Point3<f64> {
        Point3::from(self.translation)
    }

    /// Row-major 4×4 camera-to-world matrix, as stored in the `trajectories` dataset.
    pub fn to_row_major(&self) -> [f32; 16] {
        let m = self.matrix();
        let mut out = [0f32; 16];
        for r in 0..4 {
            for c in 0..4 {
                out[r * 4 + c] = m[(r, c)] as f32;
            }
        }
        out
    }

    /// Reads a row-major 4×4 camera-to-world matrix; the rotation block is taken as given
    /// (the caller's data is trusted to be rigid to f32 precision).
    pub fn from_row_major(m: &[f32]) -> Self {
        assert_eq!(m.len(), 16, "a pose has 16 entries");
        let r = Matrix3::new(
            m[0] as f64,
            m[1] as f64,
            m[2] as f64,
            m[4] as f64,
            m[5] as f64,
            m[6] as f64,
            m[8] as f64,
            m[9] as f64,
            m[10] as f64,
        );
        Pose {
            rotation: Rotation3::from_matrix_unchecked(r),
            translation: Vector3::new(m[3] as f64, m[7] as f64, m[11] as f64),
        }
    }

    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(self.rotation.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }
}

/// Whether a depth reading is a measurement: finite, positive, and within the maximum.
#[inline]
pub fn valid_depth(d: f32, max_depth: f64) -> bool {
    d.is_finite() && d > 0.0 && (d as f64) <= max_depth
}

/// World point of pixel `(j, i)`'s centre at planar depth `depth` seen by `pose` (Eq. 1).
#[inline]
pub fn pixel_to_world(intr: &Intrinsics, pose: &Pose, j: u32, i: u32, depth: f64) -> Point3<f64> {
    let p = intr.unproject(j as f64 + 0.5, i as f64 + 0.5, depth);
    pose.camera_to_world(&p)
}

/// Pixel position and planar depth of a world point in a view; `None` behind it.
#[inline]
pub fn world_to_pixel(intr: &Intrinsics, pose: &Pose, p: &Point3<f64>) -> Option<(f64, f64, f64)> {
    intr.project(&pose.world_to_camera(p))
}

/// Heading of view `view` of a panorama: the views turn clockwise seen from above.
pub fn view_heading(agent_heading: f64, view: u32, views: u32) -> f64 {
    wrap_angle(agent_heading - view as f64 * std::f64::consts::TAU / views as f64)
}

/// Distance on the floor plane (x, z) between two world points: how far apart two agent
/// positions are, whatever their heights.
pub fn floor_distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Wraps an angle to [0, 2π).
pub fn wrap_angle(a: f64) -> f64 {
    let t = a.rem_euclid(std::f64::consts::TAU);
    if t >= std::f64::consts::TAU {
        0.0
    } else {
        t
    }
}

/// Habitat heading whose forward vector (-sin h, 0, -cos h) points along `(dx, dz)`.
pub fn heading_of(dx: f64, dz: f64) -> f64 {
    wrap_angle((-dx).atan2(-dz))
}

/// Forward unit vector (world XZ) of a heading.
pub fn forward_of(heading: f64) -> (f64, f64) {
    (-heading.sin(), -heading.cos())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heading_zero_looks_down_negative_z() {
        let pose = Pose::from_heading(Vector3::zeros(), 0.0);
        let fwd = pose.rotation * Vector3::z();
        assert!((fwd - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        let down = pose.rotation * Vector3::y();
        assert!((down - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn heading_of_inverts_forward_of() {
        for k in 0..24 {
            let h = k as f64 * 0.26;
            let (dx, dz) = forward_of(h);
            assert!((heading_of(dx, dz) - wrap_angle(h)).abs() < 1e-9);
        }
    }
}
