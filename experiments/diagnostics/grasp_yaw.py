"""Open loop: does the policy aim the gripper at the object's axis before it grasps?

    python3 -m experiments.diagnostics.grasp_yaw --run runs/align-grounded-axis-hint-rec-s0 \\
        --data data/align-absolute --episodes 60:100

On demonstration frames of the episodes ``A:B`` before the expert first closes the gripper
(every third frame), prints one JSON line with the median / mean / 90th-percentile angle
(degrees, modulo 180: a bar's axis) between the object's yaw (privileged, for measurement) and

* ``policy``: the yaw of the last action of the policy's chunk (flow noise 0);
* ``axis``: the policy's predicted long axis (``axis_aux``; half the angle of the rho_2 vector);
* ``hint``: the grasp yaw hint (:func:`models.policy.yaw_hints`, computed from that axis);
* ``demo``: the demonstrated action's yaw (the expert's own aim at that frame);
* ``gripper``: the gripper's yaw at that frame (how aligned the frames already are),

and ``dest_axis``, the predicted axis of the destination (the marker) against its true yaw, and
``axis_vs_gripper``, the angle between the predicted axis and the gripper's yaw: a readout
that reports the gripper's yaw instead of the object's axis has it near 0.  Most pre-grasp
demonstration frames have the gripper already on the axis (the expert turns first, 0.5 rad per
step), so these frames cannot tell the two apart;

    python3 -m experiments.diagnostics.grasp_yaw --run R --first-frames 40 --seed-base 900000

measures the same on the first frame of 40 seeded scenes instead (the gripper's yaw random
against the object's), the frame the first chunk, and with it the grasp's aim, is planned on.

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
from sim.env import TASK_SPECS, TabletopEnv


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
    out = {k: [] for k in KEYS + ("demo",)}
    for i in range(0, len(rows), batch):
        r = rows[i:i + batch]
        obs = {"top": torch.from_numpy(ds.top[r]), "wrist": torch.from_numpy(ds.wrist[r]),
               "state": torch.from_numpy(ds.state[r]).float(),
               "instruction": [ds.instructions[ds.frame_episode[j]] for j in r]}
        _angles(policy, obs, ds.object_yaw[r, mover], ds.object_yaw[r, TASK_SPECS[task].dest], out,
                demo=np.arctan2(ds.actions_absolute[r, 4], ds.actions_absolute[r, 3]))
    return _summary(out, len(rows))


KEYS = ("policy", "axis", "hint", "gripper", "axis_vs_gripper", "dest_axis")


def _angles(policy, obs: dict, yaw: np.ndarray, dest_yaw: np.ndarray, out: dict, demo=None) -> None:
    """Append each frame's angles (radians, before wrapping) to ``out``'s lists (:data:`KEYS`):
    the policy's, axis', hint's, gripper's (and the demonstration's) yaw minus the object's
    ``yaw``, the axis' minus the gripper's, and the destination row's axis minus ``dest_yaw``.
    Layouts: ``yaw``, ``dest_yaw``, ``demo`` ``(B,)`` radians; ``obs`` a batch of B frames."""
    with torch.no_grad():
        feats = policy.encode_frames(obs["top"], obs["wrist"])  # once, for the readout and the chunk
        kp = policy.context(feats, obs["instruction"], len(yaw))[-1]
        hint = yaw_hints(kp[:, -4:], obs["state"]).numpy()
        act = np.asarray(policy.predict_action_chunk(obs, noise=torch.zeros(len(yaw), *policy.chunk_shape),
                                                     features=feats))
    st = obs["state"].numpy()
    grip = np.arctan2(st[:, 4], st[:, 3])
    axis = 0.5 * np.arctan2(kp[:, -3].numpy(), kp[:, -4].numpy())
    out["policy"].append(np.arctan2(act[:, -1, 4], act[:, -1, 3]) - yaw)
    out["axis"].append(axis - yaw)
    out["hint"].append(np.arctan2(hint[:, 1], hint[:, 0]) - yaw)
    out["gripper"].append(grip - yaw)
    out["axis_vs_gripper"].append(axis - grip)
    out["dest_axis"].append(0.5 * np.arctan2(kp[:, -1].numpy(), kp[:, -2].numpy()) - dest_yaw)
    if demo is not None:
        out["demo"].append(demo - yaw)


def measure_first_frames(policy, task: str, scene_seeds) -> dict:
    """The same angles on the first frame of each scene ``env.reset(seed)`` (``eval.py``'s env:
    :func:`experiments.diagnostics.trace_episode.policy_env`'s settings), no demonstration."""
    from experiments.diagnostics.trace_episode import eval_settings
    cfg = eval_settings(policy, task)
    env = TabletopEnv(cfg["task"], control=cfg["control"], **cfg["env_kwargs"])
    out = {k: [] for k in KEYS}
    spec = TASK_SPECS[cfg["task"]]
    try:
        for sd in scene_seeds:
            o, info = env.reset(seed=int(sd), options={"rotation": cfg["rotation"]})
            obs = {"top": torch.from_numpy(np.asarray(o["top"])[None]),
                   "wrist": torch.from_numpy(np.asarray(o["wrist"])[None]),
                   "state": torch.from_numpy(np.asarray(o["state"], np.float32)[None]),
                   "instruction": [str(o["instruction"])]}
            yaws = np.asarray(info["object_yaw"], np.float64)
            _angles(policy, obs, yaws[[spec.mover]], yaws[[spec.dest]], out)
    finally:
        env.close()
    return _summary(out, len(scene_seeds))


def _summary(out: dict, frames: int) -> dict:
    res = {"frames": int(frames)}
    for k, v in out.items():
        d = _mod_pi_deg(np.concatenate(v))
        res[k] = {"median": round(float(np.median(d)), 1), "mean": round(float(d.mean()), 1),
                  "p90": round(float(np.percentile(d, 90)), 1)}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a training run directory (or its policy/ directory)")
    ap.add_argument("--data", default=None, help="a dataset directory of absolute-control demonstrations")
    ap.add_argument("--first-frames", type=int, default=0,
                    help="instead of --data: the first frames of this many seeded scenes")
    ap.add_argument("--seed-base", type=int, default=900000, help="with --first-frames: the first scene seed")
    ap.add_argument("--episodes", default="60:100", help="episode range A:B of the dataset (default: %(default)s)")
    ap.add_argument("--task", default="align", choices=sorted(TASK_SPECS))
    args = ap.parse_args(argv)
    try:
        a, b = (int(x) for x in args.episodes.split(":"))
    except ValueError:
        ap.error(f"--episodes must be A:B, got {args.episodes!r}")
    if (args.data is None) == (args.first_frames <= 0):
        ap.error("pass exactly one of --data DIR or --first-frames N (N >= 1)")
    torch.set_num_threads(1)
    policy = policy_of_run(args.run).eval()
    if not policy.config.axis_aux:
        ap.error(f"{args.run} was trained without axis_aux: it has no axis to measure")
    if args.first_frames > 0:
        seeds = range(args.seed_base, args.seed_base + args.first_frames)
        print(json.dumps({"run": args.run, "first_frames": args.first_frames, "seed_base": args.seed_base,
                          **measure_first_frames(policy, args.task, seeds)}))
        return 0
    ds = DemoDataset(args.data, horizon=policy.config.horizon, control="absolute")
    if not 0 <= a < b <= ds.num_episodes:
        ap.error(f"--episodes {a}:{b} is outside the dataset's 0:{ds.num_episodes}")
    print(json.dumps({"run": args.run, "data": args.data, "episodes": args.episodes,
                      **measure(policy, ds, range(a, b), args.task)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
