//! `fc4dfs bench`: the performance figures of `docs/performance.md` (see `fc4dfs::bench`), as one
//! JSON object (`--json`) or a table.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use fc4dfs::bench::ort_peer::{OrtKeys, OrtPeerRequest, ort_peer};
use fc4dfs::bench::{self, BenchConfig, BenchReport};
use serde::Serialize;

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
    /// Require the ONNX Runtime peer (`scripts/ort_bench.py` on this bundle's ONNX export, same
    /// inputs and threads): fail if Python or onnxruntime is missing. Without it the peer runs
    /// when `python3` (or `FC4DFS_ORT_PYTHON`) imports onnxruntime, and is recorded as absent
    /// with the reason otherwise.
    #[arg(long)]
    pub ort: bool,
    /// Also time the any-topology fit (a ~6k and a ~50k vertex mesh made from the ICT model, by
    /// stage; and a second identical `neutral.mesh` request to the server), added as `fit`.
    /// Needs the face model (`--face-model`).
    #[arg(long)]
    pub fit: bool,
    /// Only the fit's figures (implies `--fit`): the model, pipeline and HTTP benchmarks are skipped.
    #[arg(long)]
    pub fit_only: bool,
    /// Also write the fit benchmark's two meshes (`fit_6k.ply`, `fit_50k.ply`) into this folder.
    #[arg(long)]
    pub fit_meshes: Option<PathBuf>,
    #[arg(long, env = "FC4DFS_FACE_MODEL", default_value = fc4dfs::DEFAULT_FACE_MODEL)]
    pub face_model: PathBuf,
    /// The copies the decoder streams its linear prior and landmark MLP from, as `serve`'s
    /// flag: f16 (the default) or f32 (the stored weights); the report's `meta` says which.
    #[arg(long, value_enum, default_value_t, env = "FC4DFS_DECODE_PRECISION")]
    pub decode_precision: super::DecodePrecision,
}

/// The report with the peer's keys, the hostile-load and the fit figures after its own, in order.
#[derive(Serialize)]
struct FullReport<'a> {
    #[serde(flatten)]
    report: &'a BenchReport,
    #[serde(flatten)]
    ort: &'a OrtKeys,
    #[serde(skip_serializing_if = "Option::is_none")]
    hostile_load: Option<&'a serde_json::Value>,
    #[serde(skip_serializing_if = "Option::is_none")]
    fit: Option<&'a serde_json::Value>,
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    if args.fit_only {
        return run_fit_only(&args);
    }
    let config = BenchConfig::new(&args.bundle, args.quick)
        .with_decode_precision(args.decode_precision.into());
    let report = bench::run(&config)?;
    let ort = OrtKeys::from(ort_peer(
        &OrtPeerRequest {
            bundle: &args.bundle,
            label: &report.meta.label,
            runs: config.plan.reps,
            fc4dfs_ms_per_frame: report
                .decoder
                .batches
                .iter()
                .map(|b| (b.batch, b.ms_per_frame))
                .collect(),
        },
        args.ort,
    )?);
    let hostile = if args.hostile {
        Some(hostile_load(&args.bundle)?)
    } else {
        None
    };
    let fit = if args.fit {
        let generator = super::serve::load_generator(&args.bundle, args.decode_precision)?;
        let runs = if args.quick { 1 } else { 3 };
        Some(fc4dfs::bench_fit::run(
            &args.face_model,
            generator,
            runs,
            args.fit_meshes.as_deref(),
        )?)
    } else {
        None
    };
    let fit_value = fit
        .as_ref()
        .map(serde_json::to_value)
        .transpose()
        .context("cannot serialise the fit")?;
    let full = FullReport {
        report: &report,
        ort: &ort,
        hostile_load: hostile.as_ref(),
        fit: fit_value.as_ref(),
    };
    let json = serde_json::to_string_pretty(&full).context("cannot serialise the report")?;
    if let Some(out) = &args.out {
        std::fs::write(out, format!("{json}\n"))
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    if args.json {
        println!("{json}");
    } else {
        print!("{}", bench::render_table(&report));
        println!("{}", ort_line(&ort));
        if let Some(figures) = hostile {
            println!("hostile load (16 slow readers of 600-frame json): {figures}");
        }
        if let Some(fit) = &fit {
            print!("{}", fit_table(fit));
        }
    }
    Ok(())
}

/// The peer's line of the table.
fn ort_line(ort: &OrtKeys) -> String {
    let peer = &ort.ort_peer;
    match &ort.ort_decode_ms_per_frame {
        Some(ms) => {
            let cells: Vec<String> = ms
                .iter()
                .map(|(b, ms)| {
                    let ratio = peer.fc4dfs_over_ort.get(b).copied().unwrap_or(f64::NAN);
                    format!("batch {b}: {ms:.3} ms/frame (fc4dfs {ratio:.2}x)")
                })
                .collect();
            format!(
                "ONNX Runtime {} peer, {} threads: {}",
                peer.onnxruntime.as_deref().unwrap_or("?"),
                peer.threads,
                cells.join(", ")
            )
        }
        None => format!(
            "ONNX Runtime peer absent: {}",
            peer.reason.as_deref().unwrap_or("?")
        ),
    }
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

/// The fit section as table lines.
fn fit_table(fit: &fc4dfs::bench_fit::FitBench) -> String {
    let mut out = String::from("fit (any-topology neutral, median run):\n");
    for case in &fit.cases {
        let stages: Vec<String> = case
            .stages
            .iter()
            .map(|s| format!("{} {:.3}", s.stage, s.seconds))
            .collect();
        out += &format!(
            "  {} ({} vertices): {:.3} s [{}], residual {:.3} mm mean, {:.3} p95, coverage {:.2}\n",
            case.name,
            case.vertices,
            case.total_seconds,
            stages.join(", "),
            case.residual_mm_mean,
            case.residual_mm_p95,
            case.coverage
        );
    }
    out += &format!(
        "  server, same mesh twice ({} vertices): {:.3} s then {:.3} s, {} fit(s) run\n",
        fit.cache.vertices,
        fit.cache.first_request_seconds,
        fit.cache.second_request_seconds,
        fit.cache.fits_run
    );
    out
}

/// `--fit-only`: the fit section alone, as JSON or a table.
fn run_fit_only(args: &BenchArgs) -> anyhow::Result<()> {
    let generator = super::serve::load_generator(&args.bundle, args.decode_precision)?;
    let runs = if args.quick { 1 } else { 3 };
    let fit = fc4dfs::bench_fit::run(
        &args.face_model,
        generator,
        runs,
        args.fit_meshes.as_deref(),
    )?;
    let json = serde_json::to_string_pretty(&serde_json::json!({ "fit": fit }))
        .context("cannot serialise the fit")?;
    if let Some(out) = &args.out {
        std::fs::write(out, format!("{json}\n"))
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    if args.json {
        println!("{json}");
    } else {
        print!("{}", fit_table(&fit));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::DecodePrecision;
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        bench: BenchArgs,
    }

    #[test]
    fn the_bench_decodes_in_f16_unless_f32_is_asked_for() {
        let parse = |args: &[&str]| {
            Cli::try_parse_from(std::iter::once("bench").chain(args.iter().copied()))
                .map(|c| c.bench.decode_precision)
        };
        assert_eq!(parse(&[]).unwrap(), DecodePrecision::F16);
        let f32 = parse(&["--decode-precision", "f32"]).unwrap();
        assert_eq!(f32, DecodePrecision::F32);
        assert!(parse(&["--decode-precision", "f64"]).is_err());
    }
}
