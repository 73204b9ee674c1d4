//! Pre-training pieces: the differentiable SSIM against `metrics::ssim` and finite
//! differences, the checkpointable AdamW against candle-nn's, checkpoints and the log.

mod common;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::Optimizer;
use rand::{Rng, SeedableRng};
use unitedvln::pretrain::checkpoint::{self, CheckpointInfo};
use unitedvln::pretrain::log::{read_steps, write_steps, StepRow};
use unitedvln::pretrain::loss::{image_loss, ssim, LossWeights};
use unitedvln::pretrain::optim::{AdamW, ParamsAdamW};

fn random_image(seed: u64, h: usize, w: usize, c: usize) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // Smooth structure plus noise, so SSIM is neither ~0 nor ~1.
    (0..h * w * c)
        .map(|i| {
            let (y, x) = ((i / c / w) as f32, (i / c % w) as f32);
            (0.5 + 0.3 * (0.3 * x + 0.2 * y + i as f32 % 3.0).sin() + 0.15 * rng.random_range(-1.0f32..1.0))
                .clamp(0.0, 1.0)
        })
        .collect()
}

#[test]
fn ssim_matches_the_metric() {
    let (h, w, c) = (32, 40, 3);
    let (a, b) = (random_image(1, h, w, c), random_image(2, h, w, c));
    let want = unitedvln::metrics::ssim(&a, &b, w, h, c);
    for dtype in [DType::F32, DType::F64] {
        let t = |v: &[f32]| Tensor::from_vec(v.to_vec(), (h, w, c), &Device::Cpu).unwrap().to_dtype(dtype).unwrap();
        let got = ssim(&t(&a), &t(&b)).unwrap().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
        let tol = if dtype == DType::F64 { 1e-12 } else { 1e-5 };
        assert!((got - want).abs() < tol, "{}: ssim {got} vs metric {want}", dtype.as_str());
        let same = ssim(&t(&a), &t(&a)).unwrap().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
        assert!((same - 1.0).abs() < tol);
    }
    assert!(want > 0.05 && want < 0.95, "test images should be partly similar ({want})");
}

#[test]
fn loss_gradient_matches_finite_differences() {
    let (h, w, c) = (16, 18, 3);
    let (a, b) = (random_image(3, h, w, c), random_image(4, h, w, c));
    let to64 = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
    let weights = LossWeights { l1: 0.7, l2: 1.3, ssim: 0.9, feature: 0.0 };
    let loss_of = |v: &[f64]| -> f64 {
        let x = Tensor::from_vec(v.to_vec(), (h, w, c), &Device::Cpu).unwrap();
        let y = Tensor::from_vec(to64(&b), (h, w, c), &Device::Cpu).unwrap();
        image_loss(&x, &y, &weights).unwrap().total.to_scalar::<f64>().unwrap()
    };
    let x = Var::from_tensor(&Tensor::from_vec(to64(&a), (h, w, c), &Device::Cpu).unwrap()).unwrap();
    let y = Tensor::from_vec(to64(&b), (h, w, c), &Device::Cpu).unwrap();
    let loss = image_loss(x.as_tensor(), &y, &weights).unwrap();
    let grad =
        loss.total.backward().unwrap().get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let base = to64(&a);
    let mut checked = 0;
    for k in (0..base.len()).step_by(37) {
        // L1 is not differentiable where the images are equal.
        if (base[k] - b[k] as f64).abs() < 1e-3 {
            continue;
        }
        let e = 1e-6;
        let mut p = base.clone();
        p[k] += e;
        let lp = loss_of(&p);
        p[k] -= 2.0 * e;
        let lm = loss_of(&p);
        let fd = (lp - lm) / (2.0 * e);
        assert!(
            (fd - grad[k]).abs() <= 1e-6 * fd.abs().max(1e-4),
            "pixel value {k}: autograd {} vs differences {fd}",
            grad[k]
        );
        checked += 1;
    }
    assert!(checked > 20);
}

fn named_vars(seed: u64) -> Vec<(String, Var)> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut v = |shape: &[usize]| {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Var::from_tensor(&Tensor::from_vec(data, shape, &Device::Cpu).unwrap()).unwrap()
    };
    vec![("b.weight".to_string(), v(&[4, 3])), ("a.bias".to_string(), v(&[4])), ("c".to_string(), v(&[2, 2, 2]))]
}

/// A loss with a non-trivial gradient for every tensor.
fn toy_loss(vars: &[(String, Var)], step: usize) -> Tensor {
    let mut total = Tensor::new(0f32, &Device::Cpu).unwrap();
    for (i, (_, v)) in vars.iter().enumerate() {
        let t = v.as_tensor();
        let term = ((t - (0.1 * (i + step) as f64)).unwrap().sqr().unwrap().sum_all().unwrap() * (1.0 + i as f64))
            .unwrap()
            + t.sin().unwrap().sum_all().unwrap();
        total = (total + term.unwrap()).unwrap();
    }
    total
}

fn values(vars: &[(String, Var)]) -> Vec<Vec<u32>> {
    vars.iter()
        .map(|(_, v)| {
            v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()
        })
        .collect()
}

#[test]
fn adamw_takes_the_same_steps_as_candle_nn() {
    let params = ParamsAdamW { lr: 0.05, weight_decay: 0.02, ..Default::default() };
    let ours_vars = named_vars(1);
    let theirs_vars = named_vars(1);
    let mut ours = AdamW::new(ours_vars.clone(), params.clone()).unwrap();
    let mut theirs = candle_nn::AdamW::new(theirs_vars.iter().map(|(_, v)| v.clone()).collect(), params).unwrap();
    for step in 0..6 {
        let g = toy_loss(&ours_vars, step).backward().unwrap();
        ours.step(&g, None).unwrap();
        theirs.backward_step(&toy_loss(&theirs_vars, step)).unwrap();
        assert_eq!(values(&ours_vars), values(&theirs_vars), "after step {step}");
    }
}

#[test]
fn gradient_clipping_scales_to_the_norm() {
    let vars = named_vars(2);
    let mut opt = AdamW::new(vars.clone(), ParamsAdamW { lr: 0.1, weight_decay: 0.0, ..Default::default() }).unwrap();
    let g = toy_loss(&vars, 0).backward().unwrap();
    let norm = opt.grad_norm(&g).unwrap();
    assert!(norm > 1.0);
    // Adam's first step moves each value by lr·sign(g)·|g|/(|g| + eps/scale), so clipping
    // changes it only through eps; compare moments instead.
    opt.step(&g, Some(0.5)).unwrap();
    let m: f64 = opt
        .vars
        .iter()
        .map(|v| v.first_moment.as_tensor().sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64)
        .sum::<f64>()
        .sqrt();
    // m = (1 − β1)·g·scale: its norm is 0.1 × 0.5 × norm/(norm + 1e-6).
    let want = 0.1 * 0.5 * norm / (norm + 1e-6);
    assert!((m - want).abs() < 1e-6 * want, "first-moment norm {m} vs {want}");
}

fn optimise(opt: &mut AdamW, vars: &[(String, Var)], from: usize, to: usize) {
    for step in from..to {
        let g = toy_loss(vars, step).backward().unwrap();
        opt.step(&g, Some(2.0)).unwrap();
    }
}

#[test]
fn a_resumed_run_reaches_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    let config = serde_json::json!({"width": 8});
    let params = ParamsAdamW { lr: 0.03, weight_decay: 0.01, ..Default::default() };
    // Uninterrupted: 10 steps.
    let straight = named_vars(3);
    let mut opt = AdamW::new(straight.clone(), params.clone()).unwrap();
    optimise(&mut opt, &straight, 0, 10);
    // Interrupted after 4: checkpoint, a fresh process state, resume.
    let first = named_vars(3);
    let mut opt1 = AdamW::new(first.clone(), params.clone()).unwrap();
    optimise(&mut opt1, &first, 0, 4);
    let path = dir.path().join("checkpoint.safetensors");
    let info = CheckpointInfo { step: 4, seed: 9, wall_s: 1.5, settings: serde_json::json!({"lr": 0.03}) };
    checkpoint::save(&path, &opt1, &info, &config).unwrap();
    let resumed = named_vars(77); // other values: the checkpoint must overwrite them all
    let mut opt2 = AdamW::new(resumed.clone(), params).unwrap();
    let got = checkpoint::load(&path, &mut opt2, &config).unwrap();
    assert_eq!(got, info);
    assert_eq!(opt2.step_t, 4);
    optimise(&mut opt2, &resumed, 4, 10);
    assert_eq!(values(&resumed), values(&straight));
    // No temporary left beside it.
    let names: Vec<String> =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert_eq!(names, vec!["checkpoint.safetensors".to_string()]);
}

#[test]
fn a_checkpoint_that_does_not_fit_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let config = serde_json::json!({"width": 8});
    let vars = named_vars(4);
    let opt = AdamW::new(vars, ParamsAdamW::default()).unwrap();
    let path = dir.path().join("ck.safetensors");
    let info = CheckpointInfo { step: 0, seed: 0, wall_s: 0.0, settings: serde_json::json!({}) };
    checkpoint::save(&path, &opt, &info, &config).unwrap();

    // A model with one more tensor.
    let mut more = named_vars(4);
    more.push(("d.weight".to_string(), Var::zeros((3, 3), DType::F32, &Device::Cpu).unwrap()));
    let before = values(&more);
    let mut o = AdamW::new(more.clone(), ParamsAdamW::default()).unwrap();
    let err = format!("{:#}", checkpoint::load(&path, &mut o, &config).unwrap_err());
    assert!(err.contains("ck.safetensors") && err.contains("model.d.weight is missing"), "{err}");
    assert_eq!(values(&more), before, "nothing is set when a tensor is missing");

    // A tensor of another shape.
    let mut other = named_vars(4);
    other[0].1 = Var::zeros((4, 5), DType::F32, &Device::Cpu).unwrap();
    let mut o = AdamW::new(other, ParamsAdamW::default()).unwrap();
    let err = format!("{:#}", checkpoint::load(&path, &mut o, &config).unwrap_err());
    assert!(err.contains("tensor model.b.weight is f32 4 × 3, the model needs f32 4 × 5"), "{err}");

    // Other model settings.
    let mut o = AdamW::new(named_vars(4), ParamsAdamW::default()).unwrap();
    let err = format!("{:#}", checkpoint::load(&path, &mut o, &serde_json::json!({"width": 16})).unwrap_err());
    assert!(err.contains("other model settings"), "{err}");
}

#[test]
fn the_step_log_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let rows: Vec<StepRow> = (0..5)
        .map(|i| StepRow {
            step: i + 1,
            loss: 1.0 / (i + 1) as f64,
            l1: 0.1,
            l2: 0.01,
            ssim: 0.5 + 0.01 * i as f64,
            psnr: 20.0 + i as f64,
            feature: 0.25 * i as f64,
            lr: 1e-4,
            grad_norm: 3.0,
            wall_s: 0.5 * i as f64,
        })
        .collect();
    let path = dir.path().join("train_log.parquet");
    write_steps(&path, &rows).unwrap();
    assert_eq!(read_steps(&path).unwrap(), rows);
}

// ---------------------------------------------------------------------------------------
// The training loop, with a stand-in network (per-primitive linear heads) so it is tested
// apart from the U-Net.

use unitedvln::pretrain::data;
use unitedvln::pretrain::train::{batch_views, train, GaussianRegressor, RunFiles, TrainSettings};
use unitedvln::render::splat::SplatSettings;

struct LinearHeads {
    w: Var,
    b: Var,
}

impl LinearHeads {
    fn new(seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let w: Vec<f32> = (0..6 * 8).map(|_| rng.random_range(-0.05f32..0.05)).collect();
        // Bias: identity rotation, 2 cm scales, opacity sigmoid(1).
        let b = vec![1.0f32, 0.0, 0.0, 0.0, 0.02f32.ln(), 0.02f32.ln(), 0.02f32.ln(), 1.0];
        LinearHeads {
            w: Var::from_tensor(&Tensor::from_vec(w, (6, 8), &Device::Cpu).unwrap()).unwrap(),
            b: Var::from_tensor(&Tensor::from_vec(b, 8, &Device::Cpu).unwrap()).unwrap(),
        }
    }
}

impl GaussianRegressor for LinearHeads {
    fn named_vars(&self) -> Vec<(String, Var)> {
        vec![("heads.weight".to_string(), self.w.clone()), ("heads.bias".to_string(), self.b.clone())]
    }
    fn config_json(&self) -> serde_json::Value {
        serde_json::json!({"model": "linear heads"})
    }
    fn image_gaussians(&self, xyz: &Tensor, rgb: &Tensor) -> candle_core::Result<Tensor> {
        let x = Tensor::cat(&[xyz, rgb], 1)?;
        let h = x.matmul(self.w.as_tensor())?.broadcast_add(self.b.as_tensor())?;
        let q = h.narrow(1, 0, 4)?;
        let q = q.broadcast_div(&q.sqr()?.sum_keepdim(1)?.sqrt()?)?;
        let s = h.narrow(1, 4, 3)?.exp()?.clamp(0.001f32, 0.3f32)?;
        let o = candle_nn::ops::sigmoid(&h.narrow(1, 7, 1)?)?;
        Tensor::cat(&[xyz, &q, &s, &o, rgb], 1)
    }
}

fn tiny_training_root(dir: &std::path::Path) -> std::path::PathBuf {
    let toml = common::TINY.replace(
        r#"stages = ["episodes", "simulate", "project", "encode", "stq", "gaussians", "render", "quality", "targets"]"#,
        r#"stages = ["episodes", "simulate", "project", "stq", "gaussians", "render"]"#,
    ) + "\n[render]\nrandom_targets = 2\n";
    let p = common::write_pipeline(dir, "train.toml", &toml);
    let out = dir.join("root");
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]));
    out
}

#[test]
fn batches_depend_on_seed_and_step_only() {
    assert_eq!(batch_views(3, 7, 50, 4), batch_views(3, 7, 50, 4));
    assert_ne!(batch_views(3, 7, 50, 4), batch_views(3, 8, 50, 4));
    let b = batch_views(1, 1, 50, 4);
    assert_eq!(b.len(), 4);
    assert!(b.windows(2).all(|w| w[0] < w[1]), "distinct views");
    assert_eq!(batch_views(1, 1, 3, 4).len(), 3);
}

#[test]
fn training_resumes_after_a_stop_to_the_same_weights_and_log() {
    let dir = tempfile::tempdir().unwrap();
    let root = tiny_training_root(dir.path());
    let set = data::load(&root, &["random".to_string()]).unwrap();
    assert!(set.views.len() >= 4, "{} random views", set.views.len());
    let held = data::load(&root, &["candidate".to_string()]).unwrap();
    let settings = TrainSettings {
        steps: 6,
        batch: 2,
        lr: 5e-3,
        checkpoint_every: 2,
        validate_every: 3,
        ..TrainSettings::default()
    };
    let json = serde_json::to_value(&settings).unwrap();
    let splat = SplatSettings::default();

    let straight = RunFiles { dir: dir.path().join("straight") };
    let out = train(&LinearHeads::new(1), &set, Some(&held), &settings, &splat, &straight, &json, None).unwrap();
    assert_eq!(out.steps_done, 6);
    assert!(out.resumed_from.is_none());

    let stopped = RunFiles { dir: dir.path().join("stopped") };
    let first = train(&LinearHeads::new(1), &set, Some(&held), &settings, &splat, &stopped, &json, Some(3)).unwrap();
    assert_eq!(first.steps_done, 3);
    assert!(!stopped.weights().exists(), "no final weights before the last step");
    // A fresh model with other initial weights: the checkpoint replaces them.
    let second = train(&LinearHeads::new(99), &set, Some(&held), &settings, &splat, &stopped, &json, None).unwrap();
    assert_eq!(second.resumed_from, Some(3));
    assert_eq!(std::fs::read(straight.weights()).unwrap(), std::fs::read(stopped.weights()).unwrap());
    let (a, b) = (read_steps(&straight.steps_log()).unwrap(), read_steps(&stopped.steps_log()).unwrap());
    assert_eq!(a.len(), 6);
    let strip = |rows: Vec<StepRow>| rows.into_iter().map(|r| StepRow { wall_s: 0.0, ..r }).collect::<Vec<_>>();
    assert_eq!(strip(a), strip(b), "same losses, norms and PSNRs step by step");
    let v = unitedvln::pretrain::log::read_validations(&stopped.validation_log()).unwrap();
    assert_eq!(v.iter().map(|r| r.step).collect::<Vec<_>>(), vec![3, 6]);
    assert!(v.iter().all(|r| r.views == held.views.len() as u64 && r.psnr.is_finite() && r.analytic_psnr.is_finite()));

    // Other settings with the same checkpoint are refused.
    let other = TrainSettings { lr: 1e-3, ..settings.clone() };
    let err =
        train(&LinearHeads::new(1), &set, None, &other, &splat, &stopped, &serde_json::to_value(&other).unwrap(), None)
            .err()
            .unwrap();
    assert!(format!("{err:#}").contains("other [pretrain] settings"), "{err:#}");
}

#[test]
fn training_lowers_the_loss() {
    let dir = tempfile::tempdir().unwrap();
    let root = tiny_training_root(dir.path());
    let set = data::load(&root, &["random".to_string()]).unwrap();
    let settings = TrainSettings { steps: 30, batch: 2, lr: 2e-2, checkpoint_every: 100, ..TrainSettings::default() };
    let files = RunFiles { dir: dir.path().join("run") };
    train(&LinearHeads::new(2), &set, None, &settings, &SplatSettings::default(), &files, &serde_json::json!({}), None)
        .unwrap();
    let rows = read_steps(&files.steps_log()).unwrap();
    let mean = |r: &[StepRow]| r.iter().map(|x| x.loss).sum::<f64>() / r.len() as f64;
    let (first, last) = (mean(&rows[..5]), mean(&rows[25..]));
    eprintln!("loss: first five steps {first:.4}, last five {last:.4}");
    assert!(last < 0.9 * first, "the loss went from {first} to {last}");
}

// ---------------------------------------------------------------------------------------
// `unitedvln pretrain` and `report --training-plot`, with a tiny U-Net.

const TINY_PRETRAIN: &str = r#"
[pretrain]
held_out_seed = 2
held_out_scenes = 1
init = "random:3"

[pretrain.train]
steps = 4
batch = 2
lr = 1e-3
checkpoint_every = 2
validate_every = 2

[pretrain.model.unet]
sa = [{ npoint_ratio = 0.25, radius = 0.4, neighbours = 8, mlp = [8] }]
fp = [[8]]
groups = 4
descriptor = 8

[pretrain.model.heads]
hidden = 8
"#;

fn tiny_pretrain_pipeline(dir: &std::path::Path, extra: &str) -> std::path::PathBuf {
    let toml = common::TINY.replace(
        r#"stages = ["episodes", "simulate", "project", "encode", "stq", "gaussians", "render", "quality", "targets"]"#,
        r#"stages = ["episodes", "simulate", "project", "stq", "gaussians", "render"]"#,
    ) + "\n[render]\nviews = \"random_heading\"\nrandom_targets = 2\n"
        + extra;
    common::write_pipeline(dir, "pretrain.toml", &toml)
}

#[test]
fn pretrain_command_trains_resumes_and_reports() {
    let dir = tempfile::tempdir().unwrap();
    let p = tiny_pretrain_pipeline(dir.path(), TINY_PRETRAIN);
    let root = dir.path().join("root");
    let (ps, rs) = (p.to_str().unwrap(), root.to_str().unwrap());
    let first = common::unitedvln(&["pretrain", ps, "--out", rs, "--stop-after", "2"]);
    common::ok(&first);
    let said = String::from_utf8_lossy(&first.stdout).to_string();
    assert!(said.contains("pretrain: 2 steps") && said.contains("checkpoint:"), "{said}");
    assert!(root.join("pretrain/checkpoint.safetensors").exists());
    assert!(!root.join("pretrain/model.safetensors").exists());
    assert!(dir.path().join("root-held-out/renders").is_dir(), "the held-out houses are rendered beside the root");

    let second = common::unitedvln(&["pretrain", ps, "--out", rs]);
    common::ok(&second);
    let said = String::from_utf8_lossy(&second.stdout).to_string();
    assert!(said.contains("resumed at step 2, now at step 4"), "{said}");
    assert!(said.contains("held-out views") && said.contains("dB analytic"), "{said}");

    // The weights load as the gaussians stage would load them, and regress valid Gaussians.
    use unitedvln::gaussians::learned::{checkpoint_config, LearnedInitialiser, ModelWeights};
    let weights = root.join("pretrain/model.safetensors");
    let config = checkpoint_config(&weights).unwrap();
    assert_eq!(config.unet.descriptor, 8);
    let init = LearnedInitialiser::load(&ModelWeights::File(weights), None).unwrap();
    let pts: Vec<[f32; 3]> = (0..40).map(|i| [0.05 * i as f32, 1.0, 0.02 * (i % 7) as f32]).collect();
    let cols: Vec<[u8; 3]> = (0..40).map(|i| [i as u8 * 5, 100, 200]).collect();
    let g = init.try_initialise(&pts, &cols).unwrap();
    assert_eq!(g.quats.len(), 40);
    assert!(g.quats.iter().all(|q| (q.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-4));
    assert!(g.scales.iter().flatten().all(|&s| (0.005..=0.2).contains(&s)));

    let png = dir.path().join("curve.png");
    let report = common::unitedvln(&["report", rs, "--training-plot", png.to_str().unwrap()]);
    common::ok(&report);
    let text = String::from_utf8_lossy(&report.stdout).to_string();
    assert!(text.contains("## Training (4 steps") && text.contains("PSNR analytic"), "{text}");
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");

    // A finished run is left alone: running again does nothing and says where the weights are.
    let before = std::fs::read(root.join("pretrain/model.safetensors")).unwrap();
    let again = common::unitedvln(&["pretrain", ps, "--out", rs]);
    common::ok(&again);
    assert_eq!(std::fs::read(root.join("pretrain/model.safetensors")).unwrap(), before);
}

#[test]
fn pretrain_refuses_held_out_houses_from_the_training_seed() {
    let dir = tempfile::tempdir().unwrap();
    let p = tiny_pretrain_pipeline(dir.path(), &TINY_PRETRAIN.replace("held_out_seed = 2", "held_out_seed = 1"));
    let out = common::unitedvln(&["pretrain", p.to_str().unwrap(), "--out", dir.path().join("r").to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("pretrain.held_out_seed is simulator.seed (1)"), "{err}");
    assert!(!dir.path().join("r").exists(), "nothing is written");
}

#[test]
fn the_pretrain_pipeline_parses() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/pretrain.toml");
    let cfg = unitedvln::pipeline::PipelineConfig::load(std::path::Path::new(path)).unwrap();
    cfg.pretrain.model.validate().unwrap();
    assert_ne!(cfg.pretrain.held_out_seed, cfg.simulator.seed);
    assert!(cfg.render.random_targets > 0);
}

#[test]
fn a_tiny_model_overfits_one_view() {
    // A textured wall of 400 primitives in front of a 32×32 camera. The target is rendered
    // from the Gaussians a "teacher" (the same network, other weights, its scale and opacity
    // heads shifted) regresses; the student starts from its own random weights and must fit
    // the view through the network, the splatter's backward and AdamW. Means and colours are
    // the primitives' in both, so the target is reachable; a wrong gradient stalls it.
    use unitedvln::gaussians::learned::ModelConfig;
    use unitedvln::pretrain::TrainableModel;
    use unitedvln::render::splat::op::splat_render;
    use unitedvln::render::splat::SplatCamera;
    let config: ModelConfig = toml::from_str(
        r#"
[unet]
sa = [{ npoint_ratio = 0.25, radius = 0.3, neighbours = 8, mlp = [8] }]
fp = [[8]]
groups = 4
descriptor = 8
[heads]
hidden = 8
scale_min = 0.01
scale_max = 0.3
"#,
    )
    .unwrap();
    config.validate().unwrap();
    let mut pts = Vec::new();
    let mut cols = Vec::new();
    for i in 0..20 {
        for j in 0..20 {
            let (x, y) = (-0.8 + 0.08 * i as f32, -0.8 + 0.08 * j as f32);
            pts.extend_from_slice(&[x, y, 2.0 + 0.1 * (3.0 * x).sin()]);
            let checker = ((i / 4 + j / 4) % 2) as f32;
            cols.extend_from_slice(&[0.2 + 0.6 * checker, 0.3 + 0.02 * i as f32, 0.8 - 0.5 * checker]);
        }
    }
    let dev = Device::Cpu;
    let xyz = Tensor::from_vec(pts, (400, 3), &dev).unwrap();
    let rgb = Tensor::from_vec(cols, (400, 3), &dev).unwrap();
    let cam = SplatCamera {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0, 0.0, 0.0],
        fx: 24.0,
        fy: 24.0,
        cx: 16.0,
        cy: 16.0,
        width: 32,
        height: 32,
    };
    let splat = SplatSettings::default();
    let teacher = TrainableModel::new(&config, "random:7").unwrap();
    for (name, var) in &teacher.vars {
        if name == "heads.scale.fc2.bias" || name == "heads.opacity.fc2.bias" {
            let shifted = (var.as_tensor() + 1.0).unwrap();
            var.set(&shifted).unwrap();
        }
    }
    let target = splat_render(&teacher.image_gaussians(&xyz, &rgb).unwrap(), &cam, &splat)
        .unwrap()
        .narrow(2, 0, 3)
        .unwrap()
        .detach();
    let student = TrainableModel::new(&config, "random:3").unwrap();
    let mut opt =
        AdamW::new(student.named_vars(), ParamsAdamW { lr: 2e-2, weight_decay: 0.0, ..Default::default() }).unwrap();
    let psnr_of = |m: &TrainableModel| -> f64 {
        let out = splat_render(&m.image_gaussians(&xyz, &rgb).unwrap(), &cam, &splat).unwrap().narrow(2, 0, 3).unwrap();
        let mse = (out - &target).unwrap().sqr().unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap() as f64;
        10.0 * (1.0 / mse).log10()
    };
    let first = psnr_of(&student);
    let mut reached = first;
    let mut steps = 0;
    while reached <= 30.0 && steps < 300 {
        let out = splat_render(&student.image_gaussians(&xyz, &rgb).unwrap(), &cam, &splat).unwrap();
        let loss = (out.narrow(2, 0, 3).unwrap() - &target).unwrap().sqr().unwrap().mean_all().unwrap();
        opt.step(&loss.backward().unwrap(), None).unwrap();
        steps += 1;
        reached = psnr_of(&student);
    }
    eprintln!("overfit: {first:.1} dB at the start, {reached:.1} dB after {steps} steps");
    assert!(first < 25.0, "the start should be far from the target ({first:.1} dB)");
    assert!(reached > 30.0, "reached only {reached:.1} dB in {steps} steps");
}

// ---------------------------------------------------------------------------------------
// `gaussians.initialiser = "learned"`: render regresses rotation, scale and opacity.

fn tiny_render_pipeline(dir: &std::path::Path, name: &str, gaussians: &str) -> std::path::PathBuf {
    let toml = common::TINY.replace(
        r#"stages = ["episodes", "simulate", "project", "encode", "stq", "gaussians", "render", "quality", "targets"]"#,
        r#"stages = ["episodes", "simulate", "project", "stq", "gaussians", "render", "quality"]"#,
    ) + gaussians;
    common::write_pipeline(dir, name, &toml)
}

#[test]
fn render_regresses_learned_gaussians_and_the_gaussians_dataset_stays_analytic() {
    let dir = tempfile::tempdir().unwrap();
    let analytic = tiny_render_pipeline(dir.path(), "a.toml", "");
    let learned = tiny_render_pipeline(
        dir.path(),
        "l.toml",
        "\n[gaussians]\ninitialiser = \"learned\"\nweights = \"random:5\"\n",
    );
    let (ra, rl) = (dir.path().join("a"), dir.path().join("l"));
    common::ok(&common::unitedvln(&["run", analytic.to_str().unwrap(), "--out", ra.to_str().unwrap()]));
    common::ok(&common::unitedvln(&["run", learned.to_str().unwrap(), "--out", rl.to_str().unwrap()]));
    let part =
        |root: &std::path::Path, ds: &str| std::fs::read(root.join(ds).join("part-00000-of-00001.parquet")).unwrap();
    // Stored Gaussians do not depend on the initialiser: their bytes grow with the new
    // primitives, not with learned values that change at every step.
    assert_eq!(part(&ra, "gaussians"), part(&rl, "gaussians"));
    assert_ne!(part(&ra, "renders"), part(&rl, "renders"));
    let manifest = std::fs::read_to_string(rl.join("renders/_manifest.json")).unwrap();
    assert!(manifest.contains("learned_gaussians") && manifest.contains("random_seed"), "{manifest}");
    assert!(!std::fs::read_to_string(ra.join("renders/_manifest.json")).unwrap().contains("learned_gaussians"));
    assert!(rl.join("quality/_manifest.json").exists(), "quality scores the learned renders");
}

#[test]
fn learned_gaussians_without_usable_weights_stop_the_run_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nowhere/model.safetensors");
    let p = tiny_render_pipeline(
        dir.path(),
        "m.toml",
        &format!("\n[gaussians]\ninitialiser = \"learned\"\nweights = \"{}\"\n", missing.display()),
    );
    let root = dir.path().join("m");
    let out = common::unitedvln(&["run", p.to_str().unwrap(), "--out", root.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nowhere/model.safetensors"), "{err}");
    assert!(!root.join("episodes").exists(), "nothing is written");

    let p = tiny_render_pipeline(dir.path(), "n.toml", "\n[gaussians]\ninitialiser = \"learned\"\n");
    let out = common::unitedvln(&["run", p.to_str().unwrap(), "--out", root.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("gaussians.weights is not set"));
}
