//! `fc4dfs generate`: offline generation through the same pipeline as the server, to OBJ
//! frames, GLB, NDJSON or FC4D.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};

use fc4dfs::core::{Frame, GenerateParams, Generator, OutputKind, Profile, RequestSpec};
use fc4dfs::export::{SequenceHeader, fc4d, glb, ndjson, obj_dir, output_kind_name};
use fc4dfs::pipeline::BundleGenerator;

/// Output formats of `generate`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    #[value(name = "obj-dir")]
    ObjDir,
    Glb,
    Ndjson,
    Fc4d,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ProfileArg {
    Return,
    Hold,
}

/// `fc4dfs generate`.
#[derive(Debug, Args)]
pub struct GenerateArgs {
    /// Expression label (see `GET /v1/model` or the bundle's manifest).
    #[arg(long, env = "FC4DFS_LABEL")]
    pub label: String,
    #[arg(long, value_enum, default_value = "return", env = "FC4DFS_PROFILE")]
    pub profile: ProfileArg,
    /// Number of frames (frame 0 is the neutral).
    #[arg(long, env = "FC4DFS_FRAMES", conflicts_with = "duration")]
    pub frames: Option<usize>,
    /// Duration in seconds: round(duration * fps) + 1 frames.
    #[arg(long, env = "FC4DFS_DURATION")]
    pub duration: Option<f32>,
    #[arg(long, default_value_t = 30.0, env = "FC4DFS_FPS")]
    pub fps: f32,
    /// Neutral mesh (OBJ/PLY in template vertex order, bundle units); omitted: the template.
    #[arg(long, env = "FC4DFS_NEUTRAL")]
    pub neutral: Option<PathBuf>,
    #[arg(long, default_value_t = 1.0, env = "FC4DFS_INTENSITY")]
    pub intensity: f32,
    /// Write displacements from the neutral instead of positions (ndjson, fc4d).
    #[arg(long, env = "FC4DFS_DISPLACEMENTS")]
    pub displacements: bool,
    /// Include the 68 landmarks per frame (ndjson, fc4d).
    #[arg(long, env = "FC4DFS_INCLUDE_LANDMARKS")]
    pub include_landmarks: bool,
    #[arg(long, env = "FC4DFS_OUT")]
    pub out: PathBuf,
    /// Output format; default from the extension of --out (.glb, .ndjson, .fc4d), else obj-dir.
    #[arg(long, value_enum, env = "FC4DFS_FORMAT")]
    pub format: Option<FormatArg>,
    /// Model bundle directory.
    #[arg(long, default_value = "models/default", env = "FC4DFS_MODEL")]
    pub model: PathBuf,
}

fn format_of(args: &GenerateArgs) -> FormatArg {
    args.format
        .unwrap_or_else(|| match args.out.extension().and_then(|e| e.to_str()) {
            Some("glb") => FormatArg::Glb,
            Some("ndjson") => FormatArg::Ndjson,
            Some("fc4d") => FormatArg::Fc4d,
            _ => FormatArg::ObjDir,
        })
}

/// Runs `fc4dfs generate`.
pub fn run(args: GenerateArgs) -> anyhow::Result<()> {
    let generator = BundleGenerator::load(&args.model)
        .map_err(|e| anyhow::anyhow!("model bundle {} refused: {e}", args.model.display()))?;
    let format = format_of(&args);
    let neutral = match &args.neutral {
        Some(path) => Some(fc4dfs::mesh::read_mesh(path)?.vertices),
        None => None,
    };
    let output = if args.displacements && matches!(format, FormatArg::Ndjson | FormatArg::Fc4d) {
        OutputKind::Displacements
    } else {
        OutputKind::Positions
    };
    let spec = RequestSpec {
        label: args.label.clone(),
        profile: Some(match args.profile {
            ProfileArg::Return => Profile::Return,
            ProfileArg::Hold => Profile::Hold,
        }),
        frames: args.frames,
        duration: args.duration,
        fps: Some(args.fps),
        neutral,
        intensity: Some(args.intensity),
        output: Some(output),
        include_landmarks: args.include_landmarks,
    };
    // The generation core's one validation, as the server's: same limits, same messages.
    let params = fc4dfs::core::resolve(spec, generator.info(), generator.template(), usize::MAX)?;
    generator.validate(&params)?;
    let started = std::time::Instant::now();
    let frames = generator.generate_all(&params)?;
    let base: Vec<[f32; 3]> = params
        .neutral
        .clone()
        .unwrap_or_else(|| generator.template().vertices.clone());
    write_output(&generator, &params, &base, &frames, format, &args.out)?;
    tracing::info!(
        frames = frames.len(),
        seconds = started.elapsed().as_secs_f64(),
        out = %args.out.display(),
        "generated"
    );
    Ok(())
}

fn write_output(
    generator: &BundleGenerator,
    params: &GenerateParams,
    neutral: &[[f32; 3]],
    frames: &[Frame],
    format: FormatArg,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let info = generator.info();
    let faces = &generator.template().faces;
    let header = SequenceHeader {
        model: info.name.clone(),
        label: params.label.clone(),
        profile: params.profile.as_str().to_string(),
        frames: frames.len(),
        fps: params.fps,
        vertex_count: info.vertex_count,
        landmark_count: if params.include_landmarks {
            info.landmark_count
        } else {
            0
        },
        output: output_kind_name(params.output).to_string(),
        units: info.units.clone(),
    };
    let create =
        || std::fs::File::create(out).with_context(|| format!("cannot create {}", out.display()));
    match format {
        FormatArg::ObjDir => {
            obj_dir::write_obj_dir(out, neutral, faces, frames, params.output)?;
        }
        FormatArg::Glb => {
            let bytes = glb::write_glb(&glb::GlbInput {
                name: &params.label,
                neutral,
                faces,
                frames,
                output: params.output,
                fps: params.fps,
                interpolation: glb::Interpolation::Linear,
            })?;
            std::fs::write(out, bytes)
                .with_context(|| format!("cannot write {}", out.display()))?;
        }
        FormatArg::Ndjson => {
            let file = std::io::BufWriter::new(create()?);
            let mut w = ndjson::NdjsonWriter::new(file, &header)?;
            for f in frames {
                w.write_frame(f)?;
            }
            w.finish()?.flush()?;
        }
        FormatArg::Fc4d => {
            let h = fc4d::Fc4dHeader::new(
                info.vertex_count as u32,
                params
                    .include_landmarks
                    .then_some(info.landmark_count as u32),
                frames.len() as u32,
                params.fps,
                params.output,
                false,
            );
            let mut w = fc4d::Fc4dWriter::new(std::io::BufWriter::new(create()?), h)?;
            for f in frames {
                w.write_frame(f)?;
            }
            w.finish()?.flush()?;
        }
    }
    Ok(())
}
