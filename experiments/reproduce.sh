#!/usr/bin/env bash
# Reproduce RESULTS.md on 2 CPU cores: queues of (train -> evaluate) jobs run two side by side,
# one thread each.  Every step is resumable: a finished run is not retrained (train.py resumes
# from its checkpoint and does 0 steps), an existing result file is not recomputed, so the
# results committed in docs/results/ make a fresh clone skip everything they cover.
#
#   bash experiments/reproduce.sh              # everything (many hours on 2 cores)
#   QUEUE=a bash experiments/reproduce.sh      # only `place` queue a (or b): tables 1, 1d, 2, 4, 5, 6
#   QUEUE=abs bash experiments/reproduce.sh    # only table 1c, absolute control (two queues; abs-a / abs-b: one)
#   QUEUE=tasks bash experiments/reproduce.sh  # only table 1b, the four-task policies (two queues;
#                                              # tasks-a / tasks-b: one) and their focus diagnostic
#   QUEUE=align bash experiments/reproduce.sh  # only table 1f: single-task `align` runs and their failure modes
#   QUEUE=tasks-new bash experiments/reproduce.sh  # only table 1b's current-design rows (two queues)
#   QUEUE=tasks-anchor bash experiments/reproduce.sh  # only table 1b's --yaw-hint-anchor rows (two queues)
#   QUEUE=tasks-near bash experiments/reproduce.sh    # only table 1b's --axis-near rows (two queues)
#   QUEUE=tasks-slow bash experiments/reproduce.sh    # only table 1b's slow-turning-expert rows (two queues)
#   QUEUE=tasks-objects bash experiments/reproduce.sh # only table 1b's --axis-objects rows (two queues)
#   QUEUE=tasks-teacher bash experiments/reproduce.sh # only table 1b's --axis-teacher rows and their true-axes bound
#   QUEUE=tasks-teacher-anchor bash experiments/reproduce.sh # the same + --axis-objects --yaw-hint-anchor
#   QUEUE=tasks-teacher-anchor-near bash experiments/reproduce.sh # that + --axis-near 20
#   QUEUE=tasks-axis-backbone-others bash experiments/reproduce.sh # the baseline and EquiActor on the axis backbone
#   QUEUE=tasks-axis-backbone-n4 bash experiments/reproduce.sh # those runs re-planning every 4 steps (SCENES=both: + evaluation scenes)
#   QUEUE=tasks-axis-backbone-ema bash experiments/reproduce.sh # that recipe + --ema 0.999
#   QUEUE=tasks-axis-backbone-fraction bash experiments/reproduce.sh # the three variants on FRACTION (0.25) of the demos
#   QUEUE=main-polar bash experiments/reproduce.sh # the main job on the polar patch layout (MAIN_BASELINE=1: + the baseline)
#   QUEUE=main-polar2 bash experiments/reproduce.sh # the same on the polar2 layout (n/2 rings x 2n sectors)
#   QUEUE=main-pick-place bash experiments/reproduce.sh # table 1g: the main job's configuration on pick_place
#   QUEUE=main-focus bash experiments/reproduce.sh # table 7's focus-head errors on held-out frames
#   QUEUE=main-square bash experiments/reproduce.sh # the main job (square grid) again, as table 7's same-code reference
#   QUEUE=main-baseline bash experiments/reproduce.sh # the main job with --variant baseline, and its epsilon_eq (SEEDS=...)
#   QUEUE=narrow-new bash experiments/reproduce.sh # only table 2b: the main job's configuration trained narrow
#   python3 -m experiments.results_tables      # then: the tables, printed from docs/results/
#
# `place` runs (tables 1-6): one block, one pad, relative control, 100 demos, 2000 steps, lr 6e-4,
# C_8, and train.py's defaults: random gripper start (radius 0.10), 2 noise samples per
# observation, auxiliary focus loss on the keypoints.  Four-task runs (table 1b): 100 demos per
# task, 3000 steps, a backbone pretrained on the four tasks.  Every evaluation: 50 episodes per
# task (10 per angle for the sweeps) on evaluation scenes (seeds 1e6+), noise seed 0.
set -u
cd "$(dirname "$0")/.."
# the tables before 1e used the configuration of their time: relative control, the paper's
# perception, no recovery demonstrations (train.py's defaults since table 1e are the main job's)
PAPER_ERA="--control relative --grounding none --recovery-episodes 0"
COMMON="--tasks place --steps 2000 --lr 6e-4 --eval-episodes 0 $PAPER_ERA"
source experiments/lib.sh   # train / result / success, resumable, timed into runs/reproduce-times.log

narrow() {  # done (not retrained) once both of its result files exist
  [ -s "$R/rotation-$(basename "$1").json" ] && [ -s "$R/orientation-$(basename "$1").json" ] && return 0
  train "$@" --narrow && {
    result "$R/rotation-$(basename "$1").json" rotation --run "$1" --episodes 10 --workers 1
    result "$R/orientation-$(basename "$1").json" orientation-shift --run "$1" --episodes 10 --workers 1; }
}
# Table 1d, the language ablation: the seed-1 run evaluated with every instruction replaced by ""
noinstr() { result "$R/success-$(basename "$1")-noinstr.json" success --run "$1" --episodes 50 --workers 1 --instruction ""; }

# ---------------------------------------------------------------- `place` (tables 1, 1c, 1d, 2-6)
place_setup() {
  # the demos are shared by both queues: create them before forking
  local t0=$SECONDS
  python3 -c "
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
  # The frozen backbone of every `place` run, pretrained as a clean clone's `python3 train.py` does
  # (train.py's ensure_backbone): the place demos plus 3000 single-frame scenes with the gripper
  # anywhere (sim.collect.scene_frames, seeds 500000+), heatmap grounding loss, 1000 steps, seed 0.
  t0=$SECONDS
  [ -f checkpoints/backbone-scenes.safetensors ] || { python3 -m experiments.pretrain_backbone --data data/place-relative \
    --steps 1000 --seed 0 --out checkpoints/backbone-scenes.safetensors && stamp "backbone $((SECONDS - t0)) s"; }
}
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
# Table 1c: absolute control (seed 0; the demos are the same scenes, recorded as absolute poses),
# in two queues of about equal cost.
abs_a() { success runs/place-abs-equivla-s0 --variant equivla --seed 0 --control absolute; }
abs_b() {
  success runs/place-abs-baseline-s0 --variant baseline --seed 0 --control absolute
  success runs/place-abs-equiactor-s0 --variant equiactor --seed 0 --control absolute
}
place_analyses() {  # cheap, over whatever finished
  result "$R/equivariance-place.json" equivariance --run runs/place-baseline-s0 --run runs/place-equiactor-s0 \
    --run runs/place-equivla-s0 --observations 32 --plot "$R/equivariance_polar_place.png"
}

# ---------------------------------------------------------------- four tasks (table 1b)
BB="--lr 6e-4 --eval-episodes 0 --backbone checkpoints/backbone-all.safetensors $PAPER_ERA"
tasks_setup() {
  # demos (train seeds 0-99) and held-out grounding sets (seeds 900000+), before forking
  local t0=$SECONDS
  python3 -c "
from sim.collect import collect
import pathlib
for t in ('place', 'pick_place', 'stack', 'align'):
    for d, n, s in ((f'data/{t}-relative', 100, 0), (f'data/{t}-heldout', 50, 900000)):
        if not (pathlib.Path(d) / 'index.json').exists():
            print(collect(t, n, d, env_kwargs={'start_radius': 0.1}, progress=False, seed_start=s))
"
  stamp "collect (four tasks) $((SECONDS - t0)) s"
  # the four-task backbone: the four tasks' demos plus 3000 gripper-anywhere scenes per task,
  # 2000 steps; its log has the held-out grounding error at step 0 (pooled over the tasks)
  t0=$SECONDS
  [ -f checkpoints/backbone-all.safetensors ] || { python3 -m experiments.pretrain_backbone \
    --data data/{place,pick_place,stack,align}-relative --eval-data data/{place,pick_place,stack,align}-heldout \
    --steps 2000 --seed 0 --threads 1 --out checkpoints/backbone-all.safetensors > runs/backbone-all.log 2>&1 \
    && stamp "backbone-all $((SECONDS - t0)) s"; }
}
# one four-task policy per variant and seed (COMMON is the `place` runs' and does not apply)
all() { COMMON="" success runs/all-$1-s$2 --variant $1 --seed $2 --tasks all --steps 3000 $BB; }
# two queues of about equal cost (an EquiVLA step costs about 1.5-2 of the others')
tasks_a() { all equivla 0; all equivla 1; }
tasks_b() { all baseline 0; all equiactor 0; all baseline 1; all equiactor 1; }
# table 1b, the current design: absolute control, grounded perception with the long-axis readout
# and its yaw hints, 50 recovery demonstrations per task (train.py's defaults otherwise), a
# four-task backbone pretrained by train.py on the absolute demos (2000 steps) the first time
NEW_RECIPE="--tasks all --steps 3000 --axis-aux --axis-hint --backbone checkpoints/backbone-all-absolute.safetensors \
  --pretrain-steps 2000 --eval-episodes 0"
tasks_new() {  # tasks_new SEED...: the new EquiVLA
  local s
  for s in "$@"; do COMMON="" success runs/all-grounded-axis-hint-s$s --seed $s $NEW_RECIPE; done
}
tasks_new_others() {  # tasks_new_others SEED...: the baseline and EquiActor with the same recipe
  local s v
  for s in "$@"; do
    for v in baseline equiactor; do COMMON="" success runs/all-$v-axis-hint-s$s --variant $v --seed $s $NEW_RECIPE; done
  done
}
axis_first_frames() {  # axis_first_frames RUN...: the axis readout on the first frame of 40 align validation scenes
  local r
  for r in "$@"; do
    # only a finished run (a stopped one's latest checkpoint would be measured instead)
    [ -s "$R/grasp-yaw-first-$r.json" ] || { [ -f runs/$r/policy/manifest.json ] && python3 -m experiments.diagnostics.grasp_yaw \
      --run runs/$r --first-frames 40 --seed-base 900000 > "$R/grasp-yaw-first-$r.json.tmp" \
      && mv "$R/grasp-yaw-first-$r.json.tmp" "$R/grasp-yaw-first-$r.json"; }
  done
}
new_runs() {  # new_runs NAME "FLAGS" SCENES SEED...: runs/all-grounded-axis-hint-NAME-sS, the current recipe + FLAGS, on the validation scenes (SCENES=both: also the evaluation scenes)
  local name=$1 flags=$2 scenes=$3 s r; shift 3
  for s in "$@"; do
    r=runs/all-grounded-axis-hint-$name-s$s
    COMMON="" train $r --seed $s $NEW_RECIPE $flags || return 1
    result "$R/success-all-grounded-axis-hint-$name-s$s-validation.json" success --run $r --episodes 50 --workers 1 \
      --seed-base 900000
    if [ "$scenes" = both ]; then result "$R/success-all-grounded-axis-hint-$name-s$s.json" success --run $r \
      --episodes 50 --workers 1; fi
  done
}
tasks_new_yaw() { new_runs yrel "--yaw-relative" both "$@"; }          # the yaw as a turn from the gripper's
tasks_new_anchor() { new_runs anchor "--yaw-hint-anchor" both "$@"; }   # the yaw as a turn from the axis hint's
# the axis loss down-weighted where the gripper's yaw lies on the axis; the same on demonstrations
# whose experts turn at most 0.1 rad per step
tasks_new_axis_near() { new_runs near "--axis-near 20" validation "$@"; }
tasks_new_slow() { new_runs near-slow "--axis-near 20 --data-dir data/yaw0.1 --expert-yaw-rate 0.1" validation "$@"; }
# one axis pool per named object and one shared axis map
tasks_new_objects() { new_runs objects "--axis-objects" validation "$@"; }
teacher_runs() {  # teacher_runs NAME "FLAGS" SEED...: new_runs, then the validation scenes with the true axes (eval.py --axis-oracle, an upper bound) and the align failure modes with and without them
  local name=$1 flags=$2 s r o f; shift 2
  for s in "$@"; do
    r=runs/all-grounded-axis-hint-$name-s$s
    new_runs "$name" "$flags" validation $s || return 1
    result "$R/success-all-grounded-axis-hint-$name-s$s-validation-oracle.json" success --run $r --episodes 50 \
      --workers 1 --seed-base 900000 --axis-oracle
    for o in "" "--axis-oracle"; do
      f="$R/failures-all-grounded-axis-hint-$name-s$s-align${o:+-oracle}.jsonl"
      [ -s "$f" ] || { python3 -m experiments.diagnostics.failure_modes --run $r --task align --episodes 50 \
        --seed-base 900000 $o > "$f.tmp" && mv "$f.tmp" "$f"; }
    done
  done
}
# the head trained on hints from the true axes (--axis-teacher)
tasks_new_teacher() { teacher_runs teacher "--axis-teacher" "$@"; }
# the same with per-object axis pools and the yaw as a turn from the hint's
tasks_new_teacher_anchor() { teacher_runs objects-teacher-anchor "--axis-objects --axis-teacher --yaw-hint-anchor" "$@"; }
# that + no axis-loss credit where the gripper's yaw lies on the axis
tasks_new_teacher_anchor_near() {
  teacher_runs objects-teacher-anchor-near "--axis-objects --axis-teacher --yaw-hint-anchor --axis-near 20" "$@"; }
# that, with the held frames keeping their weight (the place hint reads the held object's axis)
tasks_new_teacher_anchor_near_open() {
  teacher_runs objects-teacher-anchor-near-open \
    "--axis-objects --axis-teacher --yaw-hint-anchor --axis-near 20 --axis-near-open" "$@"; }
# a four-task backbone pretrained with the named objects' long axes as well (--axis-weight 1; the
# same frames, steps and seed as backbone-all-absolute), its held-out axis error logged on the first
# frames of 30 episodes of each task (seeds 850000+, unused elsewhere; the held-out sets only change
# the logged error, not the weights)
AXIS_BACKBONE=checkpoints/backbone-all-absolute-axis.safetensors
# the axis-backbone recipe: per-object pools, the head on true-axis hints, the yaw from the hint's
AXISBB_RECIPE="--axis-objects --axis-teacher --yaw-hint-anchor --backbone $AXIS_BACKBONE"
axis_backbone() {
  local t
  # the absolute demonstrations and recovery demonstrations of the four tasks, as train.py's
  # ensure_data collects them (a fresh clone has none: the earlier queues left them to train.py)
  python3 -c "
import pathlib, sim
from sim.collect import collect
from sim.env import scene_kwargs
for t in ('place', 'pick_place', 'stack', 'align'):
    for d, n, rec, s in ((f'data/{t}-absolute', 100, False, 0),
                         (f'data/{t}-absolute-recovery', 50, True, sim.RECOVERY_SEED_BASE)):
        if not (pathlib.Path(d) / 'index.json').exists():
            print(collect(t, n, d, control='absolute', env_kwargs=scene_kwargs(), recovery=rec, seed_start=s,
                          progress=False))
" || return 1
  for t in align stack place pick_place; do
    [ -f data/$t-heldout-absolute/index.json ] || python3 -m sim.collect --task $t --episodes 30 --control absolute \
      --out data/$t-heldout-absolute --workers 1 --seed-start 850000 || return 1
  done
  [ -f $AXIS_BACKBONE ] || python3 -m experiments.pretrain_backbone \
    --data data/{place,pick_place,stack,align}-absolute \
    --eval-data data/{place,pick_place,stack,align}-heldout-absolute --steps 2000 --seed 0 --threads 1 \
    --axis-weight 1 --out $AXIS_BACKBONE > runs/backbone-all-absolute-axis.log 2>&1
}
# the current recipe on the axis-pretrained backbone
tasks_new_axis_backbone_plain() { new_runs axisbb "--backbone $AXIS_BACKBONE" validation "$@"; }
# per-object pools, the head on true-axis hints, the yaw from the hint's, on the axis-pretrained backbone
tasks_new_axis_backbone() {
  new_runs axisbb-objects-teacher-anchor "$AXISBB_RECIPE" both "$@"
  local s f
  for s in "$@"; do  # align with the true axes (an upper bound), and its failure modes, on the validation scenes
    result "$R/success-all-grounded-axis-hint-axisbb-objects-teacher-anchor-s$s-validation-oracle-align.json" success \
      --run runs/all-grounded-axis-hint-axisbb-objects-teacher-anchor-s$s --tasks align --episodes 50 --workers 1 \
      --seed-base 900000 --axis-oracle
    f="$R/failures-all-grounded-axis-hint-axisbb-objects-teacher-anchor-s$s-align.jsonl"
    [ -s "$f" ] || { python3 -m experiments.diagnostics.failure_modes \
      --run runs/all-grounded-axis-hint-axisbb-objects-teacher-anchor-s$s --task align --episodes 50 \
      --seed-base 900000 > "$f.tmp" && mv "$f.tmp" "$f"; }
  done; }
# epsilon_eq of the three variants on the axis backbone (table 3b), per seed, once all three are trained
tasks_new_axis_backbone_eq() {  # tasks_new_axis_backbone_eq SEED...
  local s v ok runs
  for s in "$@"; do
    ok=1 runs=""
    for v in baseline-axis-hint equiactor-axis-hint grounded-axis-hint; do
      [ -f runs/all-$v-axisbb-objects-teacher-anchor-s$s/policy/manifest.json ] || ok=0
      runs="$runs --run runs/all-$v-axisbb-objects-teacher-anchor-s$s"
    done
    [ $ok = 1 ] && result "$R/equivariance-all-axisbb-s$s.json" equivariance $runs --observations 32 \
      --plot "$R/equivariance_polar_all_axisbb_s$s.png"
  done
  return 0
}
# re-planning every 4 executed actions instead of the trained 8 (an inference setting, chosen on
# the validation scenes), for the axis-backbone runs; SCENES=both: also the evaluation scenes
tasks_new_axis_backbone_n4() {  # tasks_new_axis_backbone_n4 SEED...
  local s r
  for s in "$@"; do
    r=runs/all-grounded-axis-hint-axisbb-objects-teacher-anchor-s$s
    result "$R/success-$(basename $r)-validation-n4.json" success --run $r --episodes 50 --workers 1 \
      --seed-base 900000 --n-action-steps 4
    [ "${SCENES:-validation}" = both ] && result "$R/success-$(basename $r)-n4.json" success --run $r --episodes 50 \
      --workers 1 --n-action-steps 4
  done
  return 0
}
# that recipe with an exponential moving average of the weights (train.py --ema 0.999), both scenes
tasks_new_axis_backbone_ema() { new_runs axisbb-objects-teacher-anchor-ema "$AXISBB_RECIPE --ema 0.999" both "$@"; }
# the baseline and EquiActor with that recipe on the same backbone (the ordering of table 1b), on
# the evaluation scenes; ONLY=baseline or ONLY=equiactor keeps one variant
# the three variants with that recipe on a fraction of the demonstrations (FRACTION, default 0.25,
# of each task's demos and recovery demos; the backbone is the same), on the evaluation scenes:
# the ordering of table 1b where table 4 found EquiVLA ahead on `place`
tasks_axis_backbone_fraction() {  # tasks_axis_backbone_fraction SEED...
  local s v r f=${FRACTION:-0.25}
  for s in "$@"; do
    for v in ${ONLY:-grounded baseline equiactor}; do
      r=runs/all-$v-axis-hint-axisbb-objects-teacher-anchor-f$f-s$s
      COMMON="" train $r --variant ${v/grounded/equivla} --seed $s --data-fraction $f $NEW_RECIPE $AXISBB_RECIPE \
        || return 1
      result "$R/success-$(basename $r).json" success --run $r --episodes 50 --workers 1
    done
  done
}
tasks_new_axis_backbone_others() {  # tasks_new_axis_backbone_others SEED...
  local s v r
  for s in "$@"; do
    for v in ${ONLY:-baseline equiactor}; do
      r=runs/all-$v-axis-hint-axisbb-objects-teacher-anchor-s$s
      COMMON="" train $r --variant $v --seed $s $NEW_RECIPE $AXISBB_RECIPE || return 1
      result "$R/success-$(basename $r).json" success --run $r --episodes 50 --workers 1
    done
  done
}
tasks_new_analyses() {  # the current recipe's validation scenes and epsilon_eq (tables 1b, 3)
  local s
  for s in 0 1; do
    [ -d runs/all-grounded-axis-hint-s$s/policy ] && result "$R/success-all-grounded-axis-hint-s$s-validation.json" \
      success --run runs/all-grounded-axis-hint-s$s --episodes 50 --workers 1 --seed-base 900000
    # re-planning every 4 executed actions instead of the trained 8 (an inference setting)
    [ -d runs/all-grounded-axis-hint-s$s/policy ] && result "$R/success-all-grounded-axis-hint-s$s-validation-n4.json" \
      success --run runs/all-grounded-axis-hint-s$s --episodes 50 --workers 1 --seed-base 900000 --n-action-steps 4
    result "$R/equivariance-all-s$s.json" equivariance --run runs/all-baseline-axis-hint-s$s \
      --run runs/all-equiactor-axis-hint-s$s --run runs/all-grounded-axis-hint-s$s --observations 32 \
      --plot "$R/equivariance_polar_all_s$s.png"
  done
}
narrow_new() {  # table 2b: the main job's configuration trained narrow, two seeds, 50 episodes per angle
  local s r
  for s in 0 1; do
    r=runs/narrow-grounded$([ $s = 0 ] || echo -s$s)
    COMMON="" train $r --narrow --seed $s --eval-episodes 0 || return 1
    result "$R/rotation50-$(basename $r).json" rotation --run $r --episodes 50 --workers 1
  done
}
tasks_analyses() {
  # the focus diagnostic under table 1b (seed 1): the focus head's error and its shift under a
  # swapped instruction, on each task's held-out demonstrations
  local v t f
  for v in baseline equiactor equivla; do
    for t in place pick_place stack align; do
      f="$R/focus-all-$v-s1-$t.json"
      [ -s "$f" ] || [ ! -f "runs/all-$v-s1/policy/manifest.json" ] && continue
      python3 -m experiments.diagnostics.diagnose_policy --run runs/all-$v-s1 --data data/$t-heldout \
        --frames 256 --samples 2 > "$f.tmp" && mv "$f.tmp" "$f"
    done
  done
}

# table 1e: the main job (train.py's defaults: place, absolute control, grounded perception, 50
# recovery demonstrations) and the same with the paper's perception, two training seeds each,
# on validation scenes (900,000+, where settings were chosen) and evaluation scenes (1,000,000+).
# The data and backbone are the ones a clean clone's `python3 train.py` creates.
main_one() {  # main_one KIND SEED [train.py flags]
  local k=$1 s=$2; shift 2
  COMMON="" train runs/main-$k-s$s --seed $s --eval-episodes 0 "$@" || return 1
  result "$R/success-main-$k-s$s-validation.json" success --run runs/main-$k-s$s --episodes 50 --workers 1 --seed-base 900000
  result "$R/success-main-$k-s$s.json" success --run runs/main-$k-s$s --episodes 50 --workers 1
}
main_job() {
  local s
  for s in 0 1; do main_one grounded $s; main_one paper $s --grounding none; done
  # ablation: the main job without the recovery demonstrations (seed 0)
  COMMON="" train runs/ablation-grounded-norec-s0 --seed 0 --eval-episodes 0 --recovery-episodes 0 || return 1
  result "$R/success-ablation-grounded-norec-s0-validation.json" success --run runs/ablation-grounded-norec-s0 \
    --episodes 50 --workers 1 --seed-base 900000
  result "$R/success-ablation-grounded-norec-s0.json" success --run runs/ablation-grounded-norec-s0 --episodes 50 --workers 1
}

# the main job on the polar patch layout (issue 21 item 3: every C_8 element an exact token
# permutation), both seeds, its own backbone (pretrained by the seed-0 run; seed 1 waits for it),
# then epsilon_eq; MAIN_BASELINE=1 adds the main job's configuration with the baseline variant
# (the reference of the epsilon_eq ratio).  main_polar polar2: the same on the polar2 layout
# (n/2 rings x 2n sectors), runs main-polar2-sS, backbone checkpoints/backbone-scenes-polar2.safetensors
main_polar() {  # main_polar [LAYOUT]
  local lay=${1:-polar}
  local bb=checkpoints/backbone-scenes-$lay.safetensors
  main_one $lay 0 --patch-layout $lay --backbone $bb & local first=$!
  { while [ ! -f $bb ] && kill -0 $first 2>/dev/null; do sleep 20; done
    [ -f $bb ] && main_one $lay 1 --patch-layout $lay --backbone $bb; } &
  wait
  local s
  for s in 0 1; do
    [ -f runs/main-$lay-s$s/policy/manifest.json ] && result "$R/equivariance-main-$lay-s$s.json" equivariance \
      --run runs/main-$lay-s$s --observations 32
  done
  [ "${MAIN_BASELINE:-0}" = 1 ] && main_baseline 0 1
  return 0
}
# table 7's baseline rows (the reference of epsilon_eq's ratio): the main job with --variant
# baseline and its epsilon_eq, per seed
main_baseline() {  # main_baseline SEED...
  local s
  for s in "$@"; do
    { main_one baseline $s --variant baseline && result "$R/equivariance-main-baseline-s$s.json" equivariance \
        --run runs/main-baseline-s$s --observations 32; } &
  done
  wait
}

# Table 1f: single-task `align` runs (their own backbone, pretrained on align the first time),
# with and without the long-axis readout; the failure-mode diagnostic runs the episodes
# `eval.py success --seed-base 900000` runs (validation scenes) and measures each one.  No
# recovery demonstrations: the runs were made before the bar's miss offset was fixed (with a
# block's offset all 50 align recovery demos failed, so the seed-0 runs had none either).
failures() {
  local f="$R/failures-$(basename "$1").jsonl"
  [ -s "$f" ] && return 0
  python3 -m experiments.diagnostics.failure_modes --run "$1" --episodes 50 --seed-base 900000 > "$f.tmp" 2> "$f.err" \
    && mv "$f.tmp" "$f" && rm -f "$f.err" || echo "FAILED: failure modes of $1 (see $f.err)"
}
align_job() {
  local s a
  for s in 0 1; do
    for a in "" axis; do
      local run=runs/align-grounded${a:+-$a}-s$s
      COMMON="" train $run --task align --backbone checkpoints/backbone-align.safetensors --seed $s \
        --recovery-episodes 0 --eval-episodes 0 ${a:+--axis-aux} && failures $run
    done
  done
  # seed 0 only: with the recovery demonstrations (collected with the bar's miss offset)
  COMMON="" train runs/align-grounded-axis-rec-s0 --task align --backbone checkpoints/backbone-align.safetensors \
    --seed 0 --axis-aux --recovery-episodes 50 --eval-episodes 0 && failures runs/align-grounded-axis-rec-s0
  # both seeds: the axis readout, the yaw hints it implies (--axis-hint) and the recovery demonstrations
  for s in 0 1; do
    COMMON="" train runs/align-grounded-axis-hint-rec-s$s --task align --backbone checkpoints/backbone-align.safetensors \
      --seed $s --axis-aux --axis-hint --recovery-episodes 50 --eval-episodes 0 && failures runs/align-grounded-axis-hint-rec-s$s
  done
  # open loop: the policy's, the axis's and the hint's aim before the grasp (training demonstrations 60-99)
  local r
  for r in align-grounded-axis-rec-s0 align-grounded-axis-hint-rec-s0 align-grounded-axis-hint-rec-s1; do
    [ -s "$R/grasp-yaw-$r.json" ] || [ ! -d "runs/$r/policy" ] || { python3 -m experiments.diagnostics.grasp_yaw \
      --run runs/$r --data data/align-absolute --episodes 60:100 > "$R/grasp-yaw-$r.json.tmp" \
      && mv "$R/grasp-yaw-$r.json.tmp" "$R/grasp-yaw-$r.json"; }
  done
}

# focus_runs TASK RUN...: the focus head's open-loop error on TASK's held-out demonstrations
# (30 episodes, seeds 850000+, collected if missing) of each finished RUN -> $R/focus-RUN.json
focus_runs() {
  local t=$1 r f; shift
  [ -f data/$t-heldout-absolute/index.json ] || python3 -m sim.collect --task $t --episodes 30 \
    --control absolute --out data/$t-heldout-absolute --workers 1 --seed-start 850000 || return 1
  for r in "$@"; do
    f="$R/focus-$r.json"
    [ -s "$f" ] || [ ! -f "runs/$r/policy/manifest.json" ] && continue
    python3 -m experiments.diagnostics.diagnose_policy --run runs/$r --data data/$t-heldout-absolute \
      --frames 256 --samples 2 > "$f.tmp" && mv "$f.tmp" "$f"
  done
  return 0
}

# table 1g: the main job's configuration on `pick_place` (3 blocks, 2 pads: the instruction selects
# the block and the pad), EquiVLA and the baseline, two seeds each, its own backbone (pretrained by
# the first run; the others wait for it), and the focus head's grounding on held-out frames
main_pick_place() {
  local bb=checkpoints/backbone-scenes-pick_place.safetensors
  main_one pp-grounded 0 --tasks pick_place --backbone $bb & local first=$!
  { while [ ! -f $bb ] && kill -0 $first 2>/dev/null; do sleep 20; done
    [ -f $bb ] && { main_one pp-grounded 1 --tasks pick_place --backbone $bb &
      main_one pp-baseline 0 --tasks pick_place --backbone $bb --variant baseline &
      main_one pp-baseline 1 --tasks pick_place --backbone $bb --variant baseline & wait; }; } &
  wait
  focus_runs pick_place main-pp-grounded-s0 main-pp-grounded-s1 main-pp-baseline-s0 main-pp-baseline-s1
}

# the focus head's held-out error (open loop, `place` held-out demonstrations) of table 7's runs
main_focus() {
  focus_runs place main-square-s0 main-square-s1 main-polar-s0 main-polar-s1 main-polar2-s0 main-polar2-s1 \
    main-baseline-s0 main-baseline-s1
}

case "${QUEUE:-all}" in
  main) main_job ;;
  main-focus) main_focus ;;
  main-pick-place) main_pick_place ;;
  main-polar) main_polar ;;
  main-polar2) main_polar polar2 ;;
  main-square) for s in ${SEEDS:-0 1}; do  # the main job, square grid, this machine and code, and its epsilon_eq
      { main_one square $s && result "$R/equivariance-main-square-s$s.json" equivariance --run runs/main-square-s$s \
          --observations 32; } & done; wait ;;
  main-baseline) main_baseline ${SEEDS:-0 1} ;;
  narrow-new) narrow_new ;;
  align) align_job ;;
  a) place_setup; queue_a ;;
  b) place_setup; queue_b ;;
  abs) place_setup; abs_a & abs_b & wait ;;
  abs-a) place_setup; abs_a ;;
  abs-b) place_setup; abs_b ;;
  tasks) tasks_setup; tasks_a & tasks_b & wait; tasks_analyses ;;
  tasks-a) tasks_setup; tasks_a; tasks_analyses ;;
  tasks-anchor) tasks_new_anchor 0 & tasks_new_anchor 1 & wait ;;
  tasks-near) tasks_new_axis_near 0 & tasks_new_axis_near 1 & wait ;;
  tasks-slow) tasks_new_slow 0 & tasks_new_slow 1 & wait ;;
  tasks-teacher) tasks_new_teacher 0 & tasks_new_teacher 1 & wait; axis_first_frames all-grounded-axis-hint-teacher-s{0,1} ;;
  tasks-teacher-anchor) tasks_new_teacher_anchor 0 & tasks_new_teacher_anchor 1 & wait
    axis_first_frames all-grounded-axis-hint-objects-teacher-anchor-s{0,1} ;;
  tasks-teacher-anchor-near) tasks_new_teacher_anchor_near 0 & tasks_new_teacher_anchor_near 1 & wait
    axis_first_frames all-grounded-axis-hint-objects-teacher-anchor-near-s{0,1} ;;
  tasks-teacher-anchor-near-open) tasks_new_teacher_anchor_near_open 0 & tasks_new_teacher_anchor_near_open 1 & wait
    axis_first_frames all-grounded-axis-hint-objects-teacher-anchor-near-open-s{0,1} ;;
  tasks-axis-backbone-plain) axis_backbone && { for s in ${SEEDS:-0 1}; do tasks_new_axis_backbone_plain $s & done; wait; }
    axis_first_frames all-grounded-axis-hint-axisbb-s{0,1} ;;
  tasks-axis-backbone) axis_backbone && { for s in ${SEEDS:-0 1}; do tasks_new_axis_backbone $s & done; wait; }
    axis_first_frames all-grounded-axis-hint-axisbb-objects-teacher-anchor-s{0,1} ;;
  tasks-axis-backbone-ema) for s in ${SEEDS:-0 1}; do tasks_new_axis_backbone_ema $s & done; wait ;;
  tasks-axis-backbone-n4) tasks_new_axis_backbone_n4 ${SEEDS:-0 1} ;;
  tasks-axis-backbone-others) axis_backbone && { for s in ${SEEDS:-0 1}; do tasks_new_axis_backbone_others $s & done; wait; }
    tasks_new_axis_backbone_eq ${SEEDS:-0 1} ;;
  tasks-axis-backbone-fraction) axis_backbone && { for s in ${SEEDS:-0 1}; do tasks_axis_backbone_fraction $s & done; wait; } ;;
  tasks-objects) tasks_new_objects 0 & tasks_new_objects 1 & wait; axis_first_frames all-grounded-axis-hint-objects-s{0,1} ;;
  tasks-b) tasks_setup; tasks_b; tasks_analyses ;;
  tasks-new) tasks_new 0 1 &   # the second queue waits for the backbone the first pretrains (written atomically)
    { until [ -f checkpoints/backbone-all-absolute.safetensors ]; do sleep 30; done; tasks_new_others 0 1; } & wait
    tasks_new_yaw 0 & tasks_new_yaw 1 & wait; tasks_new_analyses ;;
  all) place_setup; { queue_a; abs_a; } & { queue_b; abs_b; } & wait
       tasks_setup; tasks_a & tasks_b & wait; tasks_analyses ;;
  *) echo "unknown QUEUE=$QUEUE (main, main-focus, main-pick-place, main-polar, main-polar2, main-square, main-baseline, align, a, b, abs, abs-a, abs-b, tasks, tasks-a, tasks-b, tasks-new, tasks-anchor, tasks-near, tasks-slow, tasks-objects, tasks-teacher, tasks-teacher-anchor, tasks-teacher-anchor-near, tasks-teacher-anchor-near-open, tasks-axis-backbone, tasks-axis-backbone-plain, tasks-axis-backbone-others, tasks-axis-backbone-n4, tasks-axis-backbone-ema, tasks-axis-backbone-fraction, narrow-new, or unset for all)" >&2; exit 2 ;;
esac
case "${QUEUE:-all}" in tasks*|main*|align|narrow-new) ;; *) place_analyses ;; esac
echo "done: results in $R"
