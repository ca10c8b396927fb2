#!/usr/bin/env python3
"""Report of bench/soak.sh: resident memory (sampled once a second) and time
per frame (frames.json) in ten bins over the run, the growth between the
second and the last bin, and a check that no output holds a non-finite number
(trajectory.txt, metrics.json, frames.json, the vertices of mesh.ply). Exit
status 1 on a non-finite value."""
import json
import math
import struct
import sys
from pathlib import Path

BINS = 10


def bins(values, n=BINS):
    size = max(1, math.ceil(len(values) / n))
    return [values[i:i + size] for i in range(0, len(values), size)]


def non_finite_json(node, path="$"):
    """Paths of NaN/inf numbers (Python's json reads NaN and Infinity)."""
    if isinstance(node, float) and not math.isfinite(node):
        yield path
    elif isinstance(node, dict):
        for k, v in node.items():
            yield from non_finite_json(v, f"{path}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from non_finite_json(v, f"{path}[{i}]")


def ply_vertices(path):
    """x, y, z of every vertex of a binary little-endian PLY."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    count, props, in_vertex = 0, [], False
    sizes = {"float": 4, "float32": 4, "double": 8, "uchar": 1, "uint8": 1,
             "int": 4, "int32": 4, "uint": 4, "short": 2, "ushort": 2}
    codes = {"float": "f", "float32": "f", "double": "d", "uchar": "B", "uint8": "B",
             "int": "i", "int32": "i", "uint": "I", "short": "h", "ushort": "H"}
    for line in header:
        w = line.split()
        if w[:2] == ["element", "vertex"]:
            count, in_vertex = int(w[2]), True
        elif w[:1] == ["element"]:
            in_vertex = False
        elif w[:1] == ["property"] and in_vertex:
            props.append((w[2], w[1]))
    fmt = "<" + "".join(codes[t] for _, t in props)
    stride = sum(sizes[t] for _, t in props)
    names = [n for n, _ in props]
    ix = [names.index(a) for a in "xyz"]
    for i in range(count):
        row = struct.unpack_from(fmt, data, end + i * stride)
        yield [row[j] for j in ix]


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "target/soak")
    run = out / "run"
    frames = json.loads((run / "frames.json").read_text())
    ms = [f["ms"] for f in frames]
    rss = [tuple(map(float, l.split())) for l in (out / "rss.txt").read_text().split("\n") if l.strip()]

    print(f"{len(ms)} frames; {len(rss)} memory samples over {rss[-1][0]:.0f} s")
    print("\n| frames | mean ms/frame | max ms/frame |")
    print("|---|---:|---:|")
    start = 0
    ms_bins = bins(ms)
    for b in ms_bins:
        print(f"| {start}-{start + len(b) - 1} | {sum(b) / len(b):.1f} | {max(b):.1f} |")
        start += len(b)
    print("\n| seconds | RSS MiB (max in bin) |")
    print("|---|---:|")
    rss_bins = bins(rss)
    for b in rss_bins:
        print(f"| {b[0][0]:.0f}-{b[-1][0]:.0f} | {max(r[1] for r in b) / 1024:.1f} |")
    # The first bin holds start-up (map allocation, first-frame iterations).
    ms_growth = (sum(ms_bins[-1]) / len(ms_bins[-1])) / (sum(ms_bins[1]) / len(ms_bins[1]))
    rss_growth = max(r[1] for r in rss_bins[-1]) / max(r[1] for r in rss_bins[1])
    print(f"\nlast bin / second bin: time per frame x{ms_growth:.3f}, resident memory x{rss_growth:.3f}")

    bad = []
    for line_no, line in enumerate((run / "trajectory.txt").read_text().splitlines(), 1):
        if line.startswith("#") or not line.strip():
            continue
        if not all(math.isfinite(float(v)) for v in line.split()):
            bad.append(f"trajectory.txt:{line_no}")
    for name in ["metrics.json", "frames.json"]:
        bad += [f"{name}: {p}" for p in non_finite_json(json.loads((run / name).read_text()))]
    mesh = run / "mesh.ply"
    if mesh.exists():
        bad += [f"mesh.ply vertex {i}" for i, v in enumerate(ply_vertices(mesh))
                if not all(math.isfinite(c) for c in v)]
    if bad:
        print(f"non-finite values ({len(bad)}): " + ", ".join(bad[:20]))
        sys.exit(1)
    print("no NaN or inf in trajectory.txt, metrics.json, frames.json, mesh.ply")


if __name__ == "__main__":
    main()
