"""RCFusion in PyTorch, with the state-dict names `rcfusion` imports and exports.

    import rcfusion_torch
    model, info = rcfusion_torch.load("rcfusion.safetensors")  # from `rcfusion export`
    probabilities = model.predict(rgb, normals)  # [N, 3, S, S] pixel values in [0, 1]

`load` reads a file written by `rcfusion export --format safetensors`: it builds the network the
file's metadata describes (`rcfusion.model`), loads the weights strictly, and returns the model in
evaluation mode with the metadata (`classes`, `model`, `preprocessing`). The same classes are what
`scripts/make_parity_fixtures.py` checks the Rust implementation against and what
`scripts/bench_pytorch.py` times. Needs torch, torchvision and (for `load`) safetensors.
"""

import json

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
LEVEL_CHANNELS = [64, 64, 64, 128, 128, 256, 256, 512, 512]
LEVEL_STRIDES = [2, 4, 4, 8, 8, 16, 16, 32, 32]


class Projection(nn.Module):
    def __init__(self, channels, height, dim):
        super().__init__()
        k = min(7, height)
        self.spatial = nn.Conv2d(channels, dim, k, stride=k, bias=False)
        self.spatial_bn = nn.BatchNorm2d(dim)
        self.point = nn.Conv2d(dim, dim, 1, bias=False)
        self.point_bn = nn.BatchNorm2d(dim)

    def forward(self, x):
        x = F.relu(self.spatial_bn(self.spatial(x)))
        x = F.relu(self.point_bn(self.point(x)))
        return x.amax(dim=(2, 3))


def hard_sigmoid(x):
    """Keras 2's hard_sigmoid: clip(0.2 x + 0.5, 0, 1)."""
    return torch.clamp(0.2 * x + 0.5, 0.0, 1.0)


FIRST_LEVEL = {"all": 0, "residual": 1, "last": 8}


class PaperGRU(nn.Module):
    """Equations (2)-(5): reset before the recurrent matmul, h' = (1 - z) h + z n; the gates
    through the logistic sigmoid, or Keras' hard sigmoid (`gru_recurrent_activation`)."""

    def __init__(self, d_in, units, gate="sigmoid"):
        super().__init__()
        self.units = units
        self.gate = hard_sigmoid if gate == "hard_sigmoid" else torch.sigmoid
        self.weight_ih = nn.Parameter(torch.empty(3 * units, d_in))
        self.weight_hh = nn.Parameter(torch.empty(3 * units, units))
        self.bias_ih = nn.Parameter(torch.empty(3 * units))
        self.bias_hh = nn.Parameter(torch.empty(3 * units))

    def forward(self, seq):
        m = self.units
        w_ir, w_iz, w_in = self.weight_ih.split(m)
        w_hr, w_hz, w_hn = self.weight_hh.split(m)
        b_ir, b_iz, b_in = self.bias_ih.split(m)
        b_hr, b_hz, b_hn = self.bias_hh.split(m)
        h = seq.new_zeros(seq.shape[0], m)
        states = []
        for t in range(seq.shape[1]):
            p = seq[:, t]
            r = self.gate(p @ w_ir.T + b_ir + h @ w_hr.T + b_hr)
            z = self.gate(p @ w_iz.T + b_iz + h @ w_hz.T + b_hz)
            n = torch.tanh(p @ w_in.T + b_in + (r * h) @ w_hn.T + b_hn)
            h = (1 - z) * h + z * n
            states.append(h)
        return torch.stack(states, 1)


def stream():
    net = torchvision.models.resnet18()
    net.fc = nn.Identity()
    return net


def levels(net, x):
    x = F.relu(net.bn1(net.conv1(x)))
    out = [x]
    x = net.maxpool(x)
    for layer in (net.layer1, net.layer2, net.layer3, net.layer4):
        for block in layer:
            x = block(x)
            out.append(x)
    return out


class RCFusion(nn.Module):
    def __init__(self, size, dim, memory, classes, fusion, levels="all", gate="sigmoid"):
        super().__init__()
        self.first = FIRST_LEVEL[levels]
        used = list(range(self.first, 9))
        self.rgb = stream()
        self.depth = stream()
        self.proj_rgb = nn.ModuleList(
            Projection(LEVEL_CHANNELS[l], size // LEVEL_STRIDES[l], dim) for l in used)
        self.proj_depth = nn.ModuleList(
            Projection(LEVEL_CHANNELS[l], size // LEVEL_STRIDES[l], dim) for l in used)
        if fusion == "gru":
            self.gru = PaperGRU(2 * dim, memory, gate)
        else:
            self.fc = nn.Linear(len(used) * 2 * dim, memory)
        self.classifier = nn.Linear(memory, classes)

    def forward(self, rgb, normals):
        maps_rgb, maps_depth = levels(self.rgb, rgb), levels(self.depth, normals)
        maps_rgb, maps_depth = maps_rgb[self.first:], maps_depth[self.first:]
        p_rgb = [b(m) for b, m in zip(self.proj_rgb, maps_rgb)]
        p_depth = [b(m) for b, m in zip(self.proj_depth, maps_depth)]
        seq = torch.stack([torch.cat([r, d], 1) for r, d in zip(p_rgb, p_depth)], 1)
        if hasattr(self, "gru"):
            states = self.gru(seq)
            fused = states[:, -1]
        else:
            states = None
            fused = F.relu(self.fc(seq.flatten(1)))
        return p_rgb, p_depth, states, self.classifier(fused)


class Single(nn.Module):
    def __init__(self, classes):
        super().__init__()
        self.backbone = stream()
        self.classifier = nn.Linear(512, classes)

    def forward(self, x):
        return self.classifier(self.backbone(x))


def normalise(x):
    """Pixel values in [0, 1] to the networks' input: ImageNet's per-channel normalisation."""
    mean = torch.tensor(MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


class Exported(nn.Module):
    """A loaded model with `predict`: images with pixel values in [0, 1] in, probabilities out."""

    def __init__(self, net, modality):
        super().__init__()
        self.net = net
        self.modality = modality

    def forward(self, rgb, normals=None):
        if self.modality == "rgbd":
            return self.net(normalise(rgb), normalise(normals))[-1]
        image = normals if self.modality == "depth" and normals is not None else rgb
        return self.net(normalise(image))

    @torch.no_grad()
    def predict(self, rgb, normals=None):
        return torch.softmax(self.forward(rgb, normals), dim=1)


def build(model, classes):
    """The network a `rcfusion.model` record (its `model` object) describes."""
    if model["modality"] == "rgbd":
        return RCFusion(model["image_size"], model["projection_dim"], model["memory"], classes,
                        model["fusion"], model["levels"],
                        model.get("gru_recurrent_activation", "sigmoid"))
    return Single(classes)


def load(path):
    """The model in a file from `rcfusion export --format safetensors`, and its metadata."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(path, "pt") as f:
        meta = f.metadata()
    info = {
        "classes": json.loads(meta["rcfusion.classes"]),
        "model": json.loads(meta["rcfusion.model"]),
        "preprocessing": json.loads(meta["rcfusion.preprocessing"])
        if "rcfusion.preprocessing" in meta else None,
    }
    model = info["model"]["model"]
    net = build(model, len(info["classes"]))
    net.load_state_dict(load_file(path), strict=True)
    return Exported(net.eval(), model["modality"]).eval(), info
