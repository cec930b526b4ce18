//! The server under hostile clients, over real HTTP and raw TCP: clients that stop reading
//! (streams and whole documents), the response budget, invented methods in metrics, and
//! non-finite query values.

mod common;

use common::{TestGenerator, TestServer, assert_error, config};
use fc4dfs::server::ServerConfig;
use serde_json::{Value, json};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpSocket, TcpStream};

/// A raw TCP client with a 4 KiB receive buffer that sends `body` to `/v1/generate` and then
/// never reads: its window closes after a few KiB.
async fn stalled_client(addr: SocketAddr, body: &Value) -> TcpStream {
    let socket = TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let mut stream = socket.connect(addr).await.unwrap();
    let data = serde_json::to_vec(body).unwrap();
    let head = format!(
        "POST /v1/generate HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        data.len()
    );
    stream.write_all(head.as_bytes()).await.unwrap();
    stream.write_all(&data).await.unwrap();
    stream
}

async fn start(config: ServerConfig) -> TestServer {
    TestServer::start(config, Arc::new(TestGenerator::new(Duration::ZERO))).await
}

/// Poll `metric` until `want(value)`, or panic after `timeout` with the last value.
async fn wait_for(
    server: &TestServer,
    metric: &str,
    timeout: Duration,
    want: impl Fn(f64) -> bool,
) {
    let deadline = Instant::now() + timeout;
    loop {
        let value = server.metric(metric).await;
        if want(value) {
            return;
        }
        assert!(Instant::now() < deadline, "{metric} stayed at {value}");
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

/// 500 frames of the 256-vertex test mesh: about 5 MB of NDJSON, far more than a stalled
/// client's window and the socket buffers take.
fn long_ndjson() -> Value {
    json!({"label": "smile", "frames": 500, "format": "ndjson"})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_that_stop_reading_free_their_workers_at_the_deadline() {
    let server = start(ServerConfig {
        max_frames: 500,
        request_timeout: Duration::from_secs(2),
        // Longer than the test: here only the deadline may free the workers.
        write_timeout: Duration::from_secs(120),
        ..config()
    })
    .await;
    let clients = [
        stalled_client(server.addr, &long_ndjson()).await,
        stalled_client(server.addr, &long_ndjson()).await,
    ];
    // Both workers are held by clients that do not read...
    tokio::time::sleep(Duration::from_millis(1000)).await;
    assert_eq!(server.metric("fc4dfs_workers_busy").await, 2.0);
    // ... until the deadline, when their jobs are abandoned and the workers are free.
    wait_for(
        &server,
        "fc4dfs_workers_busy",
        Duration::from_secs(10),
        |v| v == 0.0,
    )
    .await;
    assert_eq!(server.metric("fc4dfs_jobs_abandoned_total").await, 2.0);
    let fresh = server
        .post_json("/v1/generate", &json!({"label": "smile", "frames": 10}))
        .await;
    assert_eq!(fresh.status(), 200);
    drop(clients);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_that_takes_no_bytes_is_closed_at_the_write_timeout() {
    let server = start(ServerConfig {
        max_frames: 500,
        request_timeout: Duration::from_secs(60),
        write_timeout: Duration::from_millis(500),
        ..config()
    })
    .await;
    let client = stalled_client(server.addr, &long_ndjson()).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(server.metric("fc4dfs_in_flight_requests").await, 1.0);
    // Long before the 60 s deadline the connection is dropped: slot, worker and job released.
    let t0 = Instant::now();
    server.wait_idle(Duration::from_secs(10)).await;
    assert!(t0.elapsed() < Duration::from_secs(10));
    drop(client);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unread_documents_hold_their_slot_and_the_response_budget() {
    let server = start(ServerConfig {
        max_frames: 500,
        request_timeout: Duration::from_secs(3),
        write_timeout: Duration::from_secs(120),
        // Smaller than one 500-frame document (about 5 MB): one document takes all of it.
        response_budget: 1024 * 1024,
        ..config()
    })
    .await;
    let document = json!({"label": "smile", "frames": 500, "format": "json"});
    let stalled = stalled_client(server.addr, &document).await;
    // The document is finished, but its client has not taken it: the admission slot and the
    // budget stay held (they were released before the body was written).
    wait_for(
        &server,
        "fc4dfs_response_bytes_held",
        Duration::from_secs(10),
        |v| v > 1e6,
    )
    .await;
    assert_eq!(server.metric("fc4dfs_in_flight_requests").await, 1.0);
    assert_eq!(server.metric("fc4dfs_workers_busy").await, 0.0);
    // A second document cannot be handed over while the first holds the budget: its worker
    // waits for room until the deadline, then gives up.
    let second = server.post_json("/v1/generate", &document).await;
    assert_error(second, 503, "unavailable", None).await;
    // Streams do not need the budget.
    let stream = server
        .post_json(
            "/v1/generate",
            &json!({"label": "smile", "frames": 5, "format": "ndjson"}),
        )
        .await;
    assert_eq!(stream.status(), 200);
    assert!(
        stream
            .text()
            .await
            .unwrap()
            .ends_with("{\"done\":true,\"frames\":5}\n")
    );
    // The stalled client leaves: its document, slot and budget are released.
    drop(stalled);
    wait_for(
        &server,
        "fc4dfs_response_bytes_held",
        Duration::from_secs(10),
        |v| v == 0.0,
    )
    .await;
    let third = server.post_json("/v1/generate", &document).await;
    assert_eq!(third.status(), 200);
    let body: Value = third.json().await.unwrap();
    assert_eq!(body["frames"].as_array().unwrap().len(), 500);
    server.wait_idle(Duration::from_secs(10)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_neutrals_are_refused_by_count_without_being_built() {
    let server = start(ServerConfig {
        body_limit: 16 * 1024 * 1024,
        ..config()
    })
    .await;
    let vertices = common::GRID * common::GRID;
    // One row too many, then a million: refused naming the neutral, never sized from the body.
    for rows in [vertices + 1, 1_000_000] {
        let body = json!({"label": "smile", "frames": 5, "neutral": {"vertices": vec![[0.0, 0.0, 0.0]; rows]}});
        let response = server.post_json("/v1/generate", &body).await;
        let error = assert_error(response, 422, "validation", Some("neutral")).await;
        let message = error["error"]["message"].as_str().unwrap();
        assert!(
            message.contains(&format!("more than {vertices} vertices")),
            "{message}"
        );
    }
    // An OBJ neutral with the template's vertices and one face line of a million corners:
    // faces of a neutral are only checked, so this is an ordinary request.
    let template = server.generator.template_mesh().clone();
    let mut obj: String = template
        .vertices
        .iter()
        .map(|v| format!("v {} {} {}\n", v[0], v[1], v[2]))
        .collect();
    obj.push('f');
    obj.push_str(&" 1".repeat(1_000_000));
    obj.push('\n');
    let body = json!({"label": "smile", "frames": 3, "neutral": {"obj": obj}});
    let response = server.post_json("/v1/generate", &body).await;
    assert_eq!(response.status(), 200);
    // A raw-form body larger than any neutral of the model is refused by its length.
    let response = server
        .send(
            common::Req::post("/v1/generate?label=smile&frames=3")
                .header("content-type", "application/octet-stream")
                .body(vec![0u8; (vertices + 1) * 12]),
        )
        .await;
    assert_error(response, 422, "validation", Some("neutral")).await;
    // The cheap checks come first: a bad label is refused whatever the neutral holds.
    let body =
        json!({"label": "grin", "frames": 5, "neutral": {"vertices": vec![[0.0, 0.0, 0.0]; 1000]}});
    let response = server.post_json("/v1/generate", &body).await;
    assert_error(response, 422, "validation", Some("label")).await;
    server.wait_idle(Duration::from_secs(10)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn invented_methods_do_not_create_metric_series() {
    let server = start(config()).await;
    for i in 0..50 {
        let method = reqwest::Method::from_bytes(format!("M{i}").as_bytes()).unwrap();
        let response = server
            .send(common::Req {
                method,
                path: "/v1/generate".into(),
                ..Default::default()
            })
            .await;
        assert_eq!(response.status(), 405);
    }
    let text = server.get_text("/metrics").await;
    assert!(!text.contains("method=\"M"), "{text}");
    let other = text
        .lines()
        .find(|l| l.starts_with("fc4dfs_http_requests_total") && l.contains("method=\"other\""))
        .unwrap_or_else(|| panic!("no method=\"other\" series:\n{text}"));
    assert!(other.ends_with(" 50"), "{other}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn non_finite_query_values_are_refused_naming_the_field() {
    let server = start(config()).await;
    for (query, field) in [
        ("frames=5&fps=NaN", "fps"),
        ("frames=5&fps=inf", "fps"),
        ("frames=5&intensity=inf", "intensity"),
        ("frames=5&intensity=-inf", "intensity"),
        ("frames=5&intensity=NaN", "intensity"),
        ("duration=inf", "duration"),
    ] {
        let path = format!("/v1/generate?label=smile&{query}");
        let response = server
            .send(common::Req::post(&path).header("content-type", "application/octet-stream"))
            .await;
        let body = assert_error(response, 422, "validation", Some(field)).await;
        assert!(
            body["error"]["message"]
                .as_str()
                .unwrap()
                .contains("finite"),
            "{path}: {body}"
        );
    }
}
