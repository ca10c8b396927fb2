#!/usr/bin/env bash
# Peer comparison: Open3D dense RGB-D SLAM (frame-to-model) vs qqslam on a
# 7-Scenes-layout folder, at 30 Hz (all frames) and 10 Hz (every 3rd frame),
# scored by evo (evo_ape tum gt est -a) and, when the binary exists, by
# `qqslam eval`. Prints one table at the end.
#
#   bash bench/peer_compare.sh [DATASET]
#
# Environment:
#   DATASET      folder (default ../shared/data/7scenes-redkitchen-600-799, beside the repository)
#   PEER_ARGS    extra arguments for bench/peer_open3d.py (e.g. "--voxel-size 0.02")
#   QQSLAM       qqslam binary (default target/release/qqslam)
#   PEER_VENV    venv folder (default target/peer-venv)
#   OMP_NUM_THREADS  defaults to 1 (the machine is shared)
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
DATASET="${1:-${DATASET:-$ROOT/../shared/data/7scenes-redkitchen-600-799}}"
VENV="${PEER_VENV:-$ROOT/target/peer-venv}"
OUT="$ROOT/target/peer"
QQSLAM="${QQSLAM:-$ROOT/target/release/qqslam}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
read -r -a PEER_EXTRA <<< "${PEER_ARGS:-}"

say() { printf '[peer] %s\n' "$*" >&2; }

if [ ! -d "$DATASET" ]; then
  say "dataset folder not found: $DATASET"
  exit 2
fi

# ---------------------------------------------------------------- venv
if [ ! -x "$VENV/bin/python" ]; then
  say "creating venv $VENV"
  python3 -m venv "$VENV"
fi
if ! "$VENV/bin/python" -c 'import open3d, evo, numpy' >/dev/null 2>&1; then
  say "installing bench/requirements-peer.txt"
  "$VENV/bin/pip" install -q -r "$ROOT/bench/requirements-peer.txt"
fi
# Open3D's wheel links libusb-1.0 (for its RealSense/Kinect support), which
# slim Debian images lack.
if ! "$VENV/bin/python" -c 'import open3d' >/dev/null 2>&1; then
  # Captured first: under pipefail, `python ... | grep -q` fails with python's status.
  import_error=$("$VENV/bin/python" -c 'import open3d' 2>&1 || true)
  if grep -q libusb <<<"$import_error"; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      say "installing libusb-1.0-0 (needed by the open3d wheel)"
      (apt-get install -y -qq libusb-1.0-0 || { apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }) >/dev/null
    else
      say "open3d needs libusb-1.0.so.0: install the libusb-1.0-0 package"
      exit 2
    fi
  fi
  "$VENV/bin/python" -c 'import open3d' >/dev/null  # fail loudly if still broken
fi
PY="$VENV/bin/python"
EVO_APE="$VENV/bin/evo_ape"
mkdir -p "$OUT"

# ---------------------------------------------------------------- helpers
ROWS=()   # "method|rate|frames|evo_cm|qq_ate|fps"

# evo ATE RMSE in cm (SE(3) Umeyama alignment, default association)
evo_rmse_cm() {  # gt est log
  if "$EVO_APE" tum "$1" "$2" -a > "$3" 2>&1; then
    awk '$1=="rmse"{printf "%.2f", $2*100}' "$3"
  else
    say "evo_ape failed, see $3"
    echo "fail"
  fi
}

HAVE_QQ_EVAL=0
if [ -x "$QQSLAM" ] && "$QQSLAM" eval --help >/dev/null 2>&1; then
  HAVE_QQ_EVAL=1
else
  say "qqslam eval not available ($QQSLAM eval --help failed or binary missing): skipping qqslam's own ATE"
fi
HAVE_QQ_RUN=0
if [ -x "$QQSLAM" ] && "$QQSLAM" run --help >/dev/null 2>&1; then
  HAVE_QQ_RUN=1
else
  say "qqslam run not available: skipping the qqslam trajectory"
fi

# qqslam's own ATE (`qqslam eval --gt GT --est EST`); the output is kept whole
# in the log and its rigid "ATE RMSE [m]" row is shown in the table, in cm.
qq_eval() {  # gt est log
  if [ "$HAVE_QQ_EVAL" != 1 ]; then echo "n/a"; return; fi
  if "$QQSLAM" eval --gt "$1" --est "$2" > "$3" 2>&1; then
    local v
    v=$(awk '$1=="ATE" && $2=="RMSE" && $3=="[m]" {printf "%.2f cm", $4 * 100; exit}' "$3")
    echo "${v:-see-log}"
  else
    say "qqslam eval failed, see $3"
    echo "fail"
  fi
}

# ---------------------------------------------------------------- Open3D
for stride in 1 3; do
  rate=$((30 / stride))
  dir="$OUT/open3d-${rate}hz"
  say "Open3D dense SLAM at $rate Hz (stride $stride) -> $dir"
  "$PY" "$ROOT/bench/peer_open3d.py" "$DATASET" --out "$dir" --stride "$stride" \
    --quiet "${PEER_EXTRA[@]}" 2>&1 | tee "$dir.log" | grep -v 'Open3D WARNING'
  frames=$(wc -l < "$dir/est.txt")
  fps=$("$PY" -c 'import json,sys; print("%.2f" % json.load(open(sys.argv[1]))["fps_slam"])' "$dir/stats.json")
  fails=$("$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["tracking_failures"])' "$dir/stats.json")
  [ "$fails" != 0 ] && say "Open3D: $fails frames with tracking trouble at $rate Hz (see $dir/stats.json)"
  ate=$(evo_rmse_cm "$dir/gt.txt" "$dir/est.txt" "$dir/evo.txt")
  say "evo ATE RMSE ($rate Hz): $ate cm"
  qq=$(qq_eval "$dir/gt.txt" "$dir/est.txt" "$dir/qqslam-eval.txt")
  ROWS+=("open3d|${rate} Hz|$frames|$ate|$qq|$fps")
done

# ---------------------------------------------------------------- qqslam
# qqslam at 30 Hz (default preset) and at 10 Hz (every 3rd frame, tracking
# learning rate 1e-2, which suits the 3x larger motion per frame). Its
# trajectory uses timestamps N/30 s for frame N, like peer_open3d.py, so it
# associates with the ground truth in target/peer/open3d-*/gt.txt.
qq_run() {  # rate stride extra-args...
  local rate=$1 stride=$2; shift 2
  local dir="$OUT/qqslam-${rate}hz"
  say "qqslam run at $rate Hz -> $dir"
  local t0 t1
  t0=$(date +%s.%N)
  if "$QQSLAM" run "$DATASET" --out "$dir" --force --stride "$stride" "$@" 2>&1 | tee "$dir.log"; then
    t1=$(date +%s.%N)
    local est="$dir/trajectory.txt"
    if [ -s "$est" ]; then
      local frames fps gt ate qq
      frames=$(grep -cvE '^\s*(#|$)' "$est")
      fps=$(awk -v n="$frames" -v a="$t0" -v b="$t1" 'BEGIN{printf "%.2f", n/(b-a)}')
      gt="$OUT/open3d-${rate}hz/gt.txt"
      ate=$(evo_rmse_cm "$gt" "$est" "$dir/evo.txt")
      qq=$(qq_eval "$gt" "$est" "$dir/qqslam-eval.txt")
      ROWS+=("qqslam|${rate} Hz|$frames|$ate|$qq|$fps")
    else
      say "qqslam run wrote no $est"
      ROWS+=("qqslam|${rate} Hz|0|fail|fail|-")
    fi
  else
    say "qqslam run failed, see $dir.log"
    ROWS+=("qqslam|${rate} Hz|0|fail|fail|-")
  fi
}
if [ "$HAVE_QQ_RUN" = 1 ]; then
  qq_run 30 1
  qq_run 10 3 --no-mesh --set tracking.lr_rotation=1e-2 --set tracking.lr_translation=1e-2
fi

# ---------------------------------------------------------------- table
echo
printf '%-8s | %-6s | %6s | %15s | %18s | %9s\n' method rate frames "ATE RMSE evo cm" "ATE (qqslam eval)" "frames/s"
printf -- '---------+--------+--------+-----------------+--------------------+----------\n'
for r in "${ROWS[@]}"; do
  IFS='|' read -r m rt fr a q f <<< "$r"
  printf '%-8s | %-6s | %6s | %15s | %18s | %9s\n' "$m" "$rt" "$fr" "$a" "$q" "$f"
done
echo "(frames/s: Open3D = tracking+integration+raycast on CPU, OMP_NUM_THREADS=$OMP_NUM_THREADS, image loading excluded; qqslam = wall time of 'qqslam run')"
