//! unitedvln: the data pipeline for UnitedVLN-style VLN-CE agents.
//!
//! Stages read one dataset and write one, as Parquet parts under an output root; see the
//! README for the stages, datasets and conventions.

pub mod dataset;
pub mod encoder;
pub mod fusion;
pub mod gaussians;
pub mod geometry;
pub mod gpu;
pub mod inspect;
pub mod layers;
pub mod metrics;
pub mod pipeline;
pub mod pretrain;
pub mod progress;
pub mod release;
pub mod render;
pub mod report;
pub mod sim;
pub mod slurm;
pub mod stages;
pub mod stq;
pub mod world;
