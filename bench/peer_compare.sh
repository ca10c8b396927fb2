#!/usr/bin/env bash
# Peer comparison: Open3D dense RGB-D SLAM (frame-to-model) vs qqslam on
# 7-Scenes-layout folders, at 30 Hz (all frames) and 10 Hz (every 3rd frame),
# qqslam over several seeds, scored by evo (evo_ape tum gt est -a) and by
# `qqslam eval` (rigid ATE and Sim(3) scale). Prints one table per run and a
# summary with mean and standard deviation over the seeds.
#
#   bash bench/peer_compare.sh [DATASET...]
#
# Environment:
#   DATASETS     folders (default: the three 7-Scenes RedKitchen segments in
#                ../shared/data beside the repository); arguments override it
#   SEEDS        qqslam seeds (default "0 1 2"); Open3D has no seed and runs once
#   RATES        frame rates, each 30 / stride (default "30 10")
#   QQ_ARGS      extra arguments for `qqslam run` (e.g. "--set tracking.iterations=20")
#   PEER_ARGS    extra arguments for bench/peer_open3d.py (e.g. "--voxel-size 0.02")
#   QQSLAM       qqslam binary (default target/release/qqslam)
#   PEER_VENV    venv folder (default target/peer-venv)
#   OMP_NUM_THREADS  defaults to 1 (the machine is shared)
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
DATA="$ROOT/../shared/data"
if [ "$#" -gt 0 ]; then
  DATASETS=("$@")
elif [ -n "${DATASETS:-}" ]; then
  read -r -a DATASETS <<< "$DATASETS"
else
  DATASETS=("$DATA/7scenes-redkitchen-300-599" "$DATA/7scenes-redkitchen-600-799" "$DATA/7scenes-redkitchen-800-999")
fi
read -r -a SEED_LIST <<< "${SEEDS:-0 1 2}"
read -r -a RATE_LIST <<< "${RATES:-30 10}"
read -r -a QQ_EXTRA <<< "${QQ_ARGS:-}"
VENV="${PEER_VENV:-$ROOT/target/peer-venv}"
OUT="$ROOT/target/peer"
QQSLAM="${QQSLAM:-$ROOT/target/release/qqslam}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
read -r -a PEER_EXTRA <<< "${PEER_ARGS:-}"

say() { printf '[peer] %s\n' "$*" >&2; }

for d in "${DATASETS[@]}"; do
  if [ ! -d "$d" ]; then
    say "dataset folder not found: $d"
    exit 2
  fi
done
for r in "${RATE_LIST[@]}"; do
  case "$r" in
    30|15|10|6|5|3|2|1) ;;
    *) say "RATES: $r Hz is not 30 divided by a whole stride"; exit 2 ;;
  esac
done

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
ROWS=()   # "dataset|method|rate|seed|frames|evo_cm|qq_cm|scale|fps|loop_fps"

# evo ATE RMSE in cm (SE(3) Umeyama alignment, default association)
evo_rmse_cm() {  # gt est log
  if "$EVO_APE" tum "$1" "$2" -a > "$3" 2>&1; then
    awk '$1=="rmse"{printf "%.2f", $2*100}' "$3"
  else
    say "evo_ape failed, see $3"
    echo "fail"
  fi
}

HAVE_QQ=0
if [ -x "$QQSLAM" ] && "$QQSLAM" eval --help >/dev/null 2>&1 && "$QQSLAM" run --help >/dev/null 2>&1; then
  HAVE_QQ=1
else
  say "qqslam binary missing or without run/eval ($QQSLAM): only Open3D runs, scored by evo"
fi

# `qqslam eval --gt GT --est EST`, kept whole in LOG; prints "ATE_cm scale"
# from its rigid "ATE RMSE [m]" and "Sim(3) scale" rows.
qq_eval() {  # gt est log
  if [ "$HAVE_QQ" != 1 ]; then echo "n/a n/a"; return; fi
  if "$QQSLAM" eval --gt "$1" --est "$2" > "$3" 2>&1; then
    awk '$1=="ATE" && $2=="RMSE" && $3=="[m]" {a=sprintf("%.2f", $4*100)}
         $1=="Sim(3)" && $2=="scale" {s=sprintf("%.4f", $3)}
         END {print (a==""?"see-log":a), (s==""?"see-log":s)}' "$3"
  else
    say "qqslam eval failed, see $3"
    echo "fail fail"
  fi
}

# ---------------------------------------------------------------- runs
for DATASET in "${DATASETS[@]}"; do
  name=$(basename "$DATASET")
  for rate in "${RATE_LIST[@]}"; do
    stride=$((30 / rate))
    dir="$OUT/$name/open3d-${rate}hz"
    mkdir -p "$dir"
    say "$name: Open3D dense SLAM at $rate Hz (stride $stride) -> $dir"
    "$PY" "$ROOT/bench/peer_open3d.py" "$DATASET" --out "$dir" --stride "$stride" \
      --quiet "${PEER_EXTRA[@]}" 2>&1 | tee "$dir.log" | grep -v 'Open3D WARNING' || true
    if [ ! -s "$dir/est.txt" ]; then
      say "Open3D wrote no trajectory, see $dir.log"
      exit 1
    fi
    frames=$(wc -l < "$dir/est.txt")
    fps=$("$PY" -c 'import json,sys; print("%.2f" % json.load(open(sys.argv[1]))["fps_slam"])' "$dir/stats.json")
    fails=$("$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["tracking_failures"])' "$dir/stats.json")
    [ "$fails" != 0 ] && say "Open3D: $fails frames with tracking trouble at $rate Hz (see $dir/stats.json)"
    gt="$dir/gt.txt"
    ate=$(evo_rmse_cm "$gt" "$dir/est.txt" "$dir/evo.txt")
    read -r qq scale <<< "$(qq_eval "$gt" "$dir/est.txt" "$dir/qqslam-eval.txt")"
    say "evo ATE RMSE: $ate cm, Sim(3) scale $scale"
    ROWS+=("$name|open3d|$rate|-|$frames|$ate|$qq|$scale|$fps|$fps")

    [ "$HAVE_QQ" = 1 ] || continue
    # qqslam: the same command at every rate (its trajectory uses timestamps
    # N/30 s for frame N, like peer_open3d.py, so it associates with gt.txt).
    for seed in "${SEED_LIST[@]}"; do
      qdir="$OUT/$name/qqslam-${rate}hz-seed$seed"
      say "$name: qqslam run at $rate Hz, seed $seed -> $qdir"
      t0=$(date +%s.%N)
      if "$QQSLAM" run "$DATASET" --out "$qdir" --force --quiet --no-map --no-mesh \
        --stride "$stride" --set "seed=$seed" "${QQ_EXTRA[@]}" > "$qdir.log" 2>&1; then
        t1=$(date +%s.%N)
        est="$qdir/trajectory.txt"
        frames=$(grep -cvE '^\s*(#|$)' "$est")
        fps=$(awk -v n="$frames" -v a="$t0" -v b="$t1" 'BEGIN{printf "%.2f", n/(b-a)}')
        # The SLAM loop alone (no start-up, depth evaluation or writing), from metrics.json.
        loop_fps=$("$PY" -c 'import json,sys; m=json.load(open(sys.argv[1])); print("%.2f" % m["fps"])' "$qdir/metrics.json" 2>/dev/null || echo "-")
        ate=$(evo_rmse_cm "$gt" "$est" "$qdir/evo.txt")
        read -r qq scale <<< "$(qq_eval "$gt" "$est" "$qdir/qqslam-eval.txt")"
        say "evo ATE RMSE: $ate cm, Sim(3) scale $scale, $fps frames/s ($loop_fps in the loop)"
        ROWS+=("$name|qqslam|$rate|$seed|$frames|$ate|$qq|$scale|$fps|$loop_fps")
      else
        say "qqslam run failed, see $qdir.log"
        ROWS+=("$name|qqslam|$rate|$seed|0|fail|fail|fail|-|-")
      fi
    done
  done
done

# ---------------------------------------------------------------- tables
echo
# getconf, not nproc: nproc reports OMP_NUM_THREADS, which is 1 here.
# The vector extensions too: machines of one model name differ (with and without AVX-512).
isa=$(awk '/^flags/{for (i = 2; i <= NF; i++) if ($i ~ /^(avx2|fma|avx512f)$/) printf "%s ", $i; exit}' /proc/cpuinfo)
echo "CPU: $(awk -F': ' '/model name/{print $2; exit}' /proc/cpuinfo), $(getconf _NPROCESSORS_ONLN) cores, ${isa:-no AVX2}"
printf '%-26s | %-7s | %5s | %4s | %6s | %8s | %9s | %8s | %8s | %8s\n' dataset method rate seed frames "evo cm" "qqslam cm" "Sim3 sc" "frames/s" "loop f/s"
printf -- '---------------------------+---------+-------+------+--------+----------+-----------+----------+----------+---------\n'
for r in "${ROWS[@]}"; do
  IFS='|' read -r d m rt sd fr a q sc f lf <<< "$r"
  printf '%-26s | %-7s | %3s Hz | %4s | %6s | %8s | %9s | %8s | %8s | %8s\n' "$d" "$m" "$rt" "$sd" "$fr" "$a" "$q" "$sc" "$f" "$lf"
done
echo
echo "Summary: mean +- sample standard deviation over the runs of each cell (Open3D: one run)"
printf '%s\n' "${ROWS[@]}" | awk -F'|' '
  $6 != "fail" {
    k = $1 "|" $3 "|" $2
    if (!(k in n)) order[++nk] = k
    n[k]++; a[k] += $6; a2[k] += $6 * $6; s[k] += $8; s2[k] += $8 * $8; f[k] += $9; lf[k] += $10
  }
  function sd(sum, sq, c) { return c > 1 ? sqrt((sq - sum * sum / c) / (c - 1) > 0 ? (sq - sum * sum / c) / (c - 1) : 0) : 0 }
  END {
    printf "%-26s | %6s | %-7s | %4s | %-16s | %-18s | %8s | %8s\n", "dataset", "rate", "method", "runs", "ATE evo cm", "Sim(3) scale", "frames/s", "loop f/s"
    for (i = 1; i <= nk; i++) {
      k = order[i]; split(k, p, "|"); c = n[k]
      printf "%-26s | %3s Hz | %-7s | %4d | %6.2f +- %-6.2f | %7.4f +- %-7.4f | %8.2f | %8.2f\n",
        p[1], p[2], p[3], c, a[k] / c, sd(a[k], a2[k], c), s[k] / c, sd(s[k], s2[k], c), f[k] / c, lf[k] / c
    }
  }'
echo "(frames/s: Open3D = tracking+integration+raycast on CPU, OMP_NUM_THREADS=$OMP_NUM_THREADS, image loading excluded (its loop f/s is the same figure); qqslam = wall time of 'qqslam run', 2 threads; its loop f/s = metrics.json's fps: the frame loop from the first frame's decoding to the last pose, without start-up, the depth evaluation and writing)"
