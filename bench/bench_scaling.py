"""How cost grows (issue 19, target 6): step time and training memory against group order,
width, tokens and batch, for the cyclic layers, the action head and the whole policy.

    python3 -m bench.bench_scaling --out docs/perf/scaling.jsonl --plot docs/perf/scaling.png
    python3 -m bench.bench_scaling --quick                     # smoke run (seconds)

Sweeps (one JSON line per point; the sides of a point are timed interleaved, round by round):

* ``layer``  -- ``cyclic.RegularLinear`` on its ``dense`` (block-circulant matrix) and
  ``fourier`` (irrep basis) paths against ``nn.Linear`` of the same dense width D = fields x u:
  against u (C_2..C_32 at D = 512), against D (64..4096 at C_8) and against rows (tokens x
  batch, 16..1024 at C_8, D = 512); 256 rows unless swept.
* ``attention`` -- ``cyclic.RegularMultiheadAttention`` (self-attention, 4 heads) against a dense
  module with the same q/k/v/out projections and ``scaled_dot_product_attention``, against the
  sequence length (16..1024 tokens, batch 4, C_8, D = 128) and against u (D = 128, 64 tokens).
* ``head``   -- the action heads (``bench.bench_head.build_heads``: the baseline DiT, EquiActor
  with the invariant context, EquiActor with EquiVLA's equivariant context; dense width 128,
  the policy defaults otherwise): training step against u (C_2..C_32, batch 64), against the
  batch (8..256, C_8) and against the number of top context tokens (16..1024, C_8, batch 64).
* ``policy`` -- the whole policy's training step (``train.py``'s: cached backbone features,
  2 noise samples, AdamW; random backbone of the default size) against u (C_2..C_16 for
  EquiActor and EquiVLA, the baseline as the reference) and against the batch (16..256, C_8).

Per side: ``ms`` -- median CPU time of the calling thread per call (``time.thread_time``;
torch runs on that one thread here: ``--threads 1``), so other jobs on the machine slow the
wall clock but hardly this figure; ``act_mib`` -- the training step's activation memory,
the bytes of the distinct storages autograd saves for the backward pass
(``torch.autograd.graph.saved_tensors_hooks``; deterministic); ``param_mib``.  Inference
time (``infer_ms``, ``no_grad``) for the layers.  The peak resident memory of whole
processes is ``bench.bench_memory``'s.  No timing asserts anywhere.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import torch
import torch.nn.functional as F
from torch import nn

from cyclic import RegularLinear, RegularMultiheadAttention


# ----------------------------------------------------------------------------- measurement


def saved_mib(fn) -> float:
    """MiB of the distinct storages autograd saves while ``fn()`` runs its forward pass (the
    activation memory of a training step; ``fn`` returns the loss, whose backward is run)."""
    seen = {}

    def pack(t):
        try:
            st = t.untyped_storage()
            seen[(st.data_ptr(), st.nbytes())] = st.nbytes()
        except (RuntimeError, NotImplementedError):  # tensors without storage (sparse / nested)
            pass
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = fn()
    loss.backward()
    return sum(seen.values()) / 2 ** 20


def _inner(fn, budget: float) -> int:
    """Calls per sample so that one sample takes about ``budget`` CPU seconds."""
    t = time.thread_time()
    fn()
    dt = max(time.thread_time() - t, 1e-6)
    return max(1, min(200, int(budget / dt)))


def interleaved(fns: dict, rounds: int, budget: float) -> dict:
    """Median thread-CPU ms per call of each fn, round-robin over ``rounds`` samples."""
    inner = {k: _inner(f, budget) for k, f in fns.items()}  # also the warm-up
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t = time.thread_time()
            for _ in range(inner[k]):
                f()
            times[k].append((time.thread_time() - t) / inner[k])
    return {k: round(1e3 * statistics.median(v), 4) for k, v in times.items()}


def _mib(m: nn.Module) -> float:
    return round(sum(p.numel() * p.element_size() for p in m.parameters()) / 2 ** 20, 3)


# ----------------------------------------------------------------------------- layers


class DenseAttention(nn.Module):
    """Self-attention with plain q/k/v/out projections and ``scaled_dot_product_attention``."""

    def __init__(self, D: int, heads: int):
        super().__init__()
        self.h = heads
        self.qkv, self.out = nn.Linear(D, 3 * D), nn.Linear(D, D)

    def forward(self, x):
        B, N, D = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, self.h, D // self.h).permute(2, 0, 3, 1, 4)
        return self.out(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, D))


def _layer_sides(u: int, D: int):
    torch.manual_seed(0)
    return {"dense_torch": nn.Linear(D, D), "cyclic_dense": RegularLinear(D // u, D // u, u, path="dense"),
            "cyclic_fourier": RegularLinear(D // u, D // u, u, path="fourier")}


def _attn_sides(u: int, D: int, heads: int):
    torch.manual_seed(0)
    return {"dense_torch": DenseAttention(D, heads), "cyclic": RegularMultiheadAttention(D // u, heads, u)}


def measure_point(sides: dict, x: torch.Tensor, rounds: int, budget: float, infer: bool) -> dict:
    """Training step (forward + backward of ``out.square().mean()``), its activation memory and,
    with ``infer``, the ``no_grad`` inference time of each module in ``sides`` on input ``x``."""
    xg = x.clone().requires_grad_(True)

    def step(m):
        def f():
            m.zero_grad(set_to_none=True)
            m(xg).square().mean().backward()
        return f

    def loss(m):
        return lambda: m(xg).square().mean()

    def inf(m):
        def f():
            with torch.no_grad():
                m(x)
        return f

    for m in sides.values():
        m.train()
    out = {"ms": interleaved({k: step(m) for k, m in sides.items()}, rounds, budget),
           "act_mib": {k: round(saved_mib(loss(m)), 3) for k, m in sides.items()},
           "param_mib": {k: _mib(m) for k, m in sides.items()}}
    if infer:
        for m in sides.values():
            m.eval()
        out["infer_ms"] = interleaved({k: inf(m) for k, m in sides.items()}, rounds, budget)
    return out


def sweep_layers(a, emit):
    S = a.sizes
    for u in S["orders"]:
        emit({"bench": "layer", "sweep": "order", "u": u, "width": S["width"], "rows": S["rows"],
              **measure_point(_layer_sides(u, S["width"]), torch.randn(S["rows"], S["width"]), a.rounds, a.budget, True)})
    for D in S["widths"]:
        emit({"bench": "layer", "sweep": "width", "u": 8, "width": D, "rows": S["rows"],
              **measure_point(_layer_sides(8, D), torch.randn(S["rows"], D), a.rounds, a.budget, True)})
    for n in S["row_list"]:
        emit({"bench": "layer", "sweep": "rows", "u": 8, "width": S["width"], "rows": n,
              **measure_point(_layer_sides(8, S["width"]), torch.randn(n, S["width"]), a.rounds, a.budget, True)})
    D, h = S["attn_width"], 4
    for n in S["seq_list"]:
        emit({"bench": "attention", "sweep": "tokens", "u": 8, "width": D, "batch": 4, "tokens": n,
              **measure_point(_attn_sides(8, D, h), torch.randn(4, n, D), a.rounds, a.budget, True)})
    for u in S["orders"]:
        if (D // u) % h:
            continue
        emit({"bench": "attention", "sweep": "order", "u": u, "width": D, "batch": 4, "tokens": 64,
              **measure_point(_attn_sides(u, D, h), torch.randn(4, 64, D), a.rounds, a.budget, True)})


# ----------------------------------------------------------------------------- action heads


def sweep_heads(a, emit):
    from bench.bench_head import _context_sizes, build_heads, make_inputs
    S = a.sizes
    base = _context_sizes(a.quick)
    W, depth, heads, horizon, cond = S["head"]

    def point(u, B, top_tokens):
        sizes = dict(base, top_tokens=top_tokens)
        _, models = build_heads(u, W, depth, heads, horizon, cond, sizes["ctx_dim"], 8)
        fns, losses = {}, {}
        for v, m in models.items():
            d = make_inputs(v, B, u, W, horizon, sizes, 8, grad=True)
            opt = torch.optim.AdamW(m.parameters(), lr=1e-4)
            m.train()

            def lossf(m=m, d=d):
                v_ = m.velocity(d["noisy"], d["k"], d["ctx"], d["state"], d["cmask"], d["inv"], d["imask"], d["extra"])
                return (v_ - d["target"]).pow(2).mean()

            def stepf(m=m, opt=opt, lossf=lossf):
                opt.zero_grad(set_to_none=True)
                lossf().backward()
                opt.step()
            fns[v], losses[v] = stepf, lossf
        return {"ms": interleaved(fns, a.rounds, a.budget),
                "act_mib": {v: round(saved_mib(f), 3) for v, f in losses.items()},
                "param_mib": {v: _mib(m) for v, m in models.items()}}

    for u in S["head_orders"]:
        emit({"bench": "head", "sweep": "order", "u": u, "width": W, "batch": S["head_batch"],
              "top_tokens": base["top_tokens"], **point(u, S["head_batch"], base["top_tokens"])})
    for B in S["head_batches"]:
        emit({"bench": "head", "sweep": "batch", "u": 8, "width": W, "batch": B, "top_tokens": base["top_tokens"],
              **point(8, B, base["top_tokens"])})
    for n in S["head_tokens"]:
        emit({"bench": "head", "sweep": "tokens", "u": 8, "width": W, "batch": S["head_batch"], "top_tokens": n,
              **point(8, S["head_batch"], n)})


# ----------------------------------------------------------------------------- whole policy


def sweep_policy(a, emit):
    from bench.common import bench_policy as _policy
    from bench.common import train_batch as _train_batch
    from models.backbone import Backbone
    S = a.sizes
    bb = Backbone() if not a.quick else Backbone(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)

    def point(pairs, B):
        fns, losses, params = {}, {}, {}
        for name, (v, u) in pairs.items():
            p = _policy(v, u, bb).train()
            opt = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=1e-4)
            b = _train_batch(p, B, torch.Generator().manual_seed(1))

            def lossf(p=p, b=b):
                return p(b, noise_samples=2)[0]

            def stepf(opt=opt, lossf=lossf):
                opt.zero_grad(set_to_none=True)
                lossf().backward()
                opt.step()
            fns[name], losses[name] = stepf, lossf
            params[name] = round(sum(q.numel() * q.element_size() for q in p.parameters() if q.requires_grad) / 2 ** 20, 3)
        return {"ms": interleaved(fns, a.rounds, a.budget),
                "act_mib": {k: round(saved_mib(f), 3) for k, f in losses.items()}, "trainable_param_mib": params}

    for u in S["policy_orders"]:
        emit({"bench": "policy", "sweep": "order", "u": u, "batch": S["policy_batch"],
              **point({"baseline": ("baseline", u), "equiactor": ("equiactor", u), "equivla": ("equivla", u)},
                      S["policy_batch"])})
    for B in S["policy_batches"]:
        emit({"bench": "policy", "sweep": "batch", "u": 8, "batch": B,
              **point({"baseline": ("baseline", 8), "equiactor": ("equiactor", 8), "equivla": ("equivla", 8)}, B)})


# ----------------------------------------------------------------------------- plot


def plot(rows: list, path: str) -> None:
    """One figure: a column per (bench, sweep), time on top and activation memory below, log axes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    xkey = {"order": "u", "width": "width", "rows": "rows", "batch": "batch"}  # "tokens": per bench
    panels = []
    for r in rows:
        key = (r["bench"], r["sweep"])
        if key not in panels:
            panels.append(key)
    fig, axes = plt.subplots(2, len(panels), figsize=(3.1 * len(panels), 6), squeeze=False)
    for j, (b, s) in enumerate(panels):
        pts = [r for r in rows if (r["bench"], r["sweep"]) == (b, s)]
        xk = xkey.get(s) or ("tokens" if b == "attention" else "top_tokens")
        xs = [r[xk] for r in pts]
        for i, metric in enumerate(("ms", "act_mib")):
            ax = axes[i][j]
            for side in pts[0][metric]:
                ax.plot(xs, [r[metric][side] for r in pts], marker="o", ms=3, label=side)
            ax.set_xscale("log", base=2)
            ax.set_yscale("log")
            ax.set_xlabel(xk)
            ax.set_title(f"{b}: {'train step ms' if metric == 'ms' else 'activation MiB'}", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
            if i == 0 and (j == 0 or b != panels[j - 1][0]):  # one legend per bench, on its first panel
                ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# ----------------------------------------------------------------------------- CLI

FULL = dict(orders=[2, 4, 8, 16, 32], width=512, widths=[64, 128, 256, 512, 1024, 2048, 4096], rows=256,
            row_list=[16, 64, 256, 1024], attn_width=128, seq_list=[16, 64, 256, 1024],
            head=(128, 4, 4, 16, 128), head_orders=[2, 4, 8, 16, 32], head_batch=64, head_batches=[8, 32, 64, 256],
            head_tokens=[16, 64, 256, 1024], policy_orders=[2, 4, 8, 16], policy_batch=64,
            policy_batches=[16, 64, 256])
QUICK = dict(orders=[2, 4], width=64, widths=[64, 128], rows=16, row_list=[16, 32], attn_width=32, seq_list=[8, 16],
             head=(32, 1, 2, 4, 32), head_orders=[2, 4], head_batch=4, head_batches=[4], head_tokens=[16],
             policy_orders=[4], policy_batch=4, policy_batches=[4])
PARTS = {"layers": sweep_layers, "heads": sweep_heads, "policy": sweep_policy}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_scaling", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--budget", type=float, default=0.05, help="CPU seconds per timing sample")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="tiny sizes, 2 rounds (a smoke run)")
    ap.add_argument("--out", default=None, help="also write the JSON lines here")
    ap.add_argument("--plot", default=None, help="write the figure here (.png)")
    a = ap.parse_args(argv)
    if a.rounds < 1 or not (a.budget > 0 and math.isfinite(a.budget)) or a.threads < 1:
        ap.error(f"--rounds and --threads must be >= 1 and --budget > 0 (got {a.rounds}, {a.threads}, {a.budget})")
    if a.threads != 1:
        print(json.dumps({"warning": "time.thread_time counts the calling thread only: with --threads > 1 the "
                                     "intra-op workers' time is not counted"}), flush=True)
    torch.set_num_threads(a.threads)
    if a.quick:
        a.rounds, a.budget = 2, 0.005
    a.sizes = QUICK if a.quick else FULL
    rows = []
    sink = open(a.out, "w") if a.out else None

    def emit(row):
        rows.append(row)
        line = json.dumps(row)
        print(line, flush=True)
        if sink:
            sink.write(line + "\n")
            sink.flush()

    emit({"bench": "config", "threads": a.threads, "rounds": a.rounds, "budget_s": a.budget, "quick": a.quick,
          "torch": torch.__version__, "clock": "time.thread_time"})
    try:
        for part in a.parts:
            PARTS[part](a, emit)
    finally:
        if sink:
            sink.close()
    if a.plot:
        plot([r for r in rows if "sweep" in r], a.plot)
    return rows


if __name__ == "__main__":
    main()
