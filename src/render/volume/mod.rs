//! NeRF-style volume rendering of the feature cloud M (paper Eq. 8–11, supp. A.3): the
//! NeRF branch's feature map F_f of a future view and its embedding f_n (Eq. 13).
//!
//! Per view, a coarse grid of rays (default 14×14, pixel-centre directions) is sampled at
//! 256 planar depths on [0, 10] m. [`sampling`] decides which samples are rendered and
//! what each aggregates (search, then query: the discrete part, on the CPU); [`network`]
//! runs φ1, φ2, φ3, compositing and φf on candle over all rendered samples of all rays of
//! all views at once. HNR's published variant (K = 4, 8 samples per ray picked by a
//! density proxy and its peaks) is [`Sampling::Hnr`]; [`Sampling::Dense`] renders every
//! sample (the baseline the search is measured against).

pub mod network;
pub mod rays;
pub mod sampling;
pub mod sparse;

use anyhow::{bail, Result};
use candle_core::DType;
use serde::{Deserialize, Serialize};

pub use network::{RenderPath, RenderedRays, VolumeNet, VolumeNetConfig};
pub use rays::RayGrid;
pub use sampling::{CloudIndex, Samples};

use crate::dataset::feature_cloud::FeatureCloud;
use crate::encoder::Weights;
use crate::geometry::{Intrinsics, Pose};

/// Which samples of a ray are rendered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sampling {
    /// UnitedVLN: every sample with a point of M within R̂, with its K nearest within R.
    SearchThenQuery,
    /// Every sample, K nearest within R at each (no search).
    Dense,
    /// HNR's code: search and query every sample, then render `hnr_samples_per_ray`
    /// picked by the density proxy 1/Σ dist and its peaks.
    Hnr,
}

/// `[fuse.volume]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VolumeSettings {
    /// Rays per view: a `rays × rays` grid (HNR: 8).
    pub rays: u32,
    /// Uniform samples per ray, at planar depths from `near` to `far` inclusive.
    pub samples: usize,
    pub near: f64,
    pub far: f64,
    /// R̂: a sample with no point of M this close (metres) is skipped.
    pub search_radius: f64,
    /// R: neighbours are at most this far (metres).
    pub query_radius: f64,
    /// K: neighbours per sample (HNR's code: 4).
    pub neighbours: usize,
    pub sampling: Sampling,
    /// Samples rendered per ray by [`Sampling::Hnr`].
    pub hnr_samples_per_ray: usize,
    /// A safetensors file with the names of [`VolumeNetConfig::tensor_shapes`], or
    /// `random:SEED` (smoke runs only: meaningless features).
    pub weights: String,
    pub network: VolumeNetConfig,
}

impl Default for VolumeSettings {
    fn default() -> Self {
        VolumeSettings {
            rays: 14,
            samples: 256,
            near: 0.0,
            far: 10.0,
            search_radius: 1.0,
            query_radius: 1.0,
            neighbours: 16,
            sampling: Sampling::SearchThenQuery,
            hnr_samples_per_ray: 8,
            weights: "random:0".into(),
            network: VolumeNetConfig::default(),
        }
    }
}

impl VolumeSettings {
    /// HNR's published configuration: 8×8 rays, K = 4, 8 samples per ray.
    pub fn hnr() -> Self {
        VolumeSettings { rays: 8, neighbours: 4, sampling: Sampling::Hnr, ..Self::default() }
    }

    pub fn check(&self) -> Result<()> {
        if self.rays == 0 || self.samples == 0 || self.neighbours == 0 {
            bail!("fuse.volume: rays, samples and neighbours must be at least 1");
        }
        if !(self.near.is_finite() && self.far.is_finite() && self.near >= 0.0 && self.far > self.near) {
            bail!("fuse.volume: need 0 <= near < far (got near {} and far {})", self.near, self.far);
        }
        for (name, r) in [("search_radius", self.search_radius), ("query_radius", self.query_radius)] {
            if !(r.is_finite() && r > 0.0) {
                bail!("fuse.volume.{name} must be a positive number of metres (got {r})");
            }
        }
        if self.sampling == Sampling::Hnr && self.hnr_samples_per_ray == 0 {
            bail!("fuse.volume.hnr_samples_per_ray must be at least 1");
        }
        self.network.check()
    }
}

/// One render of a set of views.
pub struct VolumeRender {
    pub rays: RayGrid,
    pub samples: Samples,
    /// (rays × C) feature map, (rays × 1) opacity, (rays × slots) weights.
    pub rendered: RenderedRays,
    /// (views × embedding): f_n of each view.
    pub embeddings: candle_core::Tensor,
}

/// The NeRF branch with its weights.
pub struct VolumeRenderer {
    pub settings: VolumeSettings,
    pub net: VolumeNet,
}

impl VolumeRenderer {
    /// Loads the weights the settings name (f32).
    pub fn new(settings: &VolumeSettings) -> Result<VolumeRenderer> {
        settings.check()?;
        let net = match Weights::parse(&settings.weights)? {
            Weights::Random(seed) => VolumeNet::random(&settings.network, settings.rays, seed, DType::F32)?,
            Weights::File(p) => VolumeNet::load(&p, &settings.network, settings.rays, DType::F32)?,
        };
        Ok(VolumeRenderer { settings: settings.clone(), net })
    }

    pub fn with_net(settings: &VolumeSettings, net: VolumeNet) -> Result<VolumeRenderer> {
        settings.check()?;
        if net.side != settings.rays {
            bail!("the network was built for {0}x{0} rays, fuse.volume.rays is {1}", net.side, settings.rays);
        }
        Ok(VolumeRenderer { settings: settings.clone(), net })
    }

    /// Renders the views `cameras` (camera-to-world poses and intrinsics) of `cloud`.
    pub fn render(&self, cloud: &FeatureCloud, cameras: &[(Pose, Intrinsics)]) -> Result<VolumeRender> {
        self.render_indexed(&CloudIndex::new(cloud), cameras)
    }

    /// [`VolumeRenderer::render`] with the cloud's KD-tree already built (a caller rendering
    /// many panoramas of one cloud builds it once).
    pub fn render_indexed(&self, index: &CloudIndex, cameras: &[(Pose, Intrinsics)]) -> Result<VolumeRender> {
        let rays = RayGrid::new(cameras, self.settings.rays);
        let samples = sampling::sample_rays(index, &rays, &self.settings);
        let rendered = self.net.render_rays(index.cloud, &samples, &rays)?;
        let embeddings = self.net.embed_views(&rendered.features)?;
        Ok(VolumeRender { rays, samples, rendered, embeddings })
    }
}
