//! The Separate-Then-United fusion networks (`src/fusion`): the forward against a plain-loop
//! reference, gradients against finite differences, the branches, checkpoints and errors.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use unitedvln::fusion::{Branches, FusionConfig, FusionInputs, FusionNet, CONFIG_METADATA_KEY, INPUTS_METADATA_KEY};

fn config() -> FusionConfig {
    FusionConfig { feature_size: 8, patch: 4, width: 8, layers: 2, heads: 2, mlp: 12, attention_heads: 2, output: 6 }
}

const INPUTS: FusionInputs = FusionInputs { image_hidden: 5, feature_channels: 3, nerf_embedding: 7 };
/// Views: two nodes of three.
const V: usize = 6;
const T: usize = 4;

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn random_tensor(rng: &mut ChaCha8Rng, shape: &[usize], scale: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| scale * normal(rng)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Random weights with every tensor perturbed (so LayerNorm gains are not 1, biases not 0).
fn network(seed: u64) -> FusionNet {
    let base = FusionNet::random(&config(), INPUTS, seed, DType::F64).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xfeed);
    let tensors: HashMap<String, Tensor> = base
        .tensors()
        .iter()
        .map(|(n, t)| (n.clone(), (t + random_tensor(&mut rng, t.dims(), 0.2)).unwrap()))
        .collect();
    FusionNet::from_tensors(&config(), INPUTS, tensors, DType::F64, "test").unwrap()
}

struct Inputs {
    image_tokens: Tensor,
    feature_maps: Tensor,
    nerf: Tensor,
}

fn inputs(seed: u64) -> Inputs {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = config().feature_size;
    Inputs {
        image_tokens: random_tensor(&mut rng, &[V, T, INPUTS.image_hidden], 1.0),
        feature_maps: random_tensor(&mut rng, &[V, INPUTS.feature_channels, s, s], 1.0),
        nerf: random_tensor(&mut rng, &[V, INPUTS.nerf_embedding], 1.0),
    }
}

fn flat(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

// ---- The reference: plain f64 loops. ----

struct Reference {
    w: HashMap<String, Vec<f64>>,
    cfg: FusionConfig,
}

impl Reference {
    fn new(net: &FusionNet) -> Reference {
        Reference { w: net.tensors().iter().map(|(n, t)| (n.clone(), flat(t))).collect(), cfg: net.config.clone() }
    }

    fn get(&self, name: &str) -> &[f64] {
        &self.w[name]
    }

    fn linear(&self, x: &[f64], name: &str) -> Vec<f64> {
        let w = self.get(&format!("{name}.weight"));
        let b = self.get(&format!("{name}.bias"));
        let inp = x.len();
        (0..b.len()).map(|o| b[o] + (0..inp).map(|i| w[o * inp + i] * x[i]).sum::<f64>()).collect()
    }

    fn norm(&self, x: &[f64], name: &str) -> Vec<f64> {
        let g = self.get(&format!("{name}.weight"));
        let b = self.get(&format!("{name}.bias"));
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|a| (a - mean) * (a - mean)).sum::<f64>() / n;
        x.iter().enumerate().map(|(i, a)| (a - mean) / (var + 1e-5).sqrt() * g[i] + b[i]).collect()
    }

    /// Multi-head attention of every query row over every key row.
    fn attention(&self, queries: &[Vec<f64>], keys: &[Vec<f64>], prefix: &str, heads: usize) -> Vec<Vec<f64>> {
        let w = self.cfg.width;
        let dh = w / heads;
        let q: Vec<Vec<f64>> = queries.iter().map(|x| self.linear(x, &format!("{prefix}.q"))).collect();
        let k: Vec<Vec<f64>> = keys.iter().map(|x| self.linear(x, &format!("{prefix}.k"))).collect();
        let v: Vec<Vec<f64>> = keys.iter().map(|x| self.linear(x, &format!("{prefix}.v"))).collect();
        q.iter()
            .map(|qi| {
                let mut mixed = vec![0.0; w];
                for h in 0..heads {
                    let r = h * dh..(h + 1) * dh;
                    let scores: Vec<f64> =
                        k.iter().map(|kj| r.clone().map(|c| qi[c] * kj[c]).sum::<f64>() / (dh as f64).sqrt()).collect();
                    let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = scores.iter().map(|s| (s - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for (j, vj) in v.iter().enumerate() {
                        for c in r.clone() {
                            mixed[c] += e[j] / z * vj[c];
                        }
                    }
                }
                self.linear(&mixed, &format!("{prefix}.out"))
            })
            .collect()
    }

    /// φg2 of one view's (D, S, S) map.
    fn encode(&self, map: &[f64], d: usize) -> Vec<Vec<f64>> {
        let (s, p, w) = (self.cfg.feature_size, self.cfg.patch, self.cfg.width);
        let g = s / p;
        let kernel = self.get("feature_encoder.patch.weight");
        let bias = self.get("feature_encoder.patch.bias");
        let pos = self.get("feature_encoder.position_embedding");
        let mut tokens = vec![self.get("feature_encoder.class_token").to_vec()];
        for gy in 0..g {
            for gx in 0..g {
                let mut t = bias.to_vec();
                for (o, out) in t.iter_mut().enumerate() {
                    for c in 0..d {
                        for ky in 0..p {
                            for kx in 0..p {
                                let pixel = map[(c * s + gy * p + ky) * s + gx * p + kx];
                                *out += kernel[((o * d + c) * p + ky) * p + kx] * pixel;
                            }
                        }
                    }
                }
                tokens.push(t);
            }
        }
        for (i, t) in tokens.iter_mut().enumerate() {
            for c in 0..w {
                t[c] += pos[i * w + c];
            }
        }
        for l in 0..self.cfg.layers {
            let pre = format!("feature_encoder.layers.{l}");
            let y: Vec<Vec<f64>> = tokens.iter().map(|t| self.norm(t, &format!("{pre}.norm1"))).collect();
            let a = self.attention(&y, &y, &format!("{pre}.attn"), self.cfg.heads);
            for (t, a) in tokens.iter_mut().zip(&a) {
                for c in 0..w {
                    t[c] += a[c];
                }
            }
            for t in tokens.iter_mut() {
                let y = self.norm(t, &format!("{pre}.norm2"));
                let h: Vec<f64> = self
                    .linear(&y, &format!("{pre}.mlp.fc1"))
                    .iter()
                    .map(|&x| x / (1.0 + (-1.702 * x).exp()))
                    .collect();
                let m = self.linear(&h, &format!("{pre}.mlp.fc2"));
                for c in 0..w {
                    t[c] += m[c];
                }
            }
        }
        tokens.iter().map(|t| self.norm(t, "feature_encoder.norm")).collect()
    }

    fn image_term(&self, image: &[Vec<f64>], map: &[f64], d: usize) -> Vec<f64> {
        let kv = self.encode(map, d);
        let q0: Vec<Vec<f64>> = image
            .iter()
            .map(|t| self.linear(&self.norm(t, "cross_attention.query_norm"), "cross_attention.query_in"))
            .collect();
        let a = self.attention(&q0, &kv, "cross_attention", self.cfg.attention_heads);
        let rows: Vec<Vec<f64>> =
            q0.iter().zip(&a).map(|(q, a)| q.iter().zip(a).map(|(x, y)| x + y).collect()).collect();
        self.linear(&self.norm(&rows[0], "image_norm"), "image_out")
    }

    /// (views × output) for a branch choice.
    fn views(&self, x: &Inputs, branches: Branches) -> Vec<Vec<f64>> {
        let (img, maps, nerf) = (flat(&x.image_tokens), flat(&x.feature_maps), flat(&x.nerf));
        let (h, d, e, s) = (INPUTS.image_hidden, INPUTS.feature_channels, INPUTS.nerf_embedding, self.cfg.feature_size);
        (0..V)
            .map(|v| {
                let image: Vec<Vec<f64>> = (0..T).map(|t| img[(v * T + t) * h..(v * T + t + 1) * h].to_vec()).collect();
                let map = &maps[v * d * s * s..(v + 1) * d * s * s];
                let fg = self.image_term(&image, map, d);
                let fn_ = self.linear(&nerf[v * e..(v + 1) * e], "nerf_out");
                match branches {
                    Branches::Image => fg,
                    Branches::Feature => fn_,
                    Branches::United => fg.iter().zip(&fn_).map(|(a, b)| a + b).collect(),
                }
            })
            .collect()
    }

    /// Nodes of `per` consecutive views.
    fn future(&self, views: &[Vec<f64>], per: usize) -> Vec<Vec<f64>> {
        views
            .chunks(per)
            .map(|node| {
                let o = node[0].len();
                let mean: Vec<f64> = (0..o).map(|c| node.iter().map(|v| v[c]).sum::<f64>() / per as f64).collect();
                self.linear(&mean, "future")
            })
            .collect()
    }
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

fn net_views(net: &FusionNet, x: &Inputs, branches: Branches) -> Tensor {
    net.views(Some(&x.image_tokens), Some(&x.feature_maps), Some(&x.nerf), branches).unwrap()
}

#[test]
fn forward_matches_the_loop_reference_in_f64() {
    let net = network(1);
    let x = inputs(2);
    let reference = Reference::new(&net);
    for branches in [Branches::Image, Branches::Feature, Branches::United] {
        let views = net_views(&net, &x, branches);
        assert_eq!(views.dims(), &[V, 6]);
        let want = reference.views(&x, branches);
        let d = max_diff(&flat(&views), &want.concat());
        eprintln!("{branches:?}: f64 views within {d:e} of the reference");
        assert!(d <= 1e-9, "{branches:?}: views differ by {d}");
        let nodes = net.future_nodes(&views.reshape((2, 3, 6)).unwrap()).unwrap();
        assert_eq!(nodes.dims(), &[2, 6]);
        let d = max_diff(&flat(&nodes), &reference.future(&want, 3).concat());
        assert!(d <= 1e-9, "{branches:?}: future nodes differ by {d}");
    }
    // One view per node, and six.
    let views = net_views(&net, &x, Branches::United);
    let want = reference.views(&x, Branches::United);
    for per in [1, 6] {
        let nodes = net.future_nodes(&views.reshape((V / per, per, 6)).unwrap()).unwrap();
        assert!(max_diff(&flat(&nodes), &reference.future(&want, per).concat()) <= 1e-9);
    }
}

#[test]
fn forward_matches_the_loop_reference_in_f32() {
    let net64 = network(3);
    let x64 = inputs(4);
    let to32 = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
    let tensors: HashMap<String, Tensor> = net64.tensors().iter().map(|(n, t)| (n.clone(), to32(t))).collect();
    let net = FusionNet::from_tensors(&config(), INPUTS, tensors, DType::F32, "test").unwrap();
    assert_eq!(net.dtype(), DType::F32);
    let x =
        Inputs { image_tokens: to32(&x64.image_tokens), feature_maps: to32(&x64.feature_maps), nerf: to32(&x64.nerf) };
    // The reference from the f32-rounded weights and inputs, in f64.
    let reference = Reference::new(&net);
    let views = net_views(&net, &x, Branches::United);
    assert_eq!(views.dtype(), DType::F32);
    let want = reference.views(&x, Branches::United);
    let got = flat(&views);
    let scale = want.concat().iter().fold(0f64, |m, v| m.max(v.abs()));
    let d = max_diff(&got, &want.concat());
    eprintln!("f32 views within {:e} (relative) of the reference", d / scale);
    assert!(d <= 1e-5 * scale, "f32 views differ by {d} (scale {scale})");
    let nodes = flat(&net.future_nodes(&views.reshape((2, 3, 6)).unwrap()).unwrap());
    let want_nodes = reference.future(&want, 3).concat();
    let scale = want_nodes.iter().fold(0f64, |m, v| m.max(v.abs()));
    let d = max_diff(&nodes, &want_nodes);
    assert!(d <= 1e-5 * scale, "f32 future nodes differ by {d} (scale {scale})");
}

// ---- Gradients. ----

fn loss(net: &FusionNet, image: &Tensor, maps: &Tensor, nerf: &Tensor, fixed: &Tensor) -> Tensor {
    let views = net.views(Some(image), Some(maps), Some(nerf), Branches::United).unwrap();
    let nodes = net.future_nodes(&views.reshape((2, 3, 6)).unwrap()).unwrap();
    (nodes * fixed).unwrap().sum_all().unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_scalar::<f64>().unwrap()
}

/// `t` with element `i` moved by `h`.
fn nudged(t: &Tensor, i: usize, h: f64) -> Tensor {
    let mut v = flat(t);
    v[i] += h;
    Tensor::from_vec(v, t.dims(), &Device::Cpu).unwrap()
}

fn assert_close(what: &str, analytic: f64, numeric: f64) {
    let tol = 1e-7 * (1.0 + analytic.abs().max(numeric.abs()));
    assert!((analytic - numeric).abs() <= tol, "{what}: backward {analytic}, central difference {numeric}");
}

#[test]
fn gradients_match_central_differences() {
    let net = network(5);
    let x = inputs(6);
    let fixed = random_tensor(&mut ChaCha8Rng::seed_from_u64(7), &[2, 6], 1.0);
    let (trainable, vars) = net.trainable().unwrap();
    let (vi, vm, vn) = (
        Var::from_tensor(&x.image_tokens).unwrap(),
        Var::from_tensor(&x.feature_maps).unwrap(),
        Var::from_tensor(&x.nerf).unwrap(),
    );
    let l = loss(&trainable, vi.as_tensor(), vm.as_tensor(), vn.as_tensor(), &fixed);
    let grads = l.backward().unwrap();
    let h = 1e-5;
    let base = net.tensors().clone();
    let mut checked = 0;
    for (name, var) in &vars {
        let g = flat(grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}")));
        let n = g.len();
        for i in [0, n / 2, n - 1] {
            let at = |h: f64| {
                let mut t = base.clone();
                t.insert(name.clone(), nudged(&base[name], i, h));
                let moved = FusionNet::from_tensors(&config(), INPUTS, t, DType::F64, "test").unwrap();
                scalar(&loss(&moved, &x.image_tokens, &x.feature_maps, &x.nerf, &fixed))
            };
            assert_close(&format!("{name}[{i}]"), g[i], (at(h) - at(-h)) / (2.0 * h));
            checked += 1;
        }
    }
    assert!(checked >= 3 * 50, "only {checked} weight checks");
    // The inputs.
    let image_len = V * T * INPUTS.image_hidden;
    let cases: [(&str, &Var, Vec<usize>); 3] = [
        // Class-token entries of views 0 and 5, and patch-token entries (zero gradient).
        ("image_tokens", &vi, vec![0, 3, (5 * T) * INPUTS.image_hidden + 1, INPUTS.image_hidden + 2, image_len - 1]),
        ("feature_maps", &vm, vec![0, 77, 200, V * 3 * 64 - 1]),
        ("nerf", &vn, vec![0, 10, V * 7 - 1]),
    ];
    for (what, var, indices) in cases {
        let g = flat(grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {what}")));
        for i in indices {
            let at = |h: f64| {
                let (mut a, mut b, mut c) = (x.image_tokens.clone(), x.feature_maps.clone(), x.nerf.clone());
                match what {
                    "image_tokens" => a = nudged(&a, i, h),
                    "feature_maps" => b = nudged(&b, i, h),
                    _ => c = nudged(&c, i, h),
                }
                scalar(&loss(&net, &a, &b, &c, &fixed))
            };
            assert_close(&format!("{what}[{i}]"), g[i], (at(h) - at(-h)) / (2.0 * h));
        }
    }
    // Only the class token of the image tokens reaches the output.
    let g = flat(grads.get(vi.as_tensor()).unwrap());
    assert!(g[2] != 0.0);
    assert_eq!(g[INPUTS.image_hidden + 2], 0.0);
}

// ---- Branches. ----

#[test]
fn branches_use_only_their_inputs_and_united_is_the_sum() {
    let net = network(8);
    let x = inputs(9);
    let other = inputs(10);
    let image = |nerf: Option<&Tensor>| {
        flat(&net.views(Some(&x.image_tokens), Some(&x.feature_maps), nerf, Branches::Image).unwrap())
    };
    let base = image(Some(&x.nerf));
    assert_eq!(base, image(Some(&other.nerf)));
    assert_eq!(base, image(None));
    // F_g enters the 3DGS term (through CA).
    let changed = net.views(Some(&x.image_tokens), Some(&other.feature_maps), None, Branches::Image).unwrap();
    assert!(max_diff(&flat(&changed), &base) > 1e-6);
    let feature = |image: Option<&Tensor>, maps: Option<&Tensor>| {
        flat(&net.views(image, maps, Some(&x.nerf), Branches::Feature).unwrap())
    };
    let f = feature(Some(&x.image_tokens), Some(&x.feature_maps));
    assert_eq!(f, feature(Some(&other.image_tokens), Some(&other.feature_maps)));
    assert_eq!(f, feature(None, None));
    let united = flat(&net_views(&net, &x, Branches::United));
    let sum: Vec<f64> = base.iter().zip(&f).map(|(a, b)| a + b).collect();
    assert!(max_diff(&united, &sum) <= 1e-12);
    // A branch that is off does not use its weights.
    let mut tensors = net.tensors().clone();
    for name in ["nerf_out.weight", "nerf_out.bias"] {
        tensors.insert(name.into(), (&tensors[name] * 3.0).unwrap());
    }
    let moved = FusionNet::from_tensors(&config(), INPUTS, tensors, DType::F64, "test").unwrap();
    assert_eq!(base, flat(&moved.views(Some(&x.image_tokens), Some(&x.feature_maps), None, Branches::Image).unwrap()));
    // A branch that is on needs its inputs.
    let e = net.views(None, Some(&x.feature_maps), None, Branches::Image).unwrap_err().to_string();
    assert!(e.contains("image_tokens"), "{e}");
    let e = net.views(Some(&x.image_tokens), None, Some(&x.nerf), Branches::United).unwrap_err().to_string();
    assert!(e.contains("feature_maps"), "{e}");
    let e = net.views(Some(&x.image_tokens), Some(&x.feature_maps), None, Branches::United).unwrap_err().to_string();
    assert!(e.contains("nerf"), "{e}");
}

// ---- Checkpoints. ----

fn write_file(path: &std::path::Path, tensors: &HashMap<String, Tensor>, config: &FusionConfig) {
    let meta = HashMap::from([
        (CONFIG_METADATA_KEY.to_string(), serde_json::to_string(config).unwrap()),
        (INPUTS_METADATA_KEY.to_string(), serde_json::to_string(&INPUTS).unwrap()),
    ]);
    let mut named: Vec<(&String, &Tensor)> = tensors.iter().collect();
    named.sort_by_key(|(n, _)| n.as_str());
    std::fs::write(path, safetensors::serialize(named, Some(meta)).unwrap()).unwrap();
}

#[test]
fn save_load_round_trip_and_refusals() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fusion.safetensors");
    let cfg = config();
    for dtype in [DType::F64, DType::F32] {
        let net = FusionNet::random(&cfg, INPUTS, 11, dtype).unwrap();
        net.save(&path).unwrap();
        let back = FusionNet::load(&path, &cfg, INPUTS, dtype).unwrap();
        assert_eq!(back.tensors().len(), net.tensors().len());
        for (name, t) in net.tensors() {
            assert_eq!(back.tensor(name).dtype(), dtype);
            let (a, b) = (flat(t), flat(back.tensor(name)));
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "{dtype:?}: {name} changed");
        }
    }
    let net = FusionNet::random(&cfg, INPUTS, 11, DType::F64).unwrap();
    let good = net.tensors().clone();
    let bad = dir.path().join("bad.safetensors");
    // A wrong shape.
    let mut t = good.clone();
    t.insert("cross_attention.k.weight".into(), Tensor::zeros((8, 7), DType::F64, &Device::Cpu).unwrap());
    write_file(&bad, &t, &cfg);
    let e = FusionNet::load(&bad, &cfg, INPUTS, DType::F64).unwrap_err().to_string();
    assert!(e.contains("'cross_attention.k.weight'") && e.contains("(8, 7)") && e.contains("bad.safetensors"), "{e}");
    // A missing tensor.
    let mut t = good.clone();
    t.remove("feature_encoder.layers.1.mlp.fc2.bias");
    write_file(&bad, &t, &cfg);
    let e = FusionNet::load(&bad, &cfg, INPUTS, DType::F64).unwrap_err().to_string();
    assert!(e.contains("missing tensor 'feature_encoder.layers.1.mlp.fc2.bias'"), "{e}");
    // A tensor the network does not have.
    let mut t = good.clone();
    t.insert("image_encoder.weight".into(), Tensor::zeros(3, DType::F64, &Device::Cpu).unwrap());
    write_file(&bad, &t, &cfg);
    let e = FusionNet::load(&bad, &cfg, INPUTS, DType::F64).unwrap_err().to_string();
    assert!(e.contains("'image_encoder.weight'"), "{e}");
    // Other settings with the same shapes (heads), and with other shapes (layers).
    let other = FusionConfig { heads: 4, ..cfg.clone() };
    let e = FusionNet::load(&path, &other, INPUTS, DType::F64).unwrap_err().to_string();
    assert!(e.contains("fuse.fusion.heads: 2 in the file, 4 wanted"), "{e}");
    let other = FusionConfig { layers: 3, ..cfg.clone() };
    let e = FusionNet::load(&path, &other, INPUTS, DType::F64).unwrap_err().to_string();
    assert!(e.contains("feature_encoder.layers.2") && e.contains("fuse.fusion.layers: 2 in the file, 3 wanted"), "{e}");
    let other_inputs = FusionInputs { nerf_embedding: 9, ..INPUTS };
    let e = FusionNet::load(&path, &cfg, other_inputs, DType::F64).unwrap_err().to_string();
    assert!(e.contains("nerf_out.weight") && e.contains("nerf_embedding: 7 in the file, 9 wanted"), "{e}");
    // No metadata: not this tool's file.
    let names: Vec<(&String, &Tensor)> = good.iter().collect();
    std::fs::write(&bad, safetensors::serialize(names, None).unwrap()).unwrap();
    let e = FusionNet::load(&bad, &cfg, INPUTS, DType::F64).unwrap_err().to_string();
    assert!(e.contains(CONFIG_METADATA_KEY), "{e}");
}

#[test]
fn random_weights_follow_the_seed() {
    let a = FusionNet::random(&config(), INPUTS, 12, DType::F64).unwrap();
    let b = FusionNet::random(&config(), INPUTS, 12, DType::F64).unwrap();
    let c = FusionNet::random(&config(), INPUTS, 13, DType::F64).unwrap();
    let shapes = FusionNet::tensor_shapes(&config(), INPUTS);
    assert_eq!(a.tensors().len(), shapes.len());
    let mut differs = false;
    for (name, shape) in &shapes {
        assert_eq!(a.tensor(name).dims(), shape.as_slice(), "{name}");
        assert_eq!(flat(a.tensor(name)), flat(b.tensor(name)), "{name}");
        differs |= flat(a.tensor(name)) != flat(c.tensor(name));
    }
    assert!(differs);
    assert_ne!(flat(a.tensor("future.weight")), flat(c.tensor("future.weight")));
    // The documented names and shapes.
    let find = |n: &str| shapes.iter().find(|(name, _)| name == n).map(|(_, s)| s.clone());
    assert_eq!(find("feature_encoder.patch.weight"), Some(vec![8, 3, 4, 4]));
    assert_eq!(find("feature_encoder.position_embedding"), Some(vec![5, 8]));
    assert_eq!(find("feature_encoder.layers.1.attn.q.weight"), Some(vec![8, 8]));
    assert_eq!(find("cross_attention.query_in.weight"), Some(vec![8, 5]));
    assert_eq!(find("cross_attention.query_norm.weight"), Some(vec![5]));
    assert_eq!(find("image_out.weight"), Some(vec![6, 8]));
    assert_eq!(find("nerf_out.weight"), Some(vec![6, 7]));
    assert_eq!(find("future.weight"), Some(vec![6, 6]));
    assert!(shapes.iter().all(|(n, _)| !n.starts_with("image_encoder") && !n.starts_with("vision_model")));
}

// ---- Errors. ----

#[test]
fn settings_and_inputs_are_checked() {
    assert!(FusionConfig::default().check().is_ok());
    let bad = FusionConfig { feature_size: 10, ..config() };
    let e = bad.check().unwrap_err().to_string();
    assert!(e.contains("fuse.fusion.feature_size") && e.contains("fuse.fusion.patch"), "{e}");
    assert!(FusionNet::random(&bad, INPUTS, 1, DType::F64).is_err());
    let e = FusionConfig { width: 10, heads: 4, attention_heads: 2, ..config() }.check().unwrap_err().to_string();
    assert!(e.contains("fuse.fusion.width") && e.contains("fuse.fusion.heads"), "{e}");
    let e = FusionConfig { width: 10, heads: 2, attention_heads: 4, ..config() }.check().unwrap_err().to_string();
    assert!(e.contains("fuse.fusion.attention_heads"), "{e}");
    let e = FusionConfig { output: 0, ..config() }.check().unwrap_err().to_string();
    assert!(e.contains("fuse.fusion.output"), "{e}");
    // The config reads from TOML with defaults and refuses unknown keys.
    let c: FusionConfig = toml::from_str("width = 64\nheads = 2").unwrap();
    assert_eq!(c, FusionConfig { width: 64, heads: 2, ..FusionConfig::default() });
    assert!(toml::from_str::<FusionConfig>("widht = 64").is_err());
    let b: Branches = serde_json::from_str("\"united\"").unwrap();
    assert_eq!(b, Branches::United);

    let net = network(14);
    let x = inputs(15);
    let s = config().feature_size;
    let z = |shape: &[usize]| Tensor::zeros(shape, DType::F64, &Device::Cpu).unwrap();
    let cases: Vec<(&str, Tensor, Tensor, Tensor)> = vec![
        ("image_tokens", z(&[V, T, 4]), x.feature_maps.clone(), x.nerf.clone()),
        ("image_tokens", z(&[V, INPUTS.image_hidden]), x.feature_maps.clone(), x.nerf.clone()),
        ("image_tokens", z(&[V, 0, INPUTS.image_hidden]), x.feature_maps.clone(), x.nerf.clone()),
        // Another view count than nerf's.
        ("image_tokens", z(&[V - 1, T, INPUTS.image_hidden]), x.feature_maps.clone(), x.nerf.clone()),
        ("feature_maps", x.image_tokens.clone(), z(&[V, 3, 12, 12]), x.nerf.clone()),
        ("feature_maps", x.image_tokens.clone(), z(&[V, 4, s, s]), x.nerf.clone()),
        ("feature_maps", x.image_tokens.clone(), z(&[V - 1, 3, s, s]), x.nerf.clone()),
        ("nerf", x.image_tokens.clone(), x.feature_maps.clone(), z(&[V, 8])),
        ("nerf", x.image_tokens.clone(), x.feature_maps.clone(), x.nerf.to_dtype(DType::F32).unwrap()),
    ];
    for (name, a, b, c) in cases {
        let e = net.views(Some(&a), Some(&b), Some(&c), Branches::United).unwrap_err().to_string();
        assert!(e.contains(name), "wanted an error naming {name}: {e}");
    }
    let e = net.future_nodes(&z(&[2, 3, 5])).unwrap_err().to_string();
    assert!(e.contains("future_nodes"), "{e}");
    let e = net.future_nodes(&z(&[2, 0, 6])).unwrap_err().to_string();
    assert!(e.contains("future_nodes"), "{e}");
}

#[test]
fn default_sizes_run_in_f32() {
    let cfg = FusionConfig::default();
    let inputs = FusionInputs { image_hidden: 768, feature_channels: 32, nerf_embedding: 512 };
    let net = FusionNet::random(&cfg, inputs, 16, DType::F32).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let f32_tensor =
        |rng: &mut ChaCha8Rng, shape: &[usize]| random_tensor(rng, shape, 1.0).to_dtype(DType::F32).unwrap();
    let views = 12;
    let image = f32_tensor(&mut rng, &[views, 197, 768]);
    let maps = f32_tensor(&mut rng, &[views, 32, 28, 28]);
    let nerf = f32_tensor(&mut rng, &[views, 512]);
    let v = net.views(Some(&image), Some(&maps), Some(&nerf), Branches::United).unwrap();
    assert_eq!(v.dims(), &[views, 512]);
    let nodes = net.future_nodes(&v.reshape((1, views, 512)).unwrap()).unwrap();
    assert_eq!(nodes.dims(), &[1, 512]);
    assert!(flat(&nodes).iter().all(|x| x.is_finite()));
}
