//! Wavefront OBJ + MTL through `tobj`: positions, texture coordinates, `v x y z r g b` vertex
//! colours, `Kd` and `map_Kd` (PNG or JPEG, relative to the MTL file; REPEAT unless
//! `-clamp on`). OBJ's texture v grows upwards, image rows downwards, so v' = 1 − v.

use std::cell::RefCell;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};

use super::{image, MeshData, MeshMaterial, MeshOptions, VertexAttributes, Wrap};

pub fn load(path: &Path, options: &MeshOptions) -> Result<MeshData> {
    let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
    let file = std::fs::File::open(path).context("cannot open the file")?;
    let load_options = tobj::LoadOptions { single_index: true, triangulate: true, ..Default::default() };
    // (folder of the MTL file, how many materials it gave), in the order tobj read them.
    let libraries: RefCell<Vec<(PathBuf, usize)>> = RefCell::new(Vec::new());
    let failed: RefCell<Option<PathBuf>> = RefCell::new(None);
    let (models, materials) = tobj::load_obj_buf(&mut std::io::BufReader::new(file), &load_options, |mtl: &Path| {
        let full = dir.join(mtl);
        let result = tobj::load_mtl(&full);
        match &result {
            Ok((m, _)) => libraries.borrow_mut().push((full.parent().unwrap_or(&dir).to_path_buf(), m.len())),
            Err(_) => *failed.borrow_mut() = Some(full),
        }
        result
    })
    .map_err(|e| anyhow!("not a readable OBJ file: {e}"))?;
    let materials = match (materials, failed.into_inner()) {
        (Ok(m), _) => m,
        (Err(e), Some(mtl)) => bail!("material library {}: {e}", mtl.display()),
        (Err(e), None) => bail!("material library: {e}"),
    };
    // Folder of each material's library, for its texture paths.
    let mut material_dirs = Vec::new();
    for (d, n) in libraries.into_inner() {
        material_dirs.extend(std::iter::repeat_n(d, n));
    }

    let mut out = MeshData::default();
    for (k, m) in materials.iter().enumerate() {
        let kd = m.diffuse.unwrap_or([1.0; 3]);
        let mut mat = MeshMaterial { base_colour: [kd[0] as f64, kd[1] as f64, kd[2] as f64, 1.0], texture: None };
        if let Some(spec) = &m.diffuse_texture {
            let base = material_dirs.get(k).unwrap_or(&dir);
            let (file, clamp) = texture_file(base, spec);
            let bytes = std::fs::read(&file)
                .with_context(|| format!("material {}: cannot read texture {}", m.name, file.display()))?;
            let wrap = if clamp { Wrap::ClampToEdge } else { Wrap::Repeat };
            let what = format!("material {}: texture {}", m.name, file.display());
            out.textures.push(image::decode(&bytes, &what, wrap, wrap)?);
            mat.texture = Some(out.textures.len() - 1);
        }
        out.materials.push(mat);
    }
    let default_material = out.materials.len();
    let mut uses_default = false;
    let mut attributes = VertexAttributes::default();
    for model in &models {
        let mesh = &model.mesh;
        let base = out.positions.len();
        let n = mesh.positions.len() / 3;
        for p in mesh.positions.chunks_exact(3) {
            out.positions.push(options.up_axis.to_world([p[0] as f64, p[1] as f64, p[2] as f64]));
        }
        attributes.pad(base);
        if mesh.texcoords.len() == 2 * n && n > 0 {
            attributes.extend_uvs(mesh.texcoords.chunks_exact(2).map(|t| [t[0], 1.0 - t[1]]));
        }
        if mesh.vertex_color.len() == 3 * n && n > 0 {
            attributes.extend_colours(mesh.vertex_color.chunks_exact(3).map(|c| [c[0], c[1], c[2]]));
        }
        let material = match mesh.material_id {
            Some(id) if id < materials.len() => id as u32,
            Some(id) => bail!("object {} uses material {id}, but the MTL files define {}", model.name, materials.len()),
            None => {
                uses_default = true;
                default_material as u32
            }
        };
        if let Some(&i) = mesh.indices.iter().find(|&&i| i as usize >= n) {
            bail!("object {}: index {i} is past its {n} vertices", model.name);
        }
        for t in mesh.indices.chunks_exact(3) {
            out.triangles.push([base as u32 + t[0], base as u32 + t[1], base as u32 + t[2]]);
            out.triangle_materials.push(material);
        }
    }
    attributes.finish(out, uses_default, "no faces")
}

/// The file of a `map_Kd` statement and whether it asks for clamping. Options come before the
/// file name (`-s 1 1 1 -clamp on wood.png`); a name with spaces is taken whole when it exists.
fn texture_file(dir: &Path, spec: &str) -> (PathBuf, bool) {
    let whole = dir.join(spec);
    if whole.is_file() || !spec.starts_with('-') {
        return (whole, false);
    }
    let tokens: Vec<&str> = spec.split_whitespace().collect();
    let clamp = tokens.windows(2).any(|w| w[0] == "-clamp" && w[1] == "on");
    (dir.join(tokens.last().copied().unwrap_or(spec)), clamp)
}
