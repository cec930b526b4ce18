//! The controls of DESIGN section 10 over real HTTP, on the shipped bundle (whose landmark
//! generator takes controls) and on the test generator (which takes none): `/v1/model`'s
//! `controls`, every bad control a 422 naming its field (JSON body, query string, batch item),
//! the same seed giving identical frames, and a batch item's `variations` answering one line per
//! seeded variation within the batch limit.

mod common;

use common::{TestGenerator, TestServer, assert_error, config};
use fc4dfs::pipeline::BundleGenerator;
use fc4dfs::server::{self, AppState, ServerConfig};
use serde_json::{Value, json};
use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

fn bundle() -> Arc<BundleGenerator> {
    static GEN: OnceLock<Arc<BundleGenerator>> = OnceLock::new();
    GEN.get_or_init(|| {
        Arc::new(BundleGenerator::load(std::path::Path::new("models/default")).unwrap())
    })
    .clone()
}

/// The real router on the shipped bundle, on 127.0.0.1:0.
struct BundleServer {
    addr: SocketAddr,
    client: reqwest::Client,
    _shutdown: tokio::sync::oneshot::Sender<()>,
}

impl BundleServer {
    async fn start() -> Self {
        let config = ServerConfig {
            body_limit: 4 * 1024 * 1024,
            request_timeout: Duration::from_secs(120),
            response_budget: 256 * 1024 * 1024,
            ..config()
        };
        let state = AppState::with_generator(config, bundle()).await.unwrap();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        tokio::spawn(server::serve(listener, state, async move {
            let _ = rx.await;
        }));
        Self {
            addr,
            client: reqwest::Client::new(),
            _shutdown: tx,
        }
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    async fn post(&self, path: &str, body: &Value) -> reqwest::Response {
        self.client
            .post(self.url(path))
            .json(body)
            .send()
            .await
            .unwrap()
    }

    async fn post_raw(&self, path_and_query: &str) -> reqwest::Response {
        self.client
            .post(self.url(path_and_query))
            .header("content-type", "application/octet-stream")
            .send()
            .await
            .unwrap()
    }

    async fn get_json(&self, path: &str) -> Value {
        let response = self.client.get(self.url(path)).send().await.unwrap();
        assert_eq!(response.status(), 200);
        response.json().await.unwrap()
    }

    /// `/v1/generate` as one JSON document.
    async fn generate(&self, body: Value) -> Value {
        let response = self.post("/v1/generate", &body).await;
        assert_eq!(response.status(), 200, "{body}");
        response.json().await.unwrap()
    }

    /// `/v1/batch`'s lines.
    async fn batch(&self, body: Value) -> Vec<Value> {
        let response = self.post("/v1/batch", &body).await;
        assert_eq!(response.status(), 200, "{body}");
        assert_eq!(response.headers()["content-type"], "application/x-ndjson");
        let text = response.text().await.unwrap();
        text.lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-4
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_reports_the_controls_means_ranges_and_seed() {
    let server = BundleServer::start().await;
    let model = server.get_json("/v1/model").await;
    let controls = &model["controls"];
    let profiles = controls["profiles"].as_array().expect("controls.profiles");
    let names: Vec<&str> = profiles
        .iter()
        .map(|p| p["profile"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["return", "hold"]);
    let info = fc4dfs::core::Generator::info(bundle().as_ref()).clone();
    let stats = info.controls.expect("the shipped generator takes controls");
    for (got, want) in profiles.iter().zip(&stats.profiles) {
        let timing = &got["mean"]["timing"];
        let sum: f64 = ["onset", "apex", "offset"]
            .iter()
            .map(|k| timing[k].as_f64().unwrap())
            .sum();
        assert!(close(sum, 1.0), "mean timing sums to {sum}");
        assert!(close(
            got["mean"]["asymmetry"].as_f64().unwrap(),
            want.mean.asymmetry as f64
        ));
        assert!(close(
            got["max"]["intensity"].as_f64().unwrap(),
            want.max.intensity as f64
        ));
        for key in ["asymmetry", "intensity"] {
            let (lo, mean, hi) = (
                got["min"][key].as_f64().unwrap(),
                got["mean"][key].as_f64().unwrap(),
                got["max"][key].as_f64().unwrap(),
            );
            assert!(lo <= mean && mean <= hi, "{key}: {lo} {mean} {hi}");
        }
    }
    let hold = &profiles[1];
    assert_eq!(hold["max"]["timing"]["offset"], 0.0, "hold never returns");
    let accepted = &controls["accepted"];
    assert_eq!(
        (
            accepted["asymmetry_min"].as_f64(),
            accepted["asymmetry_max"].as_f64()
        ),
        (Some(-1.0), Some(1.0))
    );
    assert!(accepted["timing"].as_str().unwrap().contains("sum"));
    assert!(controls["seed"].as_str().unwrap().contains("same seed"));

    // A model without controls has no `controls`, and refuses them naming the field.
    let plain = TestServer::start(
        config(),
        Arc::new(TestGenerator::new(Duration::from_millis(0))),
    )
    .await;
    let model = plain.get_json("/v1/model").await;
    assert!(model.get("controls").is_none(), "{model}");
    for (extra, field) in [
        (json!({"seed": 3}), "seed"),
        (json!({"asymmetry": 0.2}), "asymmetry"),
        (
            json!({"timing": {"onset": 0.3, "apex": 0.4, "offset": 0.3}}),
            "timing",
        ),
    ] {
        let mut body = json!({"label": "smile", "frames": 4});
        body.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        let response = plain.post_json("/v1/generate", &body).await;
        assert_error(response, 422, "validation", Some(field)).await;
    }
    let response = plain
        .post_json(
            "/v1/batch",
            &json!({"requests": [{"label": "smile", "frames": 3, "variations": 2}]}),
        )
        .await;
    let text = response.text().await.unwrap();
    let lines: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 1, "a refused item answers one line: {text}");
    assert_eq!(lines[0]["ok"], false);
    assert_eq!(lines[0]["error"]["field"], "variations");
}

/// `label` of a body with the other fields of a short request.
fn with(label: Value, extra: Value) -> Value {
    let mut body = json!({"label": label, "frames": 6});
    body.as_object_mut()
        .unwrap()
        .extend(extra.as_object().unwrap().clone());
    body
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_control_is_a_422_naming_its_field() {
    let server = BundleServer::start().await;
    let timing = |onset: f64, apex: f64, offset: f64| json!({"timing": {"onset": onset, "apex": apex, "offset": offset}});
    let cases = [
        // timing fractions that do not sum to 1
        (with(json!("happy"), timing(0.3, 0.3, 0.3)), "timing"),
        (with(json!("happy"), timing(0.5, 0.4, 0.3)), "timing"),
        // a negative mix weight (the sum is still 1)
        (with(json!({"happy": 1.5, "sad": -0.5}), json!({})), "label"),
        // an unknown label in a mix
        (with(json!({"happy": 0.5, "grin": 0.5}), json!({})), "label"),
        // a mix whose weights do not sum to 1
        (with(json!({"happy": 0.5, "sad": 0.4}), json!({})), "label"),
        (with(json!({}), json!({})), "label"),
        (with(json!({"happy": "half"}), json!({})), "label"),
        // asymmetry outside -1..1
        (with(json!("happy"), json!({"asymmetry": 1.5})), "asymmetry"),
        (
            with(json!("happy"), json!({"asymmetry": -1.01})),
            "asymmetry",
        ),
        (
            with(json!("happy"), json!({"asymmetry": "left"})),
            "asymmetry",
        ),
        // a hold profile with a non-zero offset
        (
            with(
                json!("happy"),
                json!({"profile": "hold", "timing": {"onset": 0.3, "apex": 0.5, "offset": 0.2}}),
            ),
            "timing",
        ),
        // a return profile that never returns, a zero apex, unknown or missing parts
        (with(json!("happy"), timing(0.5, 0.5, 0.0)), "timing"),
        (with(json!("happy"), timing(0.7, 0.0, 0.3)), "timing"),
        (
            with(
                json!("happy"),
                json!({"timing": {"onset": 0.3, "apex": 0.4, "offset": 0.3, "peak": 0.5}}),
            ),
            "timing",
        ),
        (
            with(
                json!("happy"),
                json!({"timing": {"onset": 0.5, "apex": 0.5}}),
            ),
            "timing",
        ),
        (with(json!("happy"), json!({"timing": "early"})), "timing"),
        // a seed that is not an unsigned 64-bit integer
        (with(json!("happy"), json!({"seed": -1})), "seed"),
        (with(json!("happy"), json!({"seed": 1.5})), "seed"),
        (with(json!("happy"), json!({"seed": "seven"})), "seed"),
        // `variations` is a batch item's field
        (with(json!("happy"), json!({"variations": 3})), "variations"),
    ];
    for (body, field) in cases {
        let response = server.post("/v1/generate", &body).await;
        let error = assert_error(response, 422, "validation", Some(field)).await;
        let message = error["error"]["message"].as_str().unwrap();
        assert!(!message.is_empty(), "{body}: {error}");
    }

    // The raw form's query string: a malformed `timing` and out-of-range controls.
    for (query, field) in [
        ("timing=0.3,0.4", "timing"),
        ("timing=0.3,0.4,0.3,0.1", "timing"),
        ("timing=a,b,c", "timing"),
        ("timing=0.3,0.4,NaN", "timing"),
        ("timing=0.3,0.3,0.3", "timing"),
        ("timing=0.5,0.5,0.2&profile=hold", "timing"),
        ("asymmetry=2", "asymmetry"),
        ("asymmetry=inf", "asymmetry"),
        ("seed=-1", "seed"),
        ("seed=x", "seed"),
        ("variations=2", "variations"),
    ] {
        let response = server
            .post_raw(&format!("/v1/generate?label=happy&frames=6&{query}"))
            .await;
        assert_error(response, 422, "validation", Some(field)).await;
    }
    // A good query passes.
    let response = server
        .post_raw("/v1/generate?label=happy&frames=4&timing=0.3,0.4,0.3&asymmetry=0.2&seed=9")
        .await;
    assert_eq!(response.status(), 200);

    // In a batch, a bad control fails only its own item, in one line (its variations still
    // count against the limit: 2 + 1 + 1 + 1 + 2 + 1 = 8); a bad `variations` is refused
    // naming it.
    let lines = server
        .batch(json!({"requests": [
            {"label": {"happy": 0.5, "sad": 0.4}, "frames": 3, "variations": 2},
            {"label": "happy", "frames": 3, "variations": 0},
            {"label": "happy", "frames": 3, "variations": "two"},
            {"label": "happy", "frames": 3, "asymmetry": 3},
            {"label": "happy", "frames": 3, "seed": u64::MAX, "variations": 2},
            {"label": "happy", "frames": 3, "seed": u64::MAX, "variations": 1},
        ]}))
        .await;
    assert_eq!(lines.len(), 6, "{lines:?}");
    let last = lines.iter().find(|l| l["index"] == 5).unwrap();
    assert_eq!(
        (&last["variation"], &last["seed"]),
        (&json!(0), &json!(u64::MAX)),
        "the largest seed is a seed"
    );
    for line in &lines {
        let index = line["index"].as_u64().unwrap();
        let want = [
            "label",
            "variations",
            "variations",
            "asymmetry",
            "variations",
        ];
        match want.get(index as usize) {
            Some(field) => {
                assert_eq!(line["ok"], false, "{line}");
                assert_eq!(line["error"]["type"], "validation");
                assert_eq!(line["error"]["field"], *field, "{line}");
                assert!(line.get("variation").is_none(), "{line}");
            }
            None => assert_eq!(line["ok"], true, "{line}"),
        }
    }

    // Variations count against the batch limit (8 here): 5 + 4 lines is one too many.
    let response = server
        .post(
            "/v1/batch",
            &json!({"requests": [
                {"label": "happy", "frames": 3, "variations": 5},
                {"label": "sad", "frames": 3, "variations": 4},
            ]}),
        )
        .await;
    let error = assert_error(response, 422, "validation", Some("variations")).await;
    assert!(
        error["error"]["message"]
            .as_str()
            .unwrap()
            .contains("ask for 9"),
        "{error}"
    );
    let response = server
        .post(
            "/v1/batch",
            &json!({"requests": [{"label": "happy", "frames": 3, "variations": 1000000}]}),
        )
        .await;
    assert_error(response, 422, "validation", Some("variations")).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_seed_gives_identical_frames_over_http() {
    let server = BundleServer::start().await;
    let request = |seed: u64| {
        json!({"label": {"happy": 0.6, "surprise": 0.4},
               "timing": {"onset": 0.3, "apex": 0.4, "offset": 0.3},
               "seed": seed, "frames": 10, "include_landmarks": true})
    };
    let first = server.generate(request(7)).await;
    let again = server.generate(request(7)).await;
    assert_eq!(first["frames"].as_array().unwrap().len(), 10);
    assert_eq!(first["frames"], again["frames"], "seed 7 twice");
    let other = server.generate(request(8)).await;
    assert_ne!(
        first["frames"], other["frames"],
        "seeds 7 and 8 draw different asymmetry and intensity"
    );
    // Without a seed the answer is the mean controls', also deterministic.
    let plain = json!({"label": "happy", "frames": 10});
    assert_eq!(
        server.generate(plain.clone()).await["frames"],
        server.generate(plain).await["frames"]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batch_variations_answer_one_distinct_line_each() {
    let server = BundleServer::start().await;
    let lines = server
        .batch(json!({"requests": [
            {"label": "happy", "frames": 8, "seed": 40, "variations": 3},
            {"label": "sad", "frames": 4},
            {"label": "surprise", "frames": 8, "variations": 2},
        ]}))
        .await;
    assert_eq!(lines.len(), 6, "3 + 1 + 2 lines");
    let mut seen = Vec::new();
    for line in &lines {
        assert_eq!(line["ok"], true, "{line}");
        let index = line["index"].as_u64().unwrap();
        let variation = line.get("variation").and_then(Value::as_u64);
        let seed = line.get("seed").and_then(Value::as_u64);
        match index {
            0 => assert_eq!(seed, Some(40 + variation.unwrap())),
            1 => assert_eq!((variation, seed), (None, None), "{line}"),
            _ => assert_eq!(seed, variation, "no seed: the base is 0"),
        }
        seen.push((index, variation));
    }
    seen.sort();
    assert_eq!(
        seen,
        [
            (0, Some(0)),
            (0, Some(1)),
            (0, Some(2)),
            (1, None),
            (2, Some(0)),
            (2, Some(1))
        ]
    );
    let happy: Vec<&Value> = lines.iter().filter(|l| l["index"] == 0).collect();
    for (i, a) in happy.iter().enumerate() {
        for b in &happy[i + 1..] {
            assert_ne!(
                a["result"]["frames"], b["result"]["frames"],
                "variations differ"
            );
        }
        // Each variation is exactly the single request with its seed.
        let seed = a["seed"].clone();
        let single = server
            .generate(json!({"label": "happy", "frames": 8, "seed": seed}))
            .await;
        assert_eq!(a["result"]["frames"], single["frames"], "seed {seed}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_raw_request_with_a_seed_matches_the_json_one() {
    let server = BundleServer::start().await;
    let json_answer = server
        .generate(
            json!({"label": "happy", "frames": 5, "seed": 3, "asymmetry": -0.4,
            "timing": {"onset": 0.2, "apex": 0.5, "offset": 0.3}, "output": "displacements"}),
        )
        .await;
    let response = server
        .post_raw(
            "/v1/generate?label=happy&frames=5&seed=3&asymmetry=-0.4&timing=0.2,0.5,0.3&output=displacements&format=json",
        )
        .await;
    assert_eq!(response.status(), 200);
    let raw: Value = response.json().await.unwrap();
    assert_eq!(raw["frames"], json_answer["frames"]);
}
