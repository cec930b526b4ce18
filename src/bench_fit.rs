//! The fit's benchmark (`fc4dfs bench --fit`, `docs/performance.md`): the any-topology fit of a
//! ~6k and a ~50k vertex mesh made from the ICT model, by stage, and the same character sent
//! twice to the real server in-process, the second answered from the fit cache.

use crate::core::Generator;
use crate::face_model::{FaceModel, Region};
use crate::fit::synthetic::{Recipe, make};
use crate::fit::{FitModel, FitOptions, InputLimits, StageTime, fit};
use crate::mesh::Mesh;
use serde::Serialize;
use std::sync::Arc;
use std::time::Instant;

/// The `fit` section of the benchmark report.
#[derive(Debug, Clone, Serialize)]
pub struct FitBench {
    pub cases: Vec<FitCase>,
    pub cache: CacheCheck,
}

/// One mesh's fit: the median run (by total time) of `runs`.
#[derive(Debug, Clone, Serialize)]
pub struct FitCase {
    pub name: String,
    pub vertices: usize,
    pub faces: usize,
    pub runs: usize,
    pub total_seconds: f64,
    pub stages: Vec<StageTime>,
    pub residual_mm_mean: f64,
    pub residual_mm_p95: f64,
    pub coverage: f64,
}

/// Two identical `neutral.mesh` requests to the in-process server.
#[derive(Debug, Clone, Serialize)]
pub struct CacheCheck {
    pub vertices: usize,
    pub first_request_seconds: f64,
    pub second_request_seconds: f64,
    /// Fits run for both requests (1: the second came from the cache).
    pub fits_run: usize,
}

/// Why the fit benchmark could not run.
#[derive(Debug, thiserror::Error)]
#[error("fit benchmark: {0}")]
pub struct FitBenchError(String);

fn err(e: impl std::fmt::Display) -> FitBenchError {
    FitBenchError(e.to_string())
}

/// Run it: `runs` fits per case; the server check uses `generator` (the bundle's). With
/// `meshes_out`, the two meshes are also written there (`fit_6k.ply`, `fit_50k.ply`).
pub fn run(
    face_model: &std::path::Path,
    generator: Arc<dyn Generator>,
    runs: usize,
    meshes_out: Option<&std::path::Path>,
) -> Result<FitBench, FitBenchError> {
    let narrow = FaceModel::load(face_model, Region::Narrow).map_err(err)?;
    let model = Arc::new(FitModel::from_face_model(&narrow).map_err(err)?);
    let c = narrow.sample_identity(11, 3);
    let face = Mesh::new(
        narrow.identity_neutral(&c).map_err(err)?,
        narrow.neutral.faces.clone(),
    );
    let recipe = |trim_rings, split| Recipe {
        trim_rings,
        split,
        scale: (0.1, 10.0),
        max_yaw_degrees: 20.0,
        translation: 10.0,
        seed: 3,
    };
    let small = make(&face, &recipe(3, 1)).mesh;
    let large = make(&face, &recipe(3, 3)).mesh;
    if let Some(dir) = meshes_out {
        std::fs::create_dir_all(dir).map_err(err)?;
        crate::mesh::write_mesh(&dir.join("fit_6k.ply"), &small).map_err(err)?;
        crate::mesh::write_mesh(&dir.join("fit_50k.ply"), &large).map_err(err)?;
    }
    let mut cases = Vec::new();
    for (name, mesh) in [("6k", &small), ("50k", &large)] {
        cases.push(time_case(name, &model, mesh, runs.max(1))?);
    }
    let cache = cache_check(model, generator, &small)?;
    Ok(FitBench { cases, cache })
}

fn time_case(
    name: &str,
    model: &FitModel,
    mesh: &Mesh,
    runs: usize,
) -> Result<FitCase, FitBenchError> {
    let mut results = Vec::new();
    for _ in 0..runs {
        let started = Instant::now();
        let f = fit(model, mesh, None, &FitOptions::default()).map_err(err)?;
        results.push((started.elapsed().as_secs_f64(), f.report));
    }
    results.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (total, report) = results.swap_remove(results.len() / 2);
    tracing::info!(case = name, total, "fit timed");
    Ok(FitCase {
        name: name.into(),
        vertices: mesh.vertices.len(),
        faces: mesh.faces.len(),
        runs,
        total_seconds: total,
        stages: report.stages,
        residual_mm_mean: report.residual_mm_mean,
        residual_mm_p95: report.residual_mm_p95,
        coverage: report.coverage,
    })
}

fn cache_check(
    model: Arc<FitModel>,
    generator: Arc<dyn Generator>,
    mesh: &Mesh,
) -> Result<CacheCheck, FitBenchError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(err)?;
    runtime.block_on(async {
        let config = crate::server::ServerConfig {
            workers: 2,
            ..Default::default()
        };
        let state = crate::server::AppState::with_generator(config, generator)
            .await
            .map_err(err)?;
        let fitting = crate::server::fitting::Fitting::new(model, InputLimits::default(), 4);
        state.install_fitting(fitting).map_err(err)?;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .map_err(err)?;
        let url = format!("http://{}/v1/generate", listener.local_addr().map_err(err)?);
        let server = tokio::spawn(crate::server::serve(
            listener,
            state.clone(),
            std::future::pending(),
        ));
        let obj = crate::mesh::obj::obj_string(mesh).map_err(err)?;
        let body = serde_json::json!({"label": "high_smile", "frames": 30, "format": "json",
            "output": "displacements", "neutral": {"mesh": {"obj": obj}}});
        let client = reqwest::Client::new();
        let mut seconds = Vec::new();
        for _ in 0..2 {
            let started = Instant::now();
            let response = client.post(&url).json(&body).send().await.map_err(err)?;
            let status = response.status();
            response.bytes().await.map_err(err)?;
            if !status.is_success() {
                return Err(FitBenchError(format!("the server answered {status}")));
            }
            seconds.push(started.elapsed().as_secs_f64());
        }
        server.abort();
        Ok(CacheCheck {
            vertices: mesh.vertices.len(),
            first_request_seconds: seconds[0],
            second_request_seconds: seconds[1],
            fits_run: state.fit_counts().1,
        })
    })
}
