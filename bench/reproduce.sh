#!/usr/bin/env bash
# Reproduce RESULTS.md on 2 CPU cores: two queues of (train -> evaluate) jobs run side by side,
# one thread each.  Every step is resumable: a finished run is not retrained (train.py resumes
# from its checkpoint and does 0 steps), an existing result file is not recomputed.
#
#   bash bench/reproduce.sh            # everything (several hours on 2 cores)
#   QUEUE=a bash bench/reproduce.sh    # only queue a (or b)
#
# Task: "place" (one block, one pad), relative control, 100 demos, 2000 steps, lr 6e-4, C_8, and
# train.py's defaults: random gripper start (radius 0.10), 2 noise samples per observation,
# auxiliary focus loss on the keypoints.
set -u
cd "$(dirname "$0")/.."
R=docs/results
mkdir -p "$R" runs
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
COMMON="--tasks place --steps 2000 --lr 6e-4 --eval-episodes 0"

stamp() { echo "$(date -u +%FT%TZ) $*" >> runs/reproduce-times.log; }
train() {  # train OUT [flags...]
  local out=$1; shift
  [ -f "$out/model.safetensors" ] && return 0
  local t0=$SECONDS
  python3 train.py $COMMON --out "$out" "$@" > "$out.log" 2>&1 || { echo "FAILED: train $out (see $out.log)"; return 1; }
  stamp "train $out $((SECONDS - t0)) s"
}
result() {  # result FILE eval-args...
  local f=$1; shift
  [ -s "$f" ] && return 0
  local t0=$SECONDS
  if python3 eval.py "$@" --json > "$f.tmp" 2> "$f.err"; then mv "$f.tmp" "$f"; rm -f "$f.err"; stamp "eval $f $((SECONDS - t0)) s"
  else echo "FAILED: eval $f (see $f.err)"; fi
}
success() { train "$@" && result "$R/success-$(basename "$1").json" success --run "$1" --episodes 50 --workers 1; }
narrow() {
  train "$@" --narrow && {
    result "$R/rotation-$(basename "$1").json" rotation --run "$1" --episodes 10 --workers 1
    result "$R/orientation-$(basename "$1").json" orientation-shift --run "$1" --episodes 10 --workers 1; }
}

# the demos are shared by both queues: create them before forking
python3 -c "
import sim
from sim.collect import collect, narrow_kwargs
from train import NARROW_SECTOR, NARROW_YAW
import pathlib
for d, kw in (('data/place-relative', {'start_radius': 0.1}),
              ('data/place-relative-narrow', dict(narrow_kwargs(NARROW_SECTOR, NARROW_YAW), start_radius=0.1))):
    if not (pathlib.Path(d) / 'index.json').exists():
        print(collect('place', 100, d, env_kwargs=kw, progress=False))
"

# The frozen backbone used for every run below, pretrained as a clean clone's `python3 train.py` does
# (train.py's ensure_backbone): the place demos plus 3000 single-frame scenes with the gripper
# anywhere (sim.collect.scene_frames, seeds 500000+), heatmap grounding loss, 1000 steps, seed 0.
[ -f checkpoints/backbone-scenes.safetensors ] || python3 -m models.pretrain --data data/place-relative \
  --steps 1000 --seed 0 --out checkpoints/backbone-scenes.safetensors

# Queues in priority order: seed 0 of every variant and the rotation-generalisation runs first.
queue_a() {
  success runs/place-baseline-s0 --variant baseline --seed 0
  narrow runs/narrow-baseline --variant baseline
  success runs/place-equiactor-s0 --variant equiactor --seed 0
  narrow runs/narrow-equiactor --variant equiactor
  success runs/place-baseline-s1 --variant baseline --seed 1
  success runs/place-equiactor-s1 --variant equiactor --seed 1
  success runs/place-baseline-f0.1 --variant baseline --data-fraction 0.1
  success runs/place-baseline-f0.4 --variant baseline --data-fraction 0.4
}
queue_b() {
  success runs/place-equivla-s0 --variant equivla --seed 0
  narrow runs/narrow-equivla --variant equivla
  success runs/place-equivla-s1 --variant equivla --seed 1
  success runs/place-equivla-f0.1 --variant equivla --data-fraction 0.1
  success runs/place-equivla-f0.4 --variant equivla --data-fraction 0.4
  success runs/place-equivla-c4 --variant equivla --group-order 4
  success runs/place-equivla-c16 --variant equivla --group-order 16
}
case "${QUEUE:-both}" in
  a) queue_a ;;
  b) queue_b ;;
  *) queue_a & queue_b & wait ;;
esac
# cheap analyses over whatever finished
result "$R/equivariance-place.json" equivariance --run runs/place-baseline-s0 --run runs/place-equiactor-s0 \
  --run runs/place-equivla-s0 --observations 32 --plot "$R/equivariance_polar_place.png"
echo "done: results in $R"
