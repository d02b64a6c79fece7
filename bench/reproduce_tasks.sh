#!/usr/bin/env bash
# RESULTS.md's "every task" blocks of Table 1 (relative control, C_8, 100 demos per task, gripper
# start radius 0.10, 50 evaluation episodes per task, seeds 1e6+).  The frozen backbone of both is
# pretrained on the four tasks' demos plus 3000 gripper-anywhere scenes per task.
#  1b: one four-task policy per variant and seed (place, pick_place, stack, align), 3000 steps.
#  1d: one single-task policy per variant and task (pick_place, stack, align), 2000 steps, seed 0
#      (the recipe of the `place` runs in table 1).
#
#   bash bench/reproduce_tasks.sh            # two queues side by side, one thread each (~4 h on 2 cores)
set -u
cd "$(dirname "$0")/.."
BB="--lr 6e-4 --eval-episodes 0 --backbone checkpoints/backbone-all.safetensors"
COMMON=""
source bench/lib.sh

# demos (train seeds 0-99) and held-out grounding sets (seeds 900000+), before forking
t0=$SECONDS
python3 -c "
from sim.collect import collect
import pathlib
for t in ('place', 'pick_place', 'stack', 'align'):
    for d, n, s in ((f'data/{t}-relative', 100, 0), (f'data/{t}-heldout', 50, 900000)):
        if not (pathlib.Path(d) / 'index.json').exists():
            print(collect(t, n, d, env_kwargs={'start_radius': 0.1}, progress=False, seed_start=s))
"
stamp "collect (four tasks) $((SECONDS - t0)) s"
# the four-task backbone; its log has the held-out grounding error at step 0 (pooled over the tasks)
t0=$SECONDS
[ -f checkpoints/backbone-all.safetensors ] || { python3 -m models.pretrain \
  --data data/{place,pick_place,stack,align}-relative --eval-data data/{place,pick_place,stack,align}-heldout \
  --steps 2000 --seed 0 --threads 1 --out checkpoints/backbone-all.safetensors > runs/backbone-all.log 2>&1 \
  && stamp "backbone-all $((SECONDS - t0)) s"; }

# four-task policies (seeds 0, 1), then single-task policies; two queues of about equal cost
# (an EquiVLA step costs about 1.5-2 of the others')
all() { success runs/all-$1-s$2 --variant $1 --seed $2 --tasks all --steps 3000 $BB; }
one() { success runs/$2-$1-s0 --variant $1 --seed 0 --tasks $2 --steps 2000 $BB; }
queue_a() {
  all equivla 0; all equivla 1; one equivla pick_place; one baseline stack; one equiactor stack; one equivla align
}
queue_b() {
  all baseline 0; all equiactor 0; all baseline 1; all equiactor 1; one baseline pick_place; one equiactor pick_place; one equivla stack
  one baseline align; one equiactor align
}
case "${QUEUE:-both}" in
  a) queue_a ;;
  b) queue_b ;;
  *) queue_a & queue_b & wait ;;
esac
# the focus diagnostic under table 1b (seed 1): the focus head's error and its shift under a
# swapped instruction, on each task's held-out demonstrations
for v in baseline equiactor equivla; do
  for t in place pick_place stack align; do
    f="$R/focus-all-$v-s1-$t.json"
    [ -s "$f" ] || [ ! -f "runs/all-$v-s1/policy/manifest.json" ] && continue
    python3 bench/diagnose_policy.py --run runs/all-$v-s1 --data data/$t-heldout --frames 256 --samples 2 > "$f.tmp" \
      && mv "$f.tmp" "$f"
  done
done
echo "done: results in $R"
