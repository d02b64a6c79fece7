"""Benchmark the tabletop simulator; prints one JSON object.

    python3 -m bench.bench_sim --seeds 100 [--steps 300] [--num-envs 2] [--skip-experts]

Reports: single-process env steps/s (random actions, two 64 px renders per step),
AsyncVectorEnv steps/s (total env steps over all workers), expert success rate per task over
``--seeds`` seeds (seeds 1_000_000 + i, the evaluation range), and the rendering symmetry
figures: mean |difference| (0-255) between the top image of a scene rotated by 90 degrees and
``np.rot90`` of the original (plus the wrist image, which should not change), and for 45 degrees
against a bilinear rotation of the original image (inside the inscribed circle, where the
rotated frame has content).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

import sim


def bilinear_rotate(img: np.ndarray, theta: float) -> np.ndarray:
    """Rotate an (H, W, C) image CCW (as displayed) by theta about its centre, bilinear."""
    H, W = img.shape[:2]
    c = np.array([(W - 1) / 2, (H - 1) / 2])
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float64)
    # output pixel (col, row) -> world-like coords (u right, v up) -> rotate back by -theta
    u, v = cols - c[0], c[1] - rows
    ct, st = math.cos(-theta), math.sin(-theta)
    us, vs = ct * u - st * v, st * u + ct * v
    sc, sr = us + c[0], c[1] - vs
    c0, r0 = np.floor(sc).astype(int), np.floor(sr).astype(int)
    fc, fr = sc - c0, sr - r0
    f = img.astype(np.float64)
    out = np.zeros_like(f)
    for dr in (0, 1):
        for dc in (0, 1):
            rr, cc = np.clip(r0 + dr, 0, H - 1), np.clip(c0 + dc, 0, W - 1)
            w = (fr if dr else 1 - fr) * (fc if dc else 1 - fc)
            out += w[..., None] * f[rr, cc]
    return out


def symmetry(n_seeds: int = 10, size: int = 64) -> dict:
    res = {}
    yy, xx = np.mgrid[0:size, 0:size]
    cen = (size - 1) / 2
    disk = (xx - cen) ** 2 + (yy - cen) ** 2 <= (size / 2 - 1) ** 2
    for task in sim.TASK_SPECS:
        env = sim.TabletopEnv(task, image_size=size)
        d90, w90, d45, w45, d45_rand = [], [], [], [], []
        for s in range(n_seeds):
            o0, _ = env.reset(seed=s)
            o90, _ = env.reset(seed=s, options={"rotation": math.pi / 2})
            o45, _ = env.reset(seed=s, options={"rotation": math.pi / 4})
            a = o0["top"].astype(np.float64)
            d90.append(np.abs(np.rot90(a, 1, axes=(0, 1)) - o90["top"]).mean())
            w90.append(np.abs(o0["wrist"].astype(float) - o90["wrist"]).mean())
            w45.append(np.abs(o0["wrist"].astype(float) - o45["wrist"]).mean())
            d45.append(np.abs(bilinear_rotate(a, math.pi / 4) - o45["top"])[disk].mean())
            o_other, _ = env.reset(seed=s + 1000)
            d45_rand.append(np.abs(a - o_other["top"])[disk].mean())
        res[task] = {"top_90_mad": float(np.mean(d90)), "wrist_90_mad": float(np.mean(w90)),
                     "top_45_vs_bilinear_mad": float(np.mean(d45)),
                     "wrist_45_mad": float(np.mean(w45)),
                     "reference_unrelated_scenes_mad": float(np.mean(d45_rand))}
    return res


def single_speed(steps: int) -> float:
    env = sim.TabletopEnv("pick_place")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, te, tr, _ = env.step(env.action_space.sample() * 0 + rng.uniform(
            env.action_space.low, env.action_space.high).astype(np.float32))
        if te or tr:
            env.reset()
    return steps / (time.perf_counter() - t)


def vector_speed(steps: int, n: int) -> float:
    envs = sim.make_vec_env("pick_place", n)
    envs.reset(seed=list(range(n)))
    rng = np.random.default_rng(0)
    lo, hi = envs.single_action_space.low, envs.single_action_space.high
    envs.step(rng.uniform(lo, hi, size=(n, len(lo))).astype(np.float32))  # warm up
    t = time.perf_counter()
    for _ in range(steps // n):
        _, _, te, tr, _ = envs.step(rng.uniform(lo, hi, size=(n, len(lo))).astype(np.float32))
        if (te | tr).any():  # make_vec_env does not autoreset: reset the ended envs, as single_speed does
            envs.reset(options={"reset_mask": te | tr})
    dt = time.perf_counter() - t
    envs.close()
    return (steps // n) * n / dt


def experts(n_seeds: int) -> dict:
    out = {}
    for task in sim.TASK_SPECS:
        env = sim.TabletopEnv(task)
        t = time.perf_counter()
        eps = [sim.run_episode(env, sim.EVAL_SEED_BASE + i, record=False) for i in range(n_seeds)]
        dt = time.perf_counter() - t
        L = [e["length"] for e in eps]
        out[task] = {"seeds": n_seeds, "success_rate": float(np.mean([e["success"] for e in eps])),
                     "physics_errors": int(sum(e["physics_error"] for e in eps)),
                     "mean_length": float(np.mean(L)), "max_length": int(max(L)),
                     "steps_per_second_with_expert": sum(L) / dt,
                     "failed_seeds": [e["seed"] for e in eps if not e["success"]][:20]}
    return out


def main():
    p = argparse.ArgumentParser(prog="python3 -m bench.bench_sim")
    p.add_argument("--seeds", type=int, default=100, help="expert seeds per task")
    p.add_argument("--steps", type=int, default=300, help="steps for the speed measurements")
    p.add_argument("--num-envs", type=int, default=2)
    p.add_argument("--sym-seeds", type=int, default=10)
    p.add_argument("--skip-experts", action="store_true")
    a = p.parse_args()
    res = {"mujoco_gl": os.environ.get("MUJOCO_GL"), "image_size": 64,
           "single_env_steps_per_s": single_speed(a.steps),
           f"async_vector_env_{a.num_envs}_steps_per_s": vector_speed(a.steps, a.num_envs),
           "symmetry": symmetry(a.sym_seeds)}
    if not a.skip_experts:
        res["experts"] = experts(a.seeds)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
