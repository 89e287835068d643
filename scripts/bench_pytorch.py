#!/usr/bin/env python3
"""Times the same RCFusion in PyTorch, the reference for `rcfusion bench` (README, Speed).

Run by hand (not in CI), from the repository root, in a venv with torch and torchvision:

    python3 scripts/bench_pytorch.py --mode infer --batch 32 --steps 3 [--device cuda]

The network is the one `make_parity_fixtures.py` checks the Rust model against (projection block at
all nine levels, the paper's GRU); D, M, the image size and the class count default to
`configs/wrgbd.toml`'s. The modes match `rcfusion bench`: `infer` (eval mode, no autograd),
`train` (forward, backward, RMSprop with the paper's settings, everything trained) and
`train-frozen` (backbones frozen and in eval mode). It prints one JSON object in the shape
`rcfusion bench --json` prints: the median and spread of pairs/s over the timed steps, after one
warm-up step, and the peak resident memory (peak GPU memory on CUDA).
"""

import argparse
import json
import os
import resource
import statistics
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from rcfusion_torch import RCFusion  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--mode", choices=["infer", "train", "train-frozen"], default="infer")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--dim", type=int, default=512)
    p.add_argument("--memory", type=int, default=50)
    p.add_argument("--classes", type=int, default=51)
    args = p.parse_args()

    device = torch.device(args.device)
    model = RCFusion(args.size, args.dim, args.memory, args.classes, "gru", False).to(device)
    rgb = torch.randn(args.batch, 3, args.size, args.size, device=device)
    normals = torch.randn_like(rgb)
    labels = torch.arange(args.batch, device=device) % args.classes

    if args.mode == "infer":
        model.eval()

        def step():
            with torch.inference_mode():
                model(rgb, normals)[-1].cpu()
    else:
        model.train()
        if args.mode == "train-frozen":
            for stream in (model.rgb, model.depth):
                stream.eval()
                stream.requires_grad_(False)
        trained = [q for q in model.parameters() if q.requires_grad]
        optim = torch.optim.RMSprop(
            trained, lr=1e-3, alpha=0.99, eps=1e-5, momentum=0.9, weight_decay=2e-4)

        def step():
            optim.zero_grad(set_to_none=True)
            loss = F.cross_entropy(model(rgb, normals)[-1], labels)
            loss.backward()
            optim.step()
            loss.item()

    rates = []
    for i in range(args.steps + 1):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i > 0:
            rates.append(args.batch / (time.perf_counter() - start))
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({
        "mode": args.mode,
        "backend": f"pytorch-{device.type}",
        "batch": args.batch,
        "pairs_per_s": statistics.median(rates),
        "min_pairs_per_s": min(rates),
        "max_pairs_per_s": max(rates),
        "step_rates": rates,
        "peak_rss_mb": peak,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }))


if __name__ == "__main__":
    main()
