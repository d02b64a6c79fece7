"""Collect scripted-expert demonstrations in parallel.

    python -m sim.collect --task pick_place --episodes 100 --out data/pick_place [--json]

Runs the expert on seeds ``--seed-start .. --seed-start + episodes - 1`` (training seeds must
stay below ``sim.EVAL_SEED_BASE``), keeps successful episodes as demos and records failed seeds
in the index. Re-running the same command on the same ``--out`` resumes: seeds already in the
index are skipped (also after a kill: what the index names is intact, see ``sim.data``).
``--out`` must be new, empty or a dataset of this tool; a directory holding anything else is
refused and nothing in it is deleted. ``--json`` prints a summary object (task, episodes,
demos, failures, success_rate, steps, seconds, steps_per_second, out, leftover_files).
Every argument is checked before anything is collected; bad ones exit with status 2, a failed
write (e.g. disk full) with status 1.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import numbers
import os
import sys
import time

_ENV = None
_INIT_ERROR = None
from .scene import IMAGE_SIZE  # noqa: E402  (light: no MuJoCo)

MAX_IMAGE_SIZE = 480   # MuJoCo's default offscreen framebuffer height (the scene does not enlarge it)
MIN_IMAGE_SIZE = 8
MAX_WORKERS = 256
ENV_KWARGS = ("sector", "yaw_range", "start_radius", "max_steps", "rotation")
_FLAGS = {"sector": "--sector", "yaw_range": "--yaw-range", "start_radius": "--start-radius"}


# ----------------------------------------------------------------------------- argument checks


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


def _int_arg(name, flag, v, lo, hi=None):
    if not _is_int(v) or v < lo or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ValueError(f"{name} ({flag}) must be an integer {rng}, got {v!r}")
    return int(v)


def _range_arg(name, flag, v, full, unit):
    """(lo, hi) with lo < hi, finite, at most one full turn ``full`` wide."""
    try:
        lo, hi = v
    except (TypeError, ValueError):
        raise ValueError(f"{name} ({flag}) must be two numbers LO HI ({unit}), got {v!r}") from None
    if not (_is_real(lo) and _is_real(hi)) or not lo < hi or hi - lo > full * (1 + 1e-9):
        raise ValueError(f"{name} ({flag}) must be two finite numbers LO < HI ({unit}) at most "
                         f"{full:g} apart, got {list(v)!r}")
    return [float(lo), float(hi)]


def check_env_kwargs(env_kwargs) -> dict:
    """Validated, JSON-ready copy of the ``TabletopEnv`` kwargs a collection records
    (``sector``/``yaw_range`` in radians, ``start_radius`` in metres)."""
    from . import scene as S
    kw = dict(env_kwargs or {})
    unknown = sorted(set(kw) - set(ENV_KWARGS))
    if unknown:
        raise ValueError(f"env_kwargs: unknown keys {unknown}; allowed: {list(ENV_KWARGS)}")
    out = {}
    for k, v in kw.items():
        if k in ("sector", "yaw_range"):
            out[k] = _range_arg(f"env_kwargs[{k!r}]", _FLAGS[k], v, 2 * math.pi, "radians here; degrees on the command line")
        elif k == "start_radius":
            if not _is_real(v) or not 0.0 <= v <= S.WORKSPACE_RADIUS:
                raise ValueError(f"start_radius (--start-radius) must be a number of metres in "
                                 f"[0, {S.WORKSPACE_RADIUS}] (the workspace disk), got {v!r}")
            out[k] = float(v)
        elif k == "max_steps":
            out[k] = _int_arg("env_kwargs['max_steps']", "max_steps", v, 1, 100_000)
        else:  # rotation
            if not _is_real(v):
                raise ValueError(f"env_kwargs['rotation'] must be a finite number (radians), got {v!r}")
            out[k] = float(v)
    return out


def check_collect_args(task, episodes, control="relative", image_size=IMAGE_SIZE, workers=None,
                       seed_start=0, episodes_per_shard=25, env_kwargs=None):
    """Check every argument of :func:`collect`; returns ``(task spec, env_kwargs as recorded)``.
    Raises ``ValueError`` naming the argument (and its command-line flag), the value and what
    is allowed."""
    from .env import ACTION_REPS, EVAL_SEED_BASE, START_RADIUS, task_spec
    try:
        spec = task_spec(task)
    except ValueError as e:
        raise ValueError(f"task (--task): {e}") from None
    if control not in ACTION_REPS:
        raise ValueError(f"control (--control) must be one of {list(ACTION_REPS)}, got {control!r}")
    _int_arg("episodes", "--episodes", episodes, 1)
    _int_arg("image_size", "--image-size", image_size, MIN_IMAGE_SIZE, MAX_IMAGE_SIZE)
    if workers is not None:
        _int_arg("workers", "--workers", workers, 1, MAX_WORKERS)
    _int_arg("seed_start", "--seed-start", seed_start, 0)
    _int_arg("episodes_per_shard", "--episodes-per-shard", episodes_per_shard, 1)
    if seed_start + episodes > EVAL_SEED_BASE:
        raise ValueError(f"demo seeds must lie in [0, {EVAL_SEED_BASE}) (--seed-start, --episodes); "
                         f"got [{seed_start}, {seed_start + episodes})")
    kw = check_env_kwargs(env_kwargs)
    kw.setdefault("start_radius", START_RADIUS)  # recorded explicitly: its default changed once
    return spec, kw


# ----------------------------------------------------------------------------- workers


_EXPERT_KW: dict = {}  # this process's sim.experts.run_episode options (recovery, yaw_rate)


def _init(task, control, image_size, env_kwargs=None, recovery=False, yaw_rate=None):
    """Create this process's env.  An exception here is kept and raised by the first
    :func:`_run` (a raising Pool initializer would make multiprocessing respawn workers forever)."""
    global _ENV, _INIT_ERROR, _EXPERT_KW
    os.environ.setdefault("MUJOCO_GL", "egl")
    _close_env()
    _EXPERT_KW = {"recovery": bool(recovery), "yaw_rate": yaw_rate}
    try:
        from .env import TabletopEnv
        _ENV = TabletopEnv(task, control=control, image_size=image_size, **(env_kwargs or {}))
    except Exception as e:
        _INIT_ERROR = f"{type(e).__name__}: {e}"


def _close_env():
    global _ENV, _INIT_ERROR
    if _ENV is not None:
        _ENV.close()
    _ENV, _INIT_ERROR = None, None


def _run(seed):
    from .experts import run_episode
    if _ENV is None:
        raise RuntimeError(f"the collection worker could not create its env: {_INIT_ERROR or 'not initialised'}")
    return run_episode(_ENV, seed, **_EXPERT_KW)


# ----------------------------------------------------------------------------- collection


def _progress_bar(total: int, desc: str, enabled: bool = True, **kw):
    """A tqdm bar on stderr (``None`` when disabled or tqdm is not installed)."""
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm comes with the app extra
        return None
    return tqdm(total=total, desc=desc, file=sys.stderr, **kw)


def _finish_collection(pool, ok: bool, bar, writer) -> None:
    """Shut the workers down (``terminate`` unless ``ok``), close this process's env and the bar;
    after a failure, flush the finished episodes (an error of this flush is only printed, so it
    never hides the one that is propagating)."""
    if pool is not None:
        if ok:
            pool.close()
        else:
            pool.terminate()
        pool.join()
    _close_env()
    if bar is not None:
        bar.close()
    if not ok and not writer.write_failed:
        # interrupted (Ctrl-C, a failing episode): keep the finished episodes, but never
        # let an error of this flush hide the one that is propagating
        try:
            writer.flush()
        except Exception as e:  # pragma: no cover
            print(f"sim.collect: could not save the buffered episodes: {e}", file=sys.stderr)


def _collect_seeds(writer, todo: list, workers: int, task: str, control: str, image_size: int,
                   env_kwargs: dict, progress: bool, recovery: bool = False, yaw_rate=None) -> int:
    """Run the expert on the seeds ``todo`` (in this process when ``workers == 1`` or there is
    at most one seed, else in a spawn pool) and add every episode to ``writer``; returns the
    number of env steps taken."""
    steps = succ = fail = 0
    bar = _progress_bar(len(todo), f"collect {task}", progress)
    pool = None
    ok = False
    try:
        if workers == 1 or len(todo) <= 1:
            _init(task, control, image_size, env_kwargs, recovery, yaw_rate)
            it = map(_run, todo)
        else:
            pool = mp.get_context("spawn").Pool(workers, initializer=_init,
                                                initargs=(task, control, image_size, env_kwargs, recovery,
                                                          yaw_rate))
            it = pool.imap(_run, todo, chunksize=1)
        for ep in it:
            writer.add(ep)
            steps += ep["length"]
            succ += ep["success"]
            fail += not ep["success"]
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{succ}/{succ + fail}")
        ok = True
    finally:
        _finish_collection(pool, ok, bar, writer)
    return steps


def _collect_summary(idx: dict, task: str, new_episodes: int, steps: int, dt: float, control: str,
                     image_size: int, out, leftovers: list) -> dict:
    """The summary dict of :func:`collect` from the dataset index ``idx`` after the run."""
    n_total = len(idx["episodes"]) + len(idx["failed_seeds"])
    return {"task": task, "episodes": n_total, "new_episodes": new_episodes,
            "demos": len(idx["episodes"]), "failures": len(idx["failed_seeds"]),
            "success_rate": (len(idx["episodes"]) / n_total) if n_total else 0.0,
            "steps": steps, "seconds": round(dt, 3),
            "steps_per_second": round(steps / dt, 1) if dt > 0 else 0.0,
            "control": control, "image_size": image_size, "out": str(out),
            "leftover_files": leftovers}


def collect(task, episodes, out, control="relative", image_size=IMAGE_SIZE, workers=None,
            seed_start=0, episodes_per_shard=25, progress=True, env_kwargs=None, recovery=False,
            yaw_rate=None) -> dict:
    """Collect demos into ``out``; returns the summary dict (see module docstring).

    ``env_kwargs`` go to ``TabletopEnv`` (e.g. ``sector``/``yaw_range`` for a narrow
    training distribution) and are recorded in the index; resuming with different
    ones is refused.  Every argument is checked (``ValueError``) and ``out`` inspected
    (``sim.data.DatasetError`` for a directory that is not a dataset of ours, or one collected
    with other settings) before anything is created or collected.  A failing write raises
    ``OSError`` naming the file (for disk full: "disk full ..."); what was committed stays.
    ``recovery=True`` collects *recovery demonstrations* instead (``sim.experts.run_episode``:
    a deliberate first miss, only the regrasp recorded); recorded in the index, so a dataset is
    never resumed with the other kind.  ``yaw_rate`` (radians per step, None = the env's
    ``MAX_DYAW``): the experts' largest yaw turn per step (``sim.experts.Expert``), recorded in
    the index likewise."""
    if not isinstance(recovery, bool):
        raise ValueError(f"recovery must be True or False, got {recovery!r}")
    if yaw_rate is not None:
        from .experts import check_yaw_rate
        yaw_rate = check_yaw_rate(yaw_rate)
    from .data import DemoWriter, check_resumable, inspect_dir
    from .env import CONTROL_HZ, TabletopEnv
    spec, env_kwargs = check_collect_args(task, episodes, control, image_size, workers,
                                          seed_start, episodes_per_shard, env_kwargs)
    index, _ = inspect_dir(out)
    if index is not None:
        check_resumable(out, index, spec.name, control, image_size, env_kwargs, recovery, yaw_rate)
    # anything else the env refuses shows here, before a worker starts
    TabletopEnv(spec.name, control=control, image_size=image_size, **env_kwargs).close()
    writer = DemoWriter(out, spec.name, control, image_size, CONTROL_HZ, episodes_per_shard,
                        env_kwargs=env_kwargs, recovery=recovery, yaw_rate=yaw_rate)
    try:
        done = writer.done_seeds
        todo = [s for s in range(seed_start, seed_start + episodes) if s not in done]
        workers = workers or max(1, min(len(os.sched_getaffinity(0)), 8))
        t0 = time.time()
        steps = _collect_seeds(writer, todo, workers, spec.name, control, image_size, env_kwargs, progress, recovery,
                               yaw_rate)
        writer.flush()
        leftovers = writer.leftover_files()
    finally:
        writer.close()
    return _collect_summary(writer.index, spec.name, len(todo), steps, time.time() - t0, control, image_size,
                            out, leftovers)


def _check_heights(heights) -> tuple:
    """``(lo, hi)`` metres of the gripper heights of :func:`scene_frames`, checked against the
    gripper's range ``[sim.scene.Z_MIN, sim.scene.Z_MAX]``."""
    from . import scene as S
    try:
        h_lo, h_hi = heights
    except (TypeError, ValueError):
        raise ValueError(f"heights must be two numbers (lo, hi) in metres, got {heights!r}") from None
    if not (_is_real(h_lo) and _is_real(h_hi) and S.Z_MIN <= h_lo <= h_hi <= S.Z_MAX):
        raise ValueError(f"heights must be (lo, hi) with {S.Z_MIN} <= lo <= hi <= {S.Z_MAX} m "
                         f"(the gripper's range), got {heights!r}")
    return h_lo, h_hi


def _render_scenes(env, seeds, rng, h_lo: float, h_hi: float, bar) -> dict:
    """Reset ``env`` to each seed and render it with the gripper at a random point of the
    sector's part of the workspace disk (uniform in area) at a random height in [h_lo, h_hi];
    returns lists per key: ``top``/``wrist`` (H, W, 3), ``state`` (6,), ``focus_xy`` (2, 2),
    ``focus_axis`` (2, 2) (:func:`sim.data.focus_axis`, NaN rows where undefined), ``instruction``."""
    import numpy as np
    from . import scene as S
    from .data import focus_axis
    out = {k: [] for k in ("top", "wrist", "state", "focus_xy", "focus_axis", "instruction")}
    for s in seeds:
        env.reset(seed=s)
        r = S.WORKSPACE_RADIUS * math.sqrt(rng.uniform())
        a = rng.uniform(*env.sector)
        z = rng.uniform(h_lo, h_hi)
        obs = env.place_gripper([r * math.cos(a), r * math.sin(a), z])
        for k in ("top", "wrist", "state", "instruction"):
            out[k].append(obs[k])
        out["focus_xy"].append(env.focus_xy())
        yaw = np.asarray(env.object_poses()[1], np.float32)[None]
        out["focus_axis"].append(focus_axis(yaw, [env.task], np.zeros(1, np.int64))[0])
        if bar is not None:
            bar.update(1)
    return out


def scene_frames(task, n, seed_start=500_000, image_size=IMAGE_SIZE, env_kwargs=None, heights=(0.06, 0.20),
                 seed=0, progress: bool = True) -> dict:
    """Single-frame scenes for backbone pretraining: reset ``n`` scenes and render them with the
    gripper at a random point of the workspace disk and a random height in ``heights``.

    In demonstrations the gripper sits on the object to move in most frames, so a grounding
    loss on demo frames is minimised by locating the *gripper*; these frames decouple the two.
    Seeds ``seed_start .. seed_start + n - 1`` must be training seeds (below
    ``sim.EVAL_SEED_BASE``; keep them disjoint from the demonstrations').  ``env_kwargs`` (e.g.
    a narrow ``sector``) go to ``TabletopEnv``; the gripper xy is drawn uniformly in the
    sector's part of the workspace disk.  ``heights`` (metres) must lie in the gripper's range
    ``[sim.scene.Z_MIN, sim.scene.Z_MAX]``.  ``progress``: a tqdm bar over the scenes on stderr
    and a one-line summary there at the end.

    Returns the layout of ``DemoDataset.frames()`` that :func:`models.pretrain.pretrain_backbone`
    reads: ``top``/``wrist`` (n, H, W, 3) uint8, ``state`` (n, 6) float32, ``focus_xy``
    (n, 2, 2) float32 (rows rho_1), ``focus_axis`` (n, 2, 2) float32 (rows rho_2, NaN where the
    object has no long axis), ``instruction`` (n strings).
    """
    import numpy as np
    from .env import EVAL_SEED_BASE, TabletopEnv
    if not _is_int(n) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    if not _is_int(seed_start) or seed_start < 0 or seed_start + n > EVAL_SEED_BASE:
        raise ValueError(f"scene seeds must lie in [0, {EVAL_SEED_BASE}); got seed_start={seed_start!r}, n={n}")
    _int_arg("image_size", "image_size", image_size, MIN_IMAGE_SIZE, MAX_IMAGE_SIZE)
    h_lo, h_hi = _check_heights(heights)
    kw = check_env_kwargs(env_kwargs)
    kw["start_radius"] = 0.0
    env = TabletopEnv(task, image_size=image_size, **kw)
    rng = np.random.default_rng(seed)
    t0, bar = time.time(), _progress_bar(n, f"render {env.task}", progress, unit="scene")
    try:
        out = _render_scenes(env, range(seed_start, seed_start + n), rng, h_lo, h_hi, bar)
    finally:
        env.close()
        if bar is not None:
            bar.close()
    if bar is not None:
        print(f"rendered {n} scenes in {time.time() - t0:.1f} s", file=sys.stderr)
    res = {k: np.stack(v) for k, v in out.items() if k != "instruction"}
    res["instruction"] = out["instruction"]
    return res


def pretraining_frames(dataset, scenes: int = 3000, seed: int = 0, seed_start: int = 500_000) -> dict:
    """The pretraining frames: every frame of ``dataset`` (a ``sim.data.DemoDataset``) plus, per
    task in it, ``scenes`` single-frame full-circle scenes with the gripper anywhere in the
    workspace (``sim.collect.scene_frames``, seeds ``seed_start + 100000 * i``).  Layout of
    :func:`models.pretrain.pretrain_backbone`'s ``frames`` (``instruction`` per frame)."""
    import numpy as np
    parts = {"top": [dataset.top], "wrist": [dataset.wrist], "state": [dataset.state], "focus_xy": [dataset.focus_xy],
             "focus_axis": [dataset.focus_axis]}
    instr = [dataset.instructions[int(e)] for e in dataset.frame_episode]
    for i, t in enumerate(sorted(set(dataset.tasks)) if scenes > 0 else []):
        sf = scene_frames(t, scenes, seed_start=seed_start + 100_000 * i, image_size=int(dataset.top.shape[1]), seed=seed)
        for k in parts:
            parts[k].append(sf[k])
        instr += sf["instruction"]
    frames = {k: np.concatenate(v) for k, v in parts.items()}
    frames["instruction"] = instr
    from .scene import TOP_HALF_WIDTH
    frames["half_width"] = TOP_HALF_WIDTH  # the top camera's half-width at table height (metres)
    return frames


def narrow_kwargs(sector_deg=None, yaw_range_deg=None) -> dict:
    """Env kwargs for a restricted scene distribution, from angles in degrees (each range two
    finite numbers LO < HI at most 360 apart)."""
    kw = {}
    if sector_deg is not None:
        kw["sector"] = [math.radians(x) for x in _range_arg("sector_deg", "--sector", sector_deg, 360.0, "degrees")]
    if yaw_range_deg is not None:
        kw["yaw_range"] = [math.radians(x)
                           for x in _range_arg("yaw_range_deg", "--yaw-range", yaw_range_deg, 360.0, "degrees")]
    return kw


# ----------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    from . import scene as S
    from .env import START_RADIUS
    p = argparse.ArgumentParser(prog="python -m sim.collect", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True,
                   help="task short name (place, pick_place, stack, align) or gymnasium id (required)")
    p.add_argument("--episodes", type=int, required=True,
                   help="number of seeds to run, >= 1 (required)")
    p.add_argument("--out", required=True,
                   help="dataset directory: new, empty or a dataset of this tool to resume (required)")
    p.add_argument("--control", default="relative", choices=["relative", "absolute"],
                   help="action parameterisation executed by the expert (default: %(default)s)")
    p.add_argument("--image-size", type=int, default=IMAGE_SIZE,
                   help=f"side of the square top and wrist images in pixels, {MIN_IMAGE_SIZE}.."
                        f"{MAX_IMAGE_SIZE} (default: %(default)s)")
    p.add_argument("--workers", type=int, default=None,
                   help=f"worker processes, 1..{MAX_WORKERS} (default: the usable CPUs, at most 8)")
    p.add_argument("--seed-start", type=int, default=0,
                   help="first seed, >= 0; seeds stay below sim.EVAL_SEED_BASE (default: %(default)s)")
    p.add_argument("--episodes-per-shard", type=int, default=25,
                   help="successful episodes per shard file, >= 1 (default: %(default)s)")
    p.add_argument("--sector", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="degrees, LO < HI at most 360 apart: sample object positions in this angular "
                        "sector, for narrow training (default: the full circle)")
    p.add_argument("--yaw-range", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="degrees, LO < HI at most 360 apart: sample object yaws in this range "
                        "(default: the full circle)")
    p.add_argument("--start-radius", type=float, default=None,
                   help=f"metres, in [0, {S.WORKSPACE_RADIUS}]: the gripper starts above a random point "
                        f"of this disk (default: sim.env.START_RADIUS = {START_RADIUS})")
    p.add_argument("--recovery", action="store_true",
                   help="collect recovery demonstrations (a deliberate first miss; only the regrasp "
                        "is recorded: sim.experts.run_episode; default: ordinary demonstrations)")
    p.add_argument("--yaw-rate", type=float, default=None,
                   help="radians per step in (0, sim.env.MAX_DYAW]: the experts' largest yaw turn per step "
                        "(default: MAX_DYAW, the env's limit)")
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary on stdout (default: a one-line text summary)")
    return p


def main(argv=None):
    from .data import DatasetError, check_resumable, inspect_dir
    p = build_parser()
    a = p.parse_args(argv)
    try:  # every check before anything is created or collected; argparse reports them
        kw = narrow_kwargs(a.sector, a.yaw_range)
        if a.start_radius is not None:
            kw["start_radius"] = a.start_radius
        spec, rec = check_collect_args(a.task, a.episodes, a.control, a.image_size, a.workers,
                                       a.seed_start, a.episodes_per_shard, kw)
        if a.yaw_rate is not None:
            from .experts import check_yaw_rate
            check_yaw_rate(a.yaw_rate)
        index, _ = inspect_dir(a.out)
        if index is not None:
            check_resumable(a.out, index, spec.name, a.control, a.image_size, rec, a.recovery, a.yaw_rate)
    except (ValueError, DatasetError) as e:
        p.error(str(e))
    try:
        s = collect(a.task, a.episodes, a.out, a.control, a.image_size, a.workers, a.seed_start,
                    a.episodes_per_shard, progress=True, env_kwargs=kw, recovery=a.recovery, yaw_rate=a.yaw_rate)
    except OSError as e:  # a failed write (disk full, ...) or a corrupted dataset file
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        raise SystemExit(1)
    if s["leftover_files"]:
        print(f"{p.prog}: note: {a.out} holds files an interrupted earlier run left and this run did "
              f"not write: {', '.join(s['leftover_files'])} (ignored by readers; delete them when no "
              f"collection is running)", file=sys.stderr)
    if a.json:
        print(json.dumps(s))
    else:
        print(f"{s['task']}: {s['demos']} demos, {s['failures']} failures "
              f"(success rate {s['success_rate']:.3f}), {s['steps']} steps in {s['seconds']} s")


if __name__ == "__main__":
    main()
