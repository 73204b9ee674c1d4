//! Triangle-mesh worlds: scenes loaded from glTF 2.0 (`.glb`, `.gltf`), PLY and OBJ + MTL
//! files, rendered with the same RGB-D conventions as the embedded simulator, and a
//! navigable floor grid cast from them.
//!
//! Real datasets (Matterport3D and HM3D as habitat loads them, ScanNet reconstructions) come
//! as textured or vertex-coloured meshes. A [`MeshScene`] holds their triangles, materials
//! and textures in the world frame (Habitat's: y up, metres), casts rays through a BVH
//! ([`bvh`]), and renders a [`View`] exactly as [`crate::sim::render_view`] does for the
//! procedural houses, so every later stage runs unchanged on either.
//!
//! Colours are unlit, as habitat renders Matterport3D textures: texture × base-colour factor ×
//! vertex colour × face colour, with 8-bit values (sRGB as stored) used as they are.

pub mod bvh;
pub mod export;
mod image;
mod load_gltf;
mod load_obj;
mod load_ply;
pub mod nav;

use std::path::Path;

use anyhow::{anyhow, bail, Result};
use rayon::prelude::*;

use crate::geometry::{Intrinsics, Pose};
use crate::sim::View;
pub use bvh::MeshHit;
pub use nav::{nav_grid, NavParams};

/// Which axis of a file points up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum UpAxis {
    /// Habitat's world frame already: glTF's convention, HM3D, our own exports.
    #[default]
    Y,
    /// Matterport3D's meshes (and most scanners' native frames): habitat rotates them into its
    /// y-up world by (x, y, z) → (x, z, −y), the frame R2R-CE's positions are given in.
    Z,
}

impl UpAxis {
    /// The up axis of a scene's files, from its dataset-qualified id: ids starting with
    /// `mp3d/` (Matterport3D, whose GLBs are z-up) give [`UpAxis::Z`]; every other id
    /// (`hm3d/…`, ScanNet, `simhouse-…`) gives [`UpAxis::Y`].
    pub fn default_for_scene_id(scene_id: &str) -> UpAxis {
        if scene_id.starts_with("mp3d/") {
            UpAxis::Z
        } else {
            UpAxis::Y
        }
    }

    /// A point of the file in the y-up world.
    #[inline]
    pub fn to_world(self, p: [f64; 3]) -> [f64; 3] {
        match self {
            UpAxis::Y => p,
            UpAxis::Z => [p[0], p[2], -p[1]],
        }
    }
}

/// How to read a mesh file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MeshOptions {
    pub up_axis: UpAxis,
}

/// What a texture coordinate outside [0, 1] reads (glTF's sampler wrap modes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Wrap {
    #[default]
    Repeat,
    ClampToEdge,
    MirroredRepeat,
}

impl Wrap {
    #[inline]
    fn index(self, i: i64, n: usize) -> usize {
        let n = n as i64;
        (match self {
            Wrap::Repeat => i.rem_euclid(n),
            Wrap::ClampToEdge => i.clamp(0, n - 1),
            Wrap::MirroredRepeat => {
                let m = i.rem_euclid(2 * n);
                if m >= n {
                    2 * n - 1 - m
                } else {
                    m
                }
            }
        }) as usize
    }
}

/// An 8-bit RGBA image; texture coordinate (0, 0) is the top-left corner of its first row.
#[derive(Debug, Clone, PartialEq)]
pub struct Texture {
    pub width: usize,
    pub height: usize,
    /// Row-major, width·height·4.
    pub rgba: Vec<u8>,
    pub wrap_s: Wrap,
    pub wrap_t: Wrap,
}

impl Texture {
    /// Bilinear sample at texture coordinates (u, v), each channel in [0, 1].
    pub fn sample(&self, u: f64, v: f64) -> [f64; 4] {
        let x = u * self.width as f64 - 0.5;
        let y = v * self.height as f64 - 0.5;
        if !(x.is_finite() && y.is_finite()) {
            return [0.0; 4];
        }
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let (xa, xb) = (self.wrap_s.index(x0, self.width), self.wrap_s.index(x0 + 1, self.width));
        let (ya, yb) = (self.wrap_t.index(y0, self.height), self.wrap_t.index(y0 + 1, self.height));
        let px = |x: usize, y: usize, c: usize| self.rgba[(y * self.width + x) * 4 + c] as f64;
        let mut out = [0.0; 4];
        for (c, o) in out.iter_mut().enumerate() {
            let top = px(xa, ya, c) * (1.0 - fx) + px(xb, ya, c) * fx;
            let bottom = px(xa, yb, c) * (1.0 - fx) + px(xb, yb, c) * fx;
            *o = (top * (1.0 - fy) + bottom * fy) / 255.0;
        }
        out
    }
}

/// A surface's colour source.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshMaterial {
    /// RGBA multiplier (glTF's baseColorFactor, OBJ's Kd); alpha is kept but not rendered.
    pub base_colour: [f64; 4],
    /// Index into [`MeshData::textures`].
    pub texture: Option<usize>,
}

impl Default for MeshMaterial {
    fn default() -> Self {
        MeshMaterial { base_colour: [1.0; 4], texture: None }
    }
}

/// The triangles of a scene and what colours them, in the y-up world frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MeshData {
    pub positions: Vec<[f64; 3]>,
    /// Counter-clockwise seen from the front (glTF's and PLY's convention).
    pub triangles: Vec<[u32; 3]>,
    /// Per triangle, an index into `materials`.
    pub triangle_materials: Vec<u32>,
    /// Per vertex, when any part of the file has texture coordinates.
    pub uvs: Option<Vec<[f32; 2]>>,
    /// Per vertex RGB multiplier in [0, 1], when the file has vertex colours.
    pub vertex_colours: Option<Vec<[f32; 3]>>,
    /// Per triangle RGB multiplier in [0, 1], when the file has face colours.
    pub face_colours: Option<Vec<[f32; 3]>>,
    pub materials: Vec<MeshMaterial>,
    pub textures: Vec<Texture>,
}

impl MeshData {
    /// Every index in range and every array of the right length.
    pub fn check(&self) -> Result<()> {
        let nv = self.positions.len();
        if self.triangles.len() > u32::MAX as usize || nv > u32::MAX as usize {
            bail!("{} triangles over {nv} vertices is more than 32-bit indices can address", self.triangles.len());
        }
        for (k, t) in self.triangles.iter().enumerate() {
            if let Some(&i) = t.iter().find(|&&i| i as usize >= nv) {
                bail!("triangle {k} uses vertex {i}, but there are only {nv} vertices");
            }
        }
        if self.triangle_materials.len() != self.triangles.len() {
            bail!("{} material indices for {} triangles", self.triangle_materials.len(), self.triangles.len());
        }
        if let Some(&m) = self.triangle_materials.iter().find(|&&m| m as usize >= self.materials.len()) {
            bail!("a triangle uses material {m}, but there are only {} materials", self.materials.len());
        }
        for (k, m) in self.materials.iter().enumerate() {
            if let Some(t) = m.texture.filter(|&t| t >= self.textures.len()) {
                bail!("material {k} uses texture {t}, but there are only {} textures", self.textures.len());
            }
        }
        for (k, t) in self.textures.iter().enumerate() {
            if t.width == 0 || t.height == 0 || t.rgba.len() != t.width * t.height * 4 {
                bail!("texture {k} is {}x{} with {} bytes of RGBA", t.width, t.height, t.rgba.len());
            }
        }
        if let Some(uv) = &self.uvs {
            if uv.len() != nv {
                bail!("{} texture coordinates for {nv} vertices", uv.len());
            }
        }
        if let Some(c) = &self.vertex_colours {
            if c.len() != nv {
                bail!("{} vertex colours for {nv} vertices", c.len());
            }
        }
        if let Some(c) = &self.face_colours {
            if c.len() != self.triangles.len() {
                bail!("{} face colours for {} triangles", c.len(), self.triangles.len());
            }
        }
        Ok(())
    }
}

/// Per-vertex texture coordinates and colours gathered over a file's parts, of which some
/// may have none: those are padded with neutral values (uv 0, colour white).
#[derive(Default)]
pub(super) struct VertexAttributes {
    uvs: Vec<[f32; 2]>,
    colours: Vec<[f32; 3]>,
    any_uv: bool,
    any_colour: bool,
}

impl VertexAttributes {
    /// Pads both arrays to `base` vertices, before a part's own attributes.
    pub(super) fn pad(&mut self, base: usize) {
        self.uvs.resize(base, [0.0; 2]);
        self.colours.resize(base, [1.0; 3]);
    }

    pub(super) fn extend_uvs(&mut self, uvs: impl IntoIterator<Item = [f32; 2]>) {
        self.any_uv = true;
        self.uvs.extend(uvs);
    }

    pub(super) fn extend_colours(&mut self, colours: impl IntoIterator<Item = [f32; 3]>) {
        self.any_colour = true;
        self.colours.extend(colours);
    }

    /// Stores the attributes any part had, adds the default material when a part used it,
    /// and refuses a file without triangles (`empty` says so in the file's terms).
    pub(super) fn finish(mut self, mut out: MeshData, uses_default: bool, empty: &str) -> Result<MeshData> {
        if uses_default {
            out.materials.push(MeshMaterial::default());
        }
        let nv = out.positions.len();
        if self.any_uv {
            self.uvs.resize(nv, [0.0; 2]);
            out.uvs = Some(self.uvs);
        }
        if self.any_colour {
            self.colours.resize(nv, [1.0; 3]);
            out.vertex_colours = Some(self.colours);
        }
        if out.triangles.is_empty() {
            bail!("{empty}");
        }
        Ok(out)
    }
}

/// A triangle mesh with a BVH over it: ray casting, colours and RGB-D views.
#[derive(Debug, Clone)]
pub struct MeshScene {
    data: MeshData,
    bvh: bvh::Bvh,
}

impl MeshScene {
    /// Checks the data and builds the hierarchy.
    pub fn new(data: MeshData) -> Result<MeshScene> {
        data.check()?;
        let bvh = bvh::Bvh::build(data.triangles.len(), |i| corners(&data, i as u32));
        Ok(MeshScene { data, bvh })
    }

    /// Reads a mesh file, choosing the reader by extension: `.glb`/`.gltf` (glTF 2.0),
    /// `.ply`, `.obj` (with its MTL files and textures).
    pub fn load(path: &Path, options: &MeshOptions) -> Result<MeshScene> {
        let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
        let data = match ext.as_str() {
            "glb" | "gltf" => load_gltf::load(path, options),
            "ply" => load_ply::load(path, options),
            "obj" => load_obj::load(path, options),
            _ => Err(anyhow!("not a mesh file this reader knows (.glb, .gltf, .ply or .obj)")),
        }
        .map_err(|e| anyhow!("{}: {e:#}", path.display()))?;
        MeshScene::new(data).map_err(|e| anyhow!("{}: {e:#}", path.display()))
    }

    pub fn data(&self) -> &MeshData {
        &self.data
    }

    pub fn triangle_count(&self) -> usize {
        self.data.triangles.len()
    }

    /// Nodes of the hierarchy (for benchmarks and reports).
    pub fn bvh_nodes(&self) -> usize {
        self.bvh.node_count()
    }

    /// Axis-aligned bounds (min, max) of every triangle; None for an empty scene.
    pub fn bounds(&self) -> Option<([f64; 3], [f64; 3])> {
        self.bvh.bounds()
    }

    /// The three corners of a triangle.
    #[inline]
    pub fn triangle(&self, triangle: u32) -> [[f64; 3]; 3] {
        corners(&self.data, triangle)
    }

    /// The (unnormalised) normal of a triangle's front side: (v1 − v0) × (v2 − v0).
    pub fn triangle_normal(&self, triangle: u32) -> [f64; 3] {
        let [a, b, c] = self.triangle(triangle);
        let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]]
    }

    /// Nearest triangle along `o + t d` with t in (t_min, t_max), either side facing the ray
    /// (scans do not wind their triangles consistently). Equal t goes to the lower index.
    pub fn intersect(&self, o: [f64; 3], d: [f64; 3], t_min: f64, t_max: f64) -> Option<MeshHit> {
        self.bvh.intersect(&bvh::Ray::new(o, d), t_min, t_max)
    }

    /// The same answer as [`MeshScene::intersect`] by testing every triangle (for tests).
    pub fn intersect_brute_force(&self, o: [f64; 3], d: [f64; 3], t_min: f64, t_max: f64) -> Option<MeshHit> {
        bvh::brute_force(&bvh::Ray::new(o, d), self.data.triangles.len(), t_min, t_max, |i| corners(&self.data, i))
    }

    /// Every triangle the ray meets with t in (t_min, t_max), sorted by t then triangle.
    pub fn hits_along(&self, o: [f64; 3], d: [f64; 3], t_min: f64, t_max: f64) -> Vec<MeshHit> {
        let mut out = Vec::new();
        self.bvh.all_hits(&bvh::Ray::new(o, d), t_min, t_max, &mut out);
        out.sort_by(|a, b| a.t.total_cmp(&b.t).then(a.triangle.cmp(&b.triangle)));
        out
    }

    /// Unlit colour at a hit, each channel in [0, 1].
    pub fn colour_at(&self, hit: &MeshHit) -> [f64; 3] {
        let d = &self.data;
        let k = hit.triangle as usize;
        let tri = d.triangles[k];
        let b = hit.barycentrics;
        let material = &d.materials[d.triangle_materials[k] as usize];
        let mut c = [material.base_colour[0], material.base_colour[1], material.base_colour[2]];
        let mix = |v: [[f32; 3]; 3]| -> [f64; 3] {
            let mut out = [0.0; 3];
            for (ch, o) in out.iter_mut().enumerate() {
                *o = b[0] * v[0][ch] as f64 + b[1] * v[1][ch] as f64 + b[2] * v[2][ch] as f64;
            }
            out
        };
        if let (Some(t), Some(uvs)) = (material.texture, &d.uvs) {
            let uv = |i: u32| uvs[i as usize];
            let (a, bb, cc) = (uv(tri[0]), uv(tri[1]), uv(tri[2]));
            let u = b[0] * a[0] as f64 + b[1] * bb[0] as f64 + b[2] * cc[0] as f64;
            let v = b[0] * a[1] as f64 + b[1] * bb[1] as f64 + b[2] * cc[1] as f64;
            let s = d.textures[t].sample(u, v);
            for ch in 0..3 {
                c[ch] *= s[ch];
            }
        }
        if let Some(vc) = &d.vertex_colours {
            let m = mix([vc[tri[0] as usize], vc[tri[1] as usize], vc[tri[2] as usize]]);
            for ch in 0..3 {
                c[ch] *= m[ch];
            }
        }
        if let Some(fc) = &d.face_colours {
            for ch in 0..3 {
                c[ch] *= fc[k][ch] as f64;
            }
        }
        c
    }

    /// Renders one view with [`crate::sim::render_view`]'s rules: rays traced to
    /// 1.5·max_depth + 1, depth kept up to `max_depth` and 0 beyond (colour kept), black and
    /// depth 0 where nothing is hit.
    pub fn render_view(&self, pose: &Pose, intr: &Intrinsics, max_depth: f64) -> View {
        let (w, h) = (intr.width as usize, intr.height as usize);
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![0f32; w * h];
        if w == 0 || h == 0 {
            return View { rgb, depth };
        }
        let o = pose.translation;
        let o = [o.x, o.y, o.z];
        // Bands of TILE rows in parallel, each traced in TILE × TILE tiles: neighbouring rays
        // walk mostly the same nodes, and a tile's share of the tree stays in cache.
        let band = |(b, (rgb_band, depth_band)): (usize, (&mut [u8], &mut [f32]))| {
            let rows = depth_band.len() / w;
            for j0 in (0..w).step_by(TILE) {
                for r in 0..rows {
                    let i = b * TILE + r;
                    for j in j0..(j0 + TILE).min(w) {
                        // Camera z = 1, so the hit parameter is the planar depth.
                        let d = pose.rotation * intr.ray_direction(j as f64 + 0.5, i as f64 + 0.5);
                        if let Some(hit) = self.intersect(o, [d.x, d.y, d.z], 1e-6, max_depth * 1.5 + 1.0) {
                            let c = self.colour_at(&hit);
                            let px = r * w + j;
                            for k in 0..3 {
                                rgb_band[3 * px + k] = (c[k].clamp(0.0, 1.0) * 255.0).round() as u8;
                            }
                            depth_band[px] = if hit.t <= max_depth { hit.t as f32 } else { 0.0 };
                        }
                    }
                }
            }
        };
        rgb.par_chunks_mut(w * 3 * TILE).zip(depth.par_chunks_mut(w * TILE)).enumerate().for_each(band);
        View { rgb, depth }
    }
}

/// Side of the square tiles [`MeshScene::render_view`] traces rays in.
const TILE: usize = 8;

#[inline]
fn corners(d: &MeshData, triangle: u32) -> [[f64; 3]; 3] {
    let t = d.triangles[triangle as usize];
    [d.positions[t[0] as usize], d.positions[t[1] as usize], d.positions[t[2] as usize]]
}

#[cfg(test)]
mod tests;
