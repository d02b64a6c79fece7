"""Cost of the block-circulant regular -> regular layer against a plain nn.Linear.

Both layers have the same dense shape (C_in*u -> C_out*u); they are timed side by side,
interleaved round by round, in one process, and the medians compared.  Prints one JSON
object.  escnn's Linear is timed too when escnn imports (it needs gfortran and
numpy < 2 to install); otherwise it is reported as skipped.

    python3 -m bench.bench_linear            # C_8, 24 -> 48 fields, batch 2048, 2 threads
"""
import argparse
import json
import statistics
import time

import torch
from torch import nn

from cyclic import RegularLinear


def timeit(fn, reps):
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_linear", description=__doc__)
    ap.add_argument("--order", type=int, default=8)
    ap.add_argument("--in-fields", type=int, default=24)
    ap.add_argument("--out-fields", type=int, default=48)
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--inner", type=int, default=10)
    return ap


def _escnn_layer(u: int, in_fields: int, out_fields: int):
    """``(callable (B, in_fields*u) -> (B, out_fields*u) or None, status)``: escnn's regular
    ``Linear`` when escnn is installed (the optional reference)."""
    try:  # optional reference
        from escnn import gspaces, nn as enn  # type: ignore

        gs = gspaces.no_base_space(torch.nn.Identity() and __import__("escnn").group.cyclic_group(u))
        fin = enn.FieldType(gs, [gs.regular_repr] * in_fields)
        fout = enn.FieldType(gs, [gs.regular_repr] * out_fields)
        esc = enn.Linear(fin, fout)
        return (lambda x, m=esc, t=fin: m(enn.GeometricTensor(x, t)).tensor), "timed"
    except Exception as e:  # noqa: BLE001
        return None, f"skipped: {type(e).__name__}: {e}"[:200]


def _time_layers(layers: dict, x, xg, args) -> dict:
    """Per kind (``train``: forward + backward on ``xg``; ``inference``: forward on ``x`` under
    inference mode) the median ms per call of each layer, interleaved over ``args.rounds``
    rounds of ``args.inner`` calls, and the ratios to ``nn.Linear``."""
    def train_step(m):
        def f():
            for _ in range(args.inner):
                y = m(xg)
                y.sum().backward()
        return f

    def infer(m):
        def f():
            with torch.inference_mode():
                for _ in range(args.inner):
                    m(x)
        return f

    results = {}
    for kind, make in (("train", train_step), ("inference", infer)):
        fns = {name: make(m) for name, m in layers.items()}
        for f in fns.values():  # warm-up
            f()
        times = {name: [] for name in fns}
        for _ in range(args.rounds):  # interleave so machine noise hits all alike
            for name, f in fns.items():
                times[name] += timeit(f, 1)
        med = {name: statistics.median(t) / args.inner * 1e3 for name, t in times.items()}
        results[kind] = {"ms_per_call": med, "ratio_vs_nn_linear": {n: med[n] / med["nn.Linear"] for n in med if n != "nn.Linear"}}
    return results


def main():
    args = build_parser().parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    u = args.order
    din, dout = args.in_fields * u, args.out_fields * u
    layers = {"nn.Linear": nn.Linear(din, dout), "cyclic.RegularLinear": RegularLinear(args.in_fields, args.out_fields, u)}
    esc, escnn_status = _escnn_layer(u, args.in_fields, args.out_fields)
    if esc is not None:
        layers["escnn.nn.Linear"] = esc
    x = torch.randn(args.batch, din)
    xg = x.clone().requires_grad_(True)
    results = _time_layers(layers, x, xg, args)
    out = {
        "config": {"u": u, "in_fields": args.in_fields, "out_fields": args.out_fields, "dense": [din, dout],
                   "batch": args.batch, "threads": args.threads, "rounds": args.rounds, "inner": args.inner},
        "train_ratio": results["train"]["ratio_vs_nn_linear"]["cyclic.RegularLinear"],
        "inference_ratio": results["inference"]["ratio_vs_nn_linear"]["cyclic.RegularLinear"],
        "targets": {"train_ratio": 1.2, "inference_ratio": 1.05},
        "free_parameters": {"nn.Linear": din * dout + dout, "cyclic.RegularLinear": layers["cyclic.RegularLinear"].num_free_parameters()},
        "escnn": escnn_status,
        "details": results,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
