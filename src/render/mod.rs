//! Renderers of future views: Gaussian splatting (and, later, volume rendering).

pub mod splat;
