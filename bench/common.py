"""Helpers shared by the benchmarks (imported by them; not a benchmark itself)."""
from __future__ import annotations

import os
import statistics
import sys
import time

import numpy as np
import torch


def load_ref_modules(rev: str, names=("actor", "baseline")):
    """``models/<name>.py`` as of git revision ``rev``, imported as the package ``models_ref``
    (for before/after timings of the same heads in one process).  Returns ``{name: module}``.

    The old files are written to a temporary directory ``models_ref/``; that package is
    registered in ``sys.modules`` with the directory as its ``__path__`` (so its modules import
    as ``models_ref.<name>`` and see each other by relative import), without putting anything on
    ``sys.path``."""
    import atexit
    import importlib
    import importlib.util
    import shutil
    import subprocess
    import tempfile
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository
    tmp = tempfile.mkdtemp(prefix="bench_ref_")
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    pkg = os.path.join(tmp, "models_ref")
    os.makedirs(pkg)
    open(os.path.join(pkg, "__init__.py"), "w").close()
    for n in names:
        src = subprocess.run(["git", "-C", root, "show", f"{rev}:models/{n}.py"], capture_output=True, text=True)
        if src.returncode:
            raise SystemExit(f"--ref {rev}: cannot read models/{n}.py: {src.stderr.strip()}")
        with open(os.path.join(pkg, f"{n}.py"), "w") as f:
            f.write(src.stdout)
    spec = importlib.util.spec_from_file_location("models_ref", os.path.join(pkg, "__init__.py"),
                                                  submodule_search_locations=[pkg])
    package = importlib.util.module_from_spec(spec)
    sys.modules["models_ref"] = package
    spec.loader.exec_module(package)
    return {n: importlib.import_module(f"models_ref.{n}") for n in names}


def observations(B, size, gen, data=None):
    """A batch of ``B`` policy observations: ``B`` random frames of the dataset ``data``
    (``sim.data.DemoDataset``), or random ``size`` px images and states drawn from ``gen``."""
    if data is not None:
        idx = np.random.default_rng(0).choice(len(data), B, replace=False)
        return dict(top=torch.from_numpy(data.top[idx]), wrist=torch.from_numpy(data.wrist[idx]),
                    state=torch.from_numpy(data.state[idx]),
                    instruction=[data.instructions[data.frame_episode[i]] for i in idx])
    return dict(top=torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=gen),
                wrist=torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=gen),
                state=torch.randn(B, 6, generator=gen) * 0.2,
                instruction=["put the red block on the blue pad"] * B)


def bench_policy(variant, u, bb, seed=0):
    """A ``build_policy(variant, u)`` on backbone ``bb`` (8 keypoints, normaliser fitted on noise),
    as the end-to-end benchmarks time it."""
    from models.policy import build_policy
    torch.manual_seed(seed)
    p = build_policy(variant, u, backbone=bb, keypoints=8)
    g = np.random.default_rng(0)  # cost does not depend on the statistics: fit on noise
    p.fit_normalizer(g.normal(size=(256, p.state_dim)).astype(np.float32) * 0.1,
                     g.normal(size=(256, p.action_dim)).astype(np.float32) * 0.02)
    return p


def train_batch(p, B, gen, cached=True):
    """A training batch of B random observations for ``p`` (cached frozen-backbone features, or
    raw images with ``cached=False``) and small random action chunks."""
    ob = observations(B, p.backbone.image_size, gen)
    batch = dict(state=ob["state"], actions=torch.randn(B, p.config.horizon, p.action_dim, generator=gen) * 0.02,
                 instruction=ob["instruction"])
    if cached:
        with torch.no_grad():
            batch["features"] = p.encode_frames(ob["top"], ob["wrist"])
    else:
        batch["top"], batch["wrist"] = ob["top"], ob["wrist"]
    return batch


def interleave(fns: dict, rounds: int, warmup: int = 1) -> dict:
    """Median seconds per call of each fn, calling them round-robin (noise hits all alike)."""
    times = {k: [] for k in fns}
    for r in range(warmup + rounds):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            if r >= warmup:
                times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}
