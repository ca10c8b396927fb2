#!/usr/bin/env bash
# Side by side: the pure-PyTorch CPU reference (shared/bench/torch_step_bench.py,
# same model, rays and samples) and `qqslam bench`, in one run, then the
# per-iteration ratios. Installs torch + numpy into target/torch-venv (PyPI).
#
#   bash bench/torch_compare.sh            # full run: 3 rounds, ~15 min on 2 cores
#   ROUNDS=1 bash bench/torch_compare.sh   # one PyTorch run (~5 min)
#   TORCH_MS="467 1209" bash bench/torch_compare.sh   # skip PyTorch, use given ms
#
# The shared machine's speed drifts over minutes (by up to ~60%, with no foreign
# load or steal time to see), so PyTorch runs ROUNDS times and qqslam is timed
# before the first run and after each one: every PyTorch run is compared with
# the mean of the two qqslam timings around it, and the median of the rounds'
# ratios is the result. The spread of the rounds is the drift.
set -euo pipefail
cd "$(dirname "$0")/.."
ref=${TORCH_BENCH:-../shared/bench/torch_step_bench.py}
rounds=${ROUNDS:-3}
case "$rounds" in
  '' | *[!0-9]* | 0) echo "ROUNDS: '$rounds' is not a whole number of at least 1" >&2; exit 2 ;;
esac
cargo build --release -p qqslam >/dev/null
qq() { ./target/release/qqslam bench --quiet --threads 2 --json "$1" --force >/dev/null; }
if [ -n "${TORCH_MS:-}" ]; then
  read -r track map <<<"$TORCH_MS"
  echo "PyTorch figures given: tracking $track ms, mapping $map ms per iteration"
  ./target/release/qqslam bench --threads 1 2 --torch-tracking-ms "$track" --torch-mapping-ms "$map"
  exit 0
fi
venv=target/torch-venv
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install -q torch numpy
qq target/torch_compare_qq0.json
for k in $(seq 1 "$rounds"); do
  echo "--- round $k of $rounds: PyTorch, then qqslam"
  OMP_NUM_THREADS=2 "$venv/bin/python" "$ref" --threads 2 | tee "target/torch_step_bench_$k.log"
  qq "target/torch_compare_qq$k.json"
done
python3 - "$rounds" <<'PY'
import json, statistics, sys
rounds = int(sys.argv[1])
def qq(k):
    row = next(r for r in json.load(open("target/torch_compare_qq%d.json" % k)) if r["threads"] == 2)
    return row["tracking_ms"], row["mapping_ms"]
def torch(k):
    # Rows of the summary table: "track   2 ..." and "map     2 ..." (ms/iter is column 5).
    got = {}
    for line in open("target/torch_step_bench_%d.log" % k):
        f = line.split()
        if len(f) > 4 and f[0] in ("track", "map") and f[1] == "2":
            got[f[0]] = float(f[4])
    return got["track"], got["map"]
ratios = []
for k in range(1, rounds + 1):
    (tb, mb), (ta, ma), (tt, mt) = qq(k - 1), qq(k), torch(k)
    tq, mq = (tb + ta) / 2, (mb + ma) / 2
    ratios.append((tt / tq, mt / mq))
    print("round %d: PyTorch %.1f / %.1f ms; qqslam (2 threads) %.1f / %.1f before, %.1f / %.1f after"
          " (mean %.1f / %.1f): ratio %.1fx / %.1fx" % (k, tt, mt, tb, mb, ta, ma, tq, mq, *ratios[-1]))
track = statistics.median(r[0] for r in ratios)
mapping = statistics.median(r[1] for r in ratios)
print("PyTorch / qqslam per iteration on 2 threads, median of %d rounds: tracking %.1fx (%.1f-%.1f),"
      " mapping %.1fx (%.1f-%.1f)" % (rounds, track, min(r[0] for r in ratios), max(r[0] for r in ratios),
                                       mapping, min(r[1] for r in ratios), max(r[1] for r in ratios)))
PY
