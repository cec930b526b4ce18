//! `fc4dfs fit`: fit the template to a user's face mesh of any topology (OBJ, PLY, GLB) and
//! write the fitted neutral, the correspondence, the fit report and a picture of the user's
//! mesh coloured by its distance to the fit. Also the face model loading that `generate` and
//! `serve` share for the same fit.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;

use fc4dfs::face_model::{FaceModel, Region};
use fc4dfs::fit::{Fit, FitModel, FitOptions, InputLimits, Landmarks, MeshFormat, fit};
use fc4dfs::mesh::Mesh;
use fc4dfs::mesh::obj::write_obj;
use fc4dfs::render::{heat_color, render_colored, save_png};

/// Where the fit's template comes from, and the input limits (shared by `fit`, `generate`, `serve`).
#[derive(Debug, Args, Clone)]
pub struct FitSource {
    /// The ICT face model whose identity modes the fit uses (its region must be the bundle's).
    #[arg(long, env = "FC4DFS_FACE_MODEL", default_value = fc4dfs::DEFAULT_FACE_MODEL)]
    pub face_model: PathBuf,
    /// Most vertices of a user's mesh.
    #[arg(long, default_value_t = 500_000, env = "FC4DFS_FIT_MAX_VERTICES")]
    pub fit_max_vertices: usize,
    /// Most triangles of a user's mesh.
    #[arg(long, default_value_t = 1_000_000, env = "FC4DFS_FIT_MAX_FACES")]
    pub fit_max_faces: usize,
}

impl FitSource {
    pub fn limits(&self) -> InputLimits {
        InputLimits {
            max_vertices: self.fit_max_vertices,
            max_faces: self.fit_max_faces,
        }
    }
}

/// `fc4dfs fit`.
#[derive(Debug, Args)]
pub struct FitArgs {
    /// The user's neutral face mesh: .obj, .ply or .glb (its first mesh primitive).
    #[arg(long, env = "FC4DFS_FIT_MESH")]
    pub mesh: PathBuf,
    /// 68 landmarks (iBUG-68 order), JSON: `[[x, y, z], ...]` in the mesh's frame, or `[i, ...]`
    /// vertex ids into the mesh.
    #[arg(long, env = "FC4DFS_FIT_LANDMARKS")]
    pub landmarks: Option<PathBuf>,
    /// Output directory.
    #[arg(long, env = "FC4DFS_OUT")]
    pub out: PathBuf,
    /// The model bundle whose template is fitted.
    #[arg(long, default_value = "models/default", env = "FC4DFS_MODEL")]
    pub model: PathBuf,
    #[command(flatten)]
    pub source: FitSource,
}

/// The fit model of a bundle's template: the face model on the bundle's region, checked to be
/// that template vertex for vertex.
pub fn load_fit_model(
    face_model: &Path,
    region: &str,
    template: &Mesh,
) -> anyhow::Result<FitModel> {
    let region = match region {
        "narrow" => Region::Narrow,
        "full" => Region::Full,
        other => anyhow::bail!("the bundle's region `{other}` is not a face-model region"),
    };
    let model = FaceModel::load(face_model, region)
        .with_context(|| "the fit needs the ICT face model's identity modes (--face-model)")?;
    let same = model.neutral.vertices.len() == template.vertices.len()
        && model
            .neutral
            .vertices
            .iter()
            .zip(&template.vertices)
            .all(|(a, b)| (0..3).all(|k| (a[k] - b[k]).abs() <= 1e-4));
    if !same {
        anyhow::bail!(
            "{}: its {} neutral is not the bundle's template",
            face_model.display(),
            region.as_str()
        );
    }
    Ok(FitModel::from_face_model(&model)?)
}

/// Read a user's mesh file by extension, within the limits.
pub fn read_mesh_file(path: &Path, limits: InputLimits) -> anyhow::Result<Mesh> {
    let format = MeshFormat::from_path(path)
        .ok_or_else(|| anyhow::anyhow!("{}: expected a .obj, .ply or .glb mesh", path.display()))?;
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(fc4dfs::fit::read_user_mesh(
        &bytes,
        format,
        &path.display().to_string(),
        limits,
    )?)
}

/// Read a landmark file (JSON) and resolve it on `mesh`.
pub fn read_landmarks(path: &Path, mesh: &Mesh, count: usize) -> anyhow::Result<Vec<[f32; 3]>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let landmarks: Landmarks =
        fc4dfs::fit::parse_landmarks(&value).with_context(|| format!("{}", path.display()))?;
    landmarks
        .resolve(mesh, count)
        .with_context(|| format!("{}", path.display()))
}

/// Runs `fc4dfs fit`.
pub fn run(args: FitArgs) -> anyhow::Result<()> {
    let manifest = fc4dfs::bundle::manifest::Manifest::load(&args.model.join("manifest.json"))?;
    let topology =
        fc4dfs::bundle::topology::Topology::load(&args.model.join(&manifest.topology.file))?;
    let model = load_fit_model(
        &args.source.face_model,
        &manifest.topology.region,
        &topology.template,
    )?;
    let mesh = read_mesh_file(&args.mesh, args.source.limits())?;
    let landmarks = match &args.landmarks {
        Some(p) => Some(read_landmarks(p, &mesh, model.landmarks.len())?),
        None => None,
    };
    let result = fit(&model, &mesh, landmarks.as_deref(), &FitOptions::default())?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    write_outputs(&args.out, &model, &mesh, &result)?;
    tracing::info!(
        residual_mm_mean = result.report.residual_mm_mean,
        residual_mm_p95 = result.report.residual_mm_p95,
        coverage = result.report.coverage,
        out = %args.out.display(),
        "fitted"
    );
    Ok(())
}

/// `fitted.obj` (user frame), `fitted_template.obj` (template order, model frame: a neutral
/// for `generate --neutral`), `correspondence.json`, `report.json` and `distance.png`.
fn write_outputs(out: &Path, model: &FitModel, mesh: &Mesh, result: &Fit) -> anyhow::Result<()> {
    let faces = model.template.faces.clone();
    write_obj(
        &out.join("fitted.obj"),
        &Mesh::new(result.neutral_in_user_frame(), faces.clone()),
    )?;
    write_obj(
        &out.join("fitted_template.obj"),
        &Mesh::new(result.neutral.clone(), faces),
    )?;
    let links: Vec<serde_json::Value> = result
        .correspondence
        .links
        .iter()
        .map(|l| {
            serde_json::json!([
                l.triangle,
                l.barycentric[0],
                l.barycentric[1],
                l.barycentric[2],
                l.weight
            ])
        })
        .collect();
    let correspondence = serde_json::json!({
        "to_user": result.to_user,
        "links": "per user vertex: [template triangle, 3 barycentric weights, weight]",
        "vertices": links,
    });
    fc4dfs::files::write_json(&out.join("correspondence.json"), &correspondence)?;
    let report = serde_json::json!({
        "report": result.report,
        "to_user": result.to_user,
        "identity_coefficients": result.coefficients,
    });
    fc4dfs::files::write_json(&out.join("report.json"), &report)?;
    let colors: Vec<[u8; 3]> = result
        .correspondence
        .links
        .iter()
        .map(|l| heat_color(f64::from(l.distance) as f32 * model.mm_per_unit as f32 / 5.0))
        .collect();
    let frontal = Mesh::new(
        mesh.vertices
            .iter()
            .map(|v| result.to_user.invert(v.map(f64::from)).map(|x| x as f32))
            .collect(),
        mesh.faces.clone(),
    );
    save_png(
        &render_colored(&frontal, &colors, 512, 512)?,
        &out.join("distance.png"),
    )?;
    Ok(())
}
