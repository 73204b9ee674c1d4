//! Bytes per step of `primitives` and `gaussians` for one episode at the default camera
//! (224², 12 views), after its first 6 and all 15 steps: the step-interval layout the stages
//! write (one row per run of unchanged steps) against the previous layout (every step's
//! whole P′_t, schema versions primitives 1 / gaussians 2), same rows, same Parquet writer.
//! Run with `make bench`; results go to BENCHMARKS.md.

mod common;

use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, StringArray, UInt32Array};
use unitedvln::dataset::intervals::IntervalWriter;
use unitedvln::dataset::schema::parse_spec;
use unitedvln::dataset::{spec, DatasetSpec, PartWriter};
use unitedvln::gaussians::GaussianInitialiser;
use unitedvln::pipeline::PipelineConfig;
use unitedvln::stages::gaussians::gaussian_values;
use unitedvln::stages::stq::primitive_values;
use unitedvln::stq::IncrementalStq;

/// The previous layouts: the keys (episode_id, step), then the same value columns.
const PRIMITIVES_V1: &str = r#"{"dataset": "primitives", "version": 1, "description": "P'_t per step", "row": "sampled point",
  "sort_key": ["episode_id", "step"], "columns": [
  {"name": "episode_id", "type": "utf8", "nullable": false, "description": ""},
  {"name": "step", "type": "uint32", "nullable": false, "description": ""},
  {"name": "source_step", "type": "uint32", "nullable": false, "description": ""},
  {"name": "x", "type": "float32", "nullable": false, "description": ""},
  {"name": "y", "type": "float32", "nullable": false, "description": ""},
  {"name": "z", "type": "float32", "nullable": false, "description": ""},
  {"name": "r", "type": "uint8", "nullable": false, "description": ""},
  {"name": "g", "type": "uint8", "nullable": false, "description": ""},
  {"name": "b", "type": "uint8", "nullable": false, "description": ""},
  {"name": "density", "type": "float32", "nullable": false, "description": ""},
  {"name": "dense", "type": "bool", "nullable": false, "description": ""},
  {"name": "peak", "type": "bool", "nullable": false, "description": ""}]}"#;
const GAUSSIANS_V2: &str = r#"{"dataset": "gaussians", "version": 2, "description": "Gaussians per step", "row": "Gaussian",
  "sort_key": ["episode_id", "step"], "columns": [
  {"name": "episode_id", "type": "utf8", "nullable": false, "description": ""},
  {"name": "step", "type": "uint32", "nullable": false, "description": ""},
  {"name": "mean", "type": {"fixed_size_list": "float32", "size": 3}, "nullable": false, "description": ""},
  {"name": "quat", "type": {"fixed_size_list": "float32", "size": 4}, "nullable": false, "description": ""},
  {"name": "scale", "type": {"fixed_size_list": "float32", "size": 3}, "nullable": false, "description": ""},
  {"name": "opacity", "type": "float32", "nullable": false, "description": ""},
  {"name": "rgb", "type": {"fixed_size_list": "float32", "size": 3}, "nullable": false, "description": ""}]}"#;

/// Both layouts of one dataset for one episode prefix.
struct Layouts {
    per_step: PartWriter,
    intervals: (PartWriter, IntervalWriter),
}

impl Layouts {
    fn new(dir: &std::path::Path, name: &str, old: &'static DatasetSpec, new: &'static DatasetSpec) -> Self {
        let per_step = PartWriter::create(&dir.join(format!("{name}-per-step.parquet")), old, 1 << 20).unwrap();
        let w = PartWriter::create(&dir.join(format!("{name}-intervals.parquet")), new, 1 << 20).unwrap();
        let iw = IntervalWriter::new(&w).unwrap();
        Layouts { per_step, intervals: (w, iw) }
    }

    fn step(&mut self, step: u32, points: &[u32], values: &[ArrayRef]) {
        let n = points.len();
        let mut cols: Vec<ArrayRef> =
            vec![Arc::new(StringArray::from(vec!["episode"; n])), Arc::new(UInt32Array::from(vec![step; n]))];
        cols.extend(values.iter().cloned());
        self.per_step.write(&RecordBatch::try_new(self.per_step.schema(), cols).unwrap()).unwrap();
        let (w, iw) = &mut self.intervals;
        iw.step(w, "episode", step, points, values).unwrap();
    }

    /// (bytes per-step layout, bytes interval layout, rows of each).
    fn finish(self) -> (u64, u64, u64, u64) {
        let a = self.per_step.finish().unwrap();
        let (mut w, mut iw) = self.intervals;
        iw.finish(&mut w).unwrap();
        let b = w.finish().unwrap();
        (a.bytes, b.bytes, a.rows, b.rows)
    }
}

fn main() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/default.toml")).unwrap();
    let mut cfg = PipelineConfig::parse(&text, "pipelines/default.toml").unwrap();
    let (what, steps) = common::episode(&mut cfg, 15);
    println!("{what}");
    let prim_old: &'static DatasetSpec = Box::leak(Box::new(parse_spec(PRIMITIVES_V1, "v1").unwrap()));
    let gauss_old: &'static DatasetSpec = Box::leak(Box::new(parse_spec(GAUSSIANS_V2, "v2").unwrap()));
    let (prim_new, gauss_new) = (spec("primitives").unwrap(), spec("gaussians").unwrap());
    let dir = tempfile::tempdir().unwrap();
    let prefixes = [6usize, 15];
    let mut prims: Vec<Layouts> =
        prefixes.iter().map(|n| Layouts::new(dir.path(), &format!("primitives-{n}"), prim_old, prim_new)).collect();
    let mut gauss: Vec<Layouts> =
        prefixes.iter().map(|n| Layouts::new(dir.path(), &format!("gaussians-{n}"), gauss_old, gauss_new)).collect();
    let mut sampler = IncrementalStq::new(&cfg.stq);
    let (mut rgb, mut source) = (Vec::new(), Vec::new());
    for (t, (centre, xyz, colours)) in steps.iter().enumerate() {
        rgb.extend_from_slice(colours);
        source.extend(std::iter::repeat_n(t as u32, xyz.len()));
        let res = sampler.step(xyz, *centre);
        let points: Vec<u32> = res.keep.iter().map(|&i| i as u32).collect();
        let values = primitive_values(&res, sampler.points(), &rgb, &source);
        let p: Vec<[f32; 3]> = res.keep.iter().map(|&i| sampler.points()[i]).collect();
        let c: Vec<[u8; 3]> = res.keep.iter().map(|&i| rgb[i]).collect();
        let g = gaussian_values(gauss_new, &p, &c, cfg.gaussians.initialise(&p, &c)).unwrap();
        for (k, &n) in prefixes.iter().enumerate() {
            if t < n {
                prims[k].step(t as u32, &points, &values);
                gauss[k].step(t as u32, &points, &g);
            }
        }
    }
    println!("dataset     steps  layout      rows        bytes   bytes/step");
    for (name, layouts) in [("primitives", prims), ("gaussians", gauss)] {
        for (l, &n) in layouts.into_iter().zip(&prefixes) {
            let (old, new, old_rows, new_rows) = l.finish();
            let mib = |b: u64| b as f64 / (1 << 20) as f64;
            println!("{name:<10}  {n:>5}  per-step  {old_rows:>9}  {old:>11}  {:>7.2} MiB", mib(old) / n as f64);
            println!(
                "{name:<10}  {n:>5}  intervals {new_rows:>9}  {new:>11}  {:>7.2} MiB  ({:.1}x smaller)",
                mib(new) / n as f64,
                old as f64 / new as f64
            );
        }
    }
}
