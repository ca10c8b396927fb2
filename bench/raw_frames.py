"""Writes a TUM-layout folder of `qqslam synth` as the raw frames tests/c/*.c
read: meta.txt (width height fx fy cx cy depth_scale frames, the bound, one
ground-truth pose per frame) and frames.raw (per frame RGB8, then depth u16
little-endian). The synthetic room's rgb.txt, depth.txt and groundtruth.txt
list the frames in the same order.

usage: python raw_frames.py SYNTH_DIR OUT_DIR FRAMES
"""
import os
import sys

import numpy as np
import open3d as o3d

# The `synthetic` preset's bound (qqslam config --preset synthetic).
BOUND = [-1.7, -1.6, -0.1, 1.7, 1.6, 2.6]


def listing(folder, name):
    with open(os.path.join(folder, name)) as f:
        return [line.split() for line in f if line.strip() and not line.startswith("#")]


def main():
    src, dst, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    os.makedirs(dst, exist_ok=True)
    rgb, depth, gt = (listing(src, f)[:n] for f in ("rgb.txt", "depth.txt", "groundtruth.txt"))
    if not (len(rgb) == len(depth) == len(gt) == n):
        sys.exit(f"{src}: fewer than {n} frames")
    with open(os.path.join(src, "intrinsics.txt")) as f:
        fx, fy, cx, cy, w, h = f.read().split()
    meta = f"{w} {h} {fx} {fy} {cx} {cy} 5000 {n}\n" + " ".join(map(str, BOUND)) + "\n"
    with open(os.path.join(dst, "frames.raw"), "wb") as raw:
        for (_, rgb_file), (_, depth_file), pose in zip(rgb, depth, gt):
            colour = np.asarray(o3d.io.read_image(os.path.join(src, rgb_file)))[:, :, :3]
            d = np.asarray(o3d.io.read_image(os.path.join(src, depth_file))).astype("<u2")
            raw.write(np.ascontiguousarray(colour).tobytes())
            raw.write(d.tobytes())
            meta += " ".join(pose[1:8]) + "\n"
    with open(os.path.join(dst, "meta.txt"), "w") as f:
        f.write(meta)


if __name__ == "__main__":
    main()
