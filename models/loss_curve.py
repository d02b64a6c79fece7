"""The training loss curve of a run: ``OUT/metrics.jsonl`` -> ``OUT/loss.png`` (``train.py`` calls it).

``metrics.jsonl`` has one JSON object per logged step: ``{"step", "loss", "grad_norm", "lr",
"time", ...}`` (plus e.g. ``"focus_loss"``).  The plot needs matplotlib (the ``app`` extra);
without it :func:`write_loss_curve` returns None and says why, so training never depends on it.
"""
from __future__ import annotations

import json
from pathlib import Path

import safeio

__all__ = ["write_loss_curve", "LOSS_PNG"]

LOSS_PNG = "loss.png"


def _rows(metrics: Path) -> list[dict]:
    rows = []
    for line in metrics.read_text().splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue   # a line cut by a kill: skipped (train.py rewrites the log on resume)
        if isinstance(r, dict) and isinstance(r.get("step"), int) and isinstance(r.get("loss"), (int, float)):
            rows.append(r)
    return sorted(rows, key=lambda r: r["step"])


def write_loss_curve(run_dir, out: str | None = None) -> tuple[Path | None, str]:
    """Plot every logged step of ``run_dir/metrics.jsonl`` (the whole file: a resumed run's
    earlier steps too) -- the flow-matching loss, and each other ``*_loss`` key, against the
    step, log-scaled -- into ``run_dir/loss.png`` (or ``out``), atomically.

    Returns ``(path, message)``; ``path`` is None when nothing was written (no metrics, no
    matplotlib), ``message`` says what happened."""
    run_dir = Path(run_dir)
    metrics = run_dir / "metrics.jsonl"
    rows = _rows(metrics) if metrics.is_file() else []
    if not rows:
        return None, f"loss curve skipped: no logged steps in {metrics}"
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None, "loss curve skipped: matplotlib is not installed (pip install matplotlib)"
    keys = ["loss"] + sorted({k for r in rows for k in r if k.endswith("_loss") and isinstance(r[k], (int, float))})
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for k in keys:
        pts = [(r["step"], r[k]) for r in rows if isinstance(r.get(k), (int, float)) and r[k] > 0]
        if pts:
            ax.plot(*zip(*pts), label=k, lw=1.2)
    ax.set_yscale("log")
    ax.set_xlabel("training step")
    ax.set_ylabel("loss (log scale)")
    ax.set_title(f"{run_dir.name}: {len(rows)} logged steps, last {rows[-1]['step']}", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(out) if out is not None else run_dir / LOSS_PNG
    try:
        safeio.atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=110))
    finally:
        plt.close(fig)
    return path, f"loss curve -> {path}"
