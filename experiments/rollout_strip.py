"""An image strip of a trained policy on one scene and on its rotated twin (the README's picture).

    python3 -m experiments.rollout_strip --run runs/main-grounded-s0 --scene-seed 1000003 \\
        --rotation 90 --out docs/results/rollout-strip.png

Two rows -- the scene unrotated, then the same scene rotated by ``--rotation`` degrees
(``reset(options={"rotation": theta})``: exactly the rotated state) -- of ``--frames`` frames each,
evenly spaced from the reset frame to the last step, rendered from the env's top camera at
``--size`` px; each row says its outcome (success at step t / failure after T steps, and a green
or red border on its last frame), the instruction heads the strip.  The episodes are the seeded
rollout of ``sim.rollout`` (scene seed ``--scene-seed`` as the first episode of ``seed_base =
--scene-seed``; flow noise from ``(--seed, scene seed, prediction index)``), so scene
``EVAL_SEED_BASE + i`` unrotated is episode ``i`` of ``eval.py success`` with the same ``--seed``.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python3 -m experiments.rollout_strip", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="training run directory (or policy directory)")
    ap.add_argument("--scene-seed", type=int, default=1_000_003, help="scene seed of both rows (default 1000003)")
    ap.add_argument("--rotation", type=float, default=90.0, help="rotation of the second row, degrees (default 90)")
    ap.add_argument("--task", default=None, help="task (default: the run's first)")
    ap.add_argument("--frames", type=int, default=6, help="frames per row, 2..16 (default 6)")
    ap.add_argument("--size", type=int, default=160, help="frame side in px, 32..512 (default 160)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the policy's flow noise (default 0)")
    ap.add_argument("--out", required=True, help="PNG to write (atomically)")
    return ap


def check_args(ap: argparse.ArgumentParser, a) -> None:
    """Every flag checked before any work (exit 2 naming the flag)."""
    if a.scene_seed < 0:
        ap.error(f"--scene-seed must be >= 0, got {a.scene_seed}")
    if a.seed < 0:
        ap.error(f"--seed must be >= 0, got {a.seed}")
    if not math.isfinite(a.rotation):
        ap.error(f"--rotation must be a finite number of degrees, got {a.rotation}")
    if not 2 <= a.frames <= 16:
        ap.error(f"--frames must be in 2..16, got {a.frames}")
    if not 32 <= a.size <= 512:
        ap.error(f"--size must be in 32..512, got {a.size}")
    out = Path(a.out)
    if out.suffix.lower() != ".png":
        ap.error(f"--out must name a .png file, got {a.out}")
    if out.is_dir():
        ap.error(f"--out {a.out} is a directory")
    for parent in out.parents:
        if parent.exists() and not parent.is_dir():
            ap.error(f"--out {a.out}: {parent} is not a directory")
    if a.task is not None:
        import sim
        try:
            sim.task_spec(a.task)
        except ValueError as e:
            ap.error(f"--task: {e}")


def pick(n: int, k: int) -> list[int]:
    """``k`` indices evenly spaced over ``0 .. n - 1`` (first and last included; fewer if n < k)."""
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, k)})


def strip_row(frames: list, length: int, success: bool, k: int, label: str) -> np.ndarray:
    """One row ``(BAND + size + BAND, k * size, 3)`` uint8: ``k`` of an episode's frames (reset
    frame + one per step, each (size, size, 3) uint8), captioned with their step, the last in the
    outcome's colour, under a band ``label: outcome``."""
    from sim.video import FAILURE_RGB, SUCCESS_RGB, annotate, outcome_text
    idx = pick(len(frames), k)
    tiles = [annotate(frames[t], (), [f"step {t}"], (SUCCESS_RGB if success else FAILURE_RGB) if t == idx[-1] else None)
             for t in idx]
    row = np.concatenate(tiles, axis=1)
    return annotate(row, [f"{label}: {outcome_text(success, length)}"])


def main(argv=None) -> Path:
    ap = _parser()
    a = ap.parse_args(argv)
    check_args(ap, a)
    import safeio
    import sim
    from models.training import policy_of_run
    from PIL import Image
    from sim.env import run_scene_kwargs
    from sim.rollout import run_episodes
    from sim.video import annotate

    try:
        pol = policy_of_run(a.run)
    except (OSError, ValueError) as e:
        raise SystemExit(f"cannot load the policy of {a.run}: {e}")
    rc = pol.run_config.get("run", {})
    task = sim.task_spec(a.task or str(rc.get("tasks", "place")).split(",")[0]).name
    rows, instr = [], None
    for deg, label in ((0.0, "unrotated"), (a.rotation, f"rotated {a.rotation:g} deg")):
        r = run_episodes(pol, task, 1, seed=a.seed, seed_base=a.scene_seed, workers=1, rotation=math.radians(deg),
                         env_kwargs=run_scene_kwargs(rc, narrow=False), render_episodes=1, render_size=a.size)
        ep, rec = r["per_episode"][0], r["renders"][a.scene_seed]
        instr = rec["instruction"]
        rows.append(strip_row(rec["frames"], ep["length"], ep["success"], a.frames, label))
        print(f"{label}: {'success' if ep['success'] else 'failure'}, {ep['length']} steps")
    width = max(x.shape[1] for x in rows)
    rows = [np.pad(x, ((0, 0), (0, width - x.shape[1]), (0, 0))) for x in rows]
    head = f"{Path(a.run).name} on {task}, scene seed {a.scene_seed}, noise seed {a.seed}: \"{instr}\""
    img = annotate(np.concatenate(rows, axis=0), [head])
    out = Path(a.out)
    safeio.atomic_write(out, lambda p: Image.fromarray(img).save(p, format="PNG", optimize=True))
    print(f"wrote {out} ({img.shape[1]}x{img.shape[0]} px, {out.stat().st_size // 1024} KB)")
    return out


if __name__ == "__main__":
    main()
