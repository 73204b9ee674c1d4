//! The learned Gaussian model (src/gaussians/learned): the discrete steps against brute force,
//! the heads' ranges, gradients (autograd on every weight, and against f64 central finite
//! differences), checkpoints and the seeded initialisation.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use unitedvln::gaussians::learned::heads::{activate_opacities, activate_scales, normalise_quaternions};
use unitedvln::gaussians::learned::pcd_unet::{ball_query, farthest_point_sample, three_nn_interpolation};
use unitedvln::gaussians::learned::{
    load_checkpoint, model_varmap, random_tensors, save_checkpoint, GaussianModel, HeadsConfig, LearnedInitialiser,
    ModelConfig, ModelWeights, PcdUnetConfig, SaLevel, CONFIG_METADATA_KEY,
};
use unitedvln::gaussians::GaussianInitialiser;
use unitedvln::render::splat::op::splat_render;
use unitedvln::render::splat::{SplatCamera, SplatSettings};

fn cloud(n: usize, seed: u64) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let xyz = (0..n).map(|_| [0, 1, 2].map(|_| rng.random::<f32>() * 2.0 - 1.0)).collect();
    let rgb = (0..n).map(|_| [0, 1, 2].map(|_| rng.random::<f32>())).collect();
    (xyz, rgb)
}

fn tensor(rows: &[[f32; 3]], dtype: DType) -> Tensor {
    Tensor::from_vec(rows.iter().flatten().copied().collect::<Vec<f32>>(), (rows.len(), 3), &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// Two levels, widths of 4 and 8, GroupNorm(2): runs in milliseconds.
fn tiny() -> ModelConfig {
    ModelConfig {
        unet: PcdUnetConfig {
            sa: vec![
                SaLevel { npoint_ratio: 0.25, radius: 0.5, neighbours: 8, mlp: vec![4, 8] },
                SaLevel { npoint_ratio: 0.5, radius: 1.0, neighbours: 6, mlp: vec![8] },
            ],
            fp: vec![vec![8], vec![8, 4]],
            groups: 2,
            descriptor: 6,
            xyz_features: false,
        },
        heads: HeadsConfig { hidden: 4, scale_min: 0.01, scale_max: 0.3 },
    }
}

fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    dx * dx + dy * dy + dz * dz
}

#[test]
fn farthest_point_sampling_matches_a_brute_force_loop() {
    let (mut xyz, _) = cloud(300, 1);
    // Duplicates: the sampler must not take the same point twice, and ties go to the lower index.
    xyz[10] = xyz[5];
    xyz[200] = xyz[5];
    for m in [1, 7, 64, 300] {
        let got = farthest_point_sample(&xyz, m);
        let mut taken = vec![false; xyz.len()];
        let mut want = vec![0u32];
        taken[0] = true;
        while want.len() < m {
            let mut best = (f32::NEG_INFINITY, 0usize);
            for (i, p) in xyz.iter().enumerate() {
                if taken[i] {
                    continue;
                }
                let d = want.iter().map(|&j| d2(p, &xyz[j as usize])).fold(f32::INFINITY, f32::min);
                if d > best.0 {
                    best = (d, i);
                }
            }
            taken[best.1] = true;
            want.push(best.1 as u32);
        }
        assert_eq!(got, want, "FPS of {m} points");
    }
    // Many KD leaves: random points, and a lattice full of exact ties (lowest index wins).
    let (random, _) = cloud(40_000, 2);
    let lattice: Vec<[f32; 3]> =
        (0..4000).map(|i| [(i % 20) as f32 * 0.1, ((i / 20) % 20) as f32 * 0.1, (i / 400) as f32 * 0.1]).collect();
    for (what, big, m) in [("random", &random, 300), ("lattice", &lattice, 1500)] {
        let got = farthest_point_sample(big, m);
        let mut dist = vec![f32::INFINITY; big.len()];
        let mut want = vec![0usize];
        while want.len() < m {
            let last = *want.last().unwrap();
            dist[last] = -1.0;
            let mut best = (f32::NEG_INFINITY, 0);
            for (i, p) in big.iter().enumerate() {
                if dist[i] >= 0.0 {
                    dist[i] = dist[i].min(d2(p, &big[last]));
                }
                if dist[i] > best.0 {
                    best = (dist[i], i);
                }
            }
            want.push(best.1);
        }
        assert_eq!(got, want.iter().map(|&i| i as u32).collect::<Vec<_>>(), "{what}");
    }
}

#[test]
fn ball_query_matches_brute_force() {
    let (xyz, _) = cloud(400, 3);
    let centres: Vec<[f32; 3]> = farthest_point_sample(&xyz, 50).iter().map(|&i| xyz[i as usize]).collect();
    let (r, k) = (0.3f32, 8usize);
    let got = ball_query(&xyz, &centres, r, k).unwrap();
    let mut short = 0;
    for (c, centre) in centres.iter().enumerate() {
        let mut within: Vec<(f32, u32)> =
            xyz.iter().enumerate().map(|(i, p)| (d2(centre, p), i as u32)).filter(|&(d, _)| d <= r * r).collect();
        within.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        within.truncate(k);
        let n = within.len();
        short += (n < k) as usize;
        let slots = &got.index[c * k..(c + 1) * k];
        let valid = &got.valid[c * k..(c + 1) * k];
        for s in 0..k {
            if s < n {
                assert_eq!((slots[s], valid[s]), (within[s].1, true), "centre {c} slot {s}");
            } else {
                assert_eq!((slots[s], valid[s]), (within[0].1, false), "centre {c} padding slot {s}");
            }
        }
    }
    assert!(short > 0 && short < centres.len(), "the test wants both full and padded groups, {short} padded");
}

#[test]
fn three_nn_interpolation_matches_brute_force() {
    let (known, _) = cloud(60, 4);
    let (queries, _) = cloud(300, 5);
    let mut queries = queries;
    queries[0] = known[7]; // at a known point: its weight is ~1
    let got = three_nn_interpolation(&known, &queries, 3).unwrap();
    assert_eq!(got.k, 3);
    for (q, p) in queries.iter().enumerate() {
        let mut all: Vec<(f32, u32)> = known.iter().enumerate().map(|(i, k)| (d2(p, k), i as u32)).collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let recip: Vec<f64> = all[..3].iter().map(|&(d, _)| 1.0 / (d as f64).clamp(1e-10, 1e10)).collect();
        let total: f64 = recip.iter().sum();
        for s in 0..3 {
            assert_eq!(got.index[q * 3 + s], all[s].1, "query {q} slot {s}");
            let w = recip[s] / total;
            assert!((got.weight[q * 3 + s] - w).abs() < 1e-12, "query {q} slot {s}: {} vs {w}", got.weight[q * 3 + s]);
        }
    }
    assert!(got.weight[0] > 1.0 - 1e-6);
    // Fewer known points than 3.
    let two = three_nn_interpolation(&known[..2], &queries, 3).unwrap();
    assert_eq!(two.k, 2);
    assert!(two.weight.chunks(2).all(|w| (w[0] + w[1] - 1.0).abs() < 1e-12));
}

fn rows(t: &Tensor) -> Vec<Vec<f32>> {
    t.to_dtype(DType::F32).unwrap().to_vec2().unwrap()
}

fn check_ranges(quats: &Tensor, scales: &Tensor, opacities: &Tensor, cfg: &HeadsConfig) {
    for q in rows(quats) {
        let n = q.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt();
        assert!((n - 1.0).abs() < 1e-6, "quaternion {q:?} has length {n}");
    }
    for s in rows(scales).into_iter().flatten() {
        assert!(s >= cfg.scale_min && s <= cfg.scale_max, "scale {s} outside [{}, {}]", cfg.scale_min, cfg.scale_max);
    }
    for o in rows(opacities).into_iter().flatten() {
        assert!(o > 0.0 && o < 1.0, "opacity {o} not in (0, 1)");
    }
}

#[test]
fn heads_stay_in_range_even_for_extreme_inputs() {
    let cfg = HeadsConfig::default();
    let dev = Device::Cpu;
    let extremes = [0.0f32, 1e-30, -1e-30, 1.0, -1.0, 40.0, -40.0, 1e4, -1e4, 1e30, -1e30, f32::MAX, -f32::MAX];
    let mut raw_q = vec![0.0f32; 4]; // an all-zero row: identity
    for (i, &a) in extremes.iter().enumerate() {
        for (j, &b) in extremes.iter().enumerate() {
            raw_q.extend([a, b, extremes[(i + j) % extremes.len()], 0.5]);
        }
    }
    raw_q.extend([1e-30, 0.0, 0.0, 0.0]);
    let rq = Tensor::from_vec(raw_q.clone(), (raw_q.len() / 4, 4), &dev).unwrap();
    let raw: Vec<f32> = extremes.iter().flat_map(|&a| [a, -a, a * 0.5]).collect();
    let rs = Tensor::from_vec(raw.clone(), (extremes.len(), 3), &dev).unwrap();
    let ro = Tensor::from_vec(raw.clone(), (raw.len(), 1), &dev).unwrap();
    let q = normalise_quaternions(&rq).unwrap();
    let s = activate_scales(&rs, cfg.scale_min, cfg.scale_max).unwrap();
    let o = activate_opacities(&ro).unwrap();
    check_ranges(&q, &s, &o, &cfg);
    assert_eq!(rows(&q)[0], vec![1.0, 0.0, 0.0, 0.0], "a zero row is the identity rotation");
    let last = rows(&q).pop().unwrap();
    assert_eq!(last, vec![1.0, 0.0, 0.0, 0.0]);
    // The clamps are the configured bounds exactly, and the middle is untouched.
    let sv = rows(&s);
    assert!(sv.iter().flatten().any(|&v| v == cfg.scale_min) && sv.iter().flatten().any(|&v| v == cfg.scale_max));
    assert!((sv[3][0] - 1f32.exp().clamp(cfg.scale_min, cfg.scale_max)).abs() < 1e-7);
    let ov = rows(&o);
    assert!((ov[0][0] - 0.5).abs() < 1e-7);

    // Through a whole model whose head weights are blown up: outputs far outside any sane
    // range before the activations, in range after.
    let config = tiny();
    let varmap = model_varmap(&ModelWeights::Random(3), &config, DType::F32, &dev).unwrap();
    for (name, var) in varmap.data().lock().unwrap().iter() {
        if name.starts_with("heads.") && name.ends_with("fc2.weight") {
            var.set(&(var.as_tensor() * 1e6).unwrap()).unwrap();
        }
    }
    let model = GaussianModel::new(&config, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
    let (xyz, rgb) = cloud(200, 6);
    let out = model.forward(&tensor(&xyz, DType::F32), &tensor(&rgb, DType::F32)).unwrap();
    check_ranges(&out.quats, &out.scales, &out.opacities, &config.heads);
    let sv: Vec<f32> = rows(&out.scales).into_iter().flatten().collect();
    assert!(sv.contains(&config.heads.scale_min) && sv.contains(&config.heads.scale_max), "scales clamp both ways");
}

#[test]
fn outputs_have_the_documented_shapes_and_pack_for_the_splatter() {
    let config = tiny();
    let dev = Device::Cpu;
    let (model, _vm) = GaussianModel::load(&ModelWeights::Random(1), &config, DType::F32, &dev).unwrap();
    let (xyz, rgb) = cloud(137, 7);
    let (x, c) = (tensor(&xyz, DType::F32), tensor(&rgb, DType::F32));
    let out = model.forward(&x, &c).unwrap();
    assert_eq!(out.descriptor.dims(), &[137, 6]);
    assert_eq!(out.quats.dims(), &[137, 4]);
    assert_eq!(out.scales.dims(), &[137, 3]);
    assert_eq!(out.opacities.dims(), &[137, 1]);
    let image = model.packed_image_gaussians(&x, &c, &out).unwrap();
    let feature = model.packed_feature_gaussians(&x, &out).unwrap();
    assert_eq!(image.dims(), &[137, 14]);
    assert_eq!(feature.dims(), &[137, 17]);
    let im = rows(&image);
    let q = rows(&out.quats);
    let d = rows(&out.descriptor);
    for i in [0, 50, 136] {
        assert_eq!(&im[i][..3], &xyz[i][..], "means are the primitive positions");
        assert_eq!(&im[i][3..7], &q[i][..]);
        assert_eq!(&im[i][11..], &rgb[i][..], "image Gaussians carry the primitive colour");
        assert_eq!(&rows(&feature)[i][11..], &d[i][..], "feature Gaussians carry the descriptor");
    }
    // A wrong rgb shape is refused in words.
    let bad = Tensor::zeros((137, 4), DType::F32, &dev).unwrap();
    let e = model.forward(&x, &bad).unwrap_err().to_string();
    assert!(e.contains("N × 3") && e.contains("(137, 4)"), "{e}");
    let mut nan = xyz.clone();
    nan[40][1] = f32::NAN;
    let e = model.forward(&tensor(&nan, DType::F32), &c).unwrap_err().to_string();
    assert!(e.contains("input point 40 is not finite"), "{e}");
}

#[test]
fn every_weight_gets_a_gradient_even_through_the_splatter() {
    let config = tiny();
    let dev = Device::Cpu;
    let (model, varmap) = GaussianModel::load(&ModelWeights::Random(11), &config, DType::F32, &dev).unwrap();
    let (xyz, rgb) = cloud(300, 8);
    let (x, c) = (tensor(&xyz, DType::F32), tensor(&rgb, DType::F32));
    let out = model.forward(&x, &c).unwrap();
    // Image and feature Gaussians rendered, so the loss reaches the heads through the splatter.
    let cam = SplatCamera {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0, 0.0, 3.0],
        fx: 24.0,
        fy: 24.0,
        cx: 16.0,
        cy: 16.0,
        width: 32,
        height: 32,
    };
    let settings = SplatSettings::default();
    let img = splat_render(&model.packed_image_gaussians(&x, &c, &out).unwrap(), &cam, &settings).unwrap();
    let feat = splat_render(&model.packed_feature_gaussians(&x, &out).unwrap(), &cam, &settings).unwrap();
    let target = Tensor::full(0.3f32, img.dims(), &dev).unwrap();
    let loss = (img - target).unwrap().sqr().unwrap().sum_all().unwrap();
    let loss = (loss + feat.sqr().unwrap().sum_all().unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap();
    assert_eq!(vars.len(), config.tensor_shapes().len());
    for (name, _) in config.tensor_shapes() {
        let g = grads.get(vars[&name].as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let total: f32 = g.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(total > 0.0 && total.is_finite(), "{name}: gradient magnitude {total}");
    }
}

/// A fixed random linear functional of every output.
fn probe_loss(model: &GaussianModel, x: &Tensor, c: &Tensor) -> Tensor {
    let out = model.forward(x, c).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let mut total = Tensor::zeros((), DType::F64, &Device::Cpu).unwrap();
    for t in [&out.descriptor, &out.quats, &out.scales, &out.opacities] {
        let w: Vec<f64> = (0..t.elem_count()).map(|_| rng.random::<f64>() - 0.5).collect();
        let w = Tensor::from_vec(w, t.dims(), &Device::Cpu).unwrap();
        total = (total + (t * w).unwrap().sum_all().unwrap()).unwrap();
    }
    total
}

#[test]
fn gradients_match_f64_central_finite_differences() {
    let config = tiny();
    let dev = Device::Cpu;
    let (model, varmap) = GaussianModel::load(&ModelWeights::Random(5), &config, DType::F64, &dev).unwrap();
    let (xyz, rgb) = cloud(160, 9);
    let (x, c) = (tensor(&xyz, DType::F64), tensor(&rgb, DType::F64));
    let grads = probe_loss(&model, &x, &c).backward().unwrap();
    let var = |name: &str| -> Var { varmap.data().lock().unwrap()[name].clone() };
    let h = 1e-6;
    let mut checked = 0;
    for (name, at) in [
        ("unet.sa.0.mlp.0.weight", [1usize, 2]),
        ("unet.sa.1.mlp.0.norm.weight", [0, 3]),
        ("unet.fp.0.mlp.0.weight", [2, 5]),
        ("unet.fp.1.mlp.1.bias", [0, 1]),
        ("unet.out.weight", [3, 1]),
        ("heads.scale.fc1.weight", [1, 4]),
        ("heads.rotation.fc2.weight", [2, 3]),
        ("heads.opacity.fc1.bias", [0, 2]),
    ] {
        let v = var(name);
        let base = v.as_tensor().copy().unwrap();
        let flat: Vec<f64> = base.flatten_all().unwrap().to_vec1().unwrap();
        let k = if base.rank() == 2 { at[0] * base.dim(1).unwrap() + at[1] } else { at[1] };
        let analytic: f64 = grads.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()[k];
        let eval = |delta: f64| -> f64 {
            let mut p = flat.clone();
            p[k] += delta;
            v.set(&Tensor::from_vec(p, base.dims(), &dev).unwrap()).unwrap();
            probe_loss(&model, &x, &c).to_scalar::<f64>().unwrap()
        };
        let numeric = (eval(h) - eval(-h)) / (2.0 * h);
        v.set(&base).unwrap();
        let err = (analytic - numeric).abs();
        assert!(
            err <= 1e-6 * analytic.abs().max(1e-3),
            "{name}[{k}]: autograd {analytic:e}, finite differences {numeric:e}"
        );
        checked += (analytic.abs() > 1e-4) as usize;
    }
    assert!(checked >= 6, "only {checked} of the gradients checked are away from zero");
}

fn write_raw(path: &Path, tensors: &HashMap<String, Tensor>, meta: Option<String>) {
    let owned: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, t)| {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            (n.clone(), t.dims().to_vec(), v.iter().flat_map(|x| x.to_le_bytes()).collect())
        })
        .collect();
    let views: Vec<(&str, safetensors::tensor::TensorView)> = owned
        .iter()
        .map(|(n, s, b)| {
            (n.as_str(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).unwrap())
        })
        .collect();
    let meta = meta.map(|m| HashMap::from([(CONFIG_METADATA_KEY.to_string(), m)]));
    std::fs::write(path, safetensors::serialize(views, meta).unwrap()).unwrap();
}

#[test]
fn checkpoints_with_a_missing_or_mis_shaped_tensor_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let config = tiny();
    let good = random_tensors(&config, 1, &Device::Cpu).unwrap();

    let mut missing = good.clone();
    missing.remove("heads.scale.fc1.bias");
    let p = dir.path().join("missing.safetensors");
    write_raw(&p, &missing, Some(config.to_json()));
    let e = format!("{:#}", load_checkpoint(&p, &config).unwrap_err());
    assert!(e.contains("missing tensor 'heads.scale.fc1.bias'") && e.contains("missing.safetensors"), "{e}");
    assert!(e.contains("(4)"), "the wanted shape is named: {e}");

    let mut misshaped = good.clone();
    misshaped.insert("unet.sa.0.mlp.0.weight".into(), Tensor::zeros((4, 7), DType::F32, &Device::Cpu).unwrap());
    let p = dir.path().join("misshaped.safetensors");
    write_raw(&p, &misshaped, Some(config.to_json()));
    let e = format!("{:#}", load_checkpoint(&p, &config).unwrap_err());
    assert!(
        e.contains("tensor 'unet.sa.0.mlp.0.weight' has shape (4, 7), the model config wants (4, 6)")
            && e.contains("misshaped.safetensors"),
        "{e}"
    );

    let mut extra = good.clone();
    extra.insert("unet.sa.9.mlp.0.bias".into(), Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap());
    let p = dir.path().join("extra.safetensors");
    write_raw(&p, &extra, Some(config.to_json()));
    let e = format!("{:#}", load_checkpoint(&p, &config).unwrap_err());
    assert!(e.contains("'unet.sa.9.mlp.0.bias' is not part of the configured model"), "{e}");

    let p = dir.path().join("nometa.safetensors");
    write_raw(&p, &good, None);
    let e = format!("{:#}", load_checkpoint(&p, &config).unwrap_err());
    assert!(e.contains(CONFIG_METADATA_KEY) && e.contains("nometa.safetensors"), "{e}");

    // A checkpoint of another config: the first tensor that does not fit, and the setting.
    let varmap = model_varmap(&ModelWeights::Random(2), &config, DType::F32, &Device::Cpu).unwrap();
    let p = dir.path().join("tiny.safetensors");
    save_checkpoint(&p, &config, &varmap).unwrap();
    let mut wider = config.clone();
    wider.unet.sa[1].mlp = vec![10];
    let e = format!("{:#}", load_checkpoint(&p, &wider).unwrap_err());
    assert!(
        e.contains("tensor 'unet.sa.1.mlp.0.weight' has shape (8, 11), the model config wants (10, 11)")
            && e.contains("unet.sa[1].mlp[0]: 8 in the file, 10 wanted"),
        "{e}"
    );
    // Same tensors, a different radius: only the metadata can tell.
    let mut radius = config.clone();
    radius.unet.sa[0].radius = 0.25;
    let e = format!("{:#}", load_checkpoint(&p, &radius).unwrap_err());
    assert!(e.contains("unet.sa[0].radius: 0.5 in the file, 0.25 wanted") && e.contains("tiny.safetensors"), "{e}");
    assert!(load_checkpoint(&p, &config).is_ok());
}

#[test]
fn save_and_load_give_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let config = tiny();
    let dev = Device::Cpu;
    let (model, varmap) = GaussianModel::load(&ModelWeights::Random(21), &config, DType::F32, &dev).unwrap();
    // Move the weights off their initialisation, so the round trip is not of the seed alone.
    for (_, v) in varmap.data().lock().unwrap().iter() {
        v.set(&(v.as_tensor() * 1.37).unwrap().sin().unwrap()).unwrap();
    }
    let p = dir.path().join("model.safetensors");
    save_checkpoint(&p, &config, &varmap).unwrap();
    let weights = ModelWeights::parse(p.to_str().unwrap()).unwrap();
    let (loaded, _) = GaussianModel::load(&weights, &config, DType::F32, &dev).unwrap();
    let (xyz, rgb) = cloud(250, 10);
    let (x, c) = (tensor(&xyz, DType::F32), tensor(&rgb, DType::F32));
    let a = model.forward(&x, &c).unwrap();
    let b = loaded.forward(&x, &c).unwrap();
    for (u, v) in
        [(&a.descriptor, &b.descriptor), (&a.quats, &b.quats), (&a.scales, &b.scales), (&a.opacities, &b.opacities)]
    {
        let (u, v): (Vec<f32>, Vec<f32>) =
            (u.flatten_all().unwrap().to_vec1().unwrap(), v.flatten_all().unwrap().to_vec1().unwrap());
        assert_eq!(
            u.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
    }
    // The initialiser reads the config from the file itself.
    let init = LearnedInitialiser::load(&weights, None).unwrap();
    assert_eq!(init.model.config, config);
    assert!(init.describe().contains("sha256"), "{}", init.describe());
    let colours: Vec<[u8; 3]> = rgb.iter().map(|c| c.map(|v| (v * 255.0).round() as u8)).collect();
    let params = init.initialise(&xyz, &colours);
    assert_eq!(params.quats.len(), xyz.len());
    assert!(params.opacities.iter().all(|&o| o > 0.0 && o < 1.0));
}

#[test]
fn random_seed_weights_are_deterministic_and_differ_by_seed() {
    let config = ModelConfig::default();
    let a = random_tensors(&config, 7, &Device::Cpu).unwrap();
    let b = random_tensors(&config, 7, &Device::Cpu).unwrap();
    let c = random_tensors(&config, 8, &Device::Cpu).unwrap();
    assert_eq!(a.len(), config.tensor_shapes().len());
    let bits = |t: &Tensor| -> Vec<u32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()
    };
    let mut differing = 0;
    for (name, shape) in config.tensor_shapes() {
        assert_eq!(a[&name].dims(), shape.as_slice(), "{name}");
        assert_eq!(bits(&a[&name]), bits(&b[&name]), "{name}: same seed, same weights");
        differing += (bits(&a[&name]) != bits(&c[&name])) as usize;
    }
    // GroupNorm gains/shifts and the heads' last biases are constants; everything else differs.
    let random =
        config.tensor_shapes().iter().filter(|(n, _)| !n.contains(".norm.") && !n.contains("fc2.bias")).count();
    assert_eq!(differing, random);
    assert_eq!(ModelWeights::parse("random:7").unwrap(), ModelWeights::Random(7));
    let e = ModelWeights::parse("random:x").unwrap_err().to_string();
    assert!(e.contains("random:x"), "{e}");
    // The var map the trainer gets holds the same values.
    let vm = model_varmap(&ModelWeights::Random(7), &config, DType::F32, &Device::Cpu).unwrap();
    for (name, v) in vm.data().lock().unwrap().iter() {
        assert_eq!(bits(v.as_tensor()), bits(&a[name]), "{name}");
    }
}

#[test]
fn configs_are_refused_in_words() {
    let mut c = tiny();
    c.unet.sa[0].mlp = vec![5];
    let e = match GaussianModel::load(&ModelWeights::Random(1), &c, DType::F32, &Device::Cpu) {
        Ok(_) => panic!("a width of 5 with 2 groups was accepted"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("model.unet.sa[0].mlp") && e.contains("groups = 2"), "{e}");
    let e = toml::from_str::<ModelConfig>("[unet]\nwidth = 3\n").unwrap_err().to_string();
    assert!(e.contains("width"), "{e}");
    let parsed: ModelConfig = toml::from_str("[heads]\nscale_max = 0.1\n").unwrap();
    assert_eq!(parsed.unet, PcdUnetConfig::default());
    assert_eq!(parsed.heads.scale_max, 0.1);
}

/// One forward of the default model on 100k points (prints the time; `--ignored`).
#[test]
#[ignore]
fn forward_timing_100k() {
    let config = ModelConfig::default();
    let (model, _vm) = GaussianModel::load(&ModelWeights::Random(1), &config, DType::F32, &Device::Cpu).unwrap();
    // A room-sized cloud: 100k points on the faces of a 6 × 3 × 5 m box.
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let pts: Vec<[f32; 3]> = (0..100_000)
        .map(|_| {
            let mut p = [rng.random::<f32>() * 6.0, rng.random::<f32>() * 3.0, rng.random::<f32>() * 5.0];
            let axis = rng.random_range(0..3);
            p[axis] = if rng.random::<bool>() { 0.0 } else { [6.0, 3.0, 5.0][axis] };
            p
        })
        .collect();
    let rgb: Vec<[f32; 3]> = (0..pts.len()).map(|_| [0, 1, 2].map(|_| rng.random::<f32>())).collect();
    let (x, c) = (tensor(&pts, DType::F32), tensor(&rgb, DType::F32));
    let t0 = std::time::Instant::now();
    let plan = model.plan(&x).unwrap();
    let t1 = std::time::Instant::now();
    let out = model.forward_planned(&plan, &x, &c).unwrap();
    let t2 = std::time::Instant::now();
    let grads = out.descriptor.sum_all().unwrap().backward().unwrap();
    let t3 = std::time::Instant::now();
    drop(grads);
    println!(
        "100k points, {} threads: plan {:.3} s, network forward {:.3} s, backward {:.3} s; levels {:?}",
        rayon::current_num_threads(),
        (t1 - t0).as_secs_f64(),
        (t2 - t1).as_secs_f64(),
        (t3 - t2).as_secs_f64(),
        plan.levels.iter().map(|l| l.centres.len()).collect::<Vec<_>>()
    );
}
