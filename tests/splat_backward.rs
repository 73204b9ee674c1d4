//! The splatter's backward pass (src/render/splat/backward.rs) against
//! - central finite differences of an independent f64 forward written here (plain loops,
//!   every pixel over every Gaussian in depth order, no tiles);
//! - PyTorch autograd through a differentiable port of gsplat 1.5.3's forward
//!   (tools/gsplat_grad_golden.py, fixtures in tests/fixtures/gsplat_grad);
//! and the candle op that exposes it (src/render/splat/op.rs): the same gradients through
//! candle's autograd, and a small scene fitted to a target view by gradient descent.

mod common;

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use unitedvln::render::splat::backward::{render_view_bwd, render_view_recorded, GaussianGrads, ImageGrads};
use unitedvln::render::splat::op::{pack, splat_render, PARAM_FIXED};
use unitedvln::render::splat::{self, Gaussians, Real, SplatCamera, SplatSettings};

// ---------------------------------------------------------------------------------------
// The f64 reference forward.

const THRESHOLD: f64 = 1.0 / 255.0;
const T_MIN: f64 = 1e-4;

/// Outputs of the reference, and per Gaussian whether some pixel or the projection sits
/// within `band` (relative) of a cut: there the function is not differentiable at the
/// finite-difference step, and those Gaussians are left out (and counted).
struct Reference {
    colour: Vec<f64>,
    alpha: Vec<f64>,
    depth: Vec<f64>,
    near_cut: Vec<bool>,
}

struct Proj64 {
    mean2d: [f64; 2],
    conic: [f64; 3],
    depth: f64,
}

fn rel_near(a: f64, b: f64, band: f64) -> bool {
    (a - b).abs() <= band * b.abs()
}

fn project64(p: &[f64], cam: &SplatCamera, s: &SplatSettings, band: f64, near: &mut bool) -> Option<Proj64> {
    let (m, q, sc, opac) = ([p[0], p[1], p[2]], [p[3], p[4], p[5], p[6]], [p[7], p[8], p[9]], p[10]);
    let rc: [[f64; 3]; 3] = cam.rotation.map(|r| r.map(|v| v as f64));
    let tc = cam.translation.map(|v| v as f64);
    let mc: Vec<f64> = (0..3).map(|i| (0..3).map(|j| rc[i][j] * m[j]).sum::<f64>() + tc[i]).collect();
    if mc[2] < s.near_plane as f64 || mc[2] > s.far_plane as f64 {
        return None;
    }
    let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    let r = [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ];
    // Σ = R S² Rᵀ, then Σc = Rc Σ Rcᵀ.
    let mut cov = [[0f64; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            cov[i][j] = (0..3).map(|k| r[i][k] * sc[k] * sc[k] * r[j][k]).sum();
        }
    }
    let mut covc = [[0f64; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            covc[i][j] = (0..3).map(|a| (0..3).map(|b| rc[i][a] * cov[a][b] * rc[j][b]).sum::<f64>()).sum();
        }
    }
    let (wd, hd) = (cam.width as f64, cam.height as f64);
    let (fx, fy, cx, cy) = (cam.fx as f64, cam.fy as f64, cam.cx as f64, cam.cy as f64);
    let lim_xp = (wd - cx) / fx + 0.3 * (0.5 * wd / fx);
    let lim_xn = cx / fx + 0.3 * (0.5 * wd / fx);
    let lim_yp = (hd - cy) / fy + 0.3 * (0.5 * hd / fy);
    let lim_yn = cy / fy + 0.3 * (0.5 * hd / fy);
    let (u, v) = (mc[0] / mc[2], mc[1] / mc[2]);
    *near |= rel_near(u, lim_xp, band)
        || rel_near(u, -lim_xn, band)
        || rel_near(v, lim_yp, band)
        || rel_near(v, -lim_yn, band);
    let tx = mc[2] * u.clamp(-lim_xn, lim_xp);
    let ty = mc[2] * v.clamp(-lim_yn, lim_yp);
    let zz = mc[2];
    let jm = [[fx / zz, 0.0, -fx * tx / (zz * zz)], [0.0, fy / zz, -fy * ty / (zz * zz)]];
    let mut c2 = [[0f64; 2]; 2];
    for i in 0..2 {
        for j in 0..2 {
            c2[i][j] = (0..3).map(|a| (0..3).map(|b| jm[i][a] * covc[a][b] * jm[j][b]).sum::<f64>()).sum();
        }
    }
    c2[0][0] += s.eps2d as f64;
    c2[1][1] += s.eps2d as f64;
    let det = c2[0][0] * c2[1][1] - c2[0][1] * c2[1][0];
    if det <= 0.0 || opac < THRESHOLD {
        return None;
    }
    let mean2d = [fx * u + cx, fy * v + cy];
    let extend = 3.33f64.min((2.0 * (opac / THRESHOLD).ln()).sqrt());
    let (rx, ry) = ((extend * c2[0][0].sqrt()).ceil(), (extend * c2[1][1].sqrt()).ceil());
    if rx <= 0.0 && ry <= 0.0 {
        return None;
    }
    if mean2d[0] + rx <= 0.0 || mean2d[0] - rx >= wd || mean2d[1] + ry <= 0.0 || mean2d[1] - ry >= hd {
        return None;
    }
    Some(Proj64 { mean2d, conic: [c2[1][1] / det, -c2[0][1] / det, c2[0][0] / det], depth: mc[2] })
}

/// `params`: N × (11 + ch), the packed layout of the candle op, in f64.
fn forward64(params: &[f64], ch: usize, cam: &SplatCamera, s: &SplatSettings, band: f64) -> Reference {
    let cols = PARAM_FIXED + ch;
    let n = params.len() / cols;
    let mut near_cut = vec![false; n];
    let mut vis: Vec<(usize, Proj64)> = Vec::new();
    for i in 0..n {
        if let Some(p) = project64(&params[i * cols..(i + 1) * cols], cam, s, band, &mut near_cut[i]) {
            vis.push((i, p));
        }
    }
    vis.sort_by(|a, b| a.1.depth.total_cmp(&b.1.depth).then(a.0.cmp(&b.0)));
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut out =
        Reference { colour: vec![0.0; w * h * ch], alpha: vec![0.0; w * h], depth: vec![0.0; w * h], near_cut };
    for py in 0..h {
        for px in 0..w {
            let pix = py * w + px;
            let mut t = 1.0f64;
            let mut acc_d = 0.0;
            for (i, p) in &vis {
                let (dx, dy) = (p.mean2d[0] - (px as f64 + 0.5), p.mean2d[1] - (py as f64 + 0.5));
                let c = p.conic;
                let sigma = 0.5 * (c[0] * dx * dx + c[2] * dy * dy) + c[1] * dx * dy;
                let opac = params[i * cols + 10];
                let raw = opac * (-sigma).exp();
                let a = (s.alpha_max as f64).min(raw);
                if sigma >= 0.0 {
                    out.near_cut[*i] |= rel_near(a, THRESHOLD, band) || rel_near(raw, s.alpha_max as f64, band);
                }
                if sigma < 0.0 || a < THRESHOLD {
                    continue;
                }
                let next = t * (1.0 - a);
                out.near_cut[*i] |= rel_near(next, T_MIN, band);
                if next <= T_MIN {
                    break;
                }
                for k in 0..ch {
                    out.colour[pix * ch + k] += params[i * cols + PARAM_FIXED + k] * a * t;
                }
                acc_d += p.depth * a * t;
                t = next;
            }
            for k in 0..ch {
                out.colour[pix * ch + k] += t * s.background.get(k).copied().unwrap_or(0.0) as f64;
            }
            out.alpha[pix] = 1.0 - t;
            out.depth[pix] = if t < 1.0 { acc_d / (1.0 - t) } else { 0.0 };
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// Scenes and the loss.

struct Scene {
    g: Gaussians,
    cams: Vec<SplatCamera>,
    settings: SplatSettings,
}

fn camera(yaw: f32, w: u32, h: u32, f: f32) -> SplatCamera {
    let (c, s) = (yaw.cos(), yaw.sin());
    SplatCamera {
        rotation: [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]],
        translation: [0.05, -0.02, 0.1],
        fx: f,
        fy: f * 1.05,
        cx: w as f32 * 0.5 + 0.7,
        cy: h as f32 * 0.5 - 0.4,
        width: w,
        height: h,
    }
}

/// Random Gaussians in front of the camera. `opacity` is the range opacities are drawn from.
fn random_scene(seed: u64, n: usize, ch: usize, opacity: (f32, f32), spread: f32, cams: Vec<SplatCamera>) -> Scene {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut g = Gaussians { channels: ch, ..Default::default() };
    for _ in 0..n {
        let z = rng.random_range(1.0f32..4.0);
        g.means.push([rng.random_range(-spread..spread) * z, rng.random_range(-spread..spread) * z, z]);
        g.quats.push([0; 4].map(|_| rng.random_range(-1.0f32..1.0)));
        g.scales.push([0; 3].map(|_| rng.random_range(0.05f32.ln()..0.35f32.ln()).exp()));
        g.opacities.push(rng.random_range(opacity.0..opacity.1));
        g.features.extend((0..ch).map(|_| rng.random_range(-0.2f32..1.2)));
    }
    let background = (0..ch).map(|k| 0.1 * k as f32 - 0.05).collect();
    Scene { g, cams, settings: SplatSettings { background, ..SplatSettings::default() } }
}

/// Fixed random weights of the loss L = Σ wc·colour + Σ wa·alpha + Σ wd·depth.
fn loss_weights(seed: u64, cam: &SplatCamera, ch: usize) -> ImageGrads {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let px = (cam.width * cam.height) as usize;
    ImageGrads {
        colour: (0..px * ch).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
        alpha: (0..px).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
        depth: (0..px).map(|_| rng.random_range(-0.1f32..0.1)).collect(),
    }
}

fn loss64(params: &[f64], scene: &Scene, weights: &[ImageGrads], band: f64) -> (f64, Vec<bool>) {
    let ch = scene.g.channels;
    let mut total = 0.0;
    let mut near = vec![false; params.len() / (PARAM_FIXED + ch)];
    for (cam, w) in scene.cams.iter().zip(weights) {
        let r = forward64(params, ch, cam, &scene.settings, band);
        let dot = |a: &[f64], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * *y as f64).sum::<f64>();
        total += dot(&r.colour, &w.colour) + dot(&r.alpha, &w.alpha) + dot(&r.depth, &w.depth);
        near.iter_mut().zip(&r.near_cut).for_each(|(a, b)| *a |= b);
    }
    (total, near)
}

fn analytic(scene: &Scene, weights: &[ImageGrads]) -> GaussianGrads {
    analytic_in(&scene.g, scene, weights)
}

/// The backward pass in the scalar of `g` (f32: the pipeline's; f64: to check the math).
fn analytic_in<S: Real>(g: &Gaussians<S>, scene: &Scene, weights: &[ImageGrads]) -> GaussianGrads<S> {
    let mut total = GaussianGrads::zeros(g.len(), g.channels);
    for (cam, w) in scene.cams.iter().zip(weights) {
        let (img, state) = render_view_recorded(g, cam, &scene.settings);
        let conv = |v: &[f32]| v.iter().map(|&x| S::lit_f32(x)).collect::<Vec<S>>();
        let w = ImageGrads { colour: conv(&w.colour), alpha: conv(&w.alpha), depth: conv(&w.depth) };
        total.add(&render_view_bwd(g, cam, &scene.settings, &state, &img, &w));
    }
    total
}

/// Packed gradients (the candle op's parameter layout) as f64.
fn packed64<S: Real>(v: &GaussianGrads<S>) -> Vec<f64> {
    let f = |x: &S| x.to_f64().unwrap();
    let ch = v.channels;
    let mut out = Vec::new();
    for i in 0..v.means.len() {
        out.extend(v.means[i].iter().map(f));
        out.extend(v.quats[i].iter().map(f));
        out.extend(v.scales[i].iter().map(f));
        out.push(f(&v.opacities[i]));
        out.extend(v.features[i * ch..(i + 1) * ch].iter().map(f));
    }
    out
}

/// Packs gradients as the candle op lays out parameters.
fn packed_grads(v: &GaussianGrads) -> Vec<f32> {
    pack(&Gaussians {
        means: v.means.clone(),
        quats: v.quats.clone(),
        scales: v.scales.clone(),
        opacities: v.opacities.clone(),
        features: v.features.clone(),
        channels: v.channels,
    })
}

const KINDS: [(&str, std::ops::Range<usize>); 5] =
    [("mean", 0..3), ("quaternion", 3..7), ("scale", 7..10), ("opacity", 10..11), ("feature", 11..usize::MAX)];

/// Compares packed gradients per parameter kind: relative error ≤ `rel` where |g| is at
/// least `tiny` × the largest |g| of its kind, absolute ≤ rel·tiny·max elsewhere. Gaussians
/// flagged in `skip` are left out. Returns the largest relative error seen.
fn compare(label: &str, got: &[f64], want: &[f64], cols: usize, skip: &[bool], rel: f64, tiny: f64) -> f64 {
    let n = want.len() / cols;
    let mut worst = 0f64;
    for (kind, range) in KINDS {
        let range = range.start..range.end.min(cols);
        let max = (0..n)
            .filter(|&i| !skip[i])
            .flat_map(|i| range.clone().map(move |c| i * cols + c))
            .map(|k| want[k].abs())
            .fold(0f64, f64::max);
        if max == 0.0 {
            continue;
        }
        for i in (0..n).filter(|&i| !skip[i]) {
            for c in range.clone() {
                let (a, b) = (got[i * cols + c], want[i * cols + c]);
                let err = (a - b).abs();
                if b.abs() >= tiny * max {
                    worst = worst.max(err / b.abs());
                    assert!(
                        err <= rel * b.abs(),
                        "{label}: gaussian {i}, {kind} component {}: analytic {a:e} vs reference {b:e} (relative error {:e})",
                        c - range.start,
                        err / b.abs()
                    );
                } else {
                    assert!(
                        err <= rel * tiny * max,
                        "{label}: gaussian {i}, {kind} component {} (a tiny gradient): analytic {a:e} vs reference {b:e}",
                        c - range.start
                    );
                }
            }
        }
    }
    worst
}

fn finite_differences(label: &str, scene: &Scene) {
    let ch = scene.g.channels;
    let cols = PARAM_FIXED + ch;
    let weights: Vec<ImageGrads> =
        scene.cams.iter().enumerate().map(|(c, cam)| loss_weights(7 + c as u64, cam, ch)).collect();
    let params: Vec<f64> = pack(&scene.g).iter().map(|&v| v as f64).collect();

    // The reference forward agrees with the f32 renderer.
    for cam in &scene.cams {
        let r = forward64(&params, ch, cam, &scene.settings, 0.0);
        let img = splat::render_view(&scene.g, cam, &scene.settings);
        let err = r.colour.iter().zip(&img.colour).map(|(a, b)| (a - *b as f64).abs()).fold(0.0, f64::max);
        let err_a = r.alpha.iter().zip(&img.alpha).map(|(a, b)| (a - *b as f64).abs()).fold(0.0, f64::max);
        assert!(
            err < 1e-4 && err_a < 1e-4,
            "{label}: reference forward differs from the renderer by {err:e} / {err_a:e}"
        );
    }

    let h = 1e-5;
    let (_, skip) = loss64(&params, scene, &weights, 1e-3);
    let mut fd = vec![0f64; params.len()];
    for k in 0..params.len() {
        let mut p = params.clone();
        p[k] = params[k] + h;
        let (lp, _) = loss64(&p, scene, &weights, 0.0);
        p[k] = params[k] - h;
        let (lm, _) = loss64(&p, scene, &weights, 0.0);
        fd[k] = (lp - lm) / (2.0 * h);
    }
    // The backward in f64 against the differences: the bound, 1e-4 relative.
    let got64 = packed64(&analytic_in(&scene.g.to_f64(), scene, &weights));
    let skipped = skip.iter().filter(|&&s| s).count();
    let worst = compare(label, &got64, &fd, cols, &skip, 1e-4, 1e-3);
    // The pipeline's f32 backward against the f64 one. f32 cannot meet 1e-4 everywhere:
    // 1 − α near α = 0.999 and the depth term's 1/(1 − T)² cancel digits (PyTorch's f32
    // autograd differs from its f64 by up to 1.3e-4 on these scenes too), so 2e-3 relative
    // where the gradient is at least 1% of its kind's largest.
    let got32 = packed64(&analytic(scene, &weights));
    let worst32 = compare(&format!("{label} (f32)"), &got32, &got64, cols, &skip, 2e-3, 1e-2);
    eprintln!(
        "{label}: {} Gaussians, {skipped} left out within 0.1% of a cut; worst relative error: \
         f64 backward vs differences {worst:e}, f32 backward vs f64 {worst32:e}",
        scene.g.len()
    );
    assert!(skipped * 5 <= scene.g.len(), "{label}: too many Gaussians near a cut ({skipped})");
}

#[test]
fn gradients_match_finite_differences_on_a_random_scene() {
    finite_differences("random", &random_scene(1, 24, 3, (0.1, 0.95), 0.35, vec![camera(0.3, 40, 32, 30.0)]));
}

#[test]
fn gradients_match_finite_differences_where_pixels_saturate() {
    // Opaque, overlapping Gaussians: the α clamp at 0.999 and the stop at T ≤ 1e-4 bind.
    let scene = random_scene(2, 30, 3, (0.9, 1.0), 0.12, vec![camera(-0.2, 32, 32, 28.0)]);
    let (img, state) = render_view_recorded(&scene.g, &scene.cams[0], &scene.settings);
    assert!(state.transmittance.iter().any(|&t| t < 1e-3), "the scene should saturate some pixels");
    assert!(img.alpha.iter().any(|&a| a > 0.999));
    finite_differences("saturated", &scene);
}

#[test]
fn gradients_match_finite_differences_at_the_frustum_edge() {
    // Centres beyond 1.3 × the half-FOV tangent, where the Jacobian is clamped, whose
    // extent still reaches into the image.
    let mut scene = random_scene(3, 12, 3, (0.3, 0.9), 0.2, vec![camera(0.0, 32, 32, 20.0)]);
    for (i, m) in scene.g.means.iter_mut().enumerate() {
        let side = if i % 2 == 0 { 1.0 } else { -1.0 };
        *m = [side * (1.25 + 0.05 * i as f32), 0.1 * (i as f32 - 6.0) * 0.2, 1.0 + 0.02 * i as f32];
    }
    scene.g.scales.iter_mut().for_each(|s| *s = [0.45, 0.3, 0.4]);
    let proj = splat::project(&scene.g, &scene.cams[0], &scene.settings);
    let lim = (32.0 - scene.cams[0].cx) / 20.0 + 0.3 * 0.8;
    let clamped = proj.iter().zip(&scene.g.means).filter(|(p, m)| p.radius[0] > 0 && (m[0] / m[2]).abs() > lim).count();
    assert!(clamped >= 3, "only {clamped} visible Gaussians with a clamped Jacobian");
    finite_differences("frustum edge", &scene);
}

#[test]
fn gradients_match_finite_differences_with_features_over_two_views() {
    let cams = vec![camera(0.1, 24, 20, 18.0), camera(-0.35, 24, 20, 18.0)];
    finite_differences("5 channels, 2 views", &random_scene(4, 20, 5, (0.2, 0.9), 0.3, cams));
}

#[test]
fn culled_gaussians_get_no_gradient() {
    let mut scene = random_scene(5, 4, 3, (0.5, 0.9), 0.2, vec![camera(0.0, 32, 32, 30.0)]);
    scene.g.means[1] = [0.0, 0.0, -2.0]; // behind the camera
    scene.g.opacities[2] = 1e-3; // below 1/255
    let weights = vec![loss_weights(1, &scene.cams[0], 3)];
    let v = analytic(&scene, &weights);
    for i in [1, 2] {
        assert_eq!(v.means[i], [0.0; 3]);
        assert_eq!(v.quats[i], [0.0; 4]);
        assert_eq!(v.scales[i], [0.0; 3]);
        assert_eq!(v.opacities[i], 0.0);
        assert!(v.features[i * 3..i * 3 + 3].iter().all(|&x| x == 0.0));
    }
    assert!(v.means[0].iter().any(|&x| x != 0.0));
}

#[test]
fn gradients_are_the_same_bits_with_any_thread_count() {
    let scene = random_scene(6, 300, 4, (0.1, 0.95), 0.4, vec![camera(0.2, 64, 48, 40.0)]);
    let weights = vec![loss_weights(2, &scene.cams[0], 4)];
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| analytic(&scene, &weights));
    let many = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(|| analytic(&scene, &weights));
    let bits = |v: &GaussianGrads| packed_grads(v).iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&one), bits(&many));
}

// ---------------------------------------------------------------------------------------
// The candle op.

fn packed_tensor(g: &Gaussians) -> Tensor {
    Tensor::from_vec(pack(g), (g.len(), PARAM_FIXED + g.channels), &Device::Cpu).unwrap()
}

#[test]
fn candle_op_renders_like_the_renderer_and_backpropagates_its_gradients() {
    let scene = random_scene(8, 40, 3, (0.1, 0.95), 0.35, vec![camera(0.25, 40, 32, 30.0)]);
    let cam = &scene.cams[0];
    let ch = 3;
    let var = Var::from_tensor(&packed_tensor(&scene.g)).unwrap();
    let out = splat_render(var.as_tensor(), cam, &scene.settings).unwrap();
    assert_eq!(out.dims(), &[32, 40, ch + 2]);
    let img = splat::render_view(&scene.g, cam, &scene.settings);
    let flat = out.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for p in 0..(40 * 32) {
        assert_eq!(&flat[p * (ch + 2)..p * (ch + 2) + ch], &img.colour[p * ch..(p + 1) * ch]);
        assert_eq!(flat[p * (ch + 2) + ch], img.alpha[p]);
        assert_eq!(flat[p * (ch + 2) + ch + 1], img.depth[p]);
    }
    // L = Σ W ⊙ out, so dL/dout = W: the op's gradient is the backward's on W.
    let w = loss_weights(3, cam, ch);
    let mut wt = Vec::new();
    for p in 0..(40 * 32) {
        wt.extend_from_slice(&w.colour[p * ch..(p + 1) * ch]);
        wt.push(w.alpha[p]);
        wt.push(w.depth[p]);
    }
    let wt = Tensor::from_vec(wt, (32, 40, ch + 2), &Device::Cpu).unwrap();
    let loss = (out * wt).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let got = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let want = packed_grads(&analytic(&scene, &[w]));
    assert_eq!(got, want);
}

#[test]
fn candle_op_chains_through_cat_and_activations() {
    // The heads' parameterisation: opacity = sigmoid(o), scale = exp(s). The chained
    // gradient of o and s is the op's times the activation's derivative.
    let scene = random_scene(9, 10, 3, (0.2, 0.8), 0.3, vec![camera(0.0, 32, 32, 28.0)]);
    let cam = &scene.cams[0];
    let dev = Device::Cpu;
    let n = scene.g.len();
    let t = |v: Vec<f32>, c: usize| Tensor::from_vec(v, (n, c), &dev).unwrap();
    let means = Var::from_tensor(&t(scene.g.means.concat(), 3)).unwrap();
    let quats = t(scene.g.quats.concat(), 4);
    let log_scales = Var::from_tensor(&t(scene.g.scales.concat(), 3).log().unwrap()).unwrap();
    let logits = Var::from_tensor(&t(scene.g.opacities.iter().map(|o| (o / (1.0 - o)).ln()).collect(), 1)).unwrap();
    let colours = t(scene.g.features.clone(), 3);
    let params = Tensor::cat(
        &[
            means.as_tensor(),
            &quats,
            &log_scales.as_tensor().exp().unwrap(),
            &candle_nn::ops::sigmoid(logits.as_tensor()).unwrap(),
            &colours,
        ],
        1,
    )
    .unwrap();
    let out = splat_render(&params, cam, &scene.settings).unwrap();
    let loss = out.sqr().unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();

    // Direct: dL/dout = 2·out.
    let params_g = unitedvln::render::splat::op::unpack(&params.flatten_all().unwrap().to_vec1().unwrap(), 14).unwrap();
    let (img, state) = render_view_recorded(&params_g, cam, &scene.settings);
    let ch = 3;
    let w = ImageGrads {
        colour: img.colour.iter().map(|v| 2.0 * v).collect(),
        alpha: img.alpha.iter().map(|v| 2.0 * v).collect(),
        depth: img.depth.iter().map(|v| 2.0 * v).collect(),
    };
    let v = render_view_bwd(&params_g, cam, &scene.settings, &state, &img, &w);
    let gm = grads.get(means.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(gm, v.means.concat());
    let gs = grads.get(log_scales.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let go = grads.get(logits.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for i in 0..n {
        for k in 0..3 {
            let want = v.scales[i][k] * params_g.scales[i][k];
            assert!((gs[3 * i + k] - want).abs() <= 1e-5 * want.abs().max(1e-3), "scale {i}.{k}");
        }
        let o = params_g.opacities[i];
        let want = v.opacities[i] * o * (1.0 - o);
        assert!((go[i] - want).abs() <= 1e-5 * want.abs().max(1e-3), "opacity {i}");
    }
    let _ = ch;
}

fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let mse = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>() / a.len() as f64;
    10.0 * (1.0 / mse).log10()
}

#[test]
fn gradient_descent_fits_a_view() {
    // Target: a view of 12 Gaussians. Start: the same Gaussians moved, resized, recoloured
    // and made more transparent. Adam on means, log-scales, opacity logits, quaternions and
    // colours through the op must bring the render above 30 dB PSNR; a wrong gradient
    // anywhere stalls it well below.
    let cam = camera(0.0, 32, 32, 30.0);
    let target_scene = random_scene(10, 12, 3, (0.6, 0.95), 0.25, vec![cam]);
    let target = splat::render_view(&target_scene.g, &cam, &target_scene.settings).colour;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut start = target_scene.g.clone();
    for i in 0..start.len() {
        start.means[i] = start.means[i].map(|v| v + rng.random_range(-0.06f32..0.06));
        start.scales[i] = start.scales[i].map(|v| v * rng.random_range(0.75f32..1.3));
        start.opacities[i] *= 0.7;
        for k in 0..3 {
            start.features[i * 3 + k] = rng.random_range(0.2f32..0.8);
        }
    }
    let dev = Device::Cpu;
    let n = start.len();
    let t = |v: Vec<f32>, c: usize| Tensor::from_vec(v, (n, c), &dev).unwrap();
    let means = Var::from_tensor(&t(start.means.concat(), 3)).unwrap();
    let quats = Var::from_tensor(&t(start.quats.concat(), 4)).unwrap();
    let log_scales = Var::from_tensor(&t(start.scales.concat(), 3).log().unwrap()).unwrap();
    let logits = Var::from_tensor(&t(start.opacities.iter().map(|o| (o / (1.0 - o)).ln()).collect(), 1)).unwrap();
    let colours = Var::from_tensor(&t(start.features.clone(), 3)).unwrap();
    let vars = vec![means.clone(), quats.clone(), log_scales.clone(), logits.clone(), colours.clone()];
    use candle_nn::Optimizer;
    let mut opt =
        candle_nn::AdamW::new(vars, candle_nn::ParamsAdamW { lr: 0.01, weight_decay: 0.0, ..Default::default() })
            .unwrap();
    let target_t = Tensor::from_vec(target.clone(), (32, 32, 3), &dev).unwrap();
    let first = {
        let g = &start;
        psnr(&splat::render_view(g, &cam, &target_scene.settings).colour, &target)
    };
    let mut best = 0f64;
    for _ in 0..400 {
        let params = Tensor::cat(
            &[
                means.as_tensor(),
                quats.as_tensor(),
                &log_scales.as_tensor().exp().unwrap(),
                &candle_nn::ops::sigmoid(logits.as_tensor()).unwrap(),
                colours.as_tensor(),
            ],
            1,
        )
        .unwrap();
        let out = splat_render(&params, &cam, &target_scene.settings).unwrap();
        let rgb = out.narrow(2, 0, 3).unwrap();
        let loss = (rgb.clone() - &target_t).unwrap().sqr().unwrap().mean_all().unwrap();
        let value = loss.to_scalar::<f32>().unwrap() as f64;
        best = best.max(10.0 * (1.0 / value).log10());
        if best > 30.0 {
            break;
        }
        opt.backward_step(&loss).unwrap();
    }
    eprintln!("fit: {first:.1} dB at the start, {best:.1} dB reached");
    assert!(first < 22.0, "the start should be far from the target ({first:.1} dB)");
    assert!(best > 30.0, "gradient descent reached only {best:.1} dB");
}

// ---------------------------------------------------------------------------------------
// PyTorch autograd through gsplat's forward (tools/gsplat_grad_golden.py).

fn golden(name: &str) {
    let case = common::gsplat_case::load_from("gsplat_grad", name);
    let scene = Scene { g: case.gaussians(), cams: case.cameras(), settings: case.settings() };
    let (w, h, ch) = (case.u("width") as usize, case.u("height") as usize, case.u("channels") as usize);
    let px = w * h;
    let weights: Vec<ImageGrads> = (0..scene.cams.len())
        .map(|c| ImageGrads {
            colour: case.a("w_colors")[c * px * ch..(c + 1) * px * ch].to_vec(),
            alpha: case.a("w_alphas")[c * px..(c + 1) * px].to_vec(),
            depth: case.a("w_depths")[c * px..(c + 1) * px].to_vec(),
        })
        .collect();
    // The forward the gradients belong to.
    for (c, cam) in scene.cams.iter().enumerate() {
        let img = splat::render_view(&scene.g, cam, &scene.settings);
        let gold = &case.a("render_colors")[c * px * ch..(c + 1) * px * ch];
        let err = img.colour.iter().zip(gold).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(err < 1e-5, "{name}: camera {c}: colours differ from the golden forward by {err:e}");
    }
    let packed_gold = |suffix: &str| -> Vec<f64> {
        let a = |k: &str| case.a(&format!("{k}{suffix}")).to_vec();
        let (m, q, s, o, f) = (a("v_means"), a("v_quats"), a("v_scales"), a("v_opacities"), a("v_colors"));
        let mut out = Vec::new();
        for i in 0..scene.g.len() {
            out.extend(
                m[3 * i..3 * i + 3].iter().chain(&q[4 * i..4 * i + 4]).chain(&s[3 * i..3 * i + 3]).map(|&v| v as f64),
            );
            out.push(o[i] as f64);
            out.extend(f[i * ch..(i + 1) * ch].iter().map(|&v| v as f64));
        }
        out
    };
    let skip: Vec<bool> = case.a("near_threshold").iter().map(|&v| v != 0.0).collect();
    let cols = PARAM_FIXED + ch;
    let got64 = packed64(&analytic_in(&scene.g.to_f64(), &scene, &weights));
    let worst64 = compare(&format!("{name} (f64)"), &got64, &packed_gold("_f64"), cols, &skip, 1e-4, 1e-3);
    let got32 = packed64(&analytic(&scene, &weights));
    let worst32 = compare(&format!("{name} (f32)"), &got32, &packed_gold(""), cols, &skip, 2e-3, 1e-2);
    eprintln!(
        "{name}: {} Gaussians ({} at a cut, left out); worst relative error against autograd: \
         f64 {worst64:e}, f32 {worst32:e}",
        scene.g.len(),
        skip.iter().filter(|&&s| s).count()
    );
}

#[test]
fn gradients_match_pytorch_autograd_one_gaussian() {
    golden("one");
}

#[test]
fn gradients_match_pytorch_autograd_overlapping() {
    golden("overlap");
}

#[test]
fn gradients_match_pytorch_autograd_at_the_frustum_edge() {
    golden("frustum_edge");
}

#[test]
fn gradients_match_pytorch_autograd_with_8_channels() {
    golden("features_8");
}

#[test]
fn gradients_match_pytorch_autograd_on_200_gaussians() {
    golden("random_200");
}
