#!/usr/bin/env python3
"""Writes tests/fixtures/parity/: reference outputs of RCFusion computed by PyTorch.

Run by hand (not in CI), from the repository root, in a venv with torch, torchvision, numpy and
pillow:

    python3 scripts/make_parity_fixtures.py

The model (`scripts/rcfusion_torch.py`) is written from the paper's equations on top of
torchvision's ResNet-18, with the state-dict names docs/network.md documents. Its weights are not
stored: every tensor is filled by a counter-based generator (splitmix64 of the tensor's index and
the element's index) that the Rust tests reimplement, so both sides build bit-identical weights
from `parity.json`'s manifest
(name, PyTorch shape, offset, scale). The images are written as PNGs and read back, so both sides
start from the same bytes.
"""

import json
import math
import os

import numpy as np
import torch
import torch.nn as nn
import torchvision
from PIL import Image

from rcfusion_torch import PaperGRU, RCFusion, Single

OUT = os.path.join("tests", "fixtures", "parity")
MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
MASK64 = (1 << 64) - 1


def splitmix64(x):
    """Vectorised splitmix64 over a uint64 array (wrapping arithmetic)."""
    z = x + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def generated(seed, index, shape, offset, scale):
    """offset + scale * (2u - 1), u in [0, 1) with 24 bits, computed in f64, stored as f32."""
    n = int(np.prod(shape))
    key = (np.uint64(seed) << np.uint64(52)) | (np.uint64(index) << np.uint64(32))
    u = (splitmix64(key + np.arange(n, dtype=np.uint64)) >> np.uint64(40)).astype(np.float64)
    u = u / float(1 << 24)
    return (offset + scale * (2.0 * u - 1.0)).astype(np.float32).reshape(shape)


def calibrate(model, inputs):
    """Per-BN offsets that keep activations near unit scale, so nothing saturates."""
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.momentum = 1.0
    model.train()
    with torch.no_grad():
        model(*inputs)
    stats = {}
    for name, m in model.named_modules():
        if isinstance(m, nn.BatchNorm2d):
            stats[name] = (float(m.running_mean.mean()), float(m.running_var.mean()))
    model.eval()
    return stats


def manifest(model, bn_stats, seed):
    entries = []
    for name, tensor in model.state_dict().items():
        if name.endswith("num_batches_tracked"):
            continue
        shape = list(tensor.shape)
        owner, _, param = name.rpartition(".")
        if owner in bn_stats:
            mean, var = bn_stats[owner]
            offset, scale = {
                "weight": (1.0, 0.2),
                "bias": (0.0, 0.1),
                "running_mean": (round(mean, 4), 0.1 * math.sqrt(var)),
                "running_var": (round(var, 4), 0.3 * var),
            }[param]
        elif len(shape) == 4:
            offset, scale = 0.0, math.sqrt(6.0 / int(np.prod(shape[1:])))
        elif len(shape) == 2:
            offset, scale = 0.0, math.sqrt(3.0 / shape[1])
        else:
            offset, scale = 0.0, 0.1
        entries.append({"name": name, "shape": shape, "offset": offset, "scale": scale})
    return {"seed": seed, "tensors": entries}


def input_rms(model, inputs):
    """RMS of the input of every head (linear layers and the GRU), in eval mode."""
    seen = {}
    hooks = []
    for name, m in model.named_modules():
        if isinstance(m, (nn.Linear, PaperGRU)):
            hooks.append(m.register_forward_hook(
                lambda mod, args, out, name=name: seen.__setitem__(
                    name, float(args[0].pow(2).mean().sqrt()))))
    model.eval()
    with torch.no_grad():
        model(*inputs)
    for h in hooks:
        h.remove()
    return seen


def rescale_heads(model, weights, inputs):
    """Scales head input weights so their pre-activations stay O(1): a saturated GRU or a
    one-hot softmax would make the comparison blind."""
    for _ in range(3):
        fill(model, weights)
        rms = input_rms(model, inputs)
        for t in weights["tensors"]:
            owner, _, param = t["name"].rpartition(".")
            if owner in rms and param in ("weight", "weight_ih"):
                base = math.sqrt(3.0 / t["shape"][1])
                t["scale"] = round(base / max(rms[owner], 1e-3), 6)
    fill(model, weights)


def fill(model, weights):
    state = model.state_dict()
    for i, t in enumerate(weights["tensors"]):
        value = generated(weights["seed"], i, t["shape"], t["offset"], t["scale"])
        state[t["name"]].copy_(torch.from_numpy(value))
    model.load_state_dict(state)


def write_images(size, count):
    """Smooth RGB scenes and sphere-like normal maps, written as PNG and read back."""
    rng = np.random.default_rng(size)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    tensors = {"rgb": [], "normals": []}
    for i in range(count):
        cx, cy, rad = 0.3 + 0.4 * rng.random(), 0.3 + 0.4 * rng.random(), 0.2 + 0.15 * rng.random()
        disc = ((xx - cx) ** 2 + (yy - cy) ** 2) < rad ** 2
        rgb = np.stack([xx, yy, 0.5 + 0.5 * np.sin(6 * xx + 4 * yy + i)], -1)
        rgb[disc] = rng.random(3)
        rgb = rgb + 0.05 * rng.standard_normal(rgb.shape)
        dx, dy = (xx - cx) / rad, (yy - cy) / rad
        dz = np.sqrt(np.clip(1 - dx ** 2 - dy ** 2, 0, 1))
        normals = np.stack([dx, dy, dz], -1)
        normals[~disc] = [0, 0, 1]
        normals = (normals + 1) / 2
        for kind, img in (("rgb", rgb), ("normals", normals)):
            path = os.path.join(OUT, f"s{size}", f"{kind}_{i}.png")
            os.makedirs(os.path.dirname(path), exist_ok=True)
            Image.fromarray((np.clip(img, 0, 1) * 255).round().astype(np.uint8)).save(path)
            back = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0
            tensors[kind].append(torch.from_numpy(((back - MEAN) / STD).transpose(2, 0, 1).copy()))
    return torch.stack(tensors["rgb"]), torch.stack(tensors["normals"])


def rows(t):
    return t.detach().double().numpy().tolist()


def case(name, size, model_cfg, classes, seed, images):
    torch.manual_seed(seed)
    modality = model_cfg["modality"]
    if modality == "rgbd":
        model = RCFusion(size, model_cfg["projection_dim"], model_cfg["memory"], classes,
                         model_cfg["fusion"], model_cfg["levels"],
                         model_cfg.get("gru_recurrent_activation", "sigmoid"))
        inputs = images
    else:
        model = Single(classes)
        inputs = (images[0] if modality == "rgb" else images[1],)
    stats = calibrate(model, inputs)
    weights = manifest(model, stats, seed)
    rescale_heads(model, weights, inputs)
    model.eval()
    with torch.no_grad():
        out = model(*inputs)
    expected = {}
    if modality == "rgbd":
        p_rgb, p_depth, states, logits = out
        expected["rgb_levels"] = [rows(p) for p in p_rgb]
        expected["depth_levels"] = [rows(p) for p in p_depth]
        if states is not None:
            expected["states"] = rows(states)
    else:
        logits = out
    expected["logits"] = rows(logits)
    expected["probabilities"] = rows(torch.softmax(logits, 1))
    print(f"{name}: logits range {float(logits.min()):.3f}..{float(logits.max()):.3f}, "
          f"max prob {float(torch.softmax(logits, 1).max()):.3f}")
    return {
        "name": name,
        "image_size": size,
        "model": dict(model_cfg, image_size=size),
        "classes": [f"class_{k}" for k in range(classes)],
        "images": {
            "rgb": [f"s{size}/rgb_{i}.png" for i in range(len(images[0]))],
            "normals": [f"s{size}/normals_{i}.png" for i in range(len(images[0]))],
        },
        "weights": weights,
        "expected": expected,
    }


def keras_max_norm(w, max_value, dims):
    """Keras 2.2.4's MaxNorm over `dims` of a kernel [inputs, outputs]:
    w * clip(n, 0, max) / (n + K.epsilon()), with K.epsilon() = 1e-7."""
    norms = torch.sqrt(torch.sum(w * w, dim=dims, keepdim=True))
    return w * torch.clamp(norms, 0, max_value) / (norms + 1e-7)


def max_norm_case():
    """A kernel [inputs, outputs] as Keras lays it out (and burn's Linear), constrained over
    each set of axes the authors' code uses: axis 0 (the Dense kernel, per column), axis 1
    (the recurrent kernel, per row), axes [0, 1] (the GRU kernel, whole)."""
    weight = torch.from_numpy(generated(7, 0, [6, 9], 0.0, 1.0))
    # A bound between the smallest and the largest norms of every kind, so it bites somewhere
    # and leaves something alone.
    bound = 1.6
    out = {"shape": [6, 9], "seed": 7, "offset": 0.0, "scale": 1.0, "max": bound,
           "columns": rows(keras_max_norm(weight, bound, [0])),
           "rows": rows(keras_max_norm(weight, bound, [1])),
           "whole": rows(keras_max_norm(weight, 4.0, [0, 1])), "whole_max": 4.0}
    norms = {"columns": weight.norm(dim=0), "rows": weight.norm(dim=1)}
    for kind, n in norms.items():
        assert float(n.min()) < bound < float(n.max()), (kind, n)
    assert float(weight.norm()) > 4.0
    return out


def main():
    torch.set_num_threads(2)
    base = {"projection_dim": 8, "memory": 6, "fusion": "gru", "levels": "all",
            "modality": "rgbd", "dropout": 0.4}
    cases = []
    big = write_images(224, 2)
    small = write_images(64, 2)
    cases.append(case("gru_all_224", 224, base, 5, 1, big))
    cases.append(case("gru_all_64", 64, base, 5, 2, small))
    cases.append(case("fc_all_64", 64, dict(base, fusion="fc"), 5, 3, small))
    cases.append(case("gru_last_64", 64, dict(base, levels="last"), 5, 4, small))
    cases.append(case("rgb_64", 64, dict(base, modality="rgb"), 5, 5, small))
    # The authors' released Washington variant: the eight residual levels, hard-sigmoid gates.
    cases.append(case("authors_64", 64, dict(base, levels="residual",
                                              gru_recurrent_activation="hard_sigmoid"), 5, 6,
                      small))
    with open(os.path.join(OUT, "parity.json"), "w") as f:
        json.dump({
            "generator": "splitmix64(seed<<52 | index<<32 | element) >> 40, / 2^24 -> u; "
                         "value = f32(offset + scale * (2u - 1)) in f64",
            "torch": torch.__version__,
            "torchvision": torchvision.__version__,
            "cases": cases,
        }, f)
    print("wrote", os.path.join(OUT, "parity.json"))
    with open(os.path.join(OUT, "max_norm.json"), "w") as f:
        json.dump(max_norm_case(), f)
    print("wrote", os.path.join(OUT, "max_norm.json"))


if __name__ == "__main__":
    main()
