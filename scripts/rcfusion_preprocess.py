#!/usr/bin/env python3
"""A raw RGB-D crop as an rcfusion network reads it, with numpy alone.

`rcfusion preprocess` (and `predict --depth`, and `serve`) turn a raw 16-bit depth crop into a
surface-normal image and square both images before resizing them. This file does the same
outside the binary, for runtimes that take the exported ONNX model: the output equals
`rcfusion preprocess` to within one colour level (tests/deploy.rs checks it).

As a command:

    python3 scripts/rcfusion_preprocess.py --rgb X_crop.png --depth X_depthcrop.png \
        --loc X_loc.txt --settings "$PREPROCESSING_JSON" --out-rgb rgb.png --out-normals normals.png

As a module (the ONNX model's `rcfusion.preprocessing` metadata says the settings):

    import rcfusion_preprocess as rp
    settings = rp.Settings.from_json(meta["rcfusion.preprocessing"])
    rgb, normals = rp.prepare(rp.read_png(crop), rp.read_png(depthcrop), settings, loc=(x, y))
    inputs = {"rgb": rp.network_input(rgb), "depth": rp.network_input(normals)}

The steps, as the tool takes them: holes (0 mm) are filled, pass after pass, with the lower
median of the readings in their 5x5 window; every pixel is back-projected through the camera's
intrinsics (the crop's place in its frame, `loc`, matters); the normal is the cross product of
the central differences between rows and between columns, coloured (n + 1) / 2 * 255; a
non-square pair is padded to a square, centred (black for RGB, the facing normal
(128, 128, 255) for normals), or stretched; both are resized to S x S with a triangle filter.
"""

import argparse
import json
import os
import struct
import sys
import zlib
from dataclasses import dataclass, field

import numpy as np

NEUTRAL_NORMAL = (128, 128, 255)


@dataclass
class Settings:
    """How the training images were made: the checkpoint's `preprocessing` settings."""

    image_size: int = 224
    depth_encoding: str = "surface_normals"
    intrinsics: dict = field(
        default_factory=lambda: {"fx": 570.3, "fy": 570.3, "cx": 320.0, "cy": 240.0}
    )
    square: str = "pad"

    @staticmethod
    def from_json(text):
        """The settings from their JSON (`rcfusion.preprocessing`, or a processed set's
        settings.json); keys it does not name keep their defaults."""
        values = json.loads(text)
        known = {k: values[k] for k in ("image_size", "depth_encoding", "intrinsics", "square") if k in values}
        return Settings(**known)

    def padding(self):
        """The colour that pads an encoded depth image to a square."""
        return NEUTRAL_NORMAL if self.depth_encoding == "surface_normals" else (0, 0, 0)


# --- PNG, with zlib and struct only ---------------------------------------------------------

def read_png(path):
    """A non-interlaced PNG as an array: (h, w) for grey, (h, w, 3) for colour (alpha dropped);
    uint8, or uint16 for 16-bit images."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path} is not a PNG file")
    pos, idat, header = 8, [], None
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if header is None:
        raise ValueError(f"{path} has no PNG header")
    width, height, depth, colour, _, _, interlace = header
    channels = {0: 1, 2: 3, 4: 2, 6: 4}.get(colour)
    if channels is None or depth not in (8, 16) or interlace:
        raise ValueError(f"{path}: only 8- or 16-bit grey, RGB or RGBA without interlacing is read")
    bpp = channels * depth // 8
    stride = width * bpp
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8)
    if raw.size != height * (stride + 1):
        raise ValueError(f"{path}: the image data is not {width}x{height}")
    rows = raw.reshape(height, stride + 1)
    out = np.zeros((height, stride), np.uint8)
    previous = np.zeros(stride, np.int32)
    for y in range(height):
        kind, line = rows[y, 0], rows[y, 1:].astype(np.int32)
        if kind == 0:
            row = line
        elif kind == 1:  # Sub: a running sum per byte of the pixel
            row = line.copy()
            for x in range(bpp, stride):
                row[x] = (row[x] + row[x - bpp]) & 255
        elif kind == 2:  # Up
            row = (line + previous) & 255
        elif kind == 3:  # Average
            row = line.copy()
            for x in range(stride):
                left = row[x - bpp] if x >= bpp else 0
                row[x] = (row[x] + ((left + previous[x]) >> 1)) & 255
        elif kind == 4:  # Paeth
            row = line.copy()
            for x in range(stride):
                a = row[x - bpp] if x >= bpp else 0
                b = previous[x]
                c = previous[x - bpp] if x >= bpp else 0
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                row[x] = (row[x] + pred) & 255
        else:
            raise ValueError(f"{path}: unknown PNG filter {kind} in row {y}")
        out[y] = row
        previous = row
    if depth == 16:
        pixels = out.view(">u2").astype(np.uint16).reshape(height, width, channels)
    else:
        pixels = out.reshape(height, width, channels)
    if channels in (1, 2):
        return pixels[:, :, 0]
    return pixels[:, :, :3]


def write_png(path, rgb):
    """Writes an (h, w, 3) uint8 array as an 8-bit RGB PNG."""
    rgb = np.ascontiguousarray(rgb, np.uint8)
    height, width, _ = rgb.shape
    rows = np.concatenate([np.zeros((height, 1), np.uint8), rgb.reshape(height, width * 3)], axis=1)

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
        f.write(chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)))
        f.write(chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)))
        f.write(chunk(b"IEND", b""))


# --- depth encoding -------------------------------------------------------------------------

def fill_holes(mm):
    """Fills every 0 with the lower median of the non-zero readings of its 5x5 window, pass
    after pass, each pass reading the one before, until none are left."""
    current = np.asarray(mm, np.int64)
    if not current.any():
        raise ValueError("the depth crop has no valid reading")
    h, w = current.shape
    missing = np.iinfo(np.int64).max
    while True:
        holes = current == 0
        if not holes.any():
            return current
        padded = np.pad(current, 2)
        windows = np.stack([padded[dy:dy + h, dx:dx + w] for dy in range(5) for dx in range(5)])
        readings = (windows != 0).sum(axis=0)
        ordered = np.sort(np.where(windows == 0, missing, windows), axis=0)
        lower_median = np.take_along_axis(ordered, (np.maximum(readings, 1) - 1)[None] // 2, axis=0)[0]
        fill = holes & (readings > 0)
        current = current.copy()
        current[fill] = lower_median[fill]


def surface_normals(mm, offset, k):
    """Unit normals (h, w, 3) of a hole-free crop whose top-left pixel is at `offset` (0-based
    column, row) of its frame: x right, y down, a surface facing the camera (0, 0, 1)."""
    h, w = mm.shape
    z = mm.astype(np.float64) / 1000.0
    u = offset[0] + np.arange(w, dtype=np.float64)[None, :]
    v = offset[1] + np.arange(h, dtype=np.float64)[:, None]
    points = np.stack([(u - k["cx"]) * z / k["fx"], (v - k["cy"]) * z / k["fy"], z], axis=-1)
    rows, cols = np.arange(h), np.arange(w)
    a = points[np.minimum(rows + 1, h - 1)] - points[np.maximum(rows - 1, 0)]
    b = points[:, np.minimum(cols + 1, w - 1)] - points[:, np.maximum(cols - 1, 0)]
    n = -np.cross(a, b)
    length = np.sqrt((n * n).sum(axis=-1, keepdims=True))
    good = (length > 0) & np.isfinite(length)
    return np.where(good, n / np.where(good, length, 1.0), np.array([0.0, 0.0, 1.0]))


def jet(t):
    """The jet colormap: dark blue, cyan, yellow, dark red."""
    t = np.clip(t, 0.0, 1.0)[..., None]
    channels = np.clip(1.5 - np.abs(4.0 * t - np.array([3.0, 2.0, 1.0])), 0.0, 1.0)
    return np.floor(channels * 255.0 + 0.5).astype(np.uint8)


def encode_depth(mm, settings, loc=(1, 1), intrinsics=None):
    """A raw millimetre crop (uint16, 0 = no reading) as the depth stream's (h, w, 3) image.
    `loc` is the crop's 1-based top-left corner in its frame (a `_loc.txt`'s x,y);
    `intrinsics` ({fx, fy, cx, cy}) default to the settings'."""
    filled = fill_holes(mm)
    if settings.depth_encoding == "jet":
        lo, hi = filled.min(), filled.max()
        return jet((filled - lo) / float(max(hi - lo, 1)))
    k = intrinsics or settings.intrinsics
    n = surface_normals(filled, (loc[0] - 1.0, loc[1] - 1.0), k)
    return np.clip(np.floor((n + 1.0) / 2.0 * 255.0 + 0.5), 0, 255).astype(np.uint8)


# --- squaring and resizing ------------------------------------------------------------------

def _triangle_weights(n_in, n_out):
    """The (n_out, n_in) matrix of the triangle filter, computed as the tool's resizer does
    (in single precision, the support widened by the ratio when shrinking)."""
    f32 = np.float32
    ratio = f32(n_in) / f32(n_out)
    sratio = max(ratio, f32(1.0))
    weights = np.zeros((n_out, n_in))
    for out in range(n_out):
        centre = (f32(out) + f32(0.5)) * ratio
        left = min(max(int(np.floor(centre - sratio)), 0), n_in - 1)
        right = min(max(int(np.ceil(centre + sratio)), left + 1), n_in)
        centre = centre - f32(0.5)
        x = np.abs((np.arange(left, right, dtype=np.float32) - centre) / sratio)
        w = np.where(x < 1.0, 1.0 - x, 0.0).astype(np.float32)
        weights[out, left:right] = w / w.sum()
    return weights


def resize(img, size):
    """(h, w, 3) uint8 to (size, size, 3): rows first, then columns, rounded once."""
    h, w, _ = img.shape
    if (h, w) == (size, size):
        return img.copy()
    rows = np.einsum("oh,hwc->owc", _triangle_weights(h, size), img.astype(np.float64))
    out = np.einsum("ow,hwc->hoc", _triangle_weights(w, size), rows)
    return np.floor(np.clip(out, 0, 255) + 0.5).astype(np.uint8)


def fit(img, settings, fill):
    """Squares an (h, w, 3) image as `settings.square` says (padding centred with `fill`) and
    resizes it to the network's input size."""
    h, w, _ = img.shape
    if settings.square == "pad" and h != w:
        side = max(h, w)
        canvas = np.empty((side, side, 3), np.uint8)
        canvas[:] = fill
        y, x = (side - h) // 2, (side - w) // 2
        canvas[y:y + h, x:x + w] = img
        img = canvas
    return resize(img, settings.image_size)


def prepare(rgb, depth, settings, loc=(1, 1), intrinsics=None):
    """The network's two images from a crop: `rgb` (h, w, 3) uint8 and `depth` either the raw
    (h, w) uint16 millimetres or an already encoded (h, w, 3) image."""
    rgb = np.asarray(rgb)
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[:, :, None], 3, axis=2)
    depth = np.asarray(depth)
    if depth.shape[:2] != rgb.shape[:2]:
        raise ValueError(f"the RGB crop is {rgb.shape[1]}x{rgb.shape[0]} but the depth crop is {depth.shape[1]}x{depth.shape[0]}")
    encoded = encode_depth(depth, settings, loc, intrinsics) if depth.ndim == 2 else depth
    return fit(rgb.astype(np.uint8), settings, (0, 0, 0)), fit(encoded, settings, settings.padding())


def network_input(img):
    """An (S, S, 3) uint8 image as the exported model's float32 [1, 3, S, S] input in [0, 1]
    (the ImageNet normalisation is inside the graph)."""
    return (np.asarray(img, np.float32).transpose(2, 0, 1)[None] / 255.0).astype(np.float32)


# --- command line ---------------------------------------------------------------------------

def _numbers(text, count, what):
    values = [float(v) for v in text.replace(";", ",").replace(" ", ",").split(",") if v]
    if len(values) != count:
        raise SystemExit(f"{what}: expected {count} numbers, got {text!r}")
    return values


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rgb", required=True, help="the RGB crop (PNG)")
    parser.add_argument("--depth", required=True, help="the raw 16-bit depth crop, or an encoded image (PNG)")
    parser.add_argument("--loc", help="the crop's 1-based top-left corner: x,y or a _loc.txt file (default 1,1)")
    parser.add_argument("--intrinsics", help="fx,fy,cx,cy of the full frame (default: the settings')")
    parser.add_argument("--settings", help="the checkpoint's preprocessing settings: JSON text or a JSON file")
    parser.add_argument("--size", type=int, help="the network's input size (overrides the settings)")
    parser.add_argument("--square", choices=["pad", "stretch"], help="overrides the settings")
    parser.add_argument("--encoding", choices=["surface_normals", "jet"], help="overrides the settings")
    parser.add_argument("--unsquared", action="store_true", help="write the encoded depth at the crop's size, neither squared nor resized")
    parser.add_argument("--out-rgb", help="where the squared RGB image goes")
    parser.add_argument("--out-normals", required=True, help="where the encoded depth image goes")
    args = parser.parse_args(argv)

    settings = Settings()
    if args.settings:
        text = args.settings
        if not text.lstrip().startswith("{"):
            with open(text) as f:
                text = f.read()
        settings = Settings.from_json(text)
    if args.size:
        settings.image_size = args.size
    if args.square:
        settings.square = args.square
    if args.encoding:
        settings.depth_encoding = args.encoding
    loc = (1.0, 1.0)
    if args.loc:
        text = args.loc
        if os.path.isfile(text):
            with open(text) as f:
                text = f.read()
        loc = tuple(_numbers(text.strip(), 2, "--loc"))
    intrinsics = None
    if args.intrinsics:
        fx, fy, cx, cy = _numbers(args.intrinsics, 4, "--intrinsics")
        if fx <= 0 or fy <= 0:
            raise SystemExit("--intrinsics: the focal lengths must be positive")
        intrinsics = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}

    try:
        rgb, depth = read_png(args.rgb), read_png(args.depth)
        if args.unsquared:
            encoded = encode_depth(depth, settings, loc, intrinsics) if depth.ndim == 2 else depth
            write_png(args.out_normals, encoded)
            return 0
        rgb_out, normals_out = prepare(rgb, depth, settings, loc, intrinsics)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if args.out_rgb:
        write_png(args.out_rgb, rgb_out)
    write_png(args.out_normals, normals_out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
