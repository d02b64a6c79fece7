"""Success-rate figures of seeded rollouts, with Wilson 95% error bars (``sim.rollout.wilson``).

    from sim.plots import success_vs_angle
    success_vs_angle({"EquiVLA": {0.0: (9, 10), 45.0: (5, 10)}}, "rotation.png", title="...")

Needs matplotlib (the ``app`` extra); the figure is written atomically (``safeio``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import safeio

from .rollout import wilson

__all__ = ["success_vs_angle", "wilson_bars"]


def wilson_bars(counts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(rate, below, above)`` in percent for ``counts`` = [(successes, episodes), ...]: the
    success rate and its distances to the Wilson 95% interval's ends (matplotlib ``yerr`` rows)."""
    rate, lo, hi = [], [], []
    for k, n in counts:
        a, b = wilson(int(k), int(n))
        r = k / n if n else 0.0
        rate.append(100 * r)
        lo.append(100 * (r - a))
        hi.append(100 * (b - r))
    return np.array(rate), np.array(lo), np.array(hi)


def success_vs_angle(series: dict, out, title: str | None = None, xlabel: str = "scene rotation (degrees)") -> Path:
    """Write a PNG of success rate (%) against angle, one line per entry of ``series``:
    ``{label: {angle in degrees: (successes, episodes)}}``, each point with its Wilson 95% interval
    as an error bar (the series drawn a little apart along x where angles coincide).  Returns
    the path written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not series:
        raise ValueError("success_vs_angle: no series to plot")
    fig, ax = plt.subplots(figsize=(6, 4))
    allang = [float(a) for pts in series.values() for a in pts]
    dodge = 0.012 * ((max(allang) - min(allang)) or 1.0)   # side-by-side bars at a shared angle
    for i, (label, pts) in enumerate(series.items()):
        ang = sorted(pts, key=float)
        rate, lo, hi = wilson_bars([pts[a] for a in ang])
        x = np.array([float(a) for a in ang]) + (i - (len(series) - 1) / 2) * dodge
        ax.errorbar(x, rate, yerr=np.vstack([lo, hi]), marker="o", ms=4, capsize=2, lw=1.2, label=str(label))
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (%), Wilson 95% interval")
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    try:
        return safeio.atomic_write(Path(out), lambda p: fig.savefig(p, format="png", dpi=120))
    finally:
        plt.close(fig)
