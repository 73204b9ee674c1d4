//! The `unitedvln` command line: parses arguments and dispatches to the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};

use unitedvln::dataset;
use unitedvln::pipeline::{self, PipelineConfig, RunOptions, StageName};
use unitedvln::render::splat::DeviceChoice;

#[derive(Parser)]
#[command(
    name = "unitedvln",
    version = concat!(env!("CARGO_PKG_VERSION"), " (source commit ", env!("UNITEDVLN_SOURCE_COMMIT"), ")"),
    about = "Data pipeline for UnitedVLN-style VLN-CE agents"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct RunArgs {
    /// Pipeline TOML file.
    pipeline: PathBuf,
    /// Output root (overrides pipeline.out).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Redo parts even when they are up to date (and rebuild a dataset written with another shard count).
    #[arg(long)]
    force: bool,
    /// Check the sha256 of every finished part before skipping it; a damaged part is redone.
    #[arg(long)]
    verify: bool,
    /// Run one shard only, as i/n with 0 <= i < n (what a cluster array task calls).
    #[arg(long, env = "UNITEDVLN_SHARD")]
    shard: Option<String>,
    /// Worker threads (overrides pipeline.threads; 0 = all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Device for splatting and CLIP (overrides render.device and encoder.device): auto, cpu or gpu.
    #[arg(long, value_enum)]
    device: Option<DeviceChoice>,
}

#[derive(Args)]
struct SplatArgs {
    /// A gaussians dataset directory (the episode's part is found from its manifest) or one part file.
    #[arg(long)]
    gaussians: PathBuf,
    /// Where to look from: `recorded` (the step's own panorama), `candidates` (a panorama at each
    /// candidate waypoint of the step), or a JSON file {"convention": "camera_to_world" or
    /// "world_to_camera", "frame": "opencv" or "habitat", "cameras": [...]}.
    #[arg(long, default_value = "candidates")]
    cameras: String,
    /// Directory for view-NNN.png and splat.parquet.
    #[arg(long)]
    out: PathBuf,
    /// The episode (may be left out when the part holds only one).
    #[arg(long)]
    episode: Option<String>,
    /// The step t whose Gaussians (P′_t) are splatted.
    #[arg(long)]
    step: Option<u32>,
    /// The trajectories dataset (or part) with the step's cameras and candidates (default: beside the gaussians dataset).
    #[arg(long)]
    trajectories: Option<PathBuf>,
    /// Alpha clamp (0.999 as gsplat; 0.99 as the Inria code).
    #[arg(long, default_value_t = 0.999)]
    alpha_max: f32,
    /// Background colour as r,g,b in [0, 1].
    #[arg(long, default_value = "0,0,0")]
    background: String,
    /// auto: a hardware GPU when there is one, else the CPU; cpu; gpu: any wgpu adapter.
    #[arg(long, value_enum, default_value = "auto")]
    device: DeviceChoice,
}

#[derive(Subcommand)]
enum Command {
    /// Run the stages the pipeline names, in order, skipping parts already done.
    Run(RunArgs),
    /// Stage `episodes`: plan simulator houses and episodes (→ episodes).
    Episodes(RunArgs),
    /// Stage `simulate`: render each step's RGB-D panorama in the embedded simulator (episodes → trajectories).
    Simulate(RunArgs),
    /// Stage `project`: project valid depth pixels to world points (trajectories → point_cloud).
    Project(RunArgs),
    /// Stage `stq`: Search-Then-Query sampling of B_t (point_cloud + trajectories cameras → primitives).
    Stq(RunArgs),
    /// Stage `gaussians`: image Gaussians from the primitives (primitives → gaussians).
    Gaussians(RunArgs),
    /// Stage `render`: splat each step's Gaussians at its candidate waypoints, with ground truth (gaussians + trajectories → renders).
    Render(RunArgs),
    /// Stage `quality`: PSNR, SSIM, L1, depth error and coverage of every render (renders → quality).
    Quality(RunArgs),
    /// Render Gaussians (gaussians schema) at a recorded step's cameras, its candidate waypoints, or the cameras of a JSON file: PNGs and splat.parquet.
    Splat(SplatArgs),
    /// CLIP embeddings of PNG or JPEG images (or a normalised NCHW .npy batch) → an embeddings Parquet.
    Embed {
        /// model.safetensors (Hugging Face names) or random:SEED.
        #[arg(long, env = "UNITEDVLN_CLIP_WEIGHTS")]
        weights: String,
        /// Model size: a Hugging Face config.json, or a JSON object like {"hidden": 768, "intermediate": 3072, "layers": 12, "heads": 12, "patch": 16, "image": 224, "projection": 512}. Default: the config.json beside the weights, else ViT-B/16.
        #[arg(long)]
        config: Option<String>,
        /// PNG or JPEG files, or directories of them (RGBA is composited onto white, as CLIPImageProcessor does).
        #[arg(long, num_args = 1..)]
        images: Vec<PathBuf>,
        /// An already-normalised (B, 3, 224, 224) float32 .npy batch instead of images.
        #[arg(long)]
        raw_npy: Option<PathBuf>,
        /// Also write the patch grid: hidden (last-layer tokens) or projected.
        #[arg(long)]
        patch_grid: Option<String>,
        /// fused (what the pipeline runs) or reference (candle-transformers' model, op for op).
        #[arg(long, value_enum, default_value = "fused")]
        forward: unitedvln::encoder::Forward,
        /// Where the fused forward runs: auto (a hardware GPU when there is one, else the CPU), cpu, or gpu (any wgpu adapter, lavapipe included). Only the fused forward has a GPU path.
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceChoice,
        /// The embeddings Parquet to write (schema `embeddings`).
        #[arg(long)]
        out: PathBuf,
    },
    /// Train the Gaussian branch (Pcd U-Net and heads) on the pipeline's own renders'
    /// ground truth, validated on held-out houses; writes ROOT/pretrain/ (checkpoint, logs,
    /// model.safetensors). Run again to resume from its checkpoint.
    Pretrain {
        /// Pipeline TOML with a [pretrain] section (e.g. pipelines/pretrain.toml).
        pipeline: PathBuf,
        /// Output root (overrides pipeline.out); the held-out houses go to ROOT-held-out.
        #[arg(long)]
        out: Option<PathBuf>,
        /// End this invocation after this many steps, with a checkpoint (a later run resumes).
        #[arg(long)]
        stop_after: Option<u64>,
        /// Worker threads (overrides pipeline.threads; 0 = all cores).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Tables of render quality over ROOT/quality (polars), and an optional gallery; with a
    /// training run in ROOT/pretrain, its training curve too.
    Report {
        root: PathBuf,
        /// How many of the worst views to list.
        #[arg(long, default_value_t = 10)]
        worst: usize,
        /// Write PNGs of the best, median and worst views (ground truth | render) and an index.html here.
        #[arg(long)]
        gallery: Option<PathBuf>,
        /// Views of each kind (best, median, worst) in the gallery.
        #[arg(long, default_value_t = 8)]
        gallery_views: usize,
        /// Report over the parts there are even when the quality dataset is incomplete.
        #[arg(long)]
        allow_incomplete: bool,
        /// Write the training curve of ROOT/pretrain (loss; train and held-out PSNR against the analytic Gaussians) as this PNG.
        #[arg(long)]
        training_plot: Option<PathBuf>,
    },
    /// Check every part of an output root (or of the named datasets) against its manifest:
    /// all parts present, sizes and sha256 match. On a release directory: every checksum,
    /// schema version and count of its card. Exits non-zero on any mismatch.
    Verify {
        /// An output root, one dataset directory, or a release directory (it holds release.json).
        root: PathBuf,
        /// Only these datasets of the root (default: all).
        datasets: Vec<String>,
        /// Releases only: also rerun the release's pipeline.toml into a scratch root and compare
        /// every part byte for byte (datasets of CLIP features or GPU renders may differ on other hardware).
        #[arg(long)]
        rebuild: bool,
        /// With --rebuild: the scratch root to rerun into (empty or new; default: one under the temporary directory).
        #[arg(long, requires = "rebuild")]
        scratch: Option<PathBuf>,
        /// With --rebuild: keep the scratch root afterwards.
        #[arg(long, requires = "rebuild")]
        keep_scratch: bool,
    },
    /// Make an immutable dataset release of an output root: the parts, their manifests, a
    /// release manifest (release.json), a dataset card (README.md) and SHA256SUMS.
    Release(ReleaseArgs),
    /// Write (and with --submit, submit) a Slurm job array, one task per shard, and a job that
    /// runs after every task succeeded: it verifies the root and, with --release, releases it.
    Slurm(SlurmArgs),
    /// Stage `encode`: CLIP patch features placed at their depth (trajectories → feature_cloud).
    Encode(RunArgs),
    /// Stage `targets`: CLIP embeddings of the ground truth of every rendered view (renders → clip_targets).
    Targets(RunArgs),
    /// Stage `fuse`: the future-node feature of every candidate waypoint, from its rendered 12-view future panorama (gaussians → future_nodes).
    Fuse(RunArgs),
    /// List, print or check dataset schemas.
    Schema {
        #[command(subcommand)]
        action: SchemaAction,
    },
    /// Write a simulator house of a pipeline as a mesh (GLB or PLY, shading baked into the colours) for habitat, Blender or MeshLab.
    ExportScene {
        /// Pipeline TOML file whose [simulator] section generates the house.
        pipeline: PathBuf,
        /// The scene id, e.g. simhouse-1-000 (the scene_id column of the episodes dataset).
        #[arg(long)]
        scene: String,
        /// The file to write: FILE.glb or FILE.ply.
        #[arg(long)]
        out: PathBuf,
    },
    /// Row counts, schema, sizes and completeness of a dataset directory, a part file, or every dataset under a root.
    Inspect {
        /// An output root, a dataset directory or one Parquet file.
        path: PathBuf,
    },
}

#[derive(Args)]
struct ReleaseArgs {
    /// The output root of a finished run.
    root: PathBuf,
    /// The pipeline file that made the root (copied into the release; every dataset's
    /// configuration hash must match it).
    #[arg(long)]
    pipeline: PathBuf,
    /// The release's name, e.g. unitedvln-r2r-ce.
    #[arg(long)]
    name: String,
    /// The release's version, e.g. 1.0.0.
    #[arg(long)]
    version: String,
    /// The release directory to create; it must not exist (releases are never overwritten).
    #[arg(long)]
    out: PathBuf,
    /// Datasets to release, comma-separated (default: every dataset of the root).
    #[arg(long, value_delimiter = ',')]
    datasets: Vec<String>,
    /// Also write one DATASET.tar.zst per dataset.
    #[arg(long)]
    tar: bool,
    /// The release's licence and the terms of its inputs (scene meshes, episodes, weights), e.g. "CC BY-NC 4.0; MP3D terms of use".
    #[arg(long, visible_alias = "license")]
    licence: String,
    /// Whom to credit for the inputs (papers, datasets), as it should appear on the card.
    #[arg(long)]
    attribution: Option<String>,
}

#[derive(Args)]
struct SlurmArgs {
    /// Pipeline TOML file.
    pipeline: PathBuf,
    /// Number of shards: one array task each.
    #[arg(long)]
    shards: u32,
    /// Output root all tasks write to (on a file system every node sees).
    #[arg(long)]
    out: PathBuf,
    /// Only these shards, e.g. 1 or 0,3-5 (to rerun failed tasks; the others are already done).
    #[arg(long)]
    only_shards: Option<String>,
    /// sbatch --partition.
    #[arg(long)]
    partition: Option<String>,
    /// sbatch --time (per task), e.g. 02:00:00.
    #[arg(long)]
    time: Option<String>,
    /// sbatch --cpus-per-task; the tasks then run with as many threads.
    #[arg(long)]
    cpus_per_task: Option<u32>,
    /// sbatch --mem (per task), e.g. 8G.
    #[arg(long)]
    mem: Option<String>,
    /// sbatch --account.
    #[arg(long)]
    account: Option<String>,
    /// sbatch --qos.
    #[arg(long)]
    qos: Option<String>,
    /// Any other sbatch option for both jobs, as --sbatch-option=--constraint=avx512 (repeatable).
    #[arg(long = "sbatch-option", allow_hyphen_values = true)]
    sbatch_options: Vec<String>,
    /// Let Slurm requeue preempted tasks; a requeued task resumes after its finished parts.
    #[arg(long)]
    requeue: bool,
    /// Directory for the scripts and logs (default: OUT/_slurm).
    #[arg(long)]
    scripts: Option<PathBuf>,
    /// The unitedvln the jobs run (default: this one).
    #[arg(long)]
    unitedvln: Option<PathBuf>,
    /// After the array, release the root into this directory (needs --name, --version and --licence).
    #[arg(long, requires_all = ["name", "version", "licence"])]
    release: Option<PathBuf>,
    /// With --release: the release's name.
    #[arg(long)]
    name: Option<String>,
    /// With --release: the release's version.
    #[arg(long)]
    version: Option<String>,
    /// With --release: the licence and the inputs' terms.
    #[arg(long, visible_alias = "license")]
    licence: Option<String>,
    /// With --release: whom to credit for the inputs.
    #[arg(long)]
    attribution: Option<String>,
    /// With --release: datasets to release, comma-separated (default: all).
    #[arg(long, value_delimiter = ',')]
    datasets: Vec<String>,
    /// With --release: also one DATASET.tar.zst per dataset.
    #[arg(long)]
    tar: bool,
    /// Submit both jobs with sbatch and print their ids (default: only write the scripts).
    #[arg(long)]
    submit: bool,
}

#[derive(Subcommand)]
enum SchemaAction {
    /// The known datasets and their schema versions.
    List,
    /// Print a dataset's schema file.
    Show {
        /// Dataset name, e.g. trajectories (see `schema list`).
        dataset: String,
    },
    /// Check Parquet files or dataset directories against their schema.
    Validate {
        /// Parquet files or dataset directories.
        paths: Vec<PathBuf>,
        /// Dataset to check against (default: the file's metadata, or its directory name).
        #[arg(long)]
        dataset: Option<String>,
    },
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .init();
}

fn run(args: &RunArgs, only: Option<StageName>) -> Result<()> {
    let mut cfg = PipelineConfig::load(&args.pipeline)?;
    if let Some(t) = args.threads {
        cfg.pipeline.threads = t as i64;
    }
    if let Some(d) = args.device {
        cfg.render.device = d;
        cfg.encoder.device = d;
    }
    if cfg.pipeline.threads > 0 {
        rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.pipeline.threads as usize)
            .build_global()
            .context("starting the thread pool")?;
    }
    let root = args.out.clone().unwrap_or_else(|| cfg.pipeline.out.clone());
    let shard = args.shard.as_deref().map(pipeline::parse_shard).transpose()?;
    let opts = RunOptions { force: args.force, shard, verify: args.verify };
    tracing::info!("pipeline {} → {} ({} threads)", cfg.pipeline.name, root.display(), rayon::current_num_threads());
    match only {
        Some(name) => {
            pipeline::run_stage(unitedvln::stages::stage(name), &cfg, &root, &opts)?;
        }
        None => {
            pipeline::run_pipeline(&cfg, &root, &opts)?;
        }
    }
    Ok(())
}

fn report(
    root: &Path,
    worst: usize,
    gallery: Option<&Path>,
    gallery_views: usize,
    allow_incomplete: bool,
    training_plot: Option<&Path>,
) -> Result<()> {
    let training = root.join("pretrain");
    let has_training = training.join("train_log.parquet").exists();
    if root.join("quality").exists() || !has_training {
        print!("{}", unitedvln::report::report(root, worst, allow_incomplete)?);
        if let Some(dir) = gallery {
            let files = unitedvln::report::gallery(root, dir, gallery_views, allow_incomplete)?;
            println!("gallery: {} files in {} (open index.html)", files.len(), dir.display());
        }
    }
    if has_training {
        print!("{}", unitedvln::report::training::training_table(&training)?);
    }
    if let Some(png) = training_plot {
        unitedvln::report::training::training_plot(&training, png)?;
        println!("training curve: {}", png.display());
    }
    Ok(())
}

fn pretrain(pipeline: &Path, out: Option<&Path>, stop_after: Option<u64>, threads: Option<usize>) -> Result<()> {
    let mut cfg = PipelineConfig::load(pipeline)?;
    if let Some(t) = threads {
        cfg.pipeline.threads = t as i64;
    }
    if cfg.pipeline.threads > 0 {
        rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.pipeline.threads as usize)
            .build_global()
            .context("starting the thread pool")?;
    }
    let root = out.map(Path::to_path_buf).unwrap_or_else(|| cfg.pipeline.out.clone());
    let outcome = unitedvln::pretrain::run(&cfg, &root, stop_after)?;
    let dir = root.join("pretrain");
    match &outcome.resumed_from {
        Some(s) => println!("pretrain: resumed at step {s}, now at step {}", outcome.steps_done),
        None => println!("pretrain: {} steps", outcome.steps_done),
    }
    if let Some(v) = &outcome.last_validation {
        println!(
            "held-out views ({}): PSNR {:.2} dB learned vs {:.2} dB analytic ({:+.2}), SSIM {:.3} vs {:.3}",
            v.views,
            v.psnr,
            v.analytic_psnr,
            v.psnr - v.analytic_psnr,
            v.ssim,
            v.analytic_ssim
        );
    }
    if outcome.steps_done == cfg.pretrain.train.steps {
        println!("weights: {}", dir.join("model.safetensors").display());
    } else {
        println!("checkpoint: {} (run the same command again to go on)", dir.join("checkpoint.safetensors").display());
    }
    Ok(())
}

fn validate(paths: &[PathBuf], dataset_name: Option<&str>) -> Result<()> {
    if paths.is_empty() {
        bail!("schema validate: name at least one file or dataset directory");
    }
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            files.extend(unitedvln::inspect::parts(p)?);
        } else {
            files.push(p.clone());
        }
    }
    for f in &files {
        let name = match dataset_name {
            Some(n) => n.to_string(),
            None => unitedvln::inspect::dataset_of(f)?,
        };
        dataset::validate_part(f, dataset::spec(&name)?)?;
        println!("{}: ok ({name} schema v{})", f.display(), dataset::spec(&name)?.version);
    }
    Ok(())
}

fn splat(a: &SplatArgs) -> Result<()> {
    use unitedvln::render::splat::viewpoints::{episode_part, sibling_trajectories, step_cameras, StepViews};
    use unitedvln::render::splat::{files, gpu::GpuOptions, SplatSettings, Splatter};
    let background: Vec<f32> = a
        .background
        .split(',')
        .map(|v| v.trim().parse::<f32>().map_err(|_| anyhow::anyhow!("--background: '{v}' is not a number")))
        .collect::<Result<_>>()?;
    if !(a.alpha_max > 0.0 && a.alpha_max < 1.0) {
        bail!("--alpha-max must be in (0, 1)");
    }
    let part = if a.gaussians.is_dir() {
        episode_part(&a.gaussians, "gaussians", a.episode.as_deref())?
    } else {
        a.gaussians.clone()
    };
    let which = match a.cameras.as_str() {
        "recorded" => Some(StepViews::Recorded),
        "candidates" => Some(StepViews::Candidates),
        _ => None,
    };
    let (labels, cams): (Vec<String>, Vec<_>) = match which {
        Some(w) => {
            let (Some(episode), Some(step)) = (a.episode.as_deref(), a.step) else {
                bail!("--cameras {}: name the step with --episode ID --step T", a.cameras);
            };
            let traj = match &a.trajectories {
                Some(t) => t.clone(),
                None => sibling_trajectories(&a.gaussians)?,
            };
            step_cameras(&traj, episode, step, w)?.into_iter().unzip()
        }
        None => {
            let cams = files::load_cameras(Path::new(&a.cameras))?;
            ((0..cams.len()).map(|i| format!("camera {i} of {}", a.cameras)).collect(), cams)
        }
    };
    // A gaussians part holds every step of its episodes (as step intervals): splatting all
    // its rows would draw each Gaussian once per change of its parameters.
    if a.episode.is_none() {
        let ids = unitedvln::render::splat::viewpoints::episode_ids(std::slice::from_ref(&part), "gaussians", 6)?;
        if ids.len() > 1 {
            bail!("{} holds several episodes: name one with --episode (some: {})", part.display(), ids.join(", "));
        }
    }
    if a.step.is_none() {
        bail!("name the step with --step T: {} holds the Gaussians of every step (P′_t)", part.display());
    }
    let g = files::load_gaussians(&part, a.episode.as_deref(), a.step)?;
    let settings = SplatSettings { alpha_max: a.alpha_max, background, ..SplatSettings::default() };
    let splatter = Splatter::select(a.device, &GpuOptions::default())?;
    let t = std::time::Instant::now();
    let images = splatter.render_views(&g, &cams, &settings)?;
    tracing::info!(
        "rendered {} views of {} Gaussians from {} in {:.1} ms",
        images.len(),
        g.len(),
        part.display(),
        t.elapsed().as_secs_f64() * 1e3
    );
    let paths = files::write_outputs(&a.out, &images)?;
    for (p, label) in paths.iter().zip(labels.iter().map(Some).chain(std::iter::repeat(None))) {
        match label {
            Some(l) => println!("{}: {l}", p.display()),
            None => println!("{}", p.display()),
        }
    }
    Ok(())
}

fn embed(
    weights: &str,
    config: Option<&str>,
    images: &[PathBuf],
    raw_npy: Option<&Path>,
    patch_grid: Option<&str>,
    (forward, device): (unitedvln::encoder::Forward, DeviceChoice),
    out: &Path,
) -> Result<()> {
    use unitedvln::encoder::{files, ClipConfig, ClipVision, PatchFeatures, Weights};
    let w = Weights::parse(weights)?;
    let (cfg, source) = ClipConfig::resolve(config, &w)?;
    tracing::info!(
        "CLIP model size from {source}: hidden {}, {} layers, {} heads, patch {}, image {}, projection {}",
        cfg.hidden,
        cfg.layers,
        cfg.heads,
        cfg.patch,
        cfg.image,
        cfg.projection
    );
    let kind = match patch_grid {
        None => None,
        Some("hidden") => Some(PatchFeatures::Hidden),
        Some("projected") => Some(PatchFeatures::Projected),
        Some(other) => bail!("--patch-grid: '{other}' is not hidden or projected"),
    };
    let enc = match (forward, device) {
        (unitedvln::encoder::Forward::Fused, d) => ClipVision::load_on(&w, &cfg, d)?,
        (f, DeviceChoice::Gpu) => {
            bail!("--device gpu runs the fused forward only; --forward {} runs on the CPU", f.name())
        }
        (f, _) => ClipVision::load_with(&w, &cfg, f)?,
    };
    let (names, batch) = match (raw_npy, images.is_empty()) {
        (Some(p), true) => files::load_npy(&enc, p)?,
        (None, false) => files::load_images(&enc, &files::image_files(images)?)?,
        _ => bail!("embed: give either --images or --raw-npy"),
    };
    files::embed_batch(&enc, &names, &batch, kind, out)?;
    println!("{}: {} embeddings", out.display(), names.len());
    Ok(())
}

fn export_scene(pipeline: &Path, scene: &str, out: &Path) -> Result<()> {
    use unitedvln::world::simulator::{scene_house, scene_index};
    let cfg = PipelineConfig::load(pipeline)?;
    let Some(k) = scene_index(&cfg, scene) else {
        let first = unitedvln::sim::scene_id(cfg.simulator.seed, 0);
        bail!("{}: no scene {scene} (its {} scenes are {first} and on)", pipeline.display(), cfg.simulator.scenes);
    };
    let house = scene_house(&cfg, k);
    let options = unitedvln::world::mesh::export::ExportOptions::default();
    unitedvln::world::mesh::export::export_scene(&house.scene, out, &options)?;
    println!("{}: {scene} ({} objects)", out.display(), house.scene.objects.len());
    Ok(())
}

fn release(a: &ReleaseArgs) -> Result<()> {
    let req = unitedvln::release::ReleaseRequest {
        root: a.root.clone(),
        pipeline: a.pipeline.clone(),
        name: a.name.clone(),
        version: a.version.clone(),
        out: a.out.clone(),
        datasets: a.datasets.clone(),
        tar: a.tar,
        licence: a.licence.clone(),
        attribution: a.attribution.clone().unwrap_or_default(),
    };
    print!("{}", unitedvln::release::release(&req)?);
    Ok(())
}

fn verify(root: &Path, datasets: &[String], rebuild: bool, scratch: Option<&Path>, keep_scratch: bool) -> Result<()> {
    use unitedvln::release;
    if release::is_release(root) {
        if !datasets.is_empty() {
            bail!("{} is a release: it is verified whole (leave out the dataset names)", root.display());
        }
        let (text, ok) = release::check::verify_release(root)?;
        print!("{text}");
        if !ok {
            bail!("verify: the release in {} does not match its manifest (see above)", root.display());
        }
        if rebuild {
            let opts = release::rebuild::RebuildOptions { scratch: scratch.map(Path::to_path_buf), keep_scratch };
            let (text, ok) = release::rebuild::rebuild(root, &opts)?;
            print!("{text}");
            if !ok {
                bail!("verify --rebuild: the rebuild of {} differs from the release (see above)", root.display());
            }
        }
        return Ok(());
    }
    if rebuild {
        bail!("--rebuild works on releases (a directory with release.json); {} is not one", root.display());
    }
    let (text, ok) = unitedvln::pipeline::integrity::verify(root, datasets)?;
    print!("{text}");
    if !ok {
        bail!("verify: {} does not match its manifests (see above)", root.display());
    }
    Ok(())
}

fn slurm(a: &SlurmArgs) -> Result<()> {
    use unitedvln::slurm::{describe, parse_indices, submit, ReleaseJob, SbatchOptions, SlurmPlan};
    let only = a.only_shards.as_deref().map(|s| parse_indices(s, a.shards)).transpose()?;
    let release = match &a.release {
        Some(out) => Some(ReleaseJob {
            out: out.clone(),
            // clap's requires_all makes these present with --release.
            name: a.name.clone().unwrap_or_default(),
            version: a.version.clone().unwrap_or_default(),
            licence: a.licence.clone().unwrap_or_default(),
            attribution: a.attribution.clone().unwrap_or_default(),
            datasets: a.datasets.clone(),
            tar: a.tar,
        }),
        None => {
            if a.name.is_some()
                || a.version.is_some()
                || a.licence.is_some()
                || a.attribution.is_some()
                || a.tar
                || !a.datasets.is_empty()
            {
                bail!("--name, --version, --licence, --attribution, --datasets and --tar describe a release: add --release DIR");
            }
            None
        }
    };
    let binary = match &a.unitedvln {
        Some(p) => p.clone(),
        None => std::env::current_exe().context("finding this unitedvln")?,
    };
    let plan = SlurmPlan {
        pipeline: a.pipeline.clone(),
        root: a.out.clone(),
        shards: a.shards,
        only,
        sbatch: SbatchOptions {
            partition: a.partition.clone(),
            time: a.time.clone(),
            cpus_per_task: a.cpus_per_task,
            mem: a.mem.clone(),
            account: a.account.clone(),
            qos: a.qos.clone(),
            extra: a.sbatch_options.clone(),
            requeue: a.requeue,
        },
        release,
        scripts: a.scripts.clone().unwrap_or_else(|| a.out.join("_slurm")),
        binary,
    }
    .absolute()?;
    let scripts = plan.write_scripts()?;
    let ids = if a.submit { Some(submit(&scripts)?) } else { None };
    print!("{}", describe(&plan, &scripts, ids.as_ref()));
    Ok(())
}

/// glibc raises its mmap threshold each time a large buffer is freed (up to 32 MiB), after
/// which batch-sized buffers come from the heap and stay resident when freed: memory then
/// creeps up with the number of batches (episodes) though the live data does not. A fixed
/// threshold of 128 KiB sends large buffers to mmap, returned to the system when freed, so a
/// stage's memory is set by its largest batch. `MALLOC_MMAP_THRESHOLD_` still overrides it.
fn fix_allocator_threshold() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("MALLOC_MMAP_THRESHOLD_").is_none() {
        // SAFETY: mallopt only changes the allocator's tuning; called before any threads start.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 128 * 1024);
        }
    }
}

fn main() -> ExitCode {
    fix_allocator_threshold();
    unitedvln::gpu::quiet_headless_vulkan();
    let cli = Cli::parse();
    init_logging();
    if let Err(e) = unitedvln::dataset::temporary::exit_on_signals() {
        tracing::warn!(
            "cannot watch for SIGTERM/SIGINT ({e}); a killed run may leave temporaries, which the next run removes"
        );
    }
    let result = match &cli.command {
        Command::Run(a) => run(a, None),
        Command::Episodes(a) => run(a, Some(StageName::Episodes)),
        Command::Simulate(a) => run(a, Some(StageName::Simulate)),
        Command::Project(a) => run(a, Some(StageName::Project)),
        Command::Stq(a) => run(a, Some(StageName::Stq)),
        Command::Gaussians(a) => run(a, Some(StageName::Gaussians)),
        Command::Render(a) => run(a, Some(StageName::Render)),
        Command::Quality(a) => run(a, Some(StageName::Quality)),
        Command::Encode(a) => run(a, Some(StageName::Encode)),
        Command::Targets(a) => run(a, Some(StageName::Targets)),
        Command::Fuse(a) => run(a, Some(StageName::Fuse)),
        Command::Schema { action } => match action {
            SchemaAction::List => {
                for s in dataset::schema::all() {
                    println!("{:<14} v{}  {}", s.dataset, s.version, s.description);
                }
                Ok(())
            }
            SchemaAction::Show { dataset: d } => dataset::spec(d).map(|s| print!("{}", s.source)),
            SchemaAction::Validate { paths, dataset: d } => validate(paths, d.as_deref()),
        },
        Command::Splat(a) => splat(a),
        Command::Embed { weights, config, images, raw_npy, patch_grid, forward, device, out } => embed(
            weights,
            config.as_deref(),
            images,
            raw_npy.as_deref(),
            patch_grid.as_deref(),
            (*forward, *device),
            out,
        ),
        Command::Report { root, worst, gallery, gallery_views, allow_incomplete, training_plot } => {
            report(root, *worst, gallery.as_deref(), *gallery_views, *allow_incomplete, training_plot.as_deref())
        }
        Command::Pretrain { pipeline, out, stop_after, threads } => {
            pretrain(pipeline, out.as_deref(), *stop_after, *threads)
        }
        Command::ExportScene { pipeline, scene, out } => export_scene(pipeline, scene, out),
        Command::Inspect { path } => unitedvln::inspect::inspect(path).map(|r| print!("{r}")),
        Command::Verify { root, datasets, rebuild, scratch, keep_scratch } => {
            verify(root, datasets, *rebuild, scratch.as_deref(), *keep_scratch)
        }
        Command::Release(a) => release(a),
        Command::Slurm(a) => slurm(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // A signal is being handled: what failed is the work it interrupted (a release's
            // staging directory removed under it); the signal thread says so and exits.
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
            while unitedvln::dataset::temporary::stopping() && std::time::Instant::now() < deadline {
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
