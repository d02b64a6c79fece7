#!/usr/bin/env bash
# Issue 6's benchmarks in one go, on an otherwise idle machine (2 threads each, one after the
# other); every script prints JSON lines, collected under docs/perf/ (5 min 40 s here).
#
#   bash bench/perf.sh            # full run
#   QUICK=1 bash bench/perf.sh    # smoke run (--quick everywhere), output in /tmp/perf-quick
#   THREADS=1 bash bench/perf.sh  # one thread per benchmark (default 2)
set -eu
cd "$(dirname "$0")/.."
Q=${QUICK:+--quick}
OUT=${QUICK:+/tmp/perf-quick}
OUT=${OUT:-docs/perf}
mkdir -p "$OUT"
run() {  # run NAME module args...
  local name=$1; shift
  echo "== $name: python3 -m $* $Q" >&2
  python3 -m "$@" $Q > "$OUT/$name.jsonl.tmp" && mv "$OUT/$name.jsonl.tmp" "$OUT/$name.jsonl"
}
T=${THREADS:-2}
run layers bench.bench_layers --threads $T
run head bench.bench_head --threads $T
run perception bench.bench_perception --threads $T
run e2e bench.bench_e2e --threads $T --bf16
echo "done: $OUT/{layers,head,perception,e2e}.jsonl" >&2
