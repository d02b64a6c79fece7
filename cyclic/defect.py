"""Command line: the representation defect of tau~ (Table tab:defect_values).

``python -m cyclic.defect --grid 14 16 24 32 --order 8`` prints one table row per grid;
``--scheme`` picks the scheme of tau~ (:data:`cyclic.grid.SCHEMES`): ``paper`` (the
default here: the paper's independent argmin, which reproduces its table), ``consistent``
(ties broken once per quarter-turn orbit and carried by the exact quarter turns, the
library's default), ``bilinear`` (the bilinear resampling matrices T(h), whose defect is
``D(g, h) = T(h) T(g) - T(g+h)``: m counts its non-zero rows) or ``all`` (every scheme's table,
one after the other, each followed by its per-element table).  Every named scheme's table has
the column ``max rel`` = max ||D(g, h)||_F / ||T(g+h)||_F, the figure that compares across
schemes.  ``--per-element`` adds, for every grid, a row per group element g
(:meth:`cyclic.grid.DefectReport.per_element`).
``--json`` prints one JSON object per grid and line with the keys ``grid, order, tokens,
delta_max, max_mismatch, mismatch_fraction, defect_fro, nonzero_pairs`` (delta_max and
defect_fro rounded to 4 decimals, mismatch_fraction = max m / N in [0, 1] to 6 decimals,
nonzero_pairs as "k/u^2"), followed by ``scheme`` and ``max_rel_fro`` unless the scheme is
``paper`` and by ``per_element`` (a list of per-element dicts) with ``--per-element`` or
``--scheme all``.
Computed by :func:`cyclic.grid.representation_defect` (Def. defect, Def. displacement,
Prop. exact_cases (d)).  Defaults: the paper's grids, C_8, the paper's scheme.  ``--layout polar``
prints the same columns for the polar layout of :mod:`cyclic.polar` (computed by
:func:`cyclic.polar.polar_defect`; the order must divide every n).

>>> rc = main(["--grid", "16", "--order", "8", "--json"])
{"grid": 16, "order": 8, "tokens": 256, "delta_max": 3.1466, "max_mismatch": 80, "mismatch_fraction": 0.3125, "defect_fro": 12.6491, "nonzero_pairs": "34/64"}
>>> rc = main(["--grid", "4", "--order", "4"])
C_4 representation defect of nearest-neighbour token reassignment (unit spacing)
   n      N  delta_max  max m      m/N  ||D||_F  nonzero pairs
   4     16     0.0000      0    0.00%   0.0000           0/16
>>> rc = main(["--grid", "8", "--scheme", "consistent", "--per-element"])
C_8 representation defect of nearest-neighbour token reassignment (unit spacing, consistent ties)
   n      N  delta_max  max m      m/N  ||D||_F  nonzero pairs  max rel
   8     64     1.5335     24   37.50%   6.9282          16/64   0.8660
per element g, n = 8, consistent ties (m(g, h) = #{i : tau~(g) tau~(h) i != tau~(g+h) i})
   g     deg  delta_max  max_h m(g,h)  max_h m(h,g)  mean_h ||D(h,g)||_F  max_h rel  max_k m vs C_4
   0     0.0     0.0000             0             0               0.0000     0.0000               0
   1    45.0     1.5335            24            24               3.4641     0.8660               0
   2    90.0     0.0000             0             0               0.0000     0.0000               0
   3   135.0     1.5335            24            24               3.4641     0.8660               0
   4   180.0     0.0000             0             0               0.0000     0.0000               0
   5   225.0     1.5335            24            24               3.4641     0.8660               0
   6   270.0     0.0000             0             0               0.0000     0.0000               0
   7   315.0     1.5335            24            24               3.4641     0.8660               0
>>> rc = main(["--grid", "8", "--scheme", "bilinear"])
C_8 representation defect of bilinear token resampling (unit spacing; m = non-zero rows of D = T(h)T(g) - T(g+h))
   n      N  delta_max  max m      m/N  ||D||_F  nonzero pairs  max rel
   8     64     1.4497     64  100.00%   5.5373          16/64   0.6922
>>> rc = main(["--grid", "8", "16", "--layout", "polar"])
C_8 representation defect of the polar layout's sector shift (n rings x n sectors; delta in ring spacings)
   n      N  delta_max  max m      m/N  ||D||_F  nonzero pairs  max rel
   8     64     0.0000      0    0.00%   0.0000           0/64   0.0000
  16    256     0.0000      0    0.00%   0.0000           0/64   0.0000
"""
from __future__ import annotations

import argparse
import json
import sys

from .grid import SCHEMES, exact_subgroup, representation_defect
from .polar import LAYOUTS

__all__ = ["main", "format_table"]

_KEYS = ("grid", "order", "tokens", "delta_max", "max_mismatch", "mismatch_fraction", "defect_fro",
         "nonzero_pairs")


def _positive_int(what: str):
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be an integer >= 1, got {s!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{what} must be an integer >= 1, got {v}")
        return v
    return parse


def _title(scheme: str | None) -> str:
    if scheme == "polar":
        return "the polar layout's sector shift (n rings x n sectors; delta in ring spacings)"
    if scheme == "polar2":
        return "the polar2 layout's sector shift (n/2 rings x 2n sectors; delta in ring spacings)"
    if scheme == "bilinear":
        return "bilinear token resampling (unit spacing; m = non-zero rows of D = T(h)T(g) - T(g+h))"
    return "nearest-neighbour token reassignment (unit spacing" + ("" if scheme is None else f", {scheme} ties") + ")"


def format_table(rows: list[dict], order: int, scheme: str | None = None) -> str:
    """Readable table of :meth:`cyclic.grid.DefectReport.as_dict` rows (Table tab:defect_values).
    ``scheme`` (None: not named, the paper's output) is named in the title and adds the column
    ``max rel`` (max ||D||_F / ||T||_F)."""
    rel = scheme is not None
    lines = [f"C_{order} representation defect of {_title(scheme)}",
             f"{'n':>4} {'N':>6} {'delta_max':>10} {'max m':>6} {'m/N':>8} {'||D||_F':>8} {'nonzero pairs':>14}"
             + (f" {'max rel':>8}" if rel else "")]
    for r in rows:
        lines.append(f"{r['grid']:>4} {r['tokens']:>6} {r['delta_max']:>10.4f} {r['max_mismatch']:>6} "
                     f"{100 * r['mismatch_fraction']:>7.2f}% {r['defect_fro']:>8.4f} {r['nonzero_pairs']:>14}"
                     + (f" {r['max_rel_fro']:>8.4f}" if rel else ""))
    return "\n".join(lines)


def format_elements(rows: list[dict], grid: int, order: int, scheme: str) -> str:
    """Readable table of :meth:`cyclic.grid.DefectReport.per_element` rows."""
    c, _ = exact_subgroup(order)
    what = ("bilinear resampling (m(g, h) = #{i : row i of T(h)T(g) - T(g+h) != 0})" if scheme == "bilinear" else
            f"{scheme} ties (m(g, h) = #{{i : tau~(g) tau~(h) i != tau~(g+h) i}})")
    lines = [f"per element g, n = {grid}, {what}",
             f"{'g':>4} {'deg':>7} {'delta_max':>10} {'max_h m(g,h)':>13} {'max_h m(h,g)':>13} "
             f"{'mean_h ||D(h,g)||_F':>20} {'max_h rel':>10} {'max_k m vs C_' + str(c):>15}"]
    for r in rows:
        lines.append(f"{r['g']:>4} {r['degrees']:>7.1f} {r['delta_max']:>10.4f} {r['max_m_left']:>13} "
                     f"{r['max_m_right']:>13} {r['mean_fro_right']:>20.4f} {r['max_rel_fro_right']:>10.4f} "
                     f"{r['exact_subgroup_m']:>15}")
    return "\n".join(lines)


def _polar(args, ap) -> int:
    """``--layout polar`` / ``polar2``: :func:`cyclic.polar.polar_defect` per grid, as a table or
    JSON lines."""
    from .polar import POLAR_LAYOUTS, check_polar, polar_defect
    a = POLAR_LAYOUTS[args.layout]

    def carried(n):
        try:
            return check_polar(n, args.order, args.layout) == n
        except ValueError:
            return False
    bad = [n for n in args.grid if not carried(n)]
    if bad:
        ap.error(f"--layout {args.layout}: C_{args.order} does not act by a sector shift on grid(s) {bad} "
                 f"(n must be a multiple of {a} and the order must divide the {a}n sectors)")
    rows = [polar_defect(n, args.order, args.layout) for n in args.grid]
    if args.json:
        for r in rows:
            print(json.dumps({k: r[k] for k in (*_KEYS, "layout", "max_rel_fro")}))
        return 0
    print(format_table(rows, args.order, args.layout))
    return 0


def main(argv=None) -> int:
    """Entry point; returns the exit status (argparse exits with 2 on bad arguments)."""
    ap = argparse.ArgumentParser(
        prog="python -m cyclic.defect",
        description="Representation defect of the token reassignment for C_u on n x n patch grids "
                    "(EquiVLA appendix, Table tab:defect_values).")
    ap.add_argument("--grid", "-n", type=_positive_int("grid size"), nargs="+", default=[14, 16, 24, 32],
                    metavar="N", help="grid side(s) n (N = n*n tokens); default: 14 16 24 32")
    ap.add_argument("--order", "-u", type=_positive_int("group order"), default=8, metavar="U",
                    help="order u of the cyclic group C_u; default 8")
    ap.add_argument("--scheme", "-s", choices=(*SCHEMES, "all"), default="paper",
                    help="scheme of tau~: paper (independent argmin, the paper's table), consistent "
                         "(ties carried by the exact quarter turns), bilinear (bilinear resampling matrices) "
                         "or all (every scheme, each with its per-element table); default paper")
    ap.add_argument("--per-element", action="store_true",
                    help="also print the defect per group element g (for every grid)")
    ap.add_argument("--json", action="store_true", help="one JSON object per grid and line")
    ap.add_argument("--layout", choices=LAYOUTS, default="square",
                    help="patch layout: square (the paper's grid, the schemes above), polar (cyclic.polar: n "
                         "rings x n sectors, an exact sector shift for u | n) or polar2 (n/2 rings x 2n "
                         "sectors, exact for u | 2n); --scheme does not apply to the polar ones; default square")
    args = ap.parse_args(argv)
    if args.layout != "square":
        return _polar(args, ap)
    schemes = ("paper",) + tuple(s for s in SCHEMES if s != "paper") if args.scheme == "all" else (args.scheme,)
    per_element = args.per_element or args.scheme == "all"
    blocks = []
    for scheme in schemes:
        reports = [representation_defect(n, args.order, scheme) for n in args.grid]
        if args.json:
            for rep in reports:
                r = rep.as_dict()
                obj = {k: r[k] for k in _KEYS}
                if args.scheme != "paper":
                    obj["scheme"] = scheme
                    obj["max_rel_fro"] = r["max_rel_fro"]
                if per_element:
                    obj["per_element"] = rep.per_element()
                print(json.dumps(obj))
            continue
        text = [format_table([rep.as_dict() for rep in reports], args.order,
                             None if args.scheme == "paper" else scheme)]
        if per_element:
            text += [format_elements(rep.per_element(), rep.grid, args.order, scheme) for rep in reports]
        blocks.append("\n".join(text))
    if blocks:
        print("\n\n".join(blocks))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
