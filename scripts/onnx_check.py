#!/usr/bin/env python3
"""Checks the graphs of `fc4dfs export onnx --with-reference DIR`: `onnx.checker` on each, then
ONNX Runtime's outputs against Candle's (reference.safetensors) on the template and on random
inputs: the encoder, the decoder and 3 FC-LSTM steps (the step fed its own state, as an engine
would loop it). Errors are max abs in normalised units (the decoder's bundle-unit displacement
divided by the normaliser's scale). Prints one JSON object; exits 1 on any failure.

Needs numpy, onnx and onnxruntime (PyPI).
"""

import argparse
import json
import struct
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

GRAPHS = {
    "encoder": "miadnet_encoder.onnx",
    "decoder": "miadnet_decoder.onnx",
    "fc_lstm_step": "fc_lstm_step.onnx",
}
DTYPES = {"F32": np.float32, "U32": np.uint32, "I64": np.int64}


def read_safetensors(path):
    """{name: array} and the metadata of a safetensors file (no extra dependency)."""
    data = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__", {})
    body = data[8 + n :]
    tensors = {}
    for name, info in header.items():
        start, end = info["data_offsets"]
        arr = np.frombuffer(body[start:end], dtype=DTYPES[info["dtype"]])
        tensors[name] = arr.reshape(info["shape"])
    return tensors, meta


def session(path, threads):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def case_tensors(ref, graph, case):
    """The case's inputs and expected outputs: {name: array} each."""
    ins, outs = {}, {}
    prefix = f"{graph}.{case}."
    for key, value in ref.items():
        if key.startswith(prefix + "in."):
            ins[key[len(prefix) + 3 :]] = value
        elif key.startswith(prefix + "out."):
            outs[key[len(prefix) + 4 :]] = value
    return ins, outs


def max_abs(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def check_encoder(sess, ins, outs):
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, ins)))
    return {name: max_abs(got[name], want) for name, want in outs.items()}, got


def check_decoder(sess, ins, outs, encoded, scale):
    feed = {}
    for i in sess.get_inputs():
        feed[i.name] = ins[i.name] if i.name in ins else encoded[i.name]
    (got,) = sess.run(["displacement"], feed)
    return {"displacement": max_abs(got, outs["displacement"]) / scale}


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
        sessions[graph] = session(path, args.threads)

    for case in ("template", "random"):
        ins, outs = case_tensors(ref, "encoder", case)
        errors, encoded = check_encoder(sessions["encoder"], ins, outs)
        report["graphs"]["encoder"]["max_abs"][case] = errors
        ins, outs = case_tensors(ref, "decoder", case)
        errors = check_decoder(sessions["decoder"], ins, outs, encoded, scale)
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
