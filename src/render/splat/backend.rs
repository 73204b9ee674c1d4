//! Which renderer splats: the CPU path of [`super`] or the wgpu path of [`super::gpu`].

use anyhow::Result;

use super::gpu::{GpuOptions, GpuSplatter};
use super::{render_views, Gaussians, SplatCamera, SplatImage, SplatSettings};

pub use crate::gpu::DeviceChoice;

pub enum Splatter {
    Cpu,
    Gpu(Box<GpuSplatter>),
}

impl Splatter {
    pub fn select(choice: DeviceChoice, options: &GpuOptions) -> Result<Splatter> {
        Ok(match choice {
            DeviceChoice::Cpu => Splatter::Cpu,
            DeviceChoice::Gpu => Splatter::gpu(GpuSplatter::open(options, true)?),
            DeviceChoice::Auto => match GpuSplatter::open(options, false) {
                Ok(g) => Splatter::gpu(g),
                Err(e) => {
                    crate::gpu::say_once(format!("splatting on the CPU: {e:#}"));
                    Splatter::Cpu
                }
            },
        })
    }

    fn gpu(g: GpuSplatter) -> Splatter {
        let a = g.adapter();
        crate::gpu::say_once(format!("splatting on GPU adapter {} ({}, {})", a.name, a.backend, a.driver));
        Splatter::Gpu(Box::new(g))
    }

    /// What rendered, for the manifest: {"device": "cpu"} or the adapter.
    pub fn describe(&self) -> serde_json::Value {
        match self {
            Splatter::Cpu => serde_json::json!({ "device": "cpu" }),
            Splatter::Gpu(g) => g.adapter().manifest(),
        }
    }

    /// Every camera of every scene (one GPU submission per chunk; rayon on the CPU).
    pub fn render(
        &self,
        scenes: &[(&Gaussians, &[SplatCamera])],
        settings: &SplatSettings,
    ) -> Result<Vec<Vec<SplatImage>>> {
        match self {
            Splatter::Cpu => Ok(scenes.iter().map(|(g, cams)| render_views(g, cams, settings)).collect()),
            Splatter::Gpu(gpu) => gpu.render(scenes, settings),
        }
    }

    pub fn render_views(
        &self,
        g: &Gaussians,
        cams: &[SplatCamera],
        settings: &SplatSettings,
    ) -> Result<Vec<SplatImage>> {
        Ok(self.render(&[(g, cams)], settings)?.pop().unwrap_or_default())
    }
}
