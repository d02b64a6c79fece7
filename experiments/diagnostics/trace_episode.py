"""Trace one closed-loop episode of a trained policy, chunk by chunk; prints one JSON line per chunk.

    python3 -m experiments.diagnostics.trace_episode --run runs/main-grounded-s0 --scene-seed 900012

The episode is the one ``eval.py success --seed-base S --episodes 1`` runs for scene seed S
(same flow noise: :func:`sim.rollout.episode_noise`), in one env.  Per chunk: the step, the
gripper's (x, y, z) and finger width, the object to move and its destination (true xy, and
the focus head's prediction when the policy has one, metres), the first predicted action, and
at the end whether the episode succeeded.  A diagnostic of failures (where the gripper went,
whether perception or execution erred); it reads privileged state for printing only.
"""
import argparse
import json

import numpy as np
import torch

from models.policy import FOCUS_SCALE
from models.training import policy_of_run
from sim.env import TabletopEnv
from sim.rollout import episode_noise


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python3 -m experiments.diagnostics.trace_episode", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="training run (or policy) directory")
    ap.add_argument("--scene-seed", type=int, required=True, help="the episode's scene seed")
    ap.add_argument("--task", default=None, help="task (default: the run's first)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the policy's flow noise (eval.py --seed)")
    ap.add_argument("--n-action-steps", type=int, default=None)
    return ap


def _focus_prediction(policy, obs, features):
    """(2, 2) metres: the focus head's object / destination prediction from the frame's
    ``features`` (``policy.encode_frames``), or None."""
    if policy.focus_head is None or policy.config.focus_oracle:
        return None
    with torch.no_grad():
        kp = policy.context(features, [obs["instruction"]], 1)[-1]
        return (policy.focus_head(kp).reshape(2, 2) * FOCUS_SCALE).tolist()


def main(argv=None):
    a = build_parser().parse_args(argv)
    policy = policy_of_run(a.run).eval()
    run = getattr(policy, "run_config", {}).get("run", {})
    task = a.task or str(run.get("tasks", "place")).split(",")[0]
    if task == "all":
        raise SystemExit("the run trained on every task: pass --task")
    n_exec = a.n_action_steps or policy.n_action_steps
    env = TabletopEnv(task, control=policy.config.control, image_size=policy.backbone.image_size,
                      start_radius=float(run.get("start_radius", 0.1)))
    obs, info = env.reset(seed=a.scene_seed)
    step, call, done, success = 0, 0, False, False
    while not done:
        noise = torch.from_numpy(episode_noise(a.seed, a.scene_seed, call, policy.chunk_shape))[None]
        batch = {k: (np.asarray(obs[k])[None] if k != "instruction" else [obs[k]]) for k in obs}
        with torch.no_grad():  # the frame is encoded once, for the chunk and the focus readout
            feats = policy.encode_frames(batch["top"], batch["wrist"])
            chunk = policy.predict_action_chunk(batch, noise=noise, features=feats)[0].numpy()
        s = obs["state"]
        print(json.dumps({"step": step, "gripper_xyz": np.round(s[:3], 3).tolist(), "width": round(float(s[5]), 3),
                          "focus_true": np.round(info["focus_xy"], 3).tolist(),
                          "focus_pred": None if (p := _focus_prediction(policy, obs, feats)) is None
                          else np.round(p, 3).tolist(),
                          "first_action": np.round(chunk[0], 3).tolist()}))
        for t in range(n_exec):
            obs, r, term, trunc, info = env.step(chunk[t])
            step += 1
            if term or trunc:
                done, success = True, bool(info["success"])
                break
        call += 1
    print(json.dumps({"steps": step, "success": success, "instruction": obs["instruction"]}))
    env.close()


if __name__ == "__main__":
    main()
