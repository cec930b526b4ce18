"""Reads a safetensors file into numpy arrays, without the `safetensors` package (the
format is an 8-byte header length, a JSON header, then the raw little-endian tensors)."""

import json
import struct
from pathlib import Path

import numpy as np

DTYPES = {"F32": np.float32, "U32": np.uint32, "I64": np.int64}


def read_safetensors(path):
    """{name: array} and the metadata of a safetensors file."""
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
