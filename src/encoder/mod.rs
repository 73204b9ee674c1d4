//! Image encoders. CLIP ViT-B/16's vision tower (candle) and its preprocessing.

pub mod autograd_tower;
pub mod clip;
pub mod files;
pub mod fused_ops;
pub mod gpu_tower;
pub mod preprocess;
pub mod vision_tower;

pub use clip::{ClipConfig, ClipOutput, ClipVision, Forward, PatchFeatures, Weights};
