#!/usr/bin/env python3
"""Does a 7-Scenes-layout sequence's depth agree in scale with its ground-truth poses?

For frame pairs (i, i + gap) it aligns frame j's depth point cloud to frame i's
by point-to-plane ICP (Open3D, coarse to fine), started at the ground-truth
relative pose, and fits one scale between the two sets of relative
translations: s = sum(t_icp . t_gt) / sum(|t_gt|^2). Each pair is aligned on
its own, so no drift accumulates: s measures the depth images against the
poses, not a tracker. A depth-based tracker that follows its depth exactly
moves s times as far as the ground truth; its Sim(3) scale to the ground
truth (`qqslam eval`, evo -as) is then about 1 / s.

    target/peer-venv/bin/python bench/depth_scale_check.py DATASET... [--gap 10] [--every 5]

Prints per sequence: pairs used, s with a bootstrap 90% interval, 1 / s, the
median rotation disagreement, ICP's median fitness, and a second fit that
also allows the poses to be of a frame offset from the depth camera (a lever
arm x: t_gt = k t_icp + (R - I) x), its k (= 1 / s without an offset) and |x|,
and s fitted per camera axis: lateral (x, y) and forward (z), with the forward
components' share of the squared translation (a depth scale error moves both
alike, a focal-length error only the lateral ones). A synthetic sequence
(`qqslam synth --layout 7scenes`), whose depth and poses agree by
construction, gives s = 1 within its interval: the check of the check.
"""

import argparse
import glob
import os
import sys

import numpy as np
import open3d as o3d


def intrinsics(folder, width, height):
    path = os.path.join(folder, "camera-intrinsics.txt")
    if os.path.exists(path):
        k = np.loadtxt(path)
        if k.shape != (3, 3):
            sys.exit(f"{path}: expected a 3x3 matrix, got shape {k.shape}")
        fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    else:
        # 7-Scenes' published Kinect intrinsics.
        fx, fy, cx, cy = 585.0, 585.0, 320.0, 240.0
    return o3d.camera.PinholeCameraIntrinsic(width, height, fx, fy, cx, cy)


def frames(folder):
    depths = sorted(glob.glob(os.path.join(folder, "frame-*.depth.png")))
    out = []
    for d in depths:
        stem = d[: -len(".depth.png")]
        pose = stem + ".pose.txt"
        if not os.path.exists(pose):
            sys.exit(f"{pose}: missing (every frame needs its ground-truth pose)")
        t = np.loadtxt(pose)
        if t.shape != (4, 4) or not np.all(np.isfinite(t)):
            sys.exit(f"{pose}: not a finite 4x4 matrix")
        out.append((d, t))
    if len(out) < 2:
        sys.exit(f"{folder}: fewer than two frame-*.depth.png with poses")
    return out


def cloud(path, k, voxel):
    raw = np.asarray(o3d.io.read_image(path)).astype(np.float32)
    # 65535 marks missing depth in 7-Scenes.
    raw[raw >= 65535] = 0
    depth = o3d.geometry.Image(raw)
    pc = o3d.geometry.PointCloud.create_from_depth_image(
        depth, k, depth_scale=1000.0, depth_trunc=4.0
    )
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel, max_nn=30))
    return pc


def align(src, dst, init, voxel):
    t = init
    fitness = 0.0
    for scale in (4.0, 2.0, 1.0):
        r = o3d.pipelines.registration.registration_icp(
            src,
            dst,
            max_correspondence_distance=2.0 * scale * voxel,
            init=t,
            estimation_method=o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            criteria=o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30),
        )
        t, fitness = r.transformation, r.fitness
    return t, fitness


def rotation_deg(r):
    c = (np.trace(r) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def check(folder, gap, every, voxel, min_baseline, seed):
    fr = frames(folder)
    h, w = np.asarray(o3d.io.read_image(fr[0][0])).shape[:2]
    k = intrinsics(folder, w, h)
    cache = {}

    def pc(i):
        if i not in cache:
            cache[i] = cloud(fr[i][0], k, voxel)
        return cache[i]

    t_icp, t_gt, r_gt, rot, fit = [], [], [], [], []
    for i in range(0, len(fr) - gap, every):
        j = i + gap
        rel = np.linalg.inv(fr[i][1]) @ fr[j][1]  # frame j -> frame i
        if np.linalg.norm(rel[:3, 3]) < min_baseline:
            continue
        est, fitness = align(pc(j), pc(i), rel, voxel)
        if fitness < 0.3:
            continue
        t_icp.append(est[:3, 3])
        t_gt.append(rel[:3, 3])
        r_gt.append(rel[:3, :3])
        rot.append(rotation_deg(est[:3, :3].T @ rel[:3, :3]))
        fit.append(fitness)
        cache.pop(i, None)
    if len(t_gt) < 3:
        return folder, len(t_gt), None
    a, b = np.array(t_icp), np.array(t_gt)
    s = float(np.sum(a * b) / np.sum(b * b))
    rng = np.random.default_rng(seed)
    boot = []
    for _ in range(2000):
        idx = rng.integers(0, len(b), len(b))
        boot.append(np.sum(a[idx] * b[idx]) / np.sum(b[idx] * b[idx]))
    lo, hi = np.percentile(boot, [5, 95])
    baseline = float(np.median(np.linalg.norm(b, axis=1)))
    k_lever, x_lever = lever_arm_fit(a, b, np.array(r_gt))
    # Per camera axis: a depth scale error moves all three alike, an error of
    # the focal length only the lateral (x, y) components; one calibration
    # error would give the same pair of scales on every sequence.
    s_xy = float(np.sum(a[:, :2] * b[:, :2]) / np.sum(b[:, :2] ** 2))
    s_z = float(np.sum(a[:, 2] * b[:, 2]) / np.sum(b[:, 2] ** 2))
    share_z = float(np.sum(b[:, 2] ** 2) / np.sum(b * b))
    return folder, len(b), (
        s, lo, hi, baseline, float(np.median(rot)), float(np.median(fit)), k_lever, x_lever,
        s_xy, s_z, share_z,
    )


def lever_arm_fit(t_icp, t_gt, r_gt):
    """Scale and lever arm at once: if the poses are of a frame offset by x from
    the depth camera, t_gt = k t_icp + (R - I) x for every pair (R its relative
    rotation). Least squares over (k, x); k = 1 / s when there is no offset."""
    rows, rhs = [], []
    for ti, tg, r in zip(t_icp, t_gt, r_gt):
        m = r - np.eye(3)
        for d in range(3):
            rows.append([ti[d], m[d, 0], m[d, 1], m[d, 2]])
            rhs.append(tg[d])
    sol, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
    return float(sol[0]), sol[1:]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+", help="7-Scenes-layout folders (frame-*.depth.png, frame-*.pose.txt)")
    ap.add_argument("--gap", type=int, default=10, help="frames between the two of a pair (10)")
    ap.add_argument("--every", type=int, default=5, help="a pair starts every this many frames (5)")
    ap.add_argument("--voxel", type=float, default=0.01, help="ICP's finest voxel, m (0.01)")
    ap.add_argument("--min-baseline", type=float, default=0.05,
                    help="skip pairs whose ground-truth translation is shorter, m (0.05)")
    ap.add_argument("--seed", type=int, default=0, help="bootstrap seed (0)")
    args = ap.parse_args()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    for d in args.datasets:
        if not os.path.isdir(d):
            sys.exit(f"{d}: not a folder")
    print(f"{'sequence':32} {'pairs':>5} {'median |t| m':>12} {'s (90% CI)':>26} {'1/s':>7} {'rot. deg':>8} {'fitness':>7}"
          f"  {'with a lever arm: 1/s':>21} {'arm cm':>6}  {'s lateral':>9} {'s forward':>9} {'forward share':>13}")
    for d in args.datasets:
        name, n, r = check(d, args.gap, args.every, args.voxel, args.min_baseline, args.seed)
        label = os.path.basename(os.path.normpath(name))
        if r is None:
            print(f"{label:32} {n:>5}  too few pairs with a baseline and an ICP fit")
            continue
        s, lo, hi, base, rot, fit, k, x, s_xy, s_z, share_z = r
        print(f"{label:32} {n:>5} {base:>12.3f} {s:>8.4f} ({lo:.4f}-{hi:.4f}) {1 / s:>7.4f} {rot:>8.2f} {fit:>7.2f}"
              f"  {k:>21.4f} {100 * np.linalg.norm(x):>6.1f}  {s_xy:>9.4f} {s_z:>9.4f} {share_z:>13.2f}")


if __name__ == "__main__":
    main()
