//! `fc4dfs bench`: the performance figures of `docs/performance.md` (see `fc4dfs::bench`), as one
//! JSON object (`--json`) or a table.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use fc4dfs::bench::{self, BenchConfig};

/// `fc4dfs bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Model bundle directory.
    #[arg(long, env = "FC4DFS_BUNDLE", default_value = "models/default")]
    pub bundle: PathBuf,
    /// Print one JSON object on stdout instead of a table.
    #[arg(long, env = "FC4DFS_BENCH_JSON")]
    pub json: bool,
    /// Few repetitions and one HTTP request per client (tests, CI); the figures are noisy.
    #[arg(long, env = "FC4DFS_BENCH_QUICK")]
    pub quick: bool,
    /// Also write the JSON report to this file.
    #[arg(long, env = "FC4DFS_BENCH_OUT")]
    pub out: Option<PathBuf>,
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    let config = BenchConfig::new(&args.bundle, args.quick);
    let report = bench::run(&config)?;
    let json = serde_json::to_string_pretty(&report).context("cannot serialise the report")?;
    if let Some(out) = &args.out {
        std::fs::write(out, format!("{json}\n"))
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    if args.json {
        println!("{json}");
    } else {
        print!("{}", bench::render_table(&report));
    }
    Ok(())
}
