//! Image encoders. CLIP ViT-B/16's vision tower (candle) and its preprocessing.

pub mod clip;
pub mod files;
pub mod preprocess;

pub use clip::{ClipConfig, ClipOutput, ClipVision, PatchFeatures, Weights};
