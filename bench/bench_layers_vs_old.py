"""The cyclic layers of this checkout against those of another checkout (e.g. the commit
before a change), and both against dense torch, timed interleaved in ONE process.

The other checkout's ``cyclic`` package is imported under the module name ``cyclic_old``
(``--against DIR``: a directory holding ``cyclic/``, e.g. a ``git worktree``).  For every
(layer, u, dense width D, rows, mode) case of :mod:`bench.bench_layers` -- the same layers
(``RegularLinear`` on ``path="auto"``, ``RegularMultiheadAttention`` self-attention,
``RegularLayerNorm``, ``RegularMLP``), the same dense twins, the same ``train`` /
``inference`` (and optionally ``forward``) steps -- the new module, the old one (same
``state_dict``) and the dense module(s) are timed round by round in one loop, so machine
noise hits all sides alike.  Output: one JSON line per case with the medians (ms per
call) and the ratios ``new_vs_old``, ``new_vs_dense``, ``old_vs_dense`` (attention:
against the faster of the two dense modules, as bench_layers' targets), then a
``summary`` line counting, for old and new alike, the cases within each target
(training step <= 1.2x dense, inference <= 1.05x dense).

    git worktree add /tmp/cyclic-old HEAD            # before editing
    python3 -m bench.bench_layers_vs_old --against /tmp/cyclic-old --threads 1 --clock thread
    python3 -m bench.bench_layers_vs_old --against /tmp/cyclic-old --quick
"""
import argparse
import importlib.util
import json
import statistics
import sys
import time
from pathlib import Path

import torch

import cyclic
from bench.bench_layers import (CLOCKS, LAYERS, TARGETS, DenseAttention, TorchMHA, _emitter, interleaved, ints,
                                make_step)
from torch import nn


def import_as(directory: str, name: str = "cyclic_old"):
    """Import ``directory/cyclic`` as the top-level package ``name`` (its relative imports
    resolve inside it, so it does not touch this checkout's ``cyclic``)."""
    pkg = Path(directory) / "cyclic"
    spec = importlib.util.spec_from_file_location(name, pkg / "__init__.py", submodule_search_locations=[str(pkg)])
    if spec is None or spec.loader is None:
        raise SystemExit(f"--against {directory}: no cyclic/__init__.py there")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def build(pkg, layer: str, u: int, D: int, args) -> nn.Module:
    """The equivariant module of ``layer`` at dense width ``D`` from package ``pkg``
    (``cyclic`` or ``cyclic_old``), with ``torch.manual_seed(0)`` parameters."""
    C = D // u
    torch.manual_seed(0)
    if layer == "linear":
        return pkg.RegularLinear(C, C, u)
    if layer == "mlp":
        return pkg.RegularMLP(C, args.mlp_ratio * C, C, u)
    if layer == "layernorm":
        return pkg.RegularLayerNorm(C, u)
    if layer == "attention":
        return pkg.RegularMultiheadAttention(C, args.heads, u)
    raise ValueError(layer)


def dense_modules(layer: str, u: int, D: int, args) -> dict:
    C = D // u
    torch.manual_seed(0)
    if layer == "linear":
        return {"dense": nn.Linear(D, D)}
    if layer == "mlp":
        H = args.mlp_ratio * C * u
        return {"dense": nn.Sequential(nn.Linear(D, H), nn.GELU(), nn.Linear(H, D))}
    if layer == "layernorm":
        return {"dense": nn.LayerNorm(D)}
    return {"dense": DenseAttention(D, args.heads), "torch_mha": TorchMHA(D, args.heads)}


def run_case(old_pkg, layer, u, D, rows, args, emit):
    new = build(cyclic, layer, u, D, args)
    old = build(old_pkg, layer, u, D, args)
    old.load_state_dict(new.state_dict())
    dense = dense_modules(layer, u, D, args)
    if layer == "attention":
        x = torch.randn(max(1, rows // args.seq), args.seq, D)
    else:
        x = torch.randn(rows, D)
    g = torch.randn_like(x)
    out = []
    for mode in args.modes:
        steps = {"new": make_step(new, mode, x, g), "old": make_step(old, mode, x, g)}
        steps.update({n: make_step(m, mode, x, g) for n, m in dense.items()})
        ms, rounds, inner = interleaved(steps, args)
        ref = min(ms[n] for n in dense)
        rec = {"layer": layer, "u": u, "width": D, "rows": rows, "mode": mode,
               "ms": {k: round(v, 4) for k, v in ms.items()},
               "ratio": {"new_vs_old": round(ms["new"] / ms["old"], 4), "new_vs_dense": round(ms["new"] / ref, 4),
                         "old_vs_dense": round(ms["old"] / ref, 4)},
               "rounds": rounds, "inner": inner}
        emit(rec)
        out.append(rec)
    return out


def summarise(results) -> dict:
    summ = {}
    for mode, limit in TARGETS.items():
        rs = [r for r in results if r["mode"] == mode]
        if not rs:
            continue
        entry = {"cases": len(rs)}
        for side in ("old", "new"):
            v = [r["ratio"][f"{side}_vs_dense"] for r in rs]
            entry[side] = {"cases_met": sum(x <= limit for x in v), "median": statistics.median(v), "worst": max(v),
                           "missed": [f'{r["layer"]} C{r["u"]} D{r["width"]} rows{r["rows"]}: {x:.2f}'
                                      for r, x in zip(rs, v) if x > limit]}
            for layer in LAYERS:
                lv = [r["ratio"][f"{side}_vs_dense"] for r in rs if r["layer"] == layer]
                if lv:
                    entry[side][f"{layer}_met"] = f"{sum(x <= limit for x in lv)}/{len(lv)}"
        nv = [r["ratio"]["new_vs_old"] for r in rs]
        entry["new_vs_old_median"], entry["new_vs_old_range"] = statistics.median(nv), [min(nv), max(nv)]
        summ[f"{mode}<={limit}x"] = entry
    return {"summary": summ}


def main():
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_layers_vs_old", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", required=True, help="directory holding the other checkout's cyclic/")
    ap.add_argument("--orders", default="4,8,16")
    ap.add_argument("--widths", default=None, help="dense widths (default 128,256,512,1536; --quick 128,512)")
    ap.add_argument("--batches", default=None, help="rows per call (default 64,2048; --quick 64,256)")
    ap.add_argument("--layers", default=",".join(LAYERS))
    ap.add_argument("--modes", default="train,inference")
    ap.add_argument("--seq", type=int, default=32)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--mlp-ratio", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=None, help="max interleaved rounds (default 11; --quick 5)")
    ap.add_argument("--min-rounds", type=int, default=3)
    ap.add_argument("--budget", type=float, default=None, help="seconds of timing per case (default 0.6; --quick 0.1)")
    ap.add_argument("--sample-ms", type=float, default=None, help="ms per sample (default 10; --quick 2)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--clock", choices=tuple(CLOCKS), default="wall",
                    help="wall (default; idle cores) or thread (CPU time of the timing thread; needs --threads 1)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args()
    d = dict(widths="128,256,512,1536", batches="64,2048", rounds=11, budget=0.6, sample_ms=10.0)
    if args.quick:
        d.update(widths="128,512", batches="64,256", rounds=5, budget=0.1, sample_ms=2.0)
    for k, v in d.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.clock == "thread" and args.threads != 1:
        ap.error("--clock thread measures one thread's CPU time: use it with --threads 1")
    args.orders, args.widths, args.batches = ints(args.orders), ints(args.widths), ints(args.batches)
    args.layers = [s for s in args.layers.split(",") if s]
    args.modes = [s for s in args.modes.split(",") if s]
    torch.set_num_threads(args.threads)
    old_pkg = import_as(args.against)
    sink = open(args.json_out, "w") if args.json_out else None
    emit = _emitter(sink)
    t0 = time.perf_counter()
    emit({"config": {k: v for k, v in vars(args).items()}, "torch": torch.__version__, "threads": torch.get_num_threads(),
          "new": str(Path(cyclic.__file__).parent), "old": str(Path(old_pkg.__file__).parent), "targets": TARGETS})
    results = []
    for layer in args.layers:
        for u in args.orders:
            for D in args.widths:
                if D % u or (layer == "attention" and (D // u) % args.heads):
                    continue
                for rows in args.batches:
                    results += run_case(old_pkg, layer, u, D, rows, args, emit)
    summ = summarise(results)
    summ["summary"]["wall_s"] = round(time.perf_counter() - t0, 1)
    emit(summ)
    if sink:
        sink.close()


if __name__ == "__main__":
    main()
