# Helpers of experiments/reproduce.sh (sourced, not run).  Every step is resumable: a finished
# run is not retrained, an existing result file is not recomputed.
#   train OUT [train.py flags...]    -> OUT/ (log in OUT.log), skipped if OUT/policy/manifest.json exists
#   result FILE eval.py-args...      -> FILE (JSON), written via FILE.tmp + rename, skipped if present
# Both append their wall time to runs/reproduce-times.log; train archives the run's metrics.jsonl
# in $R/metrics/.  COMMON holds the flags every train shares.
R=${R:-docs/results}
mkdir -p "$R" runs
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

stamp() { echo "$(date -u +%FT%TZ) $*" >> runs/reproduce-times.log; }
train() {
  local out=$1; shift
  [ -f "$out/policy/manifest.json" ] && return 0
  local t0=$SECONDS
  python3 train.py $COMMON --out "$out" "$@" > "$out.log" 2>&1 || { echo "FAILED: train $out (see $out.log)"; return 1; }
  stamp "train $out $((SECONDS - t0)) s"
  archive "$out"
}
# a finished run's metrics.jsonl (about 12 KB), kept with the results: runs/ is not committed, and
# experiments/results_tables.py reads the training times and end-of-training losses from these copies
archive() { mkdir -p "$R/metrics" && cp "$1/metrics.jsonl" "$R/metrics/$(basename "$1").jsonl"; }
result() {
  local f=$1; shift
  [ -s "$f" ] && return 0
  local t0=$SECONDS
  if python3 eval.py "$@" --json > "$f.tmp" 2> "$f.err"; then mv "$f.tmp" "$f"; rm -f "$f.err"; stamp "eval $f $((SECONDS - t0)) s"
  else echo "FAILED: eval $f (see $f.err)"; fi
}
# a run whose result file exists is done: not retrained (a fresh clone has the results but no runs/)
success() {
  local f="$R/success-$(basename "$1").json"
  [ -s "$f" ] && return 0
  train "$@" && result "$f" success --run "$1" --episodes 50 --workers 1
}
