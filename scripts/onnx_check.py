#!/usr/bin/env python3
"""Checks the graphs of `fc4dfs export onnx --with-reference DIR`: `onnx.checker` on each, then
ONNX Runtime's outputs against Candle's (reference.safetensors) on the template and on random
inputs: the encoder, the decoder and 3 FC-LSTM steps (the step fed its own state, as an engine
would loop it). Errors are max abs in normalised units (the decoder's bundle-unit displacement
divided by the normaliser's scale); the decoder's generator feature maps are compared too, before
the output scaling shrinks the network's share. Prints one JSON object; exits 1 on any failure.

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


def check_lstm(sess, ins, outs):
    lm0 = ins["lm0"].astype(np.float32)
    batch = lm0.shape[0]
    state_shape = [d if isinstance(d, int) else batch for d in sess.get_inputs()[2].shape]
    h = np.zeros(state_shape, np.float32)
    c = np.zeros(state_shape, np.float32)
    lm = lm0
    errors = {}
    for step, want in enumerate(outs["lm_steps"], start=1):
        feed = {
            "lm0": lm0,
            "lm_prev": lm,
            "h": h,
            "c": c,
            "label": ins["label"].astype(np.int64),
            "profile": ins["profile"].astype(np.int64),
            "frame": np.full([batch], step, np.float32),
            "frame_count": ins["frame_count"].astype(np.float32),
        }
        lm, h, c = sess.run(["lm", "h_out", "c_out"], feed)
        errors[f"lm_step{step}"] = max_abs(lm, want)
    return errors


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
    for graph, file in GRAPHS.items():
        path = args.dir / file
        model = onnx.load(str(path))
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
        ins, outs = case_tensors(ref, "fc_lstm_step", case)
        report["graphs"]["fc_lstm_step"]["max_abs"][case] = check_lstm(
            sessions["fc_lstm_step"], ins, outs
        )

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
