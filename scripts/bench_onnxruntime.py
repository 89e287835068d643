#!/usr/bin/env python3
"""Times an exported RCFusion ONNX model in ONNX Runtime the way `rcfusion bench --mode infer`
times the tool: random inputs of the model's size, one warm-up run, then the median (and the
spread) of the timed runs, in pairs per second, and the peak resident memory.

    python3 scripts/bench_onnxruntime.py rcfusion.onnx --batch 32 --steps 10 [--threads 2]

Needs onnxruntime and numpy (`pip install onnxruntime`). Prints one JSON object.
"""

import argparse
import json
import resource
import statistics
import time

import numpy as np
import onnxruntime as ort


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("model")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()

    options = ort.SessionOptions()
    options.intra_op_num_threads = args.threads
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(args.model, options, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feeds = {}
    for i in session.get_inputs():
        shape = [args.batch] + [int(d) for d in i.shape[1:]]
        feeds[i.name] = rng.random(shape, dtype=np.float32)
    session.run(["probabilities"], feeds)
    rates = []
    for _ in range(max(args.steps, 1)):
        start = time.perf_counter()
        session.run(["probabilities"], feeds)
        rates.append(args.batch / (time.perf_counter() - start))
    print(json.dumps({
        "runtime": f"onnxruntime {ort.__version__}",
        "threads": args.threads,
        "batch": args.batch,
        "pairs_per_s": statistics.median(rates),
        "min_pairs_per_s": min(rates),
        "max_pairs_per_s": max(rates),
        "step_rates": rates,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }))


if __name__ == "__main__":
    main()
