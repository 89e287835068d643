#!/usr/bin/env python3
"""Writes the list file configs/jhuit50.toml reads (`rgb,depth,label,split`) from a copy of
JHUIT-50, applying the paper's split: the frames of the fixed-viewpoint sequences train and
those captured with free camera motion test.

JHUIT-50's on-disk layout is not documented anywhere we could read, so the layout comes in as
arguments: a glob for the RGB frames, a substitution that turns an RGB frame's path into its
depth frame's, the path component that names the object, and a pattern that marks the
free-motion frames. For example:

    python3 scripts/jhuit50_list.py --root data/jhuit50 --rgb '**/*_rgb.png' \\
        --depth-from _rgb.png --depth-to _depth.png --label-part 0 \\
        --test-pattern free --out data/jhuit50/list.csv

Paths in the list are relative to the list's folder, as the reader expects. A frame without
its depth frame is reported on stderr and left out; a list without a train or a test frame is
an error. Standard library only.
"""

import argparse
import csv
import os
import re
import sys
import tempfile
from pathlib import Path


def frames(args):
    """(rgb, depth, label, split) for every RGB frame the glob finds, and the problems met."""
    root = Path(args.root)
    if not root.is_dir():
        raise SystemExit(f"error: --root {root} is not a folder")
    test = re.compile(args.test_pattern)
    rows, problems = [], []
    for rgb in sorted(root.glob(args.rgb)):
        rel = rgb.relative_to(root)
        if args.depth_from not in rel.name:
            problems.append(f"{rgb}: its name has no {args.depth_from!r} to turn into the depth frame's")
            continue
        depth = rgb.with_name(rel.name.replace(args.depth_from, args.depth_to, 1))
        if not depth.is_file():
            problems.append(f"{rgb}: no depth frame {depth}")
            continue
        parts = rel.parts[:-1]
        if not -len(parts) <= args.label_part < len(parts):
            problems.append(f"{rgb}: no folder {args.label_part} in {rel.parent} to take the label from")
            continue
        split = "test" if test.search(rel.as_posix()) else "train"
        rows.append((rgb, depth, parts[args.label_part], split))
    return rows, problems


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True, help="the dataset's folder")
    p.add_argument("--rgb", required=True, help="glob of the RGB frames under --root (** recurses)")
    p.add_argument("--depth-from", required=True, help="the part of an RGB frame's name to replace")
    p.add_argument("--depth-to", required=True, help="what replaces it in the depth frame's name")
    p.add_argument("--label-part", type=int, required=True,
                   help="which folder of a frame's path under --root names its object (0: the first, -1: the frame's own)")
    p.add_argument("--test-pattern", required=True,
                   help="regular expression: a frame whose path under --root matches it was captured with free camera motion (test)")
    p.add_argument("--out", required=True, help="the list file to write")
    args = p.parse_args()

    rows, problems = frames(args)
    for problem in problems:
        print(f"skipped: {problem}", file=sys.stderr)
    splits = {s: sum(1 for r in rows if r[3] == s) for s in ("train", "test")}
    if not all(splits.values()):
        raise SystemExit(
            f"error: {splits['train']} train and {splits['test']} test frames under {args.root}: "
            "check --rgb and --test-pattern against the dataset's layout")
    out = Path(args.out)
    base = out.parent.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    # Written under a temporary name, synced and renamed: a list is whole or absent.
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["rgb", "depth", "label", "split"])
            for rgb, depth, label, split in rows:
                w.writerow([os.path.relpath(rgb.resolve(), base), os.path.relpath(depth.resolve(), base), label, split])
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        os.unlink(tmp)
        raise
    labels = len({r[2] for r in rows})
    print(f"wrote {out}: {splits['train']} train and {splits['test']} test frames of {labels} objects "
          f"({len(problems)} skipped)", file=sys.stderr)


if __name__ == "__main__":
    main()
