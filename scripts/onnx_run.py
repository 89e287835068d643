#!/usr/bin/env python3
"""Checks an exported ONNX model and runs it with ONNX Runtime, for the export tests.

    python3 scripts/onnx_run.py MODEL.onnx --shape N,3,S,S --input rgb=RGB.f32 [--input depth=D.f32]

Each input file holds float32 values, little-endian, row-major, in the given shape. The model
must pass `onnx.checker.check_model(full_check=True)`; then ONNX Runtime (CPU) runs it and one
JSON object is printed: {"probabilities": [[...]], "logits": [[...]], "metadata": {...},
"inputs": [...], "outputs": [...]}.
"""

import argparse
import json
import sys

import numpy as np
import onnx
import onnxruntime as ort


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("model")
    parser.add_argument("--shape", required=True)
    parser.add_argument("--input", action="append", default=[], metavar="NAME=FILE")
    args = parser.parse_args()

    model = onnx.load(args.model)
    onnx.checker.check_model(model, full_check=True)
    shape = [int(d) for d in args.shape.split(",")]
    feeds = {}
    for item in args.input:
        name, path = item.split("=", 1)
        feeds[name] = np.fromfile(path, dtype="<f4").reshape(shape)

    options = ort.SessionOptions()
    options.intra_op_num_threads = 2
    session = ort.InferenceSession(args.model, options, providers=["CPUExecutionProvider"])
    logits, probabilities = session.run(["logits", "probabilities"], feeds)
    json.dump(
        {
            "probabilities": probabilities.tolist(),
            "logits": logits.tolist(),
            "metadata": {p.key: p.value for p in model.metadata_props},
            "inputs": [i.name for i in session.get_inputs()],
            "outputs": [o.name for o in session.get_outputs()],
        },
        sys.stdout,
    )


if __name__ == "__main__":
    main()
