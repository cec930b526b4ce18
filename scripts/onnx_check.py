#!/usr/bin/env python3
"""Checks the graphs of `fc4dfs export onnx --with-reference DIR`: `onnx.checker` on each, then
ONNX Runtime's outputs against Candle's (reference.safetensors) on the template and on random
inputs: the encoder, the decoder and 3 FC-LSTM steps (the step fed its own state, as an engine
would loop it). Errors are max abs in normalised units (the decoder's bundle-unit displacement
divided by the normaliser's scale); the decoder's generator feature maps are compared too, before
the output scaling shrinks the network's share. The step's `controls` and `progress` inputs are
built here as docs/onnx.md tells an engine to (`engine_controls`, `engine_progress`, from the
raw controls and the graph's `fc4dfs.controls` metadata) and compared with Candle's own
(`controls_formula`, `progress_formula`, every step of the sequence) before they are fed.
Prints one JSON object; exits 1 on any failure.

Needs numpy, onnx and onnxruntime (PyPI).
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from safetensors_np import read_safetensors

GRAPHS = {
    "encoder": "miadnet_encoder.onnx",
    "decoder": "miadnet_decoder.onnx",
    "fc_lstm_step": "fc_lstm_step.onnx",
}


def session(model, threads):
    """An ORT session on a model file path or serialised model bytes."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(source, opts, providers=["CPUExecutionProvider"])


def case_tensors(ref, graph, case, part_names=("in", "out")):
    """The case's tensors by part ("in", "out", "inner"): {name: array} each."""
    parts = {p: {} for p in part_names}
    prefix = f"{graph}.{case}."
    for key, value in ref.items():
        for part in part_names:
            if key.startswith(f"{prefix}{part}."):
                parts[part][key[len(prefix) + len(part) + 1 :]] = value
    return tuple(parts[p] for p in part_names)


def with_inner_outputs(path, names):
    """The model at `path` with the named inner values made outputs too (serialised)."""
    model = onnx.load(str(path))
    for name in names:
        model.graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None))
    return model.SerializeToString()


def max_abs(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def check_encoder(sess, ins, outs):
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, ins)))
    return {name: max_abs(got[name], want) for name, want in outs.items()}, got


def check_decoder(sess, ins, outs, inner, encoded, scale):
    """The displacement (bundle units, compared normalised) and the generator's feature maps
    before the output scaling (normalised network features)."""
    feed = {}
    for i in sess.get_inputs():
        feed[i.name] = ins[i.name] if i.name in ins else encoded[i.name]
    names = ["displacement", *sorted(inner)]
    got = dict(zip(names, sess.run(names, feed)))
    errors = {"displacement": max_abs(got["displacement"], outs["displacement"]) / scale}
    for name in sorted(inner):
        errors[name] = max_abs(got[name], inner[name])
    return errors


def engine_controls(raw, profile, stats):
    """The step's `controls` input: (c - mean[profile]) / scale per control, in stats["order"]
    (onset, apex, offset, asymmetry, intensity); the mean controls give zeros."""
    mean = np.asarray(stats["mean"], np.float32)[profile]
    scale = np.asarray(stats["scale"], np.float32)
    return ((np.asarray(raw, np.float32) - mean) / scale).astype(np.float32)


def timing_warp(timing, mean):
    """The piecewise-linear warp of relative time for a requested timing (onset, apex, ...):
    through (0, 0), (onset, mean onset), (onset + apex, mean onset + mean apex), (1, 1), the last
    segment's slope continued past 1 (the apex segment's where the last is empty, as for `hold`);
    None (the identity) when the knots are the mean's or not increasing inside (0, 1]."""
    f32 = np.float32
    frm = [f32(timing[0]), f32(timing[0]) + f32(timing[1])]
    to = [f32(mean[0]), f32(mean[0]) + f32(mean[1])]

    def ok(k):
        return k[0] > 0 and k[1] > k[0] and k[1] <= 1 + 1e-6

    if not (ok(frm) and ok(to)) or frm == to:
        return None
    xs = [f32(0), frm[0], frm[1], f32(1)]
    ys = [f32(0), to[0], to[1], f32(1)]
    last = 2 if xs[3] - xs[2] > f32(1e-6) else 1

    def warp(p):
        p = f32(p)
        seg = next((i for i in range(last + 1) if p <= xs[i + 1]), last)
        slope = (ys[seg + 1] - ys[seg]) / (xs[seg + 1] - xs[seg])
        return f32(ys[seg] + (p - xs[seg]) * slope)

    return warp


def engine_progress(n, warp):
    """`progress` of every step t = 1..n-1: [W((t-1)/(n-1)), W(t/(n-1)), W((t+1)/(n-1))],
    W the timing warp (identity without one): [n - 1, 3]."""
    rows = []
    for t in range(1, n):
        ps = [np.float32(k / (n - 1)) for k in (t - 1, t, t + 1)]
        rows.append([warp(p) if warp else p for p in ps])
    return np.asarray(rows, np.float32)


def check_lstm(sess, ins, outs, stats):
    """3 steps on their own state; `stats` is the graph's fc4dfs.controls (None without)."""
    lm0 = ins["lm0"].astype(np.float32)
    batch = lm0.shape[0]
    names = {i.name for i in sess.get_inputs()}
    state_shape = [d if isinstance(d, int) else batch for d in sess.get_inputs()[2].shape]
    h = np.zeros(state_shape, np.float32)
    c = np.zeros(state_shape, np.float32)
    profile = ins["profile"].astype(np.int64)
    errors = {}
    exercised = {"mixes": int(np.sum(np.count_nonzero(ins["label_weights"], axis=1) > 1))}
    if ("controls" in names) != (stats is not None):
        raise SystemExit("fc_lstm_step: a `controls` input needs fc4dfs.controls metadata and back")
    warps = [None] * batch
    controls = None
    if stats is not None:
        raw = ins["controls_raw"]
        controls = np.stack([engine_controls(raw[b], profile[b], stats) for b in range(batch)])
        errors["controls_formula"] = max_abs(controls, ins["controls"])
        warps = [timing_warp(raw[b], stats["mean"][profile[b]]) for b in range(batch)]
        exercised["nonzero_controls"] = int(np.sum(np.any(np.abs(controls) > 1e-3, axis=1)))
        exercised["warped"] = sum(w is not None for w in warps)
    n = [int(v) for v in ins["frame_count"]]
    progress = np.stack([engine_progress(n[b], warps[b]) for b in range(batch)], axis=1)
    errors["progress_formula"] = max_abs(progress, ins["progress"])
    lm = lm0
    for step, want in enumerate(outs["lm_steps"], start=1):
        feed = {
            "lm0": lm0,
            "lm_prev": lm,
            "h": h,
            "c": c,
            "label_weights": ins["label_weights"].astype(np.float32),
            "profile": profile,
            "progress": progress[step - 1],
        }
        if controls is not None:
            feed["controls"] = controls
        lm, h, c = sess.run(["lm", "h_out", "c_out"], feed)
        errors[f"lm_step{step}"] = max_abs(lm, want)
    return errors, exercised


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="the export directory (with reference.safetensors)")
    ap.add_argument("--tolerance", type=float, default=1e-4)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    ref, meta = read_safetensors(args.dir / "reference.safetensors")
    scale = float(meta["normalizer_scale"])
    report = {"onnx": onnx.__version__, "onnxruntime": ort.__version__, "graphs": {}}
    failures = []
    sessions = {}
    metadata = {}
    for graph, file in GRAPHS.items():
        path = args.dir / file
        model = onnx.load(str(path))
        metadata[graph] = {p.key: p.value for p in model.metadata_props}
        onnx.checker.check_model(model, full_check=True)
        ops = sorted({n.op_type for n in model.graph.node})
        domains = sorted({n.domain for n in model.graph.node if n.domain})
        if domains:
            failures.append(f"{file}: custom op domains {domains}")
        opset = {o.domain: o.version for o in model.opset_import}
        report["graphs"][graph] = {
            "file": file,
            "bytes": path.stat().st_size,
            "nodes": len(model.graph.node),
            "opset": opset.get("", None),
            "ops": ops,
            "checker": "ok",
            "max_abs": {},
        }
        if graph == "decoder":
            inner = {k.split(".")[-1] for k in ref if k.startswith("decoder.") and ".inner." in k}
            sessions[graph] = session(with_inner_outputs(path, sorted(inner)), args.threads)
        else:
            sessions[graph] = session(path, args.threads)

    for case in ("template", "random"):
        ins, outs = case_tensors(ref, "encoder", case)
        errors, encoded = check_encoder(sessions["encoder"], ins, outs)
        report["graphs"]["encoder"]["max_abs"][case] = errors
        ins, outs, inner = case_tensors(ref, "decoder", case, ("in", "out", "inner"))
        errors = check_decoder(sessions["decoder"], ins, outs, inner, encoded, scale)
        report["graphs"]["decoder"]["max_abs"][case] = errors

    # the step's cases: template, random and short (4 frames: the whole warp in 3 steps)
    controls_meta = metadata["fc_lstm_step"].get("fc4dfs.controls")
    stats = json.loads(controls_meta) if controls_meta else None
    step_cases = sorted({k.split(".")[1] for k in ref if k.startswith("fc_lstm_step.")})
    exercised = {}
    for case in step_cases:
        ins, outs = case_tensors(ref, "fc_lstm_step", case)
        errors, exercised[case] = check_lstm(sessions["fc_lstm_step"], ins, outs, stats)
        report["graphs"]["fc_lstm_step"]["max_abs"][case] = errors
    report["graphs"]["fc_lstm_step"]["exercised"] = exercised
    if not any(e["mixes"] for e in exercised.values()):
        failures.append("fc_lstm_step: no case has a label mix")
    if stats is not None and not any(e["nonzero_controls"] and e["warped"] for e in exercised.values()):
        failures.append("fc_lstm_step: no case has non-zero controls and a timing warp")

    for graph, info in report["graphs"].items():
        if info["opset"] != 17:
            failures.append(f"{graph}: opset {info['opset']}, expected 17")
        for case, errors in info["max_abs"].items():
            if not errors:
                failures.append(f"{graph} {case}: nothing compared")
            for name, err in errors.items():
                if not err <= args.tolerance:
                    failures.append(f"{graph} {case} {name}: max abs {err:.3g} > {args.tolerance}")
    report["tolerance"] = args.tolerance
    report["failures"] = failures
    print(json.dumps(report, indent=2))
    if failures:
        print("onnx_check: FAILED\n  " + "\n  ".join(failures), file=sys.stderr)
        sys.exit(1)
    print("onnx_check: all graphs within tolerance", file=sys.stderr)


if __name__ == "__main__":
    main()
