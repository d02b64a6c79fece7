"""Benchmark of the three policy variants (issue 4 closing note); prints one JSON object.

``python3 -m bench.bench_models [--batch 32] [--rounds 5] [--backbone PATH] [--data DIR]``

* parameter counts per variant (trainable / frozen backbone);
* forward+backward+AdamW train-step time per variant at the default sizes on cached features,
  measured side by side (interleaved rounds, median);
* inference ms per control step (predict_action_chunk from raw images, B = 1, divided by
  n_action_steps) and per chunk;
* epsilon_eq (Eq. epsilon-eq, normalised action units) of the models as built (random init) for
  C_4 and C_8, per angle;
* stochastic frame averaging: ViT-call time and equivariance/invariance error vs subset size.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from bench.common import observations as _obs
from cyclic import rotate_image
from models.backbone import Backbone
from models.equivariance import epsilon_eq
from models.perceptor import act_tokens, frame_average
from models.policy import VARIANTS, PolicyConfig, build_policy


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_models")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--backbone", default=None, help="pretrained backbone .safetensors (default: random init)")
    ap.add_argument("--data", default=None, help="a sim dataset dir for realistic observations")
    ap.add_argument("--eq-obs", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    return ap


def _fitted_policy(v: str, u: int, bb: Backbone):
    """Policy ``v`` on C_u, seeded (0), with a fixed random normaliser fit."""
    torch.manual_seed(0)
    p = build_policy(v, u, backbone=bb)
    p.fit_normalizer(torch.randn(1000, 6) * 0.3, torch.randn(1000, 5) * 0.05)
    return p


def _train_step_times(bb: Backbone, B: int, rounds: int, gen, data) -> tuple:
    """C_8 policies of every variant (returned, in train mode) and the median seconds of one
    training step on cached features (batch B, ``rounds`` rounds after a warm-up round)."""
    pols, batches, opts = {}, {}, {}
    for v in VARIANTS:
        p = _fitted_policy(v, 8, bb)
        ob = _obs(B, bb.image_size, gen, data)
        feats = p.encode_frames(ob["top"], ob["wrist"])
        batches[v] = dict(features=feats, state=ob["state"], actions=torch.randn(B, 16, 5) * 0.05,
                          instruction=ob["instruction"])
        opts[v] = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=1e-4)
        pols[v] = p.train()
    times = {v: [] for v in VARIANTS}
    for r in range(rounds + 1):
        for v in VARIANTS:
            t = time.perf_counter()
            loss, _ = pols[v](batches[v])
            opts[v].zero_grad(set_to_none=True)
            loss.backward()
            opts[v].step()
            if r:  # round 0 is warm-up
                times[v].append(time.perf_counter() - t)
    return pols, {v: round(statistics.median(times[v]), 4) for v in VARIANTS}


def _inference_times(pols: dict, size: int, gen, data) -> dict:
    """Median ms of one action chunk from raw images (B = 1), per chunk and per control step."""
    inf = {v: [] for v in VARIANTS}
    ob1 = _obs(1, size, gen, data)
    for r in range(4):
        for v in VARIANTS:
            p = pols[v].eval()
            t = time.perf_counter()
            p.predict_action_chunk(ob1)
            if r:
                inf[v].append(time.perf_counter() - t)
    return {"inference_ms_per_chunk": {v: round(1000 * statistics.median(inf[v]), 2) for v in VARIANTS},
            "inference_ms_per_control_step": {v: round(1000 * statistics.median(inf[v]) / pols[v].config.n_action_steps, 2)
                                              for v in VARIANTS}}


def _epsilon_eq_random_init(bb: Backbone, n_obs: int, gen, data) -> dict:
    """epsilon_eq of every variant as built (random heads) on C_4 and C_8, on ``n_obs`` observations."""
    eq = {}
    obs = _obs(n_obs, bb.image_size, gen, data)
    for u in (4, 8):
        for v in VARIANTS:
            torch.manual_seed(0)
            p = build_policy(v, u, backbone=bb).eval()
            p.fit_normalizer(torch.randn(1000, 6) * 0.3, torch.randn(1000, 5) * 0.05)
            r = epsilon_eq(p, obs)
            eq[f"{v}_C{u}"] = {"mean": round(r["mean"], 6), "std": round(r["std"], 6),
                               "per_angle": [round(x, 6) for x in r["per_angle"]], "chunk_norm": round(r["scale"], 4)}
    return eq


def _stochastic_fa(bb: Backbone, gen, data) -> dict:
    """Stochastic frame averaging on C_8 (B = 8), per subset size m: time, the equivariance and
    invariance errors under a 90 degree rotation, and the deviation from full averaging."""
    x = _obs(8, bb.image_size, gen, data)["top"].permute(0, 3, 1, 2).float() / 255
    vit = bb.vit.eval()
    sfa = {}
    with torch.no_grad():
        z_full, zi_full = frame_average(vit, x, 8)
        for m in (1, 2, 4, 8):
            ts, e_eq, e_inv = [], [], []
            for trial in range(3):
                gg = torch.Generator().manual_seed(trial)
                t = time.perf_counter()
                z, zi = frame_average(vit, x, 8, subset=m, generator=gg)
                ts.append(time.perf_counter() - t)
                g2 = torch.Generator().manual_seed(100 + trial)
                z2, zi2 = frame_average(vit, rotate_image(x, 2, 8, mask=True), 8, subset=m, generator=g2)
                e_eq.append(float((z2 - act_tokens(z, 2, 8, bb.grid)).norm() / z.norm()))
                e_inv.append(float((zi2 - zi).norm() / zi.norm()))
            sfa[m] = {"ms": round(1000 * statistics.median(ts), 1), "rel_eq_err_90deg": round(statistics.mean(e_eq), 4),
                      "rel_inv_err_90deg": round(statistics.mean(e_inv), 4),
                      "rel_dev_from_full_fa": round(float((z - z_full).norm() / z_full.norm()), 4)}
    return sfa


def main(argv=None):
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    bb = Backbone.load(args.backbone) if args.backbone else Backbone()
    data = None
    if args.data:
        from sim.data import DemoDataset
        data = DemoDataset(args.data)
    size, B = bb.image_size, args.batch
    out = {"batch": B, "threads": args.threads, "backbone": "pretrained" if args.backbone else "random",
           "sizes": dict(vit=bb.config()["vit"], fusion_dim=bb.dim, fields=PolicyConfig.fields,
                         depth=PolicyConfig.depth, heads=PolicyConfig.heads, horizon=PolicyConfig.horizon)}
    # parameters and train-step time (C_8, cached features)
    pols, train_step_s = _train_step_times(bb, B, args.rounds, gen, data)
    out["parameters"] = {v: pols[v].num_parameters() for v in VARIANTS}
    out["train_step_s"] = train_step_s
    out.update(_inference_times(pols, size, gen, data))   # per control step (raw images, B = 1)
    out["epsilon_eq_random_init"] = _epsilon_eq_random_init(bb, args.eq_obs, gen, data)
    out["stochastic_fa_C8"] = _stochastic_fa(bb, gen, data)
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
