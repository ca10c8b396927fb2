#!/usr/bin/env python3
"""Peer baseline for qqslam: Open3D's RGB-D frame-to-model dense SLAM (CPU).

Loads a folder in 7-Scenes layout
    frame-NNNNNN.color.(jpg|png)   RGB, same size as depth
    frame-NNNNNN.depth.png         u16 millimetres, 0 and 65535 invalid
    frame-NNNNNN.pose.txt          4x4 camera-to-world (orthonormalised here)
optionally keeps every k-th frame (--stride), runs
open3d.t.pipelines.slam.Model tracking + integration + raycasting exactly as
Open3D's examples/python/t_reconstruction_system/dense_slam.py does, starting
from the (orthonormalised) ground-truth pose of the first kept frame, and
writes two TUM trajectory files (timestamp tx ty tz qx qy qz qw):
    <out>/est.txt   Open3D's estimate (camera-to-world)
    <out>/gt.txt    ground truth of the same frames
plus <out>/stats.json (frames, frames/s, tracking failures, parameters), and
with --mesh PATH the model's TSDF mesh (marching cubes of the volume it
integrated at its own estimated poses) as PLY.

Timestamps are N / rate with N the 7-Scenes frame number in the file name
(default rate 30 Hz), so a stride-3 (10 Hz) run keeps the real times and its
files associate with the 30 Hz ground truth.
"""

import argparse
import json
import math
import os
import re
import sys
import time

import numpy as np

FRAME_RE = re.compile(r"^frame-(\d+)\.depth\.png$")


def die(msg, code=2):
    print(f"peer_open3d: error: {msg}", file=sys.stderr)
    sys.exit(code)


def orthonormalise(T):
    """Nearest rotation (SVD) for the 3x3 block; keeps the translation."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:  # reflection: flip the last singular vector
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3]
    return out


def rot_to_quat(R):
    """Rotation matrix -> unit quaternion (qx, qy, qz, qw), qw >= 0."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        qw = 0.25 * s
        qx = (m[2, 1] - m[1, 2]) / s
        qy = (m[0, 2] - m[2, 0]) / s
        qz = (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        qw = (m[2, 1] - m[1, 2]) / s
        qx = 0.25 * s
        qy = (m[0, 1] + m[1, 0]) / s
        qz = (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        qw = (m[0, 2] - m[2, 0]) / s
        qx = (m[0, 1] + m[1, 0]) / s
        qy = 0.25 * s
        qz = (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        qw = (m[1, 0] - m[0, 1]) / s
        qx = (m[0, 2] + m[2, 0]) / s
        qy = (m[1, 2] + m[2, 1]) / s
        qz = 0.25 * s
    q = np.array([qx, qy, qz, qw])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return q


def write_tum(path, stamps, poses):
    with open(path, "w") as f:
        for t, T in zip(stamps, poses):
            q = rot_to_quat(orthonormalise(T)[:3, :3])
            x, y, z = T[:3, 3]
            f.write(f"{t:.6f} {x:.9f} {y:.9f} {z:.9f} "
                    f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def list_frames(folder):
    if not os.path.isdir(folder):
        die(f"dataset folder not found: {folder}")
    frames = []
    for name in sorted(os.listdir(folder)):
        m = FRAME_RE.match(name)
        if not m:
            continue
        num = int(m.group(1))
        stem = os.path.join(folder, f"frame-{m.group(1)}")
        color = None
        for ext in (".color.jpg", ".color.png"):
            if os.path.isfile(stem + ext):
                color = stem + ext
                break
        pose = stem + ".pose.txt"
        if color is None:
            die(f"no colour image for {stem}.depth.png")
        if not os.path.isfile(pose):
            die(f"no pose file {pose}")
        frames.append((num, stem + ".depth.png", color, pose))
    if not frames:
        die(f"no frame-NNNNNN.depth.png files in {folder}")
    frames.sort()
    return frames


def read_pose(path):
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except Exception as e:  # noqa: BLE001 - report any parse failure clearly
        die(f"cannot parse pose {path}: {e}")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        die(f"pose {path} is not a finite 4x4 matrix (shape {T.shape})")
    return orthonormalise(T)


def read_intrinsics(folder, args):
    """fx fy cx cy: command line > camera-intrinsics.txt > 7-Scenes default."""
    K = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
    path = os.path.join(folder, "camera-intrinsics.txt")
    if os.path.isfile(path):
        try:
            Kf = np.loadtxt(path)
            if Kf.shape == (3, 3):
                K = Kf
        except Exception as e:  # noqa: BLE001
            die(f"cannot parse {path}: {e}")
    if args.intrinsics:
        fx, fy, cx, cy = args.intrinsics
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    return K


def load_rgbd(dpath, cpath):
    """One 7-Scenes frame as Open3D tensor images: u16 depth with 65535 set to 0
    (7-Scenes marks invalid depth with 65535 as well as 0), and its colour image
    of the same size."""
    import open3d as o3d
    import open3d.core as o3c

    depth = o3d.t.io.read_image(dpath)
    if depth.is_empty():
        die(f"cannot read depth image {dpath}")
    d = np.asarray(depth.as_tensor().numpy())
    if d.dtype != np.uint16:
        die(f"depth {dpath} is {d.dtype}, expected 16-bit")
    d = d.copy()
    d[d == 65535] = 0
    color = o3d.t.io.read_image(cpath)
    if color.is_empty():
        die(f"cannot read colour image {cpath}")
    if color.rows != d.shape[0] or color.columns != d.shape[1]:
        die(f"colour {cpath} is {color.columns}x{color.rows}, depth is "
            f"{d.shape[1]}x{d.shape[0]}")
    return o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d))), color


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="folder in 7-Scenes layout")
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--stride", type=int, default=1,
                    help="keep every k-th frame (3 -> 10 Hz from 30 Hz)")
    ap.add_argument("--max-frames", type=int, default=0,
                    help="stop after this many kept frames (0 = all)")
    ap.add_argument("--rate", type=float, default=30.0,
                    help="sensor rate in Hz for timestamps = N / rate")
    ap.add_argument("--voxel-size", type=float, default=0.01, help="metres")
    ap.add_argument("--block-count", type=int, default=40000)
    ap.add_argument("--depth-scale", type=float, default=1000.0)
    ap.add_argument("--depth-min", type=float, default=0.1)
    ap.add_argument("--depth-max", type=float, default=3.5)
    ap.add_argument("--depth-diff", type=float, default=0.07,
                    help="odometry correspondence distance threshold (m)")
    ap.add_argument("--trunc-mult", type=float, default=8.0,
                    help="TSDF truncation in voxels")
    ap.add_argument("--intrinsics", type=float, nargs=4,
                    metavar=("FX", "FY", "CX", "CY"))
    ap.add_argument("--mesh", metavar="PATH",
                    help="also write the TSDF mesh of the model (PLY)")
    ap.add_argument("--mesh-weight-threshold", type=float, default=3.0,
                    help="Open3D's extraction weight threshold (frames)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    if args.stride < 1:
        die("--stride must be >= 1")

    try:
        import open3d as o3d
        import open3d.core as o3c
    except ImportError as e:
        die(f"cannot import open3d ({e}); install bench/requirements-peer.txt"
            " (Open3D also needs the system library libusb-1.0-0)")

    frames = list_frames(args.dataset)[:: args.stride]
    if args.max_frames > 0:
        frames = frames[: args.max_frames]
    K = read_intrinsics(args.dataset, args)
    os.makedirs(args.out, exist_ok=True)

    device = o3c.Device("CPU:0")
    intrinsic = o3c.Tensor(K, o3c.Dtype.Float64)

    T0 = read_pose(frames[0][3])
    gt_poses = [read_pose(f[3]) for f in frames]
    stamps = [f[0] / args.rate for f in frames]

    T_frame_to_model = o3c.Tensor(T0, o3c.Dtype.Float64)
    model = o3d.t.pipelines.slam.Model(args.voxel_size, 16, args.block_count,
                                       T_frame_to_model, device)
    d0, _ = load_rgbd(frames[0][1], frames[0][2])
    input_frame = o3d.t.pipelines.slam.Frame(d0.rows, d0.columns, intrinsic, device)
    raycast_frame = o3d.t.pipelines.slam.Frame(d0.rows, d0.columns, intrinsic, device)

    poses = []
    failures = []  # (frame number, reason)
    fitness = []
    t_io = 0.0
    t_slam = 0.0
    t_frames = []  # per-frame SLAM seconds
    wall0 = time.perf_counter()
    for i, (num, dpath, cpath, _) in enumerate(frames):
        a = time.perf_counter()
        depth, color = load_rgbd(dpath, cpath)
        b = time.perf_counter()
        input_frame.set_data_from_image("depth", depth)
        input_frame.set_data_from_image("color", color)
        if i > 0:
            try:
                result = model.track_frame_to_model(
                    input_frame, raycast_frame, args.depth_scale,
                    args.depth_max, args.depth_diff)
                fit = float(result.fitness)
                fitness.append(fit)
                if not np.all(np.isfinite(result.transformation.numpy())):
                    raise RuntimeError("non-finite transformation")
                T_frame_to_model = T_frame_to_model @ result.transformation
                if fit < 0.3:
                    failures.append((num, f"low fitness {fit:.3f}"))
            except RuntimeError as e:
                # keep the previous pose (constant-position fallback)
                failures.append((num, f"tracking error: {e}"))
                if not args.quiet:
                    print(f"frame {num}: tracking failed ({e}); keeping the "
                          "previous pose", file=sys.stderr)
        poses.append(T_frame_to_model.cpu().numpy().copy())
        model.update_frame_pose(i, T_frame_to_model)
        model.integrate(input_frame, args.depth_scale, args.depth_max,
                        args.trunc_mult)
        model.synthesize_model_frame(raycast_frame, args.depth_scale,
                                     args.depth_min, args.depth_max,
                                     args.trunc_mult, False)
        c = time.perf_counter()
        t_io += b - a
        t_slam += c - b
        t_frames.append(c - b)
        if not args.quiet and (i % 20 == 0 or i == len(frames) - 1):
            err = np.linalg.norm(poses[-1][:3, 3] - gt_poses[i][:3, 3])
            print(f"{i + 1:4d}/{len(frames)} frame {num}: |t - t_gt| = "
                  f"{100 * err:.2f} cm, slam {1000 * (c - b):.0f} ms")
    wall = time.perf_counter() - wall0

    write_tum(os.path.join(args.out, "est.txt"), stamps, poses)
    write_tum(os.path.join(args.out, "gt.txt"), stamps, gt_poses)
    n = len(frames)
    stats = {
        "method": "open3d-dense-slam",
        "open3d_version": o3d.__version__,
        "dataset": os.path.abspath(args.dataset),
        "stride": args.stride,
        "rate_hz": args.rate / args.stride,
        "frames": n,
        "fps_slam": n / t_slam if t_slam > 0 else None,
        "fps_wall": n / wall if wall > 0 else None,
        # 1 / median per-frame time: less sensitive to other load on a
        # shared machine than the mean
        "fps_median": 1.0 / float(np.median(t_frames)),
        "seconds_slam": t_slam,
        "seconds_io": t_io,
        "tracking_failures": len(failures),
        "failures": failures,
        "fitness_min": min(fitness) if fitness else None,
        "fitness_mean": float(np.mean(fitness)) if fitness else None,
        "params": {
            "voxel_size": args.voxel_size, "block_resolution": 16,
            "block_count": args.block_count, "depth_scale": args.depth_scale,
            "depth_min": args.depth_min, "depth_max": args.depth_max,
            "depth_diff": args.depth_diff,
            "trunc_voxel_multiplier": args.trunc_mult,
            "method": "PointToPlane (default)",
            "criteria": "default 6/3/1 iterations per pyramid level",
            "intrinsics": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        },
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
    }
    if args.mesh:
        mesh = model.extract_trianglemesh(args.mesh_weight_threshold).to_legacy()
        if len(mesh.triangles) == 0:
            die("the model's mesh is empty")
        if not o3d.io.write_triangle_mesh(args.mesh, mesh):
            die(f"cannot write {args.mesh}")
        stats["mesh"] = {"path": args.mesh, "triangles": len(mesh.triangles),
                         "weight_threshold": args.mesh_weight_threshold}
    with open(os.path.join(args.out, "stats.json"), "w") as f:
        json.dump(stats, f, indent=2)
    print(f"open3d: {n} frames, {stats['fps_slam']:.2f} frames/s (SLAM only; "
          f"{stats['fps_median']:.2f} from the median frame), "
          f"{stats['fps_wall']:.2f} frames/s (with image loading), "
          f"{len(failures)} tracking failures -> {args.out}")


if __name__ == "__main__":
    main()
