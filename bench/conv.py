"""Cost of the group convolutions (cyclic.conv) against a plain nn.Conv2d.

For each group order, ``LiftingConv2d(C, F, u)`` is timed beside ``nn.Conv2d(C, F*u)`` and
``GroupConv2d(F, F, u)`` beside ``nn.Conv2d(F*u, F*u)`` (the same input and output
channels, kernel size and padding), interleaved round by round in one process; the
medians and their ratios are printed as one JSON object (no asserts).  The overhead is
building the stacked kernel from the tied parameters (rot90 for u in {1, 2, 4}, one einsum
with the cached steerable/interpolation matrices otherwise) and its backward; the
convolution itself is the same single conv2d call.

    python3 -m bench.conv                       # u = 4 and 8, batch 8, 32 x 32, 8 fields
    python3 -m bench.conv --orders 4 8 --fields 16 --size 64 --threads 2
"""
import argparse
import json
import statistics
import time

import torch
from torch import nn

from cyclic.conv import GroupConv2d, LiftingConv2d


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python3 -m bench.conv", description=__doc__)
    ap.add_argument("--orders", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--in-channels", type=int, default=3)
    ap.add_argument("--fields", type=int, default=8)
    ap.add_argument("--kernel-size", type=int, default=5)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--inner", type=int, default=3)
    return ap


def _median_ms(fns: dict, rounds: int, inner: int) -> dict:
    for f in fns.values():  # warm-up
        f()
    times = {n: [] for n in fns}
    for _ in range(rounds):  # interleaved so machine noise hits all alike
        for n, f in fns.items():
            t = time.perf_counter()
            f()
            times[n].append(time.perf_counter() - t)
    return {n: statistics.median(t) / inner * 1e3 for n, t in times.items()}


def _pair(ours: nn.Module, plain: nn.Module, x: torch.Tensor, args) -> dict:
    xg = x.clone().requires_grad_(True)

    def train(m):
        def f():
            for _ in range(args.inner):
                m(xg).sum().backward()
        return f

    def infer(m):
        def f():
            with torch.inference_mode():
                for _ in range(args.inner):
                    m(x)
        return f

    out = {}
    for kind, make in (("train", train), ("inference", infer)):
        med = _median_ms({"cyclic": make(ours), "nn.Conv2d": make(plain)}, args.rounds, args.inner)
        out[kind] = {"ms_cyclic": round(med["cyclic"], 3), "ms_nn_conv2d": round(med["nn.Conv2d"], 3),
                     "ratio": round(med["cyclic"] / med["nn.Conv2d"], 3)}
    out["params"] = {"cyclic": sum(p.numel() for p in ours.parameters()),
                     "nn.Conv2d": sum(p.numel() for p in plain.parameters())}
    return out


def main():
    args = build_parser().parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    ks, Fi, C, B, H = args.kernel_size, args.fields, args.in_channels, args.batch, args.size
    results = {}
    for u in args.orders:
        lift = LiftingConv2d(C, Fi, u, kernel_size=ks)
        conv = GroupConv2d(Fi, Fi, u, kernel_size=ks)
        res = {"basis": lift.basis,
               "lifting": _pair(lift, nn.Conv2d(C, Fi * u, ks, padding=ks // 2), torch.randn(B, C, H, H), args),
               "group": _pair(conv, nn.Conv2d(Fi * u, Fi * u, ks, padding=ks // 2), torch.randn(B, Fi * u, H, H), args)}
        results[f"u={u}"] = res
        print(f"u={u} ({lift.basis}): lifting train x{res['lifting']['train']['ratio']} "
              f"inference x{res['lifting']['inference']['ratio']} | group train x{res['group']['train']['ratio']} "
              f"inference x{res['group']['inference']['ratio']}  (time ratio cyclic / nn.Conv2d)", flush=True)
    print(json.dumps({"config": {"in_channels": C, "fields": Fi, "kernel_size": ks, "batch": B, "size": H,
                                 "threads": args.threads, "rounds": args.rounds, "inner": args.inner},
                      "results": results}, indent=1))


if __name__ == "__main__":
    main()
