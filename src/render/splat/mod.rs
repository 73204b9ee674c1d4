//! Gaussian splatting with gsplat 1.5.3's forward semantics, on the CPU.
//!
//! The work is split into the stages a GPU port mirrors kernel by kernel (and the WGSL
//! shaders use the same names): [`project`] (world → camera, EWA projection, culling),
//! [`bin_tiles`] (tile intersections: count, prefix sum, emit (tile, depth, id) pairs),
//! sorting the pairs, [`tile_ranges`], and [`rasterize`] (front-to-back compositing per
//! 16×16 tile). All arithmetic is f32, in the order of gsplat's CUDA kernels.

use num_traits::Float;
use rayon::prelude::*;

pub mod backend;
pub mod backward;
pub mod files;
pub mod gpu;
pub mod op;
pub mod viewpoints;

pub use backend::{DeviceChoice, Splatter};

/// Alpha below which a Gaussian is skipped at a pixel, and opacity below which it is
/// dropped (gsplat's ALPHA_THRESHOLD).
pub const ALPHA_THRESHOLD: f32 = 1.0 / 255.0;
/// Compositing stops before the Gaussian that would bring transmittance to this or below.
pub const TRANSMITTANCE_MIN: f32 = 1e-4;
pub const TILE_SIZE: u32 = 16;
// Per-row done masks of a tile are u32 bit sets.
const _: () = assert!(TILE_SIZE <= 32);

#[derive(Debug, Clone, PartialEq)]
pub struct SplatSettings {
    /// Upper bound of a Gaussian's alpha at a pixel: 0.999 as in gsplat 1.5.3; 0.99
    /// reproduces the Inria 3DGS code.
    pub alpha_max: f32,
    /// Added to both diagonal entries of every 2D covariance (low-pass filter).
    pub eps2d: f32,
    pub near_plane: f32,
    pub far_plane: f32,
    /// Per-channel background; empty = zeros.
    pub background: Vec<f32>,
}

impl Default for SplatSettings {
    fn default() -> Self {
        SplatSettings { alpha_max: 0.999, eps2d: 0.3, near_plane: 0.01, far_plane: 1e10, background: Vec::new() }
    }
}

/// The scalar the renderer computes in: f32 everywhere in the pipeline; f64 to check the
/// backward pass against finite differences at f64 precision (same code, same order).
pub trait Real:
    Float + Default + Send + Sync + std::fmt::Debug + std::ops::AddAssign + std::ops::MulAssign + std::iter::Sum + 'static
{
    /// A constant (rounded once to the scalar).
    fn lit(v: f64) -> Self;
    /// An f32 value, exactly.
    fn lit_f32(v: f32) -> Self;
}
impl Real for f32 {
    fn lit(v: f64) -> Self {
        v as f32
    }
    fn lit_f32(v: f32) -> Self {
        v
    }
}
impl Real for f64 {
    fn lit(v: f64) -> Self {
        v
    }
    fn lit_f32(v: f32) -> Self {
        v as f64
    }
}

/// Gaussians with `channels` features each (3 for colour, D for feature Gaussians).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Gaussians<S = f32> {
    pub means: Vec<[S; 3]>,
    /// Rotation quaternions (w, x, y, z); normalised before use.
    pub quats: Vec<[S; 4]>,
    /// Linear scales (standard deviations along the rotated axes).
    pub scales: Vec<[S; 3]>,
    pub opacities: Vec<S>,
    /// Row-major N × channels.
    pub features: Vec<S>,
    pub channels: usize,
}

impl Gaussians<f32> {
    /// The same Gaussians in f64.
    pub fn to_f64(&self) -> Gaussians<f64> {
        let w = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
        Gaussians {
            means: self.means.iter().map(|m| m.map(|x| x as f64)).collect(),
            quats: self.quats.iter().map(|m| m.map(|x| x as f64)).collect(),
            scales: self.scales.iter().map(|m| m.map(|x| x as f64)).collect(),
            opacities: w(&self.opacities),
            features: w(&self.features),
            channels: self.channels,
        }
    }
}

impl<S> Gaussians<S> {
    pub fn len(&self) -> usize {
        self.means.len()
    }
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }
}

/// A pinhole camera as the renderer takes it: world-to-camera (OpenCV) rotation and
/// translation, intrinsics and image size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplatCamera {
    /// Row-major world-to-camera rotation.
    pub rotation: [[f32; 3]; 3],
    pub translation: [f32; 3],
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub width: u32,
    pub height: u32,
}

impl SplatCamera {
    /// From a camera-to-world pose and intrinsics (inverted in f64, then rounded to f32).
    pub fn from_pose(pose: &crate::geometry::Pose, intr: &crate::geometry::Intrinsics) -> Self {
        let r = pose.rotation.inverse();
        let t = -(r * pose.translation);
        let m = r.matrix();
        SplatCamera {
            rotation: [0, 1, 2].map(|i| [0, 1, 2].map(|j| m[(i, j)] as f32)),
            translation: [t.x as f32, t.y as f32, t.z as f32],
            fx: intr.fx as f32,
            fy: intr.fy as f32,
            cx: intr.cx as f32,
            cy: intr.cy as f32,
            width: intr.width,
            height: intr.height,
        }
    }

    /// The same pose and field of view at `side × side` pixels: the intrinsics scaled by
    /// side / width and side / height (a feature map's camera).
    pub fn resized(&self, side: u32) -> SplatCamera {
        let (sx, sy) = (side as f32 / self.width as f32, side as f32 / self.height as f32);
        SplatCamera {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            width: side,
            height: side,
            ..*self
        }
    }

    pub fn tiles(&self) -> (u32, u32) {
        (self.width.div_ceil(TILE_SIZE), self.height.div_ceil(TILE_SIZE))
    }
}

/// One Gaussian projected into one camera. `radius == [0, 0]` means culled.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Projected<S = f32> {
    pub mean2d: [S; 2],
    /// Upper triangle of the inverse 2D covariance: (a, b, c) with σ = ½(a dx² + c dy²) + b dx dy.
    pub conic: [S; 3],
    pub depth: S,
    pub radius: [i32; 2],
}

fn quat_to_rotmat<S: Real>(q: [S; 4]) -> [[S; 3]; 3] {
    let (one, two) = (S::one(), S::lit(2.0));
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    let (x2, y2, z2) = (x * x, y * y, z * z);
    let (xy, xz, yz, wx, wy, wz) = (x * y, x * z, y * z, w * x, w * y, w * z);
    [
        [one - two * (y2 + z2), two * (xy - wz), two * (xz + wy)],
        [two * (xy + wz), one - two * (x2 + z2), two * (yz - wx)],
        [two * (xz - wy), two * (yz + wx), one - two * (x2 + y2)],
    ]
}

fn mat_mul<S: Real>(a: &[[S; 3]; 3], b: &[[S; 3]; 3]) -> [[S; 3]; 3] {
    let mut out = [[S::zero(); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    out
}

fn transpose<S: Real>(a: &[[S; 3]; 3]) -> [[S; 3]; 3] {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| a[j][i]))
}

/// Σ = R S Sᵀ Rᵀ from a quaternion and linear scales.
pub fn quat_scale_to_covar<S: Real>(q: [S; 4], s: [S; 3]) -> [[S; 3]; 3] {
    let r = quat_to_rotmat(q);
    let m = [0, 1, 2].map(|i| [0, 1, 2].map(|j| r[i][j] * s[j]));
    mat_mul(&m, &transpose(&m))
}

/// Projects one Gaussian (gsplat's `projection_ewa_3dgs_fused_fwd_kernel`, pinhole).
pub fn project_gaussian<S: Real>(
    mean: [S; 3],
    quat: [S; 4],
    scale: [S; 3],
    opacity: S,
    cam: &SplatCamera,
    settings: &SplatSettings,
) -> Projected<S> {
    let culled = Projected::default();
    let r = &cam.rotation.map(|row| row.map(S::lit_f32));
    let t = cam.translation.map(S::lit_f32);
    let mc = [0, 1, 2].map(|i| r[i][0] * mean[0] + r[i][1] * mean[1] + r[i][2] * mean[2] + t[i]);
    if mc[2] < S::lit_f32(settings.near_plane) || mc[2] > S::lit_f32(settings.far_plane) {
        return culled;
    }
    let covar = quat_scale_to_covar(quat, scale);
    let covar_c = mat_mul(&mat_mul(r, &covar), &transpose(r));

    // Perspective projection; the Jacobian uses x/z, y/z clamped to 1.3 × the half-FOV
    // tangent (beyond the image), the projected centre does not.
    let lims = FovLimits::<S>::new(cam);
    let (fx, fy, cx, cy) = (lims.fx, lims.fy, lims.cx, lims.cy);
    let (w, h) = (lims.w, lims.h);
    let (x, y, z) = (mc[0], mc[1], mc[2]);
    let rz = S::one() / z;
    let rz2 = rz * rz;
    let tx = z * lims.x_pos.min((-lims.x_neg).max(x * rz));
    let ty = z * lims.y_pos.min((-lims.y_neg).max(y * rz));
    // J is 2×3: [[fx/z, 0, -fx tx/z²], [0, fy/z, -fy ty/z²]].
    let j = [[fx * rz, S::zero(), -fx * tx * rz2], [S::zero(), fy * rz, -fy * ty * rz2]];
    let mut jc = [[S::zero(); 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            jc[a][b] = j[a][0] * covar_c[0][b] + j[a][1] * covar_c[1][b] + j[a][2] * covar_c[2][b];
        }
    }
    let mut cov2d = [[S::zero(); 2]; 2];
    for a in 0..2 {
        for b in 0..2 {
            cov2d[a][b] = jc[a][0] * j[b][0] + jc[a][1] * j[b][1] + jc[a][2] * j[b][2];
        }
    }
    let mean2d = [fx * x * rz + cx, fy * y * rz + cy];

    // Low-pass filter, then the conic.
    let eps2d = S::lit_f32(settings.eps2d);
    cov2d[0][0] = cov2d[0][0] + eps2d;
    cov2d[1][1] = cov2d[1][1] + eps2d;
    let det = cov2d[0][0] * cov2d[1][1] - cov2d[0][1] * cov2d[1][0];
    if det <= S::zero() {
        return culled;
    }
    let inv_det = S::one() / det;
    let conic = [cov2d[1][1] * inv_det, -cov2d[0][1] * inv_det, cov2d[0][0] * inv_det];

    // Opacity-aware extent (https://arxiv.org/pdf/2402.00525, B.2).
    let threshold = S::lit_f32(ALPHA_THRESHOLD);
    if opacity < threshold {
        return culled;
    }
    let extend = S::lit_f32(3.33).min((S::lit(2.0) * (opacity / threshold).ln()).sqrt());
    let radius_x = (extend * cov2d[0][0].sqrt()).ceil();
    let radius_y = (extend * cov2d[1][1].sqrt()).ceil();
    if radius_x <= S::zero() && radius_y <= S::zero() {
        return culled;
    }
    if mean2d[0] + radius_x <= S::zero()
        || mean2d[0] - radius_x >= w
        || mean2d[1] + radius_y <= S::zero()
        || mean2d[1] - radius_y >= h
    {
        return culled;
    }
    let radius = [radius_x.to_i32().unwrap_or(i32::MAX), radius_y.to_i32().unwrap_or(i32::MAX)];
    Projected { mean2d, conic, depth: z, radius }
}

/// A camera's intrinsics in the renderer's scalar, and the limits of x/z and y/z beyond
/// which the EWA Jacobian is clamped (1.3 × the half-FOV tangent past the image edge).
pub(crate) struct FovLimits<S> {
    pub fx: S,
    pub fy: S,
    pub cx: S,
    pub cy: S,
    pub w: S,
    pub h: S,
    pub x_pos: S,
    pub x_neg: S,
    pub y_pos: S,
    pub y_neg: S,
}

impl<S: Real> FovLimits<S> {
    pub fn new(cam: &SplatCamera) -> Self {
        let (w, h) = (S::lit_f32(cam.width as f32), S::lit_f32(cam.height as f32));
        let (fx, fy, cx, cy) = (S::lit_f32(cam.fx), S::lit_f32(cam.fy), S::lit_f32(cam.cx), S::lit_f32(cam.cy));
        let (half, extra) = (S::lit(0.5), S::lit_f32(0.3));
        let tan_fovx = half * w / fx;
        let tan_fovy = half * h / fy;
        FovLimits {
            fx,
            fy,
            cx,
            cy,
            w,
            h,
            x_pos: (w - cx) / fx + extra * tan_fovx,
            x_neg: cx / fx + extra * tan_fovx,
            y_pos: (h - cy) / fy + extra * tan_fovy,
            y_neg: cy / fy + extra * tan_fovy,
        }
    }
}

/// Stage 1: every Gaussian into one camera.
pub fn project<S: Real>(g: &Gaussians<S>, cam: &SplatCamera, settings: &SplatSettings) -> Vec<Projected<S>> {
    (0..g.len())
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| project_gaussian(g.means[i], g.quats[i], g.scales[i], g.opacities[i], cam, settings))
        .collect()
}

/// Tile rectangle [min, max) a projected Gaussian touches (gsplat's `isect_tiles`).
pub fn tile_bounds<S: Real>(p: &Projected<S>, cam: &SplatCamera) -> ([u32; 2], [u32; 2]) {
    let (tw, th) = cam.tiles();
    let ts = S::lit_f32(TILE_SIZE as f32);
    let (tx, ty) = (p.mean2d[0] / ts, p.mean2d[1] / ts);
    let (rx, ry) = (S::lit_f32(p.radius[0] as f32) / ts, S::lit_f32(p.radius[1] as f32) / ts);
    let clamp = |v: S, hi: u32| -> u32 { (v.max(S::zero()).to_u32().unwrap_or(u32::MAX)).min(hi) };
    (
        [clamp((tx - rx).floor(), tw), clamp((ty - ry).floor(), th)],
        [clamp((tx + rx).ceil(), tw), clamp((ty + ry).ceil(), th)],
    )
}

/// A (tile, Gaussian) intersection with its sort key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Intersection {
    pub tile: u32,
    /// The depth's f32 bits: positive floats order like their bit patterns.
    pub depth_bits: u32,
    pub gaussian: u32,
}

/// Stage 2: count tiles per Gaussian, prefix-sum the counts, emit the pairs.
pub fn bin_tiles<S: Real>(projected: &[Projected<S>], cam: &SplatCamera) -> Vec<Intersection> {
    let (tw, _) = cam.tiles();
    let counts: Vec<u32> = projected
        .par_iter()
        .with_min_len(1024)
        .map(|p| {
            if p.radius[0] <= 0 || p.radius[1] <= 0 {
                return 0;
            }
            let (lo, hi) = tile_bounds(p, cam);
            (hi[0] - lo[0]) * (hi[1] - lo[1])
        })
        .collect();
    let mut offsets = Vec::with_capacity(counts.len() + 1);
    let mut acc = 0usize;
    offsets.push(0);
    for &c in &counts {
        acc += c as usize;
        offsets.push(acc);
    }
    let mut pairs = vec![Intersection { tile: 0, depth_bits: 0, gaussian: 0 }; acc];
    // Each Gaussian writes its own disjoint slice.
    let mut slices: Vec<&mut [Intersection]> = Vec::with_capacity(counts.len());
    let mut rest: &mut [Intersection] = &mut pairs;
    for &c in &counts {
        let (head, tail) = rest.split_at_mut(c as usize);
        slices.push(head);
        rest = tail;
    }
    slices.into_par_iter().with_min_len(1024).enumerate().for_each(|(i, out)| {
        if out.is_empty() {
            return;
        }
        let p = &projected[i];
        let (lo, hi) = tile_bounds(p, cam);
        let mut k = 0;
        for ty in lo[1]..hi[1] {
            for tx in lo[0]..hi[0] {
                out[k] = Intersection { tile: ty * tw + tx, depth_bits: depth_key(p.depth), gaussian: i as u32 };
                k += 1;
            }
        }
    });
    pairs
}

/// Stage 3: sort by (tile, depth); equal depths keep Gaussian order (the key includes the
/// index, which is what gsplat's stable radix sort over index-ordered pairs gives).
pub fn sort_intersections(pairs: &mut [Intersection]) {
    pairs.par_sort_unstable();
}

/// Stage 4: the [start, end) range of each tile in the sorted pairs.
pub fn tile_ranges(pairs: &[Intersection], n_tiles: u32) -> Vec<(u32, u32)> {
    let mut ranges = vec![(0u32, 0u32); n_tiles as usize];
    let mut k = 0usize;
    for (t, r) in ranges.iter_mut().enumerate() {
        let start = k;
        while k < pairs.len() && pairs[k].tile == t as u32 {
            k += 1;
        }
        *r = (start as u32, k as u32);
    }
    ranges
}

/// The sort key of a depth: its f32 bits (positive floats order like their bit patterns).
/// An f64 render sorts by the f32-rounded depth, so it visits Gaussians in the f32 order.
fn depth_key<S: Real>(depth: S) -> u32 {
    depth.to_f32().unwrap_or(f32::MAX).to_bits()
}

/// Rendered outputs of one view.
#[derive(Debug, Clone, PartialEq)]
pub struct SplatImage<S = f32> {
    pub width: u32,
    pub height: u32,
    pub channels: usize,
    /// Row-major H × W × channels: Σ c·α·T + T·background.
    pub colour: Vec<S>,
    /// 1 − T.
    pub alpha: Vec<S>,
    /// Expected depth Σ z·α·T / (1 − T); 0 where nothing was composited.
    pub depth: Vec<S>,
}

/// Pixel rectangle [x0, x1) × [y0, y1) (image coordinates) outside which a projected
/// Gaussian's alpha is below 1/255 for every pixel centre: the bounding box of the ellipse
/// σ ≤ ln(255·o), widened by a pixel so rounding never cuts a contributing pixel.
pub fn contribution_rect<S: Real>(p: &Projected<S>, opacity: S) -> [i64; 4] {
    let f = |v: S| v.to_f64().unwrap_or(f64::NAN);
    let l = (f(opacity) / ALPHA_THRESHOLD as f64).ln();
    if l <= 0.0 {
        return [0, 0, 0, 0];
    }
    let (a, b, c) = (f(p.conic[0]), f(p.conic[1]), f(p.conic[2]));
    let det = a * c - b * b;
    if det <= 0.0 {
        // Not positive definite (rounding): no bound, the caller clips to the tile.
        return [i64::MIN / 4, i64::MIN / 4, i64::MAX / 4, i64::MAX / 4];
    }
    let (hx, hy) = ((2.0 * l * c / det).sqrt(), (2.0 * l * a / det).sqrt());
    let (mx, my) = (f(p.mean2d[0]), f(p.mean2d[1]));
    [
        (mx - hx - 0.5).floor() as i64 - 1,
        (my - hy - 0.5).floor() as i64 - 1,
        (mx + hx - 0.5).ceil() as i64 + 2,
        (my + hy - 0.5).ceil() as i64 + 2,
    ]
}

/// Stage 5: front-to-back compositing of every tile.
///
/// Each pixel composites the Gaussians of its tile in depth order with gsplat's rules
/// (skip σ < 0 and α < 1/255, stop before T·(1 − α) ≤ 1e-4). The CPU loop runs Gaussian
/// by Gaussian over the pixels of the tile that its [`contribution_rect`] covers — the
/// pixels it skips are exactly those where gsplat would skip it for α < 1/255 — so every
/// pixel sees the same sequence of operations as gsplat's pixel-per-thread kernel (which
/// the WGSL shader mirrors), at the cost of the splat's area instead of the tile's.
pub fn rasterize<S: Real>(
    g: &Gaussians<S>,
    projected: &[Projected<S>],
    pairs: &[Intersection],
    ranges: &[(u32, u32)],
    cam: &SplatCamera,
    settings: &SplatSettings,
) -> SplatImage<S> {
    rasterize_recorded(g, projected, pairs, ranges, cam, settings).0
}

/// [`rasterize`], also returning what the backward pass replays from: each pixel's final
/// transmittance and one past the index (in `pairs`) of the last Gaussian it composited
/// (0: none), as gsplat's forward keeps `last_ids`.
pub fn rasterize_recorded<S: Real>(
    g: &Gaussians<S>,
    projected: &[Projected<S>],
    pairs: &[Intersection],
    ranges: &[(u32, u32)],
    cam: &SplatCamera,
    settings: &SplatSettings,
) -> (SplatImage<S>, Vec<S>, Vec<u32>) {
    let (w, h, ch) = (cam.width as usize, cam.height as usize, g.channels);
    let (tw, _) = cam.tiles();
    let ts = TILE_SIZE as usize;
    let bg = |k: usize| S::lit_f32(settings.background.get(k).copied().unwrap_or(0.0));
    let (zero, one, half) = (S::zero(), S::one(), S::lit(0.5));
    let (alpha_max, threshold, t_min) =
        (S::lit_f32(settings.alpha_max), S::lit_f32(ALPHA_THRESHOLD), S::lit_f32(TRANSMITTANCE_MIN));
    type Tile<S> = (Vec<S>, Vec<S>, Vec<S>, Vec<S>, Vec<u32>);
    let tiles: Vec<Tile<S>> = ranges
        .par_iter()
        .enumerate()
        .map(|(t, &(start, end))| {
            let (tx, ty) = (t % tw as usize, t / tw as usize);
            let (x0, y0) = (tx * ts, ty * ts);
            let (x1, y1) = ((x0 + ts).min(w), (y0 + ts).min(h));
            let mut colour = vec![zero; ts * ts * ch];
            let mut trans = vec![one; ts * ts];
            let mut depth = vec![zero; ts * ts];
            let mut last = vec![0u32; ts * ts];
            // Bit lx of done_rows[ly]: that pixel has stopped compositing. A Gaussian then
            // visits only the pixels of its span that are still open.
            let mut done_rows = [0u32; TILE_SIZE as usize];
            let full_row = (1u32 << (x1 - x0)) - 1;
            let mut open_rows = y1 - y0;
            for (k, isect) in (start..end).zip(&pairs[start as usize..end as usize]) {
                if open_rows == 0 {
                    break;
                }
                let gi = isect.gaussian as usize;
                let p = &projected[gi];
                let opac = g.opacities[gi];
                let r = contribution_rect(p, opac);
                let (rx0, ry0) = (r[0].max(x0 as i64) as usize, r[1].max(y0 as i64) as usize);
                let (rx1, ry1) =
                    (r[2].min(x1 as i64).max(rx0 as i64) as usize, r[3].min(y1 as i64).max(ry0 as i64) as usize);
                if rx0 >= rx1 {
                    continue;
                }
                let span = ((1u32 << (rx1 - rx0)) - 1) << (rx0 - x0);
                let f = &g.features[gi * ch..(gi + 1) * ch];
                let c = p.conic;
                for i in ry0..ry1 {
                    let ly = i - y0;
                    let mut todo = span & !done_rows[ly];
                    if todo == 0 {
                        continue;
                    }
                    let dy = p.mean2d[1] - (S::lit_f32(i as f32) + half);
                    while todo != 0 {
                        let lx = todo.trailing_zeros() as usize;
                        todo &= todo - 1;
                        let j = x0 + lx;
                        let l = ly * ts + lx;
                        let dx = p.mean2d[0] - (S::lit_f32(j as f32) + half);
                        let sigma = half * (c[0] * dx * dx + c[2] * dy * dy) + c[1] * dx * dy;
                        let a = alpha_max.min(opac * (-sigma).exp());
                        if sigma < zero || a < threshold {
                            continue;
                        }
                        let next_t = trans[l] * (one - a);
                        if next_t <= t_min {
                            done_rows[ly] |= 1 << lx;
                            if done_rows[ly] == full_row {
                                open_rows -= 1;
                            }
                            continue;
                        }
                        // The weight once, reused for every channel.
                        let vis = a * trans[l];
                        let out = &mut colour[l * ch..(l + 1) * ch];
                        for k in 0..ch {
                            out[k] = out[k] + f[k] * vis;
                        }
                        depth[l] = depth[l] + p.depth * vis;
                        trans[l] = next_t;
                        last[l] = k + 1;
                    }
                }
            }
            // Background, alpha and normalised depth.
            let mut alpha = vec![zero; ts * ts];
            for l in 0..ts * ts {
                let t_acc = trans[l];
                for k in 0..ch {
                    colour[l * ch + k] = colour[l * ch + k] + t_acc * bg(k);
                }
                alpha[l] = one - t_acc;
                depth[l] = if t_acc < one { depth[l] / (one - t_acc) } else { zero };
            }
            (colour, alpha, depth, trans, last)
        })
        .collect();
    let mut img = SplatImage {
        width: cam.width,
        height: cam.height,
        channels: ch,
        colour: vec![zero; w * h * ch],
        alpha: vec![zero; w * h],
        depth: vec![zero; w * h],
    };
    let mut transmittance = vec![one; w * h];
    let mut last_ids = vec![0u32; w * h];
    for (t, (colour, alpha, depth, trans, last)) in tiles.into_iter().enumerate() {
        let (tx, ty) = (t % tw as usize, t / tw as usize);
        for ly in 0..ts {
            let i = ty * ts + ly;
            if i >= h {
                break;
            }
            for lx in 0..ts {
                let j = tx * ts + lx;
                if j >= w {
                    break;
                }
                let (l, p) = (ly * ts + lx, i * w + j);
                img.alpha[p] = alpha[l];
                img.depth[p] = depth[l];
                transmittance[p] = trans[l];
                last_ids[p] = last[l];
                img.colour[p * ch..(p + 1) * ch].copy_from_slice(&colour[l * ch..(l + 1) * ch]);
            }
        }
    }
    (img, transmittance, last_ids)
}

/// Renders one view through all stages.
pub fn render_view<S: Real>(g: &Gaussians<S>, cam: &SplatCamera, settings: &SplatSettings) -> SplatImage<S> {
    let projected = project(g, cam, settings);
    let mut pairs = bin_tiles(&projected, cam);
    sort_intersections(&mut pairs);
    let (tw, th) = cam.tiles();
    let ranges = tile_ranges(&pairs, tw * th);
    rasterize(g, &projected, &pairs, &ranges, cam, settings)
}

/// Renders several views (a panorama) of the same Gaussians.
pub fn render_views(g: &Gaussians, cams: &[SplatCamera], settings: &SplatSettings) -> Vec<SplatImage> {
    cams.par_iter().map(|c| render_view(g, c, settings)).collect()
}
