//! Volume rendering of the feature cloud (Eq. 8–11) against a brute-force reference written
//! here from the equations (plain loops, f64, its own neighbour search and network
//! evaluation), and the properties the sampling must have.

use std::collections::HashMap;

use candle_core::{DType, Tensor};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use unitedvln::dataset::feature_cloud::FeatureCloud;
use unitedvln::geometry::{Intrinsics, Pose};
use unitedvln::render::volume::sampling::{find_peaks, hnr_density, hnr_pick, sample_rays};
use unitedvln::render::volume::{
    CloudIndex, RayGrid, RenderPath, Sampling, VolumeNet, VolumeNetConfig, VolumeRenderer, VolumeSettings,
};

fn tiny_network(feature: usize) -> VolumeNetConfig {
    VolumeNetConfig {
        feature,
        width: 8,
        radiance_hidden: 6,
        radiance_layers: 2,
        density_hidden: 4,
        view_layers: 1,
        view_heads: 2,
        view_mlp: 10,
        embedding: 5,
    }
}

fn tiny_settings(side: u32) -> VolumeSettings {
    VolumeSettings { rays: side, network: tiny_network(6), ..VolumeSettings::default() }
}

/// `n` points in a box in front of a camera at the origin looking along −Z (heading 0),
/// all at z ≤ −1.5, with random directions, scales and features.
fn small_cloud(n: usize, width: usize, seed: u64) -> FeatureCloud {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut cloud = FeatureCloud { width, ..FeatureCloud::default() };
    for _ in 0..n {
        let p = [rng.random_range(-2.0..2.0), rng.random_range(0.3..2.3), rng.random_range(-5.0..-1.5)];
        let f: Vec<f32> = (0..width).map(|_| rng.random_range(-1.0..1.0)).collect();
        cloud.push(p, rng.random_range(0.0..std::f32::consts::TAU), rng.random_range(0.05..0.3), &f);
    }
    cloud
}

fn camera(heading: f64) -> (Pose, Intrinsics) {
    (Pose::from_heading(Vector3::new(0.1, 1.25, 0.0), heading), Intrinsics::from_hfov(64, 48, 90.0))
}

fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

// ---------------------------------------------------------------------------------------
// The reference: Eq. 8–11 and compositing as written, one sample and one neighbour at a
// time, in f64, reading the network's weights as plain arrays.

struct Reference {
    w: HashMap<String, (Vec<f64>, Vec<usize>)>,
    cfg: VolumeNetConfig,
}

impl Reference {
    fn new(net: &VolumeNet) -> Reference {
        let w = net.tensors().iter().map(|(k, t)| (k.clone(), (values(t), t.dims().to_vec()))).collect();
        Reference { w, cfg: net.config.clone() }
    }

    fn get(&self, name: &str) -> &[f64] {
        &self.w[name].0
    }

    /// y = W x + b with W (out × in) row-major.
    fn matvec(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let (w, shape) = &self.w[name];
        let (out, inp) = (shape[0], shape[1]);
        assert_eq!(x.len(), inp);
        (0..out).map(|o| (0..inp).map(|i| w[o * inp + i] * x[i]).sum()).collect()
    }

    fn linear(&self, name: &str, x: &[f64]) -> Vec<f64> {
        let y = self.matvec(&format!("{name}.weight"), x);
        let b = self.get(&format!("{name}.bias"));
        y.iter().zip(b).map(|(a, b)| a + b).collect()
    }

    /// f_{q,h,k} = W_f f_k + W_p g_k + b_1.
    fn phi1(&self, f: &[f64], g: &[f64; 6]) -> Vec<f64> {
        let a = self.matvec("phi1.feature.weight", f);
        let b = self.matvec("phi1.position.weight", g);
        let c = self.get("phi1.bias");
        (0..a.len()).map(|i| a[i] + b[i] + c[i]).collect()
    }

    /// r = φ2(f′, v).
    fn phi2(&self, f: &[f64], v: &[f64; 3]) -> Vec<f64> {
        let mut x: Vec<f64> = f.iter().chain(v.iter()).copied().collect();
        for l in 0..self.cfg.radiance_layers {
            x = self.linear(&format!("phi2.layers.{l}"), &x).into_iter().map(|a| a.max(0.0)).collect();
        }
        self.linear("phi2.out", &x)
    }

    /// σ_k = softplus(φ3(f_{q,h,k})).
    fn phi3(&self, f: &[f64]) -> f64 {
        let h: Vec<f64> = self.linear("phi3.hidden", f).into_iter().map(|a| a.max(0.0)).collect();
        let o = self.linear("phi3.out", &h)[0];
        (1.0 + o.exp()).ln()
    }

    fn layer_norm(&self, x: &[f64], name: &str) -> Vec<f64> {
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n;
        let (w, b) = (self.get(&format!("{name}.weight")), self.get(&format!("{name}.bias")));
        x.iter().enumerate().map(|(i, a)| (a - mean) / (var + 1e-5).sqrt() * w[i] + b[i]).collect()
    }

    /// φf on one view's tokens (side² × C).
    fn phi_f(&self, tokens: &[Vec<f64>]) -> Vec<f64> {
        let c = self.cfg.width;
        let pos = self.get("phi_f.position_embedding");
        let mut x: Vec<Vec<f64>> = std::iter::once(self.get("phi_f.class_token").to_vec())
            .chain(tokens.iter().cloned())
            .enumerate()
            .map(|(t, v)| v.iter().enumerate().map(|(i, a)| a + pos[t * c + i]).collect())
            .collect();
        let (heads, dh) = (self.cfg.view_heads, c / self.cfg.view_heads);
        for l in 0..self.cfg.view_layers {
            let p = format!("phi_f.layers.{l}");
            let qkv: Vec<Vec<f64>> = x
                .iter()
                .map(|t| self.linear(&format!("{p}.attention.qkv"), &self.layer_norm(t, &format!("{p}.norm1"))))
                .collect();
            let n = x.len();
            let mut mixed = vec![vec![0.0; c]; n];
            for h in 0..heads {
                for i in 0..n {
                    let scores: Vec<f64> = (0..n)
                        .map(|j| {
                            (0..dh).map(|d| qkv[i][h * dh + d] * qkv[j][c + h * dh + d]).sum::<f64>()
                                / (dh as f64).sqrt()
                        })
                        .collect();
                    let m = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = scores.iter().map(|s| (s - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for j in 0..n {
                        for d in 0..dh {
                            mixed[i][h * dh + d] += e[j] / z * qkv[j][2 * c + h * dh + d];
                        }
                    }
                }
            }
            for i in 0..n {
                let o = self.linear(&format!("{p}.attention.out"), &mixed[i]);
                for d in 0..c {
                    x[i][d] += o[d];
                }
                let y = self.layer_norm(&x[i], &format!("{p}.norm2"));
                let hidden: Vec<f64> = self.linear(&format!("{p}.mlp.fc1"), &y).into_iter().map(gelu).collect();
                let y = self.linear(&format!("{p}.mlp.fc2"), &hidden);
                for d in 0..c {
                    x[i][d] += y[d];
                }
            }
        }
        self.linear("phi_f.head", &self.layer_norm(&x[0], "phi_f.norm"))
    }
}

/// GELU with erf from Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7).
fn gelu(x: f64) -> f64 {
    let z = x / 2f64.sqrt();
    let t = 1.0 / (1.0 + 0.3275911 * z.abs());
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    let erf = (1.0 - poly * (-z * z).exp()).copysign(z);
    0.5 * x * (1.0 + erf)
}

struct ReferenceRay {
    feature: Vec<f64>,
    opacity: f64,
    /// Samples with at least one neighbour.
    occupied: usize,
}

/// Brute force over the whole cloud: the `k` nearest within `radius` of `p`, by (distance,
/// index), and the distance of the nearest point.
fn brute_force_neighbours(cloud: &FeatureCloud, p: &[f64; 3], k: usize, radius: f64) -> (Vec<(f64, u32)>, f64) {
    let mut all: Vec<(f64, u32)> = (0..cloud.len())
        .map(|i| {
            let h = cloud.xyz[i];
            let d = ((h[0] as f64 - p[0]).powi(2) + (h[1] as f64 - p[1]).powi(2) + (h[2] as f64 - p[2]).powi(2)).sqrt();
            (d, i as u32)
        })
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let nearest = all.first().map_or(f64::INFINITY, |e| e.0);
    (all.into_iter().filter(|e| e.0 <= radius).take(k).collect(), nearest)
}

/// One ray rendered from the equations: every one of the `samples` uniform planar depths,
/// neighbours by scanning every point, skipped when none is within R.
fn reference_ray(
    r: &Reference,
    cloud: &FeatureCloud,
    s: &VolumeSettings,
    cam: &(Pose, Intrinsics),
    u: f64,
    v: f64,
) -> ReferenceRay {
    let (pose, intr) = cam;
    let m = pose.rotation.matrix();
    let local = [(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0];
    let d: [f64; 3] = [0, 1, 2].map(|i| (0..3).map(|j| m[(i, j)] * local[j]).sum());
    let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let unit = d.map(|a| a / norm);
    let yaw = (-d[0]).atan2(-d[2]);
    let o = [pose.translation.x, pose.translation.y, pose.translation.z];
    let spacing = (s.far - s.near) / (s.samples - 1) as f64;
    let mut transmittance = 1.0;
    let mut feature = vec![0.0; r.cfg.width];
    let (mut opacity, mut occupied) = (0.0, 0);
    for j in 0..s.samples {
        let t = s.near + spacing * j as f64;
        let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
        let (near, _) = brute_force_neighbours(cloud, &p, s.neighbours, s.query_radius);
        if near.is_empty() {
            continue; // σ = 0: the sample neither adds nor absorbs.
        }
        occupied += 1;
        let total: f64 = near.iter().map(|&(dist, _)| 1.0 / dist.max(1e-3)).sum();
        let mut f_prime = vec![0.0; r.cfg.width];
        let mut sigma = 0.0;
        for &(dist, i) in &near {
            let i = i as usize;
            let h = cloud.xyz[i];
            let delta = [h[0] as f64 - p[0], h[1] as f64 - p[1], h[2] as f64 - p[2]];
            // Camera frame: the transpose of the camera-to-world rotation.
            let cam_d: [f64; 3] = [0, 1, 2].map(|a| (0..3).map(|b| m[(b, a)] * delta[b]).sum());
            let rel = cloud.theta[i] as f64 - yaw;
            let sk = cloud.scale[i] as f64;
            let g = [cam_d[0], cam_d[1], cam_d[2], rel.sin(), rel.cos(), sk];
            let f: Vec<f64> = cloud.feature(i).iter().map(|&a| a as f64).collect();
            let fqh = r.phi1(&f, &g);
            let c = sk * (1.0 / dist.max(1e-3)) / total;
            for (a, b) in f_prime.iter_mut().zip(&fqh) {
                *a += c * b;
            }
            sigma += r.phi3(&fqh) * sk * (1.0 / dist.max(1e-3)) / total; // γ_k = s_k
        }
        let radiance = r.phi2(&f_prime, &unit);
        let alpha = 1.0 - (-sigma * spacing).exp();
        let w = transmittance * alpha;
        for (a, b) in feature.iter_mut().zip(&radiance) {
            *a += w * b;
        }
        opacity += w;
        transmittance *= 1.0 - alpha;
    }
    ReferenceRay { feature, opacity, occupied }
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * b.abs().max(1.0)
}

#[test]
fn rendering_matches_the_brute_force_reference() {
    let side = 4;
    let settings = tiny_settings(side);
    let cloud = small_cloud(48, 6, 7);
    let net = VolumeNet::random(&settings.network, side, 3, DType::F32).unwrap();
    let reference = Reference::new(&net);
    let renderer = VolumeRenderer::with_net(&settings, net).unwrap();
    let cameras = [camera(0.0), camera(0.4)];
    let out = renderer.render(&cloud, &cameras).unwrap();
    let features = values(&out.rendered.features);
    let opacity = values(&out.rendered.opacity);
    let embeddings = values(&out.embeddings);
    let c = settings.network.width;
    let mut covered = 0;
    let mut occupied_total = 0;
    for (vi, cam) in cameras.iter().enumerate() {
        let mut tokens = Vec::new();
        for a in 0..side {
            for b in 0..side {
                let ray = vi * 16 + (a * side + b) as usize;
                let u = (b as f64 + 0.5) * cam.1.width as f64 / side as f64;
                let v = (a as f64 + 0.5) * cam.1.height as f64 / side as f64;
                let want = reference_ray(&reference, &cloud, &settings, cam, u, v);
                occupied_total += want.occupied;
                if want.opacity > 1e-3 {
                    covered += 1;
                }
                assert!(
                    close(opacity[ray], want.opacity, 1e-5),
                    "ray {ray}: opacity {} against the reference's {}",
                    opacity[ray],
                    want.opacity
                );
                for k in 0..c {
                    assert!(
                        close(features[ray * c + k], want.feature[k], 1e-5),
                        "ray {ray}, channel {k}: {} against the reference's {}",
                        features[ray * c + k],
                        want.feature[k]
                    );
                }
                tokens.push(want.feature);
            }
        }
        let want = reference.phi_f(&tokens);
        for (k, w) in want.iter().enumerate() {
            let got = embeddings[vi * settings.network.embedding + k];
            assert!(close(got, *w, 1e-5), "view {vi}, embedding {k}: {got} against the reference's {w}");
        }
    }
    // The case is not trivial: most rays see the cloud, and it absorbs a real share.
    assert!(covered >= 12, "only {covered} of 32 rays are covered");
    assert_eq!(out.samples.len(), occupied_total, "the search keeps exactly the samples with neighbours");
    assert!(opacity.iter().copied().fold(0.0, f64::max) > 0.05);
}

#[test]
fn a_ray_through_empty_space_has_zero_weight_and_feature() {
    let side = 4;
    let settings = tiny_settings(side);
    let cloud = small_cloud(48, 6, 11);
    let renderer =
        VolumeRenderer::with_net(&settings, VolumeNet::random(&settings.network, side, 5, DType::F32).unwrap())
            .unwrap();
    // View 1 looks along +Z, away from every point (all at z ≤ −1.5 m, ≥ 1.5 m from its rays).
    let out = renderer.render(&cloud, &[camera(0.0), camera(std::f64::consts::PI)]).unwrap();
    let features = values(&out.rendered.features);
    let opacity = values(&out.rendered.opacity);
    let c = settings.network.width;
    for ray in 16..32 {
        assert_eq!(opacity[ray], 0.0, "ray {ray}");
        assert!(features[ray * c..(ray + 1) * c].iter().all(|&v| v == 0.0), "ray {ray} has a feature");
    }
    assert!((0..out.samples.len()).all(|s| out.samples.ray_of(s) < 16), "no sample of the empty view is rendered");
    assert!(opacity[..16].iter().any(|&o| o > 0.0), "the other view does see the cloud");
}

#[test]
fn search_then_query_equals_dense_where_skipped_samples_have_no_neighbours() {
    let side = 4;
    let stq = tiny_settings(side);
    let dense = VolumeSettings { sampling: Sampling::Dense, ..stq.clone() };
    let cloud = small_cloud(64, 6, 13);
    let cameras = [camera(0.0), camera(-0.6), camera(0.9)];
    let render = |s: &VolumeSettings| {
        VolumeRenderer::with_net(s, VolumeNet::random(&s.network, side, 9, DType::F32).unwrap())
            .unwrap()
            .render(&cloud, &cameras)
            .unwrap()
    };
    let (a, b) = (render(&stq), render(&dense));
    assert_eq!(b.samples.len(), 48 * 256, "dense renders every sample");
    assert!(a.samples.len() < b.samples.len() / 2, "the search skips most samples: {} kept", a.samples.len());
    // Every sample dense has and the search skipped has no neighbour.
    let kept: std::collections::HashSet<u32> = a.samples.slot.iter().copied().collect();
    for s in 0..b.samples.len() {
        if !kept.contains(&b.samples.slot[s]) {
            assert!(b.samples.neighbours(s).is_empty(), "slot {} was skipped but has neighbours", b.samples.slot[s]);
        }
    }
    for (x, y) in [
        (&a.rendered.features, &b.rendered.features),
        (&a.rendered.opacity, &b.rendered.opacity),
        (&a.embeddings, &b.embeddings),
    ] {
        let (x, y) = (values(x), values(y));
        assert_eq!(x.len(), y.len());
        for (i, (p, q)) in x.iter().zip(&y).enumerate() {
            assert!(close(*p, *q, 1e-6), "entry {i}: search-then-query {p}, dense {q}");
        }
    }
    assert!(values(&a.rendered.opacity).iter().any(|&o| o > 0.01));
}

#[test]
fn every_sample_gets_the_brute_force_neighbours_and_the_search_keeps_exactly_the_occupied() {
    // A dense cloud (K saturated for long stretches, so each query is bounded by the last
    // full sample's K-th distance) around the cameras, with duplicated points for ties.
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    let mut cloud = FeatureCloud { width: 2, ..FeatureCloud::default() };
    for i in 0..1500 {
        let p: [f32; 3] = if i % 30 == 29 {
            cloud.xyz[i - 7]
        } else {
            [rng.random_range(-3.0..3.0), rng.random_range(0.0..2.5), rng.random_range(-6.0..2.0)]
        };
        cloud.push(p, 0.0, 0.1, &[0.0, 0.0]);
    }
    let cameras = [camera(0.0), camera(2.1), camera(-1.2)];
    let rays = RayGrid::new(&cameras, 3);
    let index = CloudIndex::new(&cloud);
    for (k, radius, search_radius, sampling) in [
        (8, 0.6, 0.6, Sampling::SearchThenQuery),
        (8, 0.6, 0.6, Sampling::Dense),
        (4, 0.5, 0.8, Sampling::SearchThenQuery),
        (12, 0.8, 0.3, Sampling::SearchThenQuery),
    ] {
        let settings = VolumeSettings {
            rays: 3,
            samples: 128,
            far: 8.0,
            neighbours: k,
            query_radius: radius,
            search_radius,
            sampling,
            ..VolumeSettings::default()
        };
        let samples = sample_rays(&index, &rays, &settings);
        let (mut full, mut kept) = (0, 0);
        let mut at = 0;
        for r in 0..rays.len() {
            for j in 0..settings.samples {
                let depth = 8.0 * j as f64 / (settings.samples - 1) as f64;
                let p = rays.point(r, depth);
                let (want, nearest) = brute_force_neighbours(&cloud, &p, k, radius);
                let occupied = sampling == Sampling::Dense || nearest <= search_radius;
                let slot = (r * settings.samples + j) as u32;
                let here = at < samples.len() && samples.slot[at] == slot;
                assert_eq!(here, occupied, "{sampling:?} k {k}: ray {r} sample {j} kept {here}, occupied {occupied}");
                if !here {
                    continue;
                }
                let got: Vec<u32> = samples.neighbours(at).map(|e| samples.point[e]).collect();
                let want_ids: Vec<u32> = want.iter().map(|e| e.1).collect();
                assert_eq!(got, want_ids, "{sampling:?} k {k}: ray {r} sample {j}");
                full += usize::from(want.len() == k);
                kept += 1;
                at += 1;
            }
        }
        assert_eq!(at, samples.len());
        assert!(full > 150, "{sampling:?} k {k}: only {full} of {kept} samples have K neighbours");
    }
}

#[test]
fn hnr_peaks_and_picks_follow_its_rule_on_hand_built_densities() {
    let x = [0.1, 0.5, 0.2, 0.2, 0.9, 0.9, 0.9, 0.3, 0.3, 0.4, 0.35, 0.35, 0.6, 0.1, 0.1, 0.8];
    // Peaks: 1; the plateau 4..=6 at its middle 5; 9; 12. Not 15 (an end), not 10..=11
    // (a plateau after a fall).
    assert_eq!(find_peaks(&x), vec![1, 5, 9, 12]);
    // 4 peaks: k = max(4, 8 − 4) = 4 densest {4, 5, 6, 15}, then the first 4 peaks.
    assert_eq!(hnr_pick(&x, 8), vec![1, 4, 5, 5, 6, 9, 12, 15]);
    // One peak (at 3): k = 7 densest, ties to the nearer sample, plus that peak.
    let y = [0.2, 0.2, 0.2, 0.7, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2];
    assert_eq!(find_peaks(&y), vec![3]);
    assert_eq!(hnr_pick(&y, 8), vec![0, 1, 2, 3, 3, 4, 5, 6]);
    // Missing neighbours count as R: 1 / (0.2 + 0.3 + 2·1).
    assert!((hnr_density(&[0.2, 0.3], 4, 1.0) - 0.4).abs() < 1e-15);
}

#[test]
fn hnr_variant_renders_the_samples_its_rule_picks_on_a_hand_built_ray() {
    // One ray (1×1 grid: the optical axis) and two points on it at planar depths 3.01 and
    // 6.005 m. Samples are 10/255 m apart; with K = 4 and R = 1 the proxy is
    // 1/(d + 3 m) within 1 m of a point and 1/4 elsewhere, so its peaks are the samples
    // nearest each point (77 and 153), and the six densest are 153, 77, 76, 154, 152, 78
    // (distances 0.005, 0.0096, 0.0296, 0.0342, 0.0442, 0.0488 m).
    let settings = VolumeSettings { rays: 1, network: tiny_network(6), ..VolumeSettings::hnr() };
    assert_eq!((settings.neighbours, settings.hnr_samples_per_ray), (4, 8));
    let cam = camera(0.3);
    let rays = RayGrid::new(&[cam], 1);
    let mut cloud = FeatureCloud { width: 6, ..FeatureCloud::default() };
    for t in [3.01, 6.005] {
        let p = rays.point(0, t);
        cloud.push([p[0] as f32, p[1] as f32, p[2] as f32], 0.3, 0.1, &[0.5; 6]);
    }
    let index = CloudIndex::new(&cloud);
    let samples = sample_rays(&index, &rays, &settings);
    let picked = [76, 77, 77, 78, 152, 153, 153, 154];
    let step = 10.0 / 255.0;
    assert_eq!(samples.len(), 8);
    for (i, &j) in picked.iter().enumerate() {
        assert!(
            (samples.depth[i] - j as f64 * step).abs() < 1e-12,
            "sample {i} at {} m, want sample {j}",
            samples.depth[i]
        );
        let want_delta = picked.get(i + 1).map_or(1e10, |&n| (n - j) as f64 * step);
        assert!((samples.delta[i] - want_delta).abs() < 1e-9, "δ of sample {i}");
        assert_eq!(samples.slot[i], i as u32);
    }
    // The picked samples carry their neighbours (both points are 3 m apart: one each).
    assert!((0..8).all(|s| samples.neighbours(s).len() == 1));
    let renderer =
        VolumeRenderer::with_net(&settings, VolumeNet::random(&settings.network, 1, 1, DType::F32).unwrap()).unwrap();
    let out = renderer.render(&cloud, &[cam]).unwrap();
    assert!(values(&out.rendered.opacity)[0] > 0.0);
}

fn loss(net: &VolumeNet, cloud: &FeatureCloud, cameras: &[(Pose, Intrinsics)], settings: &VolumeSettings) -> Tensor {
    let rays = RayGrid::new(cameras, settings.rays);
    let index = CloudIndex::new(cloud);
    let samples = sample_rays(&index, &rays, settings);
    let out = net.render_rays(cloud, &samples, &rays).unwrap();
    let emb = net.embed_views(&out.features).unwrap();
    // Fixed, uneven weights so no term cancels by symmetry.
    let probe = Tensor::arange(0u32, emb.elem_count() as u32, emb.device())
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .affine(0.37, -1.1)
        .unwrap()
        .sin()
        .unwrap()
        .reshape(emb.shape())
        .unwrap();
    let a = (emb * probe).unwrap().sum_all().unwrap();
    let b = out.features.sqr().unwrap().sum_all().unwrap();
    let c = out.opacity.sum_all().unwrap();
    ((a + b).unwrap() + c).unwrap()
}

#[test]
fn gradients_reach_every_network_and_match_finite_differences() {
    let side = 2;
    let settings = VolumeSettings { samples: 64, far: 6.0, ..tiny_settings(side) };
    let cloud = small_cloud(24, 6, 17);
    let cameras = [camera(0.0), camera(0.3)];
    let base = VolumeNet::random(&settings.network, side, 21, DType::F64).unwrap();
    let (net, vars) = base.trainable().unwrap();
    let l = loss(&net, &cloud, &cameras, &settings);
    let grads = l.backward().unwrap();
    for (name, var) in &vars {
        let g = values(grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}")));
        assert!(g.iter().any(|&v| v != 0.0), "{name}: all gradients zero");
    }
    // One weight of each network: the entry with the largest gradient (a ReLU can leave
    // single entries at exactly zero, which would check nothing).
    let checks = [
        "phi1.feature.weight",
        "phi1.position.weight",
        "phi1.bias",
        "phi2.layers.0.weight",
        "phi2.layers.1.bias",
        "phi2.out.weight",
        "phi3.hidden.weight",
        "phi3.out.bias",
        "phi_f.layers.0.attention.qkv.weight",
        "phi_f.layers.0.mlp.fc1.weight",
        "phi_f.position_embedding",
        "phi_f.head.weight",
    ];
    let h = 1e-6;
    for name in checks {
        let var = &vars.iter().find(|(n, _)| n == name).unwrap().1;
        let g = values(grads.get(var.as_tensor()).unwrap());
        let entry = (0..g.len()).max_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs())).unwrap();
        let analytic = g[entry];
        let at = |delta: f64| -> f64 {
            let mut tensors = base.tensors().clone();
            let t = &tensors[name];
            let mut v = values(t);
            v[entry] += delta;
            tensors.insert(name.to_string(), Tensor::from_vec(v, t.dims(), t.device()).unwrap());
            let n = VolumeNet::from_tensors(&settings.network, side, tensors, DType::F64, "test").unwrap();
            values(&loss(&n, &cloud, &cameras, &settings))[0]
        };
        let numeric = (at(h) - at(-h)) / (2.0 * h);
        assert!(
            (analytic - numeric).abs() <= 1e-6 * analytic.abs().max(1.0),
            "{name}[{entry}]: backward {analytic}, finite differences {numeric}"
        );
        assert!(analytic != 0.0, "{name}[{entry}]: zero gradient");
    }
}

#[test]
fn weights_round_trip_through_safetensors_and_bad_files_are_named() {
    let side = 2;
    let settings = tiny_settings(side);
    let net = VolumeNet::random(&settings.network, side, 4, DType::F32).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("volume.safetensors");
    net.save(&path).unwrap();
    let file = VolumeSettings { weights: path.display().to_string(), ..settings.clone() };
    let cloud = small_cloud(32, 6, 2);
    let a = VolumeRenderer::with_net(&settings, net).unwrap().render(&cloud, &[camera(0.0)]).unwrap();
    let b = VolumeRenderer::new(&file).unwrap().render(&cloud, &[camera(0.0)]).unwrap();
    assert_eq!(values(&a.embeddings), values(&b.embeddings));
    // Same seed, same weights.
    let r = VolumeSettings { weights: "random:4".into(), ..settings.clone() };
    let c = VolumeRenderer::new(&r).unwrap().render(&cloud, &[camera(0.0)]).unwrap();
    assert_eq!(values(&a.embeddings), values(&c.embeddings));
    // A network of another size names the tensor that does not fit.
    let wider = VolumeSettings { network: VolumeNetConfig { width: 10, ..settings.network.clone() }, ..file };
    let err = VolumeRenderer::new(&wider).err().expect("a mismatched file is refused").to_string();
    assert!(err.contains("volume.safetensors") && err.contains("phi1.feature.weight"), "{err}");
    // A cloud with features of the wrong width is refused in words.
    let other = small_cloud(8, 5, 1);
    let err = VolumeRenderer::new(&r).unwrap().render(&other, &[camera(0.0)]).err().unwrap().to_string();
    assert!(err.contains("5 wide") && err.contains("network.feature is 6"), "{err}");
}

#[test]
fn the_fused_inference_path_equals_the_autograd_path() {
    let cloud = small_cloud(64, 6, 23);
    let cameras = [camera(0.0), camera(0.7), camera(-0.5)];
    for settings in [tiny_settings(4), VolumeSettings { rays: 4, network: tiny_network(6), ..VolumeSettings::hnr() }] {
        let net = VolumeNet::random(&settings.network, 4, 8, DType::F32).unwrap();
        assert_eq!(net.default_path(), RenderPath::Fused);
        let rays = RayGrid::new(&cameras, 4);
        let index = CloudIndex::new(&cloud);
        let samples = sample_rays(&index, &rays, &settings);
        let a = net.render_rays_with(&cloud, &samples, &rays, RenderPath::Fused).unwrap();
        let b = net.render_rays_with(&cloud, &samples, &rays, RenderPath::Autograd).unwrap();
        for (x, y) in [(&a.features, &b.features), (&a.opacity, &b.opacity), (&a.weights, &b.weights)] {
            let (x, y) = (values(x), values(y));
            assert_eq!(x.len(), y.len());
            for (i, (p, q)) in x.iter().zip(&y).enumerate() {
                assert!(close(*p, *q, 1e-5), "{} entry {i}: fused {p}, autograd {q}", settings.rays);
            }
        }
        assert!(values(&a.opacity).iter().any(|&o| o > 0.01));
        let (trainable, _) = net.trainable().unwrap();
        assert_eq!(trainable.default_path(), RenderPath::Autograd, "variables render through candle's ops");
    }
}

/// Writes a `feature_cloud` part with the given rows (episode, step, x, scale).
fn write_feature_cloud(path: &std::path::Path, rows: &[(&str, u32, f32, f32)]) {
    use arrow::array::{ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array};
    use std::sync::Arc;
    let spec = unitedvln::dataset::spec("feature_cloud").unwrap();
    let mut w = unitedvln::dataset::PartWriter::create_sized(path, spec, &[("feature", 3)], 1024).unwrap();
    let n = rows.len();
    let f = |v: Vec<f32>| -> ArrayRef { Arc::new(Float32Array::from(v)) };
    let u = |v: Vec<u32>| -> ArrayRef { Arc::new(UInt32Array::from(v)) };
    let features: Vec<f32> = (0..n * 3).map(|i| i as f32 * 0.5).collect();
    let feature = unitedvln::dataset::arrays::fixed_size_list(
        w.schema().field_with_name("feature").unwrap().data_type(),
        f(features),
    )
    .unwrap();
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.0))),
        u(rows.iter().map(|r| r.1).collect()),
        u(vec![0; n]),
        u(vec![0; n]),
        u((0..n as u32).collect()),
        f(rows.iter().map(|r| r.2).collect()),
        f(vec![1.0; n]),
        f(vec![-2.0; n]),
        f(vec![2.0; n]),
        f(vec![0.5; n]),
        f(rows.iter().map(|r| r.3).collect()),
        feature,
    ];
    w.write(&RecordBatch::try_new(w.schema(), columns).unwrap()).unwrap();
    w.finish().unwrap();
}

#[test]
fn the_feature_cloud_of_a_step_is_the_episodes_rows_up_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let part = dir.path().join("part-00000-of-00001.parquet");
    write_feature_cloud(&part, &[("a", 0, 0.0, 0.1), ("a", 1, 1.0, 0.1), ("b", 0, 2.0, 0.1), ("a", 2, 3.0, 0.1)]);
    let m = FeatureCloud::read_episode(&part, "a", 1).unwrap();
    assert_eq!(m.len(), 2);
    assert_eq!(m.width, 3);
    assert_eq!(m.xyz, vec![[0.0, 1.0, -2.0], [1.0, 1.0, -2.0]]);
    assert_eq!(m.feature(1), &[1.5, 2.0, 2.5], "row 1's feature");
    assert_eq!((m.theta[0], m.scale[0]), (0.5, 0.1));
    let err = FeatureCloud::read_episode(&part, "c", 5).err().unwrap().to_string();
    assert!(err.contains("no feature-cloud rows of episode c"), "{err}");
    // A bad row is refused with the file and the row.
    let bad = dir.path().join("bad.parquet");
    write_feature_cloud(&bad, &[("a", 0, 0.0, 0.1), ("a", 0, 1.0, 0.0)]);
    let err = FeatureCloud::read_episode(&bad, "a", 0).err().unwrap().to_string();
    assert!(err.contains("bad.parquet: row 1: scale 0 is not a positive number"), "{err}");
}
