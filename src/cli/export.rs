//! `fc4dfs export onnx`: the bundle's encoder, decoder and landmark step as ONNX graphs
//! (docs/onnx.md), optionally with Candle's reference outputs for `scripts/onnx_check.py`.

use anyhow::Context;
use clap::{Args, Subcommand};
use fc4dfs::bundle::model::ModelBundle;
use fc4dfs::export::onnx::{export_bundle, reference, write_prior_moved};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct ExportArgs {
    #[command(subcommand)]
    pub command: ExportCommand,
}

#[derive(Debug, Subcommand)]
pub enum ExportCommand {
    /// Three ONNX graphs (opset 17, weights embedded): encoder, decoder, FC-LSTM step.
    Onnx(OnnxArgs),
}

#[derive(Debug, Args)]
pub struct OnnxArgs {
    /// Model bundle directory.
    #[arg(long, env = "FC4DFS_BUNDLE", default_value = "models/default")]
    pub bundle: PathBuf,
    /// Output directory (created if missing; the three files are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write reference.safetensors: fixed inputs and Candle's outputs on them.
    #[arg(long)]
    pub with_reference: bool,
    /// A neutral mesh in template vertex order (OBJ or PLY): also write its transferred
    /// prior directions as `prior_moved.f32`, the decoder's `prior_moved_*` inputs for that face
    /// (bundles whose prior has a transferred share; docs/onnx.md).
    #[arg(long)]
    pub neutral: Option<PathBuf>,
}

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    match args.command {
        ExportCommand::Onnx(args) => onnx(args),
    }
}

fn onnx(args: OnnxArgs) -> anyhow::Result<()> {
    let bundle = ModelBundle::load(&args.bundle)
        .with_context(|| format!("cannot load the bundle {}", args.bundle.display()))?;
    let graphs = export_bundle(&bundle, &args.out)?;
    if args.with_reference {
        reference::write_reference(&bundle, &args.out)?;
    }
    if let Some(path) = &args.neutral {
        let mesh = fc4dfs::mesh::io::read_mesh(path)
            .with_context(|| format!("cannot read the neutral {}", path.display()))?;
        let out = args.out.join("prior_moved.f32");
        let [rows, cols] = write_prior_moved(&bundle, &mesh.vertices, &out)?;
        println!("{}: [{rows}, {cols}] f32", out.display());
    }
    for g in &graphs {
        let ops: Vec<&str> = g.ops.iter().map(String::as_str).collect();
        println!(
            "{}: {} bytes, {} nodes, {} initializers, ops {}",
            args.out.join(&g.file).display(),
            g.bytes,
            g.nodes,
            g.initializers,
            ops.join(" ")
        );
    }
    if args.with_reference {
        println!("{}", args.out.join(reference::REFERENCE_FILE).display());
    }
    Ok(())
}
