"""Command line: the representation defect of tau~ (Table tab:defect_values).

``python -m cyclic.defect --grid 14 16 24 32 --order 8`` prints one table row per grid;
``--json`` prints one JSON object per grid and line with the keys ``grid, order, tokens,
delta_max, max_mismatch, mismatch_fraction, defect_fro, nonzero_pairs`` (delta_max and
defect_fro rounded to 4 decimals, mismatch_fraction = max m / N in [0, 1] to 6 decimals,
nonzero_pairs as "k/u^2").  Computed by :func:`cyclic.grid.defect` (Def. defect,
Def. displacement, Prop. exact_cases (d)).  Defaults: the paper's grids, C_8.

>>> rc = main(["--grid", "16", "--order", "8", "--json"])
{"grid": 16, "order": 8, "tokens": 256, "delta_max": 3.1466, "max_mismatch": 80, "mismatch_fraction": 0.3125, "defect_fro": 12.6491, "nonzero_pairs": "34/64"}
>>> rc = main(["--grid", "4", "--order", "4"])
C_4 representation defect of nearest-neighbour token reassignment (unit spacing)
   n      N  delta_max  max m      m/N  ||D||_F  nonzero pairs
   4     16     0.0000      0    0.00%   0.0000           0/16
"""
from __future__ import annotations

import argparse
import json
import sys

from .grid import representation_defect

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


def format_table(rows: list[dict], order: int) -> str:
    """Readable table of :meth:`cyclic.grid.DefectReport.as_dict` rows (Table tab:defect_values)."""
    lines = [f"C_{order} representation defect of nearest-neighbour token reassignment (unit spacing)",
             f"{'n':>4} {'N':>6} {'delta_max':>10} {'max m':>6} {'m/N':>8} {'||D||_F':>8} {'nonzero pairs':>14}"]
    for r in rows:
        lines.append(f"{r['grid']:>4} {r['tokens']:>6} {r['delta_max']:>10.4f} {r['max_mismatch']:>6} "
                     f"{100 * r['mismatch_fraction']:>7.2f}% {r['defect_fro']:>8.4f} {r['nonzero_pairs']:>14}")
    return "\n".join(lines)


def main(argv=None) -> int:
    """Entry point; returns the exit status (argparse exits with 2 on bad arguments)."""
    ap = argparse.ArgumentParser(
        prog="python -m cyclic.defect",
        description="Representation defect of nearest-neighbour token reassignment for C_u on "
                    "n x n patch grids (EquiVLA appendix, Table tab:defect_values).")
    ap.add_argument("--grid", "-n", type=_positive_int("grid size"), nargs="+", default=[14, 16, 24, 32],
                    metavar="N", help="grid side(s) n (N = n*n tokens); default: 14 16 24 32")
    ap.add_argument("--order", "-u", type=_positive_int("group order"), default=8, metavar="U",
                    help="order u of the cyclic group C_u; default 8")
    ap.add_argument("--json", action="store_true", help="one JSON object per grid and line")
    args = ap.parse_args(argv)
    rows = [representation_defect(n, args.order).as_dict() for n in args.grid]
    if args.json:
        for r in rows:
            print(json.dumps({k: r[k] for k in _KEYS}))
    else:
        print(format_table(rows, args.order))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
