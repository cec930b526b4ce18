#!/usr/bin/env python3
"""The ONNX Runtime peer of `fc4dfs bench`: the exported MIADNet decoder (`fc4dfs export onnx`)
timed in onnxruntime on given inputs, at batch 1, 8 and 32, with a fixed thread count.

Inputs: a safetensors file with `neutral` [V, 3] (bundle units) and `delta_lm` [N, 68, 3]
(normalised landmark displacements, N >= the largest batch); batch b decodes `delta_lm[:b]`.
The encoder runs once (untimed) for the identity features, as `fc4dfs bench` encodes once.
Prints one JSON object: ORT's version and threads, and per batch the median ms per call and
per frame over the timed runs (after warm-up runs).

Needs numpy and onnxruntime (PyPI).
"""

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from safetensors_np import read_safetensors


def session(path, threads):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="the export directory")
    ap.add_argument("--inputs", type=Path, required=True, help="safetensors: neutral, delta_lm")
    ap.add_argument("--threads", type=int, default=2, help="intra_op_num_threads")
    ap.add_argument("--batches", default="1,8,32")
    ap.add_argument("--runs", type=int, default=9, help="timed runs per batch")
    ap.add_argument("--warmup", type=int, default=3, help="untimed runs per batch first")
    args = ap.parse_args()

    tensors, _ = read_safetensors(args.inputs)
    neutral = tensors["neutral"].astype(np.float32)
    delta = tensors["delta_lm"].astype(np.float32)
    encoder = session(args.dir / "miadnet_encoder.onnx", args.threads)
    decoder = session(args.dir / "miadnet_decoder.onnx", args.threads)
    names = [o.name for o in encoder.get_outputs()]
    encoded = dict(zip(names, encoder.run(None, {"neutral": neutral})))
    wanted = [i.name for i in decoder.get_inputs()]
    figures = {}
    for batch in (int(b) for b in args.batches.split(",")):
        if batch > delta.shape[0]:
            raise SystemExit(f"batch {batch} needs {batch} frames, the inputs have {delta.shape[0]}")
        feed = {n: encoded[n] for n in wanted if n in encoded}
        # inputs the encoder graph cannot make (a transferred prior's directions) come with the inputs
        feed.update({n: tensors[n].astype(np.float32) for n in wanted if n in tensors and n not in feed})
        feed["delta_lm"] = np.ascontiguousarray(delta[:batch])
        for _ in range(args.warmup):
            decoder.run(["displacement"], feed)
        times = []
        for _ in range(max(args.runs, 1)):
            start = time.perf_counter()
            decoder.run(["displacement"], feed)
            times.append((time.perf_counter() - start) * 1e3)
        ms = statistics.median(times)
        figures[str(batch)] = {"ms_per_call": ms, "ms_per_frame": ms / batch, "runs": len(times)}
    print(
        json.dumps(
            {
                "onnxruntime": ort.__version__,
                "intra_op_num_threads": args.threads,
                "inter_op_num_threads": 1,
                "graph_optimization_level": "ORT_ENABLE_ALL",
                "warmup_runs": args.warmup,
                "decode": figures,
                "decode_ms_per_frame": {b: f["ms_per_frame"] for b, f in figures.items()},
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
