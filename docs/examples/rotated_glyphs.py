"""Train on upright glyphs, test on rotated ones: a C_4 group-convolution network vs a plain CNN.

    python3 docs/examples/rotated_glyphs.py [--steps 300] [--train 2048] [--test 1024]

Six stroke glyphs (L T F P Z E, none a rotation of another) are drawn with numpy at random
size, position, thickness and small tilt.  Both models see only upright training images; the
rotated test set turns every test image by a random quarter turn (90, 180 or 270 degrees).
"""
import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cyclic import GroupConv2d, GroupPooling2d, LiftingConv2d, rotate_image

GLYPHS = {  # strokes (x0, y0, x1, y1) in a unit box, y down
    "L": [(0, 0, 0, 1), (0, 1, .6, 1)],
    "T": [(0, 0, 1, 0), (.5, 0, .5, 1)],
    "F": [(0, 0, 0, 1), (0, 0, .7, 0), (0, .5, .5, .5)],
    "P": [(0, 0, 0, 1), (0, 0, .6, 0), (.6, 0, .6, .5), (0, .5, .6, .5)],
    "Z": [(0, 0, .8, 0), (.8, 0, 0, 1), (0, 1, .8, 1)],
    "E": [(0, 0, 0, 1), (0, 0, .7, 0), (0, .5, .5, .5), (0, 1, .7, 1)],
}
S = 28  # image side


def draw(n, rng):
    """n random upright glyph images (n, 1, S, S) in [0, 1] and their labels."""
    labels, yy, xx = rng.integers(0, len(GLYPHS), n), *np.mgrid[0:S, 0:S].astype(float)
    images = np.zeros((n, S, S))
    for i, lab in enumerate(labels):
        scale, (cx, cy), t = rng.uniform(11, 16), rng.uniform(11.5, 15.5, 2), rng.uniform(-.2, .2)
        rot, width = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]), rng.uniform(.9, 1.6)
        for seg in list(GLYPHS.values())[lab]:
            (x0, y0), (x1, y1) = ((rot @ (np.array(p) - .5)) * scale + (cx, cy) for p in (seg[:2], seg[2:]))
            d = np.array([x1 - x0, y1 - y0])
            s = np.clip(((xx - x0) * d[0] + (yy - y0) * d[1]) / (d @ d), 0, 1)  # nearest point of the stroke
            dist = np.hypot(xx - x0 - s * d[0], yy - y0 - s * d[1])
            images[i] = np.maximum(images[i], np.clip(width + .5 - dist, 0, 1))
    return torch.tensor(images[:, None], dtype=torch.float32), torch.tensor(labels)


def equivariant(u=4, f=(6, 12, 16)):  # image -> f regular fields of C_u -> invariants -> logits
    return nn.Sequential(LiftingConv2d(1, f[0], u, 5), nn.ReLU(), nn.MaxPool2d(2),
                         GroupConv2d(f[0], f[1], u, 3), nn.ReLU(), nn.MaxPool2d(2),
                         GroupConv2d(f[1], f[2], u, 3), nn.ReLU(), GroupPooling2d(f[2], u),
                         nn.AdaptiveMaxPool2d(1), nn.Flatten(), nn.Linear(f[2], len(GLYPHS)))


def plain(c=(24, 48, 64)):  # the same architecture with ordinary convolutions of the same channel widths
    return nn.Sequential(nn.Conv2d(1, c[0], 5, padding=2), nn.ReLU(), nn.MaxPool2d(2),
                         nn.Conv2d(c[0], c[1], 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
                         nn.Conv2d(c[1], c[2], 3, padding=1), nn.ReLU(),
                         nn.AdaptiveMaxPool2d(1), nn.Flatten(), nn.Linear(c[2], len(GLYPHS)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for flag, default in (("--steps", 300), ("--train", 2048), ("--test", 1024), ("--seed", 0)):
        ap.add_argument(flag, type=int, default=default)  # --steps: Adam steps per model, batch 64
    a = ap.parse_args()
    torch.manual_seed(a.seed); rng = np.random.default_rng(a.seed)
    (xtr, ytr), (xte, yte) = draw(a.train, rng), draw(a.test, rng)
    turns = rng.integers(1, 4, a.test)  # 1, 2 or 3 quarter turns per test image (exact rot90)
    xrot = torch.stack([rotate_image(x, int(k), 4) for x, k in zip(xte, turns)])
    for name, model in (("C_4 group conv", equivariant()), ("plain CNN", plain())):
        t0, opt = time.time(), torch.optim.Adam(model.parameters(), lr=3e-3)
        for _ in range(a.steps):
            idx = torch.randint(0, a.train, (64,))
            loss = F.cross_entropy(model(xtr[idx]), ytr[idx])
            opt.zero_grad(); loss.backward(); opt.step()
        with torch.no_grad():
            acc = [float((model(x).argmax(1) == yte).float().mean()) for x in (xte, xrot)]
        print(f"{name:15s} params {sum(p.numel() for p in model.parameters()):6d}  upright test acc {acc[0]:.3f}  "
              f"rotated test acc {acc[1]:.3f}  ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
