#!/usr/bin/env bash
# RESULTS.md's "every task" block of Table 1: one multi-task policy per variant and seed, trained on
# all four tasks (place, pick_place, stack, align; 100 demos each, relative control, gripper start
# radius 0.10), 3000 steps, C_8, and evaluated with 50 episodes per task (seeds 1e6+).  The frozen
# backbone is pretrained on the four tasks' demos plus 3000 gripper-anywhere scenes per task.
#
#   bash bench/reproduce_tasks.sh            # two queues side by side, one thread each (~2 h on 2 cores)
set -u
cd "$(dirname "$0")/.."
COMMON="--tasks all --steps 3000 --lr 6e-4 --eval-episodes 0 --backbone checkpoints/backbone-all.safetensors"
source bench/lib.sh

# demos (train seeds 0-99) and held-out grounding sets (seeds 900000+), before forking
python3 -c "
from sim.collect import collect
import pathlib
for t in ('place', 'pick_place', 'stack', 'align'):
    for d, n, s in ((f'data/{t}-relative', 100, 0), (f'data/{t}-heldout', 50, 900000)):
        if not (pathlib.Path(d) / 'index.json').exists():
            print(collect(t, n, d, env_kwargs={'start_radius': 0.1}, progress=False, seed_start=s))
"
# the four-task backbone; its log has the held-out grounding error per task at step 0
[ -f checkpoints/backbone-all.safetensors ] || python3 -m models.pretrain \
  --data data/{place,pick_place,stack,align}-relative --eval-data data/{place,pick_place,stack,align}-heldout \
  --steps 2000 --seed 0 --threads 1 --out checkpoints/backbone-all.safetensors > runs/backbone-all.log 2>&1

# two queues of equal cost (EquiVLA's step costs about two of the others')
queue_a() {
  success runs/all-equivla-s0 --variant equivla --seed 0
  success runs/all-baseline-s1 --variant baseline --seed 1
  success runs/all-equiactor-s1 --variant equiactor --seed 1
}
queue_b() {
  success runs/all-baseline-s0 --variant baseline --seed 0
  success runs/all-equiactor-s0 --variant equiactor --seed 0
  success runs/all-equivla-s1 --variant equivla --seed 1
}
case "${QUEUE:-both}" in
  a) queue_a ;;
  b) queue_b ;;
  *) queue_a & queue_b & wait ;;
esac
echo "done: results in $R"
