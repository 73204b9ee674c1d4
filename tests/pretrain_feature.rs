//! The pre-training feature loss L2^f (`pretrain.train.loss.feature`): its gradient against
//! finite differences through the splatter, CLIP, the NeRF branch and the fusion networks;
//! a `unitedvln pretrain` run that trains the fusion and NeRF weights, which the `fuse`
//! stage then loads; and a width mismatch refused before training.

mod common;

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};

use unitedvln::pipeline::config::PipelineConfig;
use unitedvln::pretrain::data;
use unitedvln::render::splat::SplatSettings;

const PRETRAIN: &str = r#"
[render]
views = "random_heading"
random_targets = 2

[pretrain]
held_out_seed = 2
held_out_scenes = 1
init = "random:3"

[pretrain.train]
steps = 3
batch = 2
lr = 1e-3
checkpoint_every = 3
validate_every = 3

[pretrain.train.loss]
feature = 1.0

[pretrain.model.unet]
sa = [{ npoint_ratio = 0.25, radius = 0.4, neighbours = 8, mlp = [8] }]
fp = [[8]]
groups = 4
descriptor = 8

[pretrain.model.heads]
hidden = 8
"#;

fn pipeline(dir: &std::path::Path, extra_fuse: &str) -> std::path::PathBuf {
    let toml = include_str!("../data_samples/tiny_fuse.toml").replace("[fuse]\n", &format!("[fuse]\n{extra_fuse}\n"))
        + PRETRAIN;
    common::write_pipeline(dir, "pretrain.toml", &toml)
}

/// Linear heads on [xyz, rgb]: packed image Gaussians with a few variables.
fn packed(w: &Var, b: &Var, tint: &Var, xyz: &Tensor, rgb: &Tensor) -> Tensor {
    let x = Tensor::cat(&[xyz, rgb], 1).unwrap();
    let rgb = rgb.broadcast_add(tint.as_tensor()).unwrap();
    let rgb = &rgb;
    let h = x.matmul(w.as_tensor()).unwrap().broadcast_add(b.as_tensor()).unwrap();
    let q = h.narrow(1, 0, 4).unwrap();
    let q = q.broadcast_div(&q.sqr().unwrap().sum_keepdim(1).unwrap().sqrt().unwrap()).unwrap();
    let s = h.narrow(1, 4, 3).unwrap().exp().unwrap().clamp(0.001f32, 0.3f32).unwrap();
    let o = candle_nn::ops::sigmoid(&h.narrow(1, 7, 1).unwrap()).unwrap();
    Tensor::cat(&[xyz, &q, &s, &o, rgb], 1).unwrap()
}

#[test]
fn the_feature_loss_gradient_matches_finite_differences() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline(dir.path(), "");
    let root = dir.path().join("root");
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", root.to_str().unwrap()]));
    let cfg = PipelineConfig::load(&p).unwrap();
    let set = data::load(&root, &["random".to_string()]).unwrap();
    let fl = unitedvln::pretrain::feature_loss(&cfg, &root, &set).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let w: Vec<f32> = (0..6 * 8).map(|_| rng.random_range(-0.05f32..0.05)).collect();
    let w = Var::from_tensor(&Tensor::from_vec(w, (6, 8), &Device::Cpu).unwrap()).unwrap();
    let b = vec![1.0f32, 0.0, 0.0, 0.0, 0.05f32.ln(), 0.05f32.ln(), 0.05f32.ln(), 1.0];
    let b = Var::from_tensor(&Tensor::from_vec(b, 8, &Device::Cpu).unwrap()).unwrap();
    // A colour offset of every Gaussian: I_g is linear in colours (no cull depends on them),
    // so the path through the splatter and CLIP is checked where the forward is smooth.
    let tint = Var::from_tensor(&Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap()).unwrap();
    let v = &set.views[0];
    let scene = &set.scenes[v.scene];
    let n = scene.means.len();
    let xyz = Tensor::from_vec(scene.means.concat(), (n, 3), &Device::Cpu).unwrap();
    let rgb = Tensor::from_vec(scene.colours.concat(), (n, 3), &Device::Cpu).unwrap();
    let splat = SplatSettings::default();
    let loss =
        || -> Tensor { fl.view_loss(&packed(&w, &b, &tint, &xyz, &rgb), v.scene, 0, &v.camera, &splat).unwrap() };
    let l = loss();
    let value = l.to_scalar::<f32>().unwrap();
    assert!(value.is_finite() && (0.0..=4.0).contains(&value), "L2^f of unit vectors is in [0, 4]: {value}");
    let grads = l.backward().unwrap();
    let var = |name: &str| fl.vars.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no var {name}")).1.clone();
    // (variable, flat index, step): fusion and NeRF weights, and the Gaussians' colours
    // through the splatter and CLIP. Opacities and scales are not checked here: the forward's
    // culls (alpha < 1/255, the 0.999 clamp, the 3.33 sigma radius) make the loss jump as
    // thousands of Gaussians cross them, which central differences see and the backward, as
    // gsplat's, does not (tests/splat_backward.rs checks those gradients away from the cuts).
    let checks: Vec<(String, Var, usize, f32)> = vec![
        ("fusion.image_out.weight".into(), var("fusion.image_out.weight"), 3, 1e-2),
        ("fusion.nerf_out.bias".into(), var("fusion.nerf_out.bias"), 1, 1e-2),
        ("fusion.cross_attention.v.weight".into(), var("fusion.cross_attention.v.weight"), 5, 1e-2),
        ("volume.phi2.out.bias".into(), var("volume.phi2.out.bias"), 2, 1e-2),
        ("tint[red]".into(), tint.clone(), 0, 1e-2),
        ("tint[blue]".into(), tint.clone(), 2, 1e-2),
    ];
    let mut checked = 0;
    for (name, var, k, h) in checks {
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient")).flatten_all().unwrap();
        let analytic = g.to_vec1::<f32>().unwrap()[k] as f64;
        let base = var.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let at = |d: f32| -> f64 {
            let mut x = base.clone();
            x[k] += d;
            var.set(&Tensor::from_vec(x, var.as_tensor().shape(), &Device::Cpu).unwrap()).unwrap();
            loss().to_scalar::<f32>().unwrap() as f64
        };
        let numeric = (at(h) - at(-h)) / (2.0 * h as f64);
        var.set(&Tensor::from_vec(base, var.as_tensor().shape(), &Device::Cpu).unwrap()).unwrap();
        eprintln!("{name}[{k}]: analytic {analytic:.6e}, finite differences {numeric:.6e}");
        let scale = analytic.abs().max(numeric.abs());
        assert!(scale > 1e-5, "{name}: a gradient too small to check ({scale:e})");
        assert!((analytic - numeric).abs() <= 0.05 * scale + 1e-5, "{name}: {analytic} vs {numeric}");
        checked += 1;
    }
    assert_eq!(checked, 6);
}

#[test]
fn pretrain_with_the_feature_loss_trains_the_fuse_weights() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline(dir.path(), "");
    let root = dir.path().join("root");
    let out = common::unitedvln(&["pretrain", p.to_str().unwrap(), "--out", root.to_str().unwrap()]);
    common::ok(&out);
    let run = root.join("pretrain");
    for f in ["model.safetensors", "fusion.safetensors", "volume.safetensors", "train_log.parquet"] {
        assert!(run.join(f).is_file(), "{f}");
    }
    // The model's file holds the model alone.
    let bytes = std::fs::read(run.join("model.safetensors")).unwrap();
    let names = safetensors::SafeTensors::deserialize(&bytes)
        .unwrap()
        .names()
        .into_iter()
        .map(str::to_string)
        .collect::<Vec<_>>();
    assert!(
        !names.is_empty() && names.iter().all(|n| !n.starts_with("fusion.") && !n.starts_with("volume.")),
        "{names:?}"
    );
    // The log has the feature term of every step.
    let rows = unitedvln::pretrain::log::read_steps(&run.join("train_log.parquet")).unwrap();
    assert_eq!(rows.len(), 3);
    assert!(rows.iter().all(|r| r.feature > 0.0 && r.feature <= 4.0 && r.loss > r.feature), "{:?}", rows[0]);
    // The trained fusion weights moved from their start and are what `fuse` loads.
    let cfg = PipelineConfig::load(&p).unwrap();
    let inputs = unitedvln::fusion::FusionInputs { image_hidden: 64, feature_channels: 64, nerf_embedding: 24 };
    let trained = unitedvln::fusion::FusionNet::load(
        &run.join("fusion.safetensors"),
        &cfg.fuse.fusion,
        inputs,
        candle_core::DType::F32,
    )
    .unwrap();
    let start = unitedvln::fusion::FusionNet::random(&cfg.fuse.fusion, inputs, 0, candle_core::DType::F32).unwrap();
    let t = |n: &unitedvln::fusion::FusionNet| {
        n.tensor("image_out.weight").flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    assert_ne!(t(&trained), t(&start));
    let toml = std::fs::read_to_string(&p)
        .unwrap()
        .replace("[fuse]\n", &format!("[fuse]\nweights = \"{}\"\n", run.join("fusion.safetensors").display()))
        .replace(
            "[fuse.volume]\n",
            &format!("[fuse.volume]\nweights = \"{}\"\n", run.join("volume.safetensors").display()),
        );
    let p2 = common::write_pipeline(dir.path(), "trained.toml", &toml);
    let out = common::unitedvln(&["run", p2.to_str().unwrap(), "--out", root.to_str().unwrap()]);
    let said = common::ok(&out);
    assert!(said.contains("fuse 0/1: wrote"), "{said}");
    let m = std::fs::read_to_string(root.join("future_nodes/_manifest.json")).unwrap();
    assert!(m.contains("fusion.safetensors") && m.contains("volume.safetensors"), "{m}");
}

#[test]
fn a_view_width_unlike_the_clip_targets_is_refused_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let toml = std::fs::read_to_string(pipeline(dir.path(), "")).unwrap().replace("output = 32 ", "output = 24 ");
    let p = common::write_pipeline(dir.path(), "bad.toml", &toml);
    let root = dir.path().join("root");
    let out = common::unitedvln(&["pretrain", p.to_str().unwrap(), "--out", root.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("fuse.fusion.output") && err.contains("32"), "{err}");
    assert!(!root.join("pretrain/checkpoint.safetensors").exists());
}
