"""Print a closed-loop rollout trace of a trained policy: where the gripper goes.

    python3 bench/trace_rollout.py --run runs/place-equivla-s0 --task place --episodes 3 [--every 4]

Per printed step: distance gripper -> object to move (xy, metres), gripper height, grip
command, the object's height (lifted?), and distance object -> destination.  Evaluation seeds
(``sim.EVAL_SEED_BASE + i``); chunks executed open loop for the policy's ``n_action_steps``.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--every", type=int, default=4)
    a = ap.parse_args()
    import sim
    from eval import load_policy
    pol = load_policy(a.run)
    env = sim.TabletopEnv(a.task, control=pol.config.control)
    m, d = env.spec_task.mover, env.spec_task.dest
    for ep in range(a.episodes):
        obs, info = env.reset(seed=sim.EVAL_SEED_BASE + ep)
        t, done = 0, False
        print(f"episode {ep} (seed {sim.EVAL_SEED_BASE + ep}): {obs['instruction']!r}")
        while not done:
            batch = {"top": torch.from_numpy(obs["top"])[None], "wrist": torch.from_numpy(obs["wrist"])[None],
                     "state": torch.from_numpy(obs["state"])[None], "instruction": [obs["instruction"]]}
            chunk = pol.predict_action_chunk(batch)[0].numpy()
            for k in range(pol.config.n_action_steps):
                act = np.clip(chunk[k], env.action_space.low, env.action_space.high).astype(np.float32)
                obs, _, term, trunc, info = env.step(act)
                t += 1
                p, g = info["object_pos"], obs["state"]
                if t % a.every == 1 or term or trunc:
                    print(f"  t={t:3d} gripper-object {np.linalg.norm(g[:2] - p[m, :2]):.3f} m  gripper z {g[2]:.3f}  "
                          f"grip {act[-1]:+.2f}  object z {p[m, 2]:.3f}  object-destination "
                          f"{np.linalg.norm(p[m, :2] - p[d, :2]):.3f} m")
                if term or trunc:
                    done = True
                    break
        print(f"  success={info['success']} after {t} steps")


if __name__ == "__main__":
    main()
