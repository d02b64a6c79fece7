r"""Exact normalisation layers for mixed representations of C_u.

Both layers map ``(..., rep.dim)`` -> ``(..., rep.dim)`` (features last, any leading dims)
with ``f(rho(g) x) = rho(g) f(x)`` for every g in C_u.  What each field may do
(see :mod:`cyclic._fields` for the categories):

* trivial coordinates: anything -- mean subtraction, division by the standard deviation,
  affine weight and bias (like ``nn.BatchNorm1d`` / ``nn.LayerNorm``);
* regular fields: subtract a *scalar* (the mean over the field's u entries, times the
  constant vector, which is invariant) and divide by a scalar; weight and bias one per
  field, shared over the group axis (exactly ``nn.BatchNorm1d`` on ``(N, C, u)`` and
  :class:`cyclic.RegularLayerNorm`);
* sign and 2-D fields (irreps rho_w, w > 0, and ``R_w`` blocks): scale only.  Subtracting
  a (running) mean vector mu would need rho(g) mu = mu, i.e. mu = 0 on a non-trivial irrep;
  a bias is impossible for the same reason.  They are divided by the root mean square
  sqrt(E|x_f|^2 / d) and multiplied by one learnable weight per field.

Every scale is a function of invariants (norms, means of invariant coordinates), so it
commutes with the orthogonal rho(g).  Parameter and statistics vectors are ordered by
category: trivial coordinates, then regular fields, then sign fields, then 2-D fields,
each in rep order; ``weight`` has one entry per field, ``bias`` one per trivial coordinate and
regular field.  For a purely trivial or purely regular rep the ``state_dict`` has the
same names and shapes as ``nn.BatchNorm1d`` / ``nn.LayerNorm`` / :class:`cyclic.RegularLayerNorm`.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ._fields import FieldLayout, RepModule
from .reps import Rep

__all__ = ["EquivariantBatchNorm", "EquivariantLayerNorm"]

_NORM = ("sign", "plane")


def _check_eps(eps, who):
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"{who}: eps must be a finite number >= 0, got {eps!r}")
    return float(eps)


class _FieldNorm(RepModule):
    def __init__(self, rep: Rep, eps: float, affine: bool):
        super().__init__()
        self._set_reps(rep, rep)
        self.eps = _check_eps(eps, type(self).__name__)
        self.layout = lay = FieldLayout(rep)
        self.n_t, self.n_r = lay.count("trivial"), lay.count("regular")
        self.n_n = sum(lay.count(c) for c in _NORM)
        self.affine = bool(affine)
        if affine:
            self.weight = nn.Parameter(torch.ones(self.n_t + self.n_r + self.n_n))
            self.bias = nn.Parameter(torch.zeros(self.n_t + self.n_r))
        else:
            self.register_parameter("weight", None)
            self.register_parameter("bias", None)

    def _affine(self, dtype):
        """(w_t, w_r, w_n, b_t, b_r) or Nones."""
        if self.weight is None:
            return None, None, None, None, None
        w, b = self.weight.to(dtype), self.bias.to(dtype)
        t, r = self.n_t, self.n_r
        if not (t or self.n_n):  # purely regular: no slicing (fewer autograd nodes per call)
            return None, w, None, None, b
        if not (r or self.n_n):
            return w, None, None, b, None
        return w[:t], w[t:t + r], w[t + r:], b[:t], b[t:]

    def _norm_fields(self, x):
        """[(category, index (n, d), fields (..., n, d))] for the sign and plane fields."""
        lay = self.layout
        return [(c, lay.index[c], lay.gather(x, c)) for c in _NORM if lay.count(c)]


class EquivariantBatchNorm(_FieldNorm):
    r"""Batch normalisation on any representation: ``(..., rep.dim)`` -> ``(..., rep.dim)``;
    statistics over all leading dims (every token of every sample), per field.

    * trivial coordinate i: ``(x_i - mu_i) / sqrt(var_i + eps) * w_i + b_i``;
    * regular field f: mu_f, var_f over the batch *and* its u entries,
      ``(x_f - mu_f 1) / sqrt(var_f + eps) * w_f + b_f 1`` -- bit for bit ``F.batch_norm``
      on ``(N, C, u)``, i.e. ``nn.BatchNorm1d(C)``;
    * sign / 2-D field f (dimension d): ``x_f / sqrt(s_f + eps) * w_f`` with
      s_f = E|x_f|^2 / d, the mean square (no mean subtraction, no bias).

    Training mode uses the batch statistics and updates the running ones,
    ``running = (1 - momentum) running + momentum * batch`` (``running_var`` with the
    unbiased variance, as torch does; ``running_sq`` with s_f); eval mode uses the running
    statistics.  In training mode the contract holds with one g acting on the whole batch
    (the batch statistics are invariant); in eval mode per sample.  Buffers:
    ``running_mean``, ``running_var`` (trivial coordinates then regular fields),
    ``running_sq`` (norm fields), ``num_batches_tracked``.

    Args: rep; momentum in [0, 1]; eps >= 0; affine: learn ``weight`` (per field) and
    ``bias`` (per trivial coordinate / regular field).
    """

    def __init__(self, rep: Rep, momentum: float = 0.1, eps: float = 1e-5, affine: bool = True):
        super().__init__(rep, eps, affine)
        if isinstance(momentum, bool) or not isinstance(momentum, (int, float)) or not 0.0 <= momentum <= 1.0:
            raise ValueError(f"EquivariantBatchNorm: momentum must be a number in [0, 1], got {momentum!r}")
        self.momentum = float(momentum)
        self.register_buffer("running_mean", torch.zeros(self.n_t + self.n_r))
        self.register_buffer("running_var", torch.ones(self.n_t + self.n_r))
        # only with sign/2-D fields, so a purely trivial / regular rep has BatchNorm1d's state_dict
        self.register_buffer("running_sq", torch.ones(self.n_n) if self.n_n else None)
        self.register_buffer("num_batches_tracked", torch.tensor(0, dtype=torch.long))
        # only sign / 2-D fields: one whole-tensor pass (see _norm_only); per coordinate (rep
        # order) the position of its field in running_sq / weight, and the (D, n_n) matrix of
        # 1/d_f that averages per-coordinate mean squares into per-field ones
        self._norm_only = self.n_n > 0 and not (self.n_t or self.n_r)
        if self._norm_only:
            D, k = rep.dim, 0
            field_of = torch.empty(D, dtype=torch.long)
            for c in _NORM:
                for coords in self.layout.index[c]:
                    field_of[coords] = k
                    k += 1
            avg = torch.zeros(D, self.n_n)
            avg[torch.arange(D), field_of] = 1.0
            avg /= avg.sum(0, keepdim=True)
            self.register_buffer("_field_of", field_of, persistent=False)
            self.register_buffer("_field_avg", avg, persistent=False)

    def reset_running_stats(self) -> None:
        """Reset the running statistics: ``running_mean`` to 0, ``running_var`` and
        ``running_sq`` to 1, ``num_batches_tracked`` to 0 (as ``nn.BatchNorm1d``)."""
        self.running_mean.zero_()
        self.running_var.fill_(1.0)
        if self.running_sq is not None:
            self.running_sq.fill_(1.0)
        self.num_batches_tracked.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., rep.dim)`` -> ``(..., rep.dim)``; batch statistics (and running update) in training mode,
        running statistics in eval mode."""
        self._check_input(x)
        lay, t, r = self.layout, self.n_t, self.n_r
        if self.training and (t or self.n_n) and x.numel() < 2 * x.shape[-1]:
            raise ValueError(f"EquivariantBatchNorm needs more than one sample in training mode (leading dims "
                             f"{tuple(x.shape[:-1])}); use eval() for single samples")
        if self.training:
            self.num_batches_tracked += 1
        w_t, w_r, w_n, b_t, b_r = self._affine(x.dtype)
        if self._norm_only:
            return self._norm_only_forward(x, w_n)
        if not (t or self.n_n):  # purely regular: BatchNorm1d on (N, r, u), one view each way
            y = F.batch_norm(x.reshape(-1, r, self.u), self.running_mean, self.running_var, w_r, b_r,
                             self.training, self.momentum, self.eps)
            return y.view(x.shape)
        lead = x.shape[:-1]
        parts = []
        if t:
            # contiguous: F.batch_norm rounds a strided slice differently (one sample vs a batch)
            xt = lay.gather(x, "trivial").reshape(-1, t).contiguous()
            y = F.batch_norm(xt, self.running_mean[:t], self.running_var[:t], w_t, b_t, self.training,
                             self.momentum, self.eps)
            parts.append((lay.index["trivial"], y.reshape(*lead, t)))
        if r:
            xr = lay.gather(x, "regular").reshape(-1, r, self.u).contiguous()
            y = F.batch_norm(xr, self.running_mean[t:], self.running_var[t:], w_r, b_r, self.training,
                             self.momentum, self.eps)
            parts.append((lay.index["regular"], y.reshape(*lead, r * self.u)))
        i = 0
        for _, idx, xf in self._norm_fields(x):
            n = idx.shape[0]
            if self.training:
                s = (xf * xf).mean(-1).reshape(-1, n).mean(0)  # (n,) E|x_f|^2 / d
                with torch.no_grad():
                    self.running_sq[i:i + n].mul_(1 - self.momentum).add_(self.momentum * s.detach().to(
                        self.running_sq.dtype))
            else:
                s = self.running_sq[i:i + n].to(x.dtype)
            scale = torch.rsqrt(s + self.eps)
            if w_n is not None:
                scale = scale * w_n[i:i + n]
            parts.append((idx, (xf * scale[:, None]).flatten(-2)))
            i += n
        return lay.assemble(parts, x)

    def _norm_only_forward(self, x: torch.Tensor, w_n) -> torch.Tensor:
        """The rep has only sign / 2-D fields: the forward above in a few whole-tensor ops.
        Per coordinate c the mean square over the batch q_c = E x_c^2, per field
        s_f = sum_{c in f} q_c / d_f (one small matmul), and ``x * scale[field_of]`` -- the
        same s_f, scales and running update as the per-category loop, up to float rounding."""
        if self.training:
            x2 = x.reshape(-1, x.shape[-1])
            s = (x2 * x2).mean(0) @ self._field_avg.to(x.dtype)  # (n_n,)
            with torch.no_grad():
                self.running_sq.mul_(1 - self.momentum).add_(self.momentum * s.detach().to(self.running_sq.dtype))
        else:
            s = self.running_sq.to(x.dtype)
        scale = torch.rsqrt(s + self.eps)
        if w_n is not None:
            scale = scale * w_n
        return x * scale[self._field_of]


class EquivariantLayerNorm(_FieldNorm):
    r"""Layer normalisation on any representation: per token (statistics over the feature
    axis only), ``(..., rep.dim)`` -> ``(..., rep.dim)``.

    With S the "scalar-like" coordinates (trivial coordinates and every entry of every
    regular field -- their mean mu is invariant, and mu times the constant vector is an
    invariant vector) and D = rep.dim:

        mu      = mean_{i in S} x_i                          (no centring if S is empty)
        sigma^2 = ( sum_{i in S} (x_i - mu)^2 + sum_{sign/2-D fields f} |x_f|^2 ) / D
        y_i     = (x_i - mu) / sqrt(sigma^2 + eps) * w + b    on S (w, b per trivial
                  coordinate / per regular field, shared over u)
        y_f     = x_f / sqrt(sigma^2 + eps) * w_f             on sign / 2-D fields

    mu and sigma are invariant (norms and means of invariants), hence
    ``f(rho(g) x) = rho(g) f(x)`` per token.  One scale per token, not per field: a
    per-token *per-field* normalisation would map every non-zero field to unit length and
    throw its magnitude away.  For ``Rep.regular(u, C)`` this is exactly
    :class:`cyclic.RegularLayerNorm` (same ``weight``/``bias`` shapes and values), for
    ``Rep.trivial(u, n)`` exactly ``nn.LayerNorm(n)``.
    """

    def __init__(self, rep: Rep, eps: float = 1e-5, affine: bool = True):
        super().__init__(rep, eps, affine)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., rep.dim)`` -> ``(..., rep.dim)``, statistics per token."""
        self._check_input(x)
        lay, t, r, D = self.layout, self.n_t, self.n_r, self.in_rep.dim
        if D == 0:
            return x.clone()
        w_t, w_r, w_n, b_t, b_r = self._affine(x.dtype)
        xt = lay.gather(x, "trivial")[..., 0]  # (..., t)
        xr = lay.gather(x, "regular")  # (..., r, u)
        ns = t + r * self.u
        if ns:
            mu = (xt.sum(-1, keepdim=True) + xr.sum((-2, -1))[..., None]) / ns  # (..., 1)
            xt, xr = xt - mu, xr - mu[..., None]
        norm_fields = self._norm_fields(x)
        total = (xt * xt).sum(-1) + (xr * xr).sum((-2, -1))
        for _, _, xf in norm_fields:
            total = total + (xf * xf).sum((-2, -1))
        inv = torch.rsqrt(total / D + self.eps)[..., None]  # (..., 1)
        parts = []
        if t:
            yt = xt * inv
            if w_t is not None:
                yt = yt * w_t + b_t
            parts.append((lay.index["trivial"], yt))
        if r:
            yr = xr * inv[..., None]
            if w_r is not None:
                yr = yr * w_r[:, None] + b_r[:, None]
            parts.append((lay.index["regular"], yr.flatten(-2)))
        i = 0
        for _, idx, xf in norm_fields:
            n = idx.shape[0]
            yf = xf * inv[..., None]
            if w_n is not None:
                yf = yf * w_n[i:i + n, None]
            parts.append((idx, yf.flatten(-2)))
            i += n
        return lay.assemble(parts, x)
