#!/usr/bin/env python3
"""Scores reconstructed meshes against an Open3D TSDF reference mesh.

The reference is built here, from the dataset itself: every frame of a folder
in 7-Scenes layout (see peer_open3d.py) integrated at its ground-truth pose
into an Open3D `t.geometry.VoxelBlockGrid` TSDF (1 cm voxels by default) and
extracted with marching cubes. It holds the surface the cameras observed, so
it measures both floaters (precision) and holes (completion) of a mesh of the
same frames.

Scoring uses only third-party code (trimesh's area-weighted surface sampling,
scipy's cKDTree), none of qqslam's evaluation: N samples per mesh (default
200 000), then with d_r = distance of each reconstruction sample to the
nearest reference sample and d_g = distance of each reference sample to the
nearest reconstruction sample, at threshold t (default 5 cm):

    accuracy          mean d_r                (metres, lower is better)
    completion        mean d_g                (metres, lower is better)
    precision         share of d_r < t        (Tanks and Temples / GO-SLAM)
    completion ratio  share of d_g < t        (recall)
    F-score           2 P R / (P + R)

plus each mesh's surface area. Writes <out>/reference.ply (with
reference.json: the parameters it was built with) and <out>/scores.json, and
prints a Markdown table.

    mesh_score.py DATASET --out DIR --mesh qqslam=out/x/mesh.ply \
        --mesh open3d-slam=target/peer/x/mesh.ply
"""

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peer_open3d import list_frames, load_rgbd, read_intrinsics, read_pose  # noqa: E402


def die(msg, code=2):
    print(f"mesh_score: error: {msg}", file=sys.stderr)
    sys.exit(code)


def build_reference(args, path):
    """TSDF fusion of every (strided) frame at its ground-truth pose."""
    import open3d as o3d
    import open3d.core as o3c

    frames = list_frames(args.dataset)[:: args.stride]
    K = read_intrinsics(args.dataset, args)
    device = o3c.Device("CPU:0")
    intrinsic = o3c.Tensor(K, o3c.Dtype.Float64)
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=args.voxel,
        block_resolution=16,
        block_count=args.block_count,
        device=device,
    )
    t0 = time.perf_counter()
    for i, (_, dpath, cpath, ppath) in enumerate(frames):
        depth, color = load_rgbd(dpath, cpath)
        # Open3D takes world-to-camera extrinsics.
        extrinsic = o3c.Tensor(np.linalg.inv(read_pose(ppath)), o3c.Dtype.Float64)
        blocks = vbg.compute_unique_block_coordinates(
            depth, intrinsic, extrinsic, args.depth_scale, args.depth_max,
            args.trunc_mult)
        vbg.integrate(blocks, depth, color, intrinsic, intrinsic, extrinsic,
                      args.depth_scale, args.depth_max, args.trunc_mult)
        if not args.quiet and (i % 50 == 0 or i == len(frames) - 1):
            print(f"reference: integrated {i + 1}/{len(frames)} frames",
                  file=sys.stderr)
    mesh = vbg.extract_triangle_mesh(weight_threshold=args.weight_threshold)
    mesh = mesh.to_legacy()
    if len(mesh.triangles) == 0:
        die("the reference mesh is empty")
    if not o3d.io.write_triangle_mesh(path, mesh):
        die(f"cannot write {path}")
    return len(frames), time.perf_counter() - t0


def load_mesh(path):
    import trimesh

    if not os.path.isfile(path):
        die(f"mesh not found: {path}")
    try:
        m = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # noqa: BLE001 - report any loader failure clearly
        die(f"cannot read mesh {path}: {e}")
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        die(f"{path} has no triangles")
    return m


def sample(mesh, n, seed):
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, dtype=np.float64)


def score(rec_pts, ref_pts, ref_tree, threshold):
    from scipy.spatial import cKDTree

    d_r, _ = ref_tree.query(rec_pts, workers=-1)
    d_g, _ = cKDTree(rec_pts).query(ref_pts, workers=-1)
    p = float(np.mean(d_r < threshold))
    r = float(np.mean(d_g < threshold))
    return {
        "accuracy_m": float(np.mean(d_r)),
        "completion_m": float(np.mean(d_g)),
        "precision": p,
        "completion_ratio": r,
        "f_score": 2 * p * r / (p + r) if p + r > 0 else 0.0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="folder in 7-Scenes layout (the frames the meshes were made from)")
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--mesh", action="append", default=[], metavar="LABEL=PATH",
                    help="a mesh to score (repeatable)")
    ap.add_argument("--reference", help="use this reference mesh instead of building one")
    ap.add_argument("--samples", type=int, default=200_000, help="points sampled per mesh")
    ap.add_argument("--threshold", type=float, default=0.05, help="metres")
    ap.add_argument("--seed", type=int, default=0, help="sampling seed")
    ap.add_argument("--stride", type=int, default=1, help="integrate every k-th frame")
    ap.add_argument("--voxel", type=float, default=0.01, help="reference voxel, metres")
    ap.add_argument("--block-count", type=int, default=60000)
    ap.add_argument("--depth-scale", type=float, default=1000.0)
    ap.add_argument("--depth-max", type=float, default=4.0,
                    help="metres (qqslam's 7scenes preset renders to 4 m)")
    ap.add_argument("--trunc-mult", type=float, default=8.0, help="truncation in voxels")
    ap.add_argument("--weight-threshold", type=float, default=3.0,
                    help="Open3D's extraction weight threshold (frames)")
    ap.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"))
    ap.add_argument("--force", action="store_true",
                    help="rebuild a reference built with other parameters, overwrite scores.json")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    if args.samples < 1 or args.threshold <= 0 or args.stride < 1 or args.voxel <= 0:
        die("--samples, --threshold, --stride and --voxel must be positive")
    if not args.reference and not os.path.isdir(args.dataset):
        die(f"dataset folder not found: {args.dataset}")
    meshes = []
    for m in args.mesh:
        label, sep, path = m.partition("=")
        if not sep or not label or not path:
            die(f"--mesh {m!r}: expected LABEL=PATH")
        meshes.append((label, path))
    os.makedirs(args.out, exist_ok=True)
    scores_path = os.path.join(args.out, "scores.json")
    if os.path.exists(scores_path) and not args.force and meshes:
        die(f"{scores_path} exists (use --force to overwrite)")

    ref_info = {"reference": args.reference}
    if args.reference:
        ref_path = args.reference
    else:
        ref_path = os.path.join(args.out, "reference.ply")
        info_path = os.path.join(args.out, "reference.json")
        params = {
            "dataset": os.path.abspath(args.dataset), "stride": args.stride,
            "voxel": args.voxel, "depth_scale": args.depth_scale,
            "depth_max": args.depth_max, "trunc_mult": args.trunc_mult,
            "weight_threshold": args.weight_threshold,
            "intrinsics": args.intrinsics, "block_resolution": 16,
            "poses": "ground truth",
        }
        old = None
        if os.path.exists(info_path):
            with open(info_path) as f:
                old = json.load(f).get("params")
        if os.path.exists(ref_path) and old == params:
            if not args.quiet:
                print(f"reusing {ref_path}", file=sys.stderr)
            with open(info_path) as f:
                ref_info = json.load(f)
        else:
            if os.path.exists(ref_path) and not args.force:
                die(f"{ref_path} exists but was built with other parameters "
                    "(use --force to rebuild)")
            frames, seconds = build_reference(args, ref_path)
            ref_info = {"params": params, "frames": frames, "seconds": seconds}
            with open(info_path, "w") as f:
                json.dump(ref_info, f, indent=2)

    ref = load_mesh(ref_path)
    ref_pts = sample(ref, args.samples, args.seed)
    from scipy.spatial import cKDTree

    ref_tree = cKDTree(ref_pts)
    rows = [("reference", ref_path, ref, None)]
    for label, path in meshes:
        m = load_mesh(path)
        rows.append((label, path, m, score(sample(m, args.samples, args.seed + 1),
                                           ref_pts, ref_tree, args.threshold)))

    t_cm = 100 * args.threshold
    print(f"| mesh | area [m2] | faces | accuracy [cm] | completion [cm] | "
          f"precision <{t_cm:g} cm | completion ratio <{t_cm:g} cm | F-score |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    out = {"threshold_m": args.threshold, "samples": args.samples, "seed": args.seed,
           "reference_info": ref_info, "meshes": []}
    for label, path, m, s in rows:
        entry = {"label": label, "path": path, "area_m2": float(m.area),
                 "faces": int(len(m.faces))}
        if s is None:
            print(f"| {label} | {m.area:.2f} | {len(m.faces)} | - | - | - | - | - |")
        else:
            entry.update(s)
            print(f"| {label} | {m.area:.2f} | {len(m.faces)} | "
                  f"{100 * s['accuracy_m']:.2f} | {100 * s['completion_m']:.2f} | "
                  f"{s['precision']:.3f} | {s['completion_ratio']:.3f} | {s['f_score']:.3f} |")
        out["meshes"].append(entry)
    if meshes:
        with open(scores_path, "w") as f:
            json.dump(out, f, indent=2)
        if not args.quiet:
            print(f"wrote {scores_path}", file=sys.stderr)


if __name__ == "__main__":
    main()
