"""Side by side: each new ``cyclic`` block against escnn's equivalent, in one process.

Needs escnn, so it runs in the separate benchmark venv (``bash bench/escnn_venv.sh``):

    /work/venvs/escnn/bin/python -m bench.escnn_blocks --quick     # < 2 min, small sizes
    /work/venvs/escnn/bin/python -m bench.escnn_blocks             # C_8 and C_5, larger sizes

Cases (cyclic vs escnn), for each order in ``--orders``:

* ``norm_nonlin``: ``NormNonlinearity`` vs ``enn.NormNonLinearity`` ('n_relu', bias) on
  K copies of every non-trivial irrep (all treated by their norm on both sides);
* ``gated_nonlin``: ``GatedNonlinearity`` vs ``enn.GatedNonLinearity1`` (sigmoid gates,
  gates dropped) on the same fields plus one trivial gate per field;
* ``batchnorm_norm``: ``EquivariantBatchNorm`` vs ``enn.NormBatchNorm`` on those fields
  (both divide each field by its root mean square norm);
* ``batchnorm_regular``: ``EquivariantBatchNorm`` vs ``enn.InnerBatchNorm`` on regular fields
  (both: BatchNorm over the batch and the u entries of each field);
* ``lifting_conv``: ``LiftingConv2d`` vs ``enn.R2Conv`` (trivial -> regular, 3x3, padding 1);
* ``group_conv``: ``GroupConv2d`` vs ``enn.R2Conv`` (regular -> regular, 3x3, padding 1);
* ``group_pool``: ``GroupPooling2d`` vs ``enn.GroupPooling`` (max over each regular field).

Times, interleaved round by round (cyclic, escnn, cyclic, ...) and reported as medians:
construction (the module's ``__init__``; ``construct_first_ms``: the very first one, with
escnn's basis caches still cold), ``forward`` (training mode, under ``no_grad``),
``train_step`` (forward + ``sum().backward()``, training mode) and ``eval`` (``.eval()`` and
``inference_mode``; escnn's R2Conv then uses its cached expanded filter).  Before timing,
each side's equivariance error is measured once with its own group action (escnn's
``GeometricTensor.transform``; cyclic's rep matrices / ``rotate_fields``): max over g of
``|f(g x) - g f(x)| / max|f(x)|``; for the convolutions on a smooth disk-masked image,
measured inside the inner disk (the rotations other than quarter turns interpolate), per
element class ``quarter`` (the quarter and half turns in C_u, exact image rotations; even u
only) and ``all`` (every g).  Output shapes are
compared too.  Prints one JSON line per case with ratios cyclic / escnn, then a summary line.
Nothing is asserted.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import time

import torch

from cyclic import Rep  # noqa: E402
from cyclic.conv import GroupConv2d, GroupPooling2d, LiftingConv2d, rotate_fields  # noqa: E402
from cyclic.nonlin import GatedNonlinearity, NormNonlinearity  # noqa: E402
from cyclic.norm import EquivariantBatchNorm  # noqa: E402

MODES = ("construct", "forward", "train_step", "eval")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m bench.escnn_blocks", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="few rounds, small sizes (< 2 min)")
    ap.add_argument("--orders", default="8,5", help="comma-separated group orders (default 8,5)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads (default 2, or 1 when the 1-min load average is >= 1)")
    ap.add_argument("--rounds", type=int, default=None)
    ap.add_argument("--cases", default=None, help="comma-separated subset of the cases")
    return ap


def sizes(quick: bool) -> dict:
    if quick:
        return dict(rounds=9, inner=5, K=16, batch=256, reg_fields=16, img_batch=4, hw=24,
                    in_channels=3, conv_fields=8)
    return dict(rounds=15, inner=5, K=32, batch=1024, reg_fields=32, img_batch=8, hw=48,
                in_channels=3, conv_fields=16)


# ---------------------------------------------------------------- the two sides of a case

class Side:
    """One implementation of a case: ``make()`` builds the module, ``run(m, x)`` maps a plain
    tensor to a plain tensor, ``check(m)`` returns equivariance errors."""

    def __init__(self, make, run, x, check):
        self.make, self.run, self.x, self.check = make, run, x, check


def _cyc_run(m, x):
    return m(x)


def _esc_run(t):
    from escnn import nn as enn

    return lambda m, x: m(enn.GeometricTensor(x, t)).tensor


def _esc_check_fiber(m, t_in, x):
    """max over g of |m(g x) - g m(x)| / max|m(x)| with escnn's own action (0-D base space)."""
    from escnn import nn as enn

    # a fresh copy per call: escnn's NormBatchNorm normalises with its running statistics
    # (updated first) in training mode, so two calls on one module differ
    with torch.no_grad():
        xg = enn.GeometricTensor(x, t_in)
        y = copy.deepcopy(m)(xg)
        worst = 0.0
        for g in t_in.gspace.fibergroup.elements:
            a = copy.deepcopy(m)(xg.transform(g)).tensor
            b = y.transform_fibers(g).tensor
            worst = max(worst, float((a - b).abs().max() / y.tensor.abs().max().clamp_min(1e-30)))
    return {"all": worst}


def _disk(hw, margin):
    c = (hw - 1) / 2
    yy, xx = torch.meshgrid(torch.arange(hw, dtype=torch.float64), torch.arange(hw, dtype=torch.float64),
                            indexing="ij")
    return (((yy - c) ** 2 + (xx - c) ** 2).sqrt() <= c - margin).to(torch.float64)


def _smooth_image(b, c, hw, seed):
    """A smooth random image (low-pass noise), zero outside the inscribed disk."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(b, c, hw, hw, generator=gen, dtype=torch.float64)
    k = torch.tensor([1., 4., 6., 4., 1.], dtype=torch.float64)
    k = (k[:, None] * k[None, :]) / 256
    for _ in range(3):
        x = torch.nn.functional.conv2d(x.flatten(0, 1)[:, None], k[None, None], padding=2).unflatten(0, (b, c))[:, :, 0]
    return (x * _disk(hw, 1)).float()   # float32: escnn's .double() would cast cached bases it shares


def _err_map(a, b, ref, hw):
    m = _disk(hw, 4).to(a.dtype)
    return float(((a - b) * m).abs().max() / (ref * m).abs().max().clamp_min(1e-30))


def _conv_check_cyclic(m, u, in_rep, out_rep, x):
    with torch.no_grad():
        y = m(x)
        out = {"quarter": 0.0, "all": 0.0}
        for g in range(u):
            e = _err_map(m(rotate_fields(x, g, in_rep)), rotate_fields(y, g, out_rep), y, x.shape[-1])
            out["all"] = max(out["all"], e)
            if (4 * g) % u == 0:
                out["quarter"] = max(out["quarter"], e)
    return out if u % 2 == 0 else {"all": out["all"]}   # odd u: no quarter / half turn but 0


def _conv_check_escnn(m, u, t_in, x):
    from escnn import nn as enn

    with torch.no_grad():
        xg = enn.GeometricTensor(x, t_in)
        y = m(xg)
        out = {"quarter": 0.0, "all": 0.0}
        for g in t_in.gspace.fibergroup.elements:
            k = g.to("int")
            e = _err_map(m(xg.transform(g)).tensor, y.transform(g).tensor, y.tensor, x.shape[-1])
            out["all"] = max(out["all"], e)
            if (4 * k) % u == 0:
                out["quarter"] = max(out["quarter"], e)
    return out if u % 2 == 0 else {"all": out["all"]}   # odd u: no quarter / half turn but 0


def make_cases(u: int, S: dict) -> dict:
    """name -> (cyclic Side, escnn Side, description)."""
    import escnn
    from escnn import gspaces, nn as enn

    G = escnn.group.cyclic_group(u)
    g0 = gspaces.no_base_space(G)
    g2 = gspaces.rot2dOnR2(N=u)
    freqs = list(range(1, u // 2 + 1))   # every non-trivial irrep (u/2 is the sign irrep for even u)
    K, B = S["K"], S["batch"]
    crep = Rep(" + ".join(f"{K}x{w}" for w in freqs), u)
    ereprs = [G.irrep(w) for w in freqs for _ in range(K)]
    t_fields = enn.FieldType(g0, ereprs)
    assert t_fields.size == crep.dim
    nf = len(ereprs)
    gen = torch.Generator().manual_seed(u)
    cases = {}

    def fiber_check_cyc(_):
        # cyclic's own check: a float64 copy, every g, its rep matrices
        return lambda mod: {"all": float(mod.check_equivariance().max_rel)}

    # --- norm nonlinearity
    x = torch.randn(B, crep.dim, generator=gen)
    cases["norm_nonlin"] = (
        Side(lambda: NormNonlinearity(crep), _cyc_run, x, fiber_check_cyc(None)),
        Side(lambda: enn.NormNonLinearity(t_fields, "n_relu", bias=True), _esc_run(t_fields), x.clone(),
             lambda mod: _esc_check_fiber(mod, t_fields, x[:16])),
        f"{crep} ({crep.dim} dims), batch {B}")

    # --- gated nonlinearity: escnn takes gates first, cyclic last
    t_gated = enn.FieldType(g0, [G.trivial_representation] * nf + ereprs)
    labels = ["gate"] * nf + ["gated"] * nf
    xg = torch.randn(B, crep.dim + nf, generator=gen)
    cases["gated_nonlin"] = (
        Side(lambda: GatedNonlinearity(crep), _cyc_run, xg, fiber_check_cyc(None)),
        Side(lambda: enn.GatedNonLinearity1(t_gated, gates=labels, drop_gates=True), _esc_run(t_gated), xg.clone(),
             lambda mod: _esc_check_fiber(mod, t_gated, xg[:16])),
        f"{crep} + {nf}x0 gates, batch {B}")

    # --- batchnorm on the non-trivial irreps: NormBatchNorm
    cases["batchnorm_norm"] = (
        Side(lambda: EquivariantBatchNorm(crep), _cyc_run, x, fiber_check_cyc(None)),
        Side(lambda: enn.NormBatchNorm(t_fields, affine=True), _esc_run(t_fields), x.clone(),
             lambda mod: _esc_check_fiber(mod, t_fields, x[:64])),
        f"{crep}, batch {B}")

    # --- batchnorm on regular fields: InnerBatchNorm
    R = S["reg_fields"]
    rrep = Rep.regular(u, R)
    # InnerBatchNorm needs a 2-D base space: escnn sees the (B, C) batch as (B, C, 1, 1)
    t_reg = enn.FieldType(g2, [g2.regular_repr] * R)
    xr = torch.randn(B, rrep.dim, generator=gen)
    run_r = lambda m, x: m(enn.GeometricTensor(x[..., None, None], t_reg)).tensor[..., 0, 0]  # noqa: E731
    cases["batchnorm_regular"] = (
        Side(lambda: EquivariantBatchNorm(rrep), _cyc_run, xr, fiber_check_cyc(None)),
        Side(lambda: enn.InnerBatchNorm(t_reg, affine=True), run_r, xr.clone(),
             lambda mod: _esc_check_fiber(mod, t_reg, xr[:64, :, None, None])),
        f"{R}xreg, batch {B}")

    # --- convolutions and pooling on rot2dOnR2
    C, F_, b, hw = S["in_channels"], S["conv_fields"], S["img_batch"], S["hw"]
    t_img = enn.FieldType(g2, [g2.trivial_repr] * C)
    t_reg2 = enn.FieldType(g2, [g2.regular_repr] * F_)
    ximg = torch.randn(b, C, hw, hw, generator=gen)
    xreg = torch.randn(b, F_ * u, hw, hw, generator=gen)
    crep_img, crep_reg = Rep.trivial(u, C), Rep.regular(u, F_)
    s_img = _smooth_image(2, C, hw, 1)
    s_reg = _smooth_image(2, F_ * u, hw, 2)
    cases["lifting_conv"] = (
        Side(lambda: LiftingConv2d(C, F_, u, 3), _cyc_run, ximg,
             lambda mod: _conv_check_cyclic(mod, u, crep_img, crep_reg, s_img)),
        Side(lambda: enn.R2Conv(t_img, t_reg2, kernel_size=3, padding=1), _esc_run(t_img), ximg.clone(),
             lambda mod: _conv_check_escnn(mod, u, t_img, s_img)),
        f"{C}x0 -> {F_}xreg, 3x3, batch {b}, {hw}x{hw}")
    cases["group_conv"] = (
        Side(lambda: GroupConv2d(F_, F_, u, 3), _cyc_run, xreg,
             lambda mod: _conv_check_cyclic(mod, u, crep_reg, crep_reg, s_reg)),
        Side(lambda: enn.R2Conv(t_reg2, t_reg2, kernel_size=3, padding=1), _esc_run(t_reg2), xreg.clone(),
             lambda mod: _conv_check_escnn(mod, u, t_reg2, s_reg)),
        f"{F_}xreg -> {F_}xreg, 3x3, batch {b}, {hw}x{hw}")
    cases["group_pool"] = (
        Side(lambda: GroupPooling2d(F_, u, "max"), _cyc_run, xreg,
             lambda mod: _conv_check_cyclic(mod, u, crep_reg, Rep.trivial(u, F_), s_reg)),
        Side(lambda: enn.GroupPooling(t_reg2), _esc_run(t_reg2), xreg.clone(),
             lambda mod: _conv_check_escnn(mod, u, t_reg2, s_reg)),
        f"{F_}xreg -> {F_}x0 (max), batch {b}, {hw}x{hw}")
    return cases


# ---------------------------------------------------------------- timing

def _ms(fn, inner):
    t = time.perf_counter()
    for _ in range(inner):
        fn()
    return (time.perf_counter() - t) / inner * 1e3


def time_case(sides: dict, rounds: int, inner: int) -> dict:
    """Median ms per call of each side and mode, the sides interleaved round by round.  The
    train / eval switches happen outside the timed calls (escnn's R2Conv expands and caches
    its filter on ``.eval()``)."""
    mods = {n: s.make() for n, s in sides.items()}
    xs = {n: s.x for n, s in sides.items()}
    xgs = {n: s.x.clone().requires_grad_(True) for n, s in sides.items()}
    times = {n: {k: [] for k in MODES} for n in sides}

    def fwd(n):
        with torch.no_grad():
            sides[n].run(mods[n], xs[n])

    def train(n):
        mods[n].zero_grad(set_to_none=True)
        xgs[n].grad = None
        sides[n].run(mods[n], xgs[n]).sum().backward()

    def ev(n):
        with torch.inference_mode():
            sides[n].run(mods[n], xs[n])

    def construct(n):
        sides[n].make()

    for n in sides:  # warm-up
        mods[n].train()
        fwd(n), train(n)
        mods[n].eval()
        ev(n)
    for _ in range(rounds):
        for n in sides:
            times[n]["construct"].append(_ms(lambda: construct(n), 1))
            mods[n].train()
            times[n]["forward"].append(_ms(lambda: fwd(n), inner))
            times[n]["train_step"].append(_ms(lambda: train(n), inner))
            mods[n].eval()
            times[n]["eval"].append(_ms(lambda: ev(n), inner))
    return {n: {k: statistics.median(v) for k, v in times[n].items()} for n in sides}


def main(argv=None):
    args = build_parser().parse_args(argv)
    S = sizes(args.quick)
    if args.rounds:
        S["rounds"] = args.rounds
    load1 = os.getloadavg()[0]
    threads = args.threads if args.threads else (2 if load1 < 1.0 else 1)
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    import escnn
    import numpy as np

    print(json.dumps({"config": {**S, "quick": args.quick, "orders": args.orders},
                      "threads": torch.get_num_threads(), "loadavg_at_start": [round(v, 2) for v in os.getloadavg()],
                      "torch": torch.__version__, "numpy": np.__version__,
                      "escnn": getattr(escnn, "__version__", "?")}), flush=True)
    want = None if args.cases is None else set(args.cases.split(","))
    summary = []
    for u in [int(v) for v in args.orders.split(",")]:
        try:
            cases = make_cases(u, S)
        except Exception as e:  # noqa: BLE001
            print(json.dumps({"u": u, "error": f"{type(e).__name__}: {e}"[:300]}), flush=True)
            continue
        for name, (cyc, esc, desc) in cases.items():
            if want is not None and name not in want:
                continue
            row = {"case": name, "u": u, "shape": desc}
            try:
                sides = {"cyclic": cyc, "escnn": esc}
                shapes, eq, first = {}, {}, {}
                for n, s in sides.items():
                    t0 = time.perf_counter()
                    m = s.make()   # the first construction of this case (escnn's basis caches cold)
                    first[n] = (time.perf_counter() - t0) * 1e3
                    with torch.no_grad():
                        shapes[n] = list(s.run(m, s.x).shape)
                    eq[n] = {k: float(f"{v:.2e}") for k, v in s.check(s.make()).items()}
                row["out_shape"] = shapes
                row["same_shape"] = shapes["cyclic"] == shapes["escnn"]
                row["equivariance_err"] = eq
                t = time_case(sides, S["rounds"], S["inner"])
                for n in t:
                    t[n]["construct_first_ms"] = first[n]
                row["ms"] = {n: {k: round(v, 4) for k, v in d.items()} for n, d in t.items()}
                row["ratio_cyclic_over_escnn"] = {
                    k: round(t["cyclic"][k] / t["escnn"][k], 3) for k in ("construct_first_ms",) + MODES}
                summary.append(row)
            except Exception as e:  # noqa: BLE001
                row["error"] = f"{type(e).__name__}: {e}"[:300]
            print(json.dumps(row), flush=True)
    if summary:
        agg = {k: round(statistics.median(r["ratio_cyclic_over_escnn"][k] for r in summary), 3) for k in MODES}
        print(json.dumps({"summary": {"cases": len(summary), "median_ratio_cyclic_over_escnn": agg,
                                      "loadavg_at_end": [round(v, 2) for v in os.getloadavg()]}}), flush=True)
    print_table(summary)


def print_table(rows):
    """A markdown table of the rows (printed after the JSON lines)."""
    print()
    print("| case | C_u | shape | equiv. err cyclic / escnn | construct ms cyclic / escnn (first) | forward ms cyclic / escnn (ratio) "
          "| train step ms cyclic / escnn (ratio) | eval ms cyclic / escnn (ratio) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        ms, q = r["ms"], r["ratio_cyclic_over_escnn"]
        ec, ee = r["equivariance_err"]["cyclic"], r["equivariance_err"]["escnn"]
        fmt = lambda d: "/".join(f"{d[k]:.0e}" for k in ("quarter", "all") if k in d)  # noqa: E731
        cells = [f"{ms['cyclic'][k]:.3g} / {ms['escnn'][k]:.3g} ({q[k]:.2f})" for k in ("forward", "train_step", "eval")]
        print(f"| {r['case']} | {r['u']} | {r['shape']} | {fmt(ec)} / {fmt(ee)} | "
              f"{ms['cyclic']['construct']:.3g} / {ms['escnn']['construct']:.3g} "
              f"({ms['cyclic']['construct_first_ms']:.3g} / {ms['escnn']['construct_first_ms']:.3g}) | "
              + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
