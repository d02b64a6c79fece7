"""Training step of this checkout's policies against another commit's, timed interleaved in one
process (issue 19): the old ``models`` package is imported from a checkout of that commit (e.g.
``git worktree add /tmp/step-old <rev>``) under the name ``models_old``, on this checkout's
``cyclic``, so only the policy code differs.

    git worktree add /tmp/step-old HEAD~3
    python3 -m bench.bench_step_vs_old --old /tmp/step-old            # about 4 min on 2 threads
    python3 -m bench.bench_step_vs_old --old /tmp/step-old --quick    # smoke run

Every timed policy is built with the same seed on both sides (the new side's weights are
copied into the old one, so the state_dict keys must match), and both sides first run one
step on the same batch and torch seed: the JSON line ``check`` gives the largest loss and
gradient differences (float round-off only).  Then one optimiser step per policy (forward
with ``noise_samples`` draws, backward, AdamW; cached ``encode_frames`` features, batch 64),
round-robin over all policies for ``--rounds`` rounds; medians (``--clock cpu``: CPU seconds of
the process, for a machine whose cores other jobs take).  Configurations: ``default``
(train.py's defaults: EquiVLA C_8, grounding="fused", absolute control) and ``recipe`` (the
four-task recipe: also axis_aux, axis_hint, yaw_relative); EquiActor and the baseline with
the same options.  JSON lines: ``check``, ``train`` (s per step per side, new/old), and
``summary`` with EquiVLA new/old, EquiVLA/EquiActor and EquiVLA/baseline (new code).
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import statistics
import sys
import time

import numpy as np
import torch

BACKBONE = "checkpoints/backbone-scenes.safetensors"
RECIPES = {"default": {}, "recipe": dict(axis_aux=True, axis_hint=True, yaw_relative=True)}


def import_old(path: str):
    """``<path>/models`` imported as the package ``models_old`` (its modules see each other by
    relative import; ``cyclic``, ``safeio`` are this checkout's)."""
    pkg = os.path.join(os.path.abspath(path), "models")
    spec = importlib.util.spec_from_file_location("models_old", os.path.join(pkg, "__init__.py"),
                                                  submodule_search_locations=[pkg])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["models_old"] = mod
    spec.loader.exec_module(mod)
    return importlib.import_module("models_old.policy")


def _fit(p, recipe: str):
    g = np.random.default_rng(0)  # cost does not depend on the statistics
    st = g.normal(size=(256, p.state_dim)).astype(np.float32) * 0.1
    ac = g.normal(size=(256, p.action_dim)).astype(np.float32) * 0.02
    if RECIPES[recipe].get("yaw_relative"):  # unit yaw entries, as the normaliser then needs
        ac[:, 3], ac[:, 4] = 1.0, 0.0
    p.fit_normalizer(st, ac)
    return p.train()


def build_pair(new_mod, old_mod, bb, variant, u, recipe, **kw):
    torch.manual_seed(0)
    pn = _fit(new_mod.build_policy(variant, u, backbone=bb, **RECIPES[recipe], **kw), recipe)
    po = _fit(old_mod.build_policy(variant, u, backbone=bb, **RECIPES[recipe], **kw), recipe)
    po.load_state_dict(pn.state_dict())  # same weights (and the same keys) on both sides
    return pn, po


def make_batch(p, B, seed):
    """A training batch of ``B`` random observations with the cached backbone features and every
    auxiliary target the recipe reads (focus_xy, focus_axis with some NaN rows, action_pad)."""
    gen = torch.Generator().manual_seed(seed)
    size, H, A = p.backbone.image_size, p.config.horizon, p.action_dim
    top = torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=gen)
    wrist = torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=gen)
    state = torch.randn(B, p.state_dim, generator=gen) * 0.2
    actions = torch.randn(B, H, A, generator=gen) * 0.02
    if p.config.control == "absolute":  # unit yaw (cos, sin) entries
        ang = torch.rand(B, H, generator=gen) * 2 * torch.pi
        actions[..., 3], actions[..., 4] = ang.cos(), ang.sin()
    axis = torch.randn(B, 2, 2, generator=gen)
    axis[::3, 1] = float("nan")
    pad = torch.zeros(B, H, dtype=torch.bool)
    pad[::4, H // 2:] = True
    words = ["put the red block on the blue pad", "stack the green block on the yellow block", "align the bar"]
    with torch.no_grad():
        feats = p.encode_frames(top, wrist)
    return dict(features=feats, state=state, actions=actions, action_pad=pad,
                instruction=[words[i % 3] for i in range(B)],
                focus_xy=torch.randn(B, 2, 2, generator=gen) * 0.1, focus_axis=axis)


def loss_and_grads(p, batch, n, seed=123):
    """``(loss, {name: grad})`` of one forward/backward with torch seed ``seed``."""
    p.zero_grad(set_to_none=True)
    torch.manual_seed(seed)
    loss, _ = p(batch, noise_samples=n, focus_near=0.05)
    loss.backward()
    return loss.detach(), {k: q.grad.clone() for k, q in p.named_parameters() if q.grad is not None}


def compare(pn, po, batch, n):
    """Largest loss difference and gradient difference (max over parameters of max |g_new - g_old|,
    over the largest |g_old| entry of any parameter) of the two sides on the same batch and seed."""
    ln, gn = loss_and_grads(pn, batch, n)
    lo, go = loss_and_grads(po, batch, n)
    if set(gn) != set(go):
        raise SystemExit(f"the two sides train different parameters: {sorted(set(gn) ^ set(go))}")
    scale = max(float(g.abs().max()) for g in go.values())
    rel = max(float((gn[k] - go[k]).abs().max()) for k in gn) / max(scale, 1e-30)
    pn.zero_grad(set_to_none=True)
    po.zero_grad(set_to_none=True)
    return {"loss_new": round(float(ln), 6), "loss_old": round(float(lo), 6), "loss_abs_diff": float((ln - lo).abs()),
            "grad_max_diff_over_max_grad": rel}


def interleave(fns: dict, rounds: int, warmup: int = 1, clock=time.perf_counter) -> dict:
    """Median ``clock`` seconds per call of each fn, called round-robin."""
    times = {k: [] for k in fns}
    for r in range(warmup + rounds):
        for k, fn in fns.items():
            t = clock()
            fn()
            if r >= warmup:
                times[k].append(clock() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_step_vs_old", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", required=True, help="a checkout of the old commit (git worktree add DIR REV)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--noise-samples", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--order", type=int, default=8, help="group order u")
    ap.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=list(RECIPES))
    ap.add_argument("--backbone", default=BACKBONE, help="backbone weights (random init when missing; cost is the same)")
    ap.add_argument("--old-variants", nargs="+", default=["equivla", "equiactor", "baseline"],
                    choices=["equivla", "equiactor", "baseline"], help="variants also built, checked and timed "
                    "on the old side (the summary's EquiVLA new/old needs equivla)")
    ap.add_argument("--clock", default="wall", choices=["wall", "cpu"],
                    help="wall: time.perf_counter; cpu: time.process_time, the CPU seconds of this process (with "
                         "--threads 1 the step's compute, unaffected by other jobs taking the cores)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 rounds, batch 8")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.quick:
        a.rounds, a.batch = 2, 8
    import models.policy as new_mod
    from models.backbone import Backbone
    old_mod = import_old(a.old)
    bb = Backbone.load(a.backbone) if os.path.exists(a.backbone) else Backbone()
    n, u = a.noise_samples, a.order
    runs = {}
    for recipe in a.recipes:
        for variant in ("equivla", "equiactor", "baseline"):
            pn, po = build_pair(new_mod, old_mod, bb, variant, u, recipe)
            batch = make_batch(pn, a.batch, seed=1)
            sides = [("new", pn)]
            if variant in a.old_variants:
                row = {"bench": "check", "recipe": recipe, "policy": f"{variant}_C{u}", **compare(pn, po, batch, n)}
                print(json.dumps(row), flush=True)
                sides.append(("old", po))
            for side, p in sides:
                opt = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=1e-4)
                runs[(recipe, variant, side)] = (p, opt, batch)

    def step(p, opt, b):
        loss, _ = p(b, noise_samples=n, focus_near=0.05)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    clock = time.process_time if a.clock == "cpu" else time.perf_counter
    med = interleave({k: (lambda r=r: step(*r)) for k, r in runs.items()}, a.rounds, clock=clock)
    summary = {"bench": "summary", "clock": a.clock, "threads": a.threads, "rounds": a.rounds, "batch": a.batch,
               "noise_samples": n, "order": u}
    for recipe in a.recipes:
        for variant in ("equivla", "equiactor", "baseline"):
            sn, so = med[(recipe, variant, "new")], med.get((recipe, variant, "old"))
            row = {"bench": "train", "recipe": recipe, "policy": f"{variant}_C{u}", "s_per_step_new": round(sn, 4)}
            if so is not None:
                row.update(s_per_step_old=round(so, 4), new_over_old=round(sn / so, 3))
            print(json.dumps(row), flush=True)
        g = lambda v, s="new": med.get((recipe, v, s), float("nan"))  # noqa: E731
        summary[recipe] = {
            "equivla_new_over_old": round(g("equivla") / g("equivla", "old"), 3),
            "equivla_speedup": round(g("equivla", "old") / g("equivla"), 2),
            "equivla_over_equiactor_new": round(g("equivla") / g("equiactor"), 3),
            "equivla_over_baseline_new": round(g("equivla") / g("baseline"), 3),
            "equivla_over_equiactor_old": round(g("equivla", "old") / g("equiactor", "old"), 3),
            "equivla_over_baseline_old": round(g("equivla", "old") / g("baseline", "old"), 3),
            "targets_met": {"vs_equiactor_1.15x": g("equivla") / g("equiactor") <= 1.15,
                            "vs_baseline_1.5x": g("equivla") / g("baseline") <= 1.5,
                            "speedup_3x": g("equivla", "old") / g("equivla") >= 3.0}}
    print(json.dumps(summary), flush=True)
    return summary


if __name__ == "__main__":
    main()
