//! `fc4dfs bench --json --quick` on a random bundle over the shipped topology: one JSON object with
//! every figure of `docs/performance.md` present, positive and finite, and the 1/4/16 x
//! ndjson/fc4d HTTP cells.
//! Timings are never asserted.

use fc4dfs::bundle::model::write_random_bundle;
use serde_json::Value;
use std::path::Path;
use std::process::Command;

const TOPOLOGY: &str = "models/default/topology.safetensors";

fn positive(report: &Value, pointer: &str) -> f64 {
    let x = report
        .pointer(pointer)
        .and_then(Value::as_f64)
        .unwrap_or_else(|| panic!("{pointer} is missing or not a number"));
    assert!(x.is_finite() && x > 0.0, "{pointer} = {x}");
    x
}

fn finite(report: &Value, pointer: &str) -> f64 {
    let x = report
        .pointer(pointer)
        .and_then(Value::as_f64)
        .unwrap_or_else(|| panic!("{pointer} is missing or not a number"));
    assert!(x.is_finite(), "{pointer} = {x}");
    x
}

#[test]
fn quick_bench_reports_every_figure() {
    let dir = tempfile::tempdir().unwrap();
    let bundle = dir.path().join("bundle");
    let labels: Vec<String> = ["high_smile", "surprise"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    write_random_bundle(&bundle, Path::new(TOPOLOGY), &labels, 3).unwrap();
    let out_file = dir.path().join("report.json");
    let output = Command::new(env!("CARGO_BIN_EXE_fc4dfs"))
        .args(["bench", "--json", "--quick", "--bundle"])
        .arg(&bundle)
        .arg("--out")
        .arg(&out_file)
        .env("FC4DFS_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "bench failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8(output.stdout).unwrap();
    let report: Value = serde_json::from_str(&stdout).expect("stdout is one JSON object");
    let written: Value =
        serde_json::from_str(&std::fs::read_to_string(&out_file).unwrap()).unwrap();
    assert_eq!(written, report, "--out holds the same report");

    assert_eq!(report["meta"]["bundle"], "random-untrained");
    assert_eq!(report["meta"]["vertex_count"], 6706);
    assert_eq!(report["meta"]["quick"], true);
    assert_eq!(
        report["meta"]["decode_precision"], "f16",
        "the default, as serve's"
    );
    assert!(
        ["debug", "release"].contains(&report["meta"]["build_profile"].as_str().unwrap()),
        "build_profile"
    );
    assert!(report["meta"]["timestamp"].as_str().unwrap().ends_with('Z'));
    // in a checkout, the binary under test was built from its commit (build.rs), and says so
    if let Some(checkout) = report["meta"]["git_commit"].as_str() {
        assert_eq!(report["meta"]["binary_git_commit"].as_str(), Some(checkout));
    }
    for p in [
        "/meta/cpus",
        "/meta/threads/rayon",
        "/meta/threads/candle",
        "/meta/threads/inference_workers",
        "/meta/elapsed_s",
        "/matmul/gflops",
        "/matmul/ms",
        "/rollout/ms_per_frame",
        "/decoder/decode_flops_per_frame",
        "/decoder/encode_flops",
        "/decoder/fixed_chunk_decode_ms",
        "/decode_flops_per_frame",
        "/dense_decode_flops_per_frame",
        "/encode_flops",
        "/ttff_first_generated_ms/in_process",
        "/ttff_first_generated_ms/http",
        "/meta/threads/tokio_workers",
        "/decoder/encode_ms",
        "/decoder/pipeline_decode_ms",
        "/decoder/batch8_speedup_over_1",
        "/decoder/batch32_speedup_over_8",
        "/in_process/pipeline/neutral_frame_ms",
        "/in_process/pipeline/ttff_ms",
        "/in_process/pipeline/total_ms",
    ] {
        positive(&report, p);
    }
    assert!(report["decoder"]["cross_request_batching_worth_it"].is_boolean());
    // batch 1 over 8 within each round: as many rounds as runs, the median between its quartiles
    let rounds = &report["decoder"]["batch1_over_8_rounds"];
    assert_eq!(rounds["rounds"], report["decoder"]["runs"]);
    let (low, mid, high) = (
        positive(&report, "/decoder/batch1_over_8_rounds/quartile_low"),
        positive(&report, "/decoder/batch1_over_8_rounds/median"),
        positive(&report, "/decoder/batch1_over_8_rounds/quartile_high"),
    );
    assert!(low <= mid && mid <= high, "{low} {mid} {high}");
    // one decode per rayon thread side by side, against batch 8 over the pool in each round
    let side = &report["decoder"]["side_by_side"];
    match report["meta"]["threads"]["rayon"].as_u64() {
        Some(threads) if threads >= 2 => {
            assert_eq!(side["decodes"].as_u64(), Some(threads));
            assert_eq!(
                side["batch1_over_pooled_8"]["rounds"],
                report["decoder"]["runs"]
            );
            for p in [
                "/decoder/side_by_side/frames_per_block",
                "/decoder/side_by_side/batch1_ms_per_frame",
                "/decoder/side_by_side/batch8_ms_per_frame",
                "/decoder/side_by_side/batch1_over_pooled_8/median",
                "/decoder/side_by_side/batch8_over_pooled_8/median",
            ] {
                positive(&report, p);
            }
        }
        _ => assert!(side.is_null(), "one thread has no side-by-side decodes"),
    }
    assert_eq!(
        report["decode_flops_per_frame"], report["decoder"]["decode_flops_per_frame"],
        "the headline is the decoder's per-frame count"
    );
    // a bundle's decoder is frozen: its slot-first up-sampling does less than the dense maths
    assert!(
        report["decode_flops_per_frame"].as_f64() < report["dense_decode_flops_per_frame"].as_f64()
    );
    let pipeline = &report["in_process"]["pipeline"];
    assert!(pipeline["ttff_ms"].as_f64() > pipeline["neutral_frame_ms"].as_f64());
    assert_eq!(
        report["ttff_first_generated_ms"]["in_process"], pipeline["ttff_ms"],
        "the headline is the pipeline's frame 1"
    );
    assert!(report["warnings"].is_array());

    let cases = report["rollout"]["cases"].as_array().unwrap();
    let frames: Vec<u64> = cases
        .iter()
        .map(|c| c["frames"].as_u64().unwrap())
        .collect();
    assert_eq!(frames, [30, 120]);
    for i in 0..cases.len() {
        positive(&report, &format!("/rollout/cases/{i}/ms_per_call"));
        positive(&report, &format!("/rollout/cases/{i}/ms_per_frame"));
    }

    let batches = report["decoder"]["batches"].as_array().unwrap();
    let sizes: Vec<u64> = batches
        .iter()
        .map(|b| b["batch"].as_u64().unwrap())
        .collect();
    assert_eq!(sizes, [1, 8, 32]);
    for (i, batch) in batches.iter().enumerate() {
        for key in [
            "ms_per_call",
            "ms_per_frame",
            "frames_per_s",
            "gflops",
            "fraction_of_matmul",
        ] {
            positive(&report, &format!("/decoder/batches/{i}/{key}"));
        }
        let (low, high) = (
            positive(
                &report,
                &format!("/decoder/batches/{i}/ms_per_frame_quartiles/0"),
            ),
            positive(
                &report,
                &format!("/decoder/batches/{i}/ms_per_frame_quartiles/1"),
            ),
        );
        let median = batch["ms_per_frame"].as_f64().unwrap();
        assert!(low <= median && median <= high, "{low} {median} {high}");
        // the roofline beside the batch: one matmul after each timed call (those calls cold,
        // timed apart from the batch's back-to-back `ms_per_frame`)
        for key in [
            "pairs",
            "ms_per_frame",
            "matmul_gflops",
            "fraction_of_matmul",
            "dense_fraction_of_matmul",
        ] {
            positive(&report, &format!("/decoder/batches/{i}/interleaved/{key}"));
        }
        let interleaved = &batch["interleaved"];
        assert!(
            interleaved["dense_fraction_of_matmul"].as_f64()
                > interleaved["fraction_of_matmul"].as_f64(),
            "the maths as written count more FLOPs than the frozen decoder runs"
        );
    }

    for format in ["ndjson", "fc4d"] {
        for key in ["neutral_frame_ms", "ttff_ms", "total_ms", "bytes"] {
            positive(&report, &format!("/in_process/server_job/{format}/{key}"));
        }
        for key in ["ms", "ms_per_frame", "bytes", "mb_per_s"] {
            positive(&report, &format!("/encoding/formats/{format}/{key}"));
        }
        positive(&report, &format!("/breakdown/{format}/http_total_ms"));
        finite(&report, &format!("/breakdown/{format}/dominant_share"));
        let components = report["breakdown"][format]["components_ms"]
            .as_object()
            .unwrap();
        for key in [
            "rollout",
            "decode",
            "frame_assembly",
            "response_encoding",
            "server_job_overhead",
            "network",
        ] {
            assert!(
                components.contains_key(key),
                "breakdown {format} lacks {key}"
            );
            finite(&report, &format!("/breakdown/{format}/components_ms/{key}"));
        }
        // a request on the template waits for no identity encode (its features are cached)
        assert!(!components.contains_key("identity_encode"));
        let dominant = report["breakdown"][format]["dominant"].as_str().unwrap();
        assert!(components.contains_key(dominant), "dominant {dominant}");
    }

    let cells = report["http"]["cells"].as_array().unwrap();
    let mut seen: Vec<(String, u64)> = cells
        .iter()
        .map(|c| {
            (
                c["format"].as_str().unwrap().to_string(),
                c["clients"].as_u64().unwrap(),
            )
        })
        .collect();
    seen.sort();
    let mut want: Vec<(String, u64)> = ["ndjson", "fc4d"]
        .iter()
        .flat_map(|f| [1, 4, 16].map(|c| (f.to_string(), c)))
        .collect();
    want.sort();
    assert_eq!(seen, want, "one HTTP cell per format and client count");
    for (i, cell) in cells.iter().enumerate() {
        let clients = cell["clients"].as_u64().unwrap();
        assert_eq!(cell["errors"], 0, "cell {i} had failed requests");
        assert!(cell["requests"].as_u64().unwrap() >= clients, "cell {i}");
        for key in [
            "wall_s",
            "requests_per_s",
            "frames_per_s",
            "latency_ms_p50",
            "latency_ms_max",
            "ttfb_ms_p50",
            "ttff_ms_p50",
            "response_bytes",
        ] {
            positive(&report, &format!("/http/cells/{i}/{key}"));
        }
        let p50 = cell["latency_ms_p50"].as_f64().unwrap();
        let max = cell["latency_ms_max"].as_f64().unwrap();
        assert!(max >= p50, "cell {i}: max {max} < p50 {p50}");
        // a quick cell has a handful of requests: too few for a p99, which must then be absent
        let requests = cell["requests"].as_u64().unwrap();
        assert_eq!(
            cell["latency_ms_p99"].is_null(),
            requests < fc4dfs::bench::MIN_P99_SAMPLES as u64,
            "cell {i}: {requests} requests"
        );
        // frame 1 comes after frame 0, which comes after the header
        let (ttfb, ttff) = (
            cell["ttfb_ms_p50"].as_f64().unwrap(),
            cell["ttff_ms_p50"].as_f64().unwrap(),
        );
        assert!(
            ttff >= ttfb,
            "cell {i}: first generated frame {ttff} before the first byte {ttfb}"
        );
    }
}
