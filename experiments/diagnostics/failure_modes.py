"""Why a policy's episodes fail: grasp and release measurements of seeded closed-loop episodes.

    python3 -m experiments.diagnostics.failure_modes --run runs/align-grounded-s0 --episodes 50 \\
        --seed-base 900000

Runs the episodes ``eval.py success --seed-base S --episodes N`` runs (same scenes, flow noise,
clipped actions and per-episode success and length:
:func:`experiments.diagnostics.trace_episode.episode_chunks`, checked by
``tests/test_diagnostics_replay.py``) one after another and prints one JSON line per episode,
then a summary line.  Per episode:

* ``grasps``: every closing of the gripper (the commanded grip turns from open to closed):
  the gripper's offset from the object to move (cm, in the gripper's frame: ``along`` the jaws,
  ``across`` them, i.e. the closing direction) and its yaw error (degrees) to the nearest
  grasp yaw of the object (period 90 degrees for a block, 180 for a bar);
* ``lifted``: whether the object ever rose 3 cm above its resting height;
* ``releases``: every opening after a lift: the object's distance to its destination (cm),
  its yaw error to the destination's axis (degrees, modulo 180: the align criterion) and its
  height above rest (cm);
* ``outcome``: ``success``, ``never_lifted``, ``never_released`` (held to the end),
  ``released_off`` (last release beyond the task's distance tolerance), ``released_misaligned``
  (align: within distance, yaw beyond 10 degrees) or ``released_other`` (e.g. not resting).

It reads privileged simulator state for measurement only (the policy never sees it).
"""
import argparse
import json
import math
from collections import Counter

import numpy as np

import sim
from sim import scene as S
from sim.env import ALIGN_YAW_TOLERANCE, SUCCESS_DISTANCE, rot2, wrap_angle

from experiments.diagnostics.trace_episode import episode_chunks, policy_env



def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python3 -m experiments.diagnostics.failure_modes", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="training run (or policy) directory")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed-base", type=int, default=sim.EVAL_SEED_BASE, help="first scene seed")
    ap.add_argument("--task", default=None, help="task (default: the run's first)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the policy's flow noise (eval.py --seed)")
    ap.add_argument("--axis-oracle", action="store_true",
                    help="give the action head the TRUE long axes, as eval.py --axis-oracle (an upper bound)")
    return ap


def _grip(info) -> float:
    return float(info["executed_relative"][4])


def _yaw_error(a: float, b: float, period: float) -> float:
    """|a - b| modulo ``period``, in degrees, in [0, period / 2]."""
    k = 2 * math.pi / period
    return abs(float(wrap_angle(k * (a - b)))) / k * 180 / math.pi


def measure_episode(policy, env, scene_seed: int, seed: int = 0) -> dict:
    """The per-episode record described in the module docstring."""
    spec = env.spec_task
    m, d = spec.mover, spec.dest
    kind, dest_kind = spec.kinds[m], spec.kinds[d]
    period = math.pi / 2 if kind == "block" else math.pi
    rest = S.BLOCK_HALF if kind == "block" else S.BAR_HALF[2]
    grasps, releases = [], []
    lifted = False
    gen = episode_chunks(policy, env, scene_seed, seed)
    prev_info = None
    try:
        while True:
            rec = next(gen)
            if prev_info is None:
                prev_info = rec["info"]
            prev_obs = rec["obs"]
            for obs, info in rec["steps"]:
                pos, yaw = info["object_pos"], info["object_yaw"]
                lifted = lifted or float(pos[m][2]) > rest + 0.03
                g0, g1 = _grip(prev_info), _grip(info)
                if g0 <= 0 < g1:  # closing: measured on the state the closing command was given in
                    s = prev_obs["state"]
                    gyaw = math.atan2(s[4], s[3])
                    off = rot2(-gyaw) @ (np.asarray(s[:2], np.float64) - np.asarray(pos[m][:2], np.float64))
                    grasps.append({"along_cm": round(100 * float(off[0]), 2),
                                   "across_cm": round(100 * float(off[1]), 2),
                                   "yaw_err_deg": round(_yaw_error(gyaw, float(yaw[m]), period), 1),
                                   "z_cm": round(100 * float(s[2]), 2)})
                if g0 > 0 >= g1 and lifted:
                    dxy = float(np.linalg.norm(np.asarray(pos[m][:2]) - np.asarray(pos[d][:2])))
                    releases.append({"dist_cm": round(100 * dxy, 2),
                                     "yaw_err_deg": round(_yaw_error(float(yaw[m]), float(yaw[d]), math.pi), 1),
                                     "height_cm": round(100 * (float(pos[m][2]) - rest), 2)})
                prev_info, prev_obs = info, obs
    except StopIteration as stop:
        length, success = stop.value
    if success:
        outcome = "success"
    elif not lifted:
        outcome = "never_lifted"
    elif not releases:
        outcome = "never_released"
    else:
        last = releases[-1]
        if last["dist_cm"] > 100 * SUCCESS_DISTANCE[dest_kind]:
            outcome = "released_off"
        elif dest_kind == "marker" and last["yaw_err_deg"] > math.degrees(ALIGN_YAW_TOLERANCE):
            outcome = "released_misaligned"
        else:
            outcome = "released_other"
    return {"scene_seed": int(scene_seed), "success": success, "length": int(length), "outcome": outcome,
            "lifted": lifted, "grasps": grasps, "releases": releases}


def summarise(records: list) -> dict:
    """Counts of outcomes and medians of the first grasp's errors and the last release's."""
    def med(vals):
        return round(float(np.median(vals)), 2) if vals else None
    first = [r["grasps"][0] for r in records if r["grasps"]]
    last = [r["releases"][-1] for r in records if r["releases"]]
    return {"episodes": len(records), "outcomes": dict(Counter(r["outcome"] for r in records)),
            "first_grasp_median": {k: med([abs(g[k]) for g in first]) for k in ("along_cm", "across_cm", "yaw_err_deg")},
            "grasps_per_episode": round(float(np.mean([len(r["grasps"]) for r in records])), 2),
            "last_release_median": {k: med([x[k] for x in last]) for k in ("dist_cm", "yaw_err_deg", "height_cm")}}


def main(argv=None):
    a = build_parser().parse_args(argv)
    if a.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    policy, env, task = policy_env(a.run, a.task)
    if a.axis_oracle:
        try:
            policy.use_true_axes()
        except ValueError as e:
            raise SystemExit(f"--axis-oracle on {a.run}: {e}") from None
    records = []
    for i in range(a.episodes):
        r = measure_episode(policy, env, a.seed_base + i, a.seed)
        records.append(r)
        print(json.dumps(r), flush=True)
    print(json.dumps({"task": task, "run": a.run, "summary": summarise(records)}))
    env.close()


if __name__ == "__main__":
    main()
