#!/usr/bin/env bash
# Time to the first tracked frame and frames/s of `qqslam run`, two first-frame
# initialisations side by side in one run on the same machine: 500 iterations
# (inside METHOD.md's 200-1000) and the default (`mapping.first_iterations`).
#
#   bash bench/startup_compare.sh [DATASET] [MAX_FRAMES]
#
# DATASET defaults to ../shared/data/7scenes-redkitchen-300-599 beside the
# repository; MAX_FRAMES to 100. Builds the release binary; writes runs to
# target/startup/{before,after} and prints one line per run and the ratios.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DATASET="${1:-$ROOT/../shared/data/7scenes-redkitchen-300-599}"
FRAMES="${2:-100}"
[ -d "$DATASET" ] || { echo "startup_compare: dataset folder $DATASET does not exist" >&2; exit 2; }
cd "$ROOT"
cargo build --release -p qqslam -q
BIN=target/release/qqslam
OUT=target/startup
mkdir -p "$OUT"
cpu=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ *//')
echo "CPU: $cpu, $(nproc) cores; $DATASET, $FRAMES frames"

run() { # label, extra args...
  local label=$1; shift
  "$BIN" run "$DATASET" --out "$OUT/$label" --force --no-mesh --no-map \
    --max-frames "$FRAMES" "$@" > "$OUT/$label.log" 2>&1 \
    || { echo "run $label failed, see $OUT/$label.log" >&2; exit 1; }
  python3 - "$label" "$OUT/$label/metrics.json" <<'PY'
import json, sys
label, path = sys.argv[1:]
m = json.load(open(path))
ate = m.get("ate") or {}
print(f"{label:7s} first tracked frame {m['first_tracked_seconds']:7.1f} s   "
      f"{m['fps']:.3f} frames/s   ATE {100 * ate.get('rmse', float('nan')):.2f} cm   "
      f"scale {ate.get('sim3_scale', float('nan')):.4f}")
PY
}

run before --set mapping.first_iterations=500
run after
python3 - "$OUT/before/metrics.json" "$OUT/after/metrics.json" <<'PY'
import json, sys
b, a = (json.load(open(p)) for p in sys.argv[1:])
print(f"first tracked frame: {b['first_tracked_seconds'] / a['first_tracked_seconds']:.1f}x sooner; "
      f"frames/s: {a['fps'] / b['fps']:.2f}x")
PY
