"""Cost of the cyclic layers against dense torch layers of EQUAL dense dimensions.

For every group order u (C_u), dense width D (= fields * u) and number of rows (tokens)
it times, interleaved round by round in one process so machine noise hits both sides
alike, and reports medians:

* ``linear``: ``cyclic.RegularLinear(D/u -> D/u)`` on both execution paths --
  ``dense`` (block-circulant matrix + F.linear) and ``fourier`` (irrep basis, about u
  times fewer multiply-adds) -- against ``nn.Linear(D, D)``; ``eq`` is the path that
  ``path="auto"`` picks (``cyclic.linear.auto_path``);
* ``attention``: ``cyclic.RegularMultiheadAttention`` (self-attention, fused Q/K/V)
  against a plain dense module with the same q/k/v/out projections and
  ``scaled_dot_product_attention`` (``dense``, the reference for the targets) and
  ``nn.MultiheadAttention`` (``torch_mha``); input ``(rows/seq, seq, D)``;
* ``layernorm``: ``cyclic.RegularLayerNorm`` against ``nn.LayerNorm(D)``;
* ``mlp``: ``cyclic.RegularMLP(D/u -> ratio*D/u -> D/u)`` against Linear-GELU-Linear.

Modes: ``forward`` (train mode, grad enabled, forward only), ``train`` (forward +
backward with a fixed output gradient, parameter and input gradients computed), and
``inference`` (eval mode under ``torch.no_grad``).  With ``--bf16-orders`` cases (default
C_8) the same modules also run under ``torch.autocast('cpu', dtype=torch.bfloat16)``
inside the same interleaving (``*_bf16`` sides).  ``--compile`` adds ``torch.compile``d
sides (slow to warm up: combine with ``--quick`` or few widths).

Output: one JSON line per (layer, u, width, rows, mode) case with the medians in ms per
call and the ratios equivariant / dense; JSON lines with the construction time of
wide layers (RegularLinear and a mixed-rep EquivariantLinear at dense width 1536) and
the escnn status (timed side by side when ``import escnn`` works, else skipped); and a
final ``summary`` line saying, for each target -- training step <= 1.2x dense,
inference <= 1.05x dense (attention: against the faster of ``dense`` and
``torch_mha``) -- in how many cases it is met and which cases miss it, and where the
Fourier path beats the dense-expanded one.  Wall-clock timings on a machine busy with
other work are not meaningful (small multi-threaded ops suffer most): run it on idle
cores, or time CPU time with ``--threads 1 --clock thread``.

    python3 -m bench.bench_layers                  # full grid, 2 threads (a few minutes)
    python3 -m bench.bench_layers --quick          # tiny smoke run (well under a minute)
    python3 -m bench.bench_layers --orders 8 --widths 1536 --batches 64,2048 --layers linear
    python3 -m bench.bench_layers --quick --compile --json-out /tmp/layers.jsonl
"""
import argparse
import json
import statistics
import time

import torch
import torch.nn.functional as F
from torch import nn

from cyclic import EquivariantLinear, RegularLayerNorm, RegularLinear, RegularMLP, RegularMultiheadAttention, Rep
from cyclic.linear import auto_path

TARGETS = {"train": 1.2, "inference": 1.05}
MODES = ("forward", "train", "inference")
LAYERS = ("linear", "attention", "layernorm", "mlp")


def ints(s):
    return [int(v) for v in str(s).split(",") if v.strip()]


class DenseAttention(nn.Module):
    """Plain multi-head self-attention with separate q/k/v/out projections (the dense
    twin of RegularMultiheadAttention before any equivariant structure)."""

    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v, self.out = (nn.Linear(dim, dim) for _ in range(4))

    def forward(self, x):
        q, k, v = (t.unflatten(-1, (self.heads, -1)).transpose(1, 2) for t in (self.q(x), self.k(x), self.v(x)))
        return self.out(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).flatten(-2))


class TorchMHA(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.mha = nn.MultiheadAttention(dim, heads, batch_first=True)

    def forward(self, x):
        return self.mha(x, x, x, need_weights=False)[0]


def build_modules(layer, u, D, args):
    """(dense sides, equivariant sides) as dicts name -> module, the name of the
    equivariant side that ``path="auto"`` runs (in fp32 eager mode), and the
    ``path="auto"`` module itself (for the bf16 and compiled sides, where auto picks
    the dense path)."""
    C = D // u
    torch.manual_seed(0)
    if layer == "linear":
        dense = {"dense": nn.Linear(D, D)}
        eq = {"eq_dense_path": RegularLinear(C, C, u, path="dense"), "eq_fourier_path": RegularLinear(C, C, u, path="fourier")}
        eq["eq_fourier_path"].load_state_dict(eq["eq_dense_path"].state_dict())
        auto = "eq_fourier_path" if auto_path(C, C, u) == "fourier" else "eq_dense_path"
        auto_module = RegularLinear(C, C, u, path="auto")
        auto_module.load_state_dict(eq["eq_dense_path"].state_dict())
        return dense, eq, auto, auto_module
    elif layer == "mlp":
        H = args.mlp_ratio * C
        dense = {"dense": nn.Sequential(nn.Linear(D, H * u), nn.GELU(), nn.Linear(H * u, D))}
        eq = {"eq": RegularMLP(C, H, C, u)}
        auto = "eq"
    elif layer == "layernorm":
        dense = {"dense": nn.LayerNorm(D)}
        eq = {"eq": RegularLayerNorm(C, u)}
        auto = "eq"
    elif layer == "attention":
        dense = {"dense": DenseAttention(D, args.heads), "torch_mha": TorchMHA(D, args.heads)}
        eq = {"eq": RegularMultiheadAttention(C, args.heads, u)}
        auto = "eq"
    else:
        raise ValueError(layer)
    return dense, eq, auto, eq[auto]


def make_step(module, mode, x, g, bf16=False):
    """A no-argument function running one call of ``module`` in ``mode``."""
    params = [p for p in module.parameters()]
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else None
    if mode == "inference":
        module.eval()

        def step():
            with torch.no_grad():
                if ctx:
                    with ctx():
                        return module(x)
                return module(x)
        return step
    module.train()
    xg = x.detach().clone().requires_grad_(True)
    if mode == "forward":
        def step():
            if ctx:
                with ctx():
                    return module(xg)
            return module(xg)
        return step

    def step():
        for p in params:
            p.grad = None
        xg.grad = None
        if ctx:
            with ctx():
                y = module(xg)
        else:
            y = module(xg)
        y.backward(g if y.dtype == g.dtype else g.to(y.dtype))
    return step


CLOCKS = {"wall": time.perf_counter, "thread": time.thread_time}


def interleaved(steps, args):
    """Median ms per call of each step, timed round by round (rotating the order), on the
    clock ``args.clock`` (``"wall"``: ``time.perf_counter``; ``"thread"``: the CPU time of
    this thread, ``time.thread_time``, which with one torch thread is the whole work of a
    step and does not count time the step spent preempted by other processes)."""
    clock = CLOCKS[getattr(args, "clock", "wall")]
    names = list(steps)
    t1 = {}
    for n in names:  # warm-up, and a first estimate of the cost of one call
        t = clock()
        steps[n]()
        t1[n] = clock() - t
        if t1[n] < args.budget / 3:  # cheap: estimate again without first-call costs
            t = clock()
            steps[n]()
            t1[n] = clock() - t
    inner = max(1, int(args.sample_ms / 1e3 / max(max(t1.values()), 1e-6)))
    round_cost = inner * sum(t1.values())
    rounds = max(args.min_rounds, min(args.rounds, int(args.budget / max(round_cost, 1e-9))))
    times = {n: [] for n in names}
    for r in range(rounds):
        for n in names[r % len(names):] + names[:r % len(names)]:
            f = steps[n]
            t = clock()
            for _ in range(inner):
                f()
            times[n].append((clock() - t) / inner)
    return {n: statistics.median(v) * 1e3 for n, v in times.items()}, rounds, inner


def try_escnn(u, C):
    try:
        import escnn  # type: ignore  # noqa: F401
        from escnn import gspaces, nn as enn  # type: ignore

        gs = gspaces.no_base_space(escnn.group.cyclic_group(u))
        ft = enn.FieldType(gs, [gs.regular_repr] * C)
        m = enn.Linear(ft, ft)

        class Wrap(nn.Module):
            def __init__(self):
                super().__init__()
                self.m = m

            def forward(self, x):
                return self.m(enn.GeometricTensor(x, ft)).tensor
        return Wrap(), "timed"
    except Exception as e:  # noqa: BLE001
        return None, f"skipped: {type(e).__name__}: {e}"[:200]


def _mode_steps(layer, u, D, rows, mode, modules: dict, auto_module, dense_module, compiled: dict, x, g,
                bf16: bool, compile_failures: list) -> dict:
    """The timed steps of one mode: every module of ``modules``, with ``bf16`` (not in forward
    mode) the bf16-autocast dense and equivariant sides, and the ``compiled`` ones (compiled
    here; a failure is recorded in ``compile_failures`` and the step dropped)."""
    steps = {}
    for n, m in modules.items():
        steps[n] = make_step(m, mode, x, g)
    if bf16 and mode != "forward":
        steps["dense_bf16"] = make_step(dense_module, mode, x, g, bf16=True)
        steps["eq_bf16"] = make_step(auto_module, mode, x, g, bf16=True)
    for n, m in compiled.items():
        key = (layer, u, D, rows, mode, n)
        try:
            cm = torch.compile(m, dynamic=False)
            f = make_step(cm, mode, x, g)
            f()  # compile now, so a failure is reported instead of timed
            steps[n] = f
        except Exception as e:  # noqa: BLE001
            compile_failures.append({"case": key, "error": f"{type(e).__name__}: {e}"[:300]})
    return steps


def _ratios(layer, ms: dict, auto: str) -> dict:
    """Cost ratios of one case from the median ms per step (``auto``: the equivariant side's name)."""
    eq_ms = ms[auto]
    ratio = {"eq_vs_dense": eq_ms / ms["dense"]}
    if layer == "linear":
        ratio["dense_path_vs_dense"] = ms["eq_dense_path"] / ms["dense"]
        ratio["fourier_path_vs_dense"] = ms["eq_fourier_path"] / ms["dense"]
        ratio["fourier_vs_dense_path"] = ms["eq_fourier_path"] / ms["eq_dense_path"]
        if "escnn" in ms:
            ratio["escnn_vs_dense"] = ms["escnn"] / ms["dense"]
    if layer == "attention":
        ratio["eq_vs_torch_mha"] = eq_ms / ms["torch_mha"]
        ratio["eq_vs_best_dense"] = eq_ms / min(ms["dense"], ms["torch_mha"])
    if "eq_bf16" in ms:
        ratio["bf16_eq_vs_dense"] = ms["eq_bf16"] / ms["dense_bf16"]
        ratio["bf16_vs_fp32_dense"] = ms["dense_bf16"] / ms["dense"]
        ratio["bf16_vs_fp32_eq"] = ms["eq_bf16"] / eq_ms
    if "eq_compiled" in ms and "dense_compiled" in ms:
        ratio["compiled_eq_vs_dense"] = ms["eq_compiled"] / ms["dense_compiled"]
        ratio["compiled_vs_eager_eq"] = ms["eq_compiled"] / eq_ms
    return ratio


def run_case(layer, u, D, rows, args, emit, compile_failures):
    dense, eq, auto, auto_module = build_modules(layer, u, D, args)
    if layer == "attention":
        B = max(1, rows // args.seq)
        x = torch.randn(B, args.seq, D)
    else:
        x = torch.randn(rows, D)
    g = torch.randn_like(x)
    extra = {}
    if layer == "linear" and args.escnn_module is not None:
        esc, _ = try_escnn(u, D // u)
        if esc is not None:
            extra["escnn"] = esc
    compiled = {}
    if args.compile:
        for n, m in [("dense", dense["dense"]), ("eq", auto_module)]:
            compiled[n + "_compiled"] = m
    bf16 = u in args.bf16_orders
    results = []
    for mode in args.modes:
        steps = _mode_steps(layer, u, D, rows, mode, {**dense, **eq, **extra}, auto_module, dense["dense"], compiled,
                            x, g, bf16, compile_failures)
        ms, rounds, inner = interleaved(steps, args)
        ratio = _ratios(layer, ms, auto)
        rec = {"layer": layer, "u": u, "width": D, "fields": D // u, "rows": rows, "mode": mode,
               "eq_side": auto, "ms": {k: round(v, 4) for k, v in ms.items()},
               "ratio": {k: round(v, 4) for k, v in ratio.items()}, "rounds": rounds, "inner": inner}
        if layer == "attention":
            rec["shape"] = list(x.shape)
        emit(rec)
        results.append(rec)
    return results


def construction_times(args, emit):
    out = []
    D = args.construct_width
    for u in args.construct_orders:
        C = D // u
        mixed = f"16x0 + 8x1 + {C - 2}xreg"  # e.g. 16x0 + 8x1 + 90xreg at u = 16
        specs = [("RegularLinear", lambda: RegularLinear(C, C, u)),
                 ("RegularLinear[fourier]", lambda: RegularLinear(C, C, u, path="fourier")),
                 (f"EquivariantLinear({mixed})", lambda: EquivariantLinear(Rep(mixed, u), Rep(mixed, u)))]
        for name, make in specs:
            ts = []
            for _ in range(args.construct_reps):
                t = time.perf_counter()
                m = make()
                ts.append(time.perf_counter() - t)
            x = torch.randn(4, m.in_features)
            t = time.perf_counter()
            m(x)  # first call (builds index tables / DFT matrices)
            first_call = time.perf_counter() - t
            buffers = sum(b.numel() * b.element_size() for b in m.buffers())
            rec = {"construct": name, "u": u, "dense_width": [m.in_features, m.out_features],
                   "first_s": round(ts[0], 4), "median_s": round(statistics.median(ts), 4),
                   "first_forward_s": round(first_call, 4), "buffer_bytes": buffers,
                   "free_parameters": m.num_free_parameters(), "well_under_1s": max(ts) < 0.5}
            emit(rec)
            out.append(rec)
    return out


def summarise(results, constructions, compile_failures, escnn_status):
    summ = {}

    def target_ratio(r):  # attention: against the faster of the two dense modules
        return r["ratio"]["eq_vs_best_dense"] if r["layer"] == "attention" else r["ratio"]["eq_vs_dense"]

    for mode, limit in TARGETS.items():
        rs = [r for r in results if r["mode"] == mode]
        ok = [r for r in rs if target_ratio(r) <= limit]
        miss = [f'{r["layer"]} C{r["u"]} D{r["width"]} rows{r["rows"]}: {target_ratio(r):.2f}'
                for r in rs if target_ratio(r) > limit]
        summ[f"{mode}<={limit}x"] = {"met": len(ok) == len(rs) and bool(rs), "cases_met": len(ok), "cases": len(rs),
                                     "worst": max((target_ratio(r) for r in rs), default=None),
                                     "median": statistics.median([target_ratio(r) for r in rs]) if rs else None,
                                     "missed": miss}
        for layer in LAYERS:
            lr = [target_ratio(r) for r in rs if r["layer"] == layer]
            if lr:
                summ[f"{mode}<={limit}x"][f"{layer}_met"] = f"{sum(v <= limit for v in lr)}/{len(lr)}"
    fw = [r for r in results if r["layer"] == "linear" and r["mode"] in ("train", "inference")]
    summ["fourier_beats_dense_path"] = sorted(
        f'C{r["u"]} D{r["width"]} rows{r["rows"]} {r["mode"]}: {r["ratio"]["fourier_vs_dense_path"]:.2f}'
        for r in fw if r["ratio"]["fourier_vs_dense_path"] < 1.0)
    summ["fourier_loses"] = len([r for r in fw if r["ratio"]["fourier_vs_dense_path"] >= 1.0])
    bf = [r["ratio"]["bf16_eq_vs_dense"] for r in results if "bf16_eq_vs_dense" in r["ratio"]]
    if bf:
        summ["bf16_eq_vs_dense_median"] = statistics.median(bf)
    summ["construction_all_under_0.5s"] = all(c["well_under_1s"] for c in constructions) if constructions else None
    summ["compile_failures"] = compile_failures
    summ["escnn"] = escnn_status
    return {"summary": summ}


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring); ``None`` defaults depend on ``--quick``."""
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_layers",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--orders", default="4,8,16")
    ap.add_argument("--widths", default=None, help="dense widths D (default 128,256,512,1536; --quick 128,512)")
    ap.add_argument("--batches", default=None,
                    help="rows (tokens) per call (default 64,2048; --quick 64,256); attention: (rows/seq, seq, D)")
    ap.add_argument("--layers", default=",".join(LAYERS))
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--seq", type=int, default=None, help="attention sequence length (default 32; --quick 16)")
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--mlp-ratio", type=int, default=2, help="MLP hidden width / D")
    ap.add_argument("--rounds", type=int, default=None, help="max interleaved rounds per case (default 11; --quick 5)")
    ap.add_argument("--min-rounds", type=int, default=3)
    ap.add_argument("--budget", type=float, default=None,
                    help="seconds of timing per case, caps the rounds (default 0.6; --quick 0.05)")
    ap.add_argument("--sample-ms", type=float, default=None,
                    help="calls are repeated to fill about this many ms per sample (default 10; --quick 2)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--clock", choices=tuple(CLOCKS), default="wall",
                    help="wall: elapsed time (default; needs idle cores); thread: CPU time of the timing thread "
                         "(needs --threads 1; robust on a machine busy with other jobs)")
    ap.add_argument("--bf16-orders", default="8", help="orders also timed under bf16 autocast ('' for none)")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile'd dense and equivariant sides")
    ap.add_argument("--construct-width", type=int, default=1536)
    ap.add_argument("--construct-orders", default="8,16")
    ap.add_argument("--construct-reps", type=int, default=None, help="constructions timed per layer (default 3; --quick 1)")
    ap.add_argument("--quick", action="store_true", help="tiny sizes for a smoke run")
    ap.add_argument("--json-out", default=None, help="also write every JSON line to this file")
    return ap


def _resolve_args(ap: argparse.ArgumentParser, args) -> None:
    """Fill the ``None`` defaults (full or ``--quick``), parse the comma lists, check the layer
    and mode names (``ap.error`` on an unknown one)."""
    defaults = dict(widths="128,256,512,1536", batches="64,2048", seq=32, rounds=11, budget=0.6, sample_ms=10.0,
                    construct_reps=3)
    if args.quick:
        defaults.update(widths="128,512", batches="64,256", seq=16, rounds=5, budget=0.1, sample_ms=2.0, construct_reps=1)
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.orders, args.widths, args.batches = ints(args.orders), ints(args.widths), ints(args.batches)
    args.bf16_orders, args.construct_orders = ints(args.bf16_orders), ints(args.construct_orders)
    args.layers = [s for s in args.layers.split(",") if s]
    args.modes = [s for s in args.modes.split(",") if s]
    for s in args.layers:
        if s not in LAYERS:
            ap.error(f"unknown layer {s!r}; choose from {LAYERS}")
    for s in args.modes:
        if s not in MODES:
            ap.error(f"unknown mode {s!r}; choose from {MODES}")
    if args.clock == "thread" and args.threads != 1:
        ap.error("--clock thread measures one thread's CPU time: use it with --threads 1")


def _emitter(sink):
    """``emit(rec)``: print ``rec`` as one JSON line (flushed) and append it to ``sink`` if any."""
    def emit(rec):
        line = json.dumps(rec)
        print(line, flush=True)
        if sink:
            sink.write(line + "\n")
            sink.flush()
    return emit


def _layer_cases(args, emit, compile_failures: list) -> list:
    """Every (layer, order, width, rows) case; widths the order (and heads) do not divide are
    reported as skipped."""
    results = []
    for layer in args.layers:
        for u in args.orders:
            for D in args.widths:
                if D % u or (layer == "attention" and (D // u) % args.heads):
                    emit({"layer": layer, "u": u, "width": D, "skipped": f"width not divisible by u (x heads={args.heads})"})
                    continue
                for rows in args.batches:
                    results += run_case(layer, u, D, rows, args, emit, compile_failures)
    return results


def main():
    ap = build_parser()
    args = ap.parse_args()
    _resolve_args(ap, args)
    torch.set_num_threads(args.threads)
    sink = open(args.json_out, "w") if args.json_out else None
    emit = _emitter(sink)
    t_start = time.perf_counter()
    _, escnn_status = try_escnn(4, 1)
    args.escnn_module = True if escnn_status == "timed" else None
    emit({"config": {k: v for k, v in vars(args).items() if k != "escnn_module"}, "torch": torch.__version__,
          "threads": torch.get_num_threads(), "escnn": escnn_status, "targets": TARGETS})
    constructions = construction_times(args, emit)
    compile_failures = []
    results = _layer_cases(args, emit, compile_failures)
    summ = summarise(results, constructions, compile_failures, escnn_status)
    summ["summary"]["wall_s"] = round(time.perf_counter() - t_start, 1)
    emit(summ)
    if sink:
        sink.close()


if __name__ == "__main__":
    main()
