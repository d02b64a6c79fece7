"""Collect scripted-expert demonstrations in parallel.

    python -m sim.collect --task pick_place --episodes 100 --out data/pick_place [--json]

Runs the expert on seeds ``--seed-start .. --seed-start + episodes - 1`` (training seeds must
stay below ``sim.EVAL_SEED_BASE``), keeps successful episodes as demos and records failed seeds
in the index. Re-running the same command on the same ``--out`` resumes: seeds already in the
index are skipped. ``--json`` prints a summary object (task, episodes, demos, failures,
success_rate, steps, seconds, steps_per_second, out).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

_ENV = None


def _init(task, control, image_size, env_kwargs=None):
    global _ENV
    os.environ.setdefault("MUJOCO_GL", "egl")
    from .env import TabletopEnv
    _ENV = TabletopEnv(task, control=control, image_size=image_size, **(env_kwargs or {}))


def _run(seed):
    from .experts import run_episode
    return run_episode(_ENV, seed)


def collect(task, episodes, out, control="relative", image_size=64, workers=None,
            seed_start=0, episodes_per_shard=25, progress=True, env_kwargs=None) -> dict:
    """Collect demos into ``out``; returns the summary dict (see module docstring).

    ``env_kwargs`` go to ``TabletopEnv`` (e.g. ``sector``/``yaw_range`` for a narrow
    training distribution) and are recorded in the index; resuming with different
    ones is refused."""
    from .data import DemoWriter
    from .env import CONTROL_HZ, EVAL_SEED_BASE, START_RADIUS, task_spec
    spec = task_spec(task)
    if seed_start < 0 or seed_start + episodes > EVAL_SEED_BASE:
        raise ValueError(f"demo seeds must lie in [0, {EVAL_SEED_BASE}); got "
                         f"[{seed_start}, {seed_start + episodes})")
    env_kwargs = {k: (list(v) if isinstance(v, tuple) else v) for k, v in (env_kwargs or {}).items()}
    env_kwargs.setdefault("start_radius", START_RADIUS)  # recorded explicitly: its default changed once
    writer = DemoWriter(out, spec.name, control, image_size, CONTROL_HZ, episodes_per_shard,
                        env_kwargs=env_kwargs)
    done = writer.done_seeds
    todo = [s for s in range(seed_start, seed_start + episodes) if s not in done]
    workers = workers or max(1, min(len(os.sched_getaffinity(0)), 8))
    t0 = time.time()
    steps = succ = fail = 0
    bar = None
    if progress:
        try:
            from tqdm import tqdm
            bar = tqdm(total=len(todo), desc=f"collect {spec.name}", file=sys.stderr)
        except ImportError:  # pragma: no cover
            bar = None
    ctx = mp.get_context("spawn")
    try:
        if workers == 1 or len(todo) <= 1:
            _init(spec.name, control, image_size, env_kwargs)
            it = map(_run, todo)
            pool = None
        else:
            pool = ctx.Pool(workers, initializer=_init, initargs=(spec.name, control, image_size, env_kwargs))
            it = pool.imap(_run, todo, chunksize=1)
        for ep in it:
            writer.add(ep)
            steps += ep["length"]
            succ += ep["success"]
            fail += not ep["success"]
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{succ}/{succ + fail}")
        if pool is not None:
            pool.close(); pool.join()
    finally:
        writer.flush()
        if bar is not None:
            bar.close()
    dt = time.time() - t0
    n_total = len(writer.index["episodes"]) + len(writer.index["failed_seeds"])
    return {"task": spec.name, "episodes": n_total, "new_episodes": len(todo),
            "demos": len(writer.index["episodes"]), "failures": len(writer.index["failed_seeds"]),
            "success_rate": (len(writer.index["episodes"]) / n_total) if n_total else 0.0,
            "steps": steps, "seconds": round(dt, 3),
            "steps_per_second": round(steps / dt, 1) if dt > 0 else 0.0,
            "control": control, "image_size": image_size, "out": str(out)}


def scene_frames(task, n, seed_start=500_000, image_size=64, env_kwargs=None, heights=(0.06, 0.20),
                 seed=0) -> dict:
    """Single-frame scenes for backbone pretraining: reset ``n`` scenes and render them with the
    gripper at a random point of the workspace disk and a random height in ``heights``.

    In demonstrations the gripper sits on the object to move in most frames, so a grounding
    loss on demo frames is minimised by locating the *gripper*; these frames decouple the two.
    Seeds ``seed_start .. seed_start + n - 1`` must be training seeds (below
    ``sim.EVAL_SEED_BASE``; keep them disjoint from the demonstrations').  ``env_kwargs`` (e.g.
    a narrow ``sector``) go to ``TabletopEnv``; the gripper xy is drawn uniformly in the
    sector's part of the workspace disk.

    Returns the layout of ``DemoDataset.frames()`` that :func:`models.pretrain.pretrain_backbone`
    reads: ``top``/``wrist`` (n, H, W, 3) uint8, ``state`` (n, 6) float32, ``focus_xy``
    (n, 2, 2) float32 (rows rho_1), ``instruction`` (n strings).
    """
    import math
    import numpy as np
    from . import scene as S
    from .env import EVAL_SEED_BASE, TabletopEnv
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if seed_start < 0 or seed_start + n > EVAL_SEED_BASE:
        raise ValueError(f"scene seeds must lie in [0, {EVAL_SEED_BASE}); got [{seed_start}, {seed_start + n})")
    kw = dict(env_kwargs or {})
    kw["start_radius"] = 0.0
    env = TabletopEnv(task, image_size=image_size, **kw)
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("top", "wrist", "state", "focus_xy", "instruction")}
    try:
        for s in range(seed_start, seed_start + n):
            env.reset(seed=s)
            r = S.WORKSPACE_RADIUS * math.sqrt(rng.uniform())
            a = rng.uniform(*env.sector)
            z = rng.uniform(*heights)
            obs = env.place_gripper([r * math.cos(a), r * math.sin(a), z])
            for k in ("top", "wrist", "state", "instruction"):
                out[k].append(obs[k])
            out["focus_xy"].append(env.focus_xy())
    finally:
        env.close()
    res = {k: np.stack(v) for k, v in out.items() if k != "instruction"}
    res["instruction"] = out["instruction"]
    return res


def narrow_kwargs(sector_deg=None, yaw_range_deg=None) -> dict:
    """Env kwargs for a restricted scene distribution, from angles in degrees."""
    import math
    kw = {}
    if sector_deg is not None:
        kw["sector"] = [math.radians(float(x)) for x in sector_deg]
    if yaw_range_deg is not None:
        kw["yaw_range"] = [math.radians(float(x)) for x in yaw_range_deg]
    return kw


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--control", default="relative", choices=["relative", "absolute"])
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--episodes-per-shard", type=int, default=25)
    p.add_argument("--sector", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="degrees: sample object positions in this angular sector (narrow training)")
    p.add_argument("--yaw-range", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="degrees: sample object yaws in this range")
    p.add_argument("--start-radius", type=float, default=None,
                   help="metres: the gripper starts above a random point of this disk (default sim.env.START_RADIUS)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    a = p.parse_args(argv)
    kw = narrow_kwargs(a.sector, a.yaw_range)
    if a.start_radius is not None:
        kw["start_radius"] = a.start_radius
    s = collect(a.task, a.episodes, a.out, a.control, a.image_size, a.workers, a.seed_start,
                a.episodes_per_shard, progress=True, env_kwargs=kw)
    if a.json:
        print(json.dumps(s))
    else:
        print(f"{s['task']}: {s['demos']} demos, {s['failures']} failures "
              f"(success rate {s['success_rate']:.3f}), {s['steps']} steps in {s['seconds']} s")


if __name__ == "__main__":
    main()
