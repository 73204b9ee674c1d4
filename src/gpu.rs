//! The wgpu device every GPU path opens (the splatter, the CLIP tower): which adapter is
//! chosen, what `--device` means, and how a WGSL kernel is built. One place, so that both
//! paths pick the same adapter for the same environment and say the same things.

use std::borrow::Cow;

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};

/// `--device` / `render.device` / `encoder.device`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum DeviceChoice {
    /// A hardware GPU adapter when there is one, the CPU otherwise (software Vulkan such as
    /// lavapipe is slower than the CPU path and is not chosen).
    #[default]
    Auto,
    /// The CPU path (rayon); never opens a GPU.
    Cpu,
    /// Any wgpu adapter, software ones included; an error when there is none.
    Gpu,
}

/// What the adapter is, for logs and manifests.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AdapterDescription {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
}

impl AdapterDescription {
    fn of(info: &wgpu::AdapterInfo) -> Self {
        AdapterDescription {
            name: info.name.clone(),
            backend: info.backend.to_string(),
            device_type: match info.device_type {
                wgpu::DeviceType::DiscreteGpu => "discrete GPU",
                wgpu::DeviceType::IntegratedGpu => "integrated GPU",
                wgpu::DeviceType::VirtualGpu => "virtual GPU",
                wgpu::DeviceType::Cpu => "CPU (software)",
                wgpu::DeviceType::Other => "other",
            }
            .to_string(),
            driver: info.driver.clone(),
            driver_info: info.driver_info.clone(),
        }
    }

    /// The manifest's record of a part computed on this adapter.
    pub fn manifest(&self) -> serde_json::Value {
        serde_json::json!({
            "device": "gpu",
            "adapter": self.name,
            "backend": self.backend,
            "device_type": self.device_type,
            "driver": self.driver,
            "driver_info": self.driver_info,
        })
    }
}

/// An opened wgpu device with the adapter's limits.
pub struct OpenedDevice {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter: AdapterDescription,
    pub limits: wgpu::Limits,
}

/// Turns off Mesa's Vulkan device-select layer on a machine with no desktop session
/// (`XDG_RUNTIME_DIR` unset: a cluster node, a container, CI), unless the user steers it
/// (`NODEVICE_SELECT`, `MESA_VK_DEVICE_SELECT`, `DRI_PRIME`). There the layer looks for a
/// Wayland display to find the GPU driving it, finds none, and libwayland prints
/// "error: XDG_RUNTIME_DIR is invalid or not set in the environment." twice each time an
/// adapter is looked for: alarming, and the layer does little there (with no display it can
/// only move the boot VGA device first, which matters between two GPUs of the same kind;
/// [`open_device`] ranks adapters by kind itself, and `WGPU_ADAPTER_NAME` picks one). The
/// binary calls this first thing, before any thread starts (changing the environment is
/// only safe then).
pub fn quiet_headless_vulkan() {
    let steered = ["XDG_RUNTIME_DIR", "NODEVICE_SELECT", "MESA_VK_DEVICE_SELECT", "DRI_PRIME"]
        .iter()
        .any(|k| std::env::var_os(k).is_some());
    if !steered {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}

/// Logs `message` (at info) the first time this process is given it: each stage and shard
/// of a run asks for a device, and where it computes is worth saying once, not every time.
pub fn say_once(message: String) {
    static SAID: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    let mut said = SAID.lock().unwrap_or_else(|e| e.into_inner());
    if !said.contains(&message) {
        tracing::info!("{message}");
        said.push(message);
    }
}

/// Why no adapter is to be opened, for a software choice and process environment already
/// looked at: the answer does not change while the environment does not, and each look
/// creates a Vulkan instance (tens of milliseconds), once per stage and shard of a run.
struct Refusal {
    allow_software: bool,
    env: Vec<(std::ffi::OsString, std::ffi::OsString)>,
    why: String,
}

/// Opens the adapter that `WGPU_ADAPTER_NAME` names (a substring of its name), or else the
/// first of discrete, integrated, virtual, other, CPU adapters; backends follow
/// `WGPU_BACKEND`. With `allow_software = false`, a CPU adapter (lavapipe, SwiftShader) is
/// refused unless `WGPU_ADAPTER_NAME` asked for it. A refusal (no adapter, none of that
/// name, software only) is remembered for the same environment, so asking again does not
/// look again.
pub fn open_device(label: &str, allow_software: bool) -> Result<OpenedDevice> {
    static REFUSED: std::sync::Mutex<Vec<Refusal>> = std::sync::Mutex::new(Vec::new());
    let env: Vec<_> = std::env::vars_os().collect();
    let mut refused = REFUSED.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(r) = refused.iter().find(|r| r.allow_software == allow_software && r.env == env) {
        bail!("{}", r.why);
    }
    let adapter = match choose_adapter(allow_software) {
        Ok(a) => a,
        Err(e) => {
            refused.push(Refusal { allow_software, env, why: format!("{e:#}") });
            return Err(e);
        }
    };
    drop(refused);
    let info = adapter.get_info();
    let limits = adapter.limits();
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some(label),
        required_features: wgpu::Features::empty(),
        required_limits: limits.clone(),
        experimental_features: wgpu::ExperimentalFeatures::disabled(),
        memory_hints: wgpu::MemoryHints::Performance,
        trace: wgpu::Trace::Off,
    }))
    .with_context(|| format!("opening GPU adapter {}", info.name))?;
    // Errors that are not caught by an error scope are bugs: keep them loud.
    device.on_uncaptured_error(std::sync::Arc::new(|e: wgpu::Error| {
        tracing::error!("wgpu: {e}");
    }));
    Ok(OpenedDevice { device, queue, adapter: AdapterDescription::of(&info), limits })
}

/// The adapter [`open_device`] opens, or why there is none.
fn choose_adapter(allow_software: bool) -> Result<wgpu::Adapter> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let all = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    if all.is_empty() {
        bail!(
            "no GPU adapter: wgpu found no Vulkan device ({}); install a Vulkan loader and driver \
             (apt-get install libvulkan1 mesa-vulkan-drivers gives lavapipe on any CPU) or use --device cpu",
            ["WGPU_BACKEND", "VK_ICD_FILENAMES"]
                .map(|k| format!("{k} {}", std::env::var(k).map_or("not set".to_string(), |v| format!("= {v}"))))
                .join(", ")
        );
    }
    let adapter = match std::env::var("WGPU_ADAPTER_NAME") {
        Ok(wanted) => {
            let w = wanted.to_lowercase();
            let names: Vec<String> = all.iter().map(|a| a.get_info().name).collect();
            all.into_iter().find(|a| a.get_info().name.to_lowercase().contains(&w)).ok_or_else(|| {
                anyhow!("WGPU_ADAPTER_NAME = '{wanted}' matches none of the adapters: {}", names.join(", "))
            })?
        }
        Err(_) => {
            // Hardware first (discrete, integrated, virtual), then whatever is left.
            let rank = |a: &wgpu::Adapter| match a.get_info().device_type {
                wgpu::DeviceType::DiscreteGpu => 0,
                wgpu::DeviceType::IntegratedGpu => 1,
                wgpu::DeviceType::VirtualGpu => 2,
                wgpu::DeviceType::Other => 3,
                wgpu::DeviceType::Cpu => 4,
            };
            let mut all = all;
            all.sort_by_key(rank);
            let first = all.into_iter().next().expect("not empty");
            if !allow_software && first.get_info().device_type == wgpu::DeviceType::Cpu {
                bail!(
                    "only a software Vulkan adapter ({}) is present; it is slower than the CPU path \
                     (ask for it with --device gpu or WGPU_ADAPTER_NAME)",
                    first.get_info().name
                );
            }
            first
        }
    };
    Ok(adapter)
}

/// One WGSL entry point of `source`; shader errors are returned, not panicked on.
pub fn build_kernel(device: &wgpu::Device, source: &str, entry: &str) -> Result<wgpu::ComputePipeline> {
    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(entry),
        source: wgpu::ShaderSource::Wgsl(Cow::Owned(source.to_string())),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry),
        layout: None,
        module: &module,
        entry_point: Some(entry),
        compilation_options: Default::default(),
        cache: None,
    });
    if let Some(e) = pollster::block_on(scope.pop()) {
        bail!("building WGSL kernel {entry}: {e}");
    }
    Ok(pipeline)
}

/// Runs `f` inside out-of-memory and validation error scopes, so that a wgpu error of its
/// work is returned (as `what: the error`) instead of passing for a result.
pub fn catching_errors<T>(device: &wgpu::Device, what: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let out = f();
    let errors = [pollster::block_on(validation.pop()), pollster::block_on(oom.pop())];
    match errors.into_iter().flatten().next() {
        Some(e) => Err(anyhow!("{what}: {e}")),
        None => out,
    }
}

/// One compute pass: `params` as the uniform at binding 0, `buffers` at their numbers, over
/// `groups` workgroups. `what` names the caller in errors ("GPU splat", "GPU CLIP").
pub fn dispatch(
    device: &wgpu::Device,
    enc: &mut wgpu::CommandEncoder,
    pipeline: &wgpu::ComputePipeline,
    (params, buffers): (&[u8], &[(u32, &wgpu::Buffer)]),
    groups: [u32; 3],
    (what, max_groups): (&str, u32),
) -> Result<()> {
    use wgpu::util::DeviceExt;
    if groups.contains(&0) {
        return Ok(());
    }
    if groups.iter().any(|&g| g > max_groups) {
        bail!(
            "{what}: a dispatch of {} × {} × {} workgroups exceeds the adapter's {max_groups} per dimension",
            groups[0],
            groups[1],
            groups[2]
        );
    }
    let params = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("params"),
        contents: params,
        usage: wgpu::BufferUsages::UNIFORM,
    });
    let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: params.as_entire_binding() }];
    for (k, b) in buffers {
        entries.push(wgpu::BindGroupEntry { binding: *k, resource: b.as_entire_binding() });
    }
    let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout: &pipeline.get_bind_group_layout(0),
        entries: &entries,
    });
    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: None });
    pass.set_pipeline(pipeline);
    pass.set_bind_group(0, &bind, &[]);
    pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
    Ok(())
}

/// Copies each (buffer, offset, bytes) piece into one readback buffer, submits `enc`,
/// waits for the queue and returns the pieces' values back to back. (Any other pending
/// readback is mapped by the same wait.)
pub fn submit_and_read<T: bytemuck::Pod>(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    mut enc: wgpu::CommandEncoder,
    pieces: &[(&wgpu::Buffer, u64, u64)],
) -> Result<Vec<T>> {
    let total: u64 = pieces.iter().map(|p| p.2).sum();
    let out = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("readback"),
        size: total.max(4),
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut at = 0;
    for &(buffer, offset, bytes) in pieces {
        if bytes > 0 {
            enc.copy_buffer_to_buffer(buffer, offset, &out, at, bytes);
        }
        at += bytes;
    }
    queue.submit([enc.finish()]);
    let (tx, rx) = std::sync::mpsc::channel();
    out.slice(..).map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| anyhow!("GPU wait: {e}"))?;
    rx.recv().context("GPU readback lost")?.map_err(|e| anyhow!("GPU readback: {e}"))?;
    let data = {
        let view = out.get_mapped_range(..).map_err(|e| anyhow!("GPU readback: {e}"))?;
        bytemuck::cast_slice::<u8, T>(&view)[..total as usize / std::mem::size_of::<T>()].to_vec()
    };
    out.unmap();
    Ok(data)
}
