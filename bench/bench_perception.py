"""Perception cost: token-level frame averaging, the training-time feature cache, stochastic FA
(issue 6, part 3).

    python3 -m bench.bench_perception                         # C_4, C_8, C_16; batches 1, 32
    python3 -m bench.bench_perception --quick --threads 1     # tiny smoke run (seconds)
    python3 -m bench.bench_perception --backbone checkpoints/backbone.safetensors --data data/place-relative
    python3 -m bench.bench_perception --parts sfa --ref 35f2ee4   # (c) + frame_average of that revision

One JSON line per case on stdout (medians over ``--rounds`` timed rounds after one warm-up
round; the timed variants of a case are interleaved round by round in this one process):

* ``fa`` (a): :func:`models.perceptor.frame_average` (|G| rotated copies through the ViT in ONE
  batched call, alignment, lift to regular fields) vs ONE ViT pass over the masked top image
  (what the baseline / equiactor variants compute), and the bare ViT on the B*|G| images (so
  ``fa - vit_BG`` is the rotation + alignment overhead), per group order and batch, eval mode,
  no_grad.  Ratios ``fa / vit1`` (ideal: |G|) and ``fa / vit_BG`` (ideal: 1).
* ``train_cache`` (b): one policy training step as train.py runs it -- ``policy(batch,
  noise_samples)`` + backward + grad-norm clip + AdamW step -- with the per-frame feature cache
  (features precomputed by ``encode_frames`` for every frame, gathered per step like
  ``train.make_batch``) vs without (raw images in the batch: ``encode_frames`` -- frame averaging
  for EquiVLA -- on every step).  EquiVLA at every order of ``--orders``; the baseline once at
  C_8 (its features do not depend on the group).  Ratio ``no_cache / cache`` per step, and the
  one-off cost of building the cache per frame.
* ``sfa`` (c): stochastic frame averaging ``frame_average(..., subset=k)`` for C_8 (``--sfa-order``)
  and k in ``--sfa-k`` (default 1, 2, 4, 8): time per call (per batch) and the measured
  equivariance error, defined as in ``cyclic.check`` / ``models.equivariance`` (every g in G,
  identity included) but relative:
  ``eq_err = mean_{g, images, trials} ||z_eq(g.x) - A(g) z_eq(x)|| / ||z_eq(x)||`` with
  ``A(g) = tau(g) (x) rho_reg(g)`` (``models.perceptor.act_tokens``), ``g.x =
  cyclic.rotate_image(x, g, u, mask=True)`` (the circular mask, as the policy's frame averaging
  applies it), and independent random subsets for x and g.x (what two inference calls draw);
  ``inv_err`` the same for ``z_inv`` (target ``z_inv(x)``); ``dev_from_full`` =
  ``||z_eq^(k)(x) - z_eq^(|G|)(x)|| / ||z_eq^(|G|)(x)||``.  For k = |G| this is the deterministic
  C_8 grid defect (App. "Equivariance Analysis"); C_4 would be exact.

The backbone is the default ``models.backbone.Backbone`` (random init unless ``--backbone``;
fine for timing -- the errors of (c) are more meaningful with the pretrained one).  Images are
smooth random images (bilinearly upsampled 8x8 noise) unless ``--data`` gives a sim dataset.

Cost of the default full run (estimated, not run at full size on the dev machine): 1-2 minutes
on 2 cores; part (b) dominates (policy training steps at batch 64 x 4 noise samples, 16 x 64 ViT
images per uncached C_16 step, building the cache of ``--frames`` frames per order).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch
import torch.nn.functional as F

from cyclic import circular_mask, rotate_image
from models.backbone import Backbone
from models.perceptor import act_tokens, frame_average
from models.policy import build_policy

QUICK_BACKBONE = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)


def timed(f):
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def interleaved(calls: dict, rounds: int) -> dict:
    """Median seconds per call of every entry, interleaved round by round (round 0: warm-up)."""
    ts = {k: [] for k in calls}
    for r in range(rounds + 1):
        for k, f in calls.items():
            t = timed(f)
            if r:
                ts[k].append(t)
    return {k: statistics.median(v) for k, v in ts.items()}


def smooth_images(n, size, seed=0, uint8=False):
    """(n, 3, size, size) float in [0, 1] (or (n, size, size, 3) uint8): upsampled 8x8 noise."""
    g = torch.Generator().manual_seed(seed)
    x = F.interpolate(torch.rand(n, 3, 8, 8, generator=g), size=(size, size), mode="bilinear", align_corners=False)
    return (x * 255).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous() if uint8 else x


def load_frames(args, n, size, seed=0):
    """``(top, wrist)`` uint8 (n, size, size, 3): sim frames from --data, else smooth random."""
    if args.data:
        from sim.data import DemoDataset
        d = DemoDataset(args.data)
        idx = np.random.default_rng(seed).choice(len(d), n, replace=len(d) < n)
        top, wrist = torch.from_numpy(d.top[idx]), torch.from_numpy(d.wrist[idx])
        if top.shape[1] != size:
            raise SystemExit(f"--data frames are {top.shape[1]} px, the backbone wants {size}")
        return top, wrist
    return smooth_images(n, size, seed, uint8=True), smooth_images(n, size, seed + 1, uint8=True)


def to_float(x):
    return x.permute(0, 3, 1, 2).float() / 255.0


# ----------------------------------------------------------------------------- (a)
def bench_fa(bb, args):
    vit = bb.vit.eval()
    mask = circular_mask(bb.image_size)
    out = []
    for u in args.orders:
        for B in args.batches:
            x = to_float(load_frames(args, B, bb.image_size, seed=B)[0])
            xs = x.repeat_interleave(u, 0)  # B*u images: the bare ViT cost inside frame averaging
            with torch.no_grad():
                med = interleaved({"vit1": lambda: vit(x * mask), "fa": lambda: frame_average(vit, x, u, mask=True),
                                   "vit_BG": lambda: vit(xs)}, args.rounds)
            ms = {k: round(1000 * v, 3) for k, v in med.items()}
            out.append({"bench": "perception", "case": "fa", "u": u, "batch": B, "median_ms": ms,
                        "ratio_fa_over_vit1": round(med["fa"] / med["vit1"], 3),
                        "ratio_fa_over_vit_BG": round(med["fa"] / med["vit_BG"], 3),
                        "fa_overhead_ms": round(ms["fa"] - ms["vit_BG"], 3), "ideal_ratio_fa_over_vit1": u})
            print(json.dumps(out[-1]), flush=True)
    return out


# ----------------------------------------------------------------------------- (b)
def bench_cache(bb, args):
    out = []
    cases = [("equivla", u) for u in args.orders] + [("baseline", 8 if 8 in args.orders else args.orders[0])]
    B, ns, nf = args.train_batch, args.noise_samples, args.frames
    top, wrist = load_frames(args, nf, bb.image_size, seed=123)
    g = torch.Generator().manual_seed(0)
    state = torch.randn(nf, 6, generator=g) * 0.2
    actions = torch.randn(nf, args.horizon, 5, generator=g) * 0.05
    instr = ["put the red block on the blue pad"] * B
    for variant, u in cases:
        torch.manual_seed(0)
        p = build_policy(variant, u, backbone=bb, fields=args.fields, depth=args.depth, heads=args.heads,
                         horizon=args.horizon)
        p.fit_normalizer(state, actions.reshape(-1, 5))
        t0 = time.perf_counter()
        with torch.no_grad():  # the training-time feature cache (train.feature_cache: chunks of 128 frames)
            parts = [p.encode_frames(top[i:i + 128], wrist[i:i + 128]) for i in range(0, nf, 128)]
        feats = {k: torch.cat([q[k] for q in parts]) for k in parts[0]}
        cache_s = time.perf_counter() - t0
        trainable = [q for q in p.parameters() if q.requires_grad]
        opt = torch.optim.AdamW(trainable, lr=1e-4)
        p.train()
        rng = np.random.default_rng(0)

        def step(cached):
            idx = torch.from_numpy(rng.integers(0, nf, size=B))
            batch = {"state": state[idx], "actions": actions[idx], "action_pad": None, "instruction": instr}
            if cached:  # train.make_batch: gather the cached rows
                batch["features"] = {k: v[idx] for k, v in feats.items()}
            else:
                batch["top"], batch["wrist"] = top[idx], wrist[idx]
            loss, _ = p(batch, noise_samples=ns)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable, 1.0)
            opt.step()

        med = interleaved({"cache": lambda: step(True), "no_cache": lambda: step(False)}, args.train_rounds)
        out.append({"bench": "perception", "case": "train_cache", "variant": variant, "u": u, "batch": B,
                    "noise_samples": ns, "median_ms": {k: round(1000 * v, 2) for k, v in med.items()},
                    "ratio_no_cache_over_cache": round(med["no_cache"] / med["cache"], 3),
                    "cache_build_ms_per_frame": round(1000 * cache_s / nf, 3), "cache_frames": nf,
                    "cache_mb_per_frame": round(sum(v.numel() * v.element_size() for v in feats.values()) / nf * 1e-6, 4),
                    "rounds": args.train_rounds})
        print(json.dumps(out[-1]), flush=True)
    return out


# ----------------------------------------------------------------------------- (c)
def bench_sfa(bb, args, ref=None):
    vit, u, n = bb.vit.eval(), args.sfa_order, bb.grid
    out = []
    x = to_float(load_frames(args, args.eq_images, bb.image_size, seed=7)[0])
    xg = {g: rotate_image(x, g, u, mask=True) for g in range(u)}

    def rel(a, b):  # per-image ||a - b|| / ||b||, (images,)
        return (a - b).flatten(1).norm(dim=1) / b.flatten(1).norm(dim=1).clamp_min(1e-12)

    with torch.no_grad():
        z_full, _ = frame_average(vit, x, u, mask=True)
        for k in args.sfa_k:
            if not 1 <= k <= u:
                continue
            per_g, inv_g, dev = [], [], []
            for trial in range(args.trials):
                gen = torch.Generator().manual_seed(1000 * trial + k)
                z, zi = frame_average(vit, x, u, mask=True, subset=k, generator=gen)
                dev.append(rel(z, z_full))
                eg, ig = [], []
                for g in range(u):
                    z2, zi2 = frame_average(vit, xg[g], u, mask=True, subset=k, generator=gen)
                    eg.append(rel(z2, act_tokens(z, g, u, n)).mean())
                    ig.append(rel(zi2, zi).mean())
                per_g.append(torch.stack(eg))
                inv_g.append(torch.stack(ig))
            per_g, inv_g = torch.stack(per_g).mean(0), torch.stack(inv_g).mean(0)  # (u,) over trials
            timing = {}
            for B in args.batches:
                xb = to_float(load_frames(args, B, bb.image_size, seed=B)[0])
                gen = torch.Generator().manual_seed(0)
                calls = {"sfa": lambda: frame_average(vit, xb, u, mask=True, subset=k, generator=gen),
                         "full": lambda: frame_average(vit, xb, u, mask=True)}
                if ref is not None:  # frame_average as of --ref, side by side
                    calls["sfa_ref"] = lambda: ref.frame_average(vit, xb, u, mask=True, subset=k, generator=gen)
                med = interleaved(calls, args.rounds)
                timing[f"B{B}"] = {"sfa_ms": round(1000 * med["sfa"], 3), "full_fa_ms": round(1000 * med["full"], 3),
                                   "ratio_sfa_over_full": round(med["sfa"] / med["full"], 3),
                                   "ideal_ratio": round(k / u, 3)}
                if ref is not None:
                    timing[f"B{B}"].update(sfa_ref_ms=round(1000 * med["sfa_ref"], 3),
                                           speedup_vs_ref=round(med["sfa_ref"] / med["sfa"], 3))
            out.append({"bench": "perception", "case": "sfa", "u": u, "k": k, "images": args.eq_images,
                        "trials": args.trials, "eq_err": round(float(per_g.mean()), 5),
                        "eq_err_per_g": [round(float(e), 5) for e in per_g],
                        "eq_err_g_ne_0": round(float(per_g[1:].mean()), 5) if u > 1 else None,
                        "inv_err": round(float(inv_g.mean()), 5),
                        "dev_from_full": round(float(torch.cat(dev).mean()), 5), "timing": timing})
            print(json.dumps(out[-1]), flush=True)
    return out


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_perception", description=__doc__.split("\n")[0])
    ap.add_argument("--orders", type=int, nargs="+", default=[4, 8, 16])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 32], help="image batches of (a) and (c)")
    ap.add_argument("--rounds", type=int, default=5, help="timed rounds of (a) and (c), plus one warm-up")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--backbone", default=None, help="pretrained backbone .safetensors (default: random init)")
    ap.add_argument("--data", default=None, help="a sim dataset dir for real frames (default: smooth random images)")
    ap.add_argument("--parts", default="fa,cache,sfa", help="comma-separated subset of fa, cache, sfa")
    # (b)
    ap.add_argument("--train-batch", type=int, default=64, help="train.py's --batch-size")
    ap.add_argument("--noise-samples", type=int, default=4, help="train.py's --noise-samples")
    ap.add_argument("--train-rounds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=256, help="frames in the cached 'dataset'")
    ap.add_argument("--fields", type=int, default=16)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=16)
    # (c)
    ap.add_argument("--sfa-order", type=int, default=8)
    ap.add_argument("--sfa-k", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--eq-images", type=int, default=4)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--ref", default=None, metavar="REV",
                    help="(c): also time frame_average of models/perceptor.py as of git revision REV, interleaved")
    ap.add_argument("--quick", action="store_true", help="tiny smoke run: small backbone and policy")
    return ap


def _apply_quick(args) -> None:
    """``--quick``: orders up to 8, tiny batches, rounds, dataset and policy."""
    args.orders = [u for u in args.orders if u <= 8] or [4]
    args.batches, args.rounds, args.train_rounds, args.train_batch = [1, 4], 2, 2, 4
    args.noise_samples, args.frames, args.fields, args.depth, args.heads, args.horizon = 1, 8, 2, 1, 2, 4
    args.eq_images, args.trials = 2, 1


def _run_parts(bb: Backbone, args) -> dict:
    """The selected parts (``--parts``): (a) ``fa``, (b) ``cache``, (c) ``sfa`` (with ``--ref``
    also the reference revision's frame averaging)."""
    parts = set(args.parts.split(","))
    res = {}
    if "fa" in parts:
        res["fa"] = bench_fa(bb, args)
    if "cache" in parts:
        res["cache"] = bench_cache(bb, args)
    if "sfa" in parts:
        ref = None
        if args.ref:
            from bench.common import load_ref_modules
            ref = load_ref_modules(args.ref, ("perceptor",))["perceptor"]
        res["sfa"] = bench_sfa(bb, args, ref)
    return res


def _summary(res: dict, t0: float) -> dict:
    """The summary line: the headline ratios of each part that ran."""
    summ = {"bench": "perception", "summary": True, "wall_s": round(time.perf_counter() - t0, 1)}
    if res.get("fa"):
        summ["fa_over_vit1"] = {f"C_{r['u']}/B{r['batch']}": r["ratio_fa_over_vit1"] for r in res["fa"]}
        summ["fa_over_vit_BG"] = {f"C_{r['u']}/B{r['batch']}": r["ratio_fa_over_vit_BG"] for r in res["fa"]}
    if res.get("cache"):
        summ["no_cache_over_cache"] = {f"{r['variant']}_C{r['u']}": r["ratio_no_cache_over_cache"] for r in res["cache"]}
    if res.get("sfa"):
        summ["sfa_eq_err"] = {f"k={r['k']}": r["eq_err"] for r in res["sfa"]}
        summ["sfa_time_ratio"] = {f"k={r['k']}": {b: t["ratio_sfa_over_full"] for b, t in r["timing"].items()}
                                  for r in res["sfa"]}
    return summ


def main(argv=None):
    args = build_parser().parse_args(argv)
    if args.quick:
        _apply_quick(args)
    torch.set_num_threads(args.threads)
    if args.backbone:
        bb = Backbone.load(args.backbone)
    else:
        torch.manual_seed(0)
        bb = Backbone(**QUICK_BACKBONE) if args.quick else Backbone()
    bb.freeze()
    print(json.dumps({"bench": "perception", "config": vars(args), "torch": torch.__version__,
                      "threads": torch.get_num_threads(), "backbone": args.backbone or "random init",
                      "vit": bb.config()["vit"], "grid": bb.grid}), flush=True)
    t0 = time.perf_counter()
    res = _run_parts(bb, args)
    summ = _summary(res, t0)
    print(json.dumps(summ), flush=True)
    return res, summ


if __name__ == "__main__":
    main()
