//! `POST /v1/generate` and `/v1/batch` over real HTTP: every format parsed back (JSON document,
//! NDJSON line by line, FC4D with the project's reader, GLB with the `gltf` crate) and compared with
//! the test generator's frames; the neutral's forms, units, duration and the raw binary form.

mod common;

use base64::Engine as _;
use common::{
    LineReader, Req, TestGenerator, TestServer, assert_error, assert_frames_close, config,
    khronos_validate, params,
};
use fc4dfs::core::{Frame, OutputKind, Profile};
use fc4dfs::export::{fc4d, json, ndjson};
use serde_json::json;
use std::sync::Arc;
use std::time::{Duration, Instant};

async fn server() -> TestServer {
    TestServer::start(config(), Arc::new(TestGenerator::new(Duration::ZERO))).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_document_matches_the_generator() {
    let server = server().await;
    let response = server
        .post_json(
            "/v1/generate",
            &json!({"label": "smile", "frames": 6, "fps": 24}),
        )
        .await;
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "application/json");
    let sequence = json::from_slice(&response.bytes().await.unwrap()).unwrap();
    assert_eq!(sequence.header.label, "smile");
    assert_eq!(sequence.header.profile, "return");
    assert_eq!(
        (
            sequence.header.frames,
            sequence.header.fps,
            sequence.header.vertex_count
        ),
        (6, 24.0, 256)
    );
    assert_eq!(
        (
            sequence.header.output.as_str(),
            sequence.header.units.as_str()
        ),
        ("positions", "cm")
    );
    let expected = server.generator.expected(&params("smile", 6, 24.0));
    assert_eq!(sequence.frames, expected, "JSON floats round-trip exactly");
    assert_eq!(
        sequence.frames[0].values,
        server.generator.template_mesh().vertices,
        "frame 0 is the neutral"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ndjson_streams_frames_as_they_are_produced() {
    let server = server().await;
    server.generator.set_delay(Duration::from_millis(80));
    let started = Instant::now();
    let body = json!({"label": "frown", "frames": 8, "fps": 30, "profile": "hold", "include_landmarks": true});
    let response = server
        .send(
            Req::post("/v1/generate")
                .header("accept", "application/x-ndjson")
                .json(body),
        )
        .await;
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "application/x-ndjson");
    let mut lines = LineReader::new(response);
    let header: serde_json::Value =
        serde_json::from_str(&lines.next_line().await.unwrap()).unwrap();
    assert_eq!(header["frames"], 8);
    assert_eq!(header["landmark_count"], 68);
    let mut p = params("frown", 8, 30.0);
    p.profile = Profile::Hold;
    p.include_landmarks = true;
    let expected = server.generator.expected(&p);
    let mut text = Vec::new();
    let mut first_frame_at = None;
    for want in &expected {
        let line = lines.next_line().await.unwrap();
        first_frame_at.get_or_insert(started.elapsed());
        let record: fc4dfs::export::FrameRecord = serde_json::from_str(&line).unwrap();
        assert_eq!(&record.clone().into_frame(), want, "frame {}", want.index);
        text.push(line);
    }
    let done = lines.next_line().await.unwrap();
    let finished_at = started.elapsed();
    assert_eq!(done, r#"{"done":true,"frames":8}"#);
    assert!(lines.next_line().await.is_none());
    let first = first_frame_at.unwrap();
    assert!(
        finished_at - first >= Duration::from_millis(400),
        "the first frame ({first:?}) must arrive well before the end ({finished_at:?})"
    );
    // The library reader accepts the same stream.
    let mut all = serde_json::to_vec(&header).unwrap();
    all.push(b'\n');
    for line in text {
        all.extend(line.into_bytes());
        all.push(b'\n');
    }
    all.extend(done.into_bytes());
    let sequence = ndjson::read_sequence(all.as_slice()).unwrap();
    assert_eq!(sequence.frames, expected);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fc4d_stream_reads_back_with_the_reader() {
    let server = server().await;
    let body = json!({"label": "smile", "frames": 5, "fps": 60, "output": "displacements", "include_landmarks": true});
    let response = server
        .send(
            Req::post("/v1/generate")
                .header("accept", "application/octet-stream")
                .json(body),
        )
        .await;
    assert_eq!(response.status(), 200);
    assert_eq!(
        response.headers()["content-type"],
        "application/octet-stream"
    );
    let bytes = response.bytes().await.unwrap();
    let stream = fc4d::read_stream(bytes.as_ref()).unwrap();
    assert_eq!(
        (
            stream.header.vertex_count,
            stream.header.landmark_count,
            stream.header.frame_count
        ),
        (256, 68, 5)
    );
    assert_eq!(stream.header.fps, 60.0);
    assert!(
        stream.header.displacements()
            && stream.header.has_landmarks()
            && !stream.header.f16_values()
    );
    assert_eq!((stream.frames_sent, stream.error.as_deref()), (5, None));
    let mut p = params("smile", 5, 60.0);
    p.output = OutputKind::Displacements;
    p.include_landmarks = true;
    assert_eq!(stream.frames, server.generator.expected(&p));
    assert!(
        stream.frames[0].values.iter().flatten().all(|&d| d == 0.0),
        "frame 0 displaces nothing"
    );

    let half = server
        .post_json("/v1/generate", &json!({"label": "smile", "frames": 5, "fps": 60, "format": "fc4d", "precision": "f16"}))
        .await
        .bytes()
        .await
        .unwrap();
    let stream = fc4d::read_stream(half.as_ref()).unwrap();
    assert!(stream.header.f16_values());
    assert_eq!(half.len(), fc4d::HEADER_LEN + 5 * (1 + 4 + 256 * 6) + 5);
    assert_frames_close(
        &stream.frames,
        &server.generator.expected(&params("smile", 5, 60.0)),
        1e-3,
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn glb_holds_the_sequence_as_morph_target_animation() {
    let server = server().await;
    let (frames, fps) = (7usize, 12.0f32);
    let response = server
        .post_json(
            "/v1/generate",
            &json!({"label": "frown", "frames": frames, "fps": fps, "format": "glb"}),
        )
        .await;
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "model/gltf-binary");
    let bytes = response.bytes().await.unwrap();
    if let Some(path) = std::env::var_os("FC4DFS_GLB_OUT") {
        std::fs::write(path, &bytes).unwrap();
    }
    khronos_validate(&bytes);
    let (document, buffers, _) = gltf::import_slice(&bytes).expect("a valid GLB");
    let expected = server.generator.expected(&params("frown", frames, fps));
    let neutral = &server.generator.template_mesh().vertices;
    let mesh = document.meshes().next().unwrap();
    let primitive = mesh.primitives().next().unwrap();
    let reader = primitive.reader(|b| Some(&buffers[b.index()]));
    let positions: Vec<[f32; 3]> = reader.read_positions().unwrap().collect();
    assert_eq!(&positions, neutral);
    let normals: Vec<[f32; 3]> = reader.read_normals().unwrap().collect();
    assert!(
        normals
            .iter()
            .all(|n| ((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt() - 1.0).abs() < 1e-5)
    );
    let indices: Vec<u32> = reader.read_indices().unwrap().into_u32().collect();
    let faces: Vec<u32> = server
        .generator
        .template_mesh()
        .faces
        .iter()
        .flatten()
        .copied()
        .collect();
    assert_eq!(indices, faces);
    let targets: Vec<Frame> = reader
        .read_morph_targets()
        .enumerate()
        .map(|(i, (deltas, _, _))| Frame {
            index: i,
            time: i as f32 / fps,
            values: deltas
                .unwrap()
                .zip(neutral)
                .map(|(d, n)| [n[0] + d[0], n[1] + d[1], n[2] + d[2]])
                .collect(),
            landmarks: None,
        })
        .collect();
    assert_frames_close(&targets, &expected, 1e-5);
    assert_eq!(mesh.weights().unwrap().len(), frames);

    let animation = document.animations().next().unwrap();
    let channel = animation.channels().next().unwrap();
    assert_eq!(
        channel.target().property(),
        gltf::animation::Property::MorphTargetWeights
    );
    assert_eq!(
        channel.sampler().interpolation(),
        gltf::animation::Interpolation::Linear
    );
    let channel_reader = channel.reader(|b| Some(&buffers[b.index()]));
    let times: Vec<f32> = channel_reader.read_inputs().unwrap().collect();
    assert_eq!(
        times,
        (0..frames).map(|i| i as f32 / fps).collect::<Vec<_>>()
    );
    let Some(gltf::animation::util::ReadOutputs::MorphTargetWeights(weights)) =
        channel_reader.read_outputs()
    else {
        panic!("weights output expected");
    };
    let weights: Vec<f32> = weights.into_f32().collect();
    assert_eq!(weights.len(), frames * frames);
    for key in 0..frames {
        for target in 0..frames {
            assert_eq!(
                weights[key * frames + target],
                if key == target { 1.0 } else { 0.0 }
            );
        }
    }

    let step = server
        .post_json("/v1/generate", &json!({"label": "frown", "frames": 3, "fps": 10, "format": "glb", "interpolation": "step"}))
        .await
        .bytes()
        .await
        .unwrap();
    let (document, _, _) = gltf::import_slice(&step).unwrap();
    let sampler_interpolation = document
        .animations()
        .next()
        .unwrap()
        .channels()
        .next()
        .unwrap()
        .sampler()
        .interpolation();
    assert_eq!(sampler_interpolation, gltf::animation::Interpolation::Step);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn raw_binary_form_takes_the_neutral_as_f32_le() {
    let server = server().await;
    let neutral: Vec<[f32; 3]> = server
        .generator
        .template_mesh()
        .vertices
        .iter()
        .map(|v| [v[0] * 1.1, v[1] * 0.9, v[2] + 0.5])
        .collect();
    let body: Vec<u8> = neutral
        .iter()
        .flatten()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let response = server
        .send(
            Req::post("/v1/generate?label=frown&frames=4&fps=30&include_landmarks=true")
                .header("content-type", "application/octet-stream")
                .body(body),
        )
        .await;
    assert_eq!(response.status(), 200);
    assert_eq!(
        response.headers()["content-type"],
        "application/octet-stream",
        "fc4d by default"
    );
    let stream = fc4d::read_stream(response.bytes().await.unwrap().as_ref()).unwrap();
    let mut p = params("frown", 4, 30.0);
    p.neutral = Some(neutral.clone());
    p.include_landmarks = true;
    assert_eq!(stream.frames, server.generator.expected(&p));
    assert_eq!(stream.frames[0].values, neutral);

    let as_ndjson = server
        .send(
            Req::post("/v1/generate?label=frown&frames=3&format=ndjson")
                .header("content-type", "application/octet-stream"),
        )
        .await;
    let sequence = ndjson::read_sequence(as_ndjson.bytes().await.unwrap().as_ref()).unwrap();
    assert_eq!(
        sequence.frames,
        server.generator.expected(&params("frown", 3, 30.0)),
        "empty body = the template"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn neutral_forms_units_and_duration() {
    let server = server().await;
    let template = server.generator.template_mesh().vertices.clone();
    // The neutral in millimetres, as OBJ text and as base64 f32; the answer comes back in millimetres.
    let in_mm: Vec<[f32; 3]> = template
        .iter()
        .map(|v| [v[0] * 10.0, v[1] * 10.0, v[2] * 10.0])
        .collect();
    let obj: String = in_mm
        .iter()
        .map(|v| format!("v {} {} {}\n", v[0], v[1], v[2]))
        .collect();
    let b64 = base64::engine::general_purpose::STANDARD.encode(
        in_mm
            .iter()
            .flatten()
            .flat_map(|x| x.to_le_bytes())
            .collect::<Vec<u8>>(),
    );
    let mut p = params("smile", 4, 30.0);
    p.neutral = Some(
        in_mm
            .iter()
            .map(|v| [v[0] * 0.1, v[1] * 0.1, v[2] * 0.1])
            .collect(),
    );
    let expected: Vec<Frame> = server
        .generator
        .expected(&p)
        .into_iter()
        .map(|mut f| {
            f.values.iter_mut().flatten().for_each(|x| *x *= 10.0);
            f
        })
        .collect();
    for neutral in [
        json!({"obj": obj}),
        json!({"vertices_b64": b64}),
        json!({"vertices": in_mm}),
    ] {
        let response = server
            .post_json(
                "/v1/generate",
                &json!({"label": "smile", "frames": 4, "units": "mm", "neutral": neutral}),
            )
            .await;
        assert_eq!(response.status(), 200);
        let sequence = json::from_slice(&response.bytes().await.unwrap()).unwrap();
        assert_eq!(sequence.header.units, "mm");
        assert_frames_close(&sequence.frames, &expected, 1e-6);
    }

    let response = server
        .post_json(
            "/v1/generate",
            &json!({"label": "smile", "duration": 0.5, "fps": 10}),
        )
        .await;
    let sequence = json::from_slice(&response.bytes().await.unwrap()).unwrap();
    assert_eq!(
        sequence.frames.len(),
        6,
        "0.5 s at 10 fps: frames at 0, 0.1, ..., 0.5"
    );
    assert!((sequence.frames[5].time - 0.5).abs() < 1e-6);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batch_answers_each_item_and_one_bad_item_fails_only_itself() {
    let server = server().await;
    let body = json!({"requests": [
        {"label": "smile", "frames": 3},
        {"label": "no_such_label", "frames": 3},
        {"label": "frown", "frames": 4, "profile": "hold", "fps": 20},
        {"label": "smile", "frames": 3, "format": "glb"},
    ]});
    let response = server.post_json("/v1/batch", &body).await;
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["content-type"], "application/x-ndjson");
    let text = response.text().await.unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    let mut seen: Vec<u64> = lines.iter().map(|l| l["index"].as_u64().unwrap()).collect();
    seen.sort();
    assert_eq!(seen, [0, 1, 2, 3]);
    for line in &lines {
        match line["index"].as_u64().unwrap() {
            0 | 2 => {
                assert_eq!(line["ok"], true);
                let document = serde_json::to_vec(&line["result"]).unwrap();
                let sequence = json::from_slice(&document).unwrap();
                let want = if line["index"] == 0 {
                    server.generator.expected(&params("smile", 3, 30.0))
                } else {
                    let mut p = params("frown", 4, 20.0);
                    p.profile = Profile::Hold;
                    server.generator.expected(&p)
                };
                assert_eq!(sequence.frames, want);
            }
            1 => {
                assert_eq!(line["ok"], false);
                assert_eq!(line["error"]["type"], "validation");
                assert_eq!(line["error"]["field"], "label");
            }
            _ => assert_eq!(line["error"]["field"], "format"),
        }
    }
    let too_many = json!({"requests": vec![json!({"label": "smile", "frames": 2}); 9]});
    let response = server.post_json("/v1/batch", &too_many).await;
    assert_error(response, 422, "validation", Some("requests")).await;
}
