//! Writes a procedural house's scene as a mesh (GLB or PLY), so the simulator's worlds open
//! in habitat, Blender and MeshLab, and so the mesh renderer can be checked against the box
//! ray caster on the same world.
//!
//! The simulator's colours are Lambert-shaded albedo under the scene's one directional light,
//! and the meshes are read unlit, so the shading is baked in:
//! - GLB: a face of a box with a flat material is one quad whose baseColorFactor is its
//!   shaded colour (constant over the face: its normal is). Any other face gets its own
//!   texture holding the shaded procedural colour sampled at texel centres (`texel` metres
//!   apart); a cylinder's side is one texture around it (REPEAT across the seam), shaded
//!   with the true cylinder normal at each texel, on 48 flat facets. Materials carry
//!   KHR_materials_unlit so viewers show the baked colours as they are.
//! - PLY: vertex colours and face colours (the same shaded colour at the vertices and at the
//!   face centre). Flat box faces are one quad; patterned faces are tessellated into cells of
//!   `ply_cell` metres so the pattern survives as colours.

use std::path::Path;

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde_json::json;

use crate::dataset::temporary::Temporary;
use crate::sim::scene::{Scene, Shape};
use crate::sim::texture::{shade, Material, Pattern};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExportOptions {
    /// Texel spacing of the GLB's baked textures, in metres.
    pub texel: f64,
    /// Facets around a cylinder.
    pub cylinder_segments: usize,
    /// Cell size of the PLY's tessellation of patterned faces, in metres.
    pub ply_cell: f64,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions { texel: 0.02, cylinder_segments: 48, ply_cell: 0.05 }
    }
}

/// Writes `scene` to `path` as GLB or PLY, chosen by the extension, atomically.
pub fn export_scene(scene: &Scene, path: &Path, options: &ExportOptions) -> Result<()> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
    let bytes = match ext.as_str() {
        "glb" => glb_bytes(scene, options)?,
        "ply" => ply_bytes(scene, options)?,
        _ => bail!("{}: the scene can be written as .glb or .ply", path.display()),
    };
    let tmp = Temporary::new(path);
    std::fs::write(tmp.path(), &bytes).with_context(|| format!("writing {}", tmp.path().display()))?;
    tmp.commit()
}

/// How a patch's surface is parametrised over (s, t) ∈ [0, 1]², for baking textures.
#[derive(Debug, Clone, Copy)]
enum Param {
    /// corner + s·a + t·b, with a constant normal.
    Rect { corner: [f64; 3], a: [f64; 3], b: [f64; 3], normal: [f64; 3] },
    /// Angle 2πs around (cx, cz), height from y1 (t = 0) down to y0 (t = 1).
    Side { cx: f64, cz: f64, r: f64, y0: f64, y1: f64 },
}

impl Param {
    fn point_normal(&self, s: f64, t: f64) -> ([f64; 3], [f64; 3]) {
        match *self {
            Param::Rect { corner, a, b, normal } => (std::array::from_fn(|k| corner[k] + s * a[k] + t * b[k]), normal),
            Param::Side { cx, cz, r, y0, y1 } => {
                let th = std::f64::consts::TAU * s;
                let (c, sn) = (th.cos(), th.sin());
                ([cx + r * c, y1 - t * (y1 - y0), cz + r * sn], [c, 0.0, sn])
            }
        }
    }
}

/// One face of a solid with its geometry, parametrisation and material.
struct Patch {
    param: Param,
    material: Material,
    /// Size along s and t in metres (for texture and tessellation sizes).
    extent: [f64; 2],
    /// Disc caps are fans (centre, then the ring); everything else is a grid over (s, t).
    disc: Option<usize>,
}

struct Geometry {
    positions: Vec<[f64; 3]>,
    /// (s, t) of each vertex: its texture coordinate.
    st: Vec<[f64; 2]>,
    triangles: Vec<[u32; 3]>,
}

impl Patch {
    fn normal_at(&self, s: f64, t: f64) -> [f64; 3] {
        self.param.point_normal(s, t).1
    }

    /// Shaded colour the simulator renders at (s, t).
    fn colour(&self, scene: &Scene, s: f64, t: f64) -> [f64; 3] {
        let (p, n) = self.param.point_normal(s, t);
        shade(self.material.albedo(p, n), n, scene.light, scene.ambient)
    }

    /// A grid of ns × nt cells (or a fan of `ns` for a disc), wound counter-clockwise seen
    /// from the side the normal points to.
    fn geometry(&self, ns: usize, nt: usize) -> Geometry {
        let mut g = Geometry { positions: Vec::new(), st: Vec::new(), triangles: Vec::new() };
        if let Some(segments) = self.disc {
            g.positions.push(self.param.point_normal(0.5, 0.5).0);
            g.st.push([0.5, 0.5]);
            for k in 0..segments {
                let th = std::f64::consts::TAU * k as f64 / segments as f64;
                let (s, t) = (0.5 + 0.5 * th.cos(), 0.5 + 0.5 * th.sin());
                g.positions.push(self.param.point_normal(s, t).0);
                g.st.push([s, t]);
            }
            for k in 0..segments {
                g.triangles.push([0, 1 + k as u32, 1 + ((k + 1) % segments) as u32]);
            }
        } else {
            for j in 0..=nt {
                for i in 0..=ns {
                    let (s, t) = (i as f64 / ns as f64, j as f64 / nt as f64);
                    let mut p = self.param.point_normal(s, t).0;
                    if let (Param::Side { .. }, true) = (self.param, i == ns) {
                        // The seam closes exactly on the first column's positions.
                        p = self.param.point_normal(0.0, t).0;
                    }
                    g.positions.push(p);
                    g.st.push([s, t]);
                }
            }
            let v = |i: usize, j: usize| (j * (ns + 1) + i) as u32;
            for j in 0..nt {
                for i in 0..ns {
                    g.triangles.push([v(i, j), v(i + 1, j), v(i + 1, j + 1)]);
                    g.triangles.push([v(i, j), v(i + 1, j + 1), v(i, j + 1)]);
                }
            }
        }
        // Wind each triangle so its front faces along the surface normal.
        for tri in &mut g.triangles {
            let [a, b, c] = tri.map(|i| g.positions[i as usize]);
            let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
            let st = tri.map(|i| g.st[i as usize]);
            let want = self.normal_at((st[0][0] + st[1][0] + st[2][0]) / 3.0, (st[0][1] + st[1][1] + st[2][1]) / 3.0);
            if n[0] * want[0] + n[1] * want[1] + n[2] * want[2] < 0.0 {
                tri.swap(1, 2);
            }
        }
        g
    }
}

fn patches(scene: &Scene, options: &ExportOptions) -> Vec<Patch> {
    let mut out = Vec::new();
    for obj in &scene.objects {
        let material = obj.material;
        match obj.shape {
            Shape::Box { min, max } => {
                for k in 0..3 {
                    let (u, v) = ((k + 1) % 3, (k + 2) % 3);
                    for (side, sign) in [(min[k], -1.0), (max[k], 1.0)] {
                        let mut corner = min;
                        corner[k] = side;
                        let mut a = [0.0; 3];
                        a[u] = max[u] - min[u];
                        let mut b = [0.0; 3];
                        b[v] = max[v] - min[v];
                        let mut normal = [0.0; 3];
                        normal[k] = sign;
                        out.push(Patch {
                            param: Param::Rect { corner, a, b, normal },
                            material,
                            extent: [a[u], b[v]],
                            disc: None,
                        });
                    }
                }
            }
            Shape::Cylinder { x, z, radius, y0, y1 } => {
                let segments = options.cylinder_segments.max(3);
                out.push(Patch {
                    param: Param::Side { cx: x, cz: z, r: radius, y0, y1 },
                    material,
                    extent: [std::f64::consts::TAU * radius, y1 - y0],
                    disc: None,
                });
                for (y, ny) in [(y1, 1.0), (y0, -1.0)] {
                    out.push(Patch {
                        param: Param::Rect {
                            corner: [x - radius, y, z - radius],
                            a: [2.0 * radius, 0.0, 0.0],
                            b: [0.0, 0.0, 2.0 * radius],
                            normal: [0.0, ny, 0.0],
                        },
                        material,
                        extent: [2.0 * radius, 2.0 * radius],
                        disc: Some(segments),
                    });
                }
            }
        }
    }
    out
}

fn is_flat(m: &Material) -> bool {
    m.pattern == Pattern::Flat || m.primary == m.secondary
}

const MAX_TEXTURE: usize = 4096;

fn to_u8(c: f64) -> u8 {
    (c.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// What one GLB primitive is made of.
struct Primitive {
    geometry: Geometry,
    colour: [f64; 3],
    /// (width, height, RGB texels, repeats across s).
    texture: Option<(usize, usize, Vec<u8>, bool)>,
}

/// The scene as a GLB file's bytes.
pub fn glb_bytes(scene: &Scene, options: &ExportOptions) -> Result<Vec<u8>> {
    if !(options.texel > 0.0) {
        bail!("export: texel must be a positive number of metres, not {}", options.texel);
    }
    let segments = options.cylinder_segments.max(3);
    let patches = patches(scene, options);
    let prims: Vec<Primitive> = patches
        .par_iter()
        .map(|p| {
            let side = matches!(p.param, Param::Side { .. });
            let geometry = if side { p.geometry(segments, 1) } else { p.geometry(1, 1) };
            if !side && is_flat(&p.material) {
                return Primitive { geometry, colour: p.colour(scene, 0.5, 0.5), texture: None };
            }
            let cells = |len: f64| ((len / options.texel).ceil() as usize).clamp(1, MAX_TEXTURE);
            let (w, h) = if side && is_flat(&p.material) {
                (segments * 4, 1)
            } else if side {
                (cells(p.extent[0]).max(segments * 4), cells(p.extent[1]))
            } else {
                (cells(p.extent[0]), cells(p.extent[1]))
            };
            let mut rgb = vec![0u8; w * h * 3];
            for j in 0..h {
                for i in 0..w {
                    let c = p.colour(scene, (i as f64 + 0.5) / w as f64, (j as f64 + 0.5) / h as f64);
                    for k in 0..3 {
                        rgb[(j * w + i) * 3 + k] = to_u8(c[k]);
                    }
                }
            }
            Primitive { geometry, colour: [1.0; 3], texture: Some((w, h, rgb, side)) }
        })
        .collect();
    let pngs: Vec<Option<Vec<u8>>> = prims
        .par_iter()
        .map(|p| p.texture.as_ref().map(|(w, h, rgb, _)| super::image::encode_png_rgb(rgb, *w, *h)).transpose())
        .collect::<Result<_>>()?;

    let mut bin: Vec<u8> = Vec::new();
    let mut views = Vec::new();
    let mut accessors = Vec::new();
    let mut materials = Vec::new();
    let mut textures = Vec::new();
    let mut images = Vec::new();
    let mut primitives = Vec::new();
    let mut view = |bin: &mut Vec<u8>, bytes: &[u8], target: Option<u32>| -> usize {
        while bin.len() % 4 != 0 {
            bin.push(0);
        }
        let mut v = json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": bytes.len()});
        if let Some(t) = target {
            v["target"] = json!(t);
        }
        bin.extend_from_slice(bytes);
        views.push(v);
        views.len() - 1
    };
    const ARRAY_BUFFER: u32 = 34962;
    const ELEMENT_ARRAY_BUFFER: u32 = 34963;
    const FLOAT: u32 = 5126;
    const UNSIGNED_INT: u32 = 5125;
    for (p, png) in prims.iter().zip(&pngs) {
        let g = &p.geometry;
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        let mut pos = Vec::with_capacity(g.positions.len() * 12);
        for q in &g.positions {
            for k in 0..3 {
                let v = q[k] as f32;
                lo[k] = lo[k].min(v);
                hi[k] = hi[k].max(v);
                pos.extend_from_slice(&v.to_le_bytes());
            }
        }
        let pv = view(&mut bin, &pos, Some(ARRAY_BUFFER));
        accessors.push(json!({"bufferView": pv, "componentType": FLOAT, "count": g.positions.len(), "type": "VEC3", "min": lo, "max": hi}));
        let pos_acc = accessors.len() - 1;
        let idx: Vec<u8> = g.triangles.iter().flatten().flat_map(|i| i.to_le_bytes()).collect();
        let iv = view(&mut bin, &idx, Some(ELEMENT_ARRAY_BUFFER));
        accessors.push(
            json!({"bufferView": iv, "componentType": UNSIGNED_INT, "count": g.triangles.len() * 3, "type": "SCALAR"}),
        );
        let idx_acc = accessors.len() - 1;
        let mut attributes = json!({"POSITION": pos_acc});
        let mut pbr = json!({"baseColorFactor": [p.colour[0], p.colour[1], p.colour[2], 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0});
        if let (Some((_, _, _, repeat)), Some(png)) = (&p.texture, png) {
            let uv: Vec<u8> =
                g.st.iter().flat_map(|st| [st[0] as f32, st[1] as f32]).flat_map(|v| v.to_le_bytes()).collect();
            let uvv = view(&mut bin, &uv, Some(ARRAY_BUFFER));
            accessors.push(json!({"bufferView": uvv, "componentType": FLOAT, "count": g.st.len(), "type": "VEC2"}));
            attributes["TEXCOORD_0"] = json!(accessors.len() - 1);
            let imv = view(&mut bin, png, None);
            images.push(json!({"bufferView": imv, "mimeType": "image/png"}));
            // Sampler 0 clamps both ways; sampler 1 repeats around a cylinder.
            let sampler = if *repeat { 1 } else { 0 };
            textures.push(json!({"source": images.len() - 1, "sampler": sampler}));
            pbr["baseColorTexture"] = json!({"index": textures.len() - 1});
        }
        materials.push(json!({"pbrMetallicRoughness": pbr, "extensions": {"KHR_materials_unlit": {}}}));
        primitives
            .push(json!({"attributes": attributes, "indices": idx_acc, "material": materials.len() - 1, "mode": 4}));
    }
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    const LINEAR: u32 = 9729;
    const CLAMP_TO_EDGE: u32 = 33071;
    const REPEAT: u32 = 10497;
    let mut doc = json!({
        "asset": {"version": "2.0", "generator": "unitedvln export-scene"},
        "extensionsUsed": ["KHR_materials_unlit"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": primitives}],
        "materials": materials,
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": bin.len()}],
    });
    if !textures.is_empty() {
        doc["textures"] = json!(textures);
        doc["images"] = json!(images);
        doc["samplers"] = json!([
            {"magFilter": LINEAR, "minFilter": LINEAR, "wrapS": CLAMP_TO_EDGE, "wrapT": CLAMP_TO_EDGE},
            {"magFilter": LINEAR, "minFilter": LINEAR, "wrapS": REPEAT, "wrapT": CLAMP_TO_EDGE},
        ]);
    }
    let mut text = serde_json::to_vec(&doc)?;
    while text.len() % 4 != 0 {
        text.push(b' ');
    }
    Ok(glb_container(&text, &bin))
}

/// A GLB file from its JSON (padded with spaces) and binary chunk (padded with zeros).
pub fn glb_container(json: &[u8], bin: &[u8]) -> Vec<u8> {
    let pad = |n: usize| n.div_ceil(4) * 4;
    let (jl, bl) = (pad(json.len()), pad(bin.len()));
    let total = 12 + 8 + jl + if bin.is_empty() { 0 } else { 8 + bl };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(jl as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(json);
    out.resize(20 + jl, b' ');
    if !bin.is_empty() {
        out.extend_from_slice(&(bl as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(bin);
        out.resize(total, 0);
    }
    out
}

/// The scene as a binary little-endian PLY with vertex and face colours.
pub fn ply_bytes(scene: &Scene, options: &ExportOptions) -> Result<Vec<u8>> {
    if !(options.ply_cell > 0.0) {
        bail!("export: ply_cell must be a positive number of metres, not {}", options.ply_cell);
    }
    let segments = options.cylinder_segments.max(3);
    let patches = patches(scene, options);
    // Per patch: vertices with colours, triangles with colours.
    type Part = (Vec<([f64; 3], [u8; 3])>, Vec<([u32; 3], [u8; 3])>);
    let parts: Vec<Part> = patches
        .par_iter()
        .map(|p| {
            let side = matches!(p.param, Param::Side { .. });
            let flat = is_flat(&p.material);
            let cells = |len: f64| ((len / options.ply_cell).ceil() as usize).max(1);
            let (ns, nt) = match (side, flat) {
                (true, true) => (segments, 1),
                (true, false) => (segments * cells(p.extent[0]).div_ceil(segments), cells(p.extent[1])),
                (false, true) => (1, 1),
                (false, false) => (cells(p.extent[0]), cells(p.extent[1])),
            };
            let g = p.geometry(ns, nt);
            let rgb = |c: [f64; 3]| c.map(to_u8);
            let verts = g.positions.iter().zip(&g.st).map(|(q, st)| (*q, rgb(p.colour(scene, st[0], st[1])))).collect();
            let faces = g
                .triangles
                .iter()
                .map(|t| {
                    let st = t.map(|i| g.st[i as usize]);
                    let (s, tt) = ((st[0][0] + st[1][0] + st[2][0]) / 3.0, (st[0][1] + st[1][1] + st[2][1]) / 3.0);
                    (*t, rgb(p.colour(scene, s, tt)))
                })
                .collect();
            (verts, faces)
        })
        .collect();
    let nv: usize = parts.iter().map(|p| p.0.len()).sum();
    let nf: usize = parts.iter().map(|p| p.1.len()).sum();
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\ncomment unitedvln export-scene: Lambert shading baked into the colours\n\
         element vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n\
         element face {nf}\nproperty list uchar int vertex_indices\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    .into_bytes();
    out.reserve(nv * 15 + nf * 16);
    for (verts, _) in &parts {
        for (q, c) in verts {
            for v in q {
                out.extend_from_slice(&(*v as f32).to_le_bytes());
            }
            out.extend_from_slice(c);
        }
    }
    let mut base = 0u32;
    for (verts, faces) in &parts {
        for (t, c) in faces {
            out.push(3);
            for i in t {
                out.extend_from_slice(&((base + i) as i32).to_le_bytes());
            }
            out.extend_from_slice(c);
        }
        base += verts.len() as u32;
    }
    Ok(out)
}
