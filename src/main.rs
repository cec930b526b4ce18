//! The `fc4dfs` command line: a thin clap entry with one subcommand per job.

mod cli;

/// Large allocations on a cache line (`fc4dfs::alloc`).
#[global_allocator]
static ALLOCATOR: fc4dfs::alloc::LineAligned = fc4dfs::alloc::LineAligned;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "fc4dfs",
    version,
    about = "FC-4DFS 4D facial expression synthesis"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// A contact-sheet PNG of a mesh or a directory of mesh frames.
    Render(cli::render::RenderArgs),
    /// The HTTP server (docs/api.md).
    Serve(cli::serve::ServeArgs),
    /// Template topology: decimation hierarchy, sampling and spirals.
    Template(cli::template::TemplateArgs),
    /// The end-to-end evaluation (paper Table 1) into reports/.
    Eval(cli::eval::EvalArgs),
    /// Model bundle maintenance.
    Bundle(cli::bundle::BundleArgs),
    /// Performance figures (docs/performance.md): model, pipeline and loopback HTTP benchmarks.
    Bench(cli::bench::BenchArgs),
    /// Fit the template to a user's face mesh of any topology (docs/fitting.md).
    Fit(cli::fit::FitArgs),
    /// Generate one sequence offline through the serving pipeline.
    Generate(cli::generate::GenerateArgs),
    /// Train a network of the bundle.
    Train(cli::train::TrainArgs),
    /// Datasets: make ICT-4D, import CoMA, print figures.
    Data(cli::data::DataArgs),
    /// Export the networks: ONNX graphs for ONNX Runtime, Unity Sentis, Unreal NNE.
    Export(cli::export::ExportArgs),
}

fn main() {
    set_thread_count_variable();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(err) => exit_on_usage_error(err),
    };
    let json_logs = match &cli.command {
        Command::Serve(args) => args.log_format == cli::serve::LogFormat::Json,
        _ => false,
    };
    init_tracing(json_logs);
    let result: anyhow::Result<()> = match cli.command {
        Command::Render(args) => cli::render::run(args),
        Command::Serve(args) => cli::serve::run(args),
        Command::Template(args) => cli::template::run(args),
        Command::Eval(args) => cli::eval::run(args),
        Command::Bundle(args) => cli::bundle::run(args),
        Command::Bench(args) => cli::bench::run(args),
        Command::Generate(args) => cli::generate::run(args),
        Command::Fit(args) => cli::fit::run(args),
        Command::Train(args) => cli::train::run(args),
        Command::Data(args) => cli::data::run(args),
        Command::Export(args) => cli::export::run(args),
    };
    if let Err(err) = result {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}

/// Help and version go to stdout with status 0; any other usage error is one message and status 1.
fn exit_on_usage_error(err: clap::Error) -> ! {
    use clap::error::ErrorKind;
    if matches!(
        err.kind(),
        ErrorKind::DisplayHelp | ErrorKind::DisplayVersion
    ) {
        let _ = err.print();
        std::process::exit(0);
    }
    let _ = err.print();
    std::process::exit(1);
}

/// Logs go to stderr; `RUST_LOG` (or `FC4DFS_LOG`) picks the level, `info` by default;
/// `json` gives one JSON object per line (`serve --log-format json`).
fn init_tracing(json: bool) {
    let filter = std::env::var("FC4DFS_LOG")
        .or_else(|_| std::env::var("RUST_LOG"))
        .unwrap_or_else(|_| "info".to_string());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(filter))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}

/// Sets `RAYON_NUM_THREADS`, unless the user set it (or rayon's older `RAYON_RS_NUM_CPUS`), to
/// the count rayon takes without it (`available_parallelism`), so nothing changes for rayon.
/// candle 0.11's CPU matmul asks for its thread count in every call and, with the variable
/// unset, parses `/proc/cpuinfo` for it (about 35 µs a call on the 2-core VM): training makes
/// tens of thousands of matmuls, and one epoch of `train lstm` took 18 to 19 s with the
/// variable set against 22 to 24 s without, to the same weights (docs/performance.md). The
/// inference paths avoid candle's matmul anyway (`fc4dfs::nn::ops::dense`).
fn set_thread_count_variable() {
    if std::env::var_os("RAYON_NUM_THREADS").is_some()
        || std::env::var_os("RAYON_RS_NUM_CPUS").is_some()
    {
        return;
    }
    let threads = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
    // SAFETY: the first thing `main` does, before this process has started any other thread,
    // so nothing reads or writes the environment concurrently
    unsafe { std::env::set_var("RAYON_NUM_THREADS", threads.to_string()) };
}
