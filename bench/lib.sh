# Shared helpers of bench/reproduce*.sh (sourced, not run).  Every step is resumable: a finished
# run is not retrained, an existing result file is not recomputed.
#   train OUT [train.py flags...]    -> OUT/ (log in OUT.log), skipped if OUT/model.safetensors exists
#   result FILE eval.py-args...      -> FILE (JSON), written via FILE.tmp + rename, skipped if present
# Both append their wall time to runs/reproduce-times.log.  COMMON holds the flags every train shares.
R=${R:-docs/results}
mkdir -p "$R" runs
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

stamp() { echo "$(date -u +%FT%TZ) $*" >> runs/reproduce-times.log; }
train() {
  local out=$1; shift
  [ -f "$out/model.safetensors" ] && return 0
  local t0=$SECONDS
  python3 train.py $COMMON --out "$out" "$@" > "$out.log" 2>&1 || { echo "FAILED: train $out (see $out.log)"; return 1; }
  stamp "train $out $((SECONDS - t0)) s"
}
result() {
  local f=$1; shift
  [ -s "$f" ] && return 0
  local t0=$SECONDS
  if python3 eval.py "$@" --json > "$f.tmp" 2> "$f.err"; then mv "$f.tmp" "$f"; rm -f "$f.err"; stamp "eval $f $((SECONDS - t0)) s"
  else echo "FAILED: eval $f (see $f.err)"; fi
}
success() { train "$@" && result "$R/success-$(basename "$1").json" success --run "$1" --episodes 50 --workers 1; }
