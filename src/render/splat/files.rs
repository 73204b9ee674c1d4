//! Files of `unitedvln splat`: a cameras JSON, Gaussians in the `gaussians` schema, and the
//! outputs (PNGs and a `splat_views` Parquet of the raw floats).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::{ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array};
use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::Deserialize;

use super::{Gaussians, SplatCamera, SplatImage};
use crate::dataset::arrays::{list, spec_type};
use crate::dataset::{self, column, PartWriter};
use crate::geometry::{Intrinsics, Pose, HABITAT_CAMERA_TO_OPENCV};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MatrixConvention {
    CameraToWorld,
    WorldToCamera,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraFrame {
    /// x right, y down, z forward.
    Opencv,
    /// Habitat / OpenGL: x right, y up, z backward.
    Habitat,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraEntry {
    width: u32,
    height: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    /// Row-major 4×4.
    matrix: Vec<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CamerasFile {
    convention: MatrixConvention,
    frame: CameraFrame,
    cameras: Vec<CameraEntry>,
}

/// Reads a cameras file:
/// `{"convention": "camera_to_world" | "world_to_camera", "frame": "opencv" | "habitat",
///   "cameras": [{"width", "height", "fx", "fy", "cx", "cy", "matrix": [16 row-major]}]}`.
pub fn load_cameras(path: &Path) -> Result<Vec<SplatCamera>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let f: CamerasFile = serde_json::from_str(&text).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    if f.cameras.is_empty() {
        bail!("{}: 'cameras' is empty", path.display());
    }
    let mut out = Vec::new();
    for (k, c) in f.cameras.iter().enumerate() {
        let at = format!("{}: cameras[{k}]", path.display());
        if c.matrix.len() != 16 || c.matrix.iter().any(|v| !v.is_finite()) {
            bail!("{at}.matrix must hold 16 finite numbers (row-major 4x4)");
        }
        if c.width == 0 || c.height == 0 || !(c.fx > 0.0 && c.fy > 0.0) || !c.cx.is_finite() || !c.cy.is_finite() {
            bail!("{at}: width, height, fx and fy must be positive and cx, cy finite");
        }
        let m = &c.matrix;
        let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
        let t = Vector3::new(m[3], m[7], m[11]);
        if (r.transpose() * r - Matrix3::identity()).abs().max() > 1e-4 {
            bail!("{at}.matrix: the rotation block is not orthonormal");
        }
        let (mut rot, mut trans) = (Rotation3::from_matrix_unchecked(r), t);
        if f.convention == MatrixConvention::WorldToCamera {
            rot = rot.inverse();
            trans = -(rot * t);
        }
        if f.frame == CameraFrame::Habitat {
            let [a, b, cc] = HABITAT_CAMERA_TO_OPENCV;
            rot = rot * Rotation3::from_matrix_unchecked(Matrix3::from_diagonal(&Vector3::new(a, b, cc)));
        }
        let intr = Intrinsics { fx: c.fx, fy: c.fy, cx: c.cx, cy: c.cy, width: c.width, height: c.height };
        out.push(SplatCamera::from_pose(&Pose::new(rot, trans), &intr));
    }
    Ok(out)
}

/// Reads Gaussians in the `gaussians` schema, optionally one episode and/or the Gaussians
/// of one step only (rows with first_step ≤ step ≤ last_step, each episode's ordered by
/// point as the render stage reads them). Without a step, every row (every interval).
pub fn load_gaussians(path: &Path, episode: Option<&str>, step: Option<u32>) -> Result<Gaussians> {
    let spec = dataset::spec("gaussians")?;
    let mut parts: Vec<RecordBatch> = Vec::new();
    for batch in dataset::open_part(path, spec, 1 << 16)? {
        let batch = batch?;
        let ids = column::<StringArray>(&batch, "episode_id", path)?;
        let first = column::<UInt32Array>(&batch, "first_step", path)?;
        let last = column::<UInt32Array>(&batch, "last_step", path)?;
        let mask: Vec<bool> = (0..batch.num_rows())
            .map(|i| {
                episode.is_none_or(|e| ids.value(i) == e)
                    && step.is_none_or(|s| first.value(i) <= s && s <= last.value(i))
            })
            .collect();
        parts.push(arrow::compute::filter_record_batch(&batch, &arrow::array::BooleanArray::from(mask))?);
    }
    let schema = parts.first().map_or_else(|| spec.arrow_schema(), |b| b.schema());
    let mut rows = arrow::compute::concat_batches(&schema, &parts)?;
    if step.is_some() && rows.num_rows() > 0 {
        // Episodes are contiguous in the file; order each one's rows by point.
        let ids = column::<StringArray>(&rows, "episode_id", path)?;
        let point = column::<UInt32Array>(&rows, "point", path)?;
        let mut ordinal = 0u32;
        let mut keys: Vec<(u32, u32, u32)> = Vec::with_capacity(rows.num_rows());
        for i in 0..rows.num_rows() {
            if i > 0 && ids.value(i) != ids.value(i - 1) {
                ordinal += 1;
            }
            keys.push((ordinal, point.value(i), i as u32));
        }
        keys.sort_unstable();
        let order = UInt32Array::from_iter_values(keys.iter().map(|k| k.2));
        rows = arrow::compute::take_record_batch(&rows, &order)?;
    }
    let all = crate::dataset::gaussians::decode_gaussians(&rows, path)?;
    if all.is_empty() {
        bail!(
            "{}: no Gaussians{}",
            path.display(),
            match (episode, step) {
                (None, None) => String::new(),
                (Some(e), None) => format!(" for episode {e}"),
                (None, Some(s)) => format!(" at step {s}"),
                (Some(e), Some(s)) => format!(" for episode {e} at step {s}"),
            }
        );
    }
    Ok(all)
}

/// Writes `view-NNN.png` (the first three channels, or the first one as grey) and
/// `splat.parquet`; returns the paths.
pub fn write_outputs(dir: &Path, images: &[SplatImage]) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut paths = Vec::new();
    for (v, img) in images.iter().enumerate() {
        let n = (img.width * img.height) as usize;
        let rgb: Vec<u8> = (0..n)
            .flat_map(|p| {
                let c = |k: usize| {
                    (img.colour[p * img.channels + k.min(img.channels - 1)].clamp(0.0, 1.0) * 255.0).round() as u8
                };
                [c(0), c(1), c(2)]
            })
            .collect();
        let p = dir.join(format!("view-{v:03}.png"));
        crate::report::write_png(&p, &rgb, img.width, img.height)?;
        paths.push(p);
    }
    let spec = dataset::spec("splat_views")?;
    let out = dir.join("splat.parquet");
    let mut writer = PartWriter::create(&out, spec, 16)?;
    let u =
        |f: &dyn Fn(&SplatImage) -> u32| -> ArrayRef { Arc::new(UInt32Array::from_iter_values(images.iter().map(f))) };
    let lens = |f: &dyn Fn(&SplatImage) -> usize| -> Vec<usize> { images.iter().map(f).collect() };
    let cat = |f: &dyn Fn(&SplatImage) -> &[f32]| -> ArrayRef {
        Arc::new(Float32Array::from(images.iter().flat_map(|i| f(i).iter().copied()).collect::<Vec<_>>()))
    };
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt32Array::from_iter_values(0..images.len() as u32)),
        u(&|i| i.width),
        u(&|i| i.height),
        u(&|i| i.channels as u32),
        list(spec_type(spec, "rgb"), &lens(&|i| i.colour.len()), cat(&|i| &i.colour))?,
        list(spec_type(spec, "alpha"), &lens(&|i| i.alpha.len()), cat(&|i| &i.alpha))?,
        list(spec_type(spec, "depth"), &lens(&|i| i.depth.len()), cat(&|i| &i.depth))?,
    ];
    writer.write(&RecordBatch::try_new(writer.schema(), columns)?)?;
    writer.finish()?;
    paths.push(out);
    Ok(paths)
}
