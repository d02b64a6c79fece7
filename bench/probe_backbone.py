"""Do the frozen ViT's tokens locate objects?  Probes on demonstration frames; prints JSON.

    python3 bench/probe_backbone.py --backbone checkpoints/backbone.safetensors --data data/align-relative

Target: xy of the object the instruction names (``focus_xy[:, 0]``).  Train on 80% of
``--frames`` random frames, report held-out RMSE (metres) of
* a ridge regression from the flattened tokens (N*D features; position enters through the slot),
* the same from raw pixels (reference),
* a soft-argmax probe (per-token MLP logit, softmax over tokens, weighted patch centres), the
  content-based readout that attention has to learn,
* the constant predictor (mean of the training targets).
"""
import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import numpy as np
import torch


def ridge_rmse(X, Y, ntr, lam):
    X = X.double()
    Y = Y.double()
    mu, ym = X[:ntr].mean(0), Y[:ntr].mean(0)
    Xtr, Xte = X[:ntr] - mu, X[ntr:] - mu
    W = torch.linalg.solve(Xtr.T @ Xtr + lam * torch.eye(X.shape[1], dtype=torch.float64), Xtr.T @ (Y[:ntr] - ym))
    return float(((Xte @ W + ym - Y[ntr:]) ** 2).mean().sqrt())


def softargmax_rmse(tok, y, ntr, centers, steps=600, lr=3e-3, scale=0.2):
    torch.manual_seed(0)
    head = torch.nn.Sequential(torch.nn.Linear(tok.shape[-1], 64), torch.nn.GELU(), torch.nn.Linear(64, 1))
    opt = torch.optim.Adam(head.parameters(), lr)
    for _ in range(steps):
        b = torch.randint(0, ntr, (64,))
        p = (head(tok[b]).squeeze(-1).softmax(-1) @ centers) * scale
        loss = ((p - y[b]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        p = (head(tok[ntr:]).squeeze(-1).softmax(-1) @ centers) * scale
    return float(((p - y[ntr:]) ** 2).mean().sqrt())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", required=True)
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--frames", type=int, default=2000)
    a = ap.parse_args()
    import sim
    from cyclic import circular_mask, patch_centers
    from models.backbone import Backbone

    bb = Backbone.load(a.backbone).freeze()
    ds = sim.data.DemoDataset(a.data)
    n = min(a.frames, len(ds))
    ntr = int(0.8 * n)
    idx = np.random.default_rng(0).choice(len(ds), n, replace=False)
    x = torch.from_numpy(ds.top[idx]).permute(0, 3, 1, 2).float() / 255 * circular_mask(bb.image_size)
    with torch.no_grad():
        tok = torch.cat([bb.vit(x[i:i + 200]) for i in range(0, n, 200)])
    y = torch.from_numpy(ds.focus_xy[idx][:, 0]).float()
    centers = patch_centers(bb.grid).float() / (bb.grid / 2)
    print(json.dumps({
        "frames": n, "train": ntr,
        "ridge_tokens_rmse_m": min(ridge_rmse(tok.reshape(n, -1), y, ntr, lam) for lam in (1.0, 10.0, 100.0)),
        "ridge_pixels_rmse_m": min(ridge_rmse(x.reshape(n, -1), y, ntr, lam) for lam in (1.0, 10.0, 100.0)),
        "softargmax_tokens_rmse_m": softargmax_rmse(tok, y, ntr, centers),
        "constant_rmse_m": float(((y[ntr:] - y[:ntr].mean(0)) ** 2).mean().sqrt()),
    }))


if __name__ == "__main__":
    main()
