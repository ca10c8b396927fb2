#!/usr/bin/env bash
# Soak run: a long synthetic sequence through `qqslam run`, its resident memory
# sampled once a second and its time per frame from frames.json, both reported
# in bins over the run by bench/soak_report.py, which also fails on any
# non-finite number in the outputs. Only Python's standard library is needed.
#
#   bash bench/soak.sh                 # 3000 frames, 160x120, Kinect-like noise
#   N=600 W=320 H=240 bash bench/soak.sh
set -euo pipefail
cd "$(dirname "$0")/.."
N=${N:-3000}
W=${W:-160}
H=${H:-120}
OUT=${OUT:-target/soak}
cargo build --release -p qqslam
B=target/release/qqslam
mkdir -p "$OUT"
$B synth -q --force --out "$OUT/seq" --frames "$N" --width "$W" --height "$H" --noise --holes 0.02 --seed 7
$B run "$OUT/seq" --out "$OUT/run" --force -q &
pid=$!
start=$(date +%s.%N)
: > "$OUT/rss.txt"
while kill -0 "$pid" 2>/dev/null; do
    rss=$(awk '/^VmRSS/ {print $2}' "/proc/$pid/status" 2>/dev/null || true)
    if [ -n "$rss" ]; then
        awk -v now="$(date +%s.%N)" -v t0="$start" -v kb="$rss" 'BEGIN { printf "%.1f %s\n", now - t0, kb }' >> "$OUT/rss.txt"
    fi
    sleep 1
done
wait "$pid"
grep -m1 'model name' /proc/cpuinfo || true
python3 bench/soak_report.py "$OUT"
