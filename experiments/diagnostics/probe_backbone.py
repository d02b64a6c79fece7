"""Do the frozen ViT's tokens locate objects?  Probes on demonstration frames; prints JSON.

    python3 -m experiments.diagnostics.probe_backbone --backbone checkpoints/backbone-scenes.safetensors \\
        --data data/place-relative [--heldout data/place-heldout]

Target: xy of the object the instruction names (``focus_xy[:, 0]``).  Train on 80% of
``--frames`` random frames, report held-out RMSE (metres) of
* a ridge regression from the flattened tokens (N*D features; position enters through the slot),
* the same from raw pixels (reference),
* a soft-argmax probe (per-token MLP logit, softmax over tokens, weighted patch centres), the
  content-based readout that attention has to learn,
* the constant predictor (mean of the training targets).

``--heldout DIR`` also tests the ridge probe at the first frame of every episode of DIR (the
gripper away from the block): if its "object" estimate lies near the gripper rather than the
block, the tokens encode the gripper -- the two coincide in most demonstration frames.
"""
import argparse
import json

import numpy as np
import torch


def ridge_predict(Xtr, Ytr, Xte, lam):
    """Ridge regression fitted on (Xtr, Ytr), predictions for Xte."""
    Xtr, Ytr, Xte = Xtr.double(), Ytr.double(), Xte.double()
    mu, ym = Xtr.mean(0), Ytr.mean(0)
    A = Xtr - mu
    W = torch.linalg.solve(A.T @ A + lam * torch.eye(A.shape[1], dtype=torch.float64), A.T @ (Ytr - ym))
    return (Xte - mu) @ W + ym


def ridge_rmse(X, Y, ntr, lam):
    """Held-out RMSE of a ridge regression fitted on the first ``ntr`` rows."""
    P = ridge_predict(X[:ntr], Y[:ntr], X[ntr:], lam)
    return float(((P - Y[ntr:].double()) ** 2).mean().sqrt())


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
    ap = argparse.ArgumentParser(prog="python3 -m experiments.diagnostics.probe_backbone",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", required=True)
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--heldout", default=None,
                    help="a dataset dir: also test the ridge probe (fitted on all --frames) on the first frame of "
                         "each of its episodes, where the gripper is away from the block, and report the "
                         "median distance of its predictions to the block and to the gripper")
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
    extra = {}
    if a.heldout:
        hd = sim.data.DemoDataset([a.heldout])
        h0 = np.asarray(hd.episode_start, dtype=np.int64)
        xh = torch.from_numpy(hd.top[h0]).permute(0, 3, 1, 2).float() / 255 * circular_mask(bb.image_size)
        with torch.no_grad():
            th = bb.vit(xh)
        yh, gh = torch.from_numpy(hd.focus_xy[h0][:, 0]).double(), torch.from_numpy(hd.state[h0][:, :2]).double()
        out = {}
        for lam in (10.0, 100.0):
            p = ridge_predict(tok.reshape(n, -1), y, th.reshape(len(h0), -1), lam)
            out[f"lam{lam:g}"] = {"to_object_m": float((p - yh).norm(dim=1).median()),
                                  "to_gripper_m": float((p - gh).norm(dim=1).median())}
        extra = {"heldout_step0": dict(out, episodes=len(h0),
                                       gripper_to_object_m=float((yh - gh).norm(dim=1).median()))}
    print(json.dumps({
        "frames": n, "train": ntr, **extra,
        "ridge_tokens_rmse_m": min(ridge_rmse(tok.reshape(n, -1), y, ntr, lam) for lam in (1.0, 10.0, 100.0)),
        "ridge_pixels_rmse_m": min(ridge_rmse(x.reshape(n, -1), y, ntr, lam) for lam in (1.0, 10.0, 100.0)),
        "softargmax_tokens_rmse_m": softargmax_rmse(tok, y, ntr, centers),
        "constant_rmse_m": float(((y[ntr:] - y[:ntr].mean(0)) ** 2).mean().sqrt()),
    }))


if __name__ == "__main__":
    main()
