//! The wgpu splatting path against the CPU renderer (itself checked against gsplat in
//! tests/splat.rs): golden scenes, random scenes with awkward Gaussians, the sort and
//! scan kernels against CPU references, splitting over small bindings, and the device
//! fallback. CI runs these on Mesa's lavapipe.

mod common;

use std::sync::OnceLock;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use unitedvln::render::splat::gpu::{GpuOptions, GpuSplatter};
use unitedvln::render::splat::{render_views, Gaussians, SplatCamera, SplatImage, SplatSettings};

fn gpu() -> Option<&'static GpuSplatter> {
    static GPU: OnceLock<GpuSplatter> = OnceLock::new();
    if common::skip_gpu_tests() {
        return None;
    }
    Some(GPU.get_or_init(|| GpuSplatter::open(&GpuOptions::default(), true).expect("a wgpu adapter (lavapipe in CI)")))
}

/// Pixels where colour or alpha differ by more than 1e-5 ("threshold flips": a Gaussian
/// within rounding of alpha = 1/255 or T = 1e-4, or two depths within an ulp, decided
/// differently by the GPU's exp and fused multiply-adds). Elsewhere the maximum error is
/// returned, and depth agrees to 1e-4 relative where alpha > 1e-3.
fn compare(name: &str, cpu: &[SplatImage], gpu: &[SplatImage]) -> (usize, usize, f32) {
    assert_eq!(cpu.len(), gpu.len());
    let (mut flips, mut total, mut worst) = (0usize, 0usize, 0f32);
    for (v, (a, b)) in cpu.iter().zip(gpu).enumerate() {
        assert_eq!((a.width, a.height, a.channels), (b.width, b.height, b.channels));
        let ch = a.channels;
        for p in 0..(a.width * a.height) as usize {
            total += 1;
            let mut err = (a.alpha[p] - b.alpha[p]).abs();
            for k in 0..ch {
                err = err.max((a.colour[p * ch + k] - b.colour[p * ch + k]).abs());
            }
            if err > 1e-5 {
                flips += 1;
                continue;
            }
            worst = worst.max(err);
            if a.alpha[p] > 1e-3 {
                assert!(
                    (a.depth[p] - b.depth[p]).abs() <= 1e-4 * a.depth[p].max(1.0),
                    "{name}: view {v} pixel {p}: depth {} (CPU) vs {} (GPU)",
                    a.depth[p],
                    b.depth[p]
                );
            } else {
                assert!((a.depth[p] - b.depth[p]).abs() <= 1e-2 * a.depth[p].max(1.0), "{name}: view {v} pixel {p}");
            }
        }
    }
    eprintln!("{name}: max abs difference {worst:e} on {} pixels, {flips} threshold flips", total - flips);
    (flips, total, worst)
}

fn check_against_cpu(name: &str, g: &Gaussians, cams: &[SplatCamera], settings: &SplatSettings) {
    let Some(gpu) = gpu() else { return };
    let cpu = render_views(g, cams, settings);
    let covered = cpu.iter().flat_map(|i| &i.alpha).filter(|&&a| a > 0.5).count();
    assert!(covered > 0, "{name}: the scene must cover some pixels");
    let out = gpu.render(&[(g, cams)], settings).unwrap().pop().unwrap();
    let (flips, total, _) = compare(name, &cpu, &out);
    // At most one pixel in a thousand (and at least a handful allowed for tiny scenes).
    assert!(flips <= (total / 1000).max(4), "{name}: {flips} of {total} pixels differ by more than 1e-5");
}

#[test]
fn golden_scenes_match_the_cpu_renderer() {
    for name in ["one", "equal_depth", "near_plane", "random_2000", "features_32"] {
        let case = common::gsplat_case::load(name);
        check_against_cpu(name, &case.gaussians(), &case.cameras(), &case.settings());
    }
}

/// Gaussians around and across the image edges, across tile borders (large ones), close
/// to and behind the near plane, and some nearly transparent.
fn awkward_scene(n: usize, channels: usize, seed: u64) -> Gaussians {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians { channels, ..Default::default() };
    for i in 0..n {
        let z: f32 = match i % 10 {
            0 => rng.random_range(-0.05..0.05), // around the near plane (0.01) and behind it
            1 => rng.random_range(0.01..0.3),
            _ => rng.random_range(0.5..6.0),
        };
        // x/z up to ±0.9 with a half-FOV tangent of 0.64: plenty beyond the edges.
        let (x, y) = (rng.random_range(-0.9..0.9) * z.abs().max(0.2), rng.random_range(-0.7..0.7) * z.abs().max(0.2));
        g.means.push([x, y, z]);
        let q: [f32; 4] = [0, 1, 2, 3].map(|_| rng.random_range(-1.0..1.0f32));
        g.quats.push(if q.iter().map(|v| v * v).sum::<f32>() < 1e-3 { [1.0, 0.0, 0.0, 0.0] } else { q });
        let big = i % 17 == 0;
        g.scales.push([0, 1, 2].map(|_| if big { rng.random_range(0.2..0.8) } else { rng.random_range(0.005..0.08) }));
        g.opacities.push(if i % 13 == 0 { rng.random_range(0.0..0.01) } else { rng.random_range(0.05..1.0) });
        for _ in 0..channels {
            g.features.push(rng.random_range(-0.5..1.5));
        }
    }
    g
}

/// Three cameras around the origin looking at the scene; 72×40 has partial tiles.
fn cameras(width: u32, height: u32) -> Vec<SplatCamera> {
    (0..3)
        .map(|k| {
            let a = (k as f32 - 1.0) * 0.3;
            let (s, c) = a.sin_cos();
            SplatCamera {
                rotation: [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]],
                translation: [0.05 * k as f32, -0.02 * k as f32, 0.0],
                fx: 0.78 * width as f32,
                fy: 0.78 * width as f32,
                cx: width as f32 / 2.0 + 0.3,
                cy: height as f32 / 2.0 - 0.2,
                width,
                height,
            }
        })
        .collect()
}

#[test]
fn random_scenes_match_the_cpu_renderer_for_1_3_16_32_channels() {
    for (k, ch) in [1usize, 3, 16, 32].into_iter().enumerate() {
        let g = awkward_scene(3000, ch, 10 + k as u64);
        let settings = SplatSettings { background: (0..ch).map(|c| 0.1 * c as f32).collect(), ..Default::default() };
        check_against_cpu(&format!("random {ch} channels"), &g, &cameras(72, 40), &settings);
    }
}

#[test]
fn more_than_64_channels_accumulate_in_the_output_buffer() {
    let g = awkward_scene(800, 70, 3);
    check_against_cpu("random 70 channels", &g, &cameras(40, 32), &SplatSettings::default());
}

#[test]
fn an_empty_or_invisible_scene_renders_the_background() {
    let Some(gpu) = gpu() else { return };
    let settings = SplatSettings { background: vec![0.25, 0.5, 0.75], ..Default::default() };
    let mut g = awkward_scene(50, 3, 5);
    for m in &mut g.means {
        m[2] = -1.0; // all behind the cameras
    }
    let empty = Gaussians { channels: 3, ..Default::default() };
    let cams = cameras(24, 20);
    let out = gpu.render(&[(&g, &cams[..]), (&empty, &cams[..1])], &settings).unwrap();
    assert_eq!((out[0].len(), out[1].len()), (3, 1));
    for img in out.iter().flatten() {
        assert!(img.alpha.iter().all(|&a| a == 0.0) && img.depth.iter().all(|&d| d == 0.0));
        for px in img.colour.chunks(3) {
            assert_eq!(px, [0.25, 0.5, 0.75]);
        }
    }
}

#[test]
fn sort_is_a_stable_sort_of_keys_with_many_ties() {
    let Some(gpu) = gpu() else { return };
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // Sizes around the block size, keys with few distinct values (ties) and full 32-bit ones.
    for (n, distinct, bits) in [(1usize, 4u32, 8u32), (255, 3, 8), (2049, 17, 16), (70_001, 1000, 32), (33_333, 5, 24)]
    {
        let keys: Vec<u32> = (0..n)
            .map(|_| {
                let k = rng.random_range(0..distinct);
                if bits == 32 {
                    k.wrapping_mul(2_654_435_761)
                } else {
                    k & ((1u32 << bits) - 1)
                }
            })
            .collect();
        let values: Vec<u32> = (0..n as u32).collect();
        let (k, v) = gpu.sort_pairs(&keys, &values, bits).unwrap();
        let mut expected: Vec<(u32, u32)> = keys.iter().copied().zip(values.iter().copied()).collect();
        expected.sort_by_key(|&(key, _)| key); // std's sort is stable
        assert_eq!(k, expected.iter().map(|e| e.0).collect::<Vec<_>>(), "keys, n = {n}");
        assert_eq!(v, expected.iter().map(|e| e.1).collect::<Vec<_>>(), "values (stability), n = {n}");
    }
}

#[test]
fn scan_is_an_exclusive_prefix_sum() {
    let Some(gpu) = gpu() else { return };
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for n in [1usize, 256, 257, 65_537, 300_000] {
        let data: Vec<u32> = (0..n).map(|_| rng.random_range(0..40)).collect();
        let got = gpu.exclusive_scan(&data).unwrap();
        let mut acc = 0u32;
        let expected: Vec<u32> = data
            .iter()
            .map(|&x| {
                let e = acc;
                acc += x;
                e
            })
            .collect();
        assert_eq!(got, expected, "n = {n}");
    }
}

#[test]
fn a_batch_larger_than_one_binding_renders_identically_to_one_submission() {
    let Some(gpu) = gpu() else { return };
    let scenes: Vec<Gaussians> = (0..3).map(|k| awkward_scene(2500, 3, 40 + k)).collect();
    let cams = cameras(64, 48);
    let batch: Vec<(&Gaussians, &[SplatCamera])> = scenes.iter().map(|g| (g, &cams[..])).collect();
    let settings = SplatSettings::default();
    let whole = gpu.render(&batch, &settings).unwrap();
    // 2500 projected Gaussians take 120 kB; 200 KiB bindings hold one view's projections
    // and not many of its pairs, so the batch is cut into chunks and sub-batches.
    let small =
        GpuSplatter::open(&GpuOptions { max_binding_bytes: Some(204_800), ..Default::default() }, true).unwrap();
    assert_eq!(small.max_binding_bytes(), 204_800);
    let split = small.render(&batch, &settings).unwrap();
    assert!(small.last_batch_pieces() > 3, "the small limit must split the batch");
    assert_eq!(whole, split, "splitting changes nothing, bit for bit");
    // And the batch equals rendering each scene alone.
    for (k, g) in scenes.iter().enumerate() {
        assert_eq!(gpu.render(&[(g, &cams[..])], &settings).unwrap()[0], whole[k]);
    }
    // A view whose Gaussians alone exceed the binding is refused with a clear error.
    let tiny = GpuSplatter::open(&GpuOptions { max_binding_bytes: Some(50_000), ..Default::default() }, true).unwrap();
    let err = tiny.render(&batch[..1], &settings).unwrap_err().to_string();
    assert!(err.contains("does not fit a storage binding"), "{err}");
    // The splatter still works after a refused batch.
    let small_scene = awkward_scene(300, 3, 8);
    let cams = cameras(24, 20);
    let after = tiny.render(&[(&small_scene, &cams[..])], &settings).unwrap();
    let (flips, total, _) = compare("after an error", &render_views(&small_scene, &cams, &settings), &after[0]);
    assert!(flips <= (total / 1000).max(4));
    // A tight total budget cuts the batch into more chunks, with the same bits.
    let budget =
        GpuSplatter::open(&GpuOptions { chunk_budget_bytes: Some(1 << 20), ..Default::default() }, true).unwrap();
    assert_eq!(budget.render(&batch, &settings).unwrap(), whole);
    assert!(budget.last_batch_pieces() >= 3);
}

fn rgb_column(part: &std::path::Path) -> Vec<Vec<f32>> {
    use arrow::array::{Array, Float32Array, ListArray};
    let file = std::fs::File::open(part).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
    let mut out = Vec::new();
    for batch in reader {
        let batch = batch.unwrap();
        let rgb = batch.column_by_name("rgb").unwrap().as_any().downcast_ref::<ListArray>().unwrap();
        for i in 0..rgb.len() {
            let v = rgb.value(i);
            out.push(v.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec());
        }
    }
    out
}

#[test]
fn render_stage_on_the_gpu_matches_the_cpu_and_falls_back_without_an_adapter() {
    if common::skip_gpu_tests() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let (p, out) = (p.to_str().unwrap(), dir.path().join("out"));
    let o = out.to_str().unwrap();
    common::ok(&common::unitedvln(&["run", p, "--out", o, "--device", "cpu"]));
    let part = out.join("renders/part-00000-of-00001.parquet");
    let cpu = rgb_column(&part);
    assert!(!cpu.is_empty());

    let log = common::ok(&common::unitedvln(&["render", p, "--out", o, "--force", "--device", "gpu"]));
    assert!(log.contains("splatting on GPU adapter"), "{log}");
    let gpu = rgb_column(&part);
    assert_eq!(cpu.len(), gpu.len());
    let mut flips = 0;
    for (a, b) in cpu.iter().zip(&gpu) {
        assert_eq!(a.len(), b.len());
        flips += a.iter().zip(b).filter(|(x, y)| (*x - *y).abs() > 1e-5).count();
    }
    let values: usize = cpu.iter().map(|v| v.len()).sum();
    assert!(flips <= values / 1000, "{flips} of {values} values differ by more than 1e-5");
    // The manifest says which adapter rendered the part.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("renders/_manifest.json")).unwrap()).unwrap();
    let device = &manifest["parts"]["part-00000-of-00001.parquet"]["device"];
    assert_eq!(device["device"], "gpu", "{manifest}");
    assert!(device["adapter"].as_str().is_some_and(|s| !s.is_empty()) && device["backend"].is_string(), "{device}");

    // No Vulkan driver at all: auto falls back to the CPU and says so; gpu is an error
    // that leaves the existing part alone.
    let no_driver = [("VK_ICD_FILENAMES", "/nonexistent"), ("VK_DRIVER_FILES", "/nonexistent")];
    let log = common::ok(&common::unitedvln_env(&["render", p, "--out", o, "--force", "--device", "auto"], &no_driver));
    assert!(log.contains("splatting on the CPU") && log.contains("no GPU adapter"), "{log}");
    assert_eq!(rgb_column(&part), cpu, "the CPU fallback renders the CPU's numbers");
    let before = std::fs::read(&part).unwrap();
    let r = common::unitedvln_env(&["render", p, "--out", o, "--force", "--device", "gpu"], &no_driver);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("no GPU adapter") && err.contains("--device cpu"), "{err}");
    assert_eq!(std::fs::read(&part).unwrap(), before);
}
