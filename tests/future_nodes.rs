//! The `fuse` stage and its `future_nodes` dataset: a row for every candidate of every step,
//! teacher signals that agree with geodesic distances computed here on the simulator's nav
//! map, future nodes that are the fusion network's projection of the stored views, and
//! settings that fail before anything runs.

mod common;

use std::collections::BinaryHeap;
use std::path::Path;

use arrow::array::{Array, BooleanArray, FixedSizeListArray, Float32Array, ListArray, StringArray, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use unitedvln::pipeline::config::PipelineConfig;
use unitedvln::world::{World, Worlds};

/// `data_samples/tiny_fuse.toml` (the tiny pipeline with `fuse` and small networks), with
/// `extra` lines in its `[fuse]` table.
fn fuse_toml(extra: &str) -> String {
    include_str!("../data_samples/tiny_fuse.toml").replace("[fuse]\n", &format!("[fuse]\n{extra}\n"))
}

fn run_fuse(dir: &Path, extra: &str, args: &[&str]) -> (std::path::PathBuf, std::path::PathBuf) {
    let p = common::write_pipeline(dir, "fuse.toml", &fuse_toml(extra));
    let out = dir.join("out");
    let mut a = vec!["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()];
    a.extend_from_slice(args);
    common::ok(&common::unitedvln(&a));
    (p, out)
}

/// One row of future_nodes.
#[derive(Debug, Clone)]
struct Node {
    episode: String,
    scene: String,
    step: u32,
    candidate: u32,
    count: u32,
    angle: f32,
    distance: f32,
    position: [f32; 3],
    future: Vec<f32>,
    ghost: Vec<f32>,
    views: Option<Vec<f32>>,
    visited: bool,
    goal: Option<f32>,
    teacher: bool,
}

fn read_nodes(out: &Path) -> Vec<Node> {
    let f = std::fs::File::open(out.join("future_nodes/part-00000-of-00001.parquet")).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(f).unwrap().build().unwrap();
    let mut nodes = Vec::new();
    for b in reader {
        let b = b.unwrap();
        let col = |n: &str| b.column_by_name(n).unwrap().clone();
        let s = |n: &str| col(n).as_any().downcast_ref::<StringArray>().unwrap().clone();
        let u = |n: &str| col(n).as_any().downcast_ref::<UInt32Array>().unwrap().clone();
        let fl = |n: &str| col(n).as_any().downcast_ref::<Float32Array>().unwrap().clone();
        let bo = |n: &str| col(n).as_any().downcast_ref::<BooleanArray>().unwrap().clone();
        let fsl = |n: &str| col(n).as_any().downcast_ref::<FixedSizeListArray>().unwrap().clone();
        let (ids, scenes, steps, cands, counts) =
            (s("episode_id"), s("scene_id"), u("step"), u("candidate"), u("num_candidates"));
        let (angles, dists, goal) = (fl("angle"), fl("distance"), fl("goal_distance"));
        let (pos, future, ghost) = (fsl("position"), fsl("future"), fsl("candidate_feature"));
        let views = col("view_embeddings").as_any().downcast_ref::<ListArray>().unwrap().clone();
        let (visited, teacher) = (bo("visited"), bo("teacher"));
        let row = |a: &FixedSizeListArray, r: usize| -> Vec<f32> {
            a.value(r).as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec()
        };
        for r in 0..b.num_rows() {
            let p = row(&pos, r);
            nodes.push(Node {
                episode: ids.value(r).to_string(),
                scene: scenes.value(r).to_string(),
                step: steps.value(r),
                candidate: cands.value(r),
                count: counts.value(r),
                angle: angles.value(r),
                distance: dists.value(r),
                position: [p[0], p[1], p[2]],
                future: row(&future, r),
                ghost: row(&ghost, r),
                views: (!views.is_null(r))
                    .then(|| views.value(r).as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec()),
                visited: visited.value(r),
                goal: (!goal.is_null(r)).then(|| goal.value(r)),
                teacher: teacher.value(r),
            });
        }
    }
    nodes
}

/// Geodesic distances to `goal` over the nav map's cells, computed here: Dijkstra from the
/// goal's cell over edges to every cell up to 3 cells away in any direction (so paths bend at
/// 16 headings, within ~1 % of straight lines) whose straight segment stays on navigable
/// cells, sampled every quarter cell. None for a cell off the map or cut off from the goal.
struct Geodesic<'a> {
    nav: &'a unitedvln::sim::navmap::NavMap,
    dist: Vec<f64>,
}

impl<'a> Geodesic<'a> {
    fn cell(nav: &unitedvln::sim::navmap::NavMap, x: f64, z: f64) -> Option<(usize, usize)> {
        let (i, j) = (((x - nav.x0) / nav.cell).floor(), ((z - nav.z0) / nav.cell).floor());
        (i >= 0.0
            && j >= 0.0
            && (i as usize) < nav.nx
            && (j as usize) < nav.nz
            && nav.navigable(i as usize, j as usize))
        .then_some((i as usize, j as usize))
    }

    fn centre(nav: &unitedvln::sim::navmap::NavMap, i: usize, j: usize) -> (f64, f64) {
        (nav.x0 + (i as f64 + 0.5) * nav.cell, nav.z0 + (j as f64 + 0.5) * nav.cell)
    }

    fn free(nav: &unitedvln::sim::navmap::NavMap, a: (f64, f64), b: (f64, f64)) -> bool {
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let n = (len / (0.25 * nav.cell)).ceil().max(1.0) as usize;
        (0..=n).all(|k| {
            let t = k as f64 / n as f64;
            Self::cell(nav, a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)).is_some()
        })
    }

    fn from_goal(nav: &'a unitedvln::sim::navmap::NavMap, goal: [f64; 3]) -> Geodesic<'a> {
        let mut dist = vec![f64::INFINITY; nav.nx * nav.nz];
        let Some(g) = Self::cell(nav, goal[0], goal[2]) else { return Geodesic { nav, dist } };
        let gc = Self::centre(nav, g.0, g.1);
        dist[g.1 * nav.nx + g.0] = ((goal[0] - gc.0).powi(2) + (goal[2] - gc.1).powi(2)).sqrt();
        #[derive(PartialEq)]
        struct Item(f64, usize);
        impl Eq for Item {}
        impl PartialOrd for Item {
            fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
                Some(self.cmp(o))
            }
        }
        impl Ord for Item {
            fn cmp(&self, o: &Self) -> std::cmp::Ordering {
                o.0.total_cmp(&self.0)
            }
        }
        let mut heap = BinaryHeap::from([Item(dist[g.1 * nav.nx + g.0], g.1 * nav.nx + g.0)]);
        while let Some(Item(d, k)) = heap.pop() {
            if d > dist[k] {
                continue;
            }
            let (i, j) = (k % nav.nx, k / nav.nx);
            for di in -3i64..=3 {
                for dj in -3i64..=3 {
                    let (ni, nj) = (i as i64 + di, j as i64 + dj);
                    if (di, dj) == (0, 0) || ni < 0 || nj < 0 || ni >= nav.nx as i64 || nj >= nav.nz as i64 {
                        continue;
                    }
                    let (ni, nj) = (ni as usize, nj as usize);
                    if !nav.navigable(ni, nj) {
                        continue;
                    }
                    let (a, b) = (Self::centre(nav, i, j), Self::centre(nav, ni, nj));
                    if !Self::free(nav, a, b) {
                        continue;
                    }
                    let nd = d + ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
                    if nd < dist[nj * nav.nx + ni] {
                        dist[nj * nav.nx + ni] = nd;
                        heap.push(Item(nd, nj * nav.nx + ni));
                    }
                }
            }
        }
        Geodesic { nav, dist }
    }

    fn to(&self, p: [f64; 3]) -> Option<f64> {
        let (i, j) = Self::cell(self.nav, p[0], p[2])?;
        let c = Self::centre(self.nav, i, j);
        let d = self.dist[j * self.nav.nx + i];
        d.is_finite().then(|| d + ((p[0] - c.0).powi(2) + (p[2] - c.1).powi(2)).sqrt())
    }
}

#[test]
fn every_candidate_of_every_step_has_a_row_and_the_teacher_walks_the_nav_map() {
    let dir = tempfile::tempdir().unwrap();
    let (p, out) = run_fuse(dir.path(), "", &[]);
    let nodes = read_nodes(&out);
    let steps =
        unitedvln::dataset::trajectories::read_step_context(&out.join("trajectories/part-00000-of-00001.parquet"))
            .unwrap();
    let episodes =
        unitedvln::dataset::episodes::read_episodes(&out.join("episodes/part-00000-of-00001.parquet")).unwrap();
    let cfg = PipelineConfig::load(&p).unwrap();
    let mut worlds = Worlds::new(&cfg);

    // One row per candidate, in (episode, step, candidate) order, with the step's candidates.
    let expected: usize = steps.iter().map(|s| s.candidates.len()).sum();
    assert!(expected >= 6, "the tiny episode has candidates ({expected})");
    assert_eq!(nodes.len(), expected);
    let mut k = 0;
    let mut teachers = 0;
    for s in &steps {
        let rows = &nodes[k..k + s.candidates.len()];
        k += s.candidates.len();
        let goal = episodes.iter().find(|e| e.episode_id == s.episode_id).unwrap().goal_position;
        let World::House(h) = worlds.get(&s.scene_id).unwrap() else { panic!("a simulator house") };
        let geo = Geodesic::from_goal(&h.nav, goal);
        let visited: Vec<[f64; 3]> = steps
            .iter()
            .filter(|o| o.episode_id == s.episode_id && o.step <= s.step)
            .map(|o| o.agent_position)
            .collect();
        for (c, (n, cand)) in rows.iter().zip(&s.candidates).enumerate() {
            assert_eq!(
                (n.episode.as_str(), n.scene.as_str(), n.step),
                (s.episode_id.as_str(), s.scene_id.as_str(), s.step)
            );
            assert_eq!((n.candidate, n.count), (c as u32, s.candidates.len() as u32));
            assert_eq!((n.angle, n.distance), (cand.angle as f32, cand.distance as f32));
            assert_eq!(n.position, cand.position.map(|x| x as f32));
            let near = visited
                .iter()
                .map(|v| ((v[0] - cand.position[0]).powi(2) + (v[2] - cand.position[2]).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min);
            assert_eq!(n.visited, near <= 0.5, "step {} candidate {c}: nearest visited {near}", s.step);
            // The pipeline's string-pulled path against this grid search: within a few cells.
            let mine = geo.to(cand.position);
            match (n.goal, mine) {
                (Some(d), Some(m)) => {
                    assert!((d as f64 - m).abs() <= 0.03 * m + 0.15, "step {} candidate {c}: {d} vs {m}", s.step)
                }
                (None, None) => {}
                other => panic!("step {} candidate {c}: reachability differs: {other:?}", s.step),
            }
            // Widths, finiteness, the ghost feature's unit norm, 12 views × the node width.
            assert_eq!(n.future.len(), 32);
            assert!(n.future.iter().all(|x| x.is_finite()));
            assert_eq!(n.ghost.len(), 32);
            let norm: f32 = n.ghost.iter().map(|x| x * x).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-5, "{norm}");
            assert_eq!(n.views.as_ref().map(Vec::len), Some(12 * 32));
        }
        // The teacher: the smallest goal distance, and the closest by the grid search too.
        let picked: Vec<usize> = rows.iter().enumerate().filter(|(_, n)| n.teacher).map(|(c, _)| c).collect();
        let reachable: Vec<(usize, f32)> =
            rows.iter().enumerate().filter_map(|(c, n)| n.goal.map(|d| (c, d))).collect();
        if reachable.is_empty() {
            assert!(picked.is_empty());
            continue;
        }
        assert_eq!(picked.len(), 1, "step {}: one teacher", s.step);
        teachers += 1;
        let best = reachable.iter().map(|r| r.1).fold(f32::INFINITY, f32::min);
        assert_eq!(rows[picked[0]].goal, Some(best));
        let mine: Vec<f64> = s.candidates.iter().map(|c| geo.to(c.position).unwrap_or(f64::INFINITY)).collect();
        let min = mine.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(
            mine[picked[0]] <= min * 1.03 + 0.3,
            "step {}: teacher {} at {} vs best {min}",
            s.step,
            picked[0],
            mine[picked[0]]
        );
    }
    assert!(teachers > 0);
    // Candidates of a step get different future nodes (their panoramas differ).
    assert!(nodes.windows(2).any(|w| w[0].step == w[1].step && w[0].future != w[1].future));
    // The manifest records what made the nodes, random weights included.
    let m = std::fs::read_to_string(out.join("future_nodes/_manifest.json")).unwrap();
    assert!(m.contains("\"fusion_weights\"") && m.contains("random"), "{m}");
}

#[test]
fn the_future_node_is_the_projection_of_the_mean_of_its_stored_views() {
    use candle_core::{DType, Device, Tensor};
    use unitedvln::fusion::{FusionInputs, FusionNet};
    let dir = tempfile::tempdir().unwrap();
    let (p, out) = run_fuse(dir.path(), "", &[]);
    let cfg = PipelineConfig::load(&p).unwrap();
    let inputs = FusionInputs { image_hidden: 64, feature_channels: 64, nerf_embedding: 24 };
    let net = FusionNet::random(&cfg.fuse.fusion, inputs, 0, DType::F32).unwrap();
    for n in read_nodes(&out) {
        let views = Tensor::from_vec(n.views.clone().unwrap(), (1, 12, 32), &Device::Cpu).unwrap();
        let future = net.future_nodes(&views).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (a, b) in future.iter().zip(&n.future) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }
}

#[test]
fn branches_change_the_nodes_and_threads_do_not() {
    let dir = tempfile::tempdir().unwrap();
    let (_, out) = run_fuse(dir.path(), "", &["--threads", "1"]);
    let one = std::fs::read(out.join("future_nodes/part-00000-of-00001.parquet")).unwrap();
    let united = read_nodes(&out);
    let dir2 = tempfile::tempdir().unwrap();
    let (_, out2) = run_fuse(dir2.path(), "", &["--threads", "2"]);
    let two = std::fs::read(out2.join("future_nodes/part-00000-of-00001.parquet")).unwrap();
    assert!(one == two, "future_nodes differ between 1 and 2 threads");
    for branches in ["image", "feature"] {
        let d = tempfile::tempdir().unwrap();
        let (_, o) = run_fuse(d.path(), &format!("branches = \"{branches}\""), &[]);
        let nodes = read_nodes(&o);
        assert_eq!(nodes.len(), united.len());
        assert!(nodes.iter().zip(&united).all(|(a, b)| a.future != b.future), "{branches}");
        // The teacher's signals do not depend on the networks.
        assert!(nodes.iter().zip(&united).all(|(a, b)| a.goal == b.goal && a.teacher == b.teacher));
    }
}

#[test]
fn mismatched_settings_fail_before_any_stage_runs() {
    let dir = tempfile::tempdir().unwrap();
    for (extra, needle) in [
        ("views = 0", "fuse.views"),
        ("weights = \"/nonexistent/fusion.safetensors\"", "fuse.weights"),
        ("branches = \"both\"", "branches"),
    ] {
        let p = common::write_pipeline(dir.path(), "bad.toml", &fuse_toml(extra));
        let out = dir.path().join("bad-out");
        let o = common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(needle), "{extra}: {err}");
        assert!(!out.join("episodes").exists(), "{extra}: a stage ran");
    }
    let toml = fuse_toml("").replace("feature = 64 ", "feature = 32 ");
    let p = common::write_pipeline(dir.path(), "bad.toml", &toml);
    let out = dir.path().join("bad-out");
    let o = common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("fuse.volume.network.feature") && err.contains("64"), "{err}");
    assert!(!out.join("episodes").exists());
}

#[test]
fn the_view_facing_a_candidate_is_the_nearest_by_angle() {
    use unitedvln::stages::fuse::nearest_view;
    let deg = |d: f64| d.to_radians();
    assert_eq!(nearest_view(0.0, 12), 0);
    assert_eq!(nearest_view(deg(14.9), 12), 0);
    assert_eq!(nearest_view(deg(15.1), 12), 1);
    assert_eq!(nearest_view(deg(180.0), 12), 6);
    assert_eq!(nearest_view(deg(350.0), 12), 0);
    assert_eq!(nearest_view(deg(-31.0), 12), 11);
}
