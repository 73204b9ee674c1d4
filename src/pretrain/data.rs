//! What pre-training learns from, read from a pipeline's output root: each step's STQ
//! primitives P′_t with their colours (the `gaussians` dataset: positions and colours are the
//! primitives'), and the `renders` dataset's target views (camera, the simulator's ground
//! truth, and the analytic Gaussians' render of the same view, the baseline to beat).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, bail, Result};
use arrow::array::{FixedSizeListArray, Float32Array, ListArray, StringArray, UInt32Array};
use arrow::datatypes::{Float32Type, UInt8Type};

use crate::dataset::{self, gaussians::decode_gaussians, intervals::for_each_step, io::column, io::open_part};
use crate::geometry::{Intrinsics, Pose};
use crate::render::splat::SplatCamera;
use crate::stages::quality::list_row;

/// P′_t of one step.
pub struct StepScene {
    pub episode_id: String,
    pub step: u32,
    pub means: Vec<[f32; 3]>,
    /// Linear [0, 1].
    pub colours: Vec<[f32; 3]>,
}

/// One target view of a step.
pub struct TargetView {
    /// Index into [`ViewSet::scenes`].
    pub scene: usize,
    pub kind: String,
    pub target: u32,
    pub view: u32,
    pub camera: SplatCamera,
    /// The camera as the world has it (camera-to-world, OpenCV axes), for the NeRF branch.
    pub pose: Pose,
    pub intrinsics: Intrinsics,
    /// H × W × 3 in [0, 1].
    pub ground_truth: Vec<f32>,
    /// The analytic Gaussians' render (H × W × 3).
    pub analytic: Vec<f32>,
}

pub struct ViewSet {
    pub scenes: Vec<StepScene>,
    pub views: Vec<TargetView>,
}

fn complete(root: &Path, name: &str) -> Result<std::path::PathBuf> {
    let dir = root.join(name);
    if crate::pipeline::manifest::Manifest::read(&dir)?.is_none() {
        bail!("{}: the {name} dataset is missing or unfinished (no manifest); run the pipeline first", dir.display());
    }
    Ok(dir)
}

/// Reads the steps and target views of `root`, keeping views whose `kind` is in `kinds`
/// (all when empty).
pub fn load(root: &Path, kinds: &[String]) -> Result<ViewSet> {
    let mut scenes = Vec::new();
    let mut index: BTreeMap<(String, u32), usize> = BTreeMap::new();
    for part in crate::inspect::parts(&complete(root, "gaussians")?)? {
        for_each_step(&part, "gaussians", |id, step, batch| {
            let g = decode_gaussians(batch, &part)?;
            let colours = g.features.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
            index.insert((id.to_string(), step), scenes.len());
            scenes.push(StepScene { episode_id: id.to_string(), step, means: g.means, colours });
            Ok(())
        })?;
    }
    let mut views = Vec::new();
    let spec = dataset::spec("renders")?;
    for part in crate::inspect::parts(&complete(root, "renders")?)? {
        let mut row = 0usize;
        for batch in open_part(&part, spec, 16)? {
            let batch = batch?;
            let ids = column::<StringArray>(&batch, "episode_id", &part)?;
            let steps = column::<UInt32Array>(&batch, "step", &part)?;
            let targets = column::<UInt32Array>(&batch, "target", &part)?;
            let view_ids = column::<UInt32Array>(&batch, "view", &part)?;
            let kind = column::<StringArray>(&batch, "kind", &part)?;
            let c2w = column::<FixedSizeListArray>(&batch, "c2w", &part)?;
            let c2w = c2w.values().as_any().downcast_ref::<Float32Array>().expect("schema checked").values();
            let f = |name: &str| column::<Float32Array>(&batch, name, &part);
            let (fx, fy, cx, cy) = (f("fx")?, f("fy")?, f("cx")?, f("cy")?);
            let (w, h) =
                (column::<UInt32Array>(&batch, "width", &part)?, column::<UInt32Array>(&batch, "height", &part)?);
            let rgb = column::<ListArray>(&batch, "rgb", &part)?;
            let gt = column::<ListArray>(&batch, "gt_rgb", &part)?;
            for r in 0..batch.num_rows() {
                let at = row + r;
                if !kinds.is_empty() && !kinds.iter().any(|k| k == kind.value(r)) {
                    continue;
                }
                let key = (ids.value(r).to_string(), steps.value(r));
                let scene = *index.get(&key).ok_or_else(|| {
                    anyhow!(
                        "{}: row {at}: episode {} step {} has a target view but no Gaussians in {}",
                        part.display(),
                        key.0,
                        key.1,
                        root.join("gaussians").display()
                    )
                })?;
                let (ww, hh) = (w.value(r), h.value(r));
                let px = (ww * hh) as usize;
                let intr = Intrinsics {
                    width: ww,
                    height: hh,
                    fx: fx.value(r) as f64,
                    fy: fy.value(r) as f64,
                    cx: cx.value(r) as f64,
                    cy: cy.value(r) as f64,
                };
                let pose = Pose::from_row_major(&c2w[16 * r..16 * r + 16]);
                let ground_truth = list_row::<UInt8Type>(gt, r, "gt_rgb", &part, at, px * 3)?
                    .into_iter()
                    .map(|v| v as f32 / 255.0)
                    .collect();
                views.push(TargetView {
                    scene,
                    kind: kind.value(r).to_string(),
                    target: targets.value(r),
                    view: view_ids.value(r),
                    camera: SplatCamera::from_pose(&pose, &intr),
                    pose,
                    intrinsics: intr,
                    ground_truth,
                    analytic: list_row::<Float32Type>(rgb, r, "rgb", &part, at, px * 3)?,
                });
            }
            row += batch.num_rows();
        }
    }
    if views.is_empty() {
        bail!(
            "{}: no target views{} in the renders dataset",
            root.display(),
            if kinds.is_empty() { String::new() } else { format!(" of kind {}", kinds.join(" or ")) }
        );
    }
    Ok(ViewSet { scenes, views })
}
