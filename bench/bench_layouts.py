"""What a patch layout costs (issue 21): EquiVLA on the square grid against the polar layouts of
:mod:`cyclic.polar`, side by side in one run.

    python3 -m bench.bench_layouts                 # C_8 (and C_16 on square / polar2), 2 threads
    python3 -m bench.bench_layouts --quick         # tiny smoke run

Per (layout, C_u), timed interleaved round by round (medians, JSON lines):

* ``latency``: ms per control step (one ``predict_action_chunk`` from raw 64 px images, B = 1):
  the frame-averaged ViT (square: u rotated, masked images; polar: one polar image rolled u
  times), the fusion and the head's Euler steps.
* ``encode``: ms per frame of ``encode_frames`` at batch ``--batch`` (what the feature cache
  pays once per training frame).
* ``train``: one optimiser step with cached features (batch ``--batch``, 2 noise samples).

Ratios are against the square grid at the same order.  Weights are random (the cost does not
depend on them); a layout that does not carry C_u (polar: u must divide n = 8) is skipped.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from bench.common import observations as _obs
from cyclic import LAYOUTS, POLAR_LAYOUTS, polar_shape
from models.backbone import Backbone
from models.policy import build_policy


def _policy(layout: str, u: int, seed: int = 0):
    torch.manual_seed(seed)
    p = build_policy("equivla", u, backbone=Backbone(layout=layout), keypoints=8)
    g = np.random.default_rng(0)
    p.fit_normalizer(g.normal(size=(256, p.state_dim)).astype(np.float32) * 0.1,
                     g.normal(size=(256, p.action_dim)).astype(np.float32) * 0.02)
    return p


def _carries(layout: str, u: int, n: int = 8) -> bool:
    return layout == "square" or polar_shape(n, layout)[1] % u == 0


def _interleave(fns: dict, rounds: int) -> dict:
    for f in fns.values():  # warm-up
        f()
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def main(argv=None) -> list:
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_layouts", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--orders", type=int, nargs="+", default=[8, 16])
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=LAYOUTS)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="C_8 only, 2 rounds, batch 8")
    a = ap.parse_args(argv)
    if a.quick:
        a.orders, a.rounds, a.batch = [8], 2, 8
    if "square" not in a.layouts:
        ap.error("--layouts must include square (the reference of the ratios)")
    torch.set_num_threads(a.threads)
    gen = torch.Generator().manual_seed(0)
    one = _obs(1, 64, gen)
    many = _obs(a.batch, 64, gen)
    pols, lat, enc, train = {}, {}, {}, {}
    for u in a.orders:
        for lay in a.layouts:
            if _carries(lay, u):
                pols[(lay, u)] = _policy(lay, u)
    with torch.no_grad():
        for k, p in pols.items():
            p.eval()
        lat = _interleave({k: (lambda p=p: p.predict_action_chunk(one)) for k, p in pols.items()}, a.rounds)
        enc = _interleave({k: (lambda p=p: p.encode_frames(many["top"], many["wrist"])) for k, p in pols.items()},
                          a.rounds)
    steps = {}
    for k, p in pols.items():
        p.train()
        opt = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=1e-4)
        with torch.no_grad():
            feats = p.encode_frames(many["top"], many["wrist"])
        b = dict(state=many["state"], instruction=many["instruction"], features=feats,
                 actions=torch.randn(a.batch, p.config.horizon, p.action_dim, generator=gen) * 0.02)

        def step(p=p, opt=opt, b=b):
            loss, _ = p(b, noise_samples=2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        steps[k] = step
    train = _interleave(steps, a.rounds)
    rows = []
    for (lay, u) in pols:
        ref = ("square", u)
        row = {"bench": "layouts", "layout": lay, "order": u, "threads": a.threads, "batch": a.batch,
               "rounds": a.rounds,
               "latency_ms": round(1e3 * lat[(lay, u)], 2), "latency_vs_square": round(lat[(lay, u)] / lat[ref], 3),
               "encode_ms_per_frame": round(1e3 * enc[(lay, u)] / a.batch, 3),
               "encode_vs_square": round(enc[(lay, u)] / enc[ref], 3),
               "train_step_s": round(train[(lay, u)], 4), "train_vs_square": round(train[(lay, u)] / train[ref], 3)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    skipped = [f"{lay} C_{u}" for u in a.orders for lay in a.layouts if (lay, u) not in pols]
    if skipped:
        print(json.dumps({"bench": "layouts", "skipped": skipped,
                          "why": "the layout's sectors are not a multiple of u (cyclic.check_polar)",
                          "polar_layouts": {k: v for k, v in POLAR_LAYOUTS.items()}}), flush=True)
    return rows


if __name__ == "__main__":
    main()
