#!/usr/bin/env bash
# Side by side: the pure-PyTorch CPU reference (shared/bench/torch_step_bench.py,
# same model, rays and samples) and `qqslam bench`, in one run, then the
# per-iteration ratios. Installs torch + numpy into target/torch-venv (PyPI).
#
#   bash bench/torch_compare.sh            # full run (PyTorch at 2 threads, ~10 min)
#   TORCH_MS="467 1209" bash bench/torch_compare.sh   # skip PyTorch, use given ms
#
# The shared machine's speed drifts over minutes (by up to ~30%, with no foreign
# load or steal time to see), so with PyTorch qqslam is timed both before and
# after it and the ratio is printed against each: their gap is the drift.
set -euo pipefail
cd "$(dirname "$0")/.."
ref=${TORCH_BENCH:-../shared/bench/torch_step_bench.py}
cargo build --release -p qqslam >/dev/null
if [ -n "${TORCH_MS:-}" ]; then
  read -r track map <<<"$TORCH_MS"
  echo "PyTorch figures given: tracking $track ms, mapping $map ms per iteration"
else
  venv=target/torch-venv
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  "$venv/bin/pip" install -q torch numpy
  log=target/torch_step_bench.log
  ./target/release/qqslam bench --quiet --threads 2 --json target/torch_compare_before.json --force >/dev/null
  OMP_NUM_THREADS=2 "$venv/bin/python" "$ref" --threads 2 | tee "$log"
  # Rows of the summary table: "track   2 ..." and "map     2 ..." (ms/iter is column 5).
  track=$(awk '$1=="track" && $2==2 {print $5}' "$log" | tail -1)
  map=$(awk '$1=="map" && $2==2 {print $5}' "$log" | tail -1)
fi
./target/release/qqslam bench --threads 1 2 --torch-tracking-ms "$track" --torch-mapping-ms "$map" \
  --json target/torch_compare_after.json --force
if [ -z "${TORCH_MS:-}" ]; then
  python3 - "$track" "$map" target/torch_compare_before.json target/torch_compare_after.json <<'PY'
import json, sys
track, mapping = float(sys.argv[1]), float(sys.argv[2])
for when, path in (("before", sys.argv[3]), ("after", sys.argv[4])):
    row = next(r for r in json.load(open(path)) if r["threads"] == 2)
    print("qqslam on 2 threads %s PyTorch: %.1f / %.1f ms, ratio %.1fx / %.1fx" % (
        when, row["tracking_ms"], row["mapping_ms"],
        track / row["tracking_ms"], mapping / row["mapping_ms"]))
PY
fi
