//! README's run command: `fc4dfs serve` on the shipped `models/default` bundle answers a real
//! generation over loopback with exactly the pipeline's frames.

use fc4dfs::core::{GenerateParams, OutputKind, Profile};
use fc4dfs::pipeline::BundleGenerator;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[tokio::test]
async fn serve_default_bundle_streams_the_pipelines_frames() {
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let _server = Server(
        Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
            .args(["serve", "--model", "models/default", "--addr", &addr])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let client = reqwest::Client::new();
    let base = format!("http://{addr}");
    let start = Instant::now();
    loop {
        let ready = client.get(format!("{base}/ready")).send().await;
        if matches!(&ready, Ok(r) if r.status() == 200) {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "server never became ready"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let model: serde_json::Value = client
        .get(format!("{base}/v1/model"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(model["vertex_count"], serde_json::json!(6706));
    assert_eq!(
        model["decode_precision"], "f16",
        "the default decode precision"
    );
    let body =
        serde_json::json!({"label": "high_smile", "frames": 10, "fps": 30, "format": "ndjson"});
    let resp = client
        .post(format!("{base}/v1/generate"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let text = resp.text().await.unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 12, "header, 10 frames, done");

    let generator = BundleGenerator::load(std::path::Path::new("models/default")).unwrap();
    let want = generator
        .generate_all(&GenerateParams {
            label: "high_smile".into(),
            profile: Profile::Return,
            frames: 10,
            fps: 30.0,
            neutral: None,
            intensity: 1.0,
            output: OutputKind::Positions,
            include_landmarks: false,
            controls: Default::default(),
        })
        .unwrap();
    for (i, f) in want.iter().enumerate() {
        let got: Vec<[f32; 3]> = serde_json::from_value(lines[1 + i]["values"].clone()).unwrap();
        assert_eq!(got, f.values, "frame {i}");
    }
}
