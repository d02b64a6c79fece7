"""End-to-end equivariance error of EquiVLA per token reassignment scheme (issue 21); JSON lines.

    python3 -m experiments.diagnostics.reassignment_error [--orders 8 16] [--backbone PATH]

A random-weight EquiVLA policy (the main job's architecture: :class:`models.PolicyConfig`
defaults, a randomly initialised 64-pixel :class:`models.backbone.Backbone` with an 8 x 8
patch grid; the actor's and perceptor's weights perturbed by N(0, 0.1^2) so the
zero-initialised gates and residuals are active; ``--weight-seed``) is built once per group
order, and the same weights are run with each ``reassignment`` scheme
(:data:`cyclic.grid.SCHEMES`: paper, consistent, bilinear).  ``--backbone PATH`` loads a
pretrained frozen backbone instead of the random one (the heads stay random).  The pseudo-schemes
``polar`` and ``polar2`` (``--schemes ... polar polar2``) are the polar patch layouts of
:mod:`cyclic.polar` instead: a random polar backbone from the same seed, or ``--polar-backbone
FILE...`` (each file used for its own layout; other weights than the square schemes', which
share theirs; tau is the exact sector shift).

Scenes: ``--tasks`` x ``--seeds`` simulator resets.  The observation of the rotated scene is
made in one of two ways (``--source``):

* ``sim``: the simulator rotates the scene itself (``reset(seed, options={"rotation": 2 pi g /
  u})``: every body, the gripper and its target about the table centre) and renders it again
  -- top image, wrist image and state;
* ``image``: :meth:`models.policy.Policy.rotate_observation` (the top image resampled by
  :func:`cyclic.rotate_image`, rot90 on quarter turns; state by its representation; wrist
  kept) -- what ``eval.py equivariance`` and the tests use.

For every group element g, averaged over the scenes (per scene, ``||.||`` the Euclidean norm
of the flattened tensor):

* ``chunk``: ``||a(g.o) - rho_a(g) a(o)|| / ||a(o)||``, the action chunk (raw units) from the
  same flow noise, rotated (Eq. epsilon-eq up to the normalisation by ||a(o)||);
* ``z_eq``: ``||z_eq(g.o) - A(g) z_eq(o)|| / ||z_eq(o)||`` with the scheme's own
  ``A(g) = tau~(g) (x) rho_reg(g)`` (:func:`models.perceptor.act_tokens`; bilinear: T(-g));
* ``z_al``: the same for the aligned invariant tokens (:func:`models.perceptor.aligned_invariant`,
  what ``grounding="fused"`` feeds the fusion) with the token part of A(g);
* ``z_inv``: ``||z_inv(g.o) - z_inv(o)|| / ||z_inv(o)||`` (Eq. fa_inv, unaligned: the same
  for every scheme -- the floor set by resampling and rendering the rotated images).

One JSON object per (order, scheme, source): ``{"order", "scheme", "source", "scenes", "backbone",
"weight_seed", "degrees", "chunk", "z_eq", "z_al", "z_inv"}`` with per-element lists, plus
``"<measure>_quarter_max"`` and ``"<measure>_odd_mean"`` (max over the multiples of 90 degrees,
mean over the other elements).  CPU-light: one thread, about 75 s of CPU time for the defaults
(no training).

    python3 -m experiments.diagnostics.reassignment_error --table FILE [FILE ...]

prints the markdown table of RESULTS.md ("The representation defect") from saved outputs.
"""
import argparse
import json
import math
from pathlib import Path

import torch

from cyclic.grid import SCHEMES
from cyclic.polar import POLAR_LAYOUTS

SCHEMES_DEFAULT = ("paper", "consistent", "bilinear")
MEASURES = ("chunk", "z_eq", "z_al", "z_inv")


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python3 -m experiments.diagnostics.reassignment_error",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--orders", type=int, nargs="+", default=[8, 16], help="group orders u (multiples of 4)")
    ap.add_argument("--schemes", nargs="+", default=list(SCHEMES_DEFAULT), choices=SCHEMES + tuple(POLAR_LAYOUTS),
                    help="reassignment schemes (cyclic.grid.SCHEMES), or a polar patch layout (polar, polar2)")
    ap.add_argument("--polar-backbone", nargs="+", default=[], metavar="FILE",
                    help="with --schemes polar / polar2: pretrained polar backbone files, each used for the "
                         "layout it has (default: random weights)")
    ap.add_argument("--source", nargs="+", default=["sim", "image"], choices=["sim", "image"],
                    help="how the rotated observation is made (module docstring)")
    ap.add_argument("--tasks", nargs="+", default=["pick_place", "stack", "place", "align"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--backbone", default="", help="a pretrained backbone file (default: random weights)")
    ap.add_argument("--image-size", type=int, default=64, help="image size of the random backbone (patch 8)")
    ap.add_argument("--weight-seed", type=int, default=0, help="seed of the random weights (backbone and heads)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--table", nargs="+", metavar="FILE", default=None,
                    help="print the markdown table of these saved outputs (JSON lines) and exit")
    return ap


def random_policy(u: int, scheme: str, backbone, seed: int = 0):
    """EquiVLA with the main job's config, ``reassignment=scheme`` and random weights (the same
    for every scheme: the scheme has no parameters)."""
    from models.policy import build_policy
    torch.manual_seed(seed)
    p = build_policy("equivla", u, backbone=backbone, reassignment=scheme)
    g = torch.Generator().manual_seed(seed)
    p.fit_normalizer(torch.randn(200, 6, generator=g) * 0.3, torch.randn(200, p.action_dim, generator=g) * 0.1)
    with torch.no_grad():
        for mod in (p.actor, p.perceptor):
            for prm in mod.parameters():
                prm.add_(torch.randn(prm.shape, generator=g) * 0.1)
    return p.eval()


def sim_observations(tasks, seeds, image_size: int, u: int) -> list[dict]:
    """``obs[g]`` for g in C_u: the batched observations of every (task, seed) scene rotated by
    2 pi g / u in the simulator (``reset(options={"rotation": ...})``) and rendered again."""
    import numpy as np

    import sim
    out = []
    envs = {t: sim.TabletopEnv(t, image_size=image_size) for t in tasks}
    try:
        for g in range(u):
            obs = [envs[t].reset(seed=s, options={"rotation": 2 * math.pi * g / u})[0] for t in tasks for s in seeds]
            out.append(dict(top=np.stack([o["top"] for o in obs]), wrist=np.stack([o["wrist"] for o in obs]),
                            state=np.stack([o["state"] for o in obs]), instruction=[o["instruction"] for o in obs]))
    finally:
        for e in envs.values():
            e.close()
    return out


def _rel(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-sample ``||a - b|| / ||b||`` over all but the first axis, ``(B,)``."""
    return (a - b).flatten(1).norm(dim=1) / b.flatten(1).norm(dim=1)


@torch.no_grad()
def measure(policy, observations: list[dict], noise: torch.Tensor) -> dict:
    """Per-element errors (module docstring) of ``policy`` on ``observations[g]`` (g = 0..u-1,
    observations[0] the unrotated scenes) -> ``{measure: [mean over scenes per g]}``."""
    from cyclic import rotate_polar_tokens, rotate_tokens
    from models.perceptor import act_tokens, aligned_invariant
    u, n, scheme, layout = policy.u, policy.backbone.grid, policy.config.reassignment, policy.backbone.layout
    move = ((lambda x, g: rotate_polar_tokens(x, n, u, g, layout=layout)) if layout != "square" else
            (lambda x, g: rotate_tokens(x, n, u, g, scheme=scheme)))
    o0 = observations[0]
    f0 = policy.encode_frames(o0["top"], o0["wrist"])
    a0 = policy.predict_action_chunk(o0, noise=noise)
    al0 = aligned_invariant(f0["z_eq"], u)
    res = {k: [] for k in MEASURES}
    for g, og in enumerate(observations):
        fg = policy.encode_frames(og["top"], og["wrist"])
        ag = policy.predict_action_chunk(og, noise=policy.rotate_noise(noise, g))
        res["chunk"].append(_rel(ag, policy.rotate_actions(a0, g)))
        res["z_eq"].append(_rel(fg["z_eq"], act_tokens(f0["z_eq"], g, u, n, scheme=scheme, layout=layout)))
        res["z_al"].append(_rel(aligned_invariant(fg["z_eq"], u), move(al0, g)))
        res["z_inv"].append(_rel(fg["z_inv"], f0["z_inv"]))
    return {k: [float(v.mean()) for v in vals] for k, vals in res.items()}


def summarise(order: int, scheme: str, source: str, scenes: int, per: dict, weight_seed: int = 0,
              backbone: str = "random") -> dict:
    """The JSON object of one (order, scheme, source)."""
    quarter = [g for g in range(order) if (4 * g) % order == 0]
    odd = [g for g in range(order) if g not in quarter]
    out = {"order": order, "scheme": scheme, "source": source, "scenes": scenes, "backbone": backbone,
           "weight_seed": weight_seed,
           "degrees": [round(360 * g / order, 3) for g in range(order)]}
    for k, vals in per.items():
        out[k] = [float(f"{v:.3e}") for v in vals]
        out[k + "_quarter_max"] = float(f"{max(vals[g] for g in quarter):.3e}")
        out[k + "_odd_mean"] = float(f"{sum(vals[g] for g in odd) / len(odd):.3e}") if odd else 0.0
    return out


def table(paths) -> str:
    """Markdown table of saved outputs: one row per (order, backbone, weight seed, scheme), sorted in
    that order (the random backbone first, the schemes in :data:`cyclic.grid.SCHEMES` order), with the
    chunk's max error on the quarter turns, and at 45 degrees (``sim`` / ``image`` source) the
    chunk's, z_eq's, z_al's and z_inv's errors, and the chunk's mean over the non-quarter
    elements (sim / image)."""
    rows = {}
    for path in paths:
        with open(path) as f:
            for line in f:
                r = json.loads(line)
                rows.setdefault((r["order"], r["backbone"], r["weight_seed"], r["scheme"]), {})[r["source"]] = r
    out = ["| C_u | backbone | weight seed | scheme | chunk, max at 90/180/270 | chunk 45 deg (sim / image) | "
           "chunk, mean off the quarter turns (sim / image) | z_eq 45 deg (sim / image) | "
           "z_al 45 deg (sim / image) | z_inv 45 deg (sim / image) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    rank = SCHEMES + tuple(POLAR_LAYOUTS)
    order = lambda key: (key[0], key[1] != "random", key[1], key[2], rank.index(key[3]))
    for (u, bb, ws, scheme), by in sorted(rows.items(), key=lambda kv: order(kv[0])):
        g, bb = u // 8, Path(bb).name
        sim, img = by.get("sim"), by.get("image")
        pair = lambda f: " / ".join("-" if r is None else f"{f(r):.3f}" for r in (sim, img))
        quarter = max(r["chunk_quarter_max"] for r in by.values())
        out.append(f"| C_{u} | {bb} | {ws} | {scheme} | {quarter:.1e} | {pair(lambda r: r['chunk'][g])} | "
                   f"{pair(lambda r: r['chunk_odd_mean'])} | {pair(lambda r: r['z_eq'][g])} | "
                   f"{pair(lambda r: r['z_al'][g])} | {pair(lambda r: r['z_inv'][g])} |")
    return "\n".join(out)


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    if a.table:
        print(table(a.table))
        return 0
    torch.set_num_threads(a.threads)
    from models.backbone import Backbone
    for u in a.orders:
        if u < 4 or u % 4:
            raise SystemExit(f"--orders: {u} is not a positive multiple of 4 "
                             f"(the quarter turns are the exact reference)")
    torch.manual_seed(a.weight_seed)
    backbone = Backbone.load(a.backbone) if a.backbone else Backbone(image_size=a.image_size, patch=8)
    polar = {}  # layout -> (pretrained polar backbone, its file)
    for f in a.polar_backbone:
        pb = Backbone.load(f)
        if pb.layout == "square":
            raise SystemExit(f"--polar-backbone {f}: not a polar backbone")
        if pb.layout in polar:
            raise SystemExit(f"--polar-backbone: two files with the {pb.layout} layout ({polar[pb.layout][1]}, {f})")
        polar[pb.layout] = (pb, f)
    size = backbone.image_size
    scenes = len(a.tasks) * len(a.seeds)
    for u in a.orders:
        obs = {}
        if "sim" in a.source:
            obs["sim"] = sim_observations(a.tasks, a.seeds, size, u)
        ref = None
        for scheme in a.schemes:
            if scheme in POLAR_LAYOUTS:  # a polar layout: its own backbone, tau the exact sector shift
                if scheme in polar:
                    pb = polar[scheme][0]
                else:
                    torch.manual_seed(a.weight_seed)
                    pb = Backbone(image_size=a.image_size, patch=8, layout=scheme)
                policy = random_policy(u, "consistent", pb, a.weight_seed)
            else:
                policy = random_policy(u, scheme, backbone, a.weight_seed)
                sd = policy.state_dict()
                ref = ref or sd
                if any(not torch.equal(sd[k], ref[k]) for k in ref):
                    raise RuntimeError("internal error: the schemes' policies do not share their weights")
            if "image" in a.source:
                base = obs["sim"][0] if "sim" in obs else sim_observations(a.tasks, a.seeds, size, 1)[0]
                obs["image"] = [policy.rotate_observation(base, g) for g in range(u)]
            noise = torch.randn(scenes, *policy.chunk_shape, generator=torch.Generator().manual_seed(0))
            for source in a.source:
                per = measure(policy, obs[source], noise)
                bb = ((polar[scheme][1] if scheme in polar else "random") if scheme in POLAR_LAYOUTS
                      else (a.backbone or "random"))
                print(json.dumps(summarise(u, scheme, source, scenes, per, a.weight_seed, bb)), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
