//! PLY (ASCII, binary little- and big-endian) through `ply-rs-bw`: vertex positions, vertex
//! colours (`red green blue`, as uchar, ushort or float), face index lists (`vertex_indices`
//! or `vertex_index`, fan-triangulated) and face colours. ScanNet's `*_vh_clean_2.ply`
//! (x y z red green blue alpha, uchar-counted int lists) is this layout.
//!
//! When a file has both, vertex colours are used (they interpolate across each face) and face
//! colours ignored: writers that store both (our exports, MeshLab) store the same colours.

use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{Property, PropertyAccess, PropertyAccessResult};

use super::{MeshData, MeshMaterial, MeshOptions};

#[derive(Default)]
struct Vertex {
    p: [f64; 3],
    c: [f32; 3],
}

#[derive(Default)]
struct Face {
    indices: Vec<i64>,
    c: [f32; 3],
}

/// Elements other than vertices and faces (edges, materials) are read past and dropped.
struct Skip;

fn scalar(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v as f64,
        Property::UChar(v) => v as f64,
        Property::Short(v) => v as f64,
        Property::UShort(v) => v as f64,
        Property::Int(v) => v as f64,
        Property::UInt(v) => v as f64,
        Property::Float(v) => v as f64,
        Property::Double(v) => v,
        _ => return None,
    })
}

/// A colour channel in [0, 1]: integers are scaled by their type's maximum, floats taken as is.
fn channel(p: &Property) -> Option<f32> {
    Some(match *p {
        Property::UChar(v) => v as f32 / 255.0,
        Property::Char(v) => v.max(0) as f32 / 127.0,
        Property::UShort(v) => v as f32 / 65535.0,
        Property::Short(v) => v.max(0) as f32 / 32767.0,
        Property::Float(v) => v,
        Property::Double(v) => v as f32,
        _ => return None,
    })
}

fn colour_slot(key: &str) -> Option<usize> {
    match key {
        "red" | "r" | "diffuse_red" => Some(0),
        "green" | "g" | "diffuse_green" => Some(1),
        "blue" | "b" | "diffuse_blue" => Some(2),
        _ => None,
    }
}

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex::default()
    }
    fn set_property(&mut self, key: &str, property: Property) -> PropertyAccessResult {
        let slot = match key {
            "x" => Some(0),
            "y" => Some(1),
            "z" => Some(2),
            _ => None,
        };
        if let Some(a) = slot {
            return store(&mut self.p[a], scalar(&property));
        }
        if let Some(c) = colour_slot(key) {
            return store(&mut self.c[c], channel(&property));
        }
        PropertyAccessResult::Ignored
    }
}

/// Stores a property's value, or says its type is not one the reader takes.
fn store<T>(slot: &mut T, value: Option<T>) -> PropertyAccessResult {
    match value {
        Some(v) => {
            *slot = v;
            PropertyAccessResult::Set
        }
        None => PropertyAccessResult::UnsupportedType,
    }
}

impl PropertyAccess for Face {
    fn new() -> Self {
        Face::default()
    }
    fn set_property(&mut self, key: &str, property: Property) -> PropertyAccessResult {
        if key == "vertex_indices" || key == "vertex_index" {
            let list: Option<Vec<i64>> = match property {
                Property::ListChar(v) => Some(v.into_iter().map(i64::from).collect()),
                Property::ListUChar(v) => Some(v.into_iter().map(i64::from).collect()),
                Property::ListShort(v) => Some(v.into_iter().map(i64::from).collect()),
                Property::ListUShort(v) => Some(v.into_iter().map(i64::from).collect()),
                Property::ListInt(v) => Some(v.into_iter().map(i64::from).collect()),
                Property::ListUInt(v) => Some(v.into_iter().map(i64::from).collect()),
                _ => None,
            };
            return store(&mut self.indices, list);
        }
        if let Some(c) = colour_slot(key) {
            return store(&mut self.c[c], channel(&property));
        }
        PropertyAccessResult::Ignored
    }
}

impl PropertyAccess for Skip {
    fn new() -> Self {
        Skip
    }
}

pub fn load(path: &Path, options: &MeshOptions) -> Result<MeshData> {
    let file = std::fs::File::open(path).context("cannot open the file")?;
    let mut reader = Reader::new(std::io::BufReader::new(file));
    let vertex_parser = Parser::<Vertex>::new();
    let face_parser = Parser::<Face>::new();
    let header = vertex_parser.read_header(&mut reader).map_err(|e| anyhow!("not a readable PLY header: {e}"))?;
    let has = |element: &str, keys: &[&str]| {
        header.elements.get(element).is_some_and(|e| keys.iter().all(|k| e.properties.contains_key(*k)))
    };
    let vertex_colours = has("vertex", &["red", "green", "blue"])
        || has("vertex", &["r", "g", "b"])
        || has("vertex", &["diffuse_red", "diffuse_green", "diffuse_blue"]);
    let face_colours = !vertex_colours
        && (has("face", &["red", "green", "blue"])
            || has("face", &["r", "g", "b"])
            || has("face", &["diffuse_red", "diffuse_green", "diffuse_blue"]));
    if !has("vertex", &["x", "y", "z"]) {
        bail!("no vertex element with x, y and z");
    }
    let mut vertices: Vec<Vertex> = Vec::new();
    let mut faces: Vec<Face> = Vec::new();
    for (name, element) in &header.elements {
        let cut = |e: ply_rs_bw::parser::ParseError| {
            anyhow!("the {} {name} elements are cut short or malformed: {e}", element.count)
        };
        match name.as_str() {
            "vertex" => {
                vertices = vertex_parser.read_payload_for_element(&mut reader, element, &header).map_err(cut)?
            }
            "face" => faces = face_parser.read_payload_for_element(&mut reader, element, &header).map_err(cut)?,
            _ => {
                Parser::<Skip>::new().read_payload_for_element(&mut reader, element, &header).map_err(cut)?;
            }
        }
    }
    let n = vertices.len();
    let mut out = MeshData {
        positions: vertices.iter().map(|v| options.up_axis.to_world(v.p)).collect(),
        materials: vec![MeshMaterial::default()],
        ..MeshData::default()
    };
    if vertex_colours {
        out.vertex_colours = Some(vertices.iter().map(|v| v.c).collect());
    }
    let mut face_rgb = Vec::new();
    for (k, f) in faces.iter().enumerate() {
        if let Some(&i) = f.indices.iter().find(|&&i| i < 0 || i as usize >= n) {
            bail!("face {k} uses vertex {i}, but the file has only {n} vertices (0 to {})", n.saturating_sub(1));
        }
        // Fan triangulation: exact for the triangles and convex polygons PLY writers emit.
        for j in 1..f.indices.len().saturating_sub(1) {
            out.triangles.push([f.indices[0] as u32, f.indices[j] as u32, f.indices[j + 1] as u32]);
            face_rgb.push(f.c);
        }
    }
    if out.triangles.is_empty() {
        bail!("no faces: a point cloud cannot be rendered as a mesh");
    }
    out.triangle_materials = vec![0; out.triangles.len()];
    if face_colours {
        out.face_colours = Some(face_rgb);
    }
    Ok(out)
}
