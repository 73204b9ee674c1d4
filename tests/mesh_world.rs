//! Mesh worlds: glTF, OBJ + MTL and PLY files read into a `MeshScene`, rendered with the
//! simulator's conventions, checked against the box ray caster on exported houses, and the
//! errors people see for broken files.

mod common;

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use serde_json::json;
use unitedvln::geometry::{Intrinsics, Pose};
use unitedvln::pipeline::PipelineConfig;
use unitedvln::sim::navmap::polyline_length;
use unitedvln::sim::scene::{Object, Scene};
use unitedvln::sim::texture::Material;
use unitedvln::sim::{render_view, View};
use unitedvln::world::mesh::export::{glb_bytes, glb_container, ply_bytes, ExportOptions};
use unitedvln::world::mesh::{nav_grid, MeshOptions, MeshScene, NavParams, UpAxis};
use unitedvln::world::simulator::scene_house;

fn png(rgb: &[u8], w: u32, h: u32) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header().unwrap().write_image_data(rgb).unwrap();
    }
    out
}

/// Cell (ci, cj) of the 4×4 board (ci across, cj down the image): distinct colours, so a
/// flipped or transposed lookup shows.
fn cell_colour(ci: usize, cj: usize) -> [u8; 3] {
    [(ci * 60 + 30) as u8, (cj * 60 + 30) as u8, ((ci + cj) % 2 * 150 + 50) as u8]
}

/// A 32×32 texture of the 4×4 board (8×8 texels per cell).
fn checkerboard() -> Vec<u8> {
    let mut rgb = vec![0u8; 32 * 32 * 3];
    for y in 0..32 {
        for x in 0..32 {
            rgb[(y * 32 + x) * 3..(y * 32 + x) * 3 + 3].copy_from_slice(&cell_colour(x / 8, y / 8));
        }
    }
    rgb
}

/// Looks along −Z from the origin at the quad x, y ∈ [−1, 1], z = −2: with a 90° field of
/// view the quad fills pixels 16..48 of a 64×64 image, 8 pixels per cell.
fn look_at_quad(scene: &MeshScene) -> View {
    let pose = Pose::from_heading(Vector3::zeros(), 0.0);
    scene.render_view(&pose, &Intrinsics::from_hfov(64, 64, 90.0), 10.0)
}

fn assert_board(view: &View, what: &str) {
    for cj in 0..4 {
        for ci in 0..4 {
            let (j, i) = (16 + 8 * ci + 4, 16 + 8 * cj + 4);
            let px = &view.rgb[(i * 64 + j) * 3..(i * 64 + j) * 3 + 3];
            assert_eq!(px, cell_colour(ci, cj), "{what}: cell ({ci}, {cj}) at pixel ({j}, {i})");
            assert!((view.depth[i * 64 + j] - 2.0).abs() < 1e-6);
        }
    }
    // Outside the quad: nothing.
    assert_eq!(&view.rgb[..3], &[0, 0, 0]);
    assert_eq!(view.depth[0], 0.0);
}

/// Quad corners top-left, top-right, bottom-right, bottom-left (world y up).
const QUAD: [[f32; 3]; 4] = [[-1.0, 1.0, -2.0], [1.0, 1.0, -2.0], [1.0, -1.0, -2.0], [-1.0, -1.0, -2.0]];

/// A GLB of the textured quad, its JSON and binary chunk written here by hand; the quad hangs
/// under a node that moves it 1 m along +X, under a parent that moves it back.
fn quad_glb(mode: u32) -> Vec<u8> {
    let (doc, bin) = quad_gltf(mode, &png(&checkerboard(), 32, 32), "image/png");
    glb_container(&serde_json::to_vec(&doc).unwrap(), &bin)
}

/// The quad's glTF JSON and its binary buffer.
fn quad_gltf(mode: u32, image: &[u8], mime: &str) -> (serde_json::Value, Vec<u8>) {
    let mut bin = Vec::new();
    // Stored 1 m to the left of where it is drawn: the two nodes move it back.
    for p in QUAD {
        for v in [p[0] - 1.0, p[1], p[2]] {
            bin.extend_from_slice(&v.to_le_bytes());
        }
    }
    let uv_at = bin.len();
    for uv in [[0f32, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]] {
        for v in uv {
            bin.extend_from_slice(&v.to_le_bytes());
        }
    }
    let idx_at = bin.len();
    for i in [0u32, 3, 2, 0, 2, 1] {
        bin.extend_from_slice(&i.to_le_bytes());
    }
    let img_at = bin.len();
    bin.extend_from_slice(image);
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    let doc = json!({
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [
            {"children": [1], "translation": [0.5, 0.0, 0.0]},
            {"mesh": 0, "matrix": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0.5, 0, 0, 1]}
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2, "material": 0, "mode": mode}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
        "textures": [{"source": 0, "sampler": 0}],
        "samplers": [{"wrapS": 33071, "wrapT": 33071}],
        "images": [{"bufferView": 3, "mimeType": mime}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3", "min": [-2.0, -1.0, -2.0], "max": [0.0, 1.0, -2.0]},
            {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC2"},
            {"bufferView": 2, "componentType": 5125, "count": 6, "type": "SCALAR"}
        ],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": uv_at},
            {"buffer": 0, "byteOffset": uv_at, "byteLength": idx_at - uv_at},
            {"buffer": 0, "byteOffset": idx_at, "byteLength": img_at - idx_at},
            {"buffer": 0, "byteOffset": img_at, "byteLength": image.len()}
        ],
        "buffers": [{"byteLength": bin.len()}]
    });
    (doc, bin)
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn textured_quad_from_glb_samples_the_right_texels() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "quad.glb", &quad_glb(4));
    let scene = MeshScene::load(&path, &MeshOptions::default()).unwrap();
    assert_eq!(scene.triangle_count(), 2);
    assert_board(&look_at_quad(&scene), "GLB");
}

#[test]
fn textured_quad_from_gltf_with_a_data_uri_samples_the_right_texels() {
    use base64::Engine;
    let (mut doc, bin) = quad_gltf(4, &png(&checkerboard(), 32, 32), "image/png");
    let b64 = base64::engine::general_purpose::STANDARD.encode(&bin);
    doc["buffers"][0]["uri"] = json!(format!("data:application/octet-stream;base64,{b64}"));
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "quad.gltf", &serde_json::to_vec_pretty(&doc).unwrap());
    let scene = MeshScene::load(&path, &MeshOptions::default()).unwrap();
    assert_board(&look_at_quad(&scene), "glTF");
}

#[test]
fn jpeg_texture_in_a_glb_decodes_like_the_encoders_reader() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/interop/photo444.jpg");
    let jpeg = std::fs::read(&fixture).unwrap();
    let (doc, bin) = quad_gltf(4, &jpeg, "image/jpeg");
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "photo.glb", &glb_container(&serde_json::to_vec(&doc).unwrap(), &bin));
    let scene = MeshScene::load(&path, &MeshOptions::default()).unwrap();
    let texture = &scene.data().textures[0];
    let (rgb, w, h) = unitedvln::encoder::files::read_jpeg(&fixture).unwrap();
    assert_eq!((texture.width, texture.height), (w, h));
    let rgb_of_texture: Vec<u8> = texture.rgba.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
    assert_eq!(rgb_of_texture, rgb);
}

#[test]
fn textured_quad_from_obj_mtl_png_samples_the_right_texels() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("textures")).unwrap();
    write(&dir.path().join("textures"), "board.png", &png(&checkerboard(), 32, 32));
    write(dir.path(), "quad.mtl", b"newmtl board\nKd 1 1 1\nmap_Kd textures/board.png\n");
    // OBJ's v runs up the image: the top edge has v = 1.
    let mut obj = String::from("mtllib quad.mtl\n");
    for p in QUAD {
        obj += &format!("v {} {} {}\n", p[0], p[1], p[2]);
    }
    obj += "vt 0 1\nvt 1 1\nvt 1 0\nvt 0 0\nusemtl board\nf 1/1 4/4 3/3 2/2\n";
    let path = write(dir.path(), "quad.obj", obj.as_bytes());
    let scene = MeshScene::load(&path, &MeshOptions::default()).unwrap();
    assert_eq!(scene.triangle_count(), 2);
    assert_board(&look_at_quad(&scene), "OBJ");
}

/// Two triangles of the quad, left-top red and right-bottom blue, as PLY with face colours.
fn face_coloured_ply(binary: bool) -> Vec<u8> {
    let header = |format: &str| {
        format!(
            "ply\nformat {format} 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
             element face 2\nproperty list uchar int vertex_indices\nproperty uchar red\nproperty uchar green\n\
             property uchar blue\nend_header\n"
        )
    };
    let faces = [([0i32, 3, 1], [200u8, 10, 10]), ([1, 3, 2], [10, 20, 220])];
    if !binary {
        let mut s = header("ascii");
        for p in QUAD {
            s += &format!("{} {} {}\n", p[0], p[1], p[2]);
        }
        for (f, c) in faces {
            s += &format!("3 {} {} {} {} {} {}\n", f[0], f[1], f[2], c[0], c[1], c[2]);
        }
        return s.into_bytes();
    }
    let mut out = header("binary_big_endian").into_bytes();
    for p in QUAD {
        for v in p {
            out.extend_from_slice(&v.to_be_bytes());
        }
    }
    for (f, c) in faces {
        out.push(3);
        for i in f {
            out.extend_from_slice(&i.to_be_bytes());
        }
        out.extend_from_slice(&c);
    }
    out
}

#[test]
fn face_coloured_ply_renders_its_face_colours() {
    let dir = tempfile::tempdir().unwrap();
    for binary in [false, true] {
        let path = write(dir.path(), if binary { "b.ply" } else { "a.ply" }, &face_coloured_ply(binary));
        let scene = MeshScene::load(&path, &MeshOptions::default()).unwrap();
        let view = look_at_quad(&scene);
        let px = |j: usize, i: usize| &view.rgb[(i * 64 + j) * 3..(i * 64 + j) * 3 + 3];
        // Above the diagonal from top-right to bottom-left: the first face.
        assert_eq!(px(20, 20), [200, 10, 10], "binary {binary}");
        assert_eq!(px(44, 44), [10, 20, 220], "binary {binary}");
    }
}

#[test]
fn scannet_layout_ply_with_z_up_lands_in_the_y_up_world() {
    // ScanNet's *_vh_clean_2.ply: x y z red green blue alpha, uchar-counted int index lists,
    // binary little-endian; scanner frames are z-up.
    let mut out = b"ply\nformat binary_little_endian 1.0\ncomment VCGLIB generated\nelement vertex 3\n\
property float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
property uchar blue\nproperty uchar alpha\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        .to_vec();
    for (p, c) in [([1f32, 2.0, 3.0], [255u8, 0, 0]), ([2.0, 2.0, 3.0], [0, 255, 0]), ([1.0, 3.0, 3.0], [0, 0, 255])] {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&c);
        out.push(255);
    }
    out.push(3);
    for i in [0i32, 1, 2] {
        out.extend_from_slice(&i.to_le_bytes());
    }
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "scene0000_00_vh_clean_2.ply", &out);
    let scene = MeshScene::load(&path, &MeshOptions { up_axis: UpAxis::Z }).unwrap();
    assert_eq!(scene.data().positions[0], [1.0, 3.0, -2.0]);
    assert_eq!(scene.data().vertex_colours.as_ref().unwrap()[1], [0.0, 1.0, 0.0]);
    // Straight down onto the triangle (now horizontal at y = 3) near its red corner.
    let hit = scene.intersect([1.05, 5.0, -2.05], [0.0, -1.0, 0.0], 0.0, 10.0).unwrap();
    assert!((hit.t - 2.0).abs() < 1e-9);
    assert!(scene.colour_at(&hit)[0] > 0.8);
}

fn error_of(path: &Path) -> String {
    match MeshScene::load(path, &MeshOptions::default()) {
        Ok(_) => panic!("{} loaded", path.display()),
        Err(e) => format!("{e:#}"),
    }
}

fn assert_clear(msg: &str, names: &str, says: &str) {
    assert!(msg.contains(names), "the error does not name {names}: {msg}");
    assert!(msg.contains(says), "the error does not say {says}: {msg}");
    for bad in ["Some(", "None", "Error {", "Os {", "kind:"] {
        assert!(!msg.contains(bad), "debug formatting in: {msg}");
    }
}

#[test]
fn broken_files_give_clear_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let glb = quad_glb(4);
    let cut = write(dir.path(), "cut.glb", &glb[..glb.len() / 2]);
    assert_clear(&error_of(&cut), "cut.glb", "truncated GLB");

    let lines = write(dir.path(), "lines.glb", &quad_glb(1));
    assert_clear(&error_of(&lines), "lines.glb", "mode LINES");

    let ply = String::from_utf8(face_coloured_ply(false)).unwrap().replace("3 1 3 2 10 20 220", "3 1 3 9 10 20 220");
    let bad = write(dir.path(), "bad_face.ply", ply.as_bytes());
    assert_clear(&error_of(&bad), "bad_face.ply", "face 1 uses vertex 9, but the file has only 4 vertices");

    let short = face_coloured_ply(true);
    let short = write(dir.path(), "short.ply", &short[..short.len() - 7]);
    assert_clear(&error_of(&short), "short.ply", "cut short");

    write(dir.path(), "notes.png", b"these are not pixels\n");
    write(dir.path(), "q.mtl", b"newmtl m\nKd 1 1 1\nmap_Kd notes.png\n");
    let obj = write(
        dir.path(),
        "q.obj",
        b"mtllib q.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl m\nf 1/1 2/2 3/3\n",
    );
    let msg = error_of(&obj);
    assert_clear(&msg, "q.obj", "not an image");
    assert!(msg.contains("notes.png"), "{msg}");

    let missing = dir.path().join("nowhere.glb");
    assert_clear(&error_of(&missing), "nowhere.glb", "cannot read");
}

/// The tiny pipeline's house, optionally with every material made flat (its primary colour).
fn house(flat: bool) -> (unitedvln::sim::House, Scene) {
    let cfg = PipelineConfig::parse(common::TINY, "tiny.toml").unwrap();
    let house = scene_house(&cfg, 0);
    let s = &house.scene;
    let objects = s
        .objects
        .iter()
        .map(|o| Object {
            shape: o.shape,
            material: if flat { Material::flat(o.material.primary) } else { o.material },
        })
        .collect();
    let scene = Scene::new(objects, s.light, s.ambient);
    (house, scene)
}

/// Agent poses spread over the navigable floor, several headings each.
fn poses(house: &unitedvln::sim::House) -> Vec<Pose> {
    let cells = house.nav.navigable_cells();
    let mut out = Vec::new();
    for k in 0..5 {
        let (i, j) = cells[k * (cells.len() - 1) / 4];
        let (x, z) = house.nav.centre(i, j);
        for h in 0..3 {
            out.push(Pose::from_heading(Vector3::new(x, 1.25, z), 0.4 + h as f64 * 2.1));
        }
    }
    out
}

/// Pixels whose depth differs by more than 1e-4 relative, pixels whose colour differs by
/// more than 1/255 in a channel, all pixels, and the mean absolute channel difference, over
/// all poses.
fn compare(box_scene: &Scene, mesh: &MeshScene, poses: &[Pose]) -> (usize, usize, usize, f64) {
    let intr = Intrinsics::from_hfov(48, 48, 90.0);
    let (mut depth_off, mut colour_off, mut total) = (0, 0, 0);
    let mut abs_sum = 0u64;
    for pose in poses {
        let a = render_view(box_scene, pose, &intr, 10.0);
        let b = mesh.render_view(pose, &intr, 10.0);
        for p in 0..a.depth.len() {
            let (da, db) = (a.depth[p] as f64, b.depth[p] as f64);
            if (da - db).abs() > 1e-4 * da.max(db) || (da == 0.0) != (db == 0.0) {
                depth_off += 1;
            }
            abs_sum +=
                (0..3).map(|c| (a.rgb[3 * p + c] as i32 - b.rgb[3 * p + c] as i32).unsigned_abs() as u64).sum::<u64>();
            if (0..3).any(|c| (a.rgb[3 * p + c] as i32 - b.rgb[3 * p + c] as i32).abs() > 1) {
                colour_off += 1;
            }
            total += 1;
        }
    }
    (depth_off, colour_off, total, abs_sum as f64 / (3 * total) as f64)
}

#[test]
fn exported_house_renders_like_the_box_ray_caster() {
    let dir = tempfile::tempdir().unwrap();
    let options = ExportOptions::default();
    // Colour to 1/255 needs flat materials: with procedural patterns the baked textures differ
    // from the exact pattern along stripe and tile edges at any sane texel size. The shaded
    // colour of a flat box face is then constant and exact; cylinders are 48 facets with the
    // shading of the true cylinder baked around them.
    for flat in [true, false] {
        let (house, scene) = house(flat);
        let poses = poses(&house);
        for (ext, bytes) in
            [("glb", glb_bytes(&scene, &options).unwrap()), ("ply", ply_bytes(&scene, &options).unwrap())]
        {
            let path = write(dir.path(), &format!("house-{flat}.{ext}"), &bytes);
            let mesh = MeshScene::load(&path, &MeshOptions::default()).unwrap();
            let (depth_off, colour_off, total, mean_abs) = compare(&scene, &mesh, &poses);
            let pct = |n: usize| 100.0 * n as f64 / total as f64;
            println!(
                "{ext} ({} materials, {} triangles, {} KiB): depth differs at {depth_off} of {total} pixels ({:.2}%), colour at {colour_off} ({:.2}%), mean colour difference {mean_abs:.2}/255",
                if flat { "flat" } else { "procedural" },
                mesh.triangle_count(),
                bytes.len() / 1024,
                pct(depth_off),
                pct(colour_off)
            );
            assert!(pct(depth_off) < 3.0, "{ext}: depth differs at {depth_off} of {total} pixels");
            if flat {
                assert!(pct(colour_off) < 3.0, "{ext}: colour differs at {colour_off} of {total} pixels");
            } else {
                // Pattern edges fall between texels (GLB) or cells (PLY): counted, and bounded
                // on average.
                let bound = if ext == "glb" { 3.0 } else { 6.0 };
                assert!(mean_abs < bound, "{ext}: mean colour difference {mean_abs}/255");
            }
        }
    }
}

#[test]
fn nav_grid_of_an_exported_house_matches_its_plan() {
    let (house, scene) = house(true);
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "house.glb", &glb_bytes(&scene, &ExportOptions::default()).unwrap());
    let mesh = MeshScene::load(&path, &MeshOptions::default()).unwrap();
    let cells = house.nav.navigable_cells();
    // A start well inside the floor (its 5 × 5 neighbourhood navigable on the plan).
    let interior = |&&(i, j): &&(usize, usize)| {
        (-2i64..=2).all(|dj| {
            (-2i64..=2).all(|di| {
                let (a, b) = (i as i64 + di, j as i64 + dj);
                a >= 0
                    && b >= 0
                    && (a as usize) < house.nav.nx
                    && (b as usize) < house.nav.nz
                    && house.nav.navigable(a as usize, b as usize)
            })
        })
    };
    let inner: Vec<(usize, usize)> = cells.iter().filter(interior).copied().collect();
    let (si, sj) = inner[inner.len() / 2];
    let (sx, sz) = house.nav.centre(si, sj);
    let params = NavParams { cell: house.nav.cell, agent_radius: 0.18, ..NavParams::default() };
    let nav = nav_grid(&mesh, &params, [sx, 0.0, sz]).unwrap();
    // Agreement of the two grids (their cells are offset: each is sampled at the other's
    // cell centres).
    let recall = cells.iter().filter(|&&(i, j)| {
        let (x, z) = house.nav.centre(i, j);
        nav.is_navigable_at(x, z)
    });
    let recall = recall.count() as f64 / cells.len() as f64;
    let cast = nav.navigable_cells();
    let precision = cast.iter().filter(|&&(i, j)| {
        let (x, z) = nav.centre(i, j);
        house.nav.is_navigable_at(x, z)
    });
    let precision = precision.count() as f64 / cast.len() as f64;
    println!(
        "nav grid: {} cells cast, {} on the plan; {:.1}% of the plan's cells are navigable on the cast grid, {:.1}% of the cast cells on the plan",
        cast.len(),
        cells.len(),
        100.0 * recall,
        100.0 * precision
    );
    assert!(recall > 0.9 && precision > 0.9, "recall {recall}, precision {precision}");
    // Geodesic distance between far cells agrees.
    let (first, last) = (inner[0], inner[inner.len() - 1]);
    let (a, b) = (house.nav.centre(first.0, first.1), house.nav.centre(last.0, last.1));
    let d_plan = polyline_length(&house.nav.shortest_path(a, b).unwrap());
    let d_cast = polyline_length(&nav.shortest_path(a, b).unwrap());
    println!("geodesic {d_plan:.3} m on the plan, {d_cast:.3} m on the cast grid");
    assert!((d_plan - d_cast).abs() < 0.1 * d_plan, "{d_plan} vs {d_cast}");
    // A start off the house's floor is refused with a reason.
    let outside = [house.footprint.x0 - 3.0, 0.0, house.footprint.z0 - 3.0];
    let err = nav_grid(&mesh, &params, outside).unwrap_err().to_string();
    assert!(err.contains("no floor within 0.2 m"), "{err}");
}

#[test]
fn export_scene_command_writes_a_loadable_glb() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let out = dir.path().join("house.glb");
    let run = common::unitedvln(&[
        "export-scene",
        cfg.to_str().unwrap(),
        "--scene",
        "simhouse-1-000",
        "--out",
        out.to_str().unwrap(),
    ]);
    common::ok(&run);
    let mesh = MeshScene::load(&out, &MeshOptions::default()).unwrap();
    assert!(mesh.triangle_count() > 100);
    let bad =
        common::unitedvln(&["export-scene", cfg.to_str().unwrap(), "--scene", "nope", "--out", out.to_str().unwrap()]);
    assert!(!bad.status.success());
    let text = String::from_utf8_lossy(&bad.stderr);
    assert!(text.contains("no scene nope"), "{text}");
    let help = common::unitedvln(&["export-scene", "--help"]);
    common::ok(&help);
    let help = String::from_utf8_lossy(&help.stdout);
    assert!(help.contains("--scene") && help.contains("FILE.glb"), "{help}");
}
