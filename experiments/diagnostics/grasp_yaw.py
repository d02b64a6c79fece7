"""Open loop: does the policy aim the gripper at the object's axis before it grasps?

    python3 -m experiments.diagnostics.grasp_yaw --run runs/align-grounded-axis-hint-rec-s0 \\
        --data data/align-absolute --episodes 60:100

On demonstration frames of the episodes ``A:B`` before the expert first closes the gripper
(every third frame), prints one JSON line with the median / mean / 90th-percentile angle
(degrees, modulo 180: a bar's axis) between the object's yaw (privileged, for measurement) and

* ``policy``: the yaw of the last action of the policy's chunk (flow noise 0);
* ``axis``: the policy's predicted long axis (``axis_aux``; half the angle of the rho_2 vector);
* ``hint``: the grasp yaw hint (:func:`models.policy.yaw_hints`, computed from that axis);
* ``demo``: the demonstrated action's yaw (the expert's own aim at that frame).

Needs a run trained with ``axis_aux`` on a task whose object to move has a long axis (``align``).
"""
import argparse
import json
import math
import sys

import numpy as np
import torch

from models.policy import yaw_hints
from models.training import policy_of_run
from sim.data import DemoDataset
from sim.env import TASK_SPECS


def _mod_pi_deg(x: np.ndarray) -> np.ndarray:
    """|x| wrapped to [0, 90] degrees (an angle modulo a half turn)."""
    return np.degrees(np.abs((x + math.pi / 2) % math.pi - math.pi / 2))


def measure(policy, ds: DemoDataset, episodes: range, task: str, every: int = 3, batch: int = 32) -> dict:
    """The four error distributions (module docstring) over the pre-grasp frames of ``episodes``."""
    mover = TASK_SPECS[task].mover
    rows = []
    for e in episodes:
        s, L = int(ds.episode_start[e]), int(ds.episode_length[e])
        closed = np.nonzero(ds.actions_absolute[s:s + L, 5] > 0)[0]
        rows += [s + t for t in range(0, int(closed[0]) if len(closed) else L, every)]
    rows = np.asarray(rows, np.int64)
    out = {k: [] for k in ("policy", "axis", "hint", "demo")}
    for i in range(0, len(rows), batch):
        r = rows[i:i + batch]
        obs = {"top": torch.from_numpy(ds.top[r]), "wrist": torch.from_numpy(ds.wrist[r]),
               "state": torch.from_numpy(ds.state[r]).float(),
               "instruction": [ds.instructions[ds.frame_episode[j]] for j in r]}
        with torch.no_grad():
            kp = policy.context(policy.encode_frames(obs["top"], obs["wrist"]), obs["instruction"], len(r))[-1]
            hint = yaw_hints(kp[:, -4:], obs["state"]).numpy()
            act = np.asarray(policy.predict_action_chunk(obs, noise=torch.zeros(len(r), *policy.chunk_shape)))
        yaw = ds.object_yaw[r, mover]
        out["policy"].append(np.arctan2(act[:, -1, 4], act[:, -1, 3]) - yaw)
        out["axis"].append(0.5 * np.arctan2(kp[:, -3].numpy(), kp[:, -4].numpy()) - yaw)
        out["hint"].append(np.arctan2(hint[:, 1], hint[:, 0]) - yaw)
        out["demo"].append(np.arctan2(ds.actions_absolute[r, 4], ds.actions_absolute[r, 3]) - yaw)
    res = {"frames": int(len(rows))}
    for k, v in out.items():
        d = _mod_pi_deg(np.concatenate(v))
        res[k] = {"median": round(float(np.median(d)), 1), "mean": round(float(d.mean()), 1),
                  "p90": round(float(np.percentile(d, 90)), 1)}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a training run directory (or its policy/ directory)")
    ap.add_argument("--data", required=True, help="a dataset directory of absolute-control demonstrations")
    ap.add_argument("--episodes", default="60:100", help="episode range A:B of the dataset (default: %(default)s)")
    ap.add_argument("--task", default="align", choices=sorted(TASK_SPECS))
    args = ap.parse_args(argv)
    try:
        a, b = (int(x) for x in args.episodes.split(":"))
    except ValueError:
        ap.error(f"--episodes must be A:B, got {args.episodes!r}")
    torch.set_num_threads(1)
    policy = policy_of_run(args.run).eval()
    if not policy.config.axis_aux:
        ap.error(f"{args.run} was trained without axis_aux: it has no axis to measure")
    ds = DemoDataset(args.data, horizon=policy.config.horizon, control="absolute")
    if not 0 <= a < b <= ds.num_episodes:
        ap.error(f"--episodes {a}:{b} is outside the dataset's 0:{ds.num_episodes}")
    print(json.dumps({"run": args.run, "data": args.data, "episodes": args.episodes,
                      **measure(policy, ds, range(a, b), args.task)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
