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
    /// Also run the hostile-load check (`scripts/hostile_load.py rss`, docs/performance.md): this
    /// binary's `serve` as a child process under 16 readers of 600-frame json at 64 KiB/s each for
    /// 400 s, its peak RSS added to the report as `hostile_load`. Needs python3; takes ~7 minutes.
    #[arg(long)]
    pub hostile: bool,
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    let config = BenchConfig::new(&args.bundle, args.quick);
    let report = bench::run(&config)?;
    let hostile = if args.hostile {
        Some(hostile_load(&args.bundle)?)
    } else {
        None
    };
    let json = match &hostile {
        // Through a `Value` only then: it sorts the keys, and the plain report keeps its order.
        Some(figures) => {
            let mut value = serde_json::to_value(&report).context("cannot serialise the report")?;
            value["hostile_load"] = figures.clone();
            serde_json::to_string_pretty(&value)
        }
        None => serde_json::to_string_pretty(&report),
    }
    .context("cannot serialise the report")?;
    if let Some(out) = &args.out {
        std::fs::write(out, format!("{json}\n"))
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    if args.json {
        println!("{json}");
    } else {
        print!("{}", bench::render_table(&report));
        if let Some(figures) = hostile {
            println!("hostile load (16 slow readers of 600-frame json): {figures}");
        }
    }
    Ok(())
}

/// Run `scripts/hostile_load.py rss` against this binary and return its JSON figures.
fn hostile_load(bundle: &std::path::Path) -> anyhow::Result<serde_json::Value> {
    let exe = std::env::current_exe().context("cannot find this binary")?;
    tracing::info!("bench: hostile load (about 7 minutes)");
    let output = std::process::Command::new("python3")
        .arg("scripts/hostile_load.py")
        .arg("rss")
        .arg("--binary")
        .arg(&exe)
        .arg("--model")
        .arg(bundle)
        .args([
            "--clients",
            "16",
            "--frames",
            "600",
            "--request-timeout",
            "600",
        ])
        .args(["--duration", "400", "--port", "18479"])
        .output()
        .context("cannot run python3 scripts/hostile_load.py (run from the repository root)")?;
    if !output.status.success() {
        anyhow::bail!(
            "scripts/hostile_load.py failed ({}): {}",
            output.status,
            String::from_utf8_lossy(&output.stderr).trim()
        );
    }
    serde_json::from_slice(&output.stdout).context("scripts/hostile_load.py printed no JSON")
}
