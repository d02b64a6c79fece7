"""Trace one closed-loop episode of a trained policy, chunk by chunk; prints one JSON line per chunk.

    python3 -m experiments.diagnostics.trace_episode --run runs/main-grounded-s0 --scene-seed 900012

The episode is the one ``eval.py success --seed-base S --episodes 1`` runs for scene seed S
(same flow noise: :func:`sim.rollout.episode_noise`), in one env.  Per chunk: the step, the
gripper's (x, y, z) and finger width, the object to move and its destination (true xy, and
the focus head's prediction when the policy has one, metres), the yaws (degrees) of the gripper,
the object to move and its destination, the object's height, the first predicted action, and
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


def policy_env(run_dir: str, task: str | None):
    """``(policy, env, task)`` for a run: the policy in eval mode and one env built as ``eval.py``
    builds it (the run's control mode, image size and start radius)."""
    policy = policy_of_run(run_dir).eval()
    run = getattr(policy, "run_config", {}).get("run", {})
    task = task or str(run.get("tasks", "place")).split(",")[0]
    if task == "all":
        raise SystemExit("the run trained on every task: pass --task")
    env = TabletopEnv(task, control=policy.config.control, image_size=policy.backbone.image_size,
                      start_radius=float(run.get("start_radius", 0.1)))
    return policy, env, task


def episode_chunks(policy, env, scene_seed: int, seed: int = 0, n_exec: int | None = None):
    """Run the episode ``eval.py`` runs for ``scene_seed`` in ``env``; yield one dict per chunk:
    ``obs``/``info`` before it, ``feats`` (``policy.encode_frames`` of that frame), ``chunk``
    ``(horizon, action_dim)`` and ``steps``, a list of ``(obs, info)`` after each executed action.
    The generator's return value (``StopIteration.value``) is ``(length, success)``."""
    n_exec = n_exec or policy.n_action_steps
    obs, info = env.reset(seed=scene_seed)
    step, call = 0, 0
    while True:
        noise = torch.from_numpy(episode_noise(seed, scene_seed, call, policy.chunk_shape))[None]
        batch = {k: (np.asarray(obs[k])[None] if k != "instruction" else [obs[k]]) for k in obs}
        with torch.no_grad():  # the frame is encoded once, for the chunk and the focus readout
            feats = policy.encode_frames(batch["top"], batch["wrist"])
            chunk = policy.predict_action_chunk(batch, noise=noise, features=feats)[0].numpy()
        rec = {"obs": obs, "info": info, "feats": feats, "chunk": chunk, "steps": []}
        done = False
        for t in range(n_exec):
            obs, r, term, trunc, info = env.step(chunk[t])
            rec["steps"].append((obs, info))
            step += 1
            if term or trunc:
                done = True
                break
        yield rec
        if done:
            return step, bool(info["success"])
        call += 1


def main(argv=None):
    a = build_parser().parse_args(argv)
    policy, env, task = policy_env(a.run, a.task)
    m, d = env.spec_task.mover, env.spec_task.dest
    gen = episode_chunks(policy, env, a.scene_seed, a.seed, a.n_action_steps)
    step = 0
    try:
        while True:
            rec = next(gen)
            obs, info, feats, chunk = rec["obs"], rec["info"], rec["feats"], rec["chunk"]
            s = obs["state"]
            yaw = np.degrees(np.asarray(info["object_yaw"], np.float64))
            print(json.dumps({"step": step, "gripper_xyz": np.round(s[:3], 3).tolist(), "width": round(float(s[5]), 3),
                              "gripper_yaw": round(float(np.degrees(np.arctan2(s[4], s[3]))), 1),
                              "object_yaw": round(float(yaw[m]), 1), "dest_yaw": round(float(yaw[d]), 1),
                              "object_z": round(float(info["object_pos"][m][2]), 3),
                              "focus_true": np.round(info["focus_xy"], 3).tolist(),
                              "focus_pred": None if (p := _focus_prediction(policy, obs, feats)) is None
                              else np.round(p, 3).tolist(),
                              "first_action": np.round(chunk[0], 3).tolist()}))
            step += len(rec["steps"])
    except StopIteration as stop:
        length, success = stop.value
    print(json.dumps({"steps": length, "success": success, "instruction": env.instruction}))
    env.close()


if __name__ == "__main__":
    main()
