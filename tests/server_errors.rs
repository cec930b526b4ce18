//! Error answers over real HTTP: the JSON shape and status of `docs/api.md` for validation (422),
//! malformed JSON (400), content type (415), body size (413), API key (401), a full queue (429),
//! and panics or failures in handlers and workers (500 / in-band errors) that leave the server
//! serving.

mod common;

use base64::Engine as _;
use common::{
    FAIL_LABEL, LineReader, PANIC_IN_HANDLER_LABEL, PANIC_LABEL, Req, TestGenerator, TestServer,
    assert_error, config,
};
use fc4dfs::export::{fc4d, ndjson};
use fc4dfs::server::ServerConfig;
use serde_json::{Value, json};
use std::sync::Arc;
use std::time::Duration;

async fn server_with(config: ServerConfig) -> TestServer {
    TestServer::start(config, Arc::new(TestGenerator::new(Duration::ZERO))).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn validation_errors_are_422_naming_the_field() {
    let server = server_with(config()).await;
    let template = server.generator.template_mesh().vertices.clone();
    let mut nan = template.clone();
    nan[7][1] = f32::NAN;
    let nan_b64 = base64::engine::general_purpose::STANDARD.encode(
        nan.iter()
            .flatten()
            .flat_map(|x| x.to_le_bytes())
            .collect::<Vec<u8>>(),
    );
    let huge: Vec<[f32; 3]> = template
        .iter()
        .map(|v| [v[0] * 1000.0, v[1] * 1000.0, v[2] * 1000.0])
        .collect();
    let cases = [
        (json!({"label": "grin", "frames": 5}), "label"),
        (
            json!({"label": "smile", "frames": 5, "neutral": {"vertices": &template[..10]}}),
            "neutral",
        ),
        (
            json!({"label": "smile", "frames": 5, "neutral": {"vertices_b64": nan_b64}}),
            "neutral",
        ),
        (
            json!({"label": "smile", "frames": 5, "neutral": {"vertices": huge}}),
            "neutral",
        ),
        (json!({"label": "smile", "frames": 121}), "frames"),
        (json!({"label": "smile", "frames": 1}), "frames"),
        (
            json!({"label": "smile", "duration": 30.0, "fps": 30}),
            "duration",
        ),
        (
            json!({"label": "smile", "frames": 5, "duration": 1.0}),
            "frames",
        ),
        (json!({"label": "smile"}), "frames"),
        (json!({"label": "smile", "frames": 5, "fps": 0}), "fps"),
        (json!({"label": "smile", "frames": 5, "fps": 500}), "fps"),
        (
            json!({"label": "smile", "frames": 5, "intensity": 9}),
            "intensity",
        ),
        (
            json!({"label": "smile", "frames": 5, "format": "mp4"}),
            "format",
        ),
        (
            json!({"label": "smile", "frames": 5, "units": "inch"}),
            "units",
        ),
        (
            json!({"label": "smile", "frames": 5, "colour": "red"}),
            "colour",
        ),
        (json!({"label": "smile", "frames": "five"}), "frames"),
        (json!({"frames": 5}), "label"),
        (json!([1, 2]), "request"),
    ];
    for (body, field) in cases {
        let response = server.post_json("/v1/generate", &body).await;
        let error = assert_error(response, 422, "validation", Some(field)).await;
        if field == "neutral" {
            let message = error["error"]["message"].as_str().unwrap();
            assert!(
                message.contains("vertices")
                    || message.contains("NaN")
                    || message.contains("units"),
                "{message}"
            );
        }
    }
    let raw_nan: Vec<u8> = nan.iter().flatten().flat_map(|x| x.to_le_bytes()).collect();
    let response = server
        .send(
            Req::post("/v1/generate?label=smile&frames=3")
                .header("content-type", "application/octet-stream")
                .body(raw_nan),
        )
        .await;
    assert_error(response, 422, "validation", Some("neutral")).await;
    let response = server
        .send(
            Req::post("/v1/generate?label=smile&frames=3")
                .header("content-type", "application/octet-stream")
                .body(vec![0u8; 13]),
        )
        .await;
    assert_error(response, 422, "validation", Some("neutral")).await;
    assert_eq!(
        server
            .generator
            .calls
            .load(std::sync::atomic::Ordering::SeqCst),
        1,
        "no invalid request reached the model"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_json_wrong_content_type_and_oversized_bodies() {
    let server = server_with(ServerConfig {
        body_limit: 4096,
        ..config()
    })
    .await;
    let malformed = server
        .send(
            Req::post("/v1/generate")
                .header("content-type", "application/json")
                .body(r#"{"label": "smile", "frames": "#),
        )
        .await;
    let body = assert_error(malformed, 400, "bad_request", None).await;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("malformed JSON")
    );
    let malformed_batch = server
        .send(
            Req::post("/v1/batch")
                .header("content-type", "application/json")
                .body("not json"),
        )
        .await;
    assert_error(malformed_batch, 400, "bad_request", None).await;

    let text = server
        .send(
            Req::post("/v1/generate")
                .header("content-type", "text/plain")
                .body("hi"),
        )
        .await;
    assert_error(text, 415, "unsupported_media_type", None).await;
    let none = server
        .send(Req::post("/v1/generate").body(r#"{"label":"smile","frames":3}"#))
        .await;
    assert_error(none, 415, "unsupported_media_type", None).await;
    let raw_batch = server
        .send(
            Req::post("/v1/batch")
                .header("content-type", "application/octet-stream")
                .body("x"),
        )
        .await;
    assert_error(raw_batch, 415, "unsupported_media_type", None).await;

    let big = json!({"label": "smile", "frames": 3, "neutral": {"vertices": server.generator.template_mesh().vertices}});
    let too_large = server.post_json("/v1/generate", &big).await;
    assert_error(too_large, 413, "payload_too_large", None).await;
    let raw_large = server
        .send(
            Req::post("/v1/generate?label=smile&frames=3")
                .header("content-type", "application/octet-stream")
                .body(vec![0u8; 8192]),
        )
        .await;
    assert_error(raw_large, 413, "payload_too_large", None).await;
    assert_eq!(server.get("/health").await.status(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_key_guards_v1_only() {
    let server = server_with(ServerConfig {
        api_key: Some("s3cret-key".into()),
        ..config()
    })
    .await;
    let anonymous = server.get("/v1/model").await;
    assert_eq!(anonymous.headers()["www-authenticate"], "Bearer");
    assert_error(anonymous, 401, "unauthorized", None).await;
    let wrong = server
        .send(Req::get("/v1/model").bearer("s3cret-kez"))
        .await;
    assert_error(wrong, 401, "unauthorized", None).await;
    let prefix = server.send(Req::get("/v1/model").bearer("s3cret")).await;
    assert_error(prefix, 401, "unauthorized", None).await;
    let unknown_v1 = server.get("/v1/secret-route").await;
    assert_error(unknown_v1, 401, "unauthorized", None).await;
    let generate = server
        .send(Req::post("/v1/generate").json(json!({"label": "smile", "frames": 3})))
        .await;
    assert_error(generate, 401, "unauthorized", None).await;

    let good = server
        .send(Req::get("/v1/model").bearer("s3cret-key"))
        .await;
    assert_eq!(good.status(), 200);
    let generate = server
        .send(
            Req::post("/v1/generate")
                .bearer("s3cret-key")
                .json(json!({"label": "smile", "frames": 3})),
        )
        .await;
    assert_eq!(generate.status(), 200);
    for open in ["/health", "/ready", "/metrics", "/openapi.json"] {
        assert_eq!(server.get(open).await.status(), 200, "{open} needs no key");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_queue_answers_429_with_retry_after_at_once() {
    let server = server_with(ServerConfig {
        workers: 1,
        queue_depth: 1,
        ..config()
    })
    .await;
    server.generator.set_delay(Duration::from_millis(40));
    let stream = |label: &str| {
        server.send(
            Req::post("/v1/generate")
                .json(json!({"label": label, "frames": 100, "format": "ndjson"})),
        )
    };
    // One job running (its first frame has arrived), one waiting in the queue.
    let mut running = LineReader::new(stream("smile").await);
    running.next_line().await.unwrap();
    running.next_line().await.unwrap();
    let queued = stream("frown").await;
    assert_eq!(queued.status(), 200);
    let started = std::time::Instant::now();
    let refused = stream("smile").await;
    assert!(
        started.elapsed() < Duration::from_millis(500),
        "refused at once"
    );
    assert_eq!(refused.headers()["retry-after"], "1");
    assert_error(refused, 429, "overloaded", None).await;
    let refused_batch = server
        .post_json(
            "/v1/batch",
            &json!({"requests": [{"label": "smile", "frames": 3}]}),
        )
        .await;
    assert_error(refused_batch, 429, "overloaded", None).await;
    let metrics = server.get_text("/metrics").await;
    assert!(
        metrics.contains(r#"fc4dfs_rejected_total{reason="queue_full"} 2"#),
        "{metrics}"
    );
    assert_eq!(common::metric_value(&metrics, "fc4dfs_queue_depth"), 1.0);
    assert_eq!(common::metric_value(&metrics, "fc4dfs_workers_busy"), 1.0);
    drop(running);
    drop(queued);
    server.wait_idle(Duration::from_secs(10)).await;
    let after = server
        .post_json("/v1/generate", &json!({"label": "smile", "frames": 2}))
        .await;
    assert_eq!(after.status(), 200, "capacity comes back");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn max_concurrent_answers_429() {
    let server = server_with(ServerConfig {
        max_concurrent: 1,
        ..config()
    })
    .await;
    server.generator.set_delay(Duration::from_millis(40));
    let mut first = LineReader::new(
        server
            .post_json(
                "/v1/generate",
                &json!({"label": "smile", "frames": 50, "format": "ndjson"}),
            )
            .await,
    );
    first.next_line().await.unwrap();
    let second = server
        .post_json("/v1/generate", &json!({"label": "smile", "frames": 2}))
        .await;
    assert_error(second, 429, "overloaded", None).await;
    drop(first);
    server.wait_idle(Duration::from_secs(10)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn panics_and_failures_become_errors_and_the_server_lives_on() {
    let server = server_with(config()).await;
    // A panic inside the handler (the generator's validate) is caught by the panic layer.
    let handler_panic = server
        .post_json(
            "/v1/generate",
            &json!({"label": PANIC_IN_HANDLER_LABEL, "frames": 3}),
        )
        .await;
    assert_error(handler_panic, 500, "internal", None).await;
    // A panic on the worker: a 500 for whole documents, an error line for streams.
    let worker_panic = server
        .post_json("/v1/generate", &json!({"label": PANIC_LABEL, "frames": 3}))
        .await;
    assert_error(worker_panic, 500, "internal", None).await;
    let stream = server
        .post_json(
            "/v1/generate",
            &json!({"label": PANIC_LABEL, "frames": 3, "format": "ndjson"}),
        )
        .await;
    assert_eq!(stream.status(), 200);
    let sequence = ndjson::read_sequence(stream.bytes().await.unwrap().as_ref()).unwrap();
    assert_eq!((sequence.frames.len(), sequence.done), (1, None));
    assert_eq!(sequence.error.unwrap().kind, "internal");
    // A generator error mid-stream: an error line after the frames made so far, no done line.
    let failing = server
        .post_json(
            "/v1/generate",
            &json!({"label": FAIL_LABEL, "frames": 6, "format": "ndjson"}),
        )
        .await;
    let sequence = ndjson::read_sequence(failing.bytes().await.unwrap().as_ref()).unwrap();
    assert_eq!((sequence.frames.len(), sequence.done), (2, None));
    assert!(sequence.error.unwrap().message.contains("injected failure"));
    let failing = server
        .post_json(
            "/v1/generate",
            &json!({"label": FAIL_LABEL, "frames": 6, "format": "fc4d"}),
        )
        .await;
    let stream = fc4d::read_stream(failing.bytes().await.unwrap().as_ref()).unwrap();
    assert_eq!((stream.frames.len(), stream.frames_sent), (2, 2));
    let error: Value = serde_json::from_str(&stream.error.unwrap()).unwrap();
    assert_eq!(error["error"]["type"], "internal");
    let failing_json = server
        .post_json("/v1/generate", &json!({"label": FAIL_LABEL, "frames": 6}))
        .await;
    assert_error(failing_json, 500, "internal", None).await;
    // Still serving, with nothing left in flight.
    let fine = server
        .post_json("/v1/generate", &json!({"label": "smile", "frames": 3}))
        .await;
    assert_eq!(fine.status(), 200);
    server.wait_idle(Duration::from_secs(5)).await;
    let metrics = server.get_text("/metrics").await;
    assert!(
        metrics.contains(
            r#"fc4dfs_http_requests_total{route="/v1/generate",method="POST",status="500"} 3"#
        ),
        "{metrics}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_request_timeout_ends_slow_requests() {
    let server = server_with(ServerConfig {
        request_timeout: Duration::from_millis(600),
        ..config()
    })
    .await;
    server.generator.set_delay(Duration::from_millis(100));
    let stream = server
        .post_json(
            "/v1/generate",
            &json!({"label": "smile", "frames": 20, "format": "ndjson"}),
        )
        .await;
    let sequence = ndjson::read_sequence(stream.bytes().await.unwrap().as_ref()).unwrap();
    assert!(sequence.frames.len() < 20 && sequence.done.is_none());
    let error = sequence.error.expect("a timeout error line");
    assert_eq!(error.kind, "unavailable");
    assert!(error.message.contains("timed out"), "{}", error.message);
    let document = server
        .post_json("/v1/generate", &json!({"label": "smile", "frames": 20}))
        .await;
    let body = assert_error(document, 503, "unavailable", None).await;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("timed out")
    );
    server.wait_idle(Duration::from_secs(5)).await;
    assert!(
        server
            .generator
            .produced
            .load(std::sync::atomic::Ordering::SeqCst)
            < 2 + 40,
        "timed-out work stopped"
    );
}
