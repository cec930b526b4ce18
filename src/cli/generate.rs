//! `fc4dfs generate`: offline generation through the same pipeline as the server, to OBJ
//! frames, GLB, NDJSON or FC4D, or as ARKit-52 curves (`arkit` JSON, Live Link Face CSV, a GLB of
//! the neutral's 52 ARKit morph targets with `--rig arkit`).

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};

use fc4dfs::arkit::ARKIT_NAMES;
use fc4dfs::core::{Frame, GenerateParams, Generator, OutputKind, Profile, RequestSpec, RigFrame};
use fc4dfs::export::arkit::{self, ArkitDocument, CurveHeader, live_link_csv};
use fc4dfs::export::{SequenceHeader, fc4d, glb, ndjson, obj_dir, output_kind_name};
use fc4dfs::fit::{Fit, FitOptions};
use fc4dfs::mesh::Mesh;
use fc4dfs::pipeline::BundleGenerator;

/// Output formats of `generate`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    #[value(name = "obj-dir")]
    ObjDir,
    Glb,
    Ndjson,
    Fc4d,
    /// ARKit-52 curves, one JSON document.
    Arkit,
    /// Live Link Face's CSV of the ARKit curves (Unreal's Live Link Face import).
    #[value(name = "livelink-csv")]
    LivelinkCsv,
}

/// What the frames are delivered as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RigArg {
    Vertex,
    Arkit,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ProfileArg {
    Return,
    Hold,
}

/// `fc4dfs generate`.
#[derive(Debug, Args)]
pub struct GenerateArgs {
    /// Expression label (see `GET /v1/model` or the bundle's manifest), or a mix of labels with
    /// weights summing to 1: `happy=0.6,surprise=0.4`.
    #[arg(long, env = "FC4DFS_LABEL")]
    pub label: String,
    /// When the apex comes: `onset,apex,offset` fractions summing to 1 (offset 0 for `hold`);
    /// default: the training mean, or a seeded draw with --seed.
    #[arg(long, env = "FC4DFS_TIMING", value_parser = parse_timing)]
    pub timing: Option<fc4dfs::core::Timing>,
    /// -1..1: > 0 weakens the left side by this fraction, < 0 the right side.
    #[arg(long, env = "FC4DFS_ASYMMETRY", allow_hyphen_values = true)]
    pub asymmetry: Option<f32>,
    /// Draw the controls not given from the training distribution with this seed.
    #[arg(long, env = "FC4DFS_SEED")]
    pub seed: Option<u64>,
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
    /// Neutral mesh: OBJ/PLY in template vertex order (bundle units), or a face mesh of any
    /// topology, units and frame (OBJ, PLY, GLB), which is fitted first (docs/fitting.md) and
    /// answered in its own topology; omitted: the template.
    #[arg(long, env = "FC4DFS_NEUTRAL")]
    pub neutral: Option<PathBuf>,
    /// 68 landmarks of an any-topology neutral (see `fc4dfs fit --landmarks`).
    #[arg(long, env = "FC4DFS_LANDMARKS", requires = "neutral")]
    pub landmarks: Option<PathBuf>,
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
    /// Output format; default from the extension of --out (.glb, .ndjson, .fc4d, .csv), else obj-dir.
    #[arg(long, value_enum, env = "FC4DFS_FORMAT")]
    pub format: Option<FormatArg>,
    /// `arkit`: a GLB of the neutral's 52 ARKit morph targets and their weight curves (glb), or
    /// the curves as NDJSON lines (ndjson); `arkit` and `livelink-csv` imply it.
    #[arg(long, value_enum, default_value = "vertex", env = "FC4DFS_RIG")]
    pub rig: RigArg,
    /// Model bundle directory.
    #[arg(long, default_value = "models/default", env = "FC4DFS_MODEL")]
    pub model: PathBuf,
    /// The copies the decoder streams its linear prior and landmark MLP from: f16 (the
    /// default, half the bytes) or f32 (the stored weights as they are).
    #[arg(long, value_enum, default_value_t, env = "FC4DFS_DECODE_PRECISION")]
    pub decode_precision: super::DecodePrecision,
    #[command(flatten)]
    pub fit: super::fit::FitSource,
}

/// A neutral of another topology: its mesh and its fit.
struct Retarget {
    mesh: Mesh,
    fit: Fit,
}

/// Template-order neutral vertices to generate with, and the fit when the mesh was another topology.
type NeutralOf = (Option<Vec<[f32; 3]>>, Option<Retarget>);

/// The neutral of `--neutral`: template-order vertices as they are, anything else fitted.
fn neutral_of(args: &GenerateArgs, generator: &BundleGenerator) -> anyhow::Result<NeutralOf> {
    let Some(path) = &args.neutral else {
        return Ok((None, None));
    };
    let mesh = super::fit::read_mesh_file(path, args.fit.limits())?;
    let template = generator.template();
    if args.landmarks.is_none() && mesh.faces == template.faces {
        return Ok((Some(mesh.vertices), None));
    }
    let region = generator.bundle().manifest.topology.region.clone();
    let model = super::fit::load_fit_model(&args.fit.face_model, &region, template)?;
    let landmarks = match &args.landmarks {
        Some(p) => Some(super::fit::read_landmarks(p, &mesh, model.landmarks.len())?),
        None => None,
    };
    let fit = fc4dfs::fit::fit(&model, &mesh, landmarks.as_deref(), &FitOptions::default())?;
    tracing::info!(
        residual_mm_mean = fit.report.residual_mm_mean,
        coverage = fit.report.coverage,
        "neutral fitted"
    );
    Ok((Some(fit.neutral.clone()), Some(Retarget { mesh, fit })))
}

fn format_of(args: &GenerateArgs) -> FormatArg {
    args.format
        .unwrap_or_else(|| match args.out.extension().and_then(|e| e.to_str()) {
            Some("glb") => FormatArg::Glb,
            Some("ndjson") => FormatArg::Ndjson,
            Some("fc4d") => FormatArg::Fc4d,
            Some("csv") => FormatArg::LivelinkCsv,
            _ => FormatArg::ObjDir,
        })
}

/// Runs `fc4dfs generate`.
pub fn run(args: GenerateArgs) -> anyhow::Result<()> {
    let generator = super::load_bundle_generator(&args.model, args.decode_precision)?;
    let format = format_of(&args);
    let (neutral, retarget) = neutral_of(&args, &generator)?;
    let curves =
        args.rig == RigArg::Arkit || matches!(format, FormatArg::Arkit | FormatArg::LivelinkCsv);
    if curves && matches!(format, FormatArg::ObjDir | FormatArg::Fc4d) {
        anyhow::bail!(
            "--rig arkit works with --format glb, ndjson, arkit or livelink-csv, not {format:?}"
        );
    }
    let output = if curves
        || (args.displacements && matches!(format, FormatArg::Ndjson | FormatArg::Fc4d))
    {
        OutputKind::Displacements
    } else {
        OutputKind::Positions
    };
    let (label, mix) = parse_label_arg(&args.label)?;
    let spec = RequestSpec {
        label,
        controls: fc4dfs::core::ControlParams {
            mix,
            timing: args.timing,
            asymmetry: args.asymmetry,
            seed: args.seed,
        },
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
    let frame_count = frames.len();
    let base: Vec<[f32; 3]> = params
        .neutral
        .clone()
        .unwrap_or_else(|| generator.template().vertices.clone());
    if curves {
        write_curves(
            &generator,
            &params,
            &base,
            &frames,
            format,
            &args.out,
            retarget.as_ref(),
        )?;
    } else {
        let (frames, base, faces) = match &retarget {
            Some(r) => (
                frames
                    .iter()
                    .map(|f| r.fit.carry_frame(&r.mesh.vertices, f, params.output))
                    .collect(),
                r.mesh.vertices.clone(),
                r.mesh.faces.clone(),
            ),
            None => (frames, base, generator.template().faces.clone()),
        };
        let mesh = Mesh::new(base, faces);
        write_output(&generator, &params, &mesh, &frames, format, &args.out)?;
    }
    tracing::info!(
        frames = frame_count,
        seconds = started.elapsed().as_secs_f64(),
        out = %args.out.display(),
        "generated"
    );
    Ok(())
}

/// The ARKit curve outputs: solve every frame's displacement on the neutral's rig, then write.
fn write_curves(
    generator: &BundleGenerator,
    params: &GenerateParams,
    neutral: &[[f32; 3]],
    frames: &[Frame],
    format: FormatArg,
    out: &std::path::Path,
    retarget: Option<&Retarget>,
) -> anyhow::Result<()> {
    let basis = generator.arkit().ok_or_else(|| {
        anyhow::anyhow!("this bundle has no ARKit basis (arkit_basis.safetensors); rebuild it with `fc4dfs template build`")
    })?;
    let started = std::time::Instant::now();
    let rig = basis.rig_for(neutral)?;
    let basis_seconds = started.elapsed().as_secs_f64();
    let displacements: Vec<&[[f32; 3]]> = frames.iter().map(|f| f.values.as_slice()).collect();
    let started = std::time::Instant::now();
    let solved: Vec<RigFrame> = rig
        .solve_sequence(&displacements)?
        .into_iter()
        .map(|f| RigFrame {
            weights: f.weights,
            residual_mm: f.residual_mm,
        })
        .collect();
    let residuals: Vec<f32> = solved.iter().map(|f| f.residual_mm).collect();
    tracing::info!(
        basis_seconds,
        solve_seconds = started.elapsed().as_secs_f64(),
        residual_mm_mean = residuals.iter().sum::<f32>() / residuals.len().max(1) as f32,
        residual_mm_max = residuals.iter().copied().fold(0.0f32, f32::max),
        "ARKit curves solved"
    );
    let info = generator.info();
    let header = CurveHeader {
        rig: "arkit".into(),
        model: info.name.clone(),
        label: params.label_text(),
        profile: params.profile.as_str().to_string(),
        fps: params.fps,
        names: ARKIT_NAMES.iter().map(|n| n.to_string()).collect(),
    };
    let write = |bytes: &[u8]| {
        std::fs::write(out, bytes).with_context(|| format!("cannot write {}", out.display()))
    };
    match format {
        FormatArg::Arkit => write(&serde_json::to_vec(&ArkitDocument::new(header, &solved))?)?,
        FormatArg::LivelinkCsv => {
            write(live_link_csv(&ARKIT_NAMES, params.fps, &solved)?.as_bytes())?
        }
        FormatArg::Ndjson => {
            let mut text = arkit::header_line(&header)?;
            for (i, f) in solved.iter().enumerate() {
                text.extend(arkit::frame_line(i, params.fps, f)?);
            }
            text.extend(ndjson::done_line(solved.len()));
            write(&text)?
        }
        FormatArg::Glb => {
            let mut targets = rig.shapes();
            let (mut neutral, mut faces) = (neutral, &generator.template().faces);
            if let Some(r) = retarget {
                targets = targets
                    .iter()
                    .map(|t| r.fit.correspondence.carry(t))
                    .collect();
                (neutral, faces) = (&r.mesh.vertices, &r.mesh.faces);
            }
            let weights: Vec<Vec<f32>> = solved.iter().map(|f| f.weights.clone()).collect();
            let bytes = glb::write_rig_glb(&glb::RigGlbInput {
                name: &params.label,
                neutral,
                faces,
                target_names: &ARKIT_NAMES,
                targets: &targets,
                weights: &weights,
                fps: params.fps,
                interpolation: glb::Interpolation::Linear,
            })?;
            write(&bytes)?
        }
        FormatArg::ObjDir | FormatArg::Fc4d => {
            anyhow::bail!("{format:?} carries vertex data only")
        }
    }
    Ok(())
}

/// Vertex outputs on `mesh` (the neutral and the faces of the frames' topology).
fn write_output(
    generator: &BundleGenerator,
    params: &GenerateParams,
    mesh: &Mesh,
    frames: &[Frame],
    format: FormatArg,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let info = generator.info();
    let (neutral, faces) = (mesh.vertices.as_slice(), &mesh.faces);
    let header = SequenceHeader {
        model: info.name.clone(),
        label: params.label_text(),
        profile: params.profile.as_str().to_string(),
        frames: frames.len(),
        fps: params.fps,
        vertex_count: mesh.vertices.len(),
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
                mesh.vertices.len() as u32,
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
        FormatArg::Arkit | FormatArg::LivelinkCsv => {
            anyhow::bail!("{format:?} is an ARKit curve format")
        }
    }
    Ok(())
}

/// `onset,apex,offset`.
fn parse_timing(text: &str) -> Result<fc4dfs::core::Timing, String> {
    let parts: Vec<f32> = text
        .split(',')
        .map(|p| p.trim().parse::<f32>().map_err(|e| format!("`{p}`: {e}")))
        .collect::<Result<_, _>>()?;
    match parts.as_slice() {
        [onset, apex, offset] => Ok(fc4dfs::core::Timing {
            onset: *onset,
            apex: *apex,
            offset: *offset,
        }),
        _ => Err(format!("expected onset,apex,offset, got `{text}`")),
    }
}

/// `--label NAME` or `--label a=0.6,b=0.4`: the label to report (the heaviest) and the mix.
fn parse_label_arg(text: &str) -> anyhow::Result<(String, Option<fc4dfs::core::LabelMix>)> {
    if !text.contains('=') {
        return Ok((text.to_string(), None));
    }
    let mut mix = Vec::new();
    for part in text.split(',') {
        let (name, w) = part
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("--label: `{part}` is not name=weight"))?;
        let w: f32 = w
            .trim()
            .parse()
            .map_err(|e| anyhow::anyhow!("--label: the weight of `{name}`: {e}"))?;
        mix.push((name.trim().to_string(), w));
    }
    let heaviest = fc4dfs::core::heaviest_label(&mix).unwrap_or_default();
    Ok((heaviest, Some(mix)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_arg_is_a_name_or_a_mix_whose_heaviest_label_names_it() {
        assert_eq!(parse_label_arg("happy").unwrap(), ("happy".into(), None));
        let (name, mix) = parse_label_arg("happy=0.4, surprise=0.6").unwrap();
        assert_eq!(name, "surprise");
        assert_eq!(
            mix,
            Some(vec![("happy".into(), 0.4), ("surprise".into(), 0.6)])
        );
        let err = parse_label_arg("happy=0.5,sad").unwrap_err().to_string();
        assert!(err.contains("`sad` is not name=weight"), "{err}");
        let err = parse_label_arg("happy=lots").unwrap_err().to_string();
        assert!(err.contains("the weight of `happy`"), "{err}");
    }

    #[test]
    fn timing_arg_takes_three_fractions() {
        let t = parse_timing("0.3, 0.2,0.5").unwrap();
        assert_eq!((t.onset, t.apex, t.offset), (0.3, 0.2, 0.5));
        assert!(
            parse_timing("0.3,0.7")
                .unwrap_err()
                .contains("onset,apex,offset")
        );
        assert!(parse_timing("0.3,x,0.7").unwrap_err().contains("`x`"));
    }
}
