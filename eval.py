"""The paper's experiments, in miniature, as subcommands.

    python eval.py success --run runs/default [--episodes 50] [--rotation 90] [--video DIR]
    python eval.py rotation --run runs/a --run runs/b [--angles 0 45 90 ...]
    python eval.py equivariance --run runs/a --run runs/b [--observations 64] [--plot out.png]
    python eval.py orientation-shift --run runs/a [--episodes 20] [--plot out.png]
    python eval.py latency [--orders 4 8 16] [--variants baseline equiactor equivla]

Every subcommand prints a readable table, or one JSON object with ``--json``.
Evaluation scenes use seeds from ``sim.EVAL_SEED_BASE`` (1,000,000) on, disjoint from the
demonstration seeds (0 .. 999,999).  A run directory is what ``train.py --out`` wrote:
``config.json`` + ``model.safetensors`` (or the latest ``ckpt/``).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

# ----------------------------------------------------------------------------- loading


def load_policy(run: str | Path, device="cpu"):
    """Rebuild a trained policy from a run directory (no pickle: JSON + safetensors)."""
    from safetensors.torch import load_file

    from models import build_policy
    from models.backbone import Backbone

    run = Path(run)
    cfg_path = run / "config.json"
    weights = run / "model.safetensors"
    if not cfg_path.exists():  # a run killed before the end: use its checkpoint
        cfg_path, weights = run / "ckpt" / "state.json", run / "ckpt" / "model.safetensors"
    if not cfg_path.exists() or not weights.exists():
        raise SystemExit(f"{run} is not a training run directory (missing config.json/model.safetensors)")
    meta = json.loads(cfg_path.read_text())
    cfg, pc = meta["config"], meta.get("policy_config", {})
    backbone = Backbone.load(cfg["backbone"])
    backbone.freeze()
    policy = build_policy(cfg["variant"], group_order=cfg["group_order"], control=cfg["control"], backbone=backbone,
                          horizon=cfg["horizon"], fields=cfg["fields"], depth=cfg["depth"], heads=cfg["heads"],
                          flow_steps=cfg["flow_steps"], n_action_steps=cfg["n_action_steps"],
                          # runs from before these options were built without them
                          context_pos=pc.get("context_pos", False), keypoints=pc.get("keypoints", 0),
                          focus_aux=pc.get("focus_aux", False), focus_relative=pc.get("focus_relative", False),
                          focus_oracle=pc.get("focus_oracle", False))
    policy.load_state_dict(load_file(str(weights)))
    policy.to(device).eval()
    policy.run_config = cfg
    return policy


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95% confidence interval of a success rate k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, c - h), min(1.0, c + h))


# ----------------------------------------------------------------------------- rollouts


@torch.no_grad()
def rollout_task(policy, task: str, episodes: int, workers: int = 2, seed_base: int | None = None,
                 rotation: float = 0.0, env_kwargs: dict | None = None, n_action_steps: int | None = None,
                 device="cpu", video_dir: str | None = None, instruction: str | None = None) -> dict:
    """Run ``episodes`` closed-loop episodes of ``task`` in an AsyncVectorEnv of ``workers`` envs.

    Episodes run in rounds of ``workers``: every env of a round is reset with its own
    evaluation seed (``seed_base + i``) and the scene rotated by ``rotation`` radians.
    The policy predicts an action chunk for all live envs at once and each env executes
    the first ``n_action_steps`` actions open loop before the next prediction.

    ``instruction`` (a language ablation): when given, the policy sees this text instead of
    every env's own instruction (the scenes, experts' goals and success checks are unchanged).
    ``""`` tokenizes to the single ``<unk>`` token, exactly what the policies saw during the
    gymnasium shared-memory bug (every instruction read back as ``"aaaa..."``).
    """
    if instruction is not None and not isinstance(instruction, str):
        raise TypeError(f"instruction must be a str or None, got {type(instruction).__name__}")
    import sim
    from sim.env import make_vec_env

    seed_base = sim.EVAL_SEED_BASE if seed_base is None else seed_base
    if not isinstance(seed_base, (int, np.integer)) or seed_base < 0:
        raise ValueError(f"seed_base must be a non-negative integer, got {seed_base!r}")
    n_exec = n_action_steps or policy.config.n_action_steps
    control = policy.config.control
    workers = max(1, min(workers, episodes))
    env = make_vec_env(task, workers, control=control, **(env_kwargs or {}))
    successes, lengths, seeds_out, frames = [], [], [], {}
    try:
        for start in range(0, episodes, workers):
            n = min(workers, episodes - start)
            seeds = [seed_base + start + i for i in range(workers)]
            obs, info = env.reset(seed=seeds, options={"rotation": float(rotation)})
            live = np.ones(workers, bool)
            live[n:] = False
            succ = np.zeros(workers, bool)
            steps = np.zeros(workers, int)
            if video_dir:
                for i in range(n):
                    frames.setdefault(seeds[i], []).append(obs["top"][i].copy())
            while live.any():
                batch = {"top": torch.from_numpy(obs["top"]).to(device), "wrist": torch.from_numpy(obs["wrist"]).to(device),
                         "state": torch.from_numpy(obs["state"]).to(device),
                         "instruction": list(obs["instruction"]) if instruction is None else [instruction] * workers}
                if policy.config.focus_oracle:  # diagnostic upper bound: the privileged true focus points
                    batch["focus_xy"] = torch.from_numpy(np.asarray(info["focus_xy"], np.float32)).to(device)
                chunk = policy.predict_action_chunk(batch).float().cpu().numpy()  # (W, H, A)
                for t in range(min(n_exec, chunk.shape[1])):
                    act = chunk[:, t]
                    act = np.clip(act, env.single_action_space.low, env.single_action_space.high)
                    obs, _, term, trunc, info = env.step(act.astype(np.float32))
                    if video_dir:
                        for i in np.nonzero(live)[0]:
                            frames[seeds[i]].append(obs["top"][i].copy())
                    done = (term | trunc) & live
                    succ |= np.asarray(info.get("success", np.zeros(workers, bool)), bool) & live
                    steps += live
                    live &= ~done
                    if not live.any():
                        break
            successes += succ[:n].tolist()
            lengths += steps[:n].tolist()
            seeds_out += seeds[:n]
    finally:
        env.close()
    if video_dir:
        save_videos(frames, Path(video_dir) / task)
    k = int(sum(successes))
    return {"task": task, "episodes": episodes, "successes": k, "success_rate": k / max(episodes, 1),
            "ci95": wilson(k, episodes), "mean_length": float(np.mean(lengths)) if lengths else 0.0,
            "rotation_deg": math.degrees(rotation), "seeds": [seeds_out[0], seeds_out[-1]] if seeds_out else [],
            **({} if instruction is None else {"instruction_override": instruction})}


def save_videos(frames: dict, out: Path):
    """Write each episode's top-camera frames as an animated GIF (Pillow, via matplotlib's dependency)."""
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    for seed, fr in frames.items():
        imgs = [Image.fromarray(f).resize((f.shape[1] * 3, f.shape[0] * 3), Image.NEAREST) for f in fr]
        imgs[0].save(out / f"seed{seed}.gif", save_all=True, append_images=imgs[1:], duration=100, loop=0)


def evaluate_success(policy, tasks, episodes=50, workers=2, device="cpu", rotation=0.0, env_kwargs=None,
                     n_action_steps=None, video_dir=None, seed_base=None, instruction=None) -> dict:
    """Success rate per task (with Wilson 95% CI) and overall (``instruction``: see :func:`rollout_task`)."""
    res = {t: rollout_task(policy, t, episodes, workers, seed_base, rotation, env_kwargs, n_action_steps, device, video_dir,
                           instruction) for t in tasks}
    k = sum(r["successes"] for r in res.values())
    n = sum(r["episodes"] for r in res.values())
    return {"tasks": res, "successes": k, "episodes": n, "success_rate": k / max(n, 1), "ci95": wilson(k, n)}


def run_tasks(policy, tasks_arg):
    import sim
    if tasks_arg:
        return [sim.task_spec(t).name for t in tasks_arg]
    t = policy.run_config.get("tasks", "all")
    return list(sim.TASK_SPECS) if t == "all" else [sim.task_spec(x).name for x in t.split(",")]


# ----------------------------------------------------------------------------- subcommands


def cmd_success(a):
    out = {}
    for run in a.run:
        pol = load_policy(run, a.device)
        out[run] = evaluate_success(pol, run_tasks(pol, a.tasks), a.episodes, a.workers, a.device,
                                    math.radians(a.rotation), env_kwargs=training_scene_kwargs(pol, narrow=False),
                                    n_action_steps=a.n_action_steps, video_dir=a.video, instruction=a.instruction,
                                    seed_base=a.seed_base)
    if a.json:
        print(json.dumps({"command": "success", "results": out}))
        return
    for run, r in out.items():
        print(f"{run}: overall {r['successes']}/{r['episodes']} = {r['success_rate']:.3f} "
              f"(95% CI {r['ci95'][0]:.3f}-{r['ci95'][1]:.3f})")
        for t, x in r["tasks"].items():
            print(f"  {t:<14} {x['successes']:>3}/{x['episodes']:<3} {x['success_rate']:.3f}  "
                  f"CI [{x['ci95'][0]:.2f}, {x['ci95'][1]:.2f}]  mean length {x['mean_length']:.1f}")


def training_scene_kwargs(pol, narrow: bool | None = None) -> dict:
    """Env kwargs that draw scenes from the run's training distribution: the narrow sector/yaw
    range for ``--narrow`` runs (train.NARROW_SECTOR / NARROW_YAW), the full table otherwise
    (``narrow=False`` forces the full table), with the run's gripper start disk (runs from
    before ``--start-radius`` existed started at the centre: 0)."""
    from sim.collect import narrow_kwargs
    from train import NARROW_SECTOR, NARROW_YAW
    rc = pol.run_config
    narrow = bool(rc.get("narrow")) if narrow is None else narrow
    kw = narrow_kwargs(NARROW_SECTOR, NARROW_YAW) if narrow else {}
    kw["start_radius"] = float(rc.get("start_radius", 0.0))
    return kw


def cmd_rotation(a):
    """Success per whole-scene rotation angle (rotation generalisation): evaluation scenes are
    drawn from the run's *training* distribution (narrow for ``--narrow`` runs) with evaluation
    seeds, then the whole scene is rotated by each angle."""
    out = {}
    for run in a.run:
        pol = load_policy(run, a.device)
        tasks = run_tasks(pol, a.tasks)
        kw = training_scene_kwargs(pol)
        out[run] = {f"{ang:g}": evaluate_success(pol, tasks, a.episodes, a.workers, a.device, math.radians(ang),
                                                  env_kwargs=kw, n_action_steps=a.n_action_steps,
                                                  instruction=a.instruction)["success_rate"]
                    for ang in a.angles}
    _print_angle_table("rotation", out, a)


def cmd_orientation_shift(a):
    """Appendix G: success vs scene rotation from -25 to +25 degrees in 5 degree steps."""
    a.angles = a.angles or list(range(-25, 30, 5))
    cmd_rotation(a)


def _print_angle_table(name, out, a):
    if a.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(6, 4))
        for run, r in out.items():
            ax.plot([float(k) for k in r], [100 * v for v in r.values()], marker="o", label=Path(run).name)
        ax.set_xlabel("scene rotation (degrees)")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(a.plot, dpi=120)
    if a.json:
        print(json.dumps({"command": name, "success_rate": out}))
        return
    angles = list(next(iter(out.values())).keys())
    print(f"{'run':<28}" + "".join(f"{x:>7}" for x in angles))
    for run, r in out.items():
        print(f"{Path(run).name:<28}" + "".join(f"{100 * v:>6.0f}%" for v in r.values()))


def eval_observations(task_list, m: int, image_size=64, control="relative", seed_base=None):
    """M evaluation observations (reset + a few scripted-expert steps), batched as a dict."""
    import gymnasium as gym

    import sim

    seed_base = (sim.EVAL_SEED_BASE + 500_000) if seed_base is None else seed_base
    obs_list = []
    rng = np.random.default_rng(0)
    for i in range(m):
        task = task_list[i % len(task_list)]
        env = gym.make(sim.task_spec(task).gym_id, control=control, image_size=image_size)
        obs, info = env.reset(seed=seed_base + i)
        expert = sim.make_expert(task, control=control, seed=seed_base + i)
        expert.reset(obs, info)
        for _ in range(int(rng.integers(0, 20))):
            obs, _, term, trunc, info = env.step(expert.act(obs, info))
            if term or trunc:
                break
        obs_list.append(obs)
        env.close()
    return {"top": torch.from_numpy(np.stack([o["top"] for o in obs_list])),
            "wrist": torch.from_numpy(np.stack([o["wrist"] for o in obs_list])),
            "state": torch.from_numpy(np.stack([o["state"] for o in obs_list])),
            "instruction": [o["instruction"] for o in obs_list]}


def cmd_equivariance(a):
    """epsilon_eq (paper Eq. epsilon-eq) per variant, mean +- std and per angle; polar plot."""
    from models.equivariance import epsilon_eq

    out = {}
    obs = None
    for run in a.run:
        pol = load_policy(run, a.device)
        if obs is None:
            import sim
            obs = eval_observations(run_tasks(pol, a.tasks), a.observations, control=pol.config.control)
        r = epsilon_eq(pol, obs, seed=0)
        out[run] = {"variant": pol.variant, "group_order": pol.u, **r}
    if a.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig = plt.figure(figsize=(5, 5))
        ax = fig.add_subplot(projection="polar")
        for run, r in out.items():
            ang = np.radians(r["angles_deg"] + [360.0])
            val = r["per_angle"] + [r["per_angle"][0]]
            ax.plot(ang, val, marker="o", label=f"{r['variant']} ({Path(run).name})")
            ax.fill(ang, val, alpha=0.1)
        ax.set_title("per-angle equivariance error epsilon_eq")
        ax.legend(loc="lower center", bbox_to_anchor=(0.5, -0.25), fontsize=8)
        fig.tight_layout()
        fig.savefig(a.plot, dpi=120)
    if a.json:
        print(json.dumps({"command": "equivariance", "results": out}))
        return
    for run, r in out.items():
        print(f"{r['variant']:<10} {Path(run).name:<24} eps_eq = {r['mean']:.4f} +- {r['std']:.4f}   per angle: "
              + " ".join(f"{d:g}:{v:.3f}" for d, v in zip(r["angles_deg"], r["per_angle"])))


def cmd_latency(a):
    """ms per control step of each variant and group order, measured side by side (interleaved)."""
    from models import build_policy

    torch.set_num_threads(a.threads)
    import sim

    env_obs = eval_observations([next(iter(sim.TASK_SPECS))], 1)
    pols = {}
    for v in a.variants:
        for u in a.orders:
            if v == "baseline" and u != a.orders[0]:
                continue  # the baseline has no group
            torch.manual_seed(0)
            p = build_policy(v, group_order=u, control="relative").eval()
            gen = np.random.default_rng(0)  # latency does not depend on the statistics: fit on noise
            p.fit_normalizer(gen.normal(size=(64, p.state_dim)).astype(np.float32),
                             gen.normal(size=(64, p.action_dim)).astype(np.float32))
            pols[(v, u)] = p
    times = {k: [] for k in pols}
    with torch.no_grad():
        for p in pols.values():
            p.predict_action_chunk(env_obs)
        for _ in range(a.rounds):
            for k, p in pols.items():
                t = time.perf_counter()
                p.predict_action_chunk(env_obs)
                times[k].append(time.perf_counter() - t)
    rows = []
    for (v, u), t in times.items():
        med = float(np.median(t)) * 1e3
        n_exec = pols[(v, u)].config.n_action_steps
        rows.append({"variant": v, "group_order": u if v != "baseline" else None, "ms_per_inference": med,
                     "ms_per_control_step": med / n_exec, "n_action_steps": n_exec})
    base = next(r["ms_per_inference"] for r in rows if r["variant"] == "baseline") if "baseline" in a.variants else None
    for r in rows:
        r["ratio_vs_baseline"] = r["ms_per_inference"] / base if base else None
    if a.json:
        print(json.dumps({"command": "latency", "threads": a.threads, "rounds": a.rounds, "results": rows}))
        return
    print(f"{'variant':<10} {'C_u':>4} {'ms/inference':>13} {'ms/control step':>16} {'x baseline':>11}")
    for r in rows:
        print(f"{r['variant']:<10} {str(r['group_order'] or '-'):>4} {r['ms_per_inference']:>13.1f} "
              f"{r['ms_per_control_step']:>16.2f} {(r['ratio_vs_baseline'] or float('nan')):>11.2f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p, runs=True):
        if runs:
            p.add_argument("--run", action="append", required=True, help="training run directory (repeatable)")
        p.add_argument("--tasks", nargs="*", default=None)
        p.add_argument("--device", default="cpu")
        p.add_argument("--json", action="store_true")
        return p

    def instruction_flag(p):
        p.add_argument("--instruction", default=None,
                       help="language ablation: show the policy this text instead of each episode's instruction")

    p = common(sub.add_parser("success", help="success rate per task with a 95% CI"))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rotation", type=float, default=0.0, help="whole-scene rotation in degrees")
    p.add_argument("--n-action-steps", type=int, default=None)
    p.add_argument("--video", default=None, help="directory for rollout GIFs")
    instruction_flag(p)
    p.add_argument("--seed-base", type=int, default=None,
                   help="first scene seed (default sim.EVAL_SEED_BASE; 0 replays the demonstrations' scenes, a diagnostic)")
    p.set_defaults(fn=cmd_success)
    for name, fn, default in (("rotation", cmd_rotation, [0, 45, 90, 135, 180, 225, 270, 315]),
                              ("orientation-shift", cmd_orientation_shift, None)):
        p = common(sub.add_parser(name, help=fn.__doc__))
        p.add_argument("--angles", type=float, nargs="*", default=default)
        p.add_argument("--episodes", type=int, default=20)
        p.add_argument("--workers", type=int, default=2)
        p.add_argument("--n-action-steps", type=int, default=None)
        p.add_argument("--plot", default=None)
        instruction_flag(p)
        p.set_defaults(fn=fn)
    p = common(sub.add_parser("equivariance", help=cmd_equivariance.__doc__))
    p.add_argument("--observations", type=int, default=64)
    p.add_argument("--plot", default=None)
    p.set_defaults(fn=cmd_equivariance)
    p = common(sub.add_parser("latency", help=cmd_latency.__doc__), runs=False)
    p.add_argument("--orders", type=int, nargs="*", default=[4, 8, 16])
    p.add_argument("--variants", nargs="*", default=["baseline", "equiactor", "equivla"])
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.set_defaults(fn=cmd_latency)
    a = ap.parse_args(argv)
    a.fn(a)


if __name__ == "__main__":
    main()
