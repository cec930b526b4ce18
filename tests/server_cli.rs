//! `fc4dfs serve` as a process: a missing bundle or a bad key file is a one-line error and exit 1,
//! and the production binary has no demo generator (`--demo` / `FC4DFS_DEMO` are gone).

use std::process::Command;

fn serve(args: &[&str]) -> (i32, String) {
    let output = Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
        .arg("serve")
        .args(args)
        .env("FC4DFS_LOG", "warn")
        .output()
        .expect("run fc4dfs");
    (
        output.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

#[test]
fn a_missing_bundle_is_a_one_line_error() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-bundle");
    let (code, stderr) = serve(&[
        "--model",
        missing.to_str().unwrap(),
        "--addr",
        "127.0.0.1:0",
    ]);
    assert_eq!(code, 1, "{stderr}");
    let last = stderr.lines().last().unwrap_or("");
    assert!(
        last.starts_with("error: no model bundle at ") && last.contains("no-such-bundle"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn an_empty_api_key_file_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let key = dir.path().join("key");
    std::fs::write(&key, "  \n").unwrap();
    let (code, stderr) = serve(&[
        "--model",
        dir.path().join("no-bundle-needed").to_str().unwrap(),
        "--addr",
        "127.0.0.1:0",
        "--api-key-file",
        key.to_str().unwrap(),
    ]);
    assert_eq!(code, 1, "{stderr}");
    assert!(stderr.contains("is empty"), "{stderr}");
}

#[test]
fn the_binary_has_no_demo_generator() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-bundle");
    let (code, stderr) = serve(&["--demo", "--addr", "127.0.0.1:0"]);
    assert!(code > 0, "{code}: {stderr}");
    assert!(stderr.contains("unexpected argument '--demo'"), "{stderr}");
    // The variable alone must not turn a bundle-less server into a synthetic one.
    let output = Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
        .args(["serve", "--addr", "127.0.0.1:0", "--model"])
        .arg(&missing)
        .env("FC4DFS_LOG", "warn")
        .env("FC4DFS_DEMO", "1")
        .output()
        .expect("run fc4dfs");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("no model bundle at"), "{stderr}");
}
