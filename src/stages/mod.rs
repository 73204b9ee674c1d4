//! One module per stage; each reads one dataset (or none) and writes one.

pub mod encode;
pub mod episodes;
pub mod fuse;
pub mod gaussians;
pub mod project;
pub mod quality;
pub mod render;
pub mod simulate;
pub mod stq;
pub mod targets;

use crate::pipeline::{Stage, StageName};

pub fn stage(name: StageName) -> &'static dyn Stage {
    match name {
        StageName::Episodes => &episodes::EpisodesStage,
        StageName::Simulate => &simulate::SimulateStage,
        StageName::Project => &project::ProjectStage,
        StageName::Stq => &stq::StqStage,
        StageName::Gaussians => &gaussians::GaussiansStage,
        StageName::Render => &render::RenderStage,
        StageName::Quality => &quality::QualityStage,
        StageName::Encode => &encode::EncodeStage,
        StageName::Targets => &targets::TargetsStage,
        StageName::Fuse => &fuse::FuseStage,
    }
}
