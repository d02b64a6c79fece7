#!/usr/bin/env bash
# Reproduce RESULTS.md on 2 CPU cores: two queues of (train -> evaluate) jobs run side by side,
# one thread each.  Every step is resumable: a finished run is not retrained (train.py resumes
# from its checkpoint and does 0 steps), an existing result file is not recomputed.
#
#   bash bench/reproduce.sh            # everything (several hours on 2 cores)
#   QUEUE=a bash bench/reproduce.sh    # only queue a (or b)
#   QUEUE=abs bash bench/reproduce.sh  # only the absolute-control block of Table 1 (two queues;
#                                      # abs-a / abs-b: one of them)
#
# Task: "place" (one block, one pad), relative control, 100 demos, 2000 steps, lr 6e-4, C_8, and
# train.py's defaults: random gripper start (radius 0.10), 2 noise samples per observation,
# auxiliary focus loss on the keypoints.
set -u
cd "$(dirname "$0")/.."
COMMON="--tasks place --steps 2000 --lr 6e-4 --eval-episodes 0"
source bench/lib.sh   # train / result / success, resumable, timed into runs/reproduce-times.log
narrow() {  # done (not retrained) once both of its result files exist
  [ -s "$R/rotation-$(basename "$1").json" ] && [ -s "$R/orientation-$(basename "$1").json" ] && return 0
  train "$@" --narrow && {
    result "$R/rotation-$(basename "$1").json" rotation --run "$1" --episodes 10 --workers 1
    result "$R/orientation-$(basename "$1").json" orientation-shift --run "$1" --episodes 10 --workers 1; }
}

# Table 1d, the language ablation: the seed-1 run evaluated with every instruction replaced by ""
noinstr() { result "$R/success-$(basename "$1")-noinstr.json" success --run "$1" --episodes 50 --workers 1 --instruction ""; }

# the demos are shared by both queues: create them before forking
t0=$SECONDS
python3 -c "
import sim
from sim.collect import collect
from sim.env import scene_kwargs
import pathlib
for d, kw, c in (('data/place-relative', {'start_radius': 0.1}, 'relative'),
                 ('data/place-relative-narrow', scene_kwargs(True, 0.1), 'relative'),
                 ('data/place-absolute', {'start_radius': 0.1}, 'absolute')):
    if not (pathlib.Path(d) / 'index.json').exists():
        print(collect('place', 100, d, control=c, env_kwargs=kw, progress=False))
"
stamp "collect $((SECONDS - t0)) s"

# The frozen backbone used for every run below, pretrained as a clean clone's `python3 train.py` does
# (train.py's ensure_backbone): the place demos plus 3000 single-frame scenes with the gripper
# anywhere (sim.collect.scene_frames, seeds 500000+), heatmap grounding loss, 1000 steps, seed 0.
t0=$SECONDS
[ -f checkpoints/backbone-scenes.safetensors ] || { python3 -m models.pretrain --data data/place-relative \
  --steps 1000 --seed 0 --out checkpoints/backbone-scenes.safetensors && stamp "backbone $((SECONDS - t0)) s"; }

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
  noinstr runs/place-baseline-s1
  noinstr runs/place-equiactor-s1
  # diagnostic for table 1d: the same run on the demonstrations' own scenes (seeds 0-49)
  result "$R/success-place-equiactor-s1-demoscenes.json" success --run runs/place-equiactor-s1 --episodes 50 --workers 1 --seed-base 0
}
queue_b() {
  success runs/place-equivla-s0 --variant equivla --seed 0
  narrow runs/narrow-equivla --variant equivla
  success runs/place-equivla-s1 --variant equivla --seed 1
  success runs/place-equivla-f0.1 --variant equivla --data-fraction 0.1
  success runs/place-equivla-f0.4 --variant equivla --data-fraction 0.4
  success runs/place-equivla-c4 --variant equivla --group-order 4
  success runs/place-equivla-c16 --variant equivla --group-order 16
  # table 5's C_8 reference on the backbone C_16 used (a fresh machine pretrains other weights)
  success runs/place-equivla-s0-rerun --variant equivla --seed 0
  noinstr runs/place-equivla-s1
}
# Table 1's second block: absolute control (seed 0; the demos are the same scenes, recorded as
# absolute poses).  Run last, in two queues of about equal cost.
abs_a() { success runs/place-abs-equivla-s0 --variant equivla --seed 0 --control absolute; }
abs_b() {
  success runs/place-abs-baseline-s0 --variant baseline --seed 0 --control absolute
  success runs/place-abs-equiactor-s0 --variant equiactor --seed 0 --control absolute
}
case "${QUEUE:-both}" in
  a) queue_a ;;
  b) queue_b ;;
  abs) abs_a & abs_b & wait ;;
  abs-a) abs_a ;;
  abs-b) abs_b ;;
  *) { queue_a; abs_a; } & { queue_b; abs_b; } & wait ;;
esac
# cheap analyses over whatever finished
result "$R/equivariance-place.json" equivariance --run runs/place-baseline-s0 --run runs/place-equiactor-s0 \
  --run runs/place-equivla-s0 --observations 32 --plot "$R/equivariance_polar_place.png"
echo "done: results in $R"
