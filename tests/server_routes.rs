//! Each route over real HTTP on loopback: health, readiness (before load, during warm-up, ready,
//! draining), metrics, model, template, request ids, JSON 404/405.

mod common;

use common::{Req, TestGenerator, TestServer, assert_error, config};
use fc4dfs::server::AppState;
use std::sync::Arc;
use std::time::Duration;

fn generator() -> Arc<TestGenerator> {
    Arc::new(TestGenerator::new(Duration::ZERO))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_model_template_and_metrics() {
    let server = TestServer::start(config(), generator()).await;
    let health: serde_json::Value = server.get_json("/health").await;
    assert_eq!(health, serde_json::json!({"status": "ok"}));

    let model: serde_json::Value = server.get_json("/v1/model").await;
    assert_eq!(model["name"], "test-generator");
    assert_eq!(model["labels"][0], "smile");
    assert_eq!(model["vertex_count"], 256);
    assert_eq!(model["landmark_count"], 68);
    assert_eq!(model["units"], "cm");
    assert_eq!(model["decode_precision"], "f32", "the generator's own");
    assert_eq!(
        model["max_frames"], 120,
        "the server's limit is below the model's 500"
    );
    assert_eq!(
        model["formats"],
        serde_json::json!(["json", "ndjson", "fc4d", "glb"]),
        "no curve formats without an ARKit rig"
    );
    assert_eq!(
        model["rigs"],
        serde_json::json!([{"name": "vertex", "names": []}])
    );
    assert_eq!(model["limits"]["max_batch_items"], 8);

    let obj = server.get("/v1/template").await;
    assert_eq!(obj.headers()["content-type"], "model/obj");
    let text = obj.text().await.unwrap();
    let template = server.generator.template_mesh();
    assert_eq!(
        text.lines().filter(|l| l.starts_with("v ")).count(),
        template.vertices.len()
    );
    assert_eq!(
        text.lines().filter(|l| l.starts_with("f ")).count(),
        template.faces.len()
    );
    let first_v: Vec<f32> = text.lines().find(|l| l.starts_with("v ")).unwrap()[2..]
        .split(' ')
        .map(|x| x.parse().unwrap())
        .collect();
    assert_eq!(first_v, template.vertices[0].to_vec());

    let json: serde_json::Value = server.get_json("/v1/template?format=json").await;
    assert_eq!(json["vertex_count"], 256);
    assert_eq!(
        json["faces"].as_array().unwrap().len(),
        template.faces.len()
    );
    assert_eq!(json["faces"][0], serde_json::json!(template.faces[0]));
    let bad = server.get("/v1/template?format=ply").await;
    assert_error(bad, 422, "validation", Some("format")).await;

    let metrics = server.get("/metrics").await;
    assert!(
        metrics.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/plain")
    );
    let text = metrics.text().await.unwrap();
    assert!(
        text.contains(
            r#"fc4dfs_http_requests_total{route="/v1/model",method="GET",status="200"} 1"#
        ),
        "{text}"
    );
    assert!(text.contains(
        r#"fc4dfs_http_requests_total{route="/v1/template",method="GET",status="422"} 1"#
    ));
    assert!(text.contains("fc4dfs_http_request_duration_seconds_bucket{route=\"/health\""));
    for name in [
        "fc4dfs_queue_depth 0",
        "fc4dfs_in_flight_requests 0",
        "fc4dfs_workers_busy 0",
    ] {
        assert!(text.contains(name), "{name} missing");
    }
    // The warm-up generation ran on the pool: 2 frames, a first-frame time, decode batches.
    assert_eq!(
        common::metric_value(&text, "fc4dfs_frames_generated_total"),
        2.0
    );
    assert!(
        text.contains("fc4dfs_time_to_first_frame_seconds_count 1"),
        "{text}"
    );
    assert!(text.contains("fc4dfs_decode_batch_size_count 2"), "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ready_is_503_until_loaded_and_warmed_up_and_again_while_draining() {
    let generator = Arc::new(TestGenerator::new(Duration::from_millis(250)));
    let state = AppState::new(config()).unwrap();
    let server = TestServer::with_state(state.clone(), generator.clone()).await;
    let ready = server.get("/ready").await;
    let body = assert_error(ready, 503, "unavailable", None).await;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("loading")
    );
    assert_eq!(server.get("/health").await.status(), 200);
    assert_eq!(server.get("/v1/model").await.status(), 503);

    let installing = tokio::spawn({
        let state = state.clone();
        let generator = generator.clone();
        async move { state.install_generator(generator).await }
    });
    // Poll readiness while the warm-up generation (2 frames x 250 ms) runs.
    let mut saw_warming_up = false;
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let response = server.get("/ready").await;
        if response.status() == 200 {
            break;
        }
        assert_eq!(response.status(), 503);
        let body: serde_json::Value = response.json().await.unwrap();
        saw_warming_up |= body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("warming up");
        assert!(std::time::Instant::now() < deadline, "never became ready");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(
        saw_warming_up,
        "/ready said 503 'warming up' during the warm-up generation"
    );
    installing.await.unwrap().unwrap();
    assert_eq!(
        generator.calls.load(std::sync::atomic::Ordering::SeqCst),
        1,
        "one warm-up generation"
    );
    let ready = server.get("/ready").await;
    assert_eq!(ready.status(), 200);
    assert_eq!(
        ready.json::<serde_json::Value>().await.unwrap(),
        serde_json::json!({"status": "ready"})
    );

    state.begin_drain();
    let draining = server.get("/ready").await;
    assert_eq!(draining.status(), 503);
    assert!(draining.text().await.unwrap().contains("draining"));
    assert_eq!(server.get("/health").await.status(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_routes_and_methods_are_json_errors_with_request_ids() {
    let server = TestServer::start(config(), generator()).await;
    let missing = server.get("/v2/nothing").await;
    assert_eq!(missing.status(), 404);
    let id = missing.headers()["x-request-id"]
        .to_str()
        .unwrap()
        .to_string();
    assert_eq!(id.len(), 36, "a UUID: {id}");
    assert_error(missing, 404, "not_found", None).await;

    let wrong_method = server.get("/v1/generate").await;
    assert_error(wrong_method, 405, "bad_request", None).await;

    let mine = server
        .send(Req::get("/health").header("x-request-id", "client-chosen-42"))
        .await;
    assert_eq!(mine.headers()["x-request-id"], "client-chosen-42");
    let other = server.get("/health").await;
    assert_ne!(
        other.headers()["x-request-id"].to_str().unwrap(),
        id,
        "each request gets its own id"
    );
}
