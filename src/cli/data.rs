//! `fc4dfs data ...`: make the synthetic ICT-4D dataset, import CoMA, print dataset figures.

use anyhow::Context;
use clap::{Args, Subcommand};
use fc4dfs::data::Dataset;
use fc4dfs::data::coma::{ComaImport, import_coma, read_landmark_ids};
use fc4dfs::data::store::{LabelDisplacement, Manifest, TransferChange};
use fc4dfs::data::synth::{
    DEFAULT_IDENTITIES, DEFAULT_SEED, DEFAULT_SEQUENCES_PER_LABEL, DEFAULT_VARIATIONS,
    SynthOptions, apex_statistics, synthesize,
};
use fc4dfs::face_model::Region;
use fc4dfs::mesh::io::read_mesh;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Datasets: the synthetic ICT-4D dataset, CoMA import, figures.
#[derive(Debug, Args)]
pub struct DataArgs {
    #[command(subcommand)]
    pub command: DataCommand,
}

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Make the synthetic ICT-4D dataset from the ICT face model.
    Synth(SynthArgs),
    /// Import CoMA's layout (FaceTalk_*/<expression>/<expression>.<frame>.ply).
    ImportComa(ImportComaArgs),
    /// Print a dataset's counts and per-label apex displacement (mm).
    Stats(StatsArgs),
}

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// The ICT face model (safetensors).
    #[arg(long, env = "FC4DFS_FACE_MODEL", default_value = fc4dfs::DEFAULT_FACE_MODEL)]
    pub face_model: PathBuf,
    /// Output dataset directory.
    #[arg(long, env = "FC4DFS_DATA_OUT")]
    pub out: PathBuf,
    /// Number of identities (train: first 3/4, test: last 1/4).
    #[arg(long, env = "FC4DFS_DATA_IDENTITIES", default_value_t = DEFAULT_IDENTITIES)]
    pub identities: usize,
    /// Random seed; the same seed gives the same bytes.
    #[arg(long, env = "FC4DFS_DATA_SEED", default_value_t = DEFAULT_SEED)]
    pub seed: u64,
    /// Sequences per identity, label and profile.
    #[arg(long, env = "FC4DFS_DATA_SEQUENCES_PER_LABEL", default_value_t = DEFAULT_SEQUENCES_PER_LABEL)]
    pub sequences_per_label: usize,
    /// Per training identity and profile: varied sequences (one label, wider timing,
    /// asymmetry and intensity) and as many two-label mixes, for the landmark generators'
    /// controls (0: the pure grid only).
    #[arg(long, env = "FC4DFS_DATA_VARIATIONS", default_value_t = DEFAULT_VARIATIONS)]
    pub variations: usize,
    /// Label recipe file (TOML); default: the embedded assets/labels.toml.
    #[arg(long, env = "FC4DFS_LABELS")]
    pub labels: Option<PathBuf>,
    /// Face region: narrow (6706 vertices) or full (9409).
    #[arg(long, env = "FC4DFS_DATA_REGION", default_value = "narrow", value_parser = parse_region)]
    pub region: Region,
    /// Skip materialising every apex for the manifest's figures.
    #[arg(long, env = "FC4DFS_DATA_NO_STATS")]
    pub no_stats: bool,
}

#[derive(Debug, Args)]
pub struct ImportComaArgs {
    /// CoMA root holding the FaceTalk_* folders.
    #[arg(long, env = "FC4DFS_COMA_ROOT")]
    pub root: PathBuf,
    /// The registration template mesh (OBJ or PLY).
    #[arg(long, env = "FC4DFS_COMA_TEMPLATE")]
    pub template: PathBuf,
    /// 68 landmark vertex ids (JSON list or whitespace/comma separated).
    #[arg(long, env = "FC4DFS_COMA_LANDMARKS")]
    pub landmarks: PathBuf,
    /// Output dataset directory.
    #[arg(long, env = "FC4DFS_DATA_OUT")]
    pub out: PathBuf,
    /// Units of the mesh files: m (CoMA), cm or mm; stored in cm.
    #[arg(long, env = "FC4DFS_COMA_UNITS", default_value = "m", value_parser = parse_units)]
    pub units: f32,
}

#[derive(Debug, Args)]
pub struct StatsArgs {
    /// Dataset directory.
    #[arg(long, env = "FC4DFS_DATA")]
    pub data: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn parse_region(s: &str) -> Result<Region, String> {
    match s {
        "narrow" => Ok(Region::Narrow),
        "full" => Ok(Region::Full),
        _ => Err(format!("`{s}` is not a region (narrow or full)")),
    }
}

fn parse_units(s: &str) -> Result<f32, String> {
    match s {
        "m" => Ok(100.0),
        "cm" => Ok(1.0),
        "mm" => Ok(0.1),
        _ => Err(format!("`{s}` is not a unit (m, cm or mm)")),
    }
}

pub fn run(args: DataArgs) -> anyhow::Result<()> {
    match args.command {
        DataCommand::Synth(a) => run_synth(a),
        DataCommand::ImportComa(a) => run_import(a),
        DataCommand::Stats(a) => run_stats(a),
    }
}

fn run_synth(a: SynthArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let mut opts = SynthOptions::new(a.face_model, a.out.clone());
    opts.identities = a.identities;
    opts.seed = a.seed;
    opts.sequences_per_label = a.sequences_per_label;
    opts.variations = a.variations;
    opts.labels = a.labels;
    opts.region = a.region;
    opts.stats = !a.no_stats;
    let bar = Reporter::new("transferring expressions", a.identities);
    let manifest = synthesize(&opts, &|done, total| bar.update(done, total))?;
    bar.finish();
    tracing::info!(
        identities = manifest.counts.identities,
        sequences = manifest.counts.sequences,
        labels = manifest.counts.labels,
        bytes = dir_bytes(&a.out),
        seconds = format!("{:.1}", started.elapsed().as_secs_f64()),
        "wrote {}",
        a.out.display()
    );
    print_figures(&manifest.apex_displacement_mm, manifest.transfer.as_ref());
    Ok(())
}

fn run_import(a: ImportComaArgs) -> anyhow::Result<()> {
    let template = read_mesh(&a.template)?;
    let landmarks = read_landmark_ids(&a.landmarks, template.vertices.len())?;
    let opts = ComaImport {
        root: a.root,
        template,
        landmarks,
        out: a.out.clone(),
        to_cm: a.units,
    };
    let bar = Reporter::new("importing sequences", 0);
    let manifest: Manifest = import_coma(&opts, read_mesh, &|done, total| bar.update(done, total))?;
    bar.finish();
    tracing::info!(
        subjects = manifest.counts.identities,
        sequences = manifest.counts.sequences,
        "imported into {}",
        a.out.display()
    );
    print_figures(&manifest.apex_displacement_mm, None);
    Ok(())
}

fn run_stats(a: StatsArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let ds =
        Dataset::open(&a.data).with_context(|| format!("opening dataset {}", a.data.display()))?;
    let bar = Reporter::new("materialising apexes", ds.identity_count());
    let (apex, transfer) = apex_statistics(&ds, &|done, total| bar.update(done, total))?;
    bar.finish();
    if a.json {
        let v = serde_json::json!({
            "identities": ds.identity_count(),
            "sequences": ds.sequences().len(),
            "labels": ds.labels(),
            "bytes": dir_bytes(&a.data),
            "apex_displacement_mm": apex,
            "transfer": transfer,
            "seconds": started.elapsed().as_secs_f64(),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "{}: {} identities, {} sequences, {} labels, {} bytes on disk",
            a.data.display(),
            ds.identity_count(),
            ds.sequences().len(),
            ds.labels().len(),
            dir_bytes(&a.data)
        );
        print_figures(&apex, transfer.as_ref());
    }
    Ok(())
}

/// The per-label table on stdout.
fn print_figures(apex: &[LabelDisplacement], transfer: Option<&TransferChange>) {
    if !apex.is_empty() {
        println!(
            "{:<16} {:>9} {:>12} {:>11}",
            "label", "sequences", "mean (mm)", "max (mm)"
        );
        for l in apex {
            println!(
                "{:<16} {:>9} {:>12.3} {:>11.3}",
                l.label, l.sequences, l.mean_mm, l.max_mm
            );
        }
    }
    if let Some(t) = transfer {
        println!(
            "deformation transfer over {} identities: offsets changed by {:.2}% on average (|u-d|/|d|; L1 ratio {:.2}%), at most {:.3} mm",
            t.identities,
            100.0 * t.mean_relative_change,
            100.0 * t.mean_relative_change_l1,
            t.max_change_mm
        );
    }
}

/// Total size of the files directly in `dir` and in its `sequences/` folder.
fn dir_bytes(dir: &Path) -> u64 {
    let size = |d: &Path| -> u64 {
        std::fs::read_dir(d)
            .map(|it| {
                it.filter_map(Result::ok)
                    .filter_map(|e| e.metadata().ok())
                    .filter(|m| m.is_file())
                    .map(|m| m.len())
                    .sum()
            })
            .unwrap_or(0)
    };
    size(dir) + size(&dir.join("sequences"))
}

/// Progress: an indicatif bar on a terminal, else a log line every 10%.
struct Reporter {
    bar: Option<indicatif::ProgressBar>,
    what: &'static str,
    last_decile: std::sync::atomic::AtomicUsize,
}

impl Reporter {
    fn new(what: &'static str, total: usize) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = indicatif::ProgressBar::new(total as u64);
            if let Ok(style) =
                indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({eta})")
            {
                b.set_style(style.progress_chars("=> "));
            }
            b.set_message(what);
            b
        });
        Self {
            bar,
            what,
            last_decile: std::sync::atomic::AtomicUsize::new(0),
        }
    }

    fn update(&self, done: usize, total: usize) {
        if let Some(b) = &self.bar {
            b.set_length(total as u64);
            b.set_position(done as u64);
            return;
        }
        let decile = (done * 10).checked_div(total).unwrap_or(10);
        let prev = self
            .last_decile
            .fetch_max(decile, std::sync::atomic::Ordering::Relaxed);
        if decile > prev {
            tracing::info!("{}: {done}/{total}", self.what);
        }
    }

    fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
