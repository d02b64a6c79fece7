"""Equivariance-preserving normalisation of states and actions (DESIGN-NOTES "Normalisation").

``x_n = (x - offset) * scale`` per coordinate, with statistics derived from the
representation, block by block:

* trivial ``"0"`` coordinates (z, gripper, dyaw, ...): min-max to [-1, 1] (free: invariant);
* 2-D rotation blocks (``"Rw"`` / 2-D irreps, e.g. xy position, delta xy): ONE common scale
  per block (1 / max radius seen in the data), no centring -- the centre is the rotation
  axis, so ``normalise(rho(g) x) == rho(g) normalise(x)`` (per-axis min-max of x and y would
  break this);
* a 2-D block whose data all lie on the unit circle (cos yaw, sin yaw) is left as is;
* 1-D sign irreps and regular blocks: one common scale (max |x|), no centring.

Statistics live in persistent buffers, so they ride in the policy's safetensors checkpoint.

>>> from cyclic import Rep
>>> nz = Normalizer("1xR1 + 3x0", 8)
>>> a = torch.randn(100, 5); _ = nz.fit(a)
>>> g = 3; rep = Rep("1xR1 + 3x0", 8)
>>> bool(torch.allclose(nz.normalize(rep.act(g, a)), rep.act(g, nz.normalize(a)), atol=1e-5))
True
"""
from __future__ import annotations

import torch
from torch import nn

from cyclic import Rep

__all__ = ["Normalizer"]


class Normalizer(nn.Module):
    """Per-coordinate affine normalisation whose structure follows a :class:`cyclic.Rep`.

    Args:
        rep: spec string or Rep (e.g. ``"1xR1 + 1x0 + 1xR1 + 1x0"``); u: group order.
    Buffers ``offset``, ``scale`` (dim,) and ``fitted`` (scalar); ``fit(x (..., dim))``,
    ``normalize(x)``, ``unnormalize(x)``.
    """

    def __init__(self, rep, u: int):
        super().__init__()
        self.rep = rep if isinstance(rep, Rep) else Rep(rep, u)
        d = self.rep.dim
        self.register_buffer("offset", torch.zeros(d))
        self.register_buffer("scale", torch.ones(d))
        self.register_buffer("fitted", torch.zeros(()))

    @torch.no_grad()
    def fit(self, x, unit_tol: float = 1e-3) -> "Normalizer":
        x = torch.as_tensor(x, dtype=torch.float64).reshape(-1, self.rep.dim)
        if x.shape[0] == 0:
            raise ValueError("Normalizer.fit: no data")
        if not torch.isfinite(x).all():
            raise ValueError("Normalizer.fit: data contain NaN or inf")
        off, sc = torch.zeros(self.rep.dim, dtype=torch.float64), torch.ones(self.rep.dim, dtype=torch.float64)
        u = self.rep.u
        for (m, b), sl in zip(self.rep.terms, self.rep.slices()):
            d = b.dim(u)
            for c in range(m):
                s = slice(sl.start + c * d, sl.start + (c + 1) * d)
                xb = x[:, s]
                if b.kind == "irrep" and b.w == 0:  # trivial: min-max to [-1, 1]
                    lo, hi = xb.min(0).values, xb.max(0).values
                    rng = hi - lo
                    off[s] = torch.where(rng > 1e-8, (hi + lo) / 2, lo)
                    sc[s] = torch.where(rng > 1e-8, 2.0 / rng.clamp_min(1e-8), torch.ones_like(rng))
                else:
                    r = xb.norm(dim=1) if d > 1 else xb.abs()[:, 0]
                    if d == 2 and (r - 1).abs().max() < unit_tol:
                        continue  # (cos, sin): leave as is
                    rmax = float(r.max())
                    sc[s] = 1.0 / rmax if rmax > 1e-8 else 1.0
        self.offset.copy_(off.float())
        self.scale.copy_(sc.float())
        self.fitted.fill_(1.0)
        return self

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.offset.to(x.dtype)) * self.scale.to(x.dtype)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x / self.scale.to(x.dtype) + self.offset.to(x.dtype)

    def extra_repr(self) -> str:
        return f"{self.rep} (C_{self.rep.u}), fitted={bool(self.fitted)}"
