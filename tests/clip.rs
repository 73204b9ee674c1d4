//! The CLIP vision encoder and preprocessing against Hugging Face transformers
//! (tools/clip_golden.py): a tiny random CLIPVisionModelWithProjection with every tensor
//! perturbed, and CLIPImageProcessor on three images of different sizes and aspect ratios.

mod common;

use unitedvln::encoder::clip::{check_weights, l2_normalise, FORWARD_SLICE};
use unitedvln::encoder::preprocess::clip_preprocess;
use unitedvln::encoder::{ClipConfig, ClipOutput, ClipVision, Forward, PatchFeatures, Weights};
use unitedvln::gpu::DeviceChoice;

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/clip");

fn meta() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(format!("{DIR}/meta.json")).unwrap()).unwrap()
}

fn f32s(path: &str) -> Vec<f32> {
    std::fs::read(path).unwrap().chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

fn tiny() -> ClipConfig {
    ClipConfig { hidden: 64, intermediate: 128, layers: 2, heads: 4, patch: 16, image: 224, projection: 32 }
}

/// The same formula as input_batch() in tools/clip_golden.py.
fn input_batch(n: usize, size: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(n * 3 * size * size);
    for b in 0..n {
        for c in 0..3 {
            for i in 0..size {
                for j in 0..size {
                    let (bf, cf, fi, fj) = (b as f64, c as f64, i as f64, j as f64);
                    let x =
                        1.5 * (0.1 * fi + 0.07 * fj + cf + 0.5 * bf).sin() + 0.3 * (0.013 * fi * fj / 7.0 + cf).cos();
                    v.push(x as f32);
                }
            }
        }
    }
    v
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// The test batch of two images as a normalised NCHW .npy in `dir`.
fn write_input_npy(dir: &std::path::Path) -> std::path::PathBuf {
    let npy = dir.join("batch.npy");
    candle_core::Tensor::from_vec(input_batch(2, 224), (2, 3, 224, 224), &candle_core::Device::Cpu)
        .unwrap()
        .write_npy(&npy)
        .unwrap();
    npy
}

/// The embeddings `embed` wrote are transformers' normalised image_embeds of the tiny
/// model (within 1e-4); returns the file's batches.
fn assert_embeddings_match_transformers(out: &std::path::Path, what: &str) -> Vec<arrow::record_batch::RecordBatch> {
    use arrow::array::{Array, FixedSizeListArray, Float32Array};
    let b: Vec<_> = unitedvln::dataset::open_part(out, unitedvln::dataset::spec("embeddings").unwrap(), 16)
        .unwrap()
        .map(|b| b.unwrap())
        .collect();
    let emb = b[0].column_by_name("embedding").unwrap().as_any().downcast_ref::<FixedSizeListArray>().unwrap();
    let got = emb.values().as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec();
    let gold = f32s(&format!("{DIR}/outputs.bin"));
    for (g, w) in got.chunks(32).zip(gold[gold.len() - 64..].chunks(32)) {
        let n = w.iter().map(|v| v * v).sum::<f32>().sqrt();
        let w: Vec<f32> = w.iter().map(|v| v / n).collect();
        assert!(max_abs(g, &w) < 1e-4, "{what}: embeddings against transformers");
    }
    b
}

/// A forward of the tiny model over `input_batch(2, 224)` matches transformers' outputs
/// within 1e-4.
fn assert_matches_golden(out: &ClipOutput, what: &str) {
    let gold = f32s(&format!("{DIR}/outputs.bin"));
    let mut off = 0;
    for a in meta()["arrays"].as_array().unwrap() {
        let n: usize = a["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).product();
        let got = match a["name"].as_str().unwrap() {
            "last_hidden_state" => &out.last_hidden,
            "pooler_output" => &out.pooled,
            "image_embeds" => &out.image_embeds,
            other => panic!("unexpected array {other}"),
        };
        let got: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
        let err = max_abs(&got, &gold[off..off + n]);
        off += n;
        eprintln!("{what}, {}: max abs error {err:e}", a["name"]);
        assert!(err <= 1e-4, "{what} against transformers, {}: {err}", a["name"]);
    }
}

#[test]
fn tiny_model_matches_transformers() {
    let enc = ClipVision::load(&Weights::File(format!("{DIR}/model.safetensors").into()), &tiny()).unwrap();
    let x = enc.batch(input_batch(2, 224), 2).unwrap();
    let out = enc.forward(&x).unwrap();
    assert_matches_golden(&out, "CPU");
    let gold = f32s(&format!("{DIR}/outputs.bin"));
    // Normalised embeddings have unit length; the patch grid is the tokens after the class token.
    let e: Vec<f32> = l2_normalise(&out.image_embeds).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    for row in e.chunks(32) {
        assert!((row.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-5);
    }
    let grid = enc.patch_grid(&out, PatchFeatures::Hidden).unwrap();
    assert_eq!(grid.dims(), &[2, 14, 14, 64]);
    let g: Vec<f32> = grid.flatten_all().unwrap().to_vec1().unwrap();
    let lh = &gold[..2 * 197 * 64];
    // Patch (row 3, column 5) of image 1 is token 1 + 3·14 + 5.
    let tok = 1 + 3 * 14 + 5;
    assert!(
        max_abs(&g[(196 + 3 * 14 + 5) * 64..(196 + 3 * 14 + 6) * 64], &lh[(197 + tok) * 64..(197 + tok + 1) * 64])
            <= 1e-4
    );
    assert_eq!(enc.patch_grid(&out, PatchFeatures::Projected).unwrap().dims(), &[2, 14, 14, 32]);
}

#[test]
fn preprocessing_matches_clip_image_processor() {
    let m = meta();
    let gold = f32s(&format!("{DIR}/preprocess.bin"));
    let mut off = 0;
    for im in m["images"].as_array().unwrap() {
        let (w, h, k) = (
            im["width"].as_u64().unwrap() as usize,
            im["height"].as_u64().unwrap() as usize,
            im["seed"].as_u64().unwrap() as usize,
        );
        // The same procedural image as image() in tools/clip_golden.py.
        let mut img = vec![0u8; w * h * 3];
        for i in 0..h {
            for j in 0..w {
                for c in 0..3 {
                    img[(i * w + j) * 3 + c] =
                        ((i * 7 + j * 13 + c * 50 + (i * j + k) % 17 + 40 * ((i / 9 + j / 11) % 2)) % 256) as u8;
                }
            }
        }
        let ours = clip_preprocess(&img, w, h, 224);
        let n = 3 * 56 * 56;
        let want = &gold[off..off + n];
        off += n;
        // Every 4th pixel in each direction was stored.
        let mut worst = 0f32;
        for c in 0..3 {
            for i in 0..56 {
                for j in 0..56 {
                    let got = ours[(c * 224 + 4 * i) * 224 + 4 * j];
                    let diff = (got - want[(c * 56 + i) * 56 + j]).abs() * unitedvln::encoder::preprocess::CLIP_STD[c];
                    worst = worst.max(diff);
                }
            }
        }
        eprintln!("{w}x{h}: max difference {:.3}/255", worst * 255.0);
        assert!(worst <= 1.0 / 255.0 + 1e-6, "{w}x{h}: {worst}");
    }
}

#[test]
fn a_missing_or_misshapen_tensor_is_named() {
    use candle_core::{safetensors, Device, Tensor};
    let dir = tempfile::tempdir().unwrap();
    let src = format!("{DIR}/model.safetensors");
    let mut tensors = safetensors::load(&src, &Device::Cpu).unwrap();
    let name = "vision_model.encoder.layers.1.mlp.fc2.bias";
    tensors.remove(name);
    let p = dir.path().join("missing.safetensors");
    safetensors::save(&tensors, &p).unwrap();
    let err = check_weights(&p, &tiny()).unwrap_err().to_string();
    assert!(err.contains(name) && err.contains("missing.safetensors"), "{err}");
    assert!(ClipVision::load(&Weights::File(p.clone()), &tiny()).is_err());

    let mut tensors = safetensors::load(&src, &Device::Cpu).unwrap();
    tensors.insert(
        "vision_model.embeddings.class_embedding".into(),
        Tensor::zeros(63, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let p = dir.path().join("shape.safetensors");
    safetensors::save(&tensors, &p).unwrap();
    let err = check_weights(&p, &tiny()).unwrap_err().to_string();
    assert!(err.contains("class_embedding") && err.contains("shape (63), the configured model wants (64)"), "{err}");
}

#[test]
fn random_weights_are_seeded() {
    let a = ClipVision::load(&Weights::Random(3), &tiny()).unwrap();
    let b = ClipVision::load(&Weights::Random(3), &tiny()).unwrap();
    let c = ClipVision::load(&Weights::Random(4), &tiny()).unwrap();
    let x = a.batch(input_batch(1, 224), 1).unwrap();
    let f =
        |e: &ClipVision| -> Vec<f32> { e.forward(&x).unwrap().image_embeds.flatten_all().unwrap().to_vec1().unwrap() };
    assert_eq!(f(&a), f(&b));
    assert_ne!(f(&a), f(&c));
}

#[test]
fn embed_cli_matches_transformers_on_a_raw_batch() {
    use arrow::array::Array;
    let dir = tempfile::tempdir().unwrap();
    let npy = write_input_npy(dir.path());
    let cfg =
        r#"{"hidden": 64, "intermediate": 128, "layers": 2, "heads": 4, "patch": 16, "image": 224, "projection": 32}"#;
    for forward in ["fused", "reference"] {
        let out = dir.path().join(format!("e-{forward}.parquet"));
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_unitedvln"))
            .args([
                "embed",
                "--weights",
                &format!("{DIR}/model.safetensors"),
                "--config",
                cfg,
                "--raw-npy",
                npy.to_str().unwrap(),
                "--forward",
                forward,
                "--out",
                out.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let b = assert_embeddings_match_transformers(&out, forward);
        assert_eq!(b[0].column_by_name("patch_grid").unwrap().null_count(), 2);
    }
}

#[test]
fn sliced_forward_gives_the_same_bits_with_any_thread_count() {
    let enc = ClipVision::load(&Weights::Random(5), &tiny()).unwrap();
    let x = enc.batch(input_batch(5, 224), 5).unwrap();
    // slice: FORWARD_SLICE is what forward() does; 0 is one forward over the whole batch.
    let run = |threads: usize, slice: usize| -> Vec<Vec<f32>> {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let out = pool.install(|| enc.forward_sliced(&x, slice).unwrap());
        [&out.last_hidden, &out.pooled, &out.image_embeds].map(|t| t.flatten_all().unwrap().to_vec1().unwrap()).into()
    };
    let one = run(1, FORWARD_SLICE);
    assert_eq!(one, run(2, FORWARD_SLICE));
    assert_eq!(one, run(3, FORWARD_SLICE));
    // And it is the same model as one forward over the whole batch (up to rounding).
    let whole = run(1, 0);
    for (a, b) in one.iter().zip(&whole) {
        assert!(max_abs(a, b) <= 1e-5, "{}", max_abs(a, b));
    }
    // One forward over the whole batch, with its products and passes shared out over 1 or
    // 4 threads, is the same bits too.
    assert_eq!(whole, run(4, 0));
    assert_eq!(one[0].len(), 5 * 197 * 64);
}

/// Weights large enough that attention is far from uniform and GELU far from linear (the
/// HF-initialised σ = 0.02 leaves scores near zero, where a wrong scale or softmax hides).
fn strong_weights(cfg: &ClipConfig, seed: u64, path: &std::path::Path) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut tensors = std::collections::HashMap::new();
    for (name, shape) in cfg.tensor_shapes() {
        let n: usize = shape.iter().product();
        let gain = name.contains("norm") && name.ends_with("weight");
        let (base, scale) = if gain {
            (1.0, 0.2)
        } else if name.contains("_proj.weight") {
            (0.0, 0.25)
        } else {
            (0.0, 0.12)
        };
        let v: Vec<f32> = (0..n).map(|_| base + scale * (rng.random::<f32>() * 2.0 - 1.0) * 1.7).collect();
        tensors.insert(name, candle_core::Tensor::from_vec(v, shape, &candle_core::Device::Cpu).unwrap());
    }
    candle_core::safetensors::save(&tensors, path).unwrap();
}

#[test]
fn fused_forward_matches_candle_transformers() {
    let dir = tempfile::tempdir().unwrap();
    // ViT-tiny at 224² (197 tokens, head dim 16) and an odd shape: 26 tokens, head dim 24
    // (a scale that is not a power of two), rows that are not a multiple of the 16 lanes.
    let odd = ClipConfig { hidden: 96, intermediate: 200, layers: 3, heads: 4, patch: 16, image: 80, projection: 40 };
    for (k, (cfg, n)) in [(tiny(), 5usize), (odd, 4)].into_iter().enumerate() {
        let path = dir.path().join(format!("w{k}.safetensors"));
        strong_weights(&cfg, 11 + k as u64, &path);
        let weights = Weights::File(path);
        let fused = ClipVision::load_with(&weights, &cfg, Forward::Fused).unwrap();
        let reference = ClipVision::load_with(&weights, &cfg, Forward::Reference).unwrap();
        let x = fused.batch(input_batch(n, cfg.image), n).unwrap();
        let (a, b) = (fused.forward(&x).unwrap(), reference.forward(&x).unwrap());
        let (pa, pb) = (
            fused.patch_grid(&a, PatchFeatures::Projected).unwrap(),
            reference.patch_grid(&b, PatchFeatures::Projected).unwrap(),
        );
        for (name, ta, tb) in [
            ("last_hidden", &a.last_hidden, &b.last_hidden),
            ("pooled", &a.pooled, &b.pooled),
            ("image_embeds", &a.image_embeds, &b.image_embeds),
            ("projected patch grid", &pa, &pb),
        ] {
            assert_eq!(ta.dims(), tb.dims(), "{name}");
            let (va, vb): (Vec<f32>, Vec<f32>) =
                (ta.flatten_all().unwrap().to_vec1().unwrap(), tb.flatten_all().unwrap().to_vec1().unwrap());
            let big = vb.iter().fold(0f32, |m, v| m.max(v.abs()));
            let err = max_abs(&va, &vb);
            assert!(err <= 2e-5 * big.max(1.0), "config {k}, {name}: max abs {err} (values up to {big})");
        }
    }
}

#[test]
fn fused_exp_is_within_two_ulp() {
    use unitedvln::encoder::fused_ops::exp;
    let mut worst = 0f64;
    let steps = 2_000_000;
    for i in 0..=steps {
        let x = -86.6 + 175.3 * i as f64 / steps as f64;
        let (got, want) = (exp(x as f32) as f64, (x as f32 as f64).exp());
        worst = worst.max(((got - want) / want).abs());
    }
    // 2 ulp of a float is at most 2 · 2⁻²³ relative.
    assert!(worst <= 2.0 * f32::EPSILON as f64, "worst relative error {worst:e}");
    assert_eq!(exp(0.0), 1.0);
    assert_eq!(exp(1000.0), f32::INFINITY);
    assert!(exp(-1000.0) > 0.0 && exp(-1000.0) < 2.5e-38);
    assert!(exp(88.7).is_finite() && exp(88.8) == f32::INFINITY);
    assert!(exp(f32::NAN).is_nan());
}

#[test]
fn autograd_forward_matches_transformers_and_its_gradient_finite_differences() {
    use candle_core::{DType, Device, Tensor, Var};
    // The Hugging Face golden outputs, through the differentiable tower.
    let m = meta();
    let weights = Weights::File(format!("{DIR}/model.safetensors").into());
    let enc = ClipVision::load_with(&weights, &tiny(), Forward::Autograd).unwrap();
    let out = enc.forward(&enc.batch(input_batch(2, 224), 2).unwrap()).unwrap();
    let gold = f32s(&format!("{DIR}/outputs.bin"));
    let mut off = 0;
    for a in m["arrays"].as_array().unwrap() {
        let n: usize = a["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).product();
        let got = match a["name"].as_str().unwrap() {
            "last_hidden_state" => &out.last_hidden,
            "pooler_output" => &out.pooled,
            "image_embeds" => &out.image_embeds,
            other => panic!("unexpected array {other}"),
        };
        let err = max_abs(&got.flatten_all().unwrap().to_vec1::<f32>().unwrap(), &gold[off..off + n]);
        off += n;
        assert!(err <= 1e-4, "{}: {err}", a["name"]);
    }
    // Gradients reach the pixels (candle-transformers' forward gives none: its LayerNorm op
    // has no backward), and agree with central differences in f64.
    let dir = tempfile::tempdir().unwrap();
    let cfg = ClipConfig { hidden: 24, intermediate: 40, layers: 2, heads: 3, patch: 8, image: 16, projection: 8 };
    let path = dir.path().join("w.safetensors");
    strong_weights(&cfg, 5, &path);
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let vb = candle_nn::VarBuilder::from_tensors(tensors, DType::F64, &Device::Cpu);
    let tower = unitedvln::encoder::autograd_tower::AutogradTower::new(vb.pp("vision_model"), &cfg).unwrap();
    let x: Vec<f64> = input_batch(1, 16).into_iter().map(f64::from).collect();
    let probe: Vec<f64> = (0..3 * 24).map(|i| ((i * 7 % 11) as f64 - 5.0) / 5.0).collect();
    let probe = Tensor::from_vec(probe, (3, 24), &Device::Cpu).unwrap();
    let loss = |px: &Tensor| -> Tensor {
        let (h, pooled) = tower.forward(px).unwrap();
        // The class token, a patch token and the pooled output.
        let rows = Tensor::cat(&[h.get(0).unwrap().narrow(0, 0, 2).unwrap(), pooled], 0).unwrap();
        (rows * &probe).unwrap().sum_all().unwrap()
    };
    let px = Var::from_tensor(&Tensor::from_vec(x.clone(), (1, 3, 16, 16), &Device::Cpu).unwrap()).unwrap();
    let grad = loss(px.as_tensor()).backward().unwrap().get(px.as_tensor()).expect("a gradient").clone();
    let grad: Vec<f64> = grad.flatten_all().unwrap().to_vec1().unwrap();
    let h = 1e-5;
    for k in [0usize, 37, 300, 511, 767] {
        let at = |d: f64| {
            let mut y = x.clone();
            y[k] += d;
            loss(&Tensor::from_vec(y, (1, 3, 16, 16), &Device::Cpu).unwrap()).to_scalar::<f64>().unwrap()
        };
        let numeric = (at(h) - at(-h)) / (2.0 * h);
        assert!((grad[k] - numeric).abs() <= 1e-6 * (1.0 + numeric.abs()), "pixel {k}: {} vs {numeric}", grad[k]);
    }
}

/// Every output of a forward, the projected patch grid included, flattened.
fn outputs(enc: &ClipVision, out: &ClipOutput) -> Vec<(&'static str, Vec<f32>)> {
    let flat = |t: &candle_core::Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    vec![
        ("last_hidden", flat(&out.last_hidden)),
        ("pooled", flat(&out.pooled)),
        ("image_embeds", flat(&out.image_embeds)),
        ("projected patch grid", flat(&enc.patch_grid(out, PatchFeatures::Projected).unwrap())),
    ]
}

/// GPU against CPU within 1e-4 of each output's scale (its largest magnitude, at least 1).
fn assert_close(what: &str, gpu: &[(&str, Vec<f32>)], cpu: &[(&str, Vec<f32>)]) {
    for ((name, a), (_, b)) in gpu.iter().zip(cpu) {
        let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
        let err = max_abs(a, b);
        eprintln!("{what}, {name}: max abs {err:e}, scale {scale}");
        assert!(err <= 1e-4 * scale, "{what}, {name}: max abs {err} against a scale of {scale}");
    }
}

#[test]
fn gpu_tower_matches_transformers_and_the_fused_cpu_forward() {
    if common::skip_gpu_tests() {
        return;
    }
    // transformers' golden outputs of the tiny model.
    let golden = Weights::File(format!("{DIR}/model.safetensors").into());
    let gpu = ClipVision::load_on(&golden, &tiny(), DeviceChoice::Gpu).unwrap();
    assert_eq!(gpu.describe_device()["device"], "gpu");
    let out = gpu.forward(&gpu.batch(input_batch(2, 224), 2).unwrap()).unwrap();
    assert_matches_golden(&out, "GPU");

    // Weights that make attention far from uniform, on ViT-tiny at 224² and on an odd
    // shape (26 tokens, head dim 24, rows not a multiple of the 64-row tile).
    let dir = tempfile::tempdir().unwrap();
    let odd = ClipConfig { hidden: 96, intermediate: 200, layers: 3, heads: 4, patch: 16, image: 80, projection: 40 };
    for (k, (cfg, n)) in [(tiny(), 5usize), (odd, 7)].into_iter().enumerate() {
        let path = dir.path().join(format!("w{k}.safetensors"));
        strong_weights(&cfg, 21 + k as u64, &path);
        let weights = Weights::File(path);
        let cpu = ClipVision::load_on(&weights, &cfg, DeviceChoice::Cpu).unwrap();
        assert_eq!(cpu.describe_device(), serde_json::json!({ "device": "cpu" }));
        let mut gpu = ClipVision::load_on(&weights, &cfg, DeviceChoice::Gpu).unwrap();
        let x = cpu.batch(input_batch(n, cfg.image), n).unwrap();
        let want = outputs(&cpu, &cpu.forward(&x).unwrap());
        let got = outputs(&gpu, &gpu.forward(&x).unwrap());
        assert_close(&format!("config {k}"), &got, &want);
        // The same bits on a second run, and when the batch is cut into submissions of 2
        // images (the last one short).
        assert_eq!(outputs(&gpu, &gpu.forward(&x).unwrap()), got, "config {k}: a second run");
        gpu.limit_gpu_chunk(2);
        assert_eq!(outputs(&gpu, &gpu.forward(&x).unwrap()), got, "config {k}: submissions of 2 images");
    }
}

#[test]
fn gpu_tower_matches_the_cpu_at_full_size() {
    if common::skip_gpu_tests() {
        return;
    }
    use rand::{Rng, SeedableRng};
    // ViT-B/16 with weights scaled by fan-in (q and k twice as large, so attention logits
    // spread over several units and softmax is far from uniform).
    let cfg = ClipConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut tensors = std::collections::HashMap::new();
    for (name, shape) in cfg.tensor_shapes() {
        let n: usize = shape.iter().product();
        let fan_in = if shape.len() >= 2 { shape[1..].iter().product::<usize>() } else { 1 } as f32;
        let (base, std) = if name.contains("norm") && name.ends_with("weight") {
            (1.0, 0.1)
        } else if shape.len() == 1 || name.contains("position_embedding") {
            (0.0, 0.1)
        } else if name.contains("q_proj") || name.contains("k_proj") {
            (0.0, 2.0 / fan_in.sqrt())
        } else {
            (0.0, 1.0 / fan_in.sqrt())
        };
        let v: Vec<f32> = (0..n).map(|_| base + std * 3f32.sqrt() * (rng.random::<f32>() * 2.0 - 1.0)).collect();
        tensors.insert(name, candle_core::Tensor::from_vec(v, shape, &candle_core::Device::Cpu).unwrap());
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("vit-b16.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    drop(tensors);
    let weights = Weights::File(path);
    let cpu = ClipVision::load_on(&weights, &cfg, DeviceChoice::Cpu).unwrap();
    // One image: lavapipe takes minutes per full-size image.
    let x = cpu.batch(input_batch(1, 224), 1).unwrap();
    let want = outputs(&cpu, &cpu.forward(&x).unwrap());
    drop(cpu);
    let gpu = ClipVision::load_on(&weights, &cfg, DeviceChoice::Gpu).unwrap();
    assert_close("ViT-B/16", &outputs(&gpu, &gpu.forward(&x).unwrap()), &want);
}

#[test]
fn embed_and_encode_run_on_the_gpu_when_asked() {
    if common::skip_gpu_tests() {
        return;
    }
    use arrow::array::{Array, FixedSizeListArray, Float32Array};
    let dir = tempfile::tempdir().unwrap();
    let npy = write_input_npy(dir.path());
    let cfg =
        r#"{"hidden": 64, "intermediate": 128, "layers": 2, "heads": 4, "patch": 16, "image": 224, "projection": 32}"#;
    let weights = format!("{DIR}/model.safetensors");
    let embed = |extra: &[&str], out: &std::path::Path| {
        let mut args =
            vec!["embed", "--weights", &weights, "--config", cfg, "--raw-npy", npy.to_str().unwrap(), "--out"];
        args.push(out.to_str().unwrap());
        args.extend_from_slice(extra);
        common::unitedvln(&args)
    };
    let out = dir.path().join("gpu.parquet");
    let log = common::ok(&embed(&["--device", "gpu"], &out));
    assert!(log.contains("encoding on GPU adapter"), "{log}");
    assert_embeddings_match_transformers(&out, "--device gpu");
    // Only the fused forward has a GPU path; asking for another on the GPU is refused.
    let r = embed(&["--device", "gpu", "--forward", "reference"], &dir.path().join("no.parquet"));
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("--forward reference runs on the CPU"), "{err}");
    assert!(!dir.path().join("no.parquet").exists());

    // The encode stage: `--device gpu` encodes on the adapter, the manifest says so, and
    // the features are the CPU's within 1e-4 of their scale.
    let toml = common::TINY.replace(
        r#"stages = ["episodes", "simulate", "project", "encode", "stq", "gaussians", "render", "quality", "targets"]"#,
        r#"stages = ["episodes", "simulate", "project", "encode"]"#,
    );
    assert_ne!(toml, common::TINY, "data_samples/tiny.toml's stages line moved");
    let p = common::write_pipeline(dir.path(), "tiny.toml", &toml);
    let (p, root) = (p.to_str().unwrap(), dir.path().join("out"));
    let o = root.to_str().unwrap();
    common::ok(&common::unitedvln(&["run", p, "--out", o, "--device", "cpu"]));
    let part = root.join("feature_cloud/part-00000-of-00001.parquet");
    let features = |part: &std::path::Path| -> Vec<f32> {
        let file = std::fs::File::open(part).unwrap();
        let reader =
            parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
        let mut v = Vec::new();
        for batch in reader {
            let batch = batch.unwrap();
            let f = batch.column_by_name("feature").unwrap().as_any().downcast_ref::<FixedSizeListArray>().unwrap();
            v.extend_from_slice(f.values().as_any().downcast_ref::<Float32Array>().unwrap().values());
        }
        v
    };
    let cpu = features(&part);
    assert!(!cpu.is_empty());
    let log = common::ok(&common::unitedvln(&["encode", p, "--out", o, "--force", "--device", "gpu"]));
    assert!(log.contains("encoding on GPU adapter"), "{log}");
    let gpu = features(&part);
    let scale = cpu.iter().fold(1f32, |m, v| m.max(v.abs()));
    assert!(max_abs(&gpu, &cpu) <= 1e-4 * scale, "encode on the GPU: {} against {scale}", max_abs(&gpu, &cpu));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("feature_cloud/_manifest.json")).unwrap()).unwrap();
    let device = &manifest["parts"]["part-00000-of-00001.parquet"]["device"];
    assert_eq!(device["device"], "gpu", "{manifest}");
    // No Vulkan driver: auto falls back to the CPU (the CPU's own bytes), and gpu is
    // refused before anything runs.
    let no_driver = [("VK_ICD_FILENAMES", "/nonexistent"), ("VK_DRIVER_FILES", "/nonexistent")];
    let log = common::ok(&common::unitedvln_env(&["encode", p, "--out", o, "--force", "--device", "auto"], &no_driver));
    assert!(log.contains("encoding on the CPU"), "{log}");
    assert_eq!(features(&part), cpu);
    let r = common::unitedvln_env(&["encode", p, "--out", o, "--force", "--device", "gpu"], &no_driver);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("encoder.device = gpu") && err.contains("no GPU adapter"), "{err}");
}
