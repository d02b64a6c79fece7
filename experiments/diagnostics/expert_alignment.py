"""How often does a demonstration show the gripper off the object's axis?

    python3 -m experiments.diagnostics.expert_alignment --task align --episodes 20 [--yaw-rate 0.1]

Runs the scripted expert (``sim.run_episode``, scene seeds 0..N-1, as ``sim.collect`` does) and
prints one JSON line: the successes, the mean length, and the fraction of recorded frames on
which the gripper's yaw is more than 10 / 20 / 45 degrees from the object to move's nearest grasp
yaw (modulo its symmetry: 180 degrees for a bar, 90 for a block).  A readout trained to report
the object's axis on frames where the two coincide can report the gripper's yaw instead and be
right; only the frames counted here tell the two apart.
"""
import argparse
import json
import math

import numpy as np

import sim
from sim import scene as S


def measure(task: str, episodes: int, yaw_rate=None) -> dict:
    env = sim.TabletopEnv(task, control="absolute")
    spec = env.unwrapped.spec_task
    period = S.KINDS[spec.kinds[spec.mover]]["yaw_period"]
    off, lengths, wins = [], [], 0
    try:
        for seed in range(episodes):
            ep = sim.run_episode(env, seed, yaw_rate=yaw_rate)
            g = np.arctan2(ep["state"][:, 4], ep["state"][:, 3])
            d = np.abs((g - ep["object_yaw"][:, spec.mover] + period / 2) % period - period / 2)
            off.append(np.degrees(d))
            lengths.append(ep["length"])
            wins += bool(ep["success"])
    finally:
        env.close()
    d = np.concatenate(off)
    return {"task": spec.name, "episodes": episodes, "yaw_rate": yaw_rate, "successes": wins,
            "mean_length": round(float(np.mean(lengths)), 1), "frames": int(d.size),
            **{f"frac_off_{t}deg": round(float((d > t).mean()), 3) for t in (10, 20, 45)}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="align")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--yaw-rate", type=float, default=None, help="the experts' largest yaw turn per step (rad)")
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error("--episodes must be >= 1")
    print(json.dumps(measure(a.task, a.episodes, a.yaw_rate)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
