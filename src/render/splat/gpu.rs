//! The splatting renderer on wgpu compute shaders (`shaders/*.wgsl`), kernel by kernel
//! the stages of the CPU renderer in [`super`]: project → scan of tile counts →
//! bin_tiles → sort (depth, then stably by tile) → tile_ranges → rasterize.
//!
//! A batch is any number of (Gaussians, cameras) scenes. It is cut into chunks whose
//! buffers each fit one storage binding (`max_storage_buffer_binding_size`, or a smaller
//! limit for tests), and each chunk into sub-batches whose (tile, Gaussian) pairs fit one
//! binding. Buffers are kept and grown across chunks; a chunk's image readback is mapped
//! while the next chunk is uploaded and projected.

use std::collections::HashMap;
use std::sync::{mpsc, Mutex};

use anyhow::{anyhow, bail, Context, Result};
use bytemuck::{Pod, Zeroable};

pub use crate::gpu::AdapterDescription;

use super::{Gaussians, SplatCamera, SplatImage, SplatSettings};

const WORKGROUP: u32 = 256;
/// Keys per radix sort block (sort.wgsl's SORT_BLOCK).
const SORT_BLOCK: u32 = 2048;
/// Up to this many channels accumulate in registers (rasterize.wgsl).
const PRIVATE_CHANNELS_MAX: usize = 64;
const PROJECTED_BYTES: u64 = 48;

const COMMON: &str = include_str!("../../../shaders/splat_common.wgsl");
const PROJECT: &str = include_str!("../../../shaders/project.wgsl");
const BIN_TILES: &str = include_str!("../../../shaders/bin_tiles.wgsl");
const SCAN: &str = include_str!("../../../shaders/scan.wgsl");
const SORT: &str = include_str!("../../../shaders/sort.wgsl");
const TILE_RANGES: &str = include_str!("../../../shaders/tile_ranges.wgsl");
const RASTERIZE: &str = include_str!("../../../shaders/rasterize.wgsl");

#[derive(Debug, Clone, Default)]
pub struct GpuOptions {
    /// Caps every storage binding (and so every buffer) at this many bytes, below the
    /// adapter's own limit; tests use it to force splitting.
    pub max_binding_bytes: Option<u64>,
    /// GPU memory one chunk of a batch may take in all (default [`DEFAULT_CHUNK_BUDGET`]).
    pub chunk_budget_bytes: Option<u64>,
}

/// Default GPU memory of one chunk: 3 GiB holds 16 panoramas of 100k Gaussians at 224²
/// with 3 channels, and fits any card the pipeline targets.
pub const DEFAULT_CHUNK_BUDGET: u64 = 3 << 30;

#[derive(Copy, Clone, Pod, Zeroable, Default)]
#[repr(C)]
struct ViewEntry {
    rot: [[f32; 4]; 3],
    intr: [f32; 4],
    size: [u32; 4],
    gauss: [u32; 4],
    out: [u32; 4],
}

#[derive(Copy, Clone, Pod, Zeroable, Default)]
#[repr(C)]
struct Params {
    n: u32,
    view_begin: u32,
    view_end: u32,
    pair_base: u32,
    tile_base: u32,
    shift: u32,
    blocks: u32,
    channels: u32,
    alpha_max: f32,
    eps2d: f32,
    near_plane: f32,
    far_plane: f32,
    groups_x: u32,
    _pad: [u32; 3],
}

struct Kernels {
    project: wgpu::ComputePipeline,
    bin_tiles: wgpu::ComputePipeline,
    scan_blocks: wgpu::ComputePipeline,
    scan_add: wgpu::ComputePipeline,
    sort_histogram: wgpu::ComputePipeline,
    sort_scatter: wgpu::ComputePipeline,
    sort_gather: wgpu::ComputePipeline,
    tile_ranges: wgpu::ComputePipeline,
}

/// Storage buffers that live across batches, grown on demand.
#[derive(Default)]
struct Pool {
    buffers: HashMap<&'static str, wgpu::Buffer>,
}

impl Pool {
    fn get(
        &mut self,
        device: &wgpu::Device,
        name: &'static str,
        bytes: u64,
        usage: wgpu::BufferUsages,
    ) -> wgpu::Buffer {
        // Never bind zero-sized buffers; round up so small growth does not reallocate
        // (the binding limit is a multiple of 256, so rounding never crosses it). A failed
        // batch clears the pool, so no buffer left mapped by it comes back.
        let bytes = bytes.max(16).next_multiple_of(256);
        if let Some(b) = self.buffers.get(name) {
            if b.size() >= bytes && b.usage() == usage {
                return b.clone();
            }
        }
        let b = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(name),
            size: bytes,
            usage,
            mapped_at_creation: false,
        });
        self.buffers.insert(name, b.clone());
        b
    }
}

const STORAGE: wgpu::BufferUsages =
    wgpu::BufferUsages::STORAGE.union(wgpu::BufferUsages::COPY_DST).union(wgpu::BufferUsages::COPY_SRC);
const READBACK: wgpu::BufferUsages = wgpu::BufferUsages::MAP_READ.union(wgpu::BufferUsages::COPY_DST);

/// A wgpu device with the splatting kernels built.
pub struct GpuSplatter {
    device: wgpu::Device,
    queue: wgpu::Queue,
    adapter: AdapterDescription,
    max_binding: u64,
    /// GPU memory of one chunk, all buffers together.
    budget: u64,
    max_groups: u32,
    kernels: Kernels,
    rasterizers: Mutex<HashMap<usize, wgpu::ComputePipeline>>,
    pool: Mutex<Pool>,
    /// Sub-batches (rasterized pieces) of the last render call.
    last_pieces: std::sync::atomic::AtomicUsize,
}

impl GpuSplatter {
    /// Opens the adapter that `WGPU_ADAPTER_NAME` names (a substring of its name), or
    /// else the first of discrete, integrated, virtual, other, CPU adapters; backends follow `WGPU_BACKEND`. With
    /// `allow_software = false`, a CPU adapter (lavapipe, SwiftShader) is refused unless
    /// `WGPU_ADAPTER_NAME` asked for it.
    pub fn open(options: &GpuOptions, allow_software: bool) -> Result<GpuSplatter> {
        let crate::gpu::OpenedDevice { device, queue, adapter, limits } =
            crate::gpu::open_device("unitedvln splat", allow_software)?;
        let mut max_binding = limits.max_storage_buffer_binding_size.min(limits.max_buffer_size);
        if let Some(cap) = options.max_binding_bytes {
            max_binding = max_binding.min(cap);
        }
        // Buffer sizes are rounded up to 256 bytes (see Pool::get).
        max_binding &= !255;
        let budget = options.chunk_budget_bytes.unwrap_or(DEFAULT_CHUNK_BUDGET);
        let kernels = Kernels {
            project: build(&device, PROJECT, "project")?,
            bin_tiles: build(&device, BIN_TILES, "bin_tiles")?,
            scan_blocks: build(&device, SCAN, "scan_blocks")?,
            scan_add: build(&device, SCAN, "scan_add")?,
            sort_histogram: build(&device, SORT, "sort_histogram")?,
            sort_scatter: build(&device, SORT, "sort_scatter")?,
            sort_gather: build(&device, SORT, "sort_gather")?,
            tile_ranges: build(&device, TILE_RANGES, "tile_ranges")?,
        };
        Ok(GpuSplatter {
            device,
            queue,
            adapter,
            max_binding,
            budget,
            max_groups: limits.max_compute_workgroups_per_dimension,
            kernels,
            rasterizers: Mutex::new(HashMap::new()),
            pool: Mutex::new(Pool::default()),
            last_pieces: Default::default(),
        })
    }

    pub fn adapter(&self) -> &AdapterDescription {
        &self.adapter
    }

    /// How many sub-batches the last [`GpuSplatter::render`] was cut into.
    pub fn last_batch_pieces(&self) -> usize {
        self.last_pieces.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The radix sort kernels alone: a stable sort of (key, value) pairs on the low
    /// `bits` bits of the keys (for tests against a CPU sort).
    pub fn sort_pairs(&self, keys: &[u32], values: &[u32], bits: u32) -> Result<(Vec<u32>, Vec<u32>)> {
        if keys.len() != values.len() {
            bail!("sort_pairs: {} keys, {} values", keys.len(), values.len());
        }
        let n = keys.len() as u32;
        let mut pool = self.pool.lock().expect("buffer pool");
        let dev = &self.device;
        let ka = upload(dev, &self.queue, &mut pool, "depth_keys", bytemuck::cast_slice(keys));
        let va = upload(dev, &self.queue, &mut pool, "pair_index", bytemuck::cast_slice(values));
        let kb = pool.get(dev, "keys_tmp", n as u64 * 4, STORAGE);
        let vb = pool.get(dev, "values_tmp", n as u64 * 4, STORAGE);
        let mut enc = dev.create_command_encoder(&Default::default());
        let (k, v) = self.encode_sort(&mut enc, &mut pool, n, bits, (&ka, &va), (&kb, &vb))?;
        let (k, v) = (k.clone(), v.clone());
        let bytes = n as u64 * 4;
        let mut all = self.submit_and_read(enc, &[(&k, 0, bytes), (&v, 0, bytes)])?;
        let values = all.split_off(n as usize);
        Ok((all, values))
    }

    /// The scan kernels alone: the exclusive prefix sum of `data` (for tests).
    pub fn exclusive_scan(&self, data: &[u32]) -> Result<Vec<u32>> {
        let n = data.len() as u32;
        let mut pool = self.pool.lock().expect("buffer pool");
        let dev = &self.device;
        let b = upload(dev, &self.queue, &mut pool, "pair_offsets", bytemuck::cast_slice(data));
        let mut enc = dev.create_command_encoder(&Default::default());
        self.encode_scan(&mut enc, &b, n)?;
        self.submit_and_read(enc, &[(&b, 0, n as u64 * 4)])
    }

    /// Copies each (buffer, offset, bytes) piece into one readback buffer, submits `enc`,
    /// waits for the queue and returns the pieces' u32s back to back. (A previous chunk's
    /// pending image readback is mapped by the same wait.)
    fn submit_and_read(&self, enc: wgpu::CommandEncoder, pieces: &[(&wgpu::Buffer, u64, u64)]) -> Result<Vec<u32>> {
        crate::gpu::submit_and_read(&self.device, &self.queue, enc, pieces)
    }

    /// The largest storage binding this splatter uses, in bytes.
    pub fn max_binding_bytes(&self) -> u64 {
        self.max_binding
    }

    fn rasterizer(&self, channels: usize) -> Result<wgpu::ComputePipeline> {
        let mut map = self.rasterizers.lock().expect("rasterizer cache");
        if let Some(p) = map.get(&channels) {
            return Ok(p.clone());
        }
        let private = channels <= PRIVATE_CHANNELS_MAX;
        let src = RASTERIZE
            .replace("__CHANNELS__", &channels.to_string())
            .replace("__ACCUMULATE_PRIVATE__", if private { "true" } else { "false" })
            .replace("__PRIVATE_CHANNELS__", &(if private { channels } else { 1 }).to_string());
        let p = build(&self.device, &src, "rasterize")?;
        map.insert(channels, p.clone());
        Ok(p)
    }

    /// Renders every camera of every scene; images come back in the same nesting.
    ///
    /// wgpu errors of the batch (validation, out of memory) are caught by error scopes
    /// and returned, so a failed submission never passes for an image.
    pub fn render(
        &self,
        scenes: &[(&Gaussians, &[SplatCamera])],
        settings: &SplatSettings,
    ) -> Result<Vec<Vec<SplatImage>>> {
        let what = format!("GPU splat on {}", self.adapter.name);
        let out = crate::gpu::catching_errors(&self.device, &what, || self.render_batch(scenes, settings));
        if out.is_err() {
            // A failed batch may leave buffers mapped or invalid: start the next afresh.
            self.pool.lock().expect("buffer pool").buffers.clear();
        }
        out
    }

    fn render_batch(
        &self,
        scenes: &[(&Gaussians, &[SplatCamera])],
        settings: &SplatSettings,
    ) -> Result<Vec<Vec<SplatImage>>> {
        let mut out: Vec<Vec<SplatImage>> = scenes.iter().map(|(_, c)| Vec::with_capacity(c.len())).collect();
        let Some(channels) = scenes.first().map(|(g, _)| g.channels) else {
            return Ok(out);
        };
        for (k, (g, _)) in scenes.iter().enumerate() {
            if g.channels != channels {
                bail!("GPU batch: scene {k} has {} channels, the batch has {channels}", g.channels);
            }
            check_gaussians(g).with_context(|| format!("GPU batch: scene {k}"))?;
        }
        let chunks = plan_chunks(scenes, channels, self.max_binding, self.budget)?;
        let mut pool = self.pool.lock().expect("buffer pool");
        let mut pending: Option<Readback> = None;
        let mut pieces = 0;
        for (c, chunk) in chunks.iter().enumerate() {
            let (readback, p) = self.run_chunk(&mut pool, scenes, chunk, channels, settings, c % 2)?;
            pieces += p;
            if let Some(p) = pending.take() {
                p.finish(&mut out)?;
            }
            pending = Some(readback);
        }
        if let Some(p) = pending.take() {
            self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| anyhow!("GPU wait: {e}"))?;
            p.finish(&mut out)?;
        }
        self.last_pieces.store(pieces, std::sync::atomic::Ordering::Relaxed);
        Ok(out)
    }

    /// Uploads, projects and bins one chunk, then rasterizes its sub-batches and starts
    /// the readback of its images, which is mapped while the next chunk is uploaded and
    /// projected. Returns the readback and the number of sub-batches.
    #[allow(clippy::too_many_arguments)]
    fn run_chunk(
        &self,
        pool: &mut Pool,
        scenes: &[(&Gaussians, &[SplatCamera])],
        chunk: &Chunk,
        channels: usize,
        settings: &SplatSettings,
        parity: usize,
    ) -> Result<(Readback, usize)> {
        let dev = &self.device;
        // Gaussians of the chunk's scenes, back to back.
        let mut means = Vec::new();
        let mut quats = Vec::new();
        let mut scales = Vec::new();
        let mut features: Vec<f32> = Vec::new();
        let mut scene_base = HashMap::new();
        for &s in &chunk.scenes {
            let g = scenes[s].0;
            scene_base.insert(s, means.len() as u32);
            for i in 0..g.len() {
                let m = g.means[i];
                means.push([m[0], m[1], m[2], g.opacities[i]]);
                quats.push(g.quats[i]);
                let sc = g.scales[i];
                scales.push([sc[0], sc[1], sc[2], 0.0]);
            }
            features.extend_from_slice(&g.features);
        }
        let mut views = Vec::with_capacity(chunk.views.len());
        let (mut proj_base, mut tile_base, mut pixel_base) = (0u32, 0u32, 0u32);
        let mut tiles_of_view = Vec::new();
        for &(s, v) in &chunk.views {
            let cam = &scenes[s].1[v];
            let n = scenes[s].0.len() as u32;
            let (tw, th) = cam.tiles();
            let r = cam.rotation;
            let t = cam.translation;
            views.push(ViewEntry {
                rot: [0, 1, 2].map(|i| [r[i][0], r[i][1], r[i][2], t[i]]),
                intr: [cam.fx, cam.fy, cam.cx, cam.cy],
                size: [cam.width, cam.height, tw, th],
                gauss: [scene_base[&s], n, proj_base, tile_base],
                out: [pixel_base, 0, 0, 0],
            });
            tiles_of_view.push(tw * th);
            proj_base += n;
            tile_base += tw * th;
            pixel_base += cam.width * cam.height;
        }
        let slots = proj_base;
        let pixels = pixel_base as u64;
        let max_n = chunk.views.iter().map(|&(s, _)| scenes[s].0.len() as u32).max().unwrap_or(0);

        let means_b = upload(dev, &self.queue, pool, "means_opacity", bytemuck::cast_slice(&means));
        let quats_b = upload(dev, &self.queue, pool, "quats", bytemuck::cast_slice(&quats));
        let scales_b = upload(dev, &self.queue, pool, "scales", bytemuck::cast_slice(&scales));
        let features_b = upload(dev, &self.queue, pool, "features", bytemuck::cast_slice(&features));
        let views_b = upload(dev, &self.queue, pool, "views", bytemuck::cast_slice(&views));
        let bg: Vec<f32> = (0..channels).map(|k| settings.background.get(k).copied().unwrap_or(0.0)).collect();
        let bg_b = upload(dev, &self.queue, pool, "background", bytemuck::cast_slice(&bg));
        let projected_b = pool.get(dev, "projected", slots as u64 * PROJECTED_BYTES, STORAGE);
        // One extra zero so the exclusive scan's last entry is the chunk's pair count.
        let offsets_b = pool.get(dev, "pair_offsets", (slots as u64 + 1) * 4, STORAGE);
        let colour_b = pool.get(dev, "colour", pixels * channels as u64 * 4, STORAGE);
        let alpha_b = pool.get(dev, "alpha", pixels * 4, STORAGE);
        let depth_b = pool.get(dev, "depth", pixels * 4, STORAGE);

        let base = Params {
            alpha_max: settings.alpha_max,
            eps2d: settings.eps2d,
            near_plane: settings.near_plane,
            far_plane: settings.far_plane,
            channels: channels as u32,
            ..Params::default()
        };
        let n_views = views.len() as u32;

        // 1. project + scan of the tile counts; read back each view's first pair.
        let mut enc = dev.create_command_encoder(&Default::default());
        enc.clear_buffer(&offsets_b, 0, None);
        {
            let p = Params { view_begin: 0, view_end: n_views, ..base };
            self.dispatch(
                &mut enc,
                &self.kernels.project,
                &p,
                &[&views_b, &means_b, &quats_b, &scales_b, &projected_b, &offsets_b],
                max_n.div_ceil(WORKGROUP),
                n_views,
            )?;
        }
        self.encode_scan(&mut enc, &offsets_b, slots + 1)?;
        // Each view's first pair, and the chunk's pair count.
        let bounds: Vec<(&wgpu::Buffer, u64, u64)> =
            views.iter().map(|v| v.gauss[2]).chain([slots]).map(|slot| (&offsets_b, slot as u64 * 4, 4)).collect();
        let view_pairs = self.submit_and_read(enc, &bounds)?;

        // 2. Sub-batches of views whose pairs fit one binding.
        if view_pairs.windows(2).any(|w| w[1] < w[0]) {
            bail!("GPU splat: a chunk has more than 2^32 tile intersections");
        }
        // Six u32 buffers per pair (keys, values, ping-pong, tile keys, slots).
        let max_pairs = (self.max_binding / 4).min(self.budget / 24).min(u32::MAX as u64) as u32;
        let max_tiles = (self.max_binding / 8) as u32;
        let mut enc = dev.create_command_encoder(&Default::default());
        enc.clear_buffer(&colour_b, 0, None);
        let rasterize = self.rasterizer(channels)?;
        let mut vb = 0usize;
        let mut pieces = 0usize;
        while vb < views.len() {
            pieces += 1;
            let mut ve = vb + 1;
            if view_pairs[ve] - view_pairs[vb] > max_pairs {
                bail!(
                    "GPU splat: one view has {} tile intersections, more than one storage binding holds ({max_pairs})",
                    view_pairs[ve] - view_pairs[vb]
                );
            }
            let mut tiles_in = tiles_of_view[vb];
            while ve < views.len()
                && view_pairs[ve + 1] - view_pairs[vb] <= max_pairs
                && tiles_in + tiles_of_view[ve] <= max_tiles
            {
                tiles_in += tiles_of_view[ve];
                ve += 1;
            }
            let pairs = view_pairs[ve] - view_pairs[vb];
            let tiles: u32 = tiles_of_view[vb..ve].iter().sum();
            let sub = Params {
                view_begin: vb as u32,
                view_end: ve as u32,
                pair_base: view_pairs[vb],
                tile_base: views[vb].gauss[3],
                ..base
            };
            let sub_max_n = views[vb..ve].iter().map(|v| v.gauss[1]).max().unwrap_or(0);
            let pair_bytes = pairs as u64 * 4;
            let depth_keys = pool.get(dev, "depth_keys", pair_bytes, STORAGE);
            let pair_index = pool.get(dev, "pair_index", pair_bytes, STORAGE);
            let tile_keys = pool.get(dev, "tile_keys", pair_bytes, STORAGE);
            let pair_slots = pool.get(dev, "pair_slots", pair_bytes, STORAGE);
            let keys_tmp = pool.get(dev, "keys_tmp", pair_bytes, STORAGE);
            let values_tmp = pool.get(dev, "values_tmp", pair_bytes, STORAGE);
            let ranges_b = pool.get(dev, "ranges", tiles as u64 * 8, STORAGE);
            enc.clear_buffer(&ranges_b, 0, None);
            // With no pairs, every range stays empty and rasterize writes the background.
            let mut sorted_slots = pair_slots.clone();
            if pairs > 0 {
                self.dispatch(
                    &mut enc,
                    &self.kernels.bin_tiles,
                    &sub,
                    &[&views_b, &projected_b, &offsets_b, &depth_keys, &pair_index, &tile_keys, &pair_slots],
                    sub_max_n.div_ceil(WORKGROUP),
                    (ve - vb) as u32,
                )?;
                // Depth bits (positive floats order like their bits), stable; then gather
                // each pair's tile and slot in depth order; then a stable sort by tile.
                let (k, v) =
                    self.encode_sort(&mut enc, pool, pairs, 32, (&depth_keys, &pair_index), (&keys_tmp, &values_tmp))?;
                let (gk, gv) = if k == &depth_keys { (&keys_tmp, &values_tmp) } else { (&depth_keys, &pair_index) };
                self.dispatch_1d(
                    &mut enc,
                    &self.kernels.sort_gather,
                    &Params { n: pairs, ..base },
                    &[(2, v), (4, gk), (5, gv), (6, &tile_keys), (7, &pair_slots)],
                    pairs.div_ceil(WORKGROUP),
                )?;
                let tile_bits = 32 - (tiles.max(2) - 1).leading_zeros();
                let (gk2, gv2) = (k.clone(), v.clone());
                let (sk, sv) = self.encode_sort(&mut enc, pool, pairs, tile_bits, (gk, gv), (&gk2, &gv2))?;
                self.dispatch_1d(
                    &mut enc,
                    &self.kernels.tile_ranges,
                    &Params { n: pairs, ..base },
                    &[(1, sk), (2, &ranges_b)],
                    pairs.div_ceil(WORKGROUP),
                )?;
                sorted_slots = sv.clone();
            }
            self.dispatch_1d(
                &mut enc,
                &rasterize,
                &Params { n: tiles, ..sub },
                &[
                    (1, &views_b),
                    (2, &projected_b),
                    (3, &features_b),
                    (4, &sorted_slots),
                    (5, &ranges_b),
                    (6, &bg_b),
                    (7, &colour_b),
                    (8, &alpha_b),
                    (9, &depth_b),
                ],
                tiles,
            )?;
            vb = ve;
        }
        // 3. Images to a staging buffer (two, alternating, so the next chunk's outputs
        // never wait on this one being read).
        let colour_bytes = pixels * channels as u64 * 4;
        let staging =
            pool.get(dev, if parity == 0 { "staging_0" } else { "staging_1" }, colour_bytes + 2 * pixels * 4, READBACK);
        enc.copy_buffer_to_buffer(&colour_b, 0, &staging, 0, colour_bytes);
        enc.copy_buffer_to_buffer(&alpha_b, 0, &staging, colour_bytes, pixels * 4);
        enc.copy_buffer_to_buffer(&depth_b, 0, &staging, colour_bytes + pixels * 4, pixels * 4);
        self.queue.submit([enc.finish()]);
        let (tx, rx) = mpsc::channel();
        let used = colour_bytes + 2 * pixels * 4;
        staging.slice(..used).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        let cams: Vec<(usize, SplatCamera)> = chunk.views.iter().map(|&(s, v)| (s, scenes[s].1[v])).collect();
        Ok((Readback { staging, used, rx, cams, channels, unmapped: false }, pieces))
    }

    /// Exclusive prefix sum of `n` u32 in place.
    fn encode_scan(&self, enc: &mut wgpu::CommandEncoder, data: &wgpu::Buffer, n: u32) -> Result<()> {
        let blocks = n.div_ceil(WORKGROUP);
        let sums = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("scan block sums"),
            size: (blocks.max(1) as u64 * 4).next_multiple_of(16),
            usage: STORAGE,
            mapped_at_creation: false,
        });
        self.dispatch_1d(
            enc,
            &self.kernels.scan_blocks,
            &Params { n, ..Params::default() },
            &[(1, data), (2, &sums)],
            blocks,
        )?;
        if blocks > 1 {
            self.encode_scan(enc, &sums, blocks)?;
            self.dispatch_1d(
                enc,
                &self.kernels.scan_add,
                &Params { n, ..Params::default() },
                &[(1, data), (2, &sums)],
                blocks,
            )?;
        }
        Ok(())
    }

    /// Stable radix sort of `n` (key, value) pairs on the low `bits` bits of the keys,
    /// ping-ponging between `a` and `b`; returns the pair of buffers holding the result.
    fn encode_sort<'a>(
        &self,
        enc: &mut wgpu::CommandEncoder,
        pool: &mut Pool,
        n: u32,
        bits: u32,
        a: (&'a wgpu::Buffer, &'a wgpu::Buffer),
        b: (&'a wgpu::Buffer, &'a wgpu::Buffer),
    ) -> Result<(&'a wgpu::Buffer, &'a wgpu::Buffer)> {
        let blocks = n.div_ceil(SORT_BLOCK);
        let table = pool.get(&self.device, "sort_table", blocks as u64 * 256 * 4, STORAGE);
        let (mut src, mut dst) = (a, b);
        for pass in 0..bits.div_ceil(8) {
            let p = Params { n, shift: pass * 8, blocks, ..Params::default() };
            self.dispatch_1d(enc, &self.kernels.sort_histogram, &p, &[(1, src.0), (3, &table)], blocks)?;
            self.encode_scan(enc, &table, blocks * 256)?;
            self.dispatch_1d(
                enc,
                &self.kernels.sort_scatter,
                &p,
                &[(1, src.0), (2, src.1), (3, &table), (4, dst.0), (5, dst.1)],
                blocks,
            )?;
            std::mem::swap(&mut src, &mut dst);
        }
        Ok(src)
    }

    /// Dispatch with bindings 1.. in order and an (x, y) grid.
    fn dispatch(
        &self,
        enc: &mut wgpu::CommandEncoder,
        pipeline: &wgpu::ComputePipeline,
        params: &Params,
        buffers: &[&wgpu::Buffer],
        x: u32,
        y: u32,
    ) -> Result<()> {
        let numbered: Vec<(u32, &wgpu::Buffer)> = buffers.iter().enumerate().map(|(k, b)| (k as u32 + 1, *b)).collect();
        self.dispatch_grid(enc, pipeline, params, &numbered, x, y)
    }

    /// Dispatch of `groups` workgroups folded into 2D, with explicit binding numbers.
    fn dispatch_1d(
        &self,
        enc: &mut wgpu::CommandEncoder,
        pipeline: &wgpu::ComputePipeline,
        params: &Params,
        buffers: &[(u32, &wgpu::Buffer)],
        groups: u32,
    ) -> Result<()> {
        if groups == 0 {
            return Ok(());
        }
        let x = groups.min(self.max_groups);
        let params = Params { groups_x: x, ..*params };
        self.dispatch_grid(enc, pipeline, &params, buffers, x, groups.div_ceil(x))
    }

    /// One compute pass: the params uniform at binding 0, `buffers` at their numbers.
    fn dispatch_grid(
        &self,
        enc: &mut wgpu::CommandEncoder,
        pipeline: &wgpu::ComputePipeline,
        params: &Params,
        buffers: &[(u32, &wgpu::Buffer)],
        x: u32,
        y: u32,
    ) -> Result<()> {
        let params = bytemuck::bytes_of(params);
        crate::gpu::dispatch(&self.device, enc, pipeline, (params, buffers), [x, y, 1], ("GPU splat", self.max_groups))
    }
}

/// One WGSL entry point, with the shared definitions prepended.
fn build(device: &wgpu::Device, src: &str, entry: &str) -> Result<wgpu::ComputePipeline> {
    crate::gpu::build_kernel(device, &format!("{COMMON}\n{src}"), entry)
}

fn upload(dev: &wgpu::Device, queue: &wgpu::Queue, pool: &mut Pool, name: &'static str, bytes: &[u8]) -> wgpu::Buffer {
    let b = pool.get(dev, name, bytes.len() as u64, STORAGE);
    if !bytes.is_empty() {
        queue.write_buffer(&b, 0, bytes);
    }
    b
}

/// A chunk's images on their way back.
struct Readback {
    staging: wgpu::Buffer,
    used: u64,
    rx: mpsc::Receiver<Result<(), wgpu::BufferAsyncError>>,
    cams: Vec<(usize, SplatCamera)>,
    channels: usize,
    unmapped: bool,
}

impl Drop for Readback {
    fn drop(&mut self) {
        // finish() unmaps; on an error path the buffer is still mapped or pending.
        if !self.unmapped {
            self.staging.unmap();
        }
    }
}

impl Readback {
    fn finish(mut self, out: &mut [Vec<SplatImage>]) -> Result<()> {
        self.rx.recv().context("GPU readback lost")?.map_err(|e| anyhow!("GPU readback: {e}"))?;
        {
            let view = self.staging.get_mapped_range(..self.used).map_err(|e| anyhow!("GPU readback: {e}"))?;
            let data: &[f32] = bytemuck::cast_slice(&view);
            let pixels: usize = self.cams.iter().map(|(_, c)| (c.width * c.height) as usize).sum();
            let ch = self.channels;
            let (colour, rest) = data.split_at(pixels * ch);
            let (alpha, depth) = rest.split_at(pixels);
            let mut base = 0usize;
            for (s, cam) in &self.cams {
                let n = (cam.width * cam.height) as usize;
                out[*s].push(SplatImage {
                    width: cam.width,
                    height: cam.height,
                    channels: ch,
                    colour: colour[base * ch..(base + n) * ch].to_vec(),
                    alpha: alpha[base..base + n].to_vec(),
                    depth: depth[base..base + n].to_vec(),
                });
                base += n;
            }
        }
        self.staging.unmap();
        self.unmapped = true;
        Ok(())
    }
}

fn check_gaussians(g: &Gaussians) -> Result<()> {
    let n = g.len();
    if g.quats.len() != n || g.scales.len() != n || g.opacities.len() != n || g.features.len() != n * g.channels {
        bail!("Gaussian arrays disagree in length ({n} means)");
    }
    if g.channels == 0 {
        bail!("Gaussians have no feature channels");
    }
    Ok(())
}

/// Views of a chunk (scene, camera index) and the scenes whose Gaussians it uploads.
#[derive(Debug, Clone, PartialEq)]
struct Chunk {
    scenes: Vec<usize>,
    views: Vec<(usize, usize)>,
}

/// Greedy cut of the batch into chunks whose every buffer fits `max_binding` bytes.
fn plan_chunks(
    scenes: &[(&Gaussians, &[SplatCamera])],
    channels: usize,
    max_binding: u64,
    budget: u64,
) -> Result<Vec<Chunk>> {
    #[derive(Default, Clone, Copy)]
    struct Use {
        gauss: u64,
        features: u64,
        slots: u64,
        pixels: u64,
    }
    let fits = |u: &Use| {
        u.gauss * 16 <= max_binding
            && u.features * 4 <= max_binding
            && u.slots * PROJECTED_BYTES <= max_binding
            && (u.slots + 1) * 4 <= max_binding
            && u.pixels * channels as u64 * 4 <= max_binding
            // The staging buffer holds colour, alpha and depth.
            && u.pixels * (channels as u64 + 2) * 4 <= max_binding
            // Everything but the pair buffers (bounded per sub-batch): Gaussians,
            // projections, offsets, outputs and two staging buffers.
            && u.gauss * 48 + u.features * 4 + u.slots * (PROJECTED_BYTES + 4) + u.pixels * (channels as u64 + 2) * 12
                <= budget
    };
    let mut chunks = Vec::new();
    let mut cur = Chunk { scenes: vec![], views: vec![] };
    let mut used = Use::default();
    for (s, (g, cams)) in scenes.iter().enumerate() {
        let n = g.len() as u64;
        for (v, cam) in cams.iter().enumerate() {
            let px = cam.width as u64 * cam.height as u64;
            let new_scene = cur.scenes.last() != Some(&s);
            let mut next = used;
            if new_scene {
                next.gauss += n;
                next.features += n * channels as u64;
            }
            next.slots += n;
            next.pixels += px;
            if !fits(&next) && !cur.views.is_empty() {
                chunks.push(std::mem::replace(&mut cur, Chunk { scenes: vec![], views: vec![] }));
                next = Use { gauss: n, features: n * channels as u64, slots: n, pixels: px };
            }
            if !fits(&next) {
                bail!(
                    "GPU splat: scene {s} view {v} ({n} Gaussians × {channels} channels, {}×{} pixels) does not fit \
                     a storage binding of {max_binding} bytes within a chunk budget of {budget} bytes",
                    cam.width,
                    cam.height
                );
            }
            if cur.scenes.last() != Some(&s) {
                cur.scenes.push(s);
            }
            cur.views.push((s, v));
            used = next;
        }
    }
    if !cur.views.is_empty() {
        chunks.push(cur);
    }
    Ok(chunks)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> SplatCamera {
        SplatCamera {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
            fx: 10.0,
            fy: 10.0,
            cx: 8.0,
            cy: 8.0,
            width: 16,
            height: 16,
        }
    }

    #[test]
    fn chunks_respect_the_binding_limit_and_keep_order() {
        let g = Gaussians {
            means: vec![[0.0; 3]; 100],
            quats: vec![[1.0, 0.0, 0.0, 0.0]; 100],
            scales: vec![[0.1; 3]; 100],
            opacities: vec![0.5; 100],
            features: vec![0.0; 300],
            channels: 3,
        };
        let cams = vec![cam(); 5];
        let scenes = vec![(&g, &cams[..]), (&g, &cams[..2])];
        // 100 slots × 48 B = 4,800 B and 256 pixels × 5 × 4 B = 5,120 B of staging per view:
        // two views per chunk at 11 kB.
        let chunks = plan_chunks(&scenes, 3, 11_000, u64::MAX).unwrap();
        let flat: Vec<(usize, usize)> = chunks.iter().flat_map(|c| c.views.clone()).collect();
        assert_eq!(flat, vec![(0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (1, 0), (1, 1)]);
        assert!(chunks.iter().all(|c| c.views.len() <= 2));
        assert_eq!(chunks.len(), 4);
        assert!(plan_chunks(&scenes, 3, 1_000, u64::MAX).unwrap_err().to_string().contains("does not fit"));
        // The total budget cuts too: one view takes 4,800 B of projections, 1,600 of
        // Gaussians, 1,200 of features, 400 of offsets and 15,360 of outputs + staging.
        let one_per_chunk = plan_chunks(&scenes, 3, 1 << 20, 30_000).unwrap();
        assert_eq!(one_per_chunk.len(), 7);
    }
}
