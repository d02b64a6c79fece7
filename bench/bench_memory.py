"""Peak memory of training and inference for each variant (issue 19, target 7), this checkout
against another commit's, one fresh process per measurement.

    git worktree add /tmp/mem-old b1ff956
    python3 -m bench.bench_memory --old /tmp/mem-old          # about 2 min on 1 thread
    python3 -m bench.bench_memory                              # this checkout only

Each measurement runs in a fresh interpreter whose ``sys.path`` starts with the checkout
measured, so ``models`` and ``cyclic`` are that checkout's.  It reads its resident memory
after the imports (``VmRSS``), then builds the policy on a randomly initialised backbone (the
same size as a trained one) and runs

* ``train``: ``train.py``'s training step -- cached frozen-backbone features of a batch of
  ``--batch`` random observations, ``--noise-samples`` flow-matching draws per observation,
  forward, backward, AdamW -- three times;
* ``infer``: ``predict_action_chunk`` on ``--infer-batch`` raw observations under ``no_grad``
  (the control step: the frame-averaged ViT for EquiVLA, the fusion, the Euler steps of the
  head), three times;

and prints its peak resident memory (``VmHWM``, the new address space's own high-water mark)
and the growth of that peak over the resident memory after the imports.  Memory does not
depend on the other jobs on the machine, so, unlike the timings, these figures are not
interleaved.  JSON lines, one per (side, variant, mode), then ``summary`` with the new / old
ratios of the growth.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

VARIANTS = ("baseline", "equiactor", "equivla")
MODES = ("train", "infer")
HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # this checkout


# The child restates bench_e2e._proc_status_mib and bench.common.observations on purpose: it
# must import nothing of this checkout's bench/ or models/, whose import would put this
# checkout's code into the other checkout's measurement.
def _status_mib(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"{field} not in /proc/self/status")


def child(checkout: str, mode: str, variant: str, u: int, batch: int, noise_samples: int, infer_batch: int):
    """One measurement, in a fresh process (see the module docstring)."""
    sys.path[0] = os.path.abspath(checkout)  # (run as a script, sys.path[0] was bench/)
    import numpy as np
    import torch

    from models.backbone import Backbone
    from models.policy import build_policy
    torch.set_num_threads(1)
    rss0 = _status_mib("VmRSS")
    torch.manual_seed(0)
    p = build_policy(variant, u, backbone=Backbone())
    g = np.random.default_rng(0)  # memory does not depend on the statistics: fit on noise
    p.fit_normalizer(g.normal(size=(256, p.state_dim)).astype(np.float32) * 0.1,
                     g.normal(size=(256, p.action_dim)).astype(np.float32) * 0.02)
    gen = torch.Generator().manual_seed(1)
    B = batch if mode == "train" else infer_batch
    size = p.backbone.image_size
    ob = dict(top=torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=gen),
              wrist=torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=gen),
              state=torch.randn(B, p.state_dim, generator=gen) * 0.2,
              instruction=["put the red block on the blue pad"] * B)
    if mode == "train":
        p.train()
        opt = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=1e-4)
        actions = torch.randn(B, p.config.horizon, p.action_dim, generator=gen) * 0.02
        if getattr(p.config, "control", "relative") == "absolute":  # unit yaw (cos, sin) entries
            ang = torch.rand(B, p.config.horizon, generator=gen) * 2 * torch.pi
            actions[..., 3], actions[..., 4] = ang.cos(), ang.sin()
        with torch.no_grad():
            feats = p.encode_frames(ob["top"], ob["wrist"])
        b = dict(features=feats, state=ob["state"], actions=actions, instruction=ob["instruction"])
        for _ in range(3):
            loss, _ = p(b, noise_samples=noise_samples)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    else:
        p.eval()
        with torch.no_grad():
            for _ in range(3):
                p.predict_action_chunk(ob)
    peak = _status_mib("VmHWM")
    print(json.dumps({"peak_rss_mib": round(peak, 1), "growth_over_imports_mib": round(peak - rss0, 1),
                      "trainable_parameters": sum(q.numel() for q in p.parameters() if q.requires_grad)}))


def measure(checkout, mode, variant, a) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", checkout, mode, variant, "--order", str(a.order),
           "--batch", str(a.batch), "--noise-samples", str(a.noise_samples), "--infer-batch", str(a.infer_batch)]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=checkout,
                         env=dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1"))
    if out.returncode:
        raise SystemExit(f"measurement {mode} {variant} in {checkout} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_memory", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", default=None, help="a checkout of another commit (git worktree add DIR REV)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--order", type=int, default=8, help="group order u (EquiActor, EquiVLA)")
    ap.add_argument("--batch", type=int, default=64, help="training batch (train.py's default)")
    ap.add_argument("--noise-samples", type=int, default=2, help="flow-matching draws per observation")
    ap.add_argument("--infer-batch", type=int, default=1, help="observations per control step")
    ap.add_argument("--child", nargs=3, metavar=("CHECKOUT", "MODE", "VARIANT"), default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    for name in ("order", "batch", "noise_samples", "infer_batch"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(a, name)}")
    if a.child:
        checkout, mode, variant = a.child
        return child(checkout, mode, variant, a.order, a.batch, a.noise_samples, a.infer_batch)
    if a.old is not None and not os.path.isfile(os.path.join(a.old, "models", "policy.py")):
        ap.error(f"--old {a.old}: not a checkout of this project (no models/policy.py)")
    sides = {"new": HERE, **({"old": os.path.abspath(a.old)} if a.old else {})}
    res = {}
    for v in a.variants:
        for mode in MODES:
            for side, path in sides.items():
                r = measure(path, mode, v, a)
                res[(side, v, mode)] = r
                print(json.dumps({"bench": "memory", "side": side, "variant": v, "mode": mode,
                                  "order": None if v == "baseline" else a.order,
                                  "batch": a.batch if mode == "train" else a.infer_batch, **r}), flush=True)
    summary = {"bench": "summary", "noise_samples": a.noise_samples}
    if "old" in sides:
        summary["growth_new_over_old"] = {
            f"{v}_{m}": round(res[("new", v, m)]["growth_over_imports_mib"]
                              / max(res[("old", v, m)]["growth_over_imports_mib"], 1e-9), 3)
            for v in a.variants for m in MODES}
    print(json.dumps(summary), flush=True)
    return res


if __name__ == "__main__":
    main()
