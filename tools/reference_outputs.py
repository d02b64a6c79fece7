"""Fixed seeded calls whose outputs must not change through a refactor.

    python3 -m tools.reference_outputs --out /tmp/ref.json            # record
    python3 -m tools.reference_outputs --compare /tmp/ref.json         # check (to float rounding)

Records, for each variant: the action chunk of a freshly seeded small policy on fixed
observations and fixed noise, and its training loss on a fixed batch; plus the first losses of
a tiny seeded ``train.py`` run (run in a subprocess: scripts are leaves).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

BK = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)


def policy_outputs() -> dict:
    from models import build_policy
    out = {}
    for variant in ("baseline", "equiactor", "equivla"):
        torch.manual_seed(0)
        p = build_policy(variant, 4, fields=4, depth=1, heads=2, horizon=4, n_action_steps=2, backbone_kwargs=BK,
                         focus_aux=False, focus_relative=False)
        g = torch.Generator().manual_seed(1)
        p.fit_normalizer(torch.randn(64, 6, generator=g), torch.randn(64, p.action_dim, generator=g))
        obs = {"top": torch.randint(0, 256, (3, 32, 32, 3), dtype=torch.uint8, generator=g),
               "wrist": torch.randint(0, 256, (3, 32, 32, 3), dtype=torch.uint8, generator=g),
               "state": torch.randn(3, 6, generator=g),
               "instruction": ["put the red block on the blue pad", "stack the green block", "zorp"]}
        noise = torch.randn(3, 4, p.action_dim, generator=g)
        chunk = p.eval().predict_action_chunk(obs, noise=noise)
        batch = dict(obs, actions=torch.randn(3, 4, p.action_dim, generator=g))
        torch.manual_seed(2)
        loss, _ = p.train()(batch, noise_samples=2)
        out[variant] = {"chunk": chunk.flatten().tolist(), "loss": float(loss.detach())}
    return out


def training_losses() -> list:
    with tempfile.TemporaryDirectory() as d:
        args = ["--variant", "equivla", "--tasks", "pick_place", "--episodes", "3", "--data-dir", f"{d}/data",
                "--backbone", f"{d}/bb.safetensors", "--pretrain-steps", "3", "--pretrain-scenes", "8",
                "--cache-dir", f"{d}/cache", "--steps", "4", "--batch-size", "4", "--out", f"{d}/run",
                "--fields", "2", "--depth", "1", "--heads", "1", "--log-every", "1", "--eval-episodes", "0",
                "--group-order", "4", "--horizon", "8", "--n-action-steps", "4"]
        r = subprocess.run([sys.executable, "train.py"] + args, capture_output=True, text=True,
                           cwd=Path(__file__).resolve().parents[1])
        if r.returncode:
            raise SystemExit(r.stderr[-2000:])
        return [json.loads(x)["loss"] for x in Path(f"{d}/run/metrics.jsonl").read_text().splitlines()]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="write the reference JSON here")
    ap.add_argument("--compare", default=None, help="compare against this reference JSON")
    ap.add_argument("--rtol", type=float, default=1e-5, help="relative tolerance of the comparison")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    now = {"policy": policy_outputs(), "train_losses": training_losses()}
    if a.out:
        Path(a.out).write_text(json.dumps(now))
    if a.compare:
        ref = json.loads(Path(a.compare).read_text())
        worst = 0.0
        for v in ref["policy"]:
            for k in ("chunk", "loss"):
                x, y = np.asarray(now["policy"][v][k]), np.asarray(ref["policy"][v][k])
                worst = max(worst, float(np.max(np.abs(x - y) / (np.abs(y) + 1e-6))))
        x, y = np.asarray(now["train_losses"]), np.asarray(ref["train_losses"])
        worst = max(worst, float(np.max(np.abs(x - y) / (np.abs(y) + 1e-6))))
        print(json.dumps({"max_relative_difference": worst, "same": worst <= a.rtol}))
        if worst > a.rtol:
            raise SystemExit(1)


if __name__ == "__main__":
    main()
