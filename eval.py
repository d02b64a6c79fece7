"""The paper's experiments, in miniature, as subcommands.

    python3 eval.py success --run runs/default [--episodes 50] [--rotation 90] [--video DIR [--video-episodes 3]]
    python3 eval.py rotation --run runs/a --run runs/b [--angles 0 45 90 ...]
    python3 eval.py equivariance --run runs/a --run runs/b [--observations 64] [--plot out.png]
    python3 eval.py orientation-shift --run runs/a [--episodes 20] [--plot out.png]
    python3 eval.py latency [--orders 4 8 16] [--variants baseline equiactor equivla]

Every subcommand prints a readable table, or one JSON object with ``--json``.
Evaluation is seeded (``sim.rollout``): episode i is scene seed ``sim.EVAL_SEED_BASE + i``
(1,000,000 on, disjoint from the demonstration seeds 0 .. 999,999) and its flow noise comes
from ``(--seed, scene seed, prediction index)``, so the same command prints the same counts.
``--run`` is what ``train.py --out`` wrote (its ``policy/``, or the latest ``checkpoint/`` of a
run stopped early) or a policy directory itself (``models.save_pretrained``); every file is
verified before any episode runs.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

# ----------------------------------------------------------------------------- loading


def load_policy(run: str | Path, device="cpu"):
    """The policy of a run (:func:`models.training.policy_of_run`); errors exit naming the run."""
    from models.training import policy_of_run
    try:
        pol = policy_of_run(run, device=device)
    except (OSError, ValueError) as e:
        raise SystemExit(f"cannot load the policy of {run}: {e}")
    pol.run_config = pol.run_config.get("run", {})
    return pol


def run_tasks(policy, tasks_arg):
    import sim
    if tasks_arg:
        return [sim.task_spec(t).name for t in tasks_arg]
    t = policy.run_config.get("tasks", "all")
    return list(sim.TASK_SPECS) if t == "all" else [sim.task_spec(x).name for x in t.split(",")]


# ----------------------------------------------------------------------------- subcommands


def save_videos(result: dict, out: Path) -> list[str]:
    """Write each rendered episode of a ``run_episodes`` result (its ``"renders"``, popped) as
    ``out/seed<scene seed>.mp4`` (GIF without imageio-ffmpeg: ``sim.video``), the instruction and
    the outcome drawn on; returns the paths written."""
    from sim.video import annotate_episode, write_video
    per = {e["seed"]: e for e in result["per_episode"]}
    paths = []
    for seed, r in result.pop("renders").items():
        e = per[seed]
        frames = annotate_episode(r["frames"], r["instruction"], e["success"], e["length"], header=f"seed {seed}  ")
        paths.append(str(write_video(out / f"seed{seed}", frames)))
    return paths


def _evaluate(pol, a, tasks, rotation_deg: float, env_kwargs: dict) -> dict:
    from sim.rollout import evaluate
    import sim
    seed_base = sim.EVAL_SEED_BASE if a.seed_base is None else a.seed_base
    return evaluate(pol, tasks, a.episodes, seed=a.seed, seed_base=seed_base, workers=a.workers,
                    rotation=math.radians(rotation_deg), env_kwargs=env_kwargs, n_action_steps=a.n_action_steps,
                    device=a.device, instruction=a.instruction, progress=not a.json,
                    render_episodes=a.video_episodes if getattr(a, "video", None) else 0,
                    render_size=getattr(a, "video_size", None) or sim.VIDEO_SIZE)


def cmd_success(a):
    """Success rate per task with Wilson 95% intervals, seeded (same command, same counts)."""
    out = {}
    for run, pol in a.policies.items():
        r = _evaluate(pol, a, run_tasks(pol, a.tasks), a.rotation, training_scene_kwargs(pol, narrow=False))
        if a.video:
            sub = Path(a.video) if len(a.policies) == 1 else Path(a.video) / str(run).strip("/").replace("/", "_")
            for t, x in r["tasks"].items():
                x["videos"] = save_videos(x, sub / t)
        out[run] = r
    if a.json:
        print(json.dumps({"command": "success", "results": out}))
        return
    for run, r in out.items():
        x0 = next(iter(r["tasks"].values()))
        print(f"{run}: overall {r['successes']}/{r['episodes']} = {r['success_rate']:.3f} "
              f"(95% CI {r['ci95'][0]:.3f}-{r['ci95'][1]:.3f}); scene seeds {x0['seed_base']}.. , noise seed {a.seed}")
        for t, x in r["tasks"].items():
            print(f"  {t:<14} {x['successes']:>3}/{x['episodes']:<3} {x['success_rate']:.3f}  "
                  f"CI [{x['ci95'][0]:.2f}, {x['ci95'][1]:.2f}]  mean length {x['mean_length']:.1f}")


def training_scene_kwargs(pol, narrow: bool | None = None) -> dict:
    """Env kwargs that draw scenes from the run's training distribution: the narrow sector/yaw
    range for ``--narrow`` runs, the full table otherwise (``narrow=False`` forces the full
    table), with the run's gripper start disk -- all read from the run's saved config."""
    from sim.env import run_scene_kwargs
    return run_scene_kwargs(pol.run_config, narrow)


def cmd_rotation(a):
    """Success per whole-scene rotation angle (rotation generalisation): evaluation scenes are
    drawn from the run's *training* distribution (narrow for ``--narrow`` runs) with evaluation
    seeds, then the whole scene is rotated by each angle."""
    out = {}
    for run, pol in a.policies.items():
        tasks = run_tasks(pol, a.tasks)
        kw = training_scene_kwargs(pol)
        out[run] = {f"{ang:g}": _evaluate(pol, a, tasks, ang, kw) for ang in a.angles}
    _print_angle_table("rotation", out, a)


def cmd_orientation_shift(a):
    """Appendix G: success vs scene rotation from -25 to +25 degrees in 5 degree steps."""
    a.angles = a.angles or list(range(-25, 30, 5))
    cmd_rotation(a)


def _print_angle_table(name, out, a):
    if a.plot:  # Wilson 95% error bars (sim.rollout.wilson) from each angle's pooled counts
        from sim.plots import success_vs_angle
        success_vs_angle({Path(run).name: {float(k): (v["successes"], v["episodes"]) for k, v in r.items()}
                          for run, r in out.items()}, a.plot, title=f"{name}: success per scene rotation")
    if a.json:
        print(json.dumps({"command": name, "success_rate": {run: {k: v["success_rate"] for k, v in r.items()}
                                                             for run, r in out.items()}, "results": out}))
        return
    angles = list(next(iter(out.values())).keys())
    print(f"{'run':<28}" + "".join(f"{x:>7}" for x in angles))
    for run, r in out.items():
        print(f"{Path(run).name:<28}" + "".join(f"{100 * v['success_rate']:>6.0f}%" for v in r.values()))


def eval_observations(task_list, m: int, image_size=None, control="relative", seed_base=None):
    """M evaluation observations (reset + a few scripted-expert steps), batched as a dict;
    ``image_size`` None: the camera's (``sim.scene.IMAGE_SIZE``)."""
    import gymnasium as gym
    from sim.scene import IMAGE_SIZE
    image_size = IMAGE_SIZE if image_size is None else image_size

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
    for run, pol in a.policies.items():
        if obs is None:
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


class _Help(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    pass


def _int_at_least(lo: int):
    """An argparse type: an integer >= ``lo`` (argparse prefixes the flag to the message)."""
    def f(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        return v
    return f


def _finite(text):
    v = float(text)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number of degrees, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=_Help)
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p, runs=True):
        if runs:
            p.add_argument("--run", action="append", required=True,
                           help="training run directory (or policy directory); repeatable")
        p.add_argument("--tasks", nargs="*", default=None, help="tasks to evaluate (default: the run's own)")
        p.add_argument("--device", default="cpu", help="torch device")
        p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
        return p

    def rollout_flags(p, episodes):
        p.add_argument("--episodes", type=_int_at_least(1), default=episodes, help="episodes per task (and angle)")
        p.add_argument("--workers", type=_int_at_least(1), default=2, help="parallel environments")
        p.add_argument("--n-action-steps", type=_int_at_least(1), default=None,
                       help="actions executed per chunk (default: the policy's own)")
        p.add_argument("--seed", type=_int_at_least(0), default=0,
                       help="seed of the policy's flow noise (per episode: rng(seed, scene seed, call))")
        p.add_argument("--seed-base", type=_int_at_least(0), default=None,
                       help="first scene seed (default sim.EVAL_SEED_BASE; 0 replays the demonstrations' scenes, "
                            "a diagnostic)")
        p.add_argument("--axis-oracle", action="store_true",
                       help="diagnostic: give the action head the TRUE long axes (privileged simulator state) in "
                            "place of the predicted ones (runs trained with --axis-aux; an upper bound)")
        p.add_argument("--instruction", default=None,
                       help="language ablation: show the policy this text instead of each episode's instruction")

    fmt = dict(formatter_class=_Help)
    p = common(sub.add_parser("success", help="success rate per task with a 95%% Wilson interval", **fmt))
    rollout_flags(p, 50)
    p.add_argument("--rotation", type=_finite, default=0.0, help="whole-scene rotation in degrees")
    p.add_argument("--video", default=None,
                   help="directory for episode videos: DIR/<task>/seed<scene seed>.mp4 (GIF without imageio-ffmpeg; "
                        "with several --run DIR/<run>/<task>/), instruction and outcome drawn on")
    p.add_argument("--video-episodes", type=_int_at_least(1), default=None,
                   help="with --video: film the first N episodes of each task (default 3)")
    p.add_argument("--video-size", type=_int_at_least(16), default=None,
                   help="with --video: frame side in px (the render camera at this size; default "
                        "sim.VIDEO_SIZE, at most sim.env.MAX_RENDER_SIZE)")
    p.set_defaults(fn=cmd_success)
    for name, fn, default in (("rotation", cmd_rotation, [0, 45, 90, 135, 180, 225, 270, 315]),
                              ("orientation-shift", cmd_orientation_shift, None)):
        p = common(sub.add_parser(name, help=fn.__doc__.split("\n")[0], **fmt))
        p.add_argument("--angles", type=_finite, nargs="*", default=default, help="scene rotations in degrees")
        rollout_flags(p, 20)
        p.add_argument("--plot", default=None, help="write a success-vs-angle plot (PNG) here")
        p.set_defaults(fn=fn)
    p = common(sub.add_parser("equivariance", help=cmd_equivariance.__doc__.split("\n")[0], **fmt))
    p.add_argument("--observations", type=_int_at_least(1), default=64, help="evaluation observations")
    p.add_argument("--plot", default=None, help="write the polar plot (PNG) here")
    p.set_defaults(fn=cmd_equivariance)
    p = common(sub.add_parser("latency", help=cmd_latency.__doc__.split("\n")[0], **fmt), runs=False)
    p.add_argument("--orders", type=_int_at_least(1), nargs="*", default=[4, 8, 16], help="group orders")
    p.add_argument("--variants", nargs="*", default=["baseline", "equiactor", "equivla"],
                   choices=["baseline", "equiactor", "equivla"], help="variants to time")
    p.add_argument("--rounds", type=_int_at_least(1), default=20, help="timed rounds (interleaved)")
    p.add_argument("--threads", type=_int_at_least(1), default=2, help="torch threads")
    p.set_defaults(fn=cmd_latency)
    return ap


def check_video_flags(ap, a) -> None:
    """``--video`` must name a directory (existing or new, not a file); ``--video-episodes`` and
    ``--video-size`` need ``--video``; fills their defaults (3 episodes, ``sim.VIDEO_SIZE`` px)."""
    if not hasattr(a, "video"):
        return
    if a.video is None:
        for flag in ("video_episodes", "video_size"):
            if getattr(a, flag) is not None:
                ap.error(f"--{flag.replace('_', '-')} needs --video DIR")
        return
    d = Path(a.video)
    if d.exists() and not d.is_dir():
        ap.error(f"--video {a.video}: exists and is not a directory")
    for parent in d.parents:
        if parent.exists() and not parent.is_dir():
            ap.error(f"--video {a.video}: {parent} is not a directory")
    a.video_episodes = 3 if a.video_episodes is None else a.video_episodes
    import sim
    a.video_size = sim.VIDEO_SIZE if a.video_size is None else a.video_size
    if a.video_size > sim.env.MAX_RENDER_SIZE:
        ap.error(f"--video-size must be <= {sim.env.MAX_RENDER_SIZE}, got {a.video_size}")


def main(argv=None):
    ap = build_parser()
    a = ap.parse_args(argv)
    import sim
    check_video_flags(ap, a)
    for t in a.tasks or []:
        try:
            sim.task_spec(t)
        except ValueError as e:
            ap.error(f"--tasks: {e}")
    # load (and verify) every run before any long work starts
    a.policies = {run: load_policy(run, a.device) for run in getattr(a, "run", None) or []}
    for run, pol in a.policies.items():
        n = getattr(a, "n_action_steps", None)
        if n is not None and n > pol.config.horizon:
            ap.error(f"--n-action-steps {n} exceeds the horizon {pol.config.horizon} of {run}")
        if getattr(a, "axis_oracle", False):
            try:
                pol.use_true_axes()
            except ValueError as e:
                ap.error(f"--axis-oracle on {run}: {e}")
    a.fn(a)


if __name__ == "__main__":
    main()
