//! Renderers of future views: Gaussian splatting and volume rendering of the feature cloud.

pub mod splat;
pub mod volume;
