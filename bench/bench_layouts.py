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

import torch

from bench.common import bench_policy, interleave, observations, train_batch
from cyclic import LAYOUTS, POLAR_LAYOUTS, check_polar
from models.backbone import Backbone


def _carries(layout: str, u: int, n: int = 8) -> bool:
    """Whether the layout on n x n tokens carries C_u (every polar one: u divides its sectors)."""
    if layout == "square":
        return True
    try:
        return check_polar(n, u, layout) == n
    except ValueError:
        return False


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
    one = observations(1, 64, gen)
    many = observations(a.batch, 64, gen)
    pols = {(lay, u): bench_policy("equivla", u, Backbone(layout=lay))
            for u in a.orders for lay in a.layouts if _carries(lay, u)}
    with torch.no_grad():
        for k, p in pols.items():
            p.eval()
        lat = interleave({k: (lambda p=p: p.predict_action_chunk(one)) for k, p in pols.items()}, a.rounds)
        enc = interleave({k: (lambda p=p: p.encode_frames(many["top"], many["wrist"])) for k, p in pols.items()},
                         a.rounds)
    steps = {}
    for k, p in pols.items():
        p.train()
        opt = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=1e-4)
        b = train_batch(p, a.batch, gen)

        def step(p=p, opt=opt, b=b):
            loss, _ = p(b, noise_samples=2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        steps[k] = step
    train = interleave(steps, a.rounds)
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
