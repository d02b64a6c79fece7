"""End-to-end cost of the three variants (issue 6, part 4): control-step latency, training
throughput and peak training memory, measured side by side in one run.

    python3 -m bench.bench_e2e                       # C_4 / C_8 / C_16, 2 threads (about 3 min)
    python3 -m bench.bench_e2e --quick               # tiny smoke run
    python3 -m bench.bench_e2e --bf16                # also bf16 autocast ratios

Prints JSON lines (one per measurement, then a ``summary`` line with the issue's targets):

* ``latency``: ms per control step = one ``predict_action_chunk`` from raw 64 px images (B = 1:
  the frame-averaged ViT for EquiVLA, the fusion transformer, K Euler steps of the head), i.e.
  the time a robot waits when it re-plans -- the paper's "ms/step" (Table ablation_group_order).
  ``ms_per_executed_action`` divides by the ``n_action_steps`` actions the chunk supplies.
  All (variant, C_u) policies are timed interleaved, round by round; medians.
* ``train``: one optimiser step of ``train.py``'s default configuration (batch 64, 2 noise
  samples per observation, cached frozen-backbone features: forward + backward + AdamW), per
  variant and group order, interleaved; steps/s.  ``equivla_nocache`` recomputes the |G|
  frame-averaged ViT passes every step, as training without the feature cache would.
* ``memory``: peak resident memory (``VmHWM``) of a fresh process that builds the default
  policy and runs 3 training steps, minus its resident memory after the imports -- one process
  per variant (C_8).

Targets (issue 6): EquiVLA C_8 latency <= 1.6x baseline (paper: 3.0x); EquiVLA training
throughput within 1.15x of EquiActor's (paper: 17 h vs 11 h).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import torch

from bench.common import bench_policy as _policy
from bench.common import observations as _obs
from bench.common import interleave as _interleave
from bench.common import train_batch as _train_batch
from models.backbone import Backbone

BACKBONE = "checkpoints/backbone.safetensors"


def _backbone(path):
    return Backbone.load(path) if path and os.path.exists(path) else Backbone()


def _emit(row, sink):
    print(json.dumps(row), flush=True)
    sink.append(row)


def _key(v, u):
    return "baseline" if v == "baseline" else f"{v}_C{u}"


def bench_latency(bb, orders, rounds, bf16, sink):
    gen = torch.Generator().manual_seed(0)
    obs = _obs(1, bb.image_size, gen)
    pols = {}
    for v in ("baseline", "equiactor", "equivla"):
        for u in orders:
            if v == "baseline" and pols:
                continue  # the baseline has no group
            pols[_key(v, u)] = _policy(v, u, bb).eval()
    modes = [False, True] if bf16 else [False]
    res = {}
    with torch.no_grad():
        for m in modes:
            def call(p, m=m):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=m):
                    p.predict_action_chunk(obs)
            med = _interleave({k: (lambda p=p: call(p)) for k, p in pols.items()}, rounds)
            for k, s in med.items():
                res[(k, m)] = s
    base = res[("baseline", False)]
    for (k, m), s in res.items():
        p = pols[k]
        _emit({"bench": "latency", "policy": k, "bf16": m, "ms_per_control_step": round(1e3 * s, 2),
               "ms_per_executed_action": round(1e3 * s / p.config.n_action_steps, 3),
               "ratio_vs_baseline_fp32": round(s / base, 3),
               "ratio_vs_own_fp32": round(s / res[(k, False)], 3)}, sink)
    return res


def bench_train(bb, orders, rounds, batch, noise_samples, bf16, sink):
    gen = torch.Generator().manual_seed(1)
    runs = {}
    for v in ("baseline", "equiactor", "equivla"):
        for u in orders:
            if v == "baseline" and runs:
                continue
            p = _policy(v, u, bb).train()
            opt = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=1e-4)
            runs[_key(v, u)] = (p, opt, _train_batch(p, batch, gen))
    p8 = _policy("equivla", 8, bb).train()
    runs["equivla_nocache_C8"] = (p8, torch.optim.AdamW([q for q in p8.parameters() if q.requires_grad], lr=1e-4),
                                  _train_batch(p8, batch, gen, cached=False))

    def step(p, opt, b, m):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=m):
            loss, _ = p(b, noise_samples=noise_samples)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    res = {}
    for m in ([False, True] if bf16 else [False]):
        fns = {k: (lambda r=r, m=m: step(*r, m)) for k, r in runs.items() if not (m and "nocache" in k)}
        for k, s in _interleave(fns, rounds).items():
            res[(k, m)] = s
    for (k, m), s in res.items():
        _emit({"bench": "train", "policy": k, "bf16": m, "batch": batch, "noise_samples": noise_samples,
               "s_per_step": round(s, 4), "steps_per_s": round(1 / s, 3),
               "ratio_vs_baseline_fp32": round(s / res[("baseline", False)], 3),
               "ratio_vs_own_fp32": round(s / res[(k, False)], 3)}, sink)
    return res


def _proc_status_mib(field):
    """``VmRSS`` / ``VmHWM`` of this process in MiB (``ru_maxrss`` would carry the parent's peak
    over ``fork`` + ``exec``; VmHWM belongs to the new address space)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"{field} not in /proc/self/status")


def memory_child(variant, batch, noise_samples):
    """Runs in a fresh process: peak resident memory of building + 3 training steps, and its
    growth over the resident memory after the imports."""
    rss0 = _proc_status_mib("VmRSS")
    bb = _backbone(BACKBONE)
    p = _policy(variant, 8, bb).train()
    opt = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=1e-4)
    b = _train_batch(p, batch, torch.Generator().manual_seed(2))
    for _ in range(3):
        loss, _ = p(b, noise_samples=noise_samples)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    peak = _proc_status_mib("VmHWM")
    print(json.dumps({"peak_rss_mib": round(peak, 1), "growth_over_imports_mib": round(peak - rss0, 1)}))


def bench_memory(batch, noise_samples, threads, sink):
    for v in ("baseline", "equiactor", "equivla"):
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        # a fresh interpreter running this module (``-m`` from the repository root, as the CLI is run)
        out = subprocess.run([sys.executable, "-m", "bench.bench_e2e", "--memory-child", v, "--batch", str(batch),
                              "--noise-samples", str(noise_samples)], capture_output=True, text=True, env=env,
                             cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        if out.returncode:
            raise SystemExit(f"memory child for {v} failed:\n{out.stderr}")
        r = json.loads(out.stdout.strip().splitlines()[-1])
        _emit({"bench": "memory", "policy": f"{v}_C8" if v != "baseline" else v, "batch": batch,
               "noise_samples": noise_samples, **r}, sink)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_e2e",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--orders", type=int, nargs="+", default=[4, 8, 16])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--noise-samples", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--backbone", default=BACKBONE, help="backbone weights (random init when missing; cost is the same)")
    ap.add_argument("--bf16", action="store_true", help="also time bf16 autocast")
    ap.add_argument("--quick", action="store_true", help="tiny smoke run: C_4 and C_8, 2 rounds, batch 8")
    ap.add_argument("--memory-child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.memory_child:
        return memory_child(a.memory_child, a.batch, a.noise_samples)
    if a.quick:
        a.orders, a.rounds, a.batch = [o for o in a.orders if o <= 8] or [4], 2, 8
    bb = _backbone(a.backbone)
    sink = []
    lat = bench_latency(bb, a.orders, a.rounds, a.bf16, sink)
    tr = bench_train(bb, a.orders, a.rounds, a.batch, a.noise_samples, a.bf16, sink)
    bench_memory(a.batch, a.noise_samples, a.threads, sink)
    summary = {"bench": "summary", "threads": a.threads, "rounds": a.rounds}
    if 8 in a.orders:
        r_lat = lat[("equivla_C8", False)] / lat[("baseline", False)]
        r_tr = tr[("equivla_C8", False)] / tr[("equiactor_C8", False)]
        summary.update({
            "equivla_C8_latency_vs_baseline": round(r_lat, 3), "target_latency_1.6x_met": r_lat <= 1.6,
            "equiactor_C8_latency_vs_baseline": round(lat[("equiactor_C8", False)] / lat[("baseline", False)], 3),
            "equivla_C8_train_step_vs_equiactor": round(r_tr, 3), "target_train_1.15x_met": r_tr <= 1.15,
            "equivla_C8_cache_speedup": round(tr[("equivla_nocache_C8", False)] / tr[("equivla_C8", False)], 3),
            "paper": {"equiactor_latency": 2.3, "equivla_C8_latency": 3.0, "equivla_vs_equiactor_training": 17 / 11}})
    _emit(summary, sink)
    return sink


if __name__ == "__main__":
    main()
