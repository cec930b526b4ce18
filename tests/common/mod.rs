//! Shared test support: a deterministic test generator over a tiny grid mesh, a helper that
//! runs the real router on 127.0.0.1:0, the one request helper ([`TestServer::send`] with a
//! [`Req`]), the one error assertion ([`assert_error`]), the Khronos check of a GLB
//! ([`khronos_validate`]), the face model or a skip ([`face_model_or_skip`]), a tiny ICT-4D
//! made by the CLI ([`synth_tiny_ict4d`]), the CLI run quietly ([`fc4dfs_output`],
//! [`fc4dfs_ok`]) and [`max_abs_diff`] of two tensors.
#![allow(dead_code)]

use fc4dfs::core::{
    Frame, GenerateError, GenerateParams, Generator, ModelInfo, OutputKind, Profile,
};
use fc4dfs::mesh::Mesh;
use fc4dfs::server::{self, AppState, ServerConfig};
use std::net::SocketAddr;
use std::ops::ControlFlow;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

/// Grid side: 16 x 16 = 256 vertices.
pub const GRID: usize = 16;
pub const LANDMARKS: usize = 68;
/// Panics while generating frame 1.
pub const PANIC_LABEL: &str = "panic_now";
/// Fails with an internal error at frame 2.
pub const FAIL_LABEL: &str = "fail_mid";
/// Panics in `validate`, which runs inside the request handler.
pub const PANIC_IN_HANDLER_LABEL: &str = "panic_validate";

/// A deterministic generator: frame `i` displaces each vertex by a label-dependent smooth bump
/// scaled by the profile weight at `t = i / (n - 1)`; frame 0 is the neutral.
pub struct TestGenerator {
    info: ModelInfo,
    template: Mesh,
    delay_ms: AtomicU64,
    /// Frames handed to sinks, over all calls.
    pub produced: AtomicUsize,
    /// `generate` calls.
    pub calls: AtomicUsize,
}

impl TestGenerator {
    pub fn new(delay: Duration) -> Self {
        let mut vertices = Vec::new();
        for j in 0..GRID {
            for i in 0..GRID {
                let (u, v) = (
                    i as f32 / (GRID - 1) as f32 - 0.5,
                    j as f32 / (GRID - 1) as f32 - 0.5,
                );
                vertices.push([16.0 * u, 20.0 * v, 3.0 - 4.0 * (u * u + v * v)]);
            }
        }
        let mut faces = Vec::new();
        for j in 0..GRID - 1 {
            for i in 0..GRID - 1 {
                let a = (j * GRID + i) as u32;
                let (b, c, d) = (a + 1, a + GRID as u32, a + GRID as u32 + 1);
                faces.push([a, b, d]);
                faces.push([a, d, c]);
            }
        }
        let info = ModelInfo {
            name: "test-generator".into(),
            labels: [
                "smile",
                "frown",
                PANIC_LABEL,
                FAIL_LABEL,
                PANIC_IN_HANDLER_LABEL,
            ]
            .iter()
            .map(|s| s.to_string())
            .collect(),
            profiles: vec!["return".into(), "hold".into()],
            units: "cm".into(),
            vertex_count: GRID * GRID,
            landmark_count: LANDMARKS,
            fps_min: 1.0,
            fps_max: 240.0,
            max_frames: 500,
            decode_precision: "f32".into(),
            controls: None,
        };
        Self {
            info,
            template: Mesh::new(vertices, faces),
            delay_ms: AtomicU64::new(delay.as_millis() as u64),
            produced: AtomicUsize::new(0),
            calls: AtomicUsize::new(0),
        }
    }

    pub fn template_mesh(&self) -> &Mesh {
        &self.template
    }

    pub fn set_delay(&self, delay: Duration) {
        self.delay_ms
            .store(delay.as_millis() as u64, Ordering::SeqCst);
    }

    /// Frame `index` of `params`, exactly as `generate` makes it.
    pub fn frame(&self, params: &GenerateParams, index: usize) -> Frame {
        let neutral = params.neutral.as_deref().unwrap_or(&self.template.vertices);
        let t = index as f32 / (params.frames - 1) as f32;
        let w = params.intensity
            * match params.profile {
                Profile::Return => (std::f32::consts::PI * t).sin(),
                Profile::Hold => t,
            };
        let k = self
            .info
            .labels
            .iter()
            .position(|l| *l == params.label)
            .unwrap_or(0) as f32
            + 1.0;
        let displacement: Vec<[f32; 3]> = neutral
            .iter()
            .map(|p| [0.0, 0.05 * w * k, 0.5 * w * (0.3 * k * p[0]).cos()])
            .collect();
        let positions: Vec<[f32; 3]> = neutral
            .iter()
            .zip(&displacement)
            .map(|(p, d)| [p[0] + d[0], p[1] + d[1], p[2] + d[2]])
            .collect();
        let landmarks = params
            .include_landmarks
            .then(|| (0..LANDMARKS).map(|l| positions[l * 3]).collect());
        let values = match params.output {
            OutputKind::Positions => positions,
            OutputKind::Displacements => displacement,
        };
        Frame {
            index,
            time: index as f32 / params.fps,
            values,
            landmarks,
        }
    }

    pub fn expected(&self, params: &GenerateParams) -> Vec<Frame> {
        (0..params.frames).map(|i| self.frame(params, i)).collect()
    }
}

impl Generator for TestGenerator {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn template(&self) -> &Mesh {
        &self.template
    }

    fn validate(&self, params: &GenerateParams) -> Result<(), GenerateError> {
        if params.label == PANIC_IN_HANDLER_LABEL {
            panic!("injected panic in validate");
        }
        fc4dfs::core::validate::validate(params, &self.info, &self.template)
    }

    fn generate(
        &self,
        params: &GenerateParams,
        sink: &mut dyn FnMut(Frame) -> ControlFlow<()>,
    ) -> Result<usize, GenerateError> {
        self.calls.fetch_add(1, Ordering::SeqCst);
        for index in 0..params.frames {
            fc4dfs::core::report_decode_batch(1);
            let delay = self.delay_ms.load(Ordering::SeqCst);
            if delay > 0 {
                std::thread::sleep(Duration::from_millis(delay));
            }
            if params.label == PANIC_LABEL && index == 1 {
                panic!("injected panic in the test generator");
            }
            if params.label == FAIL_LABEL && index == 2 {
                return Err(GenerateError::Internal("injected failure".into()));
            }
            self.produced.fetch_add(1, Ordering::SeqCst);
            if sink(self.frame(params, index)).is_break() {
                return Ok(index + 1);
            }
        }
        Ok(params.frames)
    }
}

/// Parameters as the server builds them from `{"label", "frames", "fps"}` and defaults.
pub fn params(label: &str, frames: usize, fps: f32) -> GenerateParams {
    GenerateParams {
        label: label.into(),
        profile: Profile::Return,
        frames,
        fps,
        neutral: None,
        intensity: 1.0,
        output: OutputKind::Positions,
        include_landmarks: false,
        controls: Default::default(),
    }
}

/// A small test configuration.
pub fn config() -> ServerConfig {
    ServerConfig {
        addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        workers: 2,
        queue_depth: 4,
        max_concurrent: 16,
        max_frames: 120,
        max_batch_items: 8,
        body_limit: 256 * 1024,
        request_timeout: Duration::from_secs(30),
        api_key: None,
        drain_grace: Duration::from_secs(10),
        write_timeout: Duration::from_secs(30),
        response_budget: 64 * 1024 * 1024,
        ui: true,
    }
}

/// A server on 127.0.0.1:0 running the real router.
pub struct TestServer {
    pub addr: SocketAddr,
    pub state: AppState,
    pub generator: Arc<TestGenerator>,
    pub client: reqwest::Client,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    pub task: Option<tokio::task::JoinHandle<std::io::Result<()>>>,
}

impl TestServer {
    /// Warm the generator up, then serve.
    pub async fn start(config: ServerConfig, generator: Arc<TestGenerator>) -> Self {
        let state = AppState::with_generator(config, generator.clone())
            .await
            .expect("warm-up");
        Self::with_state(state, generator).await
    }

    /// Serve `state` as it is (possibly without a generator yet).
    pub async fn with_state(state: AppState, generator: Arc<TestGenerator>) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(server::serve(listener, state.clone(), async move {
            let _ = rx.await;
        }));
        Self {
            addr,
            state,
            generator,
            client: reqwest::Client::new(),
            shutdown: Some(tx),
            task: Some(task),
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }

    /// Trigger the graceful shutdown.
    pub fn shutdown(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }

    /// The one request helper: every HTTP test's request to this server goes through here.
    pub async fn send(&self, request: Req) -> reqwest::Response {
        let mut builder = self.client.request(request.method, self.url(&request.path));
        for (name, value) in request.headers {
            builder = builder.header(name, value);
        }
        if let Some(key) = request.bearer {
            builder = builder.bearer_auth(key);
        }
        if let Some(json) = &request.json {
            builder = builder.json(json);
        }
        if let Some(body) = request.body {
            builder = builder.body(body);
        }
        builder.send().await.expect("request")
    }

    pub async fn get(&self, path: &str) -> reqwest::Response {
        self.send(Req::get(path)).await
    }

    /// `GET path` and its body as JSON.
    pub async fn get_json(&self, path: &str) -> serde_json::Value {
        self.get(path).await.json().await.expect("a JSON body")
    }

    /// `GET path` and its body as text.
    pub async fn get_text(&self, path: &str) -> String {
        self.get(path).await.text().await.expect("a text body")
    }

    pub async fn post_json(&self, path: &str, body: &serde_json::Value) -> reqwest::Response {
        self.send(Req::post(path).json(body.clone())).await
    }

    /// The value of an unlabelled metric (gauge or counter), 0 when absent.
    pub async fn metric(&self, name: &str) -> f64 {
        metric_value(&self.get_text("/metrics").await, name)
    }

    /// Poll until the in-flight and busy gauges are both 0 (or panic after `timeout`).
    pub async fn wait_idle(&self, timeout: Duration) {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let in_flight = self.metric("fc4dfs_in_flight_requests").await;
            let busy = self.metric("fc4dfs_workers_busy").await;
            let queued = self.metric("fc4dfs_queue_depth").await;
            if in_flight == 0.0 && busy == 0.0 && queued == 0.0 {
                return;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "not idle: in_flight {in_flight}, busy {busy}, queued {queued}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// One request to a [`TestServer`]: method and path, and what it carries.
#[derive(Debug, Default)]
pub struct Req {
    pub method: reqwest::Method,
    pub path: String,
    pub headers: Vec<(&'static str, String)>,
    pub bearer: Option<String>,
    pub json: Option<serde_json::Value>,
    pub body: Option<Vec<u8>>,
}

impl Req {
    pub fn get(path: &str) -> Self {
        Self {
            method: reqwest::Method::GET,
            path: path.into(),
            ..Self::default()
        }
    }

    pub fn post(path: &str) -> Self {
        Self {
            method: reqwest::Method::POST,
            path: path.into(),
            ..Self::default()
        }
    }

    pub fn header(mut self, name: &'static str, value: &str) -> Self {
        self.headers.push((name, value.into()));
        self
    }

    /// `Authorization: Bearer <key>`.
    pub fn bearer(mut self, key: &str) -> Self {
        self.bearer = Some(key.into());
        self
    }

    /// A JSON body (and its content type).
    pub fn json(mut self, value: serde_json::Value) -> Self {
        self.json = Some(value);
        self
    }

    /// A raw body, sent with whatever `content-type` header was set.
    pub fn body(mut self, bytes: impl Into<Vec<u8>>) -> Self {
        self.body = Some(bytes.into());
        self
    }
}

/// The one error assertion: an error response's status, JSON content type, `type`, a non-empty
/// `message`, and `field` (or its absence). Returns the body.
pub async fn assert_error(
    response: reqwest::Response,
    status: u16,
    kind: &str,
    field: Option<&str>,
) -> serde_json::Value {
    assert_eq!(response.status(), status);
    assert_eq!(response.headers()["content-type"], "application/json");
    let body: serde_json::Value = response.json().await.expect("a JSON error body");
    assert_eq!(body["error"]["type"], kind, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .is_some_and(|m| !m.is_empty()),
        "{body}"
    );
    match field {
        Some(f) => assert_eq!(body["error"]["field"], f, "{body}"),
        None => assert!(body["error"].get("field").is_none(), "{body}"),
    }
    body
}

pub fn metric_value(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|line| {
            line.strip_prefix(name)
                .and_then(|rest| rest.strip_prefix(' '))
        })
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(0.0)
}

/// Read a streaming body line by line as it arrives.
pub struct LineReader {
    pub response: reqwest::Response,
    buffer: Vec<u8>,
}

impl LineReader {
    pub fn new(response: reqwest::Response) -> Self {
        Self {
            response,
            buffer: Vec::new(),
        }
    }

    /// The next complete line, or `None` at the end of the body.
    pub async fn next_line(&mut self) -> Option<String> {
        loop {
            if let Some(pos) = self.buffer.iter().position(|&b| b == b'\n') {
                let line: Vec<u8> = self.buffer.drain(..=pos).collect();
                return Some(
                    String::from_utf8(line[..line.len() - 1].to_vec()).expect("utf-8 line"),
                );
            }
            match self.response.chunk().await.expect("body chunk") {
                Some(chunk) => self.buffer.extend_from_slice(&chunk),
                None => {
                    assert!(self.buffer.is_empty(), "body ended inside a line");
                    return None;
                }
            }
        }
    }
}

/// Assert two frame lists are equal within a relative tolerance.
pub fn assert_frames_close(got: &[Frame], want: &[Frame], tolerance: f32) {
    assert_eq!(got.len(), want.len(), "frame count");
    for (g, w) in got.iter().zip(want) {
        assert_eq!(g.index, w.index);
        assert!(
            (g.time - w.time).abs() < 1e-6,
            "time {} vs {}",
            g.time,
            w.time
        );
        assert_eq!(g.values.len(), w.values.len());
        for (a, b) in g.values.iter().flatten().zip(w.values.iter().flatten()) {
            assert!(
                (a - b).abs() <= tolerance * (1.0 + b.abs()),
                "frame {}: {a} vs {b}",
                g.index
            );
        }
        assert_eq!(g.landmarks.is_some(), w.landmarks.is_some());
    }
}

/// With `FC4DFS_GLTF_VALIDATOR` set to a `node_modules` folder holding the npm package
/// `gltf-validator`, run the Khronos glTF validator on the GLB and require no errors.
pub fn khronos_validate(bytes: &[u8]) {
    let Some(node_modules) = std::env::var_os("FC4DFS_GLTF_VALIDATOR") else {
        eprintln!("FC4DFS_GLTF_VALIDATOR not set: skipping the Khronos glTF validator");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sequence.glb");
    std::fs::write(&path, bytes).unwrap();
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/server_validate_glb.js");
    let output = std::process::Command::new("node")
        .arg(script)
        .arg(&path)
        .env("NODE_PATH", node_modules)
        .output()
        .expect("run node");
    let report = String::from_utf8_lossy(&output.stdout);
    eprintln!("{report}");
    assert!(
        output.status.success(),
        "glTF validator: {report}{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(report.contains(": 0 errors"), "{report}");
}

/// The face model's path (`FC4DFS_FACE_MODEL`, else the default), or `None` after a message
/// saying the test is skipped; a failure instead when `FC4DFS_REQUIRE_FACE_MODEL=1` (CI).
pub fn face_model_or_skip() -> Option<std::path::PathBuf> {
    let path = fc4dfs::face_model_path();
    if path.exists() {
        return Some(path);
    }
    assert!(
        std::env::var("FC4DFS_REQUIRE_FACE_MODEL").as_deref() != Ok("1"),
        "face model required but missing at {}",
        path.display()
    );
    eprintln!(
        "skipping: face model not found at {} (set FC4DFS_FACE_MODEL)",
        path.display()
    );
    None
}

/// The `fc4dfs` binary run with `args` (logs at `warn`): its output, whatever its exit status.
pub fn fc4dfs_output(args: &[&str]) -> std::process::Output {
    fc4dfs_output_env(args, &[])
}

/// [`fc4dfs_output`] with the environment variables `env` set as well.
pub fn fc4dfs_output_env(args: &[&str], env: &[(&str, &str)]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
        .args(args)
        .env("FC4DFS_LOG", "warn")
        .envs(env.iter().copied())
        .output()
        .unwrap()
}

/// [`fc4dfs_output`], asserting that the command succeeded (its stderr in the message).
pub fn fc4dfs_ok(args: &[&str]) -> std::process::Output {
    let out = fc4dfs_output(args);
    assert!(
        out.status.success(),
        "fc4dfs {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `fc4dfs data synth` of a tiny ICT-4D (8 identities, no statistics) into `out` from the face
/// model at `face_model`, asserting it succeeds; returns the dataset's labels.
pub fn synth_tiny_ict4d(face_model: &std::path::Path, out: &std::path::Path) -> Vec<String> {
    let (model, dir) = (face_model.to_string_lossy(), out.to_string_lossy());
    let args = [
        "data",
        "synth",
        "--face-model",
        &model,
        "--out",
        &dir,
        "--identities",
        "8",
        "--no-stats",
    ];
    fc4dfs_ok(&args);
    let dataset: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dataset.json")).unwrap()).unwrap();
    dataset["labels"]
        .as_array()
        .expect("dataset.json lists its labels")
        .iter()
        .map(|l| l.as_str().unwrap().to_string())
        .collect()
}

/// The largest absolute difference between two tensors of one shape.
pub fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}
