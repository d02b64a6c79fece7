r"""Freeze a model built from cyclic modules into plain torch modules (deployment).

:func:`export` returns a deep copy of a model in which every cyclic module is replaced by a
plain module computing the same function from *built* weights: no :class:`cyclic.Rep`, no Hom
basis, no weight expansion or memo at run time, only ``torch`` ops on parameters and constant
index/matrix buffers.  The copy runs under ``torch.export.export`` and (see the exceptions
below) ``torch.jit.script``; the original is not touched.

What each cyclic module becomes (layouts as in the source module: features last, regular
fields ``(..., C, u)`` flattened, feature maps ``(..., C, H, W)``):

===============================================  =============================================
``EquivariantLinear`` / ``RegularLinear``        ``nn.Linear`` holding ``dense_weight()`` (out, in)
                                                 and ``dense_bias()`` (``to_linear()``)
``RegularLayerNorm``                             ``nn.LayerNorm(C*u)`` with the per-field affine
                                                 repeated over the group axis
``RegularAdaLayerNorm``                          :class:`PlainAdaLayerNorm` (``nn.LayerNorm`` without
                                                 affine + the plain ``nn.Linear`` scale/shift)
``PointwiseNonlinearity``                        the matching ``nn`` activation (``nn.GELU`` for
                                                 ``F.gelu``, ...), see :func:`plain_activation`
``RegularMLP``                                   ``nn.Sequential(nn.Linear, activation, nn.Linear)``
``RegularMultiheadAttention``                    :class:`PlainMultiheadAttention` (dense ``q/k/v/out``
                                                 ``nn.Linear`` and the fused ``qkv`` for self-attention)
``InvariantQKAttention``                         :class:`PlainInvariantQKAttention`
``GroupPool``                                    :class:`PlainGroupPool` (mean / amax over u)
``NormNonlinearity`` / ``GatedNonlinearity``     :class:`PlainNormNonlinearity` / :class:`PlainGatedNonlinearity`
                                                 (index gathers + the same elementwise maths)
``FourierNonlinearity``                          :class:`PlainFourierNonlinearity` (the sampling matrix
                                                 A and its pseudo-inverse as float64 buffers)
``EquivariantLayerNorm``                         :class:`PlainEquivariantLayerNorm`
``EquivariantBatchNorm``                         :class:`PlainEquivariantBatchNorm` (running statistics,
                                                 eval mode only: training mode raises)
``GroupPooling`` (subgroup module)               :class:`PlainGroupPooling`
``RestrictedModule``                             :class:`PlainRestricted` (the two signed permutations
                                                 as buffers around the exported inner module)
``TensorProduct`` / ``EquivariantBilinear``      :class:`PlainTensorProduct` / :class:`PlainBilinear`
``LiftingConv2d`` / ``GroupConv2d``              :class:`PlainConv2d`: an ``nn.Conv2d`` with the stacked
                                                 ``kernel()`` and the bias repeated over u, reshaping any
                                                 leading dims to one batch axis as the source does
``GroupPooling2d``                               :class:`PlainGroupPooling2d`
``Sequential`` (typed chain, :func:`compose`)    ``nn.Sequential`` of the converted members
===============================================  =============================================

Outputs equal the source's to float round-off; for the layers CPU inference runs on the dense
path (``path="dense"`` or ``"auto"`` below the Fourier threshold) they are bit for bit the same
(``tests/test_export.py`` measures every module).  A layer on the Fourier path (``path="fourier"``
or ``"auto"`` at large widths) becomes the dense ``nn.Linear`` of the same map: equal to round-off.

The plain classes live in this file, hold no reference to cyclic objects and import nothing from
cyclic at run time; :func:`is_cyclic_module` tells a remaining (unconverted) cyclic module from
them, and :func:`export` raises ``ValueError`` naming any cyclic module it has no plain form for.

Limits (each raises a clear error rather than exporting something different):

* a user-supplied elementwise function that is not a torch activation (e.g. a lambda) is kept in
  :class:`PythonFunction`: eager and ``torch.export`` trace through it, ``torch.jit.script``
  cannot compile an arbitrary Python callable and raises ``RuntimeError`` saying so (pass
  ``F.gelu``, ``F.relu``, ... or an ``nn.Module`` activation instead);
* ``EquivariantBatchNorm`` is exported with its running statistics (inference); the plain copy
  in training mode raises ``RuntimeError`` (train the cyclic model, then export);
* float64 constant buffers (Fourier sampling matrices, tensor-product coefficients) are cast to
  the input dtype at run time, as the source does; ``exported.float()`` would round them once to
  float32 (the same values the source uses for float32 inputs).

>>> import torch
>>> from cyclic import Rep, RegularMLP
>>> mlp = RegularMLP(2, 4, 2, u=4)
>>> plain = export(mlp)
>>> x = torch.randn(3, 8)
>>> torch.equal(plain(x), mlp(x)), any(is_cyclic_module(m) for m in plain.modules())
(True, False)
"""
from __future__ import annotations

import copy
from collections import OrderedDict
from typing import List, Optional

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["export", "is_cyclic_module", "plain_activation", "PythonFunction", "PlainAdaLayerNorm",
           "PlainMultiheadAttention", "PlainInvariantQKAttention", "PlainGroupPool", "PlainNormNonlinearity",
           "PlainGatedNonlinearity", "PlainFourierNonlinearity", "PlainEquivariantLayerNorm",
           "PlainEquivariantBatchNorm", "PlainGroupPooling", "PlainRestricted", "PlainTensorProduct",
           "PlainBilinear", "PlainConv2d", "PlainGroupPooling2d", "PLAIN_CLASSES"]


# --------------------------------------------------------------------------------------- helpers
def _inverse(perm: torch.Tensor) -> torch.Tensor:
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(perm.numel())
    return inv


def _check_last(x: torch.Tensor, dim: int, who: str) -> None:
    if x.dim() == 0 or x.shape[-1] != dim:
        raise ValueError("{} expected input of shape (..., {}), got {}".format(who, dim, x.shape))


class PythonFunction(nn.Module):
    """An arbitrary elementwise Python callable ``fn`` as a module: ``(...) -> (...)``, shape kept.
    Works in eager mode and under ``torch.export`` (which traces through ``fn``); not under
    ``torch.jit.script``, which cannot compile an arbitrary callable -- it raises a ``RuntimeError``
    saying so."""

    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``fn(x)``, shape kept."""
        return self.fn(x)

    def __prepare_scriptable__(self):
        raise RuntimeError(
            f"cyclic.export: the elementwise function {self.fn!r} is an arbitrary Python callable, which "
            f"torch.jit.script cannot compile; build the cyclic module with a torch activation (F.gelu, F.relu, "
            f"F.silu, torch.sigmoid, torch.tanh, ...) or an nn.Module, or deploy with torch.export instead")


_ACTIVATIONS = [
    (F.gelu, nn.GELU), (F.relu, nn.ReLU), (torch.relu, nn.ReLU), (F.silu, nn.SiLU), (torch.sigmoid, nn.Sigmoid),
    (F.sigmoid, nn.Sigmoid), (torch.tanh, nn.Tanh), (F.tanh, nn.Tanh), (F.elu, nn.ELU), (F.softplus, nn.Softplus),
    (F.leaky_relu, nn.LeakyReLU), (F.mish, nn.Mish), (F.selu, nn.SELU), (F.hardtanh, nn.Hardtanh),
]


@torch.no_grad()
def plain_activation(fn) -> nn.Module:
    """The torch ``nn`` activation module computing the elementwise function ``fn`` (``F.gelu`` ->
    ``nn.GELU()``, ``F.relu`` / ``torch.relu`` -> ``nn.ReLU()``, ``F.silu``, ``torch.sigmoid``,
    ``torch.tanh``, ``F.elu``, ``F.softplus``, ``F.leaky_relu``, ``F.mish``, ``F.selu``,
    ``F.hardtanh`` with their default arguments); an ``nn.Module`` is copied (and converted if it
    is a cyclic one); anything else is wrapped in :class:`PythonFunction`."""
    if isinstance(fn, nn.Module):
        return _convert(copy.deepcopy(fn), {})
    for f, cls in _ACTIVATIONS:
        if fn is f:
            return cls()
    if not callable(fn):
        raise ValueError(f"cyclic.export: expected an elementwise callable, got {fn!r}")
    return PythonFunction(fn)


def _linear(m) -> nn.Linear:
    lin = m.to_linear()
    _copy_grad_flag(m, lin)
    return lin


def _copy_grad_flag(src: nn.Module, dst: nn.Module) -> None:
    flag = any(p.requires_grad for p in src.parameters())
    for p in dst.parameters():
        p.requires_grad_(flag)


def _param(t: Optional[torch.Tensor]) -> Optional[nn.Parameter]:
    return None if t is None else nn.Parameter(t.detach().clone())


# --------------------------------------------------------------------------------------- plain modules
class PlainAdaLayerNorm(nn.Module):
    """Plain form of :class:`cyclic.RegularAdaLayerNorm`: ``forward(x (..., L, C*u), cond)`` with
    ``cond`` ``(..., cond_dim)`` (one per sequence, leading dims ``x.shape[:-2]``) or
    ``(..., L, cond_dim)`` (one per token) -> ``(..., L, C*u)``:
    ``LN(x) * (1 + scale) + shift``, ``scale, shift = proj(silu(cond))`` per field, broadcast over u."""

    def __init__(self, fields: int, u: int, cond_dim: int, eps: float, proj: nn.Linear):
        super().__init__()
        self.fields, self.u, self.cond_dim = fields, u, cond_dim
        self.norm = nn.LayerNorm(fields * u, eps=eps, elementwise_affine=False)
        self.proj = proj

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """``x`` ``(..., L, C*u)``, ``cond`` ``(..., cond_dim)`` or ``(..., L, cond_dim)`` -> ``(..., L, C*u)``."""
        _check_last(x, self.fields * self.u, "PlainAdaLayerNorm x")
        _check_last(cond, self.cond_dim, "PlainAdaLayerNorm cond")
        lead = cond.shape[:-1]
        per_token = lead == x.shape[:-1]
        if not per_token and not (x.dim() >= 2 and lead == x.shape[:-2]):
            raise ValueError("PlainAdaLayerNorm: cond {} does not match x {} (one cond per sequence or per token)"
                             .format(cond.shape, x.shape))
        scale, shift = self.proj(F.silu(cond)).chunk(2, dim=-1)
        if per_token:
            scale, shift = scale[..., None], shift[..., None]
        else:
            scale, shift = scale[..., None, :, None], shift[..., None, :, None]
        y = self.norm(x).unflatten(-1, (self.fields, self.u))
        return torch.addcmul(shift, y, 1 + scale).flatten(-2)


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    return x.unflatten(-1, (heads, x.shape[-1] // heads)).transpose(-3, -2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    return x.transpose(-3, -2).flatten(-2)


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int,
            attn_mask: Optional[torch.Tensor], dropout_p: float) -> torch.Tensor:
    """Scaled dot-product attention of ``q`` ``(..., L, D)`` over ``k``, ``v`` ``(..., S, D)`` with
    ``heads`` heads (split along D, merged back): ``(..., L, D)``."""
    y = F.scaled_dot_product_attention(_split_heads(q, heads), _split_heads(k, heads), _split_heads(v, heads),
                                       attn_mask=attn_mask, dropout_p=dropout_p)
    return _merge_heads(y)


class PlainMultiheadAttention(nn.Module):
    """Plain form of :class:`cyclic.RegularMultiheadAttention`: ``forward(x (..., L, dim),
    context=None (..., S, kv_dim), attn_mask=None)`` -> ``(..., L, dim)`` with dense ``q``, ``k``,
    ``v``, ``out`` ``nn.Linear`` (same names as the source) and, where the source fuses the
    self-attention projection, one ``qkv`` ``nn.Linear`` (``cat([Wq, Wk, Wv])``) used when
    ``context`` is None."""

    def __init__(self, heads: int, dropout: float, q: nn.Linear, k: nn.Linear, v: nn.Linear, out: nn.Linear,
                 qkv: Optional[nn.Linear]):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q, self.k, self.v, self.out = q, k, v, out
        self.fused = qkv is not None
        self.qkv = qkv if qkv is not None else nn.Identity()

    def forward(self, x: torch.Tensor, context: Optional[torch.Tensor] = None,
                attn_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``x`` ``(..., L, dim)``, ``context`` ``(..., S, kv_dim)`` or None (self-attention) -> ``(..., L, dim)``."""
        if x.dim() < 2:
            raise ValueError("PlainMultiheadAttention expected a sequence (..., L, dim), got {}".format(x.shape))
        if context is None:
            if self.fused:
                qkv = self.qkv(x).chunk(3, dim=-1)
                q, k, v = qkv[0], qkv[1], qkv[2]
            else:
                q, k, v = self.q(x), self.k(x), self.v(x)
        else:
            if context.dim() != x.dim() or context.shape[:-2] != x.shape[:-2]:
                raise ValueError("PlainMultiheadAttention: context {} must have the leading dims of x {}"
                                 .format(context.shape, x.shape))
            q, k, v = self.q(x), self.k(context), self.v(context)
        return self.out(_attend(q, k, v, self.heads, attn_mask, self.dropout if self.training else 0.0))


class PlainInvariantQKAttention(nn.Module):
    """Plain form of :class:`cyclic.InvariantQKAttention`: ``forward(x (..., L, fields*u), context
    (..., S, ctx_dim), attn_mask=None)`` -> ``(..., L, fields*u)``; dense ``q`` (pool + projection),
    ``k``, ``v`` (broadcast to the regular fields), ``out``."""

    def __init__(self, heads: int, dropout: float, q: nn.Linear, k: nn.Linear, v: nn.Linear, out: nn.Linear):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q, self.k, self.v, self.out = q, k, v, out

    def forward(self, x: torch.Tensor, context: torch.Tensor,
                attn_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``x`` ``(..., L, fields*u)``, ``context`` ``(..., S, ctx_dim)`` -> ``(..., L, fields*u)``."""
        if x.dim() < 2 or context.dim() != x.dim() or context.shape[:-2] != x.shape[:-2]:
            raise ValueError("PlainInvariantQKAttention expected x (..., L, dim) and context (..., S, ctx_dim) with "
                             "the same leading dims, got {} and {}".format(x.shape, context.shape))
        q, k, v = self.q(x), self.k(context), self.v(context)
        return self.out(_attend(q, k, v, self.heads, attn_mask, self.dropout if self.training else 0.0))


class PlainGroupPool(nn.Module):
    """Plain form of :class:`cyclic.GroupPool`: ``(..., C*u)`` -> ``(..., C)``, mean or max over each
    field's u entries."""

    def __init__(self, u: int, mode: str):
        super().__init__()
        self.u, self.mode = u, mode

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., C*u)`` -> ``(..., C)``."""
        if x.dim() == 0 or x.shape[-1] % self.u != 0:
            raise ValueError("PlainGroupPool expected (..., C*{}), got {}".format(self.u, x.shape))
        f = x.unflatten(-1, (x.shape[-1] // self.u, self.u))
        return f.mean(-1) if self.mode == "mean" else f.amax(-1)


class _FieldPart(nn.Module):
    """One category of fields of :class:`PlainNormNonlinearity`: ``x (..., dim)`` -> the new values of
    its coordinates ``(..., n*d)`` (``idx`` (n, d) coordinates; norm or pointwise mode)."""

    def __init__(self, idx: torch.Tensor, bias: Optional[torch.Tensor], by_norm: bool, fn: nn.Module, eps: float):
        super().__init__()
        self.register_buffer("idx", idx.reshape(-1).clone())
        self.n, self.d = int(idx.shape[0]), int(idx.shape[1])
        self.has_bias = bias is not None
        self.bias = nn.Parameter(bias.detach().clone() if bias is not None else torch.zeros(0))
        self.by_norm, self.fn, self.eps = by_norm, fn, eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.index_select(-1, self.idx).unflatten(-1, (self.n, self.d))
        if self.by_norm:
            r = (xf * xf).sum(-1, keepdim=True).clamp_min(self.eps * self.eps).sqrt()
            a = r + self.bias[:, None].to(x.dtype) if self.has_bias else r
            return (xf * (self.fn(a) / r)).flatten(-2)
        a = xf + self.bias[:, None].to(x.dtype) if self.has_bias else xf
        return self.fn(a).flatten(-2)


class PlainNormNonlinearity(nn.Module):
    """Plain form of :class:`cyclic.NormNonlinearity`: ``(..., dim)`` -> ``(..., dim)``; one
    :class:`_FieldPart` per non-empty field category (same order as the source), the parts
    concatenated and put back in place by the inverse permutation ``inv``."""

    def __init__(self, dim: int, parts: List[_FieldPart], inv: torch.Tensor):
        super().__init__()
        self.dim = dim
        self.parts = nn.ModuleList(parts)
        self.register_buffer("inv", inv)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., dim)`` -> ``(..., dim)``."""
        _check_last(x, self.dim, "PlainNormNonlinearity")
        vals: List[torch.Tensor] = []
        for p in self.parts:
            vals.append(p(x))
        if len(vals) == 0:
            return x.new_zeros(x.shape)
        return torch.cat(vals, dim=-1).index_select(-1, self.inv)


class PlainGatedNonlinearity(nn.Module):
    """Plain form of :class:`cyclic.GatedNonlinearity`: ``(..., dim + n_gates)`` -> ``(..., dim)``."""

    def __init__(self, in_dim: int, out_dim: int, gated, gate_of, free, gate_fn: nn.Module, scalar_fn: nn.Module):
        super().__init__()
        self.in_dim, self.out_dim = in_dim, out_dim
        self.has_gated, self.has_free = bool(gated.numel()), bool(free.numel())
        self.register_buffer("gated", gated.clone())
        self.register_buffer("gate_of", gate_of.clone())
        self.register_buffer("free", free.clone())
        perm = torch.cat([t for t, keep in ((gated, self.has_gated), (free, self.has_free)) if keep] or
                         [torch.zeros(0, dtype=torch.long)])
        self.register_buffer("inv", _inverse(perm))
        self.gate_fn, self.scalar_fn = gate_fn, scalar_fn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., in_dim)`` -> ``(..., out_dim)``."""
        _check_last(x, self.in_dim, "PlainGatedNonlinearity")
        vals: List[torch.Tensor] = []
        if self.has_gated:
            vals.append(x.index_select(-1, self.gated) * self.gate_fn(x.index_select(-1, self.gate_of)))
        if self.has_free:
            vals.append(self.scalar_fn(x.index_select(-1, self.free)))
        if len(vals) == 0:  # no fields: out_dim == 0
            return x[..., :0].clone()
        return torch.cat(vals, dim=-1).index_select(-1, self.inv)


class PlainFourierNonlinearity(nn.Module):
    """Plain form of :class:`cyclic.FourierNonlinearity`: ``(..., dim)`` -> ``(..., dim)``,
    ``y_c = A^+ fn(A x_c)`` per channel c (``A`` (N, K), ``Ap`` (K, N) float64 buffers, cast to the
    input dtype; ``perm`` / ``inv`` the channel-major gather and its inverse)."""

    def __init__(self, dim: int, channels: int, band_dim: int, A, Ap, perm, inv, fn: nn.Module):
        super().__init__()
        self.dim, self.channels, self.band_dim = dim, channels, band_dim
        self.register_buffer("A", torch.as_tensor(A, dtype=torch.float64).clone())
        self.register_buffer("Ap", torch.as_tensor(Ap, dtype=torch.float64).clone())
        self.register_buffer("perm", perm.clone())
        self.register_buffer("inv", inv.clone())
        self.fn = fn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., dim)`` -> ``(..., dim)``."""
        _check_last(x, self.dim, "PlainFourierNonlinearity")
        A, Ap = self.A.to(x.dtype), self.Ap.to(x.dtype)
        xc = x.index_select(-1, self.perm).unflatten(-1, (self.channels, self.band_dim))
        y = self.fn(xc @ A.t()) @ Ap.t()
        return y.flatten(-2).index_select(-1, self.inv)


def _idx(lay, cat: str) -> torch.Tensor:
    return lay.index[cat].reshape(-1).clone()


class PlainEquivariantLayerNorm(nn.Module):
    """Plain form of :class:`cyclic.EquivariantLayerNorm` (``(..., dim)`` -> ``(..., dim)``): index
    buffers per field category (trivial ``it`` (t,), regular ``ir`` (r*u,), sign ``isg`` and 2-D
    ``ipl`` fields), the per-category affine parameters, and the inverse permutation ``inv``."""

    def __init__(self, src):
        super().__init__()
        lay, self.dim, self.u, self.eps = src.layout, src.in_rep.dim, src.u, src.eps
        self.t, self.r = src.n_t, src.n_r
        self.n_sign, self.n_plane = lay.count("sign"), lay.count("plane")
        for name, cat in (("it", "trivial"), ("ir", "regular"), ("isg", "sign"), ("ipl", "plane")):
            self.register_buffer(name, _idx(lay, cat))
        self.affine = src.weight is not None
        w = src.weight.detach() if self.affine else torch.zeros(self.t + self.r + self.n_sign + self.n_plane)
        b = src.bias.detach() if self.affine else torch.zeros(self.t + self.r)
        t, r = self.t, self.r
        self.w_t, self.w_r, self.w_n = _param(w[:t]), _param(w[t:t + r]), _param(w[t + r:])
        self.b_t, self.b_r = _param(b[:t]), _param(b[t:])
        order = [self.it, self.ir, self.isg, self.ipl]
        self.register_buffer("inv", _inverse(torch.cat(order)) if self.dim else torch.zeros(0, dtype=torch.long))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., dim)`` -> ``(..., dim)``."""
        _check_last(x, self.dim, "PlainEquivariantLayerNorm")
        if self.dim == 0:
            return x.clone()
        dt = x.dtype
        xt = x.index_select(-1, self.it)
        xr = x.index_select(-1, self.ir).unflatten(-1, (self.r, self.u))
        ns = self.t + self.r * self.u
        if ns > 0:
            mu = (xt.sum(-1, keepdim=True) + xr.sum((-2, -1))[..., None]) / ns
            xt, xr = xt - mu, xr - mu[..., None]
        xs = x.index_select(-1, self.isg).unflatten(-1, (self.n_sign, 1))
        xp = x.index_select(-1, self.ipl).unflatten(-1, (self.n_plane, 2))
        total = (xt * xt).sum(-1) + (xr * xr).sum((-2, -1))
        if self.n_sign > 0:
            total = total + (xs * xs).sum((-2, -1))
        if self.n_plane > 0:
            total = total + (xp * xp).sum((-2, -1))
        inv = torch.rsqrt(total / self.dim + self.eps)[..., None]
        vals: List[torch.Tensor] = []
        if self.t > 0:
            yt = xt * inv
            if self.affine:
                yt = yt * self.w_t.to(dt) + self.b_t.to(dt)
            vals.append(yt)
        if self.r > 0:
            yr = xr * inv[..., None]
            if self.affine:
                yr = yr * self.w_r.to(dt)[:, None] + self.b_r.to(dt)[:, None]
            vals.append(yr.flatten(-2))
        i = 0
        for xf, n in ((xs, self.n_sign), (xp, self.n_plane)):
            if n > 0:
                yf = xf * inv[..., None]
                if self.affine:
                    yf = yf * self.w_n.to(dt)[i:i + n, None]
                vals.append(yf.flatten(-2))
                i += n
        return torch.cat(vals, dim=-1).index_select(-1, self.inv)


class PlainEquivariantBatchNorm(nn.Module):
    """Plain form of :class:`cyclic.EquivariantBatchNorm` for inference (running statistics):
    ``(..., dim)`` -> ``(..., dim)``, per coordinate ``F.batch_norm`` on trivial coordinates and
    regular fields (``(N, C, u)``), ``x_f * rsqrt(running_sq + eps) * w_f`` on sign / 2-D fields.
    Training mode raises ``RuntimeError`` (the batch statistics and their running update belong to
    the cyclic module: train it, then export)."""

    def __init__(self, src):
        super().__init__()
        lay, self.dim, self.u, self.eps = src.layout, src.in_rep.dim, src.u, src.eps
        self.t, self.r = src.n_t, src.n_r
        self.n_sign, self.n_plane = lay.count("sign"), lay.count("plane")
        for name, cat in (("it", "trivial"), ("ir", "regular"), ("isg", "sign"), ("ipl", "plane")):
            self.register_buffer(name, _idx(lay, cat))
        t, r = self.t, self.r
        self.register_buffer("mean_t", src.running_mean[:t].clone())
        self.register_buffer("var_t", src.running_var[:t].clone())
        self.register_buffer("mean_r", src.running_mean[t:].clone())
        self.register_buffer("var_r", src.running_var[t:].clone())
        self.register_buffer("sq", src.running_sq.clone() if src.running_sq is not None else torch.zeros(0))
        self.affine = src.weight is not None
        w = src.weight.detach() if self.affine else torch.ones(t + r + self.n_sign + self.n_plane)
        b = src.bias.detach() if self.affine else torch.zeros(t + r)
        self.w_t, self.w_r, self.w_n = _param(w[:t]), _param(w[t:t + r]), _param(w[t + r:])
        self.b_t, self.b_r = _param(b[:t]), _param(b[t:])
        order = [self.it, self.ir, self.isg, self.ipl]
        self.register_buffer("inv", _inverse(torch.cat(order)) if self.dim else torch.zeros(0, dtype=torch.long))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., dim)`` -> ``(..., dim)`` with the running statistics (eval mode only)."""
        if self.training:
            raise RuntimeError("PlainEquivariantBatchNorm (cyclic.export) runs with running statistics only: call "
                               ".eval() (train the cyclic EquivariantBatchNorm, then export)")
        _check_last(x, self.dim, "PlainEquivariantBatchNorm")
        dt = x.dtype
        vals: List[torch.Tensor] = []
        wt: Optional[torch.Tensor] = self.w_t.to(dt) if self.affine else None
        bt: Optional[torch.Tensor] = self.b_t.to(dt) if self.affine else None
        wr: Optional[torch.Tensor] = self.w_r.to(dt) if self.affine else None
        br: Optional[torch.Tensor] = self.b_r.to(dt) if self.affine else None
        if self.t > 0:
            xt = x.index_select(-1, self.it)
            y = F.batch_norm(xt.reshape(-1, self.t), self.mean_t, self.var_t, wt, bt, False, 0.0, self.eps)
            vals.append(y.reshape(xt.shape))
        if self.r > 0:
            xr = x.index_select(-1, self.ir)
            y = F.batch_norm(xr.reshape(-1, self.r, self.u), self.mean_r, self.var_r, wr, br, False, 0.0, self.eps)
            vals.append(y.reshape(xr.shape))
        i = 0
        for idx, n, d in ((self.isg, self.n_sign, 1), (self.ipl, self.n_plane, 2)):
            if n > 0:
                xf = x.index_select(-1, idx).unflatten(-1, (n, d))
                scale = torch.rsqrt(self.sq[i:i + n].to(dt) + self.eps)
                if self.affine:
                    scale = scale * self.w_n.to(dt)[i:i + n]
                vals.append((xf * scale[:, None]).flatten(-2))
                i += n
        if len(vals) == 0:
            return x.new_zeros(x.shape)
        return torch.cat(vals, dim=-1).index_select(-1, self.inv)


class PlainGroupPooling(nn.Module):
    """Plain form of :class:`cyclic.GroupPooling`: ``(..., dim)`` -> ``(..., fields)``, one invariant
    per field in rep order (trivial as is, regular mean/max, sign and 2-D fields their norm)."""

    def __init__(self, src):
        super().__init__()
        lay, self.dim, self.u, self.mode = src.layout, src.in_rep.dim, src.u, src.mode
        self.counts = [lay.count(c) for c in ("trivial", "regular", "sign", "plane")]
        for name, cat in (("it", "trivial"), ("ir", "regular"), ("isg", "sign"), ("ipl", "plane")):
            self.register_buffer(name, _idx(lay, cat))
        order = [lay.order[c] for c, n in zip(("trivial", "regular", "sign", "plane"), self.counts) if n]
        self.register_buffer("inv", _inverse(torch.cat(order)) if order else torch.zeros(0, dtype=torch.long))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., dim)`` -> ``(..., fields)``."""
        _check_last(x, self.dim, "PlainGroupPooling")
        vals: List[torch.Tensor] = []
        if self.counts[0] > 0:
            vals.append(x.index_select(-1, self.it))
        if self.counts[1] > 0:
            f = x.index_select(-1, self.ir).unflatten(-1, (self.counts[1], self.u))
            vals.append(f.mean(-1) if self.mode == "mean" else f.amax(-1))
        if self.counts[2] > 0:
            xs = x.index_select(-1, self.isg).unflatten(-1, (self.counts[2], 1))
            vals.append(torch.linalg.vector_norm(xs, dim=-1))
        if self.counts[3] > 0:
            xp = x.index_select(-1, self.ipl).unflatten(-1, (self.counts[3], 2))
            vals.append(torch.linalg.vector_norm(xp, dim=-1))
        if len(vals) == 0:
            return x[..., :0].clone()
        return torch.cat(vals, dim=-1).index_select(-1, self.inv)


class PlainRestricted(nn.Module):
    """Plain form of :class:`cyclic.RestrictedModule`: ``y = module(x @ Qi) @ Qo^T`` with the signed
    permutations ``Qi`` (in_dim, in_dim), ``Qo`` (out_dim, out_dim) as buffers."""

    def __init__(self, module: nn.Module, Qi: torch.Tensor, Qo: torch.Tensor):
        super().__init__()
        self.module = module
        self.register_buffer("Qi", Qi.clone())
        self.register_buffer("Qo", Qo.clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., in_dim)`` -> ``(..., out_dim)``: ``module(x @ Qi) @ Qo^T``."""
        _check_last(x, self.Qi.shape[0], "PlainRestricted")
        Qi = self.Qi.to(device=x.device, dtype=x.dtype)
        Qo = self.Qo.to(device=x.device, dtype=x.dtype)
        return self.module(x @ Qi) @ Qo.t()


class PlainTensorProduct(nn.Module):
    """Plain form of :class:`cyclic.TensorProduct`: ``forward(x (..., x_dim), y (..., y_dim))`` ->
    ``(..., out_dim)``, ``out[o] = sum_t coef[o, t] x[I[o, t]] y[J[o, t]]`` (``coef`` float64,
    cast to the promoted input dtype)."""

    def __init__(self, x_dim: int, y_dim: int, I, J, coef):
        super().__init__()
        self.x_dim, self.y_dim = x_dim, y_dim
        self.n, self.T = int(I.shape[0]), int(I.shape[1])
        self.register_buffer("I", I.reshape(-1).clone())  # (n*T,): I[o, t] at o*T + t
        self.register_buffer("J", J.reshape(-1).clone())
        self.register_buffer("coef", coef.to(torch.float64).clone())

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``x`` ``(..., x_dim)``, ``y`` ``(..., y_dim)`` -> ``(..., out_dim)``."""
        _check_last(x, self.x_dim, "PlainTensorProduct x")
        _check_last(y, self.y_dim, "PlainTensorProduct y")
        c = self.coef.to(device=x.device, dtype=torch.promote_types(x.dtype, y.dtype))
        xi = x.index_select(-1, self.I).unflatten(-1, (self.n, self.T))
        yj = y.index_select(-1, self.J).unflatten(-1, (self.n, self.T))
        return (xi * yj * c).sum(-1)


class PlainBilinear(nn.Module):
    """Plain form of :class:`cyclic.EquivariantBilinear`: ``linear(tp(x, y))``."""

    def __init__(self, tp: PlainTensorProduct, linear: nn.Linear):
        super().__init__()
        self.tp, self.linear = tp, linear

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``linear(tp(x, y))``."""
        return self.linear(self.tp(x, y))


class PlainConv2d(nn.Module):
    """Plain form of :class:`cyclic.LiftingConv2d` / :class:`cyclic.GroupConv2d`: ``(..., C_in, H, W)``
    -> ``(..., C_out, H', W')`` through ``conv``, an ``nn.Conv2d`` holding the stacked kernel
    ``(C_out, C_in, ks, ks)`` and the bias repeated over the group axis (any leading dims are
    flattened to one batch axis, as the source does)."""

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        self.conv = conv
        self.in_channels = conv.in_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., C_in, H, W)`` -> ``(..., C_out, H', W')``."""
        if x.dim() < 3 or x.shape[-3] != self.in_channels:
            raise ValueError("PlainConv2d expected a feature map (..., {}, H, W), got {}".format(self.in_channels,
                                                                                               x.shape))
        lead = x.shape[:-3]
        y = self.conv(x.reshape(-1, x.shape[-3], x.shape[-2], x.shape[-1]))
        return y.reshape(lead + y.shape[-3:])


class PlainGroupPooling2d(nn.Module):
    """Plain form of :class:`cyclic.GroupPooling2d`: ``(..., F*u, H, W)`` -> ``(..., F, H, W)``."""

    def __init__(self, fields: int, u: int, mode: str):
        super().__init__()
        self.fields, self.u, self.mode = fields, u, mode

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., fields*u, H, W)`` -> ``(..., fields, H, W)``."""
        if x.dim() < 3 or x.shape[-3] != self.fields * self.u:
            raise ValueError("PlainGroupPooling2d expected (..., {}, H, W), got {}".format(self.fields * self.u,
                                                                                         x.shape))
        f = x.unflatten(-3, (self.fields, self.u))
        return f.amax(-3) if self.mode == "max" else f.mean(-3)


#: the plain module classes :func:`export` produces; :func:`is_cyclic_module` is False for them
PLAIN_CLASSES = (PythonFunction, PlainAdaLayerNorm, PlainMultiheadAttention, PlainInvariantQKAttention, PlainGroupPool,
                 _FieldPart, PlainNormNonlinearity, PlainGatedNonlinearity, PlainFourierNonlinearity,
                 PlainEquivariantLayerNorm, PlainEquivariantBatchNorm, PlainGroupPooling, PlainRestricted,
                 PlainTensorProduct, PlainBilinear, PlainConv2d, PlainGroupPooling2d)


def is_cyclic_module(m) -> bool:
    """Whether ``m`` is a module of a class from the ``cyclic`` package other than the plain
    classes of this file (i.e. a module :func:`export` must still convert)."""
    mod = type(m).__module__ or ""
    return isinstance(m, nn.Module) and (mod == "cyclic" or mod.startswith("cyclic.")) and \
        not isinstance(m, PLAIN_CLASSES)


# --------------------------------------------------------------------------------------- conversion
def _plain(m, memo):
    """The plain replacement of the cyclic module ``m`` (None when ``m`` is not a cyclic module)."""
    from . import conv, linear, nn as cnn, nonlin, norm, sequential, subgroup, tensor
    if isinstance(m, linear.EquivariantLinear):
        return _linear(m)
    if isinstance(m, cnn.RegularLayerNorm):
        w, b = m.weight, m.bias
        ln = nn.LayerNorm(m.fields * m.u, eps=m.eps, elementwise_affine=w is not None,
                          device=None if w is None else w.device, dtype=None if w is None else w.dtype)
        if w is not None:
            ln.weight.copy_(w.repeat_interleave(m.u))
            ln.bias.copy_(b.repeat_interleave(m.u))
            _copy_grad_flag(m, ln)
        return ln
    if isinstance(m, cnn.RegularAdaLayerNorm):
        return PlainAdaLayerNorm(m.fields, m.u, m.cond_dim, m.norm.eps, _convert(m.proj, memo))
    if isinstance(m, cnn.PointwiseNonlinearity):
        return plain_activation(m.fn)
    if isinstance(m, cnn.RegularMLP):
        return nn.Sequential(_linear(m.fc1), plain_activation(m.act.fn), _linear(m.fc2))
    if isinstance(m, cnn.RegularMultiheadAttention):
        q, k, v, out = (_linear(x) for x in (m.q, m.k, m.v, m.out))
        qkv = None
        if m.kv_fields == m.fields and all(x.bias is not None for x in (m.q, m.k, m.v)):
            qkv = nn.Linear(q.in_features, 3 * q.out_features, device=q.weight.device, dtype=q.weight.dtype)
            qkv.weight.copy_(torch.cat([q.weight, k.weight, v.weight]))
            qkv.bias.copy_(torch.cat([q.bias, k.bias, v.bias]))
            _copy_grad_flag(m, qkv)
        return PlainMultiheadAttention(m.heads, m.dropout, q, k, v, out, qkv)
    if isinstance(m, cnn.InvariantQKAttention):
        return PlainInvariantQKAttention(m.heads, m.dropout, _linear(m.q), _convert(m.k, memo), _linear(m.v),
                                         _linear(m.out))
    if isinstance(m, cnn.GroupPool):
        return PlainGroupPool(m.u, m.mode)
    if isinstance(m, nonlin.NormNonlinearity):
        lay, parts, perm = m.layout, [], []
        fn = plain_activation(m.fn)
        for cats, bias, by_norm in ((m.norm_cats, m.norm_bias, True), (m.point_cats, m.pointwise_bias, False)):
            i = 0
            for c in cats:
                n = lay.count(c)
                if n == 0:
                    continue
                b = None if bias is None else bias[i:i + n]
                parts.append(_FieldPart(lay.index[c], b, by_norm, fn, m.eps))
                perm.append(lay.index[c].reshape(-1))
                i += n
        inv = _inverse(torch.cat(perm)) if perm else torch.zeros(0, dtype=torch.long)
        return PlainNormNonlinearity(m.in_rep.dim, parts, inv)
    if isinstance(m, nonlin.GatedNonlinearity):
        return PlainGatedNonlinearity(m.in_rep.dim, m.out_rep.dim, m._gated, m._gate_of, m._free,
                                      plain_activation(m.gate_fn), plain_activation(m.scalar_fn))
    if isinstance(m, nonlin.FourierNonlinearity):
        return PlainFourierNonlinearity(m.in_rep.dim, m.channels, m.band_dim, m._A, m._Ap, m._perm, m._inv,
                                        plain_activation(m.fn))
    if isinstance(m, norm.EquivariantLayerNorm):
        return PlainEquivariantLayerNorm(m)
    if isinstance(m, norm.EquivariantBatchNorm):
        return PlainEquivariantBatchNorm(m)
    if isinstance(m, subgroup.GroupPooling):
        return PlainGroupPooling(m)
    if isinstance(m, subgroup.RestrictedModule):
        return PlainRestricted(_convert(m.module, memo), m._Qi, m._Qo)
    if isinstance(m, tensor.TensorProduct):
        return PlainTensorProduct(m.x_rep.dim, m.y_rep.dim, m._i, m._j, m._coef64)
    if isinstance(m, tensor.EquivariantBilinear):
        return PlainBilinear(_plain(m.tp, memo), _linear(m.linear))
    if isinstance(m, (conv.LiftingConv2d, conv.GroupConv2d)):
        K = m.kernel()
        c = nn.Conv2d(K.shape[1], K.shape[0], m.kernel_size, padding=m.padding, bias=m.bias is not None,
                      device=K.device, dtype=K.dtype)
        c.weight.copy_(K)
        if m.bias is not None:
            c.bias.copy_(m.bias.repeat_interleave(m.u))
        _copy_grad_flag(m, c)
        return PlainConv2d(c)
    if isinstance(m, conv.GroupPooling2d):
        return PlainGroupPooling2d(m.fields, m.u, m.mode)
    if isinstance(m, sequential.Sequential):  # the typed chain: a plain nn.Sequential, same keys
        return nn.Sequential(OrderedDict((k, _convert(c, memo)) for k, c in m._modules.items()))
    if is_cyclic_module(m):
        raise ValueError(f"cyclic.export has no plain form for {type(m).__module__}.{type(m).__name__}; "
                         f"handled: {', '.join(HANDLED)}")
    return None


HANDLED = ("EquivariantLinear", "RegularLinear", "RegularLayerNorm", "RegularAdaLayerNorm", "PointwiseNonlinearity",
           "RegularMLP", "RegularMultiheadAttention", "InvariantQKAttention", "GroupPool", "NormNonlinearity",
           "GatedNonlinearity", "FourierNonlinearity", "EquivariantLayerNorm", "EquivariantBatchNorm", "GroupPooling",
           "RestrictedModule", "TensorProduct", "EquivariantBilinear", "LiftingConv2d", "GroupConv2d",
           "GroupPooling2d", "Sequential")


def _convert(m: nn.Module, memo: dict) -> nn.Module:
    key = id(m)
    if key in memo:  # a module shared by several parents stays shared
        return memo[key]
    new = _plain(m, memo)
    if new is None:
        for name, child in list(m._modules.items()):
            if child is not None:
                m._modules[name] = _convert(child, memo)
        new = m
    else:
        new.train(m.training)
    memo[key] = new
    return new


@torch.no_grad()
def export(module: nn.Module) -> nn.Module:
    """A deep copy of ``module`` with every cyclic module replaced by its plain torch form (table in
    the module docstring); the input is not modified.  Same inputs and outputs, the same function to
    float round-off (bit for bit on the dense CPU path).  Submodules that are not cyclic are kept
    (copied); a module shared by several parents stays shared.  Train/eval mode and ``requires_grad``
    of the weights are carried over.

    Raises ``ValueError`` for a non-module, or a cyclic module with no plain form (naming it)."""
    if not isinstance(module, nn.Module):
        raise ValueError(f"cyclic.export expects a torch.nn.Module, got {type(module).__name__}")
    out = _convert(copy.deepcopy(module), {})
    left = sorted({type(m).__name__ for m in out.modules() if is_cyclic_module(m)})
    if left:  # pragma: no cover - every cyclic class is handled above
        raise ValueError(f"cyclic.export left cyclic modules {left} unconverted")
    return out
