//! Search-Then-Query against an O(N²) brute force on 2,000 points, and the incremental
//! sampler against the from-scratch one on every step of synthetic and simulated episodes.

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use unitedvln::pipeline::PipelineConfig;
use unitedvln::stages::project::simulated_step_points;
use unitedvln::stq::{search_then_query, voxel_key, within_radius, IncrementalStq, StqParams, StqResult};
use unitedvln::world::simulator::{plan_scene, scene_house};

fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

#[test]
fn stq_matches_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // Clustered surfaces plus scattered outliers, so both the search and the densities matter.
    let mut pts: Vec<[f32; 3]> = Vec::new();
    for c in 0..8 {
        let centre = [rng.random_range(-2.0..2.0), rng.random_range(0.0..2.0), rng.random_range(-2.0..2.0)];
        let spread = 0.05 + 0.05 * c as f32;
        for _ in 0..230 {
            pts.push([0, 1, 2].map(|k| centre[k] + spread * (rng.random::<f32>() - 0.5)));
        }
    }
    while pts.len() < 2000 {
        pts.push([rng.random_range(-3.0..3.0), rng.random_range(-1.0..3.0), rng.random_range(-3.0..3.0)]);
    }
    let params = StqParams::default();
    let got = search_then_query(&pts, &params);

    // Occupancy: voxel counts, centres of voxels with enough points.
    let s = params.voxel;
    let key = |p: &[f32; 3]| [0, 1, 2].map(|k| (p[k] as f64 / s).floor() as i64);
    let mut keys: Vec<[i64; 3]> = pts.iter().map(key).collect();
    keys.sort();
    let mut centres = Vec::new();
    let mut i = 0;
    while i < keys.len() {
        let mut j = i;
        while j < keys.len() && keys[j] == keys[i] {
            j += 1;
        }
        if (j - i) as u32 >= params.occupancy_min_points {
            centres.push(keys[i].map(|v| ((v as f64 + 0.5) * s) as f32));
        }
        i = j;
    }
    let eps2 = (params.epsilon * params.epsilon) as f32;
    let searched: Vec<usize> = (0..pts.len())
        .filter(|&i| centres.iter().map(|c| d2(&pts[i], c)).fold(f32::INFINITY, f32::min) < eps2)
        .collect();
    assert!(searched.len() > 1000 && searched.len() < 2000, "the search drops the outliers: {}", searched.len());
    assert_eq!(got.searched, searched.len());

    // K nearest among the searched points, by brute force.
    let k = params.k;
    let mut dens = vec![0f32; searched.len()];
    let mut nbrs = vec![Vec::new(); searched.len()];
    for (a, &i) in searched.iter().enumerate() {
        let mut d: Vec<(f32, usize)> =
            searched.iter().enumerate().filter(|&(b, _)| b != a).map(|(b, &j)| (d2(&pts[i], &pts[j]), b)).collect();
        d.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        d.truncate(k);
        dens[a] = (1.0 / d.iter().map(|&(q, _)| (q as f64).sqrt()).sum::<f64>()) as f32;
        nbrs[a] = d.iter().map(|&(_, b)| b).collect();
    }
    let mut sorted = dens.clone();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let threshold = sorted[((params.density_quantile) * (sorted.len() - 1) as f64).floor() as usize];
    assert!((got.threshold - threshold).abs() <= 1e-5 * threshold);
    let mut want = Vec::new();
    for (a, &i) in searched.iter().enumerate() {
        let dense = dens[a] >= threshold;
        let peak = nbrs[a].iter().all(|&b| dens[a] >= dens[b]);
        if dense || peak {
            want.push((i, dens[a], dense, peak));
        }
    }
    assert_eq!(got.keep, want.iter().map(|w| w.0).collect::<Vec<_>>());
    for (n, w) in want.iter().enumerate() {
        assert!((got.density[n] - w.1).abs() <= 1e-5 * w.1, "density of point {}", w.0);
        assert_eq!((got.dense[n], got.peak[n]), (w.2, w.3), "flags of point {}", w.0);
    }
    let (nd, np) = (want.iter().filter(|w| w.2).count(), want.iter().filter(|w| w.3).count());
    assert!(nd > 100 && np > 10, "both selections are exercised: {nd} dense, {np} peaks");
}

/// Runs an episode through the incremental sampler and checks every step against
/// `search_then_query` on B_t ∩ radius. Returns the steps' results.
fn check_episode(steps: &[([f64; 3], Vec<[f32; 3]>)], params: &StqParams) -> Vec<StqResult> {
    let mut inc = IncrementalStq::new(params);
    let mut all: Vec<[f32; 3]> = Vec::new();
    let mut out = Vec::new();
    for (t, (centre, new)) in steps.iter().enumerate() {
        all.extend_from_slice(new);
        let got = inc.step(new, *centre);
        assert_eq!(inc.points(), &all[..]);
        let within: Vec<usize> = (0..all.len()).filter(|&i| within_radius(&all[i], centre, params.radius)).collect();
        let pts: Vec<[f32; 3]> = within.iter().map(|&i| all[i]).collect();
        let want = search_then_query(&pts, params);
        assert_eq!(got.searched, want.searched, "step {t}: points passing Eq. 4");
        assert_eq!(got.threshold.to_bits(), want.threshold.to_bits(), "step {t}: threshold");
        let keep: Vec<usize> = want.keep.iter().map(|&k| within[k]).collect();
        assert_eq!(got.keep, keep, "step {t}: kept points");
        let bits = |r: &StqResult| r.density.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want), "step {t}: densities");
        assert_eq!(got.dense, want.dense, "step {t}: dense flags");
        assert_eq!(got.peak, want.peak, "step {t}: peak flags");
        out.push(got);
    }
    out
}

/// One synthetic step around `centre`: noisy patches of planes, points on an exact lattice
/// (many equal distances), exact copies of earlier points, and scattered outliers.
fn synthetic_step(rng: &mut ChaCha8Rng, centre: [f64; 3], earlier: &[[f32; 3]]) -> Vec<[f32; 3]> {
    let c = centre.map(|v| v as f32);
    let mut pts = Vec::new();
    for _ in 0..4 {
        let o = [c[0] + rng.random_range(-1.5..1.5), rng.random_range(0.0..2.0), c[2] + rng.random_range(-1.5..1.5)];
        let axis = rng.random_range(0..3usize);
        for _ in 0..150 {
            let mut p = [0, 1, 2].map(|k| o[k] + 0.3 * (rng.random::<f32>() - 0.5));
            p[axis] = o[axis] + 0.004 * (rng.random::<f32>() - 0.5);
            pts.push(p);
        }
    }
    let o = [(c[0] * 10.0).round() / 10.0, 1.0, (c[2] * 10.0).round() / 10.0];
    for i in 0..12 {
        for j in 0..12 {
            pts.push([o[0] + 0.02 * i as f32, o[1], o[2] + 0.02 * j as f32]);
        }
    }
    for _ in 0..60 {
        let p = if earlier.is_empty() {
            pts[rng.random_range(0..pts.len())]
        } else {
            earlier[rng.random_range(0..earlier.len())]
        };
        pts.push(p);
    }
    for _ in 0..80 {
        pts.push([c[0] + rng.random_range(-2.5..2.5), rng.random_range(-0.5..2.5), c[2] + rng.random_range(-2.5..2.5)]);
    }
    pts
}

#[test]
fn incremental_matches_from_scratch_on_synthetic_episodes() {
    for seed in 0..3u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
        // A small radius and a camera that walks away and comes back: points leave and
        // re-enter the window and voxels on its edge drop below the occupancy minimum.
        let params = StqParams { radius: 1.6, ..StqParams::default() };
        let path = [0.0, 0.4, 0.9, 1.5, 2.2, 1.4, 0.6, 0.2];
        let mut all: Vec<[f32; 3]> = Vec::new();
        let mut steps = Vec::new();
        for (t, &x) in path.iter().enumerate() {
            let centre = [x, 1.2, 0.3 * t as f64 * if seed % 2 == 0 { 1.0 } else { -0.5 }];
            let new = synthetic_step(&mut rng, centre, &all);
            all.extend_from_slice(&new);
            steps.push((centre, new));
        }
        let results = check_episode(&steps, &params);
        // The same results on one thread as on the default pool.
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let mut inc = IncrementalStq::new(&params);
        let alone: Vec<StqResult> = one.install(|| steps.iter().map(|(c, new)| inc.step(new, *c)).collect());
        assert_eq!(alone, results, "seed {seed}: results depend on the thread count");
        let count = |f: &dyn Fn(bool, bool) -> bool| -> usize {
            results.iter().map(|r| r.dense.iter().zip(&r.peak).filter(|&(&d, &p)| f(d, p)).count()).sum()
        };
        assert!(count(&|d, _| d) > 0 && count(&|d, p| p && !d) > 0, "seed {seed}: both selections are exercised");
        // The episode exercises what the incremental path must track.
        let mut left = false;
        let mut dropped = false;
        let mut searched_less = false;
        let mut prev_occupied: Vec<(i32, i32, i32)> = Vec::new();
        let mut b: Vec<[f32; 3]> = Vec::new();
        for (t, (centre, new)) in steps.iter().enumerate() {
            b.extend_from_slice(new);
            let window: Vec<[f32; 3]> = b.iter().copied().filter(|p| within_radius(p, centre, params.radius)).collect();
            left |= window.len() < b.len();
            searched_less |= results[t].searched < window.len();
            let mut counts = std::collections::HashMap::new();
            for p in &window {
                *counts.entry(voxel_key(p, params.voxel)).or_insert(0u32) += 1;
            }
            dropped |= prev_occupied.iter().any(|v| counts.get(v).is_some_and(|&c| c < params.occupancy_min_points));
            prev_occupied =
                counts.into_iter().filter(|&(_, c)| c >= params.occupancy_min_points).map(|(v, _)| v).collect();
        }
        assert!(
            left && dropped && searched_less,
            "seed {seed}: window exits {left}, occupancy drops {dropped}, Eq. 4 drops {searched_less}"
        );
    }
}

#[test]
fn incremental_handles_a_step_with_nothing_occupied() {
    let params = StqParams::default();
    // Step 0: too few points per voxel; step 1: a dense patch; step 2: the camera moves away
    // from everything.
    let sparse: Vec<[f32; 3]> = (0..20).map(|i| [i as f32 * 0.5, 1.0, 0.0]).collect();
    let dense: Vec<[f32; 3]> =
        (0..400).map(|i| [1.0 + 0.005 * (i % 20) as f32, 1.0, 0.005 * (i / 20) as f32]).collect();
    let steps = vec![([0.0, 1.0, 0.0], sparse), ([0.0, 1.0, 0.0], dense), ([40.0, 1.0, 0.0], vec![[40.0, 1.0, 0.0]])];
    let results = check_episode(&steps, &params);
    assert_eq!(results[0], StqResult::default());
    assert!(results[1].searched >= 400);
    assert_eq!(results[2], StqResult::default());
}

/// `n` points within 1 cm of `at` (a voxel centre in the tests below, so they pass Eq. 4).
fn group(at: [f32; 3], n: usize, rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
    (0..n).map(|_| at.map(|v| v + rng.random_range(-0.01..0.01))).collect()
}

/// Survivors whose K-th ball is far wider than a grid cell. A dense blob 3 m away sets a
/// millimetre cell edge; a cluster of 8 points with four sparser groups 0.4 m around it
/// (its K nearest reach them, and its densest point is a peak); then a group 0.2 m from the
/// cluster, many cells away, that must enter the cluster's lists. Nothing changed in the
/// cells around the cluster: only the sampler's list of wide survivors finds them.
#[test]
fn incremental_tracks_survivors_whose_neighbours_lie_beyond_a_cell() {
    let params = StqParams::default();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut first: Vec<[f32; 3]> = Vec::new();
    first.extend(group([0.15, 0.15, 0.65], 8, &mut rng));
    for at in [[0.55, 0.15, 0.65], [-0.25, 0.15, 0.65], [0.15, 0.55, 0.65], [0.15, -0.25, 0.65]] {
        first.extend(group(at, 4, &mut rng));
    }
    let blob: Vec<[f32; 3]> =
        (0..2000).map(|_| [3.05 + rng.random_range(-0.01..0.01), 0.15 + rng.random_range(-0.01..0.01), 0.65]).collect();
    first.extend(blob);
    let second = group([0.15, 0.15, 0.45], 4, &mut rng);
    let steps = vec![([0.15, 0.15, 0.3], first), ([0.15, 0.15, 0.3], second)];
    let results = check_episode(&steps, &params);
    // The cluster's peak is kept at both steps, and the new group changes its density.
    let cluster = |r: &StqResult| -> Vec<f32> {
        r.keep.iter().zip(&r.density).filter(|&(&i, _)| i < 8).map(|(_, &d)| d).collect()
    };
    let (before, after) = (cluster(&results[0]), cluster(&results[1]));
    assert!(!before.is_empty() && !after.is_empty(), "the cluster's peak is kept: {before:?}, {after:?}");
    assert!(after.iter().all(|d| !before.contains(d)), "its density changed: {before:?} → {after:?}");
}

/// A wide survivor's peak flag flips though its own list stands and nothing changed in the
/// cells around it: a cluster of 8 points (millimetre cells, set by a dense blob 3 m away)
/// whose K nearest reach a group 0.3 m off and four groups 0.4 m off; its densest point is a
/// peak. Then 12 points 0.2 m beyond the near group (0.5 m from the cluster, outside its K-th
/// ball) make that group denser than the cluster: the cluster's densest point is no longer a
/// peak, and only its being wide says to look at it again.
#[test]
fn incremental_recomputes_the_peak_flag_of_a_wide_survivor_whose_neighbour_densifies() {
    let params = StqParams::default();
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let mut first: Vec<[f32; 3]> = Vec::new();
    first.extend(group([0.15, 0.15, 0.65], 8, &mut rng));
    first.extend(group([0.45, 0.15, 0.65], 4, &mut rng));
    for at in [[-0.25, 0.15, 0.65], [0.15, 0.55, 0.65], [0.15, -0.25, 0.65], [0.15, 0.15, 1.05]] {
        first.extend(group(at, 4, &mut rng));
    }
    first.extend((0..2000).map(|_| [3.05 + rng.random_range(-0.01..0.01), 0.15 + rng.random_range(-0.01..0.01), 0.65]));
    let second = group([0.65, 0.15, 0.65], 12, &mut rng);
    let steps = vec![([0.15, 0.15, 0.3], first), ([0.15, 0.15, 0.3], second)];
    let results = check_episode(&steps, &params);
    let cluster_peaks = |r: &StqResult| r.keep.iter().zip(&r.peak).filter(|&(&i, &p)| i < 8 && p).count();
    assert_eq!(cluster_peaks(&results[0]), 1, "the cluster's densest point is a peak at first");
    assert_eq!(cluster_peaks(&results[1]), 0, "and not once the near group is denser");
}

#[test]
fn incremental_matches_from_scratch_on_a_simulated_episode() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/default.toml")).unwrap();
    let mut cfg = PipelineConfig::parse(&text, "pipelines/default.toml").unwrap();
    // 32² views keep the simulator and the from-scratch reference quick; a 4 m radius makes
    // the walk move the window.
    cfg.camera.width = 32;
    cfg.camera.height = 32;
    let rig = cfg.rig();
    let house = scene_house(&cfg, 0);
    let ep = plan_scene(&cfg, 0, &house).unwrap().remove(0).episode;
    let steps: Vec<([f64; 3], Vec<[f32; 3]>)> = ep
        .waypoints
        .iter()
        .zip(&ep.headings)
        .take(5)
        .map(|(&pos, &heading)| {
            let (c, xyz, _) = simulated_step_points(&house.scene, &rig, pos, heading);
            (c, xyz)
        })
        .collect();
    assert!(steps.len() >= 3, "the episode has several steps");
    let params = StqParams { radius: 4.0, occupancy_min_points: 2, ..cfg.stq.clone() };
    let results = check_episode(&steps, &params);
    assert!(results.iter().all(|r| r.keep.len() > 100), "every step keeps primitives");
}

/// The `stq` and `gaussians` stages on the tiny pipeline (two episodes, a 3 m radius):
/// every step's P′_t, read back from the interval rows, is the from-scratch sample of that
/// step's B_t, and the step's Gaussians are the initialiser's output on it; each row is a
/// run of steps, so the files hold fewer rows than Σ_t |P′_t|.
#[test]
fn stages_store_every_step_as_intervals_equal_to_from_scratch() {
    use std::collections::BTreeMap;

    use arrow::array::{Array, BooleanArray, FixedSizeListArray, Float32Array, StringArray, UInt32Array};
    use unitedvln::dataset::intervals::for_each_step;
    use unitedvln::dataset::{self, column, read_part};
    use unitedvln::gaussians::GaussianInitialiser;

    let dir = tempfile::tempdir().unwrap();
    let toml = common::TINY
        .replace(
            r#"stages = ["episodes", "simulate", "project", "encode", "stq", "gaussians", "render", "quality", "targets"]"#,
            r#"stages = ["episodes", "simulate", "project", "stq", "gaussians"]"#,
        )
        .replace("episodes_per_scene = 1", "episodes_per_scene = 2")
        .replace("[stq]\n", "[stq]\nradius = 3.0\n");
    assert!(toml.contains("radius = 3.0") && toml.contains("episodes_per_scene = 2"));
    let p = common::write_pipeline(dir.path(), "tiny.toml", &toml);
    let out = dir.path().join("out");
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]));
    let cfg = PipelineConfig::parse(&toml, "tiny.toml").unwrap();
    let part = |name: &str| out.join(name).join("part-00000-of-00001.parquet");

    // B per episode in point_cloud order, with the step of each point.
    let pc = part("point_cloud");
    let mut b: BTreeMap<String, Vec<(u32, [f32; 3])>> = BTreeMap::new();
    for batch in read_part(&pc, dataset::spec("point_cloud").unwrap()).unwrap() {
        let ids = column::<StringArray>(&batch, "episode_id", &pc).unwrap();
        let steps = column::<UInt32Array>(&batch, "step", &pc).unwrap();
        let xyz = ["x", "y", "z"].map(|c| column::<Float32Array>(&batch, c, &pc).unwrap().clone());
        for i in 0..batch.num_rows() {
            let p = [xyz[0].value(i), xyz[1].value(i), xyz[2].value(i)];
            b.entry(ids.value(i).to_string()).or_default().push((steps.value(i), p));
        }
    }
    assert_eq!(b.len(), 2);
    let cameras: BTreeMap<(String, u32), [f64; 3]> =
        unitedvln::dataset::trajectories::read_step_context(&part("trajectories"))
            .unwrap()
            .into_iter()
            .map(|s| {
                let t = s.views[0].1.translation;
                ((s.episode_id, s.step), [t.x, t.y, t.z])
            })
            .collect();

    // From scratch, per step.
    let mut want: BTreeMap<(String, u32), (Vec<u32>, StqResult, Vec<[f32; 3]>)> = BTreeMap::new();
    let mut exits = false;
    for ((id, step), centre) in &cameras {
        let all: Vec<[f32; 3]> = b[id].iter().filter(|(s, _)| s <= step).map(|e| e.1).collect();
        let within: Vec<usize> = (0..all.len()).filter(|&i| within_radius(&all[i], centre, cfg.stq.radius)).collect();
        exits |= within.len() < all.len();
        let pts: Vec<[f32; 3]> = within.iter().map(|&i| all[i]).collect();
        let res = search_then_query(&pts, &cfg.stq);
        let points: Vec<u32> = res.keep.iter().map(|&k| within[k] as u32).collect();
        let xyz = points.iter().map(|&i| all[i as usize]).collect();
        want.insert((id.clone(), *step), (points, res, xyz));
    }
    assert!(exits, "points leave the 3 m window");

    let mut seen = 0;
    let mut stored_rows = 0;
    let prim = part("primitives");
    for_each_step(&prim, "primitives", |id, step, rows| {
        let (points, res, xyz) = &want[&(id.to_string(), step)];
        let got = column::<UInt32Array>(rows, "point", &prim)?.values().to_vec();
        assert_eq!(&got, points, "{id} step {step}: points");
        let dens = column::<Float32Array>(rows, "density", &prim)?;
        assert!(dens.values().iter().zip(&res.density).all(|(a, b)| a.to_bits() == b.to_bits()), "{id} {step}");
        let flag =
            |c: &str| column::<BooleanArray>(rows, c, &prim).unwrap().iter().map(|v| v.unwrap()).collect::<Vec<_>>();
        assert_eq!(flag("dense"), res.dense, "{id} step {step}: dense");
        assert_eq!(flag("peak"), res.peak, "{id} step {step}: peak");
        let x = column::<Float32Array>(rows, "x", &prim)?;
        assert!(xyz.iter().zip(x.values()).all(|(p, &v)| p[0] == v), "{id} step {step}: positions");
        seen += 1;
        Ok(())
    })
    .unwrap();
    assert_eq!(seen, want.values().filter(|w| !w.0.is_empty()).count(), "every step with primitives is read back");
    for batch in read_part(&prim, dataset::spec("primitives").unwrap()).unwrap() {
        stored_rows += batch.num_rows();
    }
    let total: usize = want.values().map(|w| w.0.len()).sum();
    assert!(stored_rows < total, "{stored_rows} interval rows for {total} per-step rows");

    let gauss = part("gaussians");
    let mut g_seen = 0;
    for_each_step(&gauss, "gaussians", |id, step, rows| {
        let (points, _, xyz) = &want[&(id.to_string(), step)];
        assert_eq!(column::<UInt32Array>(rows, "point", &gauss)?.values().to_vec(), *points);
        let colours = vec![[0u8; 3]; xyz.len()];
        let p = cfg.gaussians.initialise(xyz, &colours);
        let scale = column::<FixedSizeListArray>(rows, "scale", &gauss)?;
        let s = scale.values().as_any().downcast_ref::<Float32Array>().unwrap();
        let want_s: Vec<f32> = p.scales.iter().flatten().copied().collect();
        assert!(s.values().iter().zip(&want_s).all(|(a, b)| a.to_bits() == b.to_bits()), "{id} step {step}: scales");
        g_seen += 1;
        Ok(())
    })
    .unwrap();
    assert_eq!(g_seen, seen);
}
