//! Datasets: their schemas and the Parquet reading and writing every stage shares.

pub mod arrays;
pub mod episodes;
pub mod feature_cloud;
pub mod gaussians;
pub mod intervals;
pub mod io;
pub mod schema;
pub mod temporary;
pub mod trajectories;

pub use io::{column, open_part, open_part_columns, read_part, validate_part, write_atomic, PartInfo, PartWriter};
pub use schema::{spec, DatasetSpec};

use std::path::{Path, PathBuf};

/// `ROOT/<dataset>/part-<i>-of-<n>.parquet`, zero-padded so names sort.
pub fn part_path(root: &Path, dataset: &str, shard: u32, shards: u32) -> PathBuf {
    root.join(dataset).join(part_name(shard, shards))
}

pub fn part_name(shard: u32, shards: u32) -> String {
    format!("part-{shard:05}-of-{shards:05}.parquet")
}
