//! `unitedvln report`: polars queries over the `quality` dataset, and a gallery of the best
//! and worst views (ground truth beside render) as PNGs with an index.html.

pub mod training;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use arrow::array::{Float32Array, ListArray, StringArray, UInt32Array, UInt8Array};
use polars::prelude::*;

use crate::dataset::{self, column, open_part, write_atomic};
use crate::pipeline::integrity::Completeness;
use crate::pipeline::manifest::Manifest;

/// The quality dataset as a lazy frame over the parts its manifest lists. An incomplete
/// dataset (missing parts, or parts of another shard count) would give tables over a
/// fraction of the views, so it is refused unless `allow_incomplete`.
fn quality_frame(root: &Path, allow_incomplete: bool) -> Result<LazyFrame> {
    let dir = root.join("quality");
    if !dir.is_dir() {
        bail!("{} has no quality dataset (run the quality stage)", root.display());
    }
    let mut parts = crate::inspect::parts(&dir)?;
    match Manifest::read(&dir)? {
        Some(m) => {
            let c = Completeness::of(&dir, &m)?;
            if !c.is_complete() || !c.unlisted.is_empty() {
                if !allow_incomplete {
                    bail!(
                        "{}: {}. Finish the quality stage for every shard first, or pass --allow-incomplete \
                         to report over the parts there are",
                        dir.display(),
                        c.describe()
                    );
                }
                tracing::warn!("{}: {}; reporting over the listed parts that are there", dir.display(), c.describe());
            }
            parts.retain(|p| c.present.iter().any(|n| p.file_name().is_some_and(|f| f.to_string_lossy() == *n)));
        }
        None if !allow_incomplete => bail!(
            "{}: no {} (the quality stage did not finish); pass --allow-incomplete to report anyway",
            dir.display(),
            crate::pipeline::manifest::MANIFEST
        ),
        None => {}
    }
    if parts.is_empty() {
        bail!("{} has no Parquet parts", dir.display());
    }
    for p in &parts {
        dataset::validate_part(p, dataset::spec("quality")?)?;
    }
    let paths: Vec<PlRefPath> = parts.iter().map(|p| PlRefPath::from(p.display().to_string().as_str())).collect();
    Ok(LazyFrame::scan_parquet_files(paths.into(), ScanArgsParquet { glob: false, ..ScanArgsParquet::default() })?)
}

fn summary(lf: LazyFrame, by: &[&str]) -> LazyFrame {
    let keys: Vec<Expr> = by.iter().map(|k| col(*k)).collect();
    lf.group_by(keys.clone())
        .agg([
            len().alias("views"),
            col("psnr").mean().alias("psnr_mean"),
            col("psnr").median().alias("psnr_median"),
            col("ssim").mean().alias("ssim_mean"),
            col("ssim").median().alias("ssim_median"),
            col("l1").mean().alias("l1_mean"),
            col("coverage").mean().alias("coverage_mean"),
        ])
        .sort(by.iter().map(|s| s.to_string()).collect::<Vec<_>>(), SortMultipleOptions::default())
}

/// The report tables as text.
pub fn report(root: &Path, worst: usize, allow_incomplete: bool) -> Result<String> {
    // Show whole tables unless the user configured polars' formatting.
    for (k, v) in [("POLARS_FMT_MAX_COLS", "16"), ("POLARS_TABLE_WIDTH", "180"), ("POLARS_FMT_STR_LEN", "40")] {
        if std::env::var_os(k).is_none() {
            std::env::set_var(k, v);
        }
    }
    let lf = quality_frame(root, allow_incomplete)?;
    let mut out = String::new();
    let all = lf.clone().with_column(lit("all").alias("views_of"));
    writeln!(out, "Render quality in {}\n", root.display())?;
    writeln!(out, "All views:\n{}\n", summary(all, &["views_of"]).collect()?)?;
    writeln!(out, "By scene and split:\n{}\n", summary(lf.clone(), &["scene_id", "split"]).collect()?)?;
    // Distance from the viewpoint to the nearest visited position, in 1 m buckets (3 = 3 m and beyond).
    let bucketed = lf.clone().with_column(
        when(col("nearest_visited").gt_eq(lit(3.0f32)))
            .then(lit(3u32))
            .otherwise(col("nearest_visited").cast(DataType::UInt32))
            .alias("distance_m"),
    );
    writeln!(
        out,
        "By distance to the nearest visited position (metres, floor; 3 = 3 m or more):\n{}\n",
        summary(bucketed, &["distance_m"]).collect()?
    )?;
    // How far the view looks: a view facing a wall a few centimetres away is easy to render
    // and must not carry the headline. Buckets by the median valid ground-truth depth.
    let d = col("gt_depth_median");
    let by_depth = lf.clone().with_column(
        when(d.clone().lt(lit(0.5f32)))
            .then(lit("a: < 0.5 m"))
            .when(d.clone().lt(lit(1.0f32)))
            .then(lit("b: 0.5-1 m"))
            .when(d.clone().lt(lit(2.0f32)))
            .then(lit("c: 1-2 m"))
            .when(d.clone().lt(lit(4.0f32)))
            .then(lit("d: 2-4 m"))
            .when(d.is_not_null())
            .then(lit("e: >= 4 m"))
            .otherwise(lit("f: no depth"))
            .alias("gt_depth"),
    );
    writeln!(
        out,
        "By ground-truth depth (median of the view's valid depths):\n{}\n",
        summary(by_depth, &["gt_depth"]).collect()?
    )?;
    let worst_df = lf
        .sort(["psnr"], SortMultipleOptions::default())
        .select([
            col("episode_id"),
            col("step"),
            col("target"),
            col("view"),
            col("psnr"),
            col("ssim"),
            col("coverage"),
            col("nearest_visited"),
            col("gt_depth_median"),
        ])
        .limit(worst as IdxSize)
        .collect()?;
    writeln!(out, "Worst {worst} views by PSNR:\n{worst_df}")?;
    Ok(out)
}

/// Keys of a rendered view.
type ViewKey = (String, u32, u32, u32);

/// Writes `dir/index.html` and one PNG per view (ground truth left, render right) for the
/// `n` best, the `n` closest to the median and the `n` worst views by PSNR: the median
/// views show what a typical render looks like.
pub fn gallery(root: &Path, dir: &Path, n: usize, allow_incomplete: bool) -> Result<Vec<PathBuf>> {
    let lf = quality_frame(root, allow_incomplete)?;
    let keys = [col("episode_id"), col("step"), col("target"), col("view"), col("psnr"), col("ssim")];
    let pick = |desc: bool| -> Result<DataFrame> {
        Ok(lf
            .clone()
            .sort(["psnr"], SortMultipleOptions::default().with_order_descending(desc))
            .select(keys.clone())
            .limit(n as IdxSize)
            .collect()?)
    };
    let finite = lf.clone().filter(col("psnr").is_finite());
    let median = finite.clone().select([col("psnr").median()]).collect()?.column("psnr")?.f32()?.get(0);
    let middle = match median {
        Some(m) => finite
            .with_column(((col("psnr") - lit(m)) * (col("psnr") - lit(m))).alias("from_median"))
            .sort(["from_median"], SortMultipleOptions::default())
            .select(keys.clone())
            .limit(n as IdxSize)
            .collect()?,
        None => pick(true)?.head(Some(0)),
    };
    let mut chosen: BTreeMap<ViewKey, (String, f32, f32)> = BTreeMap::new();
    for (label, df) in [("best", pick(true)?), ("median", middle), ("worst", pick(false)?)] {
        let ids = df.column("episode_id")?.str()?.clone();
        let steps = df.column("step")?.u32()?.clone();
        let targets = df.column("target")?.u32()?.clone();
        let views = df.column("view")?.u32()?.clone();
        let psnr = df.column("psnr")?.f32()?.clone();
        let ssim = df.column("ssim")?.f32()?.clone();
        for i in 0..df.height() {
            let key = (
                ids.get(i).unwrap_or_default().to_string(),
                steps.get(i).unwrap_or(0),
                targets.get(i).unwrap_or(0),
                views.get(i).unwrap_or(0),
            );
            chosen.entry(key).or_insert((
                label.to_string(),
                psnr.get(i).unwrap_or(f32::NAN),
                ssim.get(i).unwrap_or(f32::NAN),
            ));
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut written = Vec::new();
    let mut rows_html: Vec<(String, f32, String)> = Vec::new();
    let spec = dataset::spec("renders")?;
    for part in crate::inspect::parts(&root.join("renders"))? {
        for batch in open_part(&part, spec, 8)? {
            let batch = batch?;
            let ids = column::<StringArray>(&batch, "episode_id", &part)?;
            let steps = column::<UInt32Array>(&batch, "step", &part)?;
            let targets = column::<UInt32Array>(&batch, "target", &part)?;
            let views = column::<UInt32Array>(&batch, "view", &part)?;
            let (w, h) =
                (column::<UInt32Array>(&batch, "width", &part)?, column::<UInt32Array>(&batch, "height", &part)?);
            let rgb = column::<ListArray>(&batch, "rgb", &part)?;
            let gt = column::<ListArray>(&batch, "gt_rgb", &part)?;
            for r in 0..batch.num_rows() {
                let key = (ids.value(r).to_string(), steps.value(r), targets.value(r), views.value(r));
                let Some((label, psnr, ssim)) = chosen.get(&key) else { continue };
                let (ww, hh) = (w.value(r) as usize, h.value(r) as usize);
                let render = rgb.value(r);
                let render = render.as_any().downcast_ref::<Float32Array>().expect("schema checked");
                let truth = gt.value(r);
                let truth = truth.as_any().downcast_ref::<UInt8Array>().expect("schema checked");
                let mut img = vec![0u8; 2 * ww * hh * 3];
                for i in 0..hh {
                    for j in 0..ww {
                        for c in 0..3 {
                            img[(i * 2 * ww + j) * 3 + c] = truth.value((i * ww + j) * 3 + c);
                            img[(i * 2 * ww + ww + j) * 3 + c] =
                                (render.value((i * ww + j) * 3 + c).clamp(0.0, 1.0) * 255.0).round() as u8;
                        }
                    }
                }
                let name = format!("{label}-{}-s{}-t{}-v{}.png", key.0, key.1, key.2, key.3);
                let path = dir.join(&name);
                write_png(&path, &img, 2 * ww as u32, hh as u32)?;
                written.push(path);
                rows_html.push((label.clone(), *psnr, format!(
                    "<tr><td>{label}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{psnr:.2}</td><td>{ssim:.3}</td><td><img src=\"{name}\"></td></tr>",
                    key.0, key.1, key.2, key.3
                )));
            }
        }
    }
    // Best, median (both by descending PSNR), then worst (ascending).
    rows_html
        .sort_by(|a, b| a.0.cmp(&b.0).then(if a.0 == "worst" { a.1.total_cmp(&b.1) } else { b.1.total_cmp(&a.1) }));
    let mut html = String::from(
        "<!doctype html><meta charset=\"utf-8\"><title>unitedvln render gallery</title>\n<style>body{font-family:sans-serif}td{padding:4px}img{image-rendering:pixelated;width:448px}</style>\n<h1>Render gallery</h1><p>Left: simulator ground truth. Right: splatted render.</p>\n<table><tr><th></th><th>episode</th><th>step</th><th>target</th><th>view</th><th>PSNR</th><th>SSIM</th><th>ground truth | render</th></tr>\n",
    );
    for (_, _, row) in &rows_html {
        html.push_str(row);
        html.push('\n');
    }
    html.push_str("</table>\n");
    let index = dir.join("index.html");
    write_atomic(&index, html.as_bytes())?;
    written.push(index);
    Ok(written)
}

/// An 8-bit RGB PNG, written atomically.
pub fn write_png(path: &Path, rgb: &[u8], width: u32, height: u32) -> Result<()> {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header()?;
        w.write_image_data(rgb)?;
    }
    write_atomic(path, &bytes)
}
