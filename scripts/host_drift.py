#!/usr/bin/env python3
"""Samples how fast this host is right now, to tell its drift from a build's: a multiply of
an operand that stays in cache (arithmetic) and a sum over a buffer far beyond the cache
(reads from memory, through numpy's pairwise sum: a pace to compare from sample to sample, not
the machine's peak bandwidth), both on one thread, every `--every` seconds for `--seconds`.

    python3 scripts/host_drift.py --seconds 60

Run it on an otherwise idle machine: where both figures swing together while nothing else
runs, the host's cores are moving (a busy neighbour on the same physical core, frequency), and
one benchmark run against another from a different minute measures that, not the code.
Needs numpy. Prints one line a sample, then one JSON object with each figure's min, median
and max.
"""

import argparse
import json
import os
import statistics
import time

# One thread, so a sample is one core's pace (set before numpy loads its BLAS).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--every", type=float, default=0.25, help="pause between samples, seconds")
    p.add_argument("--buffer-mb", type=int, default=128, help="size of the summed buffer")
    args = p.parse_args()

    n, repeats = 256, 20  # the operand and each product, 256 KB apiece, stay in L2 or L3
    a = np.random.default_rng(0).random((n, n), dtype=np.float32)
    buffer = np.ones(args.buffer_mb << 18, dtype=np.float32)
    buffer.sum()  # fault its pages in before timing
    flops, gflops, gbs = repeats * 2 * n**3, [], []
    start, end = time.time(), time.time() + args.seconds
    while time.time() < end:
        t0 = time.perf_counter()
        for _ in range(repeats):
            a @ a
        t1 = time.perf_counter()
        buffer.sum()
        t2 = time.perf_counter()
        gflops.append(flops / (t1 - t0) / 1e9)
        gbs.append(buffer.nbytes / (t2 - t1) / 1e9)
        print(f"{time.time() - start:7.2f} s  {gflops[-1]:6.1f} GFLOP/s  {gbs[-1]:5.1f} GB/s", flush=True)
        time.sleep(args.every)

    def summary(values):
        return {"min": min(values), "median": statistics.median(values), "max": max(values)}

    print(json.dumps({"samples": len(gflops), "gflops": summary(gflops), "read_gb_s": summary(gbs)}))


if __name__ == "__main__":
    main()
