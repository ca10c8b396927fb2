#!/usr/bin/env bash
# Instructions per frame of the `mcu` configuration on the scalar-class build:
# the C library built for baseline x86-64 (no AVX/FMA flags: `wide` then uses
# SSE2, 4 lanes), tests/c/mcu_static.c on a 160x120 synthetic room, counted by
# valgrind's callgrind (exact and repeatable on a shared machine). Two runs, of
# N1 and N2 frames; their difference over N2 - N1 frames is the steady-state
# cost per frame (tracking, a bundle adjustment every 3rd frame, fusion); the
# tracking share comes from callgrind_annotate. A third run of N1 frames with
# --dump-instr=yes gives the op mix (bench/callgrind_opmix.py). Prints the
# frames/s these counts imply at 480 MHz with an IPC of 1: an estimate.
#
#   bash bench/mcu_callgrind.sh
#
# Environment: N1 (default 4), N2 (default 16), PEER_VENV (a venv with
# open3d and numpy for reading the PNGs; default target/peer-venv, made by
# bench/peer_compare.sh), MHZ (default 480).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
N1="${N1:-4}"
N2="${N2:-16}"
MHZ="${MHZ:-480}"
VENV="${PEER_VENV:-$ROOT/target/peer-venv}"
OUT="$ROOT/target/mcu-callgrind"
say() { printf '[mcu-callgrind] %s\n' "$*" >&2; }

command -v valgrind >/dev/null || { say "valgrind is not installed"; exit 2; }
[ -x "$VENV/bin/python" ] || { say "no venv at $VENV: run bench/peer_compare.sh once, or set PEER_VENV"; exit 2; }
mkdir -p "$OUT"

say "building qqslam and the baseline-x86-64 C library"
cargo build --release -q -p qqslam
RUSTFLAGS="-C target-cpu=x86-64" cargo build --release -q \
  --manifest-path capi/Cargo.toml --target-dir target/capi-baseline
LIB=target/capi-baseline/release/libqqslam_capi.a
EXE="$OUT/mcu_static"
cc -std=c99 -O2 -g -Icapi/include tests/c/mcu_static.c "$LIB" -lm -o "$EXE"

say "rendering the room and writing raw frames"
target/release/qqslam synth --out "$OUT/room" --layout tum --frames "$N2" \
  --width 160 --height 120 --noise --no-gt --force -q
"$VENV/bin/python" bench/raw_frames.py "$OUT/room" "$OUT/raw" "$N2"

say "callgrind: $N1 and $N2 frames, and $N1 frames with --dump-instr=yes"
for n in "$N1" "$N2"; do
  valgrind --tool=callgrind -q --callgrind-out-file="$OUT/callgrind.$n.out" \
    "$EXE" "$OUT/raw" "$n" 1.0 > "$OUT/run.$n.txt" &
done
valgrind --tool=callgrind -q --dump-instr=yes --callgrind-out-file="$OUT/callgrind-instr.$N1.out" \
  "$EXE" "$OUT/raw" "$N1" 1.0 > "$OUT/run-instr.$N1.txt"
wait

total() { callgrind_annotate "$1" | awk '/PROGRAM TOTALS/ { gsub(",", "", $1); print $1 }'; }
tracking() {
  callgrind_annotate --inclusive=yes "$1" |
    awk '/slam\/frontend.rs:qqslam_core::slam::frontend::TrackingFrontEnd::track \[/ && !n++ { gsub(",", "", $1); print $1 }'
}
I1=$(total "$OUT/callgrind.$N1.out")
I2=$(total "$OUT/callgrind.$N2.out")
T1=$(tracking "$OUT/callgrind.$N1.out")
T2=$(tracking "$OUT/callgrind.$N2.out")
cat "$OUT/run.$N2.txt"
python3 - "$I1" "$I2" "$T1" "$T2" "$N1" "$N2" "$MHZ" <<'PY'
import sys
i1, i2, t1, t2, n1, n2, mhz = (int(x) for x in sys.argv[1:])
frames = n2 - n1
per = (i2 - i1) / frames
trk = (t2 - t1) / frames
print(f"instructions: {i1:,d} for {n1} frames, {i2:,d} for {n2} frames")
print(f"per frame (frames {n1}..{n2 - 1}): {per / 1e6:,.0f} M, of which tracking {trk / 1e6:,.0f} M "
      f"and mapping, fusion and the rest {(per - trk) / 1e6:,.0f} M")
print(f"at {mhz} MHz and 1 instruction per cycle (an estimate): {mhz * 1e6 / per:.2f} frames/s with "
      f"mapping, {mhz * 1e6 / trk:.2f} frames/s tracking only")
PY
python3 bench/callgrind_opmix.py "$OUT/callgrind-instr.$N1.out" "$EXE"
say "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //')"
