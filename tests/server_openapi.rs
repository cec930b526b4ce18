//! `openapi/openapi.json` must be exactly what the code generates, and `/openapi.json` must serve it.
//! Regenerate the file with `FC4DFS_UPDATE_OPENAPI=1 cargo test --test server_openapi`.

mod common;

use common::{TestGenerator, TestServer};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

fn checked_in_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("openapi")
        .join("openapi.json")
}

#[test]
fn checked_in_openapi_matches_the_code() {
    let generated = fc4dfs::server::openapi::spec_json();
    let path = checked_in_path();
    // Never in CI (which sets `CI`): there the checked-in file must match as it is, even if
    // the variable leaked into the environment (`.ci/run` also unsets it).
    let update = std::env::var_os("FC4DFS_UPDATE_OPENAPI").is_some_and(|v| v == "1")
        && std::env::var_os("CI").is_none_or(|v| v.is_empty() || v == "false" || v == "0");
    if update {
        std::fs::write(&path, generated).expect("write openapi/openapi.json");
        eprintln!("wrote {}", path.display());
        return;
    }
    let on_disk = std::fs::read_to_string(&path).expect("openapi/openapi.json exists");
    assert!(
        on_disk == generated,
        "openapi/openapi.json is stale; regenerate it with `FC4DFS_UPDATE_OPENAPI=1 cargo test --test server_openapi`"
    );
}

#[test]
fn spec_documents_every_route_error_status_and_the_fc4d_stream() {
    let spec: serde_json::Value =
        serde_json::from_str(fc4dfs::server::openapi::spec_json()).unwrap();
    let paths = spec["paths"].as_object().unwrap();
    for route in [
        "/health",
        "/ready",
        "/metrics",
        "/openapi.json",
        "/v1/model",
        "/v1/template",
        "/v1/generate",
        "/v1/batch",
    ] {
        assert!(paths.contains_key(route), "{route} missing");
    }
    let generate = &spec["paths"]["/v1/generate"]["post"];
    for status in [
        "200", "400", "401", "413", "415", "422", "429", "500", "503",
    ] {
        assert!(
            generate["responses"].get(status).is_some(),
            "generate lacks {status}"
        );
    }
    let content = generate["responses"]["200"]["content"].as_object().unwrap();
    for media in [
        "application/json",
        "application/x-ndjson",
        "application/octet-stream",
        "model/gltf-binary",
    ] {
        assert!(content.contains_key(media), "generate 200 lacks {media}");
    }
    assert!(
        generate["responses"]["429"]["headers"]
            .get("Retry-After")
            .is_some()
    );
    let description = spec["info"]["description"].as_str().unwrap();
    assert!(description.contains("FC4D binary stream") && description.contains("u32 vertex count"));
    let schemas = spec["components"]["schemas"].as_object().unwrap();
    for schema in [
        "GenerateRequest",
        "ErrorResponse",
        "SequenceDocument",
        "BatchLine",
        "NdjsonLine",
        "ModelResponse",
    ] {
        assert!(schemas.contains_key(schema), "schema {schema} missing");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_route_serves_the_same_bytes() {
    let server = TestServer::start(
        common::config(),
        Arc::new(TestGenerator::new(Duration::ZERO)),
    )
    .await;
    let response = server.get("/openapi.json").await;
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "application/json");
    let body = response.text().await.unwrap();
    assert_eq!(body, fc4dfs::server::openapi::spec_json());
    if let Ok(on_disk) = std::fs::read_to_string(checked_in_path()) {
        assert_eq!(body, on_disk);
    }
}
