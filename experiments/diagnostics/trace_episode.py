"""Trace one closed-loop episode of a trained policy, chunk by chunk; prints one JSON line per chunk.

    python3 -m experiments.diagnostics.trace_episode --run runs/main-grounded-s0 --scene-seed 900012

The episode is the one ``eval.py success --seed-base S --episodes 1`` runs for scene seed S, in
one env: the scene kwargs, control mode, executed actions per chunk, reset rotation, action
clipping and flow noise (:func:`sim.rollout.episode_noise`) all come from the places
``eval.py`` takes them from (:func:`eval_settings`).  Per chunk: the step, the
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
from sim.env import EVAL_SEED_BASE, TabletopEnv, run_scene_kwargs
from sim.rollout import _as_numpy, _prepare, _to_batch_value, episode_noise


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


def eval_settings(policy, task: str, seed: int = 0, n_action_steps: int | None = None,
                  env_kwargs: dict | None = None) -> dict:
    """The settings ``eval.py success`` hands :func:`sim.rollout.run_episodes` for ``policy`` on
    ``task``, as the rollout itself validates them (``sim.rollout._prepare``'s dict: ``control``,
    ``n_exec``, the action box ``low``/``high`` every action is clipped to, ``priv`` keys,
    ``rotation``, ``env_kwargs``, ``H``/``A``).  ``env_kwargs`` None: ``eval.py success``'s scenes,
    :func:`sim.env.run_scene_kwargs` of the run's saved config on the full table
    (``eval.py: training_scene_kwargs(pol, narrow=False)``).  Episode count, scene seeds and
    workers do not enter an episode's trajectory (``sim.rollout``'s seeding rule)."""
    if env_kwargs is None:
        env_kwargs = run_scene_kwargs(getattr(policy, "run_config", {}).get("run", {}), narrow=False)
    return _prepare(policy, task, 1, seed=seed, seed_base=EVAL_SEED_BASE, workers=1, rotation=0.0,
                    env_kwargs=env_kwargs, control=None, n_action_steps=n_action_steps, device="cpu",
                    record_frames=False, instruction=None, progress=False)


def policy_env(run_dir: str, task: str | None):
    """``(policy, env, task)`` for a run: the policy in eval mode and one env built as ``eval.py
    success`` builds its envs (:func:`eval_settings`: the policy's control mode, the run's scene
    kwargs; the observation images at the env's default size, as ``eval.py``'s)."""
    policy = policy_of_run(run_dir).eval()
    run = getattr(policy, "run_config", {}).get("run", {})
    task = task or str(run.get("tasks", "place")).split(",")[0]
    if task == "all":
        raise SystemExit("the run trained on every task: pass --task")
    cfg = eval_settings(policy, task)
    env = TabletopEnv(cfg["task"], control=cfg["control"], **cfg["env_kwargs"])
    return policy, env, cfg["task"]


def episode_chunks(policy, env, scene_seed: int, seed: int = 0, n_exec: int | None = None):
    """Run the episode ``eval.py`` runs for ``scene_seed`` in ``env`` (built as :func:`policy_env`
    builds it); yield one dict per chunk: ``obs``/``info`` before it, ``feats``
    (``policy.encode_frames`` of that frame), ``chunk`` ``(horizon, action_dim)`` as predicted and
    ``steps``, a list of ``(obs, info)`` after each executed action.  As in
    ``sim.rollout._Rollout``: the batch holds the frame's tensors (and the policy's privileged info
    keys), the first ``n_exec`` actions of each chunk are executed, each clipped to the env's action
    box.  The generator's return value (``StopIteration.value``) is ``(length, success)``."""
    cfg = eval_settings(policy, env.spec_task.name, seed, n_exec, env_kwargs={})
    if env.control != cfg["control"]:
        raise ValueError(f"env.control={env.control!r} but eval.py runs this policy with control={cfg['control']!r}")
    obs, info = env.reset(seed=scene_seed, options={"rotation": cfg["rotation"]})
    step, call = 0, 0
    while True:
        noise = torch.from_numpy(episode_noise(cfg["seed"], scene_seed, call, (cfg["H"], cfg["A"]))[None])
        batch = {"top": torch.from_numpy(np.asarray(obs["top"])[None]),
                 "wrist": torch.from_numpy(np.asarray(obs["wrist"])[None]),
                 "state": torch.from_numpy(np.asarray(obs["state"], np.float32)[None]),
                 "instruction": [str(obs["instruction"])]}
        for k in cfg["priv"]:
            batch[k] = _to_batch_value(np.asarray(info[k])[None], cfg["device"])
        with torch.no_grad():  # the frame is encoded once, for the chunk and the focus readout
            feats = policy.encode_frames(batch["top"], batch["wrist"])
            chunk = _as_numpy(policy.predict_action_chunk(batch, noise=noise, features=feats))[0]
        rec = {"obs": obs, "info": info, "feats": feats, "chunk": chunk, "steps": []}
        done = False
        for t in range(cfg["n_exec"]):
            obs, r, term, trunc, info = env.step(np.clip(chunk[t], cfg["low"], cfg["high"]))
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
