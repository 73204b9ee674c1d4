//! The Pcd U-Net after PFGS (`models/pvcnn_unet.py`, `Regressor`): PointNet++ set abstraction
//! levels going down, feature propagation levels coming back up, GroupNorm + Swish (SiLU) after
//! every shared-MLP layer as in PVCNN, and a final linear layer to a descriptor of width D per
//! input point.
//!
//! * **Set abstraction** (level l): farthest point sampling picks `ceil(npoint_ratio · n)`
//!   centres among the previous level's points; a ball query takes, for each centre, up to
//!   `neighbours` points within `radius` (the nearest ones, ties by index; short groups are padded
//!   with the nearest, and the padding is masked out of the max so it gets no gradient); the
//!   grouped rows `[xyz_neighbour − xyz_centre, features_neighbour]` go through a shared MLP
//!   (Linear over the last dimension = PVCNN's 1×1 convolution, GroupNorm, SiLU per layer); the
//!   max over the neighbours is the centre's feature.
//! * **Feature propagation** (coarsest first): the coarse features are interpolated to the finer
//!   level from the 3 nearest coarse points with PVCNN's weights (`nearest_neighbor_interpolate`:
//!   inverse *squared* distance, clamped to [1e-10, 1e10], normalised), concatenated with the finer
//!   level's own features (the skip connection) and passed through a shared MLP.
//! * **Output**: one Linear to the descriptor (PFGS's last `create_mlp_components` layer: no
//!   norm, no activation).
//!
//! Farthest point sampling, ball query and 3-NN are discrete index computations on the CPU
//! ([`Plan`], kiddo KD-trees); the MLPs, GroupNorm, gathers (`index_select`), max and the
//! interpolation are candle ops, so gradients reach every weight. The interpolation weights are
//! constants of the plan. A plan depends only on the coordinates, so a trainer can build it once
//! per scene and reuse it every step ([`PcdUnet::plan`], [`PcdUnet::forward_planned`]).
//!
//! GroupNorm statistics are taken over all rows of one cloud (PVCNN's batch of one scene: all
//! points, or all centres × neighbours), per group of channels.
//!
//! **No point-voxel branch.** PVCNN's PVConv adds a voxel branch (voxelise at 32³/16³/8³, two
//! 3-D convolutions, squeeze-excitation, trilinear devoxelisation) beside each point MLP. We leave
//! it out. Cost: PFGS's PVConv blocks are about 10 GFLOP per forward (a single 3×3×3 Conv3d at
//! 32³ and 32 channels is 1.8 GFLOP) and twice that backward, and candle has no 3-D convolution
//! (it would be a hand-written im2col over 32³ grids), so several seconds per forward and more
//! per backward on this project's 2-core machines, for context the set abstraction levels
//! already gather at every scale. Input: the STQ primitives P′ are already a density-subsampled
//! set (paper Eq. 4–5), so the voxel branch's job of summarising dense neighbourhoods cheaply
//! is mostly done before the network sees the points. PFGS's global LinearAttention after its
//! fourth level is left out with its fourth level.
//!
//! PFGS's widths, for reference: SA (centres, radius, K, MLP) = (1024, 0.1, 32, [32, 64]),
//! (256, 0.2, 32, [64, 128]), (64, 0.4, 32, [128, 256]), (16, 0.8, 32, [128, 128, 128]); FP MLPs
//! [128, 128], [128, 128], [128, 128], [128, 128, 64]; head [128] then zdim = 16; GroupNorm(8).
//! Our default is three levels (the UnitedVLN supplement's three SA and three FP) at a quarter
//! to a half of those widths, sized for 50k–200k primitives on a 2-core CPU.

use std::num::NonZeroUsize;

use anyhow::{anyhow, bail, Result};
use candle_core::{DType, Tensor};
use candle_nn::{Init, Linear, Module, VarBuilder};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// One set abstraction level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SaLevel {
    /// Centres kept, as a fraction of the previous level's points (rounded up, at least 1).
    pub npoint_ratio: f64,
    /// Ball query radius in metres.
    pub radius: f32,
    /// Ball query's largest group.
    pub neighbours: usize,
    /// Output widths of the shared MLP's layers (each Linear + GroupNorm + SiLU).
    pub mlp: Vec<usize>,
}

/// The network's settings (`[model.unet]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PcdUnetConfig {
    /// Set abstraction levels, finest first.
    pub sa: Vec<SaLevel>,
    /// Feature propagation MLP widths, in the order they run (coarsest first, PVCNN's
    /// `fp_blocks` order); one per set abstraction level. `fp[i]` brings level `L − i`'s
    /// features to level `L − i − 1` (level 0: the input points).
    pub fp: Vec<Vec<usize>>,
    /// GroupNorm groups; every MLP width must be a multiple.
    pub groups: usize,
    /// Descriptor width D (PFGS's zdim).
    pub descriptor: usize,
    /// Also feed the absolute xyz as input features (PVCNN does; off by default so the network
    /// is translation invariant, the world frame's origin being arbitrary per scene).
    pub xyz_features: bool,
}

impl Default for PcdUnetConfig {
    /// About 1.3 s per forward on 100k points on 2 cores (plan 0.3 s, network 1.0 s; README).
    fn default() -> Self {
        PcdUnetConfig {
            sa: vec![
                SaLevel { npoint_ratio: 1.0 / 32.0, radius: 0.2, neighbours: 16, mlp: vec![16, 32] },
                SaLevel { npoint_ratio: 0.25, radius: 0.4, neighbours: 16, mlp: vec![32, 64] },
                SaLevel { npoint_ratio: 0.25, radius: 0.8, neighbours: 16, mlp: vec![64, 64] },
            ],
            fp: vec![vec![64, 64], vec![64, 32], vec![32, 32]],
            groups: 8,
            descriptor: 16,
            xyz_features: false,
        }
    }
}

impl PcdUnetConfig {
    /// Refuses settings the network cannot be built with, naming the setting.
    pub fn validate(&self) -> Result<()> {
        if self.sa.is_empty() {
            bail!("model.unet.sa: at least one set abstraction level is needed");
        }
        if self.fp.len() != self.sa.len() {
            bail!(
                "model.unet.fp has {} levels and model.unet.sa {}; each set abstraction needs its feature propagation",
                self.fp.len(),
                self.sa.len()
            );
        }
        if self.groups == 0 {
            bail!("model.unet.groups must be at least 1");
        }
        if self.descriptor == 0 {
            bail!("model.unet.descriptor must be at least 1");
        }
        let check_widths = |what: String, widths: &[usize]| -> Result<()> {
            if widths.is_empty() {
                bail!("{what}: at least one layer is needed");
            }
            for &w in widths {
                if w == 0 || w % self.groups != 0 {
                    bail!("{what}: width {w} is not a positive multiple of model.unet.groups = {}", self.groups);
                }
            }
            Ok(())
        };
        for (l, s) in self.sa.iter().enumerate() {
            if !(s.npoint_ratio > 0.0 && s.npoint_ratio <= 1.0) {
                bail!("model.unet.sa[{l}].npoint_ratio is {}; it must be in (0, 1]", s.npoint_ratio);
            }
            if !(s.radius > 0.0 && s.radius.is_finite()) {
                bail!("model.unet.sa[{l}].radius is {}; it must be a positive number of metres", s.radius);
            }
            if s.neighbours == 0 {
                bail!("model.unet.sa[{l}].neighbours must be at least 1");
            }
            check_widths(format!("model.unet.sa[{l}].mlp"), &s.mlp)?;
        }
        for (i, f) in self.fp.iter().enumerate() {
            check_widths(format!("model.unet.fp[{i}]"), f)?;
        }
        Ok(())
    }

    /// Input feature channels at level 0 (rgb, plus xyz when `xyz_features`).
    pub fn input_channels(&self) -> usize {
        if self.xyz_features {
            6
        } else {
            3
        }
    }

    /// Feature channels at each level after set abstraction (level 0 = input).
    fn level_channels(&self) -> Vec<usize> {
        let mut c = vec![self.input_channels()];
        c.extend(self.sa.iter().map(|s| *s.mlp.last().expect("validated")));
        c
    }

    /// Every tensor of the U-Net with its shape, in a fixed order (names under `unet.`).
    /// Linear weights are (out, in) as in PyTorch.
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut t = Vec::new();
        let mut mlp = |prefix: String, mut input: usize, widths: &[usize]| {
            for (j, &w) in widths.iter().enumerate() {
                t.push((format!("{prefix}.mlp.{j}.weight"), vec![w, input]));
                t.push((format!("{prefix}.mlp.{j}.bias"), vec![w]));
                t.push((format!("{prefix}.mlp.{j}.norm.weight"), vec![w]));
                t.push((format!("{prefix}.mlp.{j}.norm.bias"), vec![w]));
                input = w;
            }
        };
        let ch = self.level_channels();
        for (l, s) in self.sa.iter().enumerate() {
            mlp(format!("unet.sa.{l}"), 3 + ch[l], &s.mlp);
        }
        let levels = self.sa.len();
        let mut up = ch[levels];
        for (i, f) in self.fp.iter().enumerate() {
            mlp(format!("unet.fp.{i}"), up + ch[levels - i - 1], f);
            up = *f.last().expect("validated");
        }
        t.push(("unet.out.weight".to_string(), vec![self.descriptor, up]));
        t.push(("unet.out.bias".to_string(), vec![self.descriptor]));
        t
    }
}

/// Farthest point sampling of `m` indices (at most `points.len()`). Starts at point 0; each next
/// point is the one farthest (squared distance `dx·dx + dy·dy + dz·dz` in f32) from those already
/// taken, ties going to the lowest index. A point is never taken twice, even among duplicates.
///
/// The answer is the brute-force O(N·M) loop's, bit for bit, but faster: the points are split
/// into KD leaves of at most [`FPS_LEAF`] points with their bounding boxes, and a new sample
/// only visits the leaves whose box is closer to it than the largest distance held in the leaf
/// (no distance in the other leaves can shrink). The box test keeps a 1e-5 relative margin, far
/// above f32 rounding, so a leaf is skipped only when the loop would change nothing in it.
pub fn farthest_point_sample(points: &[[f32; 3]], m: usize) -> Vec<u32> {
    let n = points.len();
    let m = m.min(n);
    if m == 0 {
        return Vec::new();
    }
    let leaves = fps_leaves(points);
    // Leaf of each point and its slot there.
    let mut at = vec![(0u32, 0u32); n];
    for (li, leaf) in leaves.iter().enumerate() {
        for (k, &i) in leaf.index.iter().enumerate() {
            at[i as usize] = (li as u32, k as u32);
        }
    }
    let mut leaves = leaves;
    let mut out = Vec::with_capacity(m);
    let mut last = 0usize;
    loop {
        out.push(last as u32);
        let (li, k) = at[last];
        leaves[li as usize].dist[k as usize] = -1.0;
        leaves[li as usize].refresh();
        if out.len() == m {
            break;
        }
        let c = points[last];
        for leaf in leaves.iter_mut() {
            let mut lb = 0f32;
            for a in 0..3 {
                let d = (leaf.lo[a] - c[a]).max(c[a] - leaf.hi[a]).max(0.0);
                lb += d * d;
            }
            if lb * (1.0 - 1e-5) >= leaf.top {
                continue;
            }
            leaf.update(c);
        }
        // Largest distance, ties to the lowest index.
        let mut best = (f32::NEG_INFINITY, u32::MAX);
        for leaf in &leaves {
            if leaf.top > best.0 || (leaf.top == best.0 && leaf.top_index < best.1) {
                best = (leaf.top, leaf.top_index);
            }
        }
        last = best.1 as usize;
    }
    out
}

/// Largest leaf of [`farthest_point_sample`]'s KD split.
pub const FPS_LEAF: usize = 256;

struct FpsLeaf {
    /// Point indices, ascending.
    index: Vec<u32>,
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Squared distance to the nearest sample (−1 once taken).
    dist: Vec<f32>,
    lo: [f32; 3],
    hi: [f32; 3],
    /// The largest `dist` and the lowest index holding it.
    top: f32,
    top_index: u32,
}

impl FpsLeaf {
    fn refresh(&mut self) {
        let mut top = (f32::NEG_INFINITY, u32::MAX);
        for (k, &d) in self.dist.iter().enumerate() {
            if d > top.0 {
                top = (d, self.index[k]);
            }
        }
        (self.top, self.top_index) = top;
    }

    fn update(&mut self, c: [f32; 3]) {
        let mut top = (f32::NEG_INFINITY, u32::MAX);
        for k in 0..self.dist.len() {
            let (dx, dy, dz) = (self.xs[k] - c[0], self.ys[k] - c[1], self.zs[k] - c[2]);
            let e = dx * dx + dy * dy + dz * dz;
            if e < self.dist[k] {
                self.dist[k] = e;
            }
            if self.dist[k] > top.0 {
                top = (self.dist[k], self.index[k]);
            }
        }
        (self.top, self.top_index) = top;
    }
}

fn fps_leaves(points: &[[f32; 3]]) -> Vec<FpsLeaf> {
    let mut order: Vec<u32> = (0..points.len() as u32).collect();
    let mut spans = vec![(0usize, points.len())];
    let mut leaves = Vec::new();
    while let Some((a, b)) = spans.pop() {
        let part = &mut order[a..b];
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for &i in part.iter() {
            for k in 0..3 {
                lo[k] = lo[k].min(points[i as usize][k]);
                hi[k] = hi[k].max(points[i as usize][k]);
            }
        }
        if part.len() <= FPS_LEAF {
            let mut index = part.to_vec();
            index.sort_unstable();
            let coord = |k: usize| index.iter().map(|&i| points[i as usize][k]).collect::<Vec<f32>>();
            let (xs, ys, zs) = (coord(0), coord(1), coord(2));
            leaves.push(FpsLeaf {
                dist: vec![f32::INFINITY; index.len()],
                top: f32::INFINITY,
                top_index: index[0],
                index,
                xs,
                ys,
                zs,
                lo,
                hi,
            });
            continue;
        }
        let axis = (0..3).max_by(|&x, &y| (hi[x] - lo[x]).total_cmp(&(hi[y] - lo[y]))).unwrap_or(0);
        let mid = part.len() / 2;
        part.select_nth_unstable_by(mid, |&i, &j| {
            points[i as usize][axis].total_cmp(&points[j as usize][axis]).then(i.cmp(&j))
        });
        spans.push((a, a + mid));
        spans.push((a + mid, b));
    }
    leaves
}

fn tree(points: &[[f32; 3]], what: &str) -> Result<ImmutableKdTree<f32, 3>> {
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        bail!("{what}: point {i} has a non-finite coordinate");
    }
    ImmutableKdTree::new_from_slice(points).map_err(|e| anyhow!("{what}: building the KD-tree: {e}"))
}

fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    dx * dx + dy * dy + dz * dz
}

/// A ball query's groups: `k` slots per centre, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct BallGroups {
    pub k: usize,
    /// Indices into the queried points; `centres × k`.
    pub index: Vec<u32>,
    /// Whether a slot holds a real neighbour (false: padding, a copy of the slot 0 point).
    pub valid: Vec<bool>,
}

/// For each centre, the points within `radius` (squared distance in f32 `≤ radius²`), nearest
/// first (ties by index), at most `k`; shorter groups are padded with their first point
/// (marked not valid). A centre with no point within `radius` gets its nearest point as its one
/// valid neighbour.
pub fn ball_query(points: &[[f32; 3]], centres: &[[f32; 3]], radius: f32, k: usize) -> Result<BallGroups> {
    if points.is_empty() || k == 0 {
        bail!("ball query needs points and k ≥ 1");
    }
    let t = tree(points, "ball query")?;
    let r2 = radius * radius;
    // A little margin for the tree's own rounding; the exact test is below.
    let r2_query = r2 * (1.0 + 1e-4) + f32::MIN_POSITIVE;
    let groups: Vec<(Vec<u32>, Vec<bool>)> = centres
        .par_iter()
        .with_min_len(256)
        .map(|c| {
            let mut found: Vec<(f32, u32)> = t
                .query(c)
                .within::<SquaredEuclidean<f32>>(r2_query)
                .execute()
                .iter()
                .map(|r| (d2(c, &points[r.item as usize]), r.item as u32))
                .filter(|&(d, _)| d <= r2)
                .collect();
            if found.is_empty() {
                let r = t.query(c).nearest_one::<SquaredEuclidean<f32>>().execute();
                found.push((0.0, r.item as u32));
            }
            found.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            found.truncate(k);
            let mut idx: Vec<u32> = found.iter().map(|f| f.1).collect();
            let mut valid = vec![true; idx.len()];
            while idx.len() < k {
                idx.push(idx[0]);
                valid.push(false);
            }
            (idx, valid)
        })
        .collect();
    let mut out = BallGroups { k, index: Vec::with_capacity(centres.len() * k), valid: Vec::new() };
    for (i, v) in groups {
        out.index.extend(i);
        out.valid.extend(v);
    }
    Ok(out)
}

/// Interpolation from known points to queries: `k` slots per query, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Interpolation {
    pub k: usize,
    /// Indices into the known points; `queries × k`.
    pub index: Vec<u32>,
    /// Weights summing to 1 per query.
    pub weight: Vec<f64>,
}

/// PVCNN's 3-NN interpolation weights: the `k` (3, or fewer when fewer points are known)
/// nearest known points of each query (ties by index), weighted by 1 / clamp(d², 1e-10, 1e10)
/// (d² the f32 squared distance), normalised to sum to 1.
pub fn three_nn_interpolation(known: &[[f32; 3]], queries: &[[f32; 3]], k: usize) -> Result<Interpolation> {
    if known.is_empty() || k == 0 {
        bail!("3-NN interpolation needs known points and k ≥ 1");
    }
    let k = k.min(known.len());
    let t = tree(known, "3-NN interpolation")?;
    // A couple of extra candidates so ties at the k-th place are settled by index here.
    let ask = NonZeroUsize::new((k + 2).min(known.len())).expect("k ≥ 1");
    let rows: Vec<(Vec<u32>, Vec<f64>)> = queries
        .par_iter()
        .with_min_len(1024)
        .map(|q| {
            let mut found: Vec<(f32, u32)> = t
                .query(q)
                .nearest_n::<SquaredEuclidean<f32>>(ask)
                .execute()
                .iter()
                .map(|r| (d2(q, &known[r.item as usize]), r.item as u32))
                .collect();
            found.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            found.truncate(k);
            let recip: Vec<f64> = found.iter().map(|&(d, _)| 1.0 / (d as f64).clamp(1e-10, 1e10)).collect();
            let total: f64 = recip.iter().sum();
            (found.iter().map(|f| f.1).collect(), recip.iter().map(|w| w / total).collect())
        })
        .collect();
    let mut out = Interpolation { k, index: Vec::with_capacity(queries.len() * k), weight: Vec::new() };
    for (i, w) in rows {
        out.index.extend(i);
        out.weight.extend(w);
    }
    Ok(out)
}

/// One set abstraction level's discrete part.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelPlan {
    /// Indices into the previous level of this level's centres, in sampling order.
    pub centres: Vec<u32>,
    /// The centres' neighbours in the previous level.
    pub groups: BallGroups,
    /// From this level's centres back to the previous level's points.
    pub interpolation: Interpolation,
}

/// Everything discrete about one cloud: sampling, grouping and interpolation, finest level first.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Input points.
    pub points: usize,
    pub levels: Vec<LevelPlan>,
}

/// GroupNorm over the rows of an (R, C) tensor, per group of C / groups channels, with a
/// per-channel affine (eps 1e-5, PyTorch's).
#[derive(Debug, Clone)]
pub struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
}

impl GroupNorm {
    pub fn new(channels: usize, groups: usize, vb: VarBuilder) -> Result<GroupNorm> {
        if groups == 0 || channels % groups != 0 {
            bail!("GroupNorm: {channels} channels do not split into {groups} groups");
        }
        let weight = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        Ok(GroupNorm { weight, bias, groups })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (r, c) = x.dims2()?;
        let (g, per) = (self.groups, c / self.groups);
        // Column sums as a (1 × R)·(R × C) product (much faster in candle than a reduction over
        // the rows), then summed per group: two passes, mean first, then the centred squares.
        let ones = Tensor::ones((1, r), x.dtype(), x.device())?;
        let group_mean = |t: &Tensor| -> Result<Tensor> {
            let s = ones.matmul(t)?.reshape((g, per))?.sum_keepdim(1)?;
            Ok((s / (r * per) as f64)?.broadcast_as((g, per))?.reshape((1, c))?)
        };
        let centred = x.broadcast_sub(&group_mean(x)?)?;
        let rstd = (group_mean(&centred.sqr()?)? + 1e-5)?.sqrt()?.recip()?;
        Ok(centred.broadcast_mul(&rstd.broadcast_mul(&self.weight)?)?.broadcast_add(&self.bias)?)
    }
}

/// Linear + GroupNorm + SiLU per layer, over the last dimension of (R, C) rows.
#[derive(Debug, Clone)]
pub struct SharedMlp {
    layers: Vec<(Linear, GroupNorm)>,
}

impl SharedMlp {
    pub fn new(input: usize, widths: &[usize], groups: usize, vb: VarBuilder) -> Result<SharedMlp> {
        let mut layers = Vec::new();
        let mut c = input;
        for (j, &w) in widths.iter().enumerate() {
            let lvb = vb.pp(j.to_string());
            layers.push((candle_nn::linear(c, w, lvb.clone())?, GroupNorm::new(w, groups, lvb.pp("norm"))?));
            c = w;
        }
        Ok(SharedMlp { layers })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for (lin, norm) in &self.layers {
            x = candle_nn::ops::silu(&norm.forward(&lin.forward(&x)?)?)?;
        }
        Ok(x)
    }
}

/// The Pcd U-Net (module documentation).
#[derive(Debug, Clone)]
pub struct PcdUnet {
    pub config: PcdUnetConfig,
    sa: Vec<SharedMlp>,
    fp: Vec<SharedMlp>,
    out: Linear,
}

/// What a set abstraction's masked-out padding adds before the max.
const PADDING_PENALTY: f64 = -1e30;

impl PcdUnet {
    /// Builds the network on `vb` (its tensors under `unet.`; pass the root builder).
    pub fn new(config: &PcdUnetConfig, vb: VarBuilder) -> Result<PcdUnet> {
        config.validate()?;
        let vb = vb.pp("unet");
        let ch = config.level_channels();
        let mut sa = Vec::new();
        for (l, s) in config.sa.iter().enumerate() {
            sa.push(SharedMlp::new(3 + ch[l], &s.mlp, config.groups, vb.pp(format!("sa.{l}.mlp")))?);
        }
        let levels = config.sa.len();
        let mut up = ch[levels];
        let mut fp = Vec::new();
        for (i, f) in config.fp.iter().enumerate() {
            fp.push(SharedMlp::new(up + ch[levels - i - 1], f, config.groups, vb.pp(format!("fp.{i}.mlp")))?);
            up = *f.last().expect("validated");
        }
        let out = candle_nn::linear(up, config.descriptor, vb.pp("out"))?;
        Ok(PcdUnet { config: config.clone(), sa, fp, out })
    }

    /// Sampling, grouping and interpolation for a cloud.
    pub fn plan(&self, points: &[[f32; 3]]) -> Result<Plan> {
        plan(&self.config, points)
    }

    /// Plans and runs: (N, 3) xyz and (N, 3) rgb in [0, 1] → (N, D) descriptors.
    pub fn forward(&self, xyz: &Tensor, rgb: &Tensor) -> Result<Tensor> {
        let p = self.plan(&points_of(xyz)?)?;
        self.forward_planned(&p, xyz, rgb)
    }

    /// Runs with a plan made for the same coordinates.
    pub fn forward_planned(&self, plan: &Plan, xyz: &Tensor, rgb: &Tensor) -> Result<Tensor> {
        let (n, c3) = xyz.dims2()?;
        if c3 != 3 || rgb.dims2()? != (n, 3) {
            bail!(
                "the Pcd U-Net wants xyz and rgb as N × 3 each; got {} and {}",
                super::shape_text(xyz.dims()),
                super::shape_text(rgb.dims())
            );
        }
        if plan.points != n || plan.levels.len() != self.sa.len() {
            bail!("the plan was made for {} points and {} levels, not {n} points", plan.points, plan.levels.len());
        }
        let (dev, dtype) = (xyz.device().clone(), xyz.dtype());
        let rgb = rgb.to_dtype(dtype)?;
        let mut coords = vec![xyz.clone()];
        let mut feats = vec![if self.config.xyz_features { Tensor::cat(&[xyz, &rgb], 1)? } else { rgb }];
        for (l, lp) in plan.levels.iter().enumerate() {
            let (m, k) = (lp.centres.len(), lp.groups.k);
            let centre_idx = Tensor::from_slice(&lp.centres, m, &dev)?;
            let centre_xyz = coords[l].index_select(&centre_idx, 0)?;
            let group_idx = Tensor::from_slice(&lp.groups.index, m * k, &dev)?;
            let rel = coords[l]
                .index_select(&group_idx, 0)?
                .reshape((m, k, 3))?
                .broadcast_sub(&centre_xyz.unsqueeze(1)?)?
                .reshape((m * k, 3))?;
            let grouped = Tensor::cat(&[&rel, &feats[l].index_select(&group_idx, 0)?], 1)?;
            let x = self.sa[l].forward(&grouped)?;
            let c = x.dim(1)?;
            let penalty: Vec<f64> = lp.groups.valid.iter().map(|&v| if v { 0.0 } else { PADDING_PENALTY }).collect();
            let penalty = Tensor::from_vec(penalty, (m * k, 1), &dev)?.to_dtype(dtype)?;
            let pooled = x.broadcast_add(&penalty)?.reshape((m, k, c))?.max(1)?;
            coords.push(centre_xyz);
            feats.push(pooled);
        }
        let levels = plan.levels.len();
        let mut up = feats[levels].clone();
        for (i, mlp) in self.fp.iter().enumerate() {
            let fine = levels - i - 1;
            let ip = &plan.levels[fine].interpolation;
            let nf = coords[fine].dim(0)?;
            // One gather and weighting per neighbour slot: contiguous (nf, C) rows throughout,
            // faster in candle than a gather to (nf, k, C) and a sum over the middle axis.
            let mut interpolated: Option<Tensor> = None;
            for slot in 0..ip.k {
                let idx: Vec<u32> = ip.index.iter().skip(slot).step_by(ip.k).copied().collect();
                let w: Vec<f64> = ip.weight.iter().skip(slot).step_by(ip.k).copied().collect();
                let idx = Tensor::from_vec(idx, nf, &dev)?;
                let w = Tensor::from_vec(w, (nf, 1), &dev)?.to_dtype(dtype)?;
                let term = up.index_select(&idx, 0)?.broadcast_mul(&w)?;
                interpolated = Some(match interpolated {
                    None => term,
                    Some(acc) => (acc + term)?,
                });
            }
            let interpolated = interpolated.expect("k ≥ 1");
            up = mlp.forward(&Tensor::cat(&[&interpolated, &feats[fine]], 1)?)?;
        }
        Ok(self.out.forward(&up)?)
    }
}

/// The discrete part of a forward (see [`Plan`]).
pub fn plan(config: &PcdUnetConfig, points: &[[f32; 3]]) -> Result<Plan> {
    if points.is_empty() {
        bail!("the Pcd U-Net needs at least one point");
    }
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        let p = points[i];
        bail!("the Pcd U-Net's input point {i} is not finite ({}, {}, {})", p[0], p[1], p[2]);
    }
    let mut levels = Vec::new();
    let mut prev: Vec<[f32; 3]> = points.to_vec();
    for s in &config.sa {
        let m = ((s.npoint_ratio * prev.len() as f64).ceil() as usize).clamp(1, prev.len());
        let centres = farthest_point_sample(&prev, m);
        let centre_xyz: Vec<[f32; 3]> = centres.iter().map(|&i| prev[i as usize]).collect();
        let groups = ball_query(&prev, &centre_xyz, s.radius, s.neighbours)?;
        let interpolation = three_nn_interpolation(&centre_xyz, &prev, 3)?;
        levels.push(LevelPlan { centres, groups, interpolation });
        prev = centre_xyz;
    }
    Ok(Plan { points: points.len(), levels })
}

/// (N, 3) coordinates as f32 triples.
pub fn points_of(xyz: &Tensor) -> Result<Vec<[f32; 3]>> {
    let (_, c) = xyz.dims2()?;
    if c != 3 {
        bail!("xyz must be N × 3; got N × {c}");
    }
    let v: Vec<f32> = xyz.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    Ok(v.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
}
