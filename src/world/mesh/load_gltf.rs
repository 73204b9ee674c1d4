//! glTF 2.0 (`.glb`, `.gltf`): every triangle primitive of the default scene under its node
//! transforms (matrices or TRS, composed down the hierarchy), with baseColorFactor,
//! base-colour textures (PNG, JPEG) and their sampler wrap modes, COLOR_0 and the texture
//! coordinate set the base-colour texture names. Buffers come from the GLB binary chunk,
//! data URIs or files beside the asset. KHR_texture_transform is not applied.
//!
//! Read by hand from serde_json values rather than through the `gltf` crate: that crate turns
//! on serde_json's `raw_value` feature, which rebuilds every crate here that depends on
//! serde_json (polars, candle, tokenizers: most of the workspace's build), and a renderer
//! needs only accessors, nodes and base-colour materials of the format.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use serde_json::Value;

use super::{image, MeshData, MeshMaterial, MeshOptions, VertexAttributes, Wrap};

/// Extensions a file may require that change nothing here (unlit is how we render anyway;
/// quantized attributes are read like any other accessor).
const HARMLESS_EXTENSIONS: &[&str] = &["KHR_materials_unlit", "KHR_mesh_quantization"];

struct Gltf<'a> {
    json: &'a Value,
    buffers: Vec<Vec<u8>>,
}

fn list<'a>(v: &'a Value, key: &str) -> &'a [Value] {
    v.get(key).and_then(Value::as_array).map(Vec::as_slice).unwrap_or(&[])
}

fn index(v: &Value, key: &str) -> Result<Option<usize>> {
    match v.get(key) {
        None => Ok(None),
        Some(x) => x.as_u64().map(|i| Some(i as usize)).ok_or_else(|| anyhow!("{key} is not an index: {x}")),
    }
}

fn floats<const N: usize>(v: &Value, key: &str, default: [f64; N]) -> Result<[f64; N]> {
    let Some(x) = v.get(key) else { return Ok(default) };
    let a = x.as_array().filter(|a| a.len() == N).ok_or_else(|| anyhow!("{key} is not {N} numbers: {x}"))?;
    let mut out = [0.0; N];
    for (o, e) in out.iter_mut().zip(a) {
        *o = e.as_f64().ok_or_else(|| anyhow!("{key} is not {N} numbers: {x}"))?;
    }
    Ok(out)
}

impl Gltf<'_> {
    fn item(&self, key: &str, i: usize) -> Result<&Value> {
        list(self.json, key).get(i).ok_or_else(|| anyhow!("{key}[{i}] does not exist"))
    }

    /// An accessor's components, row by row (count × components), as numbers: floats as
    /// stored, normalized integers scaled to [0, 1] or [−1, 1], other integers exact.
    fn accessor(&self, i: usize) -> Result<(Vec<f64>, usize)> {
        let what = format!("accessor {i}");
        let acc = self.item("accessors", i)?;
        if acc.get("sparse").is_some() {
            bail!("{what}: sparse accessors are not read");
        }
        let count = index(acc, "count")?.ok_or_else(|| anyhow!("{what} has no count"))?;
        let comps = match acc.get("type").and_then(Value::as_str) {
            Some("SCALAR") => 1,
            Some("VEC2") => 2,
            Some("VEC3") => 3,
            Some("VEC4") => 4,
            Some("MAT2") => 4,
            Some("MAT3") => 9,
            Some("MAT4") => 16,
            other => bail!("{what}: unknown type {}", other.unwrap_or("(none)")),
        };
        let ty = index(acc, "componentType")?.ok_or_else(|| anyhow!("{what} has no componentType"))?;
        let size = match ty {
            5120 | 5121 => 1,
            5122 | 5123 => 2,
            5125 | 5126 => 4,
            _ => bail!("{what}: unknown componentType {ty}"),
        };
        let normalized = acc.get("normalized").and_then(Value::as_bool).unwrap_or(false);
        let Some(view_index) = index(acc, "bufferView")? else {
            // No buffer view: all zeros (the spec's initial value for sparse data).
            return Ok((vec![0.0; count * comps], comps));
        };
        let view = self.item("bufferViews", view_index)?;
        let buffer = index(view, "buffer")?.ok_or_else(|| anyhow!("bufferViews[{view_index}] has no buffer"))?;
        let data = self.buffers.get(buffer).ok_or_else(|| anyhow!("buffers[{buffer}] does not exist"))?;
        let view_offset = index(view, "byteOffset")?.unwrap_or(0);
        let view_length = index(view, "byteLength")?.unwrap_or(0);
        let element = size * comps;
        let stride = index(view, "byteStride")?.unwrap_or(element).max(element);
        let offset = index(acc, "byteOffset")?.unwrap_or(0);
        let need = if count == 0 { 0 } else { stride * (count - 1) + element };
        if offset + need > view_length || view_offset + view_length > data.len() {
            bail!("{what} runs past its buffer (the file is cut short or its offsets are wrong)");
        }
        let bytes = &data[view_offset + offset..view_offset + offset + need];
        let mut out = Vec::with_capacity(count * comps);
        for k in 0..count {
            let row = &bytes[k * stride..k * stride + element];
            for c in 0..comps {
                let b = &row[c * size..(c + 1) * size];
                let v = match ty {
                    5126 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    5125 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    5121 if normalized => b[0] as f64 / 255.0,
                    5121 => b[0] as f64,
                    5123 if normalized => u16::from_le_bytes([b[0], b[1]]) as f64 / 65535.0,
                    5123 => u16::from_le_bytes([b[0], b[1]]) as f64,
                    5120 if normalized => (b[0] as i8 as f64 / 127.0).max(-1.0),
                    5120 => b[0] as i8 as f64,
                    5122 if normalized => (i16::from_le_bytes([b[0], b[1]]) as f64 / 32767.0).max(-1.0),
                    _ => i16::from_le_bytes([b[0], b[1]]) as f64,
                };
                out.push(v);
            }
        }
        Ok((out, comps))
    }

    /// The bytes of an image: from its buffer view or its URI.
    fn image_bytes(&self, i: usize, dir: &Path) -> Result<Vec<u8>> {
        let img = self.item("images", i)?;
        if let Some(uri) = img.get("uri").and_then(Value::as_str) {
            return read_uri(dir, uri);
        }
        let v = index(img, "bufferView")?.ok_or_else(|| anyhow!("image {i} has neither a uri nor a bufferView"))?;
        let view = self.item("bufferViews", v)?;
        let buffer = index(view, "buffer")?.unwrap_or(0);
        let data = self.buffers.get(buffer).ok_or_else(|| anyhow!("buffers[{buffer}] does not exist"))?;
        let (o, n) = (index(view, "byteOffset")?.unwrap_or(0), index(view, "byteLength")?.unwrap_or(0));
        data.get(o..o + n).map(<[u8]>::to_vec).ok_or_else(|| anyhow!("image {i}: its buffer view runs past its buffer"))
    }
}

fn wrap(sampler: Option<&Value>, key: &str) -> Result<Wrap> {
    Ok(match sampler.map(|s| index(s, key)).transpose()?.flatten() {
        None | Some(10497) => Wrap::Repeat,
        Some(33071) => Wrap::ClampToEdge,
        Some(33648) => Wrap::MirroredRepeat,
        Some(other) => bail!("sampler {key} {other} is not a glTF wrap mode"),
    })
}

/// A node's local transform, column-major: its matrix, or translation · rotation · scale.
fn local_transform(node: &Value) -> Result<[[f64; 4]; 4]> {
    if node.get("matrix").is_some() {
        let m: [f64; 16] = floats(node, "matrix", [0.0; 16])?;
        return Ok(std::array::from_fn(|c| std::array::from_fn(|r| m[c * 4 + r])));
    }
    let t = floats(node, "translation", [0.0; 3])?;
    let [x, y, z, w] = floats(node, "rotation", [0.0, 0.0, 0.0, 1.0])?;
    let s = floats(node, "scale", [1.0; 3])?;
    let r = [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ];
    let mut m = IDENTITY;
    for c in 0..3 {
        for row in 0..3 {
            m[c][row] = r[row][c] * s[c];
        }
    }
    m[3][..3].copy_from_slice(&t);
    Ok(m)
}

pub fn load(path: &Path, options: &MeshOptions) -> Result<MeshData> {
    let bytes = std::fs::read(path).context("cannot read the file")?;
    let (json_bytes, blob) = if bytes.starts_with(b"glTF") {
        let length = check_glb(&bytes)?;
        let chunk = |at: usize| {
            let len = u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]) as usize;
            (&bytes[at + 4..at + 8], &bytes[at + 8..at + 8 + len])
        };
        let (ty, json) = chunk(12);
        if ty != b"JSON" {
            bail!("the first GLB chunk is not JSON");
        }
        let next = 20 + json.len();
        let blob = (next + 8 <= length).then(|| chunk(next)).filter(|(t, _)| *t == b"BIN\0").map(|(_, b)| b.to_vec());
        (json, blob)
    } else {
        (bytes.as_slice(), None)
    };
    let json: Value = serde_json::from_slice(json_bytes).map_err(|e| anyhow!("not glTF 2.0 JSON: {e}"))?;
    let version = json.get("asset").and_then(|a| a.get("version")).and_then(Value::as_str).unwrap_or("");
    if !version.starts_with('2') {
        bail!("glTF version '{version}': only glTF 2.0 is read");
    }
    for ext in list(&json, "extensionsRequired").iter().filter_map(Value::as_str) {
        if !HARMLESS_EXTENSIONS.contains(&ext) {
            bail!("the file requires extension {ext}, which this reader does not support");
        }
    }
    let dir = path.parent().unwrap_or(Path::new("."));

    let mut buffers: Vec<Vec<u8>> = Vec::new();
    for (i, b) in list(&json, "buffers").iter().enumerate() {
        let length = index(b, "byteLength")?.unwrap_or(0);
        let data = match b.get("uri").and_then(Value::as_str) {
            Some(uri) => read_uri(dir, uri).with_context(|| format!("buffer {i}"))?,
            None => blob.clone().ok_or_else(|| anyhow!("buffer {i} is the GLB binary chunk, but the file has none"))?,
        };
        if data.len() < length {
            bail!("buffer {i} has {} bytes, but the file says {length} (truncated?)", data.len());
        }
        buffers.push(data);
    }
    let doc = Gltf { json: &json, buffers };

    let mut out = MeshData::default();
    // glTF texture index → index into out.textures (each decoded once).
    let mut textures: HashMap<usize, usize> = HashMap::new();
    // Per glTF material: which texture-coordinate set its base-colour texture reads.
    let mut tex_coord_set: Vec<u32> = Vec::new();
    for (mi, m) in list(&json, "materials").iter().enumerate() {
        let none = Value::Null;
        let pbr = m.get("pbrMetallicRoughness").unwrap_or(&none);
        let base_colour = floats(pbr, "baseColorFactor", [1.0; 4]).with_context(|| format!("material {mi}"))?;
        let mut mat = MeshMaterial { base_colour, texture: None };
        let mut set = 0;
        if let Some(info) = pbr.get("baseColorTexture") {
            let t = index(info, "index")?.ok_or_else(|| anyhow!("material {mi}: baseColorTexture without an index"))?;
            set = index(info, "texCoord")?.unwrap_or(0) as u32;
            let slot = match textures.get(&t) {
                Some(&s) => s,
                None => {
                    let tex = doc.item("textures", t)?;
                    let what = format!("texture {t}");
                    let source = index(tex, "source")?.ok_or_else(|| {
                        anyhow!("{what} has no PNG or JPEG source (KHR_texture_basisu and other image extensions are not read)")
                    })?;
                    let sampler = index(tex, "sampler")?.map(|s| doc.item("samplers", s)).transpose()?;
                    let (ws, wt) = (wrap(sampler, "wrapS")?, wrap(sampler, "wrapT")?);
                    let encoded = doc.image_bytes(source, dir).with_context(|| what.clone())?;
                    let what = format!("{what} (image {source})");
                    out.textures.push(image::decode(&encoded, &what, ws, wt)?);
                    textures.insert(t, out.textures.len() - 1);
                    out.textures.len() - 1
                }
            };
            mat.texture = Some(slot);
        }
        out.materials.push(mat);
        tex_coord_set.push(set);
    }
    let default_material = out.materials.len();
    let mut uses_default = false;
    let mut vertex = VertexAttributes::default();

    // (mesh index, world transform) of every mesh instance.
    let mut instances: Vec<(usize, [[f64; 4]; 4])> = Vec::new();
    let scene = match index(&json, "scene")? {
        Some(s) => Some(doc.item("scenes", s)?),
        None => list(&json, "scenes").first(),
    };
    match scene {
        Some(scene) => {
            let mut stack: Vec<(usize, [[f64; 4]; 4], usize)> = Vec::new();
            for n in list(scene, "nodes") {
                let n = n.as_u64().ok_or_else(|| anyhow!("a scene's nodes are not indices"))? as usize;
                stack.push((n, IDENTITY, 0));
            }
            while let Some((n, parent, depth)) = stack.pop() {
                if depth > 1000 {
                    bail!("the node hierarchy does not end (node {n} is its own ancestor)");
                }
                let node = doc.item("nodes", n)?;
                let world = mul(&parent, &local_transform(node).with_context(|| format!("node {n}"))?);
                if let Some(m) = index(node, "mesh")? {
                    instances.push((m, world));
                }
                for c in list(node, "children") {
                    let c = c.as_u64().ok_or_else(|| anyhow!("node {n}: children are not indices"))? as usize;
                    stack.push((c, world, depth + 1));
                }
            }
        }
        // No scene: every mesh once, untransformed.
        None => instances.extend((0..list(&json, "meshes").len()).map(|m| (m, IDENTITY))),
    }

    for (mesh_index, m) in instances {
        let mesh = doc.item("meshes", mesh_index)?;
        // A mirroring transform turns counter-clockwise triangles clockwise.
        let flip = det3(&m) < 0.0;
        for (pi, prim) in list(mesh, "primitives").iter().enumerate() {
            let what = format!("mesh {mesh_index} primitive {pi}");
            let mode = index(prim, "mode")?.unwrap_or(4);
            let mode_name = ["POINTS", "LINES", "LINE_LOOP", "LINE_STRIP"].get(mode).copied();
            if let Some(name) = mode_name {
                bail!("{what} has mode {name}: only triangle primitives (TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN) can be rendered");
            }
            if mode > 6 {
                bail!("{what} has mode {mode}, which glTF does not define");
            }
            let none = Value::Null;
            let attributes = prim.get("attributes").unwrap_or(&none);
            let pos = index(attributes, "POSITION")?.ok_or_else(|| anyhow!("{what} has no POSITION attribute"))?;
            let (positions, comps) = doc.accessor(pos).with_context(|| format!("{what} POSITION"))?;
            if comps != 3 {
                bail!("{what}: POSITION is not VEC3");
            }
            let n = positions.len() / 3;
            let base = out.positions.len();
            for p in positions.chunks_exact(3) {
                out.positions.push(options.up_axis.to_world(transform(&m, p)));
            }
            let (material, set) = match index(prim, "material")? {
                Some(i) if i < default_material => (i, tex_coord_set[i]),
                Some(i) => bail!("{what} uses material {i}, but there are {default_material}"),
                None => {
                    uses_default = true;
                    (default_material, 0)
                }
            };
            // Pad the per-vertex arrays of earlier primitives that had none.
            vertex.pad(base);
            if let Some(a) = index(attributes, &format!("TEXCOORD_{set}"))? {
                let (t, c) = doc.accessor(a).with_context(|| format!("{what} TEXCOORD_{set}"))?;
                if c != 2 || t.len() != 2 * n {
                    bail!("{what}: TEXCOORD_{set} is not one VEC2 per vertex");
                }
                vertex.extend_uvs(t.chunks_exact(2).map(|v| [v[0] as f32, v[1] as f32]));
            }
            if let Some(a) = index(attributes, "COLOR_0")? {
                let (v, c) = doc.accessor(a).with_context(|| format!("{what} COLOR_0"))?;
                if !(c == 3 || c == 4) || v.len() != c * n {
                    bail!("{what}: COLOR_0 is not one VEC3 or VEC4 per vertex");
                }
                vertex.extend_colours(v.chunks_exact(c).map(|v| [v[0] as f32, v[1] as f32, v[2] as f32]));
            }
            let indices: Vec<u32> = match index(prim, "indices")? {
                Some(a) => {
                    let (v, c) = doc.accessor(a).with_context(|| format!("{what} indices"))?;
                    if c != 1 {
                        bail!("{what}: indices are not SCALAR");
                    }
                    v.into_iter().map(|i| i as u32).collect()
                }
                None => (0..n as u32).collect(),
            };
            if let Some(&i) = indices.iter().find(|&&i| i as usize >= n) {
                bail!("{what}: index {i} is past its {n} vertices");
            }
            let mut push = |a: u32, b: u32, c: u32| {
                let (b, c) = if flip { (c, b) } else { (b, c) };
                out.triangles.push([base as u32 + a, base as u32 + b, base as u32 + c]);
                out.triangle_materials.push(material as u32);
            };
            match mode {
                5 => {
                    for k in 0..indices.len().saturating_sub(2) {
                        let (a, b, c) = (indices[k], indices[k + 1], indices[k + 2]);
                        if k % 2 == 0 {
                            push(a, b, c)
                        } else {
                            push(b, a, c)
                        }
                    }
                }
                6 => {
                    for k in 1..indices.len().saturating_sub(1) {
                        push(indices[0], indices[k], indices[k + 1]);
                    }
                }
                _ => {
                    if indices.len() % 3 != 0 {
                        bail!("{what}: {} indices is not a whole number of triangles", indices.len());
                    }
                    for t in indices.chunks_exact(3) {
                        push(t[0], t[1], t[2]);
                    }
                }
            }
        }
    }
    vertex.finish(out, uses_default, "no triangles in the scene")
}

/// The GLB header and chunk lengths against the file's size, so a cut-off download says so.
fn check_glb(bytes: &[u8]) -> Result<usize> {
    let word = |at: usize| u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]) as usize;
    if bytes.len() < 12 {
        bail!("truncated GLB: {} bytes, shorter than the 12-byte header", bytes.len());
    }
    let version = word(4);
    if version != 2 {
        bail!("GLB version {version}: only glTF 2.0 is read");
    }
    let length = word(8);
    if bytes.len() < length {
        bail!("truncated GLB: the header says {length} bytes, the file has {}", bytes.len());
    }
    if length < 20 {
        bail!("truncated GLB: {length} bytes leave no room for the JSON chunk");
    }
    let mut at = 12;
    while at < length {
        if at + 8 > length {
            bail!("truncated GLB: a chunk header at byte {at} runs past the end ({length} bytes)");
        }
        let chunk = word(at);
        if at + 8 + chunk > length {
            bail!("truncated GLB: the chunk at byte {at} says {chunk} bytes, past the end ({length} bytes)");
        }
        at += 8 + chunk;
    }
    Ok(length)
}

/// A data URI's bytes, or a file's relative to the asset's folder.
fn read_uri(dir: &Path, uri: &str) -> Result<Vec<u8>> {
    use base64::Engine;
    if let Some(rest) = uri.strip_prefix("data:") {
        let (head, payload) = rest.split_once(',').ok_or_else(|| anyhow!("a data URI without a comma"))?;
        if !head.ends_with(";base64") {
            bail!("a data URI that is not base64 ({head})");
        }
        return base64::engine::general_purpose::STANDARD
            .decode(payload.trim())
            .map_err(|e| anyhow!("a data URI that is not valid base64: {e}"));
    }
    if uri.contains("://") {
        bail!("{uri}: only files beside the asset and data URIs are read");
    }
    let file = dir.join(percent_decode(uri));
    std::fs::read(&file).with_context(|| format!("cannot read {}", file.display()))
}

fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let hex = |c: u8| (c as char).to_digit(16).map(|v| v as u8);
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            if let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2])) {
                out.push(h * 16 + l);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

const IDENTITY: [[f64; 4]; 4] =
    [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];

/// Column-major product a·b (glTF stores matrices by column).
fn mul(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (c, col) in out.iter_mut().enumerate() {
        for (r, v) in col.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[k][r] * b[c][k]).sum();
        }
    }
    out
}

fn transform(m: &[[f64; 4]; 4], p: &[f64]) -> [f64; 3] {
    let (x, y, z) = (p[0], p[1], p[2]);
    let mut out = [0.0; 3];
    for (r, o) in out.iter_mut().enumerate() {
        *o = m[0][r] * x + m[1][r] * y + m[2][r] * z + m[3][r];
    }
    out
}

fn det3(m: &[[f64; 4]; 4]) -> f64 {
    let e = |r: usize, c: usize| m[c][r];
    e(0, 0) * (e(1, 1) * e(2, 2) - e(1, 2) * e(2, 1)) - e(0, 1) * (e(1, 0) * e(2, 2) - e(1, 2) * e(2, 0))
        + e(0, 2) * (e(1, 0) * e(2, 1) - e(1, 1) * e(2, 0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trs_composes_translation_rotation_scale() {
        // A quarter turn about +y (quaternion x y z w), doubled, then moved 1 m along +z.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let node =
            serde_json::json!({"translation": [0.0, 0.0, 1.0], "rotation": [0.0, h, 0.0, h], "scale": [2.0, 2.0, 2.0]});
        let m = local_transform(&node).unwrap();
        let p = transform(&m, &[1.0, 0.0, 0.0]);
        assert!((p[0] - 0.0).abs() < 1e-12 && (p[1] - 0.0).abs() < 1e-12 && (p[2] - -1.0).abs() < 1e-12, "{p:?}");
        // A parent's transform applies after the child's.
        let parent = local_transform(&serde_json::json!({"translation": [5.0, 0.0, 0.0]})).unwrap();
        let q = transform(&mul(&parent, &m), &[1.0, 0.0, 0.0]);
        assert!((q[0] - 5.0).abs() < 1e-12 && (q[2] - -1.0).abs() < 1e-12, "{q:?}");
        let mirror = local_transform(&serde_json::json!({"scale": [-1.0, 1.0, 1.0]})).unwrap();
        assert!(det3(&mirror) < 0.0);
    }
}
