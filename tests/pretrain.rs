//! Pre-training pieces: the differentiable SSIM against `metrics::ssim` and finite
//! differences, the checkpointable AdamW against candle-nn's, checkpoints and the log.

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
    let weights = LossWeights { l1: 0.7, l2: 1.3, ssim: 0.9 };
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

fn train(opt: &mut AdamW, vars: &[(String, Var)], from: usize, to: usize) {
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
    train(&mut opt, &straight, 0, 10);
    // Interrupted after 4: checkpoint, a fresh process state, resume.
    let first = named_vars(3);
    let mut opt1 = AdamW::new(first.clone(), params.clone()).unwrap();
    train(&mut opt1, &first, 0, 4);
    let path = dir.path().join("checkpoint.safetensors");
    let info = CheckpointInfo { step: 4, seed: 9, wall_s: 1.5, settings: serde_json::json!({"lr": 0.03}) };
    checkpoint::save(&path, &opt1, &info, &config).unwrap();
    let resumed = named_vars(77); // other values: the checkpoint must overwrite them all
    let mut opt2 = AdamW::new(resumed.clone(), params).unwrap();
    let got = checkpoint::load(&path, &mut opt2, &config).unwrap();
    assert_eq!(got, info);
    assert_eq!(opt2.step_t, 4);
    train(&mut opt2, &resumed, 4, 10);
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
            lr: 1e-4,
            grad_norm: 3.0,
            wall_s: 0.5 * i as f64,
        })
        .collect();
    let path = dir.path().join("train_log.parquet");
    write_steps(&path, &rows).unwrap();
    assert_eq!(read_steps(&path).unwrap(), rows);
}
