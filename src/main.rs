//! The `unitedvln` command line: parses arguments and dispatches to the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};

use unitedvln::dataset;
use unitedvln::pipeline::{self, PipelineConfig, RunOptions, StageName};

#[derive(Parser)]
#[command(
    name = "unitedvln",
    version,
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
    /// Redo parts even when they are up to date.
    #[arg(long)]
    force: bool,
    /// Run one shard only, as i/n with 0 <= i < n (what a cluster array task calls).
    #[arg(long, env = "UNITEDVLN_SHARD")]
    shard: Option<String>,
    /// Worker threads (overrides pipeline.threads; 0 = all cores).
    #[arg(long)]
    threads: Option<usize>,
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
    /// List, print or check dataset schemas.
    Schema {
        #[command(subcommand)]
        action: SchemaAction,
    },
    /// Row counts, schema and sizes of a dataset directory (or of every dataset under a root).
    Inspect { dir: PathBuf },
}

#[derive(Subcommand)]
enum SchemaAction {
    /// The known datasets and their schema versions.
    List,
    /// Print a dataset's schema file.
    Show { dataset: String },
    /// Check Parquet files or dataset directories against their schema.
    Validate {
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
    if cfg.pipeline.threads > 0 {
        rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.pipeline.threads as usize)
            .build_global()
            .context("starting the thread pool")?;
    }
    let root = args.out.clone().unwrap_or_else(|| cfg.pipeline.out.clone());
    let shard = args
        .shard
        .as_deref()
        .map(pipeline::parse_shard)
        .transpose()?;
    let opts = RunOptions {
        force: args.force,
        shard,
    };
    tracing::info!(
        "pipeline {} → {} ({} threads)",
        cfg.pipeline.name,
        root.display(),
        rayon::current_num_threads()
    );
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
            None => dataset_of(f)?,
        };
        dataset::validate_part(f, dataset::spec(&name)?)?;
        println!(
            "{}: ok ({name} schema v{})",
            f.display(),
            dataset::spec(&name)?.version
        );
    }
    Ok(())
}

/// The dataset a file belongs to: its metadata, else its directory name.
fn dataset_of(f: &Path) -> Result<String> {
    let file = std::fs::File::open(f).with_context(|| format!("opening {}", f.display()))?;
    let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("{}: not a readable Parquet file", f.display()))?;
    if let Some(n) = b.schema().metadata().get(dataset::schema::META_DATASET) {
        return Ok(n.clone());
    }
    let dir = f
        .parent()
        .and_then(|p| p.file_name())
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    if dataset::spec(&dir).is_ok() {
        return Ok(dir);
    }
    bail!(
        "{}: cannot tell which dataset it belongs to; pass --dataset",
        f.display()
    )
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging();
    let result = match &cli.command {
        Command::Run(a) => run(a, None),
        Command::Episodes(a) => run(a, Some(StageName::Episodes)),
        Command::Simulate(a) => run(a, Some(StageName::Simulate)),
        Command::Project(a) => run(a, Some(StageName::Project)),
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
        Command::Inspect { dir } => unitedvln::inspect::inspect(dir).map(|r| print!("{r}")),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
