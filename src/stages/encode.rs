//! `encode` stage (`trajectories` → `feature_cloud`): CLIP patch features of every view,
//! placed in the world at their patch's depth (paper Eq. 3, supp. A.1).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use arrow::array::{ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array};
use serde::{Deserialize, Serialize};

use crate::dataset::arrays::fixed_size_list;
use crate::dataset::trajectories::{decode_views, ViewRow};
use crate::dataset::{self, open_part, PartWriter};
use crate::encoder::preprocess::{clip_preprocess, short_side_size};
use crate::encoder::{ClipConfig, ClipVision, PatchFeatures, Weights};
use crate::geometry::heading_of;
use crate::geometry::valid_depth;
use crate::gpu::DeviceChoice;
use crate::pipeline::{PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;

/// `[encoder]` in the pipeline TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderSettings {
    /// A local `model.safetensors` of openai/clip-vit-base-patch16 (Hugging Face names), or
    /// `random:SEED` for seeded random weights (smoke runs only: meaningless features).
    /// The UNITEDVLN_CLIP_WEIGHTS environment variable, when set, takes precedence.
    pub weights: String,
    pub model: ClipConfig,
    pub patch_features: PatchFeatures,
    /// Views per forward pass.
    pub batch_views: usize,
    /// clip_targets also stores each target's patch grid.
    pub target_patch_grid: bool,
    /// Where CLIP runs: `auto` (a hardware GPU when there is one, else the CPU), `cpu`, or
    /// `gpu` (any wgpu adapter, lavapipe included). Not part of the cache key: the GPU's
    /// numbers agree with the CPU's to 1e-4 of the output scale, and every part's manifest
    /// records the device that computed it.
    pub device: DeviceChoice,
}

impl Default for EncoderSettings {
    fn default() -> Self {
        EncoderSettings {
            weights: "random:0".into(),
            model: ClipConfig::default(),
            patch_features: PatchFeatures::Hidden,
            batch_views: 24,
            target_patch_grid: false,
            device: DeviceChoice::Auto,
        }
    }
}

impl EncoderSettings {
    pub fn resolved_weights(&self) -> Result<Weights> {
        match std::env::var("UNITEDVLN_CLIP_WEIGHTS") {
            Ok(p) if !p.is_empty() => Ok(Weights::File(PathBuf::from(p))),
            _ => Weights::parse(&self.weights),
        }
    }

    /// The settings and the resolved weights (path and sha256, or the seed), as hashed into
    /// the manifest of every stage that encodes.
    pub fn manifest_config(&self) -> serde_json::Value {
        let weights = self
            .resolved_weights()
            .and_then(|w| w.describe())
            .unwrap_or_else(|e| serde_json::json!({ "error": e.to_string() }));
        let mut encoder = serde_json::json!(self);
        if let Some(e) = encoder.as_object_mut() {
            e.remove("device");
        }
        serde_json::json!({ "encoder": encoder, "weights": weights })
    }

    /// The weights a run will load exist and hold every tensor of the configured model.
    pub fn preflight(&self) -> Result<()> {
        if let Weights::File(p) = self.resolved_weights()? {
            let from = if std::env::var("UNITEDVLN_CLIP_WEIGHTS").is_ok_and(|v| !v.is_empty()) {
                "UNITEDVLN_CLIP_WEIGHTS"
            } else {
                "encoder.weights"
            };
            if !p.is_file() {
                bail!(
                    "{from}: {} does not exist. Point it at a local model.safetensors of openai/clip-vit-base-patch16, \
                     or use random:SEED for a smoke run (meaningless features)",
                    p.display()
                );
            }
            crate::encoder::clip::check_weights(&p, &self.model).context(from)?;
        }
        // `gpu` must find an adapter now, not after the stages before this one; `auto`
        // falls back to the CPU by design.
        if self.device == DeviceChoice::Gpu {
            crate::gpu::open_device("unitedvln clip", true).context("encoder.device = gpu")?;
        }
        Ok(())
    }

    /// Loads the encoder, warning when its weights are random.
    pub fn load(&self, stage: &str) -> Result<ClipVision> {
        let weights = self.resolved_weights()?;
        // Once per run, not once per stage and shard.
        static WARNED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
        if let Weights::Random(seed) = weights {
            if !WARNED.swap(true, std::sync::atomic::Ordering::Relaxed) {
                tracing::warn!("random encoder weights (seed {seed}, first loaded by {stage}): CLIP features and targets are meaningless; set encoder.weights or UNITEDVLN_CLIP_WEIGHTS to a model.safetensors");
            }
        }
        ClipVision::load_on(&weights, &self.model, self.device)
    }

    pub fn feature_size(&self) -> usize {
        match self.patch_features {
            PatchFeatures::Hidden => self.model.hidden,
            PatchFeatures::Projected => self.model.projection,
        }
    }
}

pub struct EncodeStage;

/// One feature-cloud point.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchPoint {
    pub row: u32,
    pub col: u32,
    pub xyz: [f64; 3],
    pub depth: f64,
    pub theta: f64,
    pub scale: f64,
}

/// The geometry of every patch of a view with a valid depth: the median of the valid
/// depths of the pixels under the patch, the world point on the ray through the patch
/// centre at that depth, the ray's world yaw and s = tan(HFOV/2)·d / W′.
pub fn patch_points(v: &ViewRow, cfg: &ClipConfig, max_depth: f64) -> Vec<PatchPoint> {
    let (w, h) = (v.intrinsics.width as usize, v.intrinsics.height as usize);
    let (nw, nh) = short_side_size(w, h, cfg.image);
    let (left, top) = (((nw - cfg.image) as f64 / 2.0) as usize, ((nh - cfg.image) as f64 / 2.0) as usize);
    let (sx, sy) = (w as f64 / nw as f64, h as f64 / nh as f64);
    let g = cfg.grid();
    let p = cfg.patch as f64;
    let tan_half = (v.intrinsics.hfov_deg().to_radians() / 2.0).tan();
    let mut out = Vec::new();
    for r in 0..g {
        for c in 0..g {
            let (x0, x1) = ((left as f64 + c as f64 * p) * sx, (left as f64 + (c + 1) as f64 * p) * sx);
            let (y0, y1) = ((top as f64 + r as f64 * p) * sy, (top as f64 + (r + 1) as f64 * p) * sy);
            let mut depths: Vec<f32> = Vec::new();
            for i in (y0.floor() as usize)..(y1.ceil() as usize).min(h) {
                for j in (x0.floor() as usize)..(x1.ceil() as usize).min(w) {
                    let d = v.depth[i * w + j];
                    if valid_depth(d, max_depth) {
                        depths.push(d);
                    }
                }
            }
            if depths.is_empty() {
                continue;
            }
            depths.sort_by(|a, b| a.total_cmp(b));
            let n = depths.len();
            let d =
                if n % 2 == 1 { depths[n / 2] as f64 } else { 0.5 * (depths[n / 2 - 1] as f64 + depths[n / 2] as f64) };
            let (u, vv) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
            let world = v.pose.camera_to_world(&v.intrinsics.unproject(u, vv, d));
            let ray = v.pose.rotation * v.intrinsics.ray_direction(u, vv);
            out.push(PatchPoint {
                row: r as u32,
                col: c as u32,
                xyz: [world.x, world.y, world.z],
                depth: d,
                theta: heading_of(ray.x, ray.z),
                scale: tan_half * d / g as f64,
            });
        }
    }
    out
}

impl Stage for EncodeStage {
    fn name(&self) -> StageName {
        StageName::Encode
    }
    fn inputs(&self, _cfg: &PipelineConfig) -> &'static [&'static str] {
        &["trajectories"]
    }
    fn output(&self) -> &'static str {
        "feature_cloud"
    }
    fn preflight(&self, cfg: &PipelineConfig) -> Result<()> {
        cfg.encoder.preflight()
    }
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        let mut v = cfg.encoder.manifest_config();
        v["max_depth"] = serde_json::json!(cfg.camera.max_depth);
        v
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let cfg = ctx.config;
        let set = &cfg.encoder;
        let enc = set.load("encode")?;
        let input = ctx.input(0);
        let size = set.feature_size();
        let spec = dataset::spec("feature_cloud")?;
        let mut writer = PartWriter::create_sized(&ctx.output, spec, &[("feature", size as i32)], 1 << 16)?;
        let reader = open_part(input, dataset::spec("trajectories")?, set.batch_views.max(1))?;
        let mut progress = Progress::new(format!("encode {}/{}", ctx.shard, ctx.shards), reader.rows(), "views");
        let (mut row, mut skipped, mut patches) = (0usize, 0u64, 0u64);
        for batch in reader {
            let batch = batch?;
            let views = decode_views(&batch, input, row)?;
            let mut pixels = Vec::with_capacity(views.len() * 3 * set.model.image * set.model.image);
            for v in &views {
                let (w, h) = (v.intrinsics.width as usize, v.intrinsics.height as usize);
                if w.min(h) < 2 {
                    bail!("{}: row {row}: a {w}x{h} view is too small to encode", input.display());
                }
                pixels.extend(clip_preprocess(&v.rgb, w, h, set.model.image));
            }
            let out = enc.forward(&enc.batch(pixels, views.len())?)?;
            let grid: Vec<f32> = enc.patch_grid(&out, set.patch_features)?.flatten_all()?.to_vec1()?;
            let g = set.model.grid();
            let mut cols = Columns::default();
            for (k, v) in views.iter().enumerate() {
                let pts = patch_points(v, &set.model, cfg.camera.max_depth);
                skipped += (g * g - pts.len()) as u64;
                for p in pts {
                    let base = ((k * g + p.row as usize) * g + p.col as usize) * size;
                    cols.push(v, &p, &grid[base..base + size]);
                }
            }
            patches += cols.rows() as u64;
            writer.write(&cols.finish(writer.schema())?)?;
            row += views.len();
            progress.inc(views.len() as u64);
        }
        progress.finish();
        let info = writer.finish()?;
        let stats = [
            ("views".to_string(), row as u64),
            ("patches".to_string(), patches),
            ("patches_without_depth".to_string(), skipped),
        ]
        .into();
        Ok(ShardOutput { info, stats, device: Some(enc.describe_device()) })
    }
}

#[derive(Default)]
struct Columns {
    ids: Vec<String>,
    steps: Vec<u32>,
    views: Vec<u32>,
    rows: Vec<u32>,
    cols: Vec<u32>,
    xyz: [Vec<f32>; 3],
    depth: Vec<f32>,
    theta: Vec<f32>,
    scale: Vec<f32>,
    feature: Vec<f32>,
}

impl Columns {
    fn rows(&self) -> usize {
        self.ids.len()
    }

    fn push(&mut self, v: &ViewRow, p: &PatchPoint, f: &[f32]) {
        self.ids.push(v.episode_id.clone());
        self.steps.push(v.step);
        self.views.push(v.view);
        self.rows.push(p.row);
        self.cols.push(p.col);
        for a in 0..3 {
            self.xyz[a].push(p.xyz[a] as f32);
        }
        self.depth.push(p.depth as f32);
        self.theta.push(p.theta as f32);
        self.scale.push(p.scale as f32);
        self.feature.extend_from_slice(f);
    }

    fn finish(self, schema: arrow::datatypes::SchemaRef) -> Result<RecordBatch> {
        let f = |v: Vec<f32>| -> ArrayRef { Arc::new(Float32Array::from(v)) };
        let u = |v: Vec<u32>| -> ArrayRef { Arc::new(UInt32Array::from(v)) };
        let [x, y, z] = self.xyz;
        // The writer's schema carries the configured feature width.
        let feature = fixed_size_list(schema.field_with_name("feature")?.data_type(), f(self.feature))?;
        let columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(self.ids.iter())),
            u(self.steps),
            u(self.views),
            u(self.rows),
            u(self.cols),
            f(x),
            f(y),
            f(z),
            f(self.depth),
            f(self.theta),
            f(self.scale),
            feature,
        ];
        Ok(RecordBatch::try_new(schema, columns)?)
    }
}
