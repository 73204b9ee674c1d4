use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;

fn scene_of(positions: Vec<[f64; 3]>, triangles: Vec<[u32; 3]>) -> MeshScene {
    let n = triangles.len();
    MeshScene::new(MeshData {
        positions,
        triangles,
        triangle_materials: vec![0; n],
        materials: vec![MeshMaterial::default()],
        ..MeshData::default()
    })
    .unwrap()
}

fn random_soup(seed: u64, n: usize) -> MeshScene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    for k in 0..n {
        let c: [f64; 3] = std::array::from_fn(|_| rng.random_range(-5.0..5.0));
        let size = rng.random_range(0.05..1.5);
        for _ in 0..3 {
            positions.push(std::array::from_fn(|a| c[a] + rng.random_range(-size..size)));
        }
        let b = 3 * k as u32;
        triangles.push([b, b + 1, b + 2]);
    }
    scene_of(positions, triangles)
}

#[test]
fn bvh_matches_brute_force_on_random_soups() {
    for seed in 0..6u64 {
        let scene = random_soup(seed, 200 + 300 * seed as usize);
        let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
        let mut hits = 0;
        for _ in 0..2000 {
            let o: [f64; 3] = std::array::from_fn(|_| rng.random_range(-7.0..7.0));
            let d: [f64; 3] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let fast = scene.intersect(o, d, 1e-9, 50.0);
            let slow = scene.intersect_brute_force(o, d, 1e-9, 50.0);
            match (fast, slow) {
                (Some(a), Some(b)) => {
                    assert_eq!(a.triangle, b.triangle, "seed {seed}");
                    assert!((a.t - b.t).abs() <= 1e-9 * b.t.abs().max(1.0), "seed {seed}: {} vs {}", a.t, b.t);
                    let s: f64 = a.barycentrics.iter().sum();
                    assert!((s - 1.0).abs() < 1e-9 && a.barycentrics.iter().all(|&w| w >= -1e-12));
                    hits += 1;
                }
                (None, None) => {}
                (a, b) => panic!("seed {seed}: hierarchy {a:?}, brute force {b:?}"),
            }
        }
        assert!(hits > 200, "seed {seed}: only {hits} rays hit: the test shoots past the soup");
    }
}

/// A closed fan: an n-gon bipyramid around the origin (every edge shared by two triangles).
fn bipyramid(n: usize) -> MeshScene {
    let mut positions = vec![[0.0, 1.3, 0.0], [0.0, -0.9, 0.0]];
    for k in 0..n {
        let a = std::f64::consts::TAU * k as f64 / n as f64;
        positions.push([a.cos(), 0.1 * (k % 2) as f64, a.sin()]);
    }
    let mut triangles = Vec::new();
    for k in 0..n as u32 {
        let (a, b) = (2 + k, 2 + (k + 1) % n as u32);
        triangles.push([0, b, a]);
        triangles.push([1, a, b]);
    }
    scene_of(positions, triangles)
}

#[test]
fn no_ray_through_shared_edges_or_vertices_escapes_a_closed_mesh() {
    let scene = bipyramid(7);
    let data = scene.data().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut rays = 0;
    for _ in 0..200 {
        // Origins inside the solid, aimed exactly at vertices and at points on edges.
        let o = [rng.random_range(-0.2..0.2), rng.random_range(-0.2..0.3), rng.random_range(-0.2..0.2)];
        for tri in &data.triangles {
            for e in 0..3 {
                let (p, q) = (data.positions[tri[e] as usize], data.positions[tri[(e + 1) % 3] as usize]);
                for w in [0.0, 0.5, 1.0 / 3.0] {
                    let target: [f64; 3] = std::array::from_fn(|a| p[a] + w * (q[a] - p[a]));
                    let d: [f64; 3] = std::array::from_fn(|a| target[a] - o[a]);
                    let hit = scene.intersect(o, d, 0.0, f64::INFINITY);
                    assert!(hit.is_some(), "a ray from {o:?} to {target:?} escaped");
                    assert_eq!(
                        hit.map(|h| h.triangle),
                        scene.intersect_brute_force(o, d, 0.0, f64::INFINITY).map(|h| h.triangle)
                    );
                    rays += 1;
                }
            }
        }
    }
    assert!(rays > 10_000);
}

#[test]
fn a_flat_fan_has_no_crack_at_its_centre_vertex() {
    // Twelve triangles around (0, 0, 0) in the plane y = 0; rays from above aimed at the centre
    // and along the spokes.
    let mut positions = vec![[0.0, 0.0, 0.0]];
    for k in 0..12 {
        let a = std::f64::consts::TAU * k as f64 / 12.0 + 0.1;
        positions.push([a.cos(), 0.0, a.sin()]);
    }
    let triangles = (0..12u32).map(|k| [0, 1 + (k + 1) % 12, 1 + k]).collect();
    let scene = scene_of(positions.clone(), triangles);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..2000 {
        let o = [rng.random_range(-2.0..2.0), rng.random_range(0.5..3.0), rng.random_range(-2.0..2.0)];
        let spoke = positions[rng.random_range(1..13)];
        let w = [0.0, 0.25, 0.5][rng.random_range(0..3)];
        let target = [w * spoke[0], 0.0, w * spoke[2]];
        let d: [f64; 3] = std::array::from_fn(|a| target[a] - o[a]);
        let hit = scene.intersect(o, d, 0.0, 10.0).expect("a ray through the fan's spoke fell through");
        assert!((hit.t - 1.0).abs() < 1e-12);
    }
}

#[test]
fn tie_on_a_shared_edge_goes_to_the_lower_triangle() {
    let scene = scene_of(
        vec![[-1.0, 0.0, -1.0], [1.0, 0.0, -1.0], [1.0, 0.0, 1.0], [-1.0, 0.0, 1.0]],
        vec![[0, 2, 1], [0, 3, 2]],
    );
    // Straight down onto the diagonal shared by both triangles.
    let hit = scene.intersect([0.3, 2.0, 0.3], [0.0, -1.0, 0.0], 0.0, 10.0).unwrap();
    assert_eq!(hit.triangle, 0);
    assert_eq!(hit.t, 2.0);
}

#[test]
fn z_up_files_are_turned_into_the_y_up_world() {
    assert_eq!(UpAxis::Z.to_world([1.0, 2.0, 3.0]), [1.0, 3.0, -2.0]);
    assert_eq!(UpAxis::Y.to_world([1.0, 2.0, 3.0]), [1.0, 2.0, 3.0]);
    assert_eq!(UpAxis::default_for_scene_id("mp3d/17DRP5sb8fy/17DRP5sb8fy.glb"), UpAxis::Z);
    assert_eq!(UpAxis::default_for_scene_id("hm3d/00800-TEEsavR23oF"), UpAxis::Y);
    assert_eq!(UpAxis::default_for_scene_id("simhouse-1-000"), UpAxis::Y);
}

#[test]
fn texture_wrap_modes() {
    let rgba: Vec<u8> = (0..4u8).flat_map(|k| [k * 80, 0, 0, 255]).collect();
    let mut t = Texture { width: 4, height: 1, rgba, wrap_s: Wrap::Repeat, wrap_t: Wrap::ClampToEdge };
    let at = |t: &Texture, u: f64| (t.sample(u, 0.5)[0] * 255.0).round() as u8;
    assert_eq!(at(&t, 0.125), 0);
    assert_eq!(at(&t, 0.875), 240);
    assert_eq!(at(&t, 1.125), 0);
    // Between the last and (repeated) first texel.
    assert_eq!(at(&t, 1.0), 120);
    t.wrap_s = Wrap::ClampToEdge;
    assert_eq!(at(&t, 1.0), 240);
    assert_eq!(at(&t, -3.0), 0);
    t.wrap_s = Wrap::MirroredRepeat;
    assert_eq!(at(&t, 1.125), 240);
    assert_eq!(at(&t, -0.125), 0);
}

#[test]
fn bad_indices_are_refused() {
    let err = MeshScene::new(MeshData {
        positions: vec![[0.0; 3]; 3],
        triangles: vec![[0, 1, 3]],
        triangle_materials: vec![0],
        materials: vec![MeshMaterial::default()],
        ..MeshData::default()
    })
    .unwrap_err();
    assert_eq!(err.to_string(), "triangle 0 uses vertex 3, but there are only 3 vertices");
}

#[test]
fn ascii_ply_with_float_vertex_colours_and_a_quad_face() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("quad.ply");
    std::fs::write(
        &path,
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\nproperty double z\n\
         property float red\nproperty float green\nproperty float blue\nelement face 1\n\
         property list uchar uint vertex_index\nend_header\n\
         0 0 0 1 0 0\n1 0 0 0 1 0\n1 0 1 0 0 1\n0 0 1 0.5 0.5 0.5\n4 0 3 2 1\n",
    )
    .unwrap();
    let scene = MeshScene::load(&path, &MeshOptions::default()).unwrap();
    assert_eq!(scene.data().triangles, vec![[0, 3, 2], [0, 2, 1]]);
    assert_eq!(scene.data().vertex_colours.as_ref().unwrap()[3], [0.5, 0.5, 0.5]);
    // Counter-clockwise seen from above: the front faces up.
    assert!(scene.triangle_normal(0)[1] > 0.0);
    let hit = scene.intersect([0.999, 1.0, 0.001], [0.0, -1.0, 0.0], 0.0, 2.0).unwrap();
    let c = scene.colour_at(&hit);
    assert!(c[1] > 0.99 && c[0] < 0.01, "{c:?}");
}

/// A floor of 2·n² triangles over an n×n grid of unit cells at y = 0, vertices on integer
/// coordinates: shared edges and vertices everywhere, and box faces on the grid lines.
fn grid_floor(n: u32) -> MeshScene {
    let mut positions = Vec::new();
    for z in 0..=n {
        for x in 0..=n {
            positions.push([x as f64, 0.0, z as f64]);
        }
    }
    let v = |x: u32, z: u32| z * (n + 1) + x;
    let mut triangles = Vec::new();
    for z in 0..n {
        for x in 0..n {
            triangles.push([v(x, z), v(x, z + 1), v(x + 1, z)]);
            triangles.push([v(x + 1, z), v(x, z + 1), v(x + 1, z + 1)]);
        }
    }
    scene_of(positions, triangles)
}

#[test]
fn an_axis_parallel_ray_along_box_faces_does_not_fall_through() {
    // Straight down onto grid lines and grid vertices: the ray lies in the planes of the
    // boxes' faces (0·∞ in the slab test) and must still enter them.
    let scene = grid_floor(16);
    for x in 0..=16 {
        for z in [0.0, 0.5, 3.0, 7.25, 16.0] {
            for (o, d) in [([x as f64, 1.0, z], [0.0, -1.0, 0.0]), ([z, 2.0, x as f64], [0.0, -1.0, 0.0])] {
                let hit = scene.intersect(o, d, 0.0, 10.0);
                assert_eq!(hit.map(|h| h.t), Some(o[1]), "a ray from {o:?} straight down fell through");
                assert_eq!(hit.map(|h| h.triangle), scene.intersect_brute_force(o, d, 0.0, 10.0).map(|h| h.triangle));
            }
        }
    }
}

/// Every hit by testing every triangle, sorted as [`MeshScene::hits_along`] sorts them.
fn all_hits_brute_force(scene: &MeshScene, o: [f64; 3], d: [f64; 3], t_min: f64, t_max: f64) -> Vec<MeshHit> {
    let ray = bvh::Ray::new(o, d);
    let mut out: Vec<MeshHit> = (0..scene.triangle_count() as u32)
        .filter_map(|i| {
            let [a, b, c] = scene.triangle(i);
            let (t, barycentrics) = ray.triangle(&a, &b, &c)?;
            (t > t_min && t < t_max).then_some(MeshHit { t, triangle: i, barycentrics })
        })
        .collect();
    out.sort_by(|a, b| a.t.total_cmp(&b.t).then(a.triangle.cmp(&b.triangle)));
    out
}

/// The hierarchy's answers are the brute-force loop's exactly: the same nearest triangle,
/// bit for bit the same t and barycentrics (the same test on the same vertices), and the same
/// set of hits along a ray, on soups (overlapping triangles), on a grid floor (shared edges,
/// ties between neighbours) and on both at once; rays in random directions, axis-parallel
/// ones (zero direction components) and ones aimed at vertices and edges.
#[test]
fn hierarchy_answers_are_exactly_the_brute_force_loops() {
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let grid = grid_floor(24);
    let mut mixed = random_soup(77, 3000).data().clone();
    let g = grid.data();
    let base = mixed.positions.len() as u32;
    mixed.positions.extend(g.positions.iter().map(|p| [p[0] - 12.0, p[1] - 1.0, p[2] - 12.0]));
    mixed.triangles.extend(g.triangles.iter().map(|t| t.map(|i| i + base)));
    mixed.triangle_materials.resize(mixed.triangles.len(), 0);
    let scenes = [random_soup(5, 5000), grid, MeshScene::new(mixed).unwrap()];
    for (s, scene) in scenes.iter().enumerate() {
        let (lo, hi) = scene.bounds().unwrap();
        let mut hits = 0;
        for r in 0..4000 {
            let o: [f64; 3] = std::array::from_fn(|a| rng.random_range(lo[a] - 2.0..hi[a] + 2.0));
            let d: [f64; 3] = match r % 4 {
                // Axis-parallel, from a grid-line origin.
                0 => {
                    let mut d = [0.0; 3];
                    d[rng.random_range(0..3)] = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                    d
                }
                // Towards a vertex or an edge's midpoint.
                1 => {
                    let [a, b, _] = scene.triangle(rng.random_range(0..scene.triangle_count() as u32));
                    let w = [0.0, 0.5][rng.random_range(0..2)];
                    std::array::from_fn(|k| a[k] + w * (b[k] - a[k]) - o[k])
                }
                _ => std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
            };
            let o = if r % 4 == 0 { o.map(|x| x.round()) } else { o };
            let t_max = [f64::INFINITY, 8.0][r % 2];
            let fast = scene.intersect(o, d, 1e-9, t_max);
            let slow = scene.intersect_brute_force(o, d, 1e-9, t_max);
            assert_eq!(fast, slow, "scene {s}, ray {r}: {}", ray_text(o, d));
            assert_eq!(scene.bvh.nearest(&bvh::Ray::new(o, d), 1e-9, t_max), slow, "baseline build");
            hits += fast.is_some() as usize;
            if r % 8 == 0 {
                assert_eq!(scene.hits_along(o, d, 1e-9, t_max), all_hits_brute_force(scene, o, d, 1e-9, t_max));
            }
        }
        assert!(hits > 800, "scene {s}: only {hits} rays hit: the test shoots past the scene");
    }
}

/// A ray as people write it, for assertion messages.
fn ray_text(o: [f64; 3], d: [f64; 3]) -> String {
    format!("({}, {}, {}) + t ({}, {}, {})", o[0], o[1], o[2], d[0], d[1], d[2])
}

/// A hit's fields as bits, so that two answers compare exactly, NaNs included.
fn hit_bits(hit: Option<MeshHit>) -> Option<(u64, u32, [u64; 3])> {
    hit.map(|h| (h.t.to_bits(), h.triangle, h.barycentrics.map(f64::to_bits)))
}

#[test]
fn rays_of_infinities_nans_and_zeros_get_the_brute_force_answer() {
    // Every box looks entered to such a ray: the traversal must still end, and agree.
    let scene = random_soup(9, 500);
    let (inf, nan) = (f64::INFINITY, f64::NAN);
    let rays = [
        ([0.0, 0.0, 0.0], [nan, 1.0, 0.0]),
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([0.0, 0.0, 0.0], [inf, 1.0, 0.5]),
        ([inf, 0.0, 0.0], [-1.0, 0.0, 0.0]),
        ([nan, 0.0, 0.0], [0.0, 1.0, 0.0]),
        ([0.0, -9.0, 0.0], [1e-300, 1.0, -1e-300]),
    ];
    for (o, d) in rays {
        let fast = scene.intersect(o, d, 0.0, inf);
        let slow = scene.intersect_brute_force(o, d, 0.0, inf);
        // Bits, not ==: a NaN in an answer must match a NaN.
        assert_eq!(hit_bits(fast), hit_bits(slow), "{}", ray_text(o, d));
        assert_eq!(scene.hits_along(o, d, 0.0, inf).len(), all_hits_brute_force(&scene, o, d, 0.0, inf).len());
    }
}
