//! Pre-training the Gaussian branch (issue: learned Gaussians): the image loss, an AdamW
//! whose state checkpoints hold, checkpoints and the training log.

pub mod checkpoint;
pub mod data;
pub mod log;
pub mod loss;
pub mod optim;
pub mod train;
