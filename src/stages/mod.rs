//! One module per stage; each reads one dataset (or none) and writes one.

pub mod episodes;
pub mod project;
pub mod simulate;

use crate::pipeline::{Stage, StageName};

pub fn stage(name: StageName) -> &'static dyn Stage {
    match name {
        StageName::Episodes => &episodes::EpisodesStage,
        StageName::Simulate => &simulate::SimulateStage,
        StageName::Project => &project::ProjectStage,
    }
}
