//! Fitting the template to a user's neutral face mesh of any topology, and carrying the
//! animation back (`docs/fitting.md`).
//!
//! A fit is, in order: a similarity transform (Umeyama on 68 landmarks when given, else the best
//! of several upright, forward-facing candidates after a few ICP steps, refined by point-to-plane
//! steps: `similarity`), the ICT identity coefficients by regularised least squares on closest
//! points (`identity`), and a non-rigid ICP with a falling stiffness (`nicp`). Pairs come from a
//! bounding-volume hierarchy of the user surface's triangles and are rejected by distance, normal angle and border (`closest`), so that the neck, the
//! back of the head, eyes and teeth do not pull the face. The result links each user vertex to
//! the fitted template (`carry`). A mesh that fits no face is a [`FitError::PoorFit`].

pub mod carry;
pub mod closest;
pub mod identity;
pub mod input;
pub mod nicp;
pub mod similarity;
pub mod synthetic;

pub use carry::{Correspondence, Falloff, Link};
pub use input::{InputLimits, Landmarks, MeshFormat, UserMesh, parse_landmarks, read_user_mesh};
pub use similarity::Similarity;

use crate::core::{Frame, OutputKind};
use crate::face_model::FaceModel;
use crate::mesh::Mesh;
use crate::mesh::vec3::bounds;
use closest::{Pair, Rejection, Surface, match_points, vertex_normals};
use identity::IdentityModes;
use nicp::{NicpSystem, Step};
use std::time::Instant;

/// Why a fit failed or was refused.
#[derive(Debug, Clone, thiserror::Error)]
pub enum FitError {
    #[error("the mesh cannot be fitted: {0}")]
    BadMesh(String),
    #[error("landmarks: {0}")]
    Landmarks(String),
    /// The mesh does not fit a face well enough to animate it.
    #[error(
        "the mesh does not fit a face: residual {residual_mm_mean:.2} mm mean, {residual_mm_p95:.2} mm p95, coverage {:.0}% of the template (need at most {max_mean_mm} mm mean and {:.0}% coverage); {hint}",
        coverage * 100.0,
        min_coverage * 100.0
    )]
    PoorFit {
        residual_mm_mean: f64,
        residual_mm_p95: f64,
        coverage: f64,
        max_mean_mm: f64,
        min_coverage: f64,
        hint: String,
    },
    #[error("fit failed: {0}")]
    Internal(String),
}

/// The template a fit deforms: its mesh and landmark vertices, the identity modes, the NICP
/// system (made once), in the model's units.
pub struct FitModel {
    pub template: Mesh,
    pub landmarks: Vec<u32>,
    /// Millimetres per model unit (10 for `cm`).
    pub mm_per_unit: f64,
    identity: IdentityModes,
    nicp: NicpSystem,
}

impl std::fmt::Debug for FitModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FitModel")
            .field("vertices", &self.template.vertices.len())
            .field("modes", &self.identity.mode_count())
            .finish()
    }
}

/// Millimetres per unit of a units name (`mm`, `cm`, `m`), if known.
pub fn mm_per_unit(units: &str) -> Option<f64> {
    match units {
        "mm" => Some(1.0),
        "cm" => Some(10.0),
        "m" => Some(1000.0),
        _ => None,
    }
}

impl FitModel {
    /// The template, its 68 landmark vertices and `modes[k][i]` (identity mode k's offset of
    /// vertex i), in units of `mm_per_unit` millimetres.
    pub fn new(
        template: Mesh,
        landmarks: Vec<u32>,
        modes: &[Vec<[f32; 3]>],
        mm_per_unit: f64,
    ) -> Result<Self, FitError> {
        let n = template.vertices.len();
        if let Some(bad) = modes.iter().position(|m| m.len() != n) {
            return Err(FitError::Internal(format!(
                "identity mode {bad} has {} offsets for a {n}-vertex template",
                modes[bad].len()
            )));
        }
        if landmarks.iter().any(|&l| l as usize >= n) || template.faces.is_empty() {
            return Err(FitError::Internal(
                "template landmarks out of range or no faces".into(),
            ));
        }
        let nicp =
            NicpSystem::new(n, &template.faces).map_err(|e| FitError::Internal(e.to_string()))?;
        Ok(Self {
            identity: IdentityModes::new(&template.vertices, modes),
            nicp,
            template,
            landmarks,
            mm_per_unit,
        })
    }

    /// The face model's neutral, landmarks and identity modes (the region it was loaded with).
    pub fn from_face_model(model: &FaceModel) -> Result<Self, FitError> {
        let mm = mm_per_unit(&model.units).ok_or_else(|| {
            FitError::Internal(format!("face model units `{}` unknown", model.units))
        })?;
        Self::new(
            model.neutral.clone(),
            model.landmarks.clone(),
            &model.identity_basis,
            mm,
        )
    }
}

/// Thresholds of a fit, in millimetres of the model's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitOptions {
    /// Refuse above this mean residual (after the identity stage and after NICP).
    pub max_mean_mm: f64,
    /// Refuse below this fraction of template vertices with a kept pair.
    pub min_coverage: f64,
    /// Smallest cosine between matched normals.
    pub min_normal_cos: f64,
    /// Weight falls off from this distance to the fitted face...
    pub falloff_inner_mm: f64,
    /// ... to 0 here.
    pub falloff_outer_mm: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            max_mean_mm: 2.0,
            min_coverage: 0.5,
            min_normal_cos: 0.5,
            falloff_inner_mm: 2.0,
            falloff_outer_mm: 12.0,
        }
    }
}

/// Time spent in one stage.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageTime {
    pub stage: String,
    pub seconds: f64,
}

/// What a fit measured.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FitReport {
    /// Distance of the fitted template's vertices to the user surface (kept pairs), mm.
    pub residual_mm_mean: f64,
    pub residual_mm_p95: f64,
    /// Fraction of template vertices with a kept pair.
    pub coverage: f64,
    /// The same after the identity stage (before NICP).
    pub identity_residual_mm_mean: f64,
    pub identity_coverage: f64,
    pub landmarks: bool,
    pub user_vertices: usize,
    pub user_faces: usize,
    /// User vertices that the animation reaches (weight > 0).
    pub carried_vertices: usize,
    /// User units per model unit.
    pub scale: f64,
    pub stages: Vec<StageTime>,
}

/// A fit: the fitted neutral (template order, model frame and units), the map to the user's
/// frame, the identity coefficients, the correspondence and the report.
#[derive(Debug, Clone)]
pub struct Fit {
    pub neutral: Vec<[f32; 3]>,
    pub to_user: Similarity,
    pub coefficients: Vec<f64>,
    pub correspondence: Correspondence,
    pub report: FitReport,
}

impl Fit {
    /// A frame generated on the fitted neutral (positions, or displacements from it) in the
    /// user's topology, frame and units: `user` is the user mesh's neutral vertices.
    pub fn carry_frame(&self, user: &[[f32; 3]], frame: &Frame, output: OutputKind) -> Frame {
        let values = match output {
            OutputKind::Displacements => self.correspondence.carry(&frame.values),
            OutputKind::Positions => {
                let d: Vec<[f32; 3]> = frame
                    .values
                    .iter()
                    .zip(&self.neutral)
                    .map(|(p, n)| std::array::from_fn(|k| p[k] - n[k]))
                    .collect();
                self.correspondence
                    .carry(&d)
                    .iter()
                    .zip(user)
                    .map(|(d, u)| std::array::from_fn(|k| u[k] + d[k]))
                    .collect()
            }
        };
        let landmarks = frame.landmarks.as_ref().map(|l| {
            l.iter()
                .map(|p| self.to_user.apply(p.map(f64::from)).map(|x| x as f32))
                .collect()
        });
        Frame {
            index: frame.index,
            time: frame.time,
            values,
            landmarks,
        }
    }

    /// The fitted neutral in the user's frame and units.
    pub fn neutral_in_user_frame(&self) -> Vec<[f32; 3]> {
        self.neutral
            .iter()
            .map(|p| self.to_user.apply(p.map(f64::from)).map(|x| x as f32))
            .collect()
    }
}

/// Fit `model` to `mesh` (user frame), with optional landmark points in the user frame.
pub fn fit(
    model: &FitModel,
    mesh: &Mesh,
    landmarks: Option<&[[f32; 3]]>,
    options: &FitOptions,
) -> Result<Fit, FitError> {
    let mut clock = Clock::start();
    check_mesh(mesh)?;
    if let Some(l) = landmarks
        && l.len() != model.landmarks.len()
    {
        return Err(FitError::Landmarks(format!(
            "{} landmarks given, the template has {}",
            l.len(),
            model.landmarks.len()
        )));
    }
    let surface = Surface::new(mesh).map_err(|e| FitError::BadMesh(e.to_string()))?;
    clock.lap("index");
    let fitter = Fitter {
        model,
        surface: &surface,
        landmarks: landmarks.map(|l| l.iter().map(|p| p.map(f64::from)).collect()),
        options,
        unit: 1.0 / model.mm_per_unit,
    };
    let start = fitter.start(mesh)?;
    tracing::debug!(?start, "fit: the similarity stage's transform");
    clock.lap("similarity");
    let (to_user, coefficients, identity_face) = fitter.identity(start);
    let identity_stats = fitter.stats(&identity_face, &to_user);
    tracing::debug!(?to_user, ?identity_stats, "fit: after the identity stage");
    fitter.refuse_if_poor(&identity_stats)?;
    clock.lap("identity");
    let fitted = fitter.nicp(&identity_face, &to_user)?;
    let stats = fitter.stats(&fitted, &to_user);
    fitter.refuse_if_poor(&stats)?;
    clock.lap("nicp");
    let neutral: Vec<[f32; 3]> = fitted.iter().map(|p| p.map(|x| x as f32)).collect();
    let fitted_mesh = Mesh::new(neutral.clone(), model.template.faces.clone());
    let falloff = Falloff {
        inner: options.falloff_inner_mm * fitter.unit,
        outer: options.falloff_outer_mm * fitter.unit,
    };
    let correspondence = Correspondence::new(&fitted_mesh, mesh, to_user, falloff)
        .map_err(|e| FitError::Internal(e.to_string()))?;
    clock.lap("correspondence");
    let report = FitReport {
        residual_mm_mean: stats.mean_mm,
        residual_mm_p95: stats.p95_mm,
        coverage: stats.coverage,
        identity_residual_mm_mean: identity_stats.mean_mm,
        identity_coverage: identity_stats.coverage,
        landmarks: landmarks.is_some(),
        user_vertices: mesh.vertices.len(),
        user_faces: mesh.faces.len(),
        carried_vertices: correspondence.carried(),
        scale: to_user.scale,
        stages: clock.stages,
    };
    tracing::debug!(?report, "fit done");
    Ok(Fit {
        neutral,
        to_user,
        coefficients,
        correspondence,
        report,
    })
}

fn check_mesh(mesh: &Mesh) -> Result<(), FitError> {
    if mesh.faces.is_empty() {
        return Err(FitError::BadMesh("it has no triangles".into()));
    }
    if mesh.vertices.iter().flatten().any(|x| !x.is_finite()) {
        return Err(FitError::BadMesh(
            "it has NaN or infinite coordinates".into(),
        ));
    }
    let n = mesh.vertices.len();
    if let Some(f) = mesh
        .faces
        .iter()
        .find(|f| f.iter().any(|&i| i as usize >= n))
    {
        return Err(FitError::BadMesh(format!(
            "a triangle {f:?} uses a vertex past the {n} vertices"
        )));
    }
    if mesh.bbox_diagonal() <= 0.0 || !mesh.bbox_diagonal().is_finite() {
        return Err(FitError::BadMesh("it has no extent".into()));
    }
    Ok(())
}

struct Clock {
    stages: Vec<StageTime>,
    last: Instant,
}

impl Clock {
    fn start() -> Self {
        Self {
            stages: Vec::new(),
            last: Instant::now(),
        }
    }

    fn lap(&mut self, stage: &str) {
        let now = Instant::now();
        self.stages.push(StageTime {
            stage: stage.into(),
            seconds: (now - self.last).as_secs_f64(),
        });
        self.last = now;
    }
}

/// Residual statistics of a set of pairs.
#[derive(Debug, Clone, Copy)]
struct Stats {
    mean_mm: f64,
    p95_mm: f64,
    coverage: f64,
}

/// Template vertices sampled for the candidate search of the automatic start.
const START_SAMPLES: usize = 400;
/// Pair reach (mm) of the candidate steps of the automatic start.
const START_REACH_MM: [f64; 4] = [40.0, 25.0, 15.0, 10.0];
/// Yaw candidates of the automatic start, degrees.
const START_YAWS: [f64; 5] = [-40.0, -20.0, 0.0, 20.0, 40.0];
/// Scale candidates (of the bounding-box ratio) of the automatic start: the user's mesh may hold
/// more than the face.
const START_SCALES: [f64; 3] = [1.0, 0.8, 0.6];
/// Distance schedules (mm) of the stages.
const SIMILARITY_REACH_MM: [f64; 6] = [40.0, 30.0, 20.0, 15.0, 10.0, 10.0];
const IDENTITY_REACH_MM: [f64; 8] = [10.0, 8.0, 6.0, 5.0, 4.0, 3.0, 3.0, 3.0];
/// Identity prior weight per kept vertex, and where the prior is heavier (first rounds).
const IDENTITY_PRIOR: [f64; 8] = [0.05, 0.02, 0.005, 0.002, 0.001, 0.001, 0.001, 0.001];
/// NICP stiffness schedule and its pair reach (mm).
const NICP_STIFFNESS: [f64; 4] = [20.0, 8.0, 3.0, 1.5];
const NICP_ITERATIONS: usize = 2;
const NICP_REACH_MM: f64 = 4.0;
/// Reach of the final residual pairs (mm).
const REPORT_REACH_MM: f64 = 5.0;
/// Weight of one landmark against one closest-point pair.
const LANDMARK_WEIGHT: f64 = 20.0;

/// How a similarity step measures a pair: point to point (Umeyama: robust from a far start, the
/// automatic start's candidates) or point to the user surface's tangent plane (converges where
/// point to point creeps along the surface: a face on a whole head settled 8 mm off).
#[derive(Debug, Clone, Copy)]
enum Metric {
    Point,
    Plane,
}

struct Fitter<'a> {
    model: &'a FitModel,
    surface: &'a Surface,
    landmarks: Option<Vec<[f64; 3]>>,
    options: &'a FitOptions,
    /// Model units per millimetre.
    unit: f64,
}

impl Fitter<'_> {
    fn template(&self) -> Vec<[f64; 3]> {
        self.model
            .template
            .vertices
            .iter()
            .map(|v| v.map(f64::from))
            .collect()
    }

    fn rejection(&self, reach_mm: f64) -> Rejection {
        Rejection {
            max_distance: reach_mm * self.unit,
            min_cos: self.options.min_normal_cos,
        }
    }

    fn pairs(&self, points: &[[f64; 3]], to_user: &Similarity, reach_mm: f64) -> Vec<Pair> {
        let normals = vertex_normals(points, &self.model.template.faces);
        match_points(
            self.surface,
            to_user,
            points,
            &normals,
            self.rejection(reach_mm),
        )
    }

    /// The initial similarity: from landmarks, else the best automatic candidate; then a few
    /// rigid ICP steps.
    fn start(&self, mesh: &Mesh) -> Result<Similarity, FitError> {
        let template = self.template();
        let mut to_user = match &self.landmarks {
            Some(points) => {
                let src: Vec<[f64; 3]> = self
                    .model
                    .landmarks
                    .iter()
                    .map(|&i| template[i as usize])
                    .collect();
                similarity::umeyama(&src, points, &vec![1.0; src.len()]).ok_or_else(|| {
                    FitError::Landmarks(
                        "the landmarks are degenerate (collinear or one point)".into(),
                    )
                })?
            }
            None => self.automatic_start(mesh, &template),
        };
        // Every third vertex is plenty for seven parameters.
        let sample: Vec<usize> = (0..template.len()).step_by(3).collect();
        let normals = vertex_normals(&template, &self.model.template.faces);
        let points: Vec<[f64; 3]> = sample.iter().map(|&i| template[i]).collect();
        let normals: Vec<[f64; 3]> = sample.iter().map(|&i| normals[i]).collect();
        for reach in SIMILARITY_REACH_MM {
            to_user = self
                .sampled_step(&points, &normals, &to_user, reach, Metric::Plane)
                .0;
        }
        Ok(to_user)
    }

    /// Candidates for an upright face looking along +z: bounding boxes matched, several yaws
    /// and scales; each gets a few ICP steps on a sample of the template and the best is kept.
    fn automatic_start(&self, mesh: &Mesh, template: &[[f64; 3]]) -> Similarity {
        let (user_lo, user_hi) = bounds(mesh.vertices.iter().map(|v| v.map(f64::from)));
        let (tpl_lo, tpl_hi) = bounds(template.iter().copied());
        let diag = |lo: [f64; 3], hi: [f64; 3]| {
            ((0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f64>()).sqrt()
        };
        let ratio = diag(user_lo, user_hi) / diag(tpl_lo, tpl_hi).max(f64::MIN_POSITIVE);
        let centre = |lo: [f64; 3], hi: [f64; 3]| -> [f64; 3] {
            std::array::from_fn(|k| 0.5 * (lo[k] + hi[k]))
        };
        let (cu, ct) = (centre(user_lo, user_hi), centre(tpl_lo, tpl_hi));
        let step = (template.len() / START_SAMPLES).max(1);
        let sample: Vec<usize> = (0..template.len()).step_by(step).collect();
        let normals = vertex_normals(template, &self.model.template.faces);
        let points: Vec<[f64; 3]> = sample.iter().map(|&i| template[i]).collect();
        let normals: Vec<[f64; 3]> = sample.iter().map(|&i| normals[i]).collect();
        let mut best: Option<(f64, Similarity)> = None;
        for &s in &START_SCALES {
            for &yaw in &START_YAWS {
                let mut sim = Similarity {
                    scale: s * ratio,
                    ..Similarity::yaw(yaw.to_radians())
                };
                let moved = sim.apply(ct);
                // The template's front (its largest z) meets the user's front.
                let front_t = sim.apply([ct[0], ct[1], tpl_hi[2]]);
                sim.translation = [cu[0] - moved[0], cu[1] - moved[1], user_hi[2] - front_t[2]];
                let mut score = f64::INFINITY;
                for reach in START_REACH_MM {
                    let (next, sc) =
                        self.sampled_step(&points, &normals, &sim, reach, Metric::Point);
                    sim = next;
                    score = sc;
                }
                if best.as_ref().is_none_or(|(b, _)| score < *b) {
                    best = Some((score, sim));
                }
            }
        }
        best.map(|(_, s)| s).unwrap_or_default()
    }

    /// One similarity ICP step on sampled template vertices; the score is the mean distance
    /// with every rejected sample counted at the reach.
    fn sampled_step(
        &self,
        points: &[[f64; 3]],
        normals: &[[f64; 3]],
        to_user: &Similarity,
        reach_mm: f64,
        metric: Metric,
    ) -> (Similarity, f64) {
        let rejection = self.rejection(reach_mm);
        let pairs = match_points(self.surface, to_user, points, normals, rejection);
        let reach = reach_mm * self.unit;
        let score = pairs
            .iter()
            .map(|p| if p.kept { p.distance } else { reach })
            .sum::<f64>()
            / pairs.len().max(1) as f64;
        let targets: Vec<[f64; 3]> = pairs.iter().map(|p| p.target).collect();
        let weights: Vec<f64> = pairs.iter().map(|p| f64::from(u8::from(p.kept))).collect();
        let step = match metric {
            Metric::Plane => {
                let planes: Vec<[f64; 3]> = pairs.iter().map(|p| p.normal).collect();
                similarity::point_to_plane(points, &targets, &planes, &weights)
            }
            Metric::Point => similarity::umeyama(points, &targets, &weights),
        };
        let next = match step {
            Some(a) => to_user.compose(&a),
            None => *to_user,
        };
        (next, score)
    }

    /// One point-to-plane similarity step on all template vertices (and landmarks), on the
    /// pairs of the identity round that came before (the same user points, seen from the
    /// updated face).
    fn similarity_step(
        &self,
        points: &[[f64; 3]],
        to_user: &Similarity,
        pairs: &[Pair],
    ) -> Similarity {
        let mut src: Vec<[f64; 3]> = points.to_vec();
        let mut dst: Vec<[f64; 3]> = pairs.iter().map(|p| p.target).collect();
        let mut w: Vec<f64> = pairs.iter().map(|p| f64::from(u8::from(p.kept))).collect();
        let mut planes: Vec<[f64; 3]> = pairs.iter().map(|p| p.normal).collect();
        if let Some(marks) = &self.landmarks {
            for (&i, m) in self.model.landmarks.iter().zip(marks) {
                // A landmark is a point pair: three planes through it, one per axis.
                for axis in 0..3 {
                    src.push(points[i as usize]);
                    dst.push(to_user.invert(*m));
                    w.push(LANDMARK_WEIGHT);
                    planes.push(std::array::from_fn(|k| f64::from(u8::from(k == axis))));
                }
            }
        }
        match similarity::point_to_plane(&src, &dst, &planes, &w) {
            Some(a) => to_user.compose(&a),
            None => *to_user,
        }
    }

    /// Alternate the identity coefficients and the similarity.
    fn identity(&self, start: Similarity) -> (Similarity, Vec<f64>, Vec<[f64; 3]>) {
        let modes = &self.model.identity;
        let mut to_user = start;
        let mut coefficients = vec![0.0; modes.mode_count()];
        let mut face = modes.face(&coefficients);
        for (&reach, &prior) in IDENTITY_REACH_MM.iter().zip(&IDENTITY_PRIOR) {
            let pairs = self.pairs(&face, &to_user, reach);
            let (mut targets, mut weights): (Vec<[f64; 3]>, Vec<f64>) = pairs
                .iter()
                .map(|p| (p.target, f64::from(u8::from(p.kept))))
                .unzip();
            self.add_landmarks(&to_user, &mut targets, &mut weights);
            let kept = weights.iter().filter(|w| **w > 0.0).count() as f64;
            if let Some(c) = modes.solve(&targets, &weights, prior * kept.max(1.0)) {
                coefficients = c;
                face = modes.face(&coefficients);
            }
            to_user = self.similarity_step(&face, &to_user, &pairs);
        }
        (to_user, coefficients, face)
    }

    /// Landmarks pull their template vertices (replacing a closest-point pair there).
    fn add_landmarks(&self, to_user: &Similarity, targets: &mut [[f64; 3]], weights: &mut [f64]) {
        if let Some(marks) = &self.landmarks {
            for (&i, m) in self.model.landmarks.iter().zip(marks) {
                targets[i as usize] = to_user.invert(*m);
                weights[i as usize] = LANDMARK_WEIGHT;
            }
        }
    }

    /// Non-rigid ICP from the identity face, in a frame where the template's diagonal is 1.
    fn nicp(&self, face: &[[f64; 3]], to_user: &Similarity) -> Result<Vec<[f64; 3]>, FitError> {
        let (lo, hi) = bounds(face.iter().copied());
        let centre: [f64; 3] = std::array::from_fn(|k| 0.5 * (lo[k] + hi[k]));
        let size = ((0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f64>())
            .sqrt()
            .max(f64::MIN_POSITIVE);
        let to_norm =
            |p: [f64; 3]| -> [f64; 3] { std::array::from_fn(|k| (p[k] - centre[k]) / size) };
        let from_norm =
            |p: [f64; 3]| -> [f64; 3] { std::array::from_fn(|k| p[k] * size + centre[k]) };
        let mut current = face.to_vec();
        for &stiffness in &NICP_STIFFNESS {
            for _ in 0..NICP_ITERATIONS {
                let pairs = self.pairs(&current, to_user, NICP_REACH_MM);
                let (mut targets, mut weights): (Vec<[f64; 3]>, Vec<f64>) = pairs
                    .iter()
                    .map(|p| (p.target, f64::from(u8::from(p.kept))))
                    .unzip();
                self.add_landmarks(to_user, &mut targets, &mut weights);
                let source: Vec<[f64; 3]> = current.iter().map(|p| to_norm(*p)).collect();
                let targets: Vec<[f64; 3]> = targets.iter().map(|p| to_norm(*p)).collect();
                let moved = self
                    .model
                    .nicp
                    .solve(
                        &source,
                        &Step {
                            targets: &targets,
                            weights: &weights,
                            stiffness,
                        },
                    )
                    .map_err(|e| FitError::Internal(e.to_string()))?;
                current = moved.into_iter().map(from_norm).collect();
            }
        }
        Ok(current)
    }

    fn stats(&self, points: &[[f64; 3]], to_user: &Similarity) -> Stats {
        let pairs = self.pairs(points, to_user, REPORT_REACH_MM);
        let mut d: Vec<f64> = pairs
            .iter()
            .filter(|p| p.kept)
            .map(|p| p.distance * self.model.mm_per_unit)
            .collect();
        let coverage = d.len() as f64 / pairs.len().max(1) as f64;
        if d.is_empty() {
            return Stats {
                mean_mm: f64::INFINITY,
                p95_mm: f64::INFINITY,
                coverage,
            };
        }
        d.sort_by(f64::total_cmp);
        let p95 = d[((d.len() as f64 * 0.95) as usize).min(d.len() - 1)];
        Stats {
            mean_mm: d.iter().sum::<f64>() / d.len() as f64,
            p95_mm: p95,
            coverage,
        }
    }

    fn refuse_if_poor(&self, s: &Stats) -> Result<(), FitError> {
        if s.mean_mm <= self.options.max_mean_mm && s.coverage >= self.options.min_coverage {
            return Ok(());
        }
        let hint = if self.landmarks.is_some() {
            "check that the landmarks are the 68 iBUG points of this mesh, in order".to_string()
        } else {
            "pass 68 landmarks (iBUG-68 order) if this is a face that is not upright and facing +z"
                .to_string()
        };
        Err(FitError::PoorFit {
            residual_mm_mean: s.mean_mm,
            residual_mm_p95: s.p95_mm,
            coverage: s.coverage,
            max_mean_mm: self.options.max_mean_mm,
            min_coverage: self.options.min_coverage,
            hint,
        })
    }
}
