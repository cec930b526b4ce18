//! Stress behaviour: a client that disconnects stops its work; shutdown drains in-flight streams
//! (in-process via a shutdown future, and the real binary under SIGTERM); the grace period bounds
//! the drain.

mod common;

use common::{LineReader, TestGenerator, TestServer, config};
use fc4dfs::server::ServerConfig;
use serde_json::json;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_disconnects_mid_stream_stops_its_work() {
    let server = TestServer::start(config(), Arc::new(TestGenerator::new(Duration::ZERO))).await;
    server.generator.set_delay(Duration::from_millis(15));
    let before = server.generator.produced.load(Ordering::SeqCst);
    for format in ["ndjson", "fc4d"] {
        let client = reqwest::Client::new();
        let response = client
            .post(server.url("/v1/generate"))
            .json(&json!({"label": "smile", "frames": 120, "format": format}))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), 200);
        let mut response = response;
        let mut received = 0;
        while received < 3 * 1024 {
            received += response.chunk().await.unwrap().unwrap().len();
        }
        assert!(server.metric("fc4dfs_in_flight_requests").await >= 1.0);
        drop(response);
        drop(client);
        server.wait_idle(Duration::from_secs(5)).await;
    }
    let produced = server.generator.produced.load(Ordering::SeqCst) - before;
    assert!(
        produced < 120,
        "work stopped early: {produced} of 2 x 120 frames made"
    );

    // A whole-document request whose client gives up before the answer.
    let before = server.generator.produced.load(Ordering::SeqCst);
    let url = server.url("/v1/generate");
    let request = tokio::spawn(async move {
        reqwest::Client::new()
            .post(url)
            .json(&json!({"label": "smile", "frames": 120}))
            .send()
            .await
    });
    tokio::time::sleep(Duration::from_millis(200)).await;
    request.abort();
    server.wait_idle(Duration::from_secs(5)).await;
    let produced = server.generator.produced.load(Ordering::SeqCst) - before;
    assert!(
        produced < 120,
        "JSON work stopped early too: {produced} of 120"
    );
    assert_eq!(server.get("/health").await.status(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_lets_in_flight_streams_finish_then_returns() {
    let mut server =
        TestServer::start(config(), Arc::new(TestGenerator::new(Duration::ZERO))).await;
    server.generator.set_delay(Duration::from_millis(30));
    let response = server
        .post_json(
            "/v1/generate",
            &json!({"label": "frown", "frames": 20, "format": "ndjson"}),
        )
        .await;
    let mut lines = LineReader::new(response);
    lines.next_line().await.unwrap();
    lines.next_line().await.unwrap();
    server.shutdown();
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert!(server.state.is_draining());
    let fresh = reqwest::Client::new();
    let late = tokio::time::timeout(
        Duration::from_millis(500),
        fresh.get(server.url("/health")).send(),
    )
    .await;
    assert!(
        !matches!(late, Ok(Ok(ref r)) if r.status() == 200),
        "no new connections while draining"
    );
    let mut frames = 1;
    let mut last = String::new();
    while let Some(line) = lines.next_line().await {
        last = line;
        frames += 1;
    }
    assert_eq!(last, r#"{"done":true,"frames":20}"#, "the stream finished");
    assert_eq!(frames, 21);
    let task = server.task.take().unwrap();
    let result = tokio::time::timeout(Duration::from_secs(5), task)
        .await
        .expect("serve returned")
        .unwrap();
    assert!(result.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drain_grace_bounds_the_wait() {
    let config = ServerConfig {
        drain_grace: Duration::from_millis(300),
        ..config()
    };
    let mut server = TestServer::start(config, Arc::new(TestGenerator::new(Duration::ZERO))).await;
    server.generator.set_delay(Duration::from_millis(50));
    let response = server
        .post_json(
            "/v1/generate",
            &json!({"label": "frown", "frames": 100, "format": "ndjson"}),
        )
        .await;
    let mut lines = LineReader::new(response);
    lines.next_line().await.unwrap();
    let started = Instant::now();
    server.shutdown();
    let task = server.task.take().unwrap();
    let result = tokio::time::timeout(Duration::from_secs(3), task)
        .await
        .expect("serve returned after the grace")
        .unwrap();
    assert!(result.is_ok());
    assert!(
        started.elapsed() >= Duration::from_millis(300)
            && started.elapsed() < Duration::from_secs(2)
    );
}

/// The real binary: SIGTERM during a stream lets it complete, then the process exits 0.
/// Serves a small random bundle (shipped topology, untrained networks): no trained model needed.
#[test]
fn sigterm_during_a_stream_completes_it_and_exits_zero() {
    let bundle = tempfile::tempdir().unwrap();
    let labels = vec!["happy".to_string(), "surprise".to_string()];
    fc4dfs::bundle::model::write_random_bundle(
        bundle.path(),
        std::path::Path::new("models/default/topology.safetensors"),
        &labels,
        3,
    )
    .unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
        .arg("serve")
        .arg("--model")
        .arg(bundle.path())
        .args([
            "--addr",
            "127.0.0.1:0",
            "--drain-grace",
            "20",
            "--workers",
            "1",
        ])
        .env("NO_COLOR", "1")
        .env("FC4DFS_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start fc4dfs serve");
    let stderr = BufReader::new(child.stderr.take().unwrap());
    let (addr_tx, addr_rx) = std::sync::mpsc::channel::<String>();
    let log = std::thread::spawn(move || {
        let mut lines = Vec::new();
        for line in stderr.lines().map_while(Result::ok) {
            if let Some(rest) = line.split("listening on ").nth(1) {
                let addr: String = rest
                    .chars()
                    .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == ':')
                    .collect();
                let _ = addr_tx.send(addr);
            }
            lines.push(line);
        }
        lines
    });
    let addr = addr_rx
        .recv_timeout(Duration::from_secs(20))
        .expect("the server logs its address");
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let (frames, last) = runtime.block_on(async {
        let client = reqwest::Client::new();
        let deadline = Instant::now() + Duration::from_secs(20);
        while client
            .get(format!("http://{addr}/ready"))
            .send()
            .await
            .map(|r| r.status() != 200)
            .unwrap_or(true)
        {
            assert!(Instant::now() < deadline, "never ready");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let response = client
            .post(format!("http://{addr}/v1/generate"))
            .json(&json!({"label": "happy", "frames": 25, "format": "ndjson"}))
            .send()
            .await
            .unwrap();
        let mut lines = LineReader::new(response);
        lines.next_line().await.unwrap();
        lines.next_line().await.unwrap();
        let status = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
        let mut frames = 1;
        let mut last = String::new();
        while let Some(line) = lines.next_line().await {
            last = line;
            frames += 1;
        }
        (frames, last)
    });
    assert_eq!(last, r#"{"done":true,"frames":25}"#);
    assert_eq!(frames, 26);
    let deadline = Instant::now() + Duration::from_secs(15);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("the server did not exit after SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let lines = log.join().unwrap();
    assert!(
        status.success(),
        "exit status {status:?}; log:\n{}",
        lines.join("\n")
    );
    assert!(
        lines.iter().any(|l| l.contains("SIGTERM received")),
        "{}",
        lines.join("\n")
    );
}
