"""Equivariant building blocks for transformers in regular feature space.

All modules act on plain tensors with features last.  A token carrying C regular
fields of C_u has C*u features laid out ``(..., C, u)`` flattened (group index
fastest); rho_reg(g) acts on it by rolling every field by g (see ``Rep.act``).

* :class:`RegularLayerNorm` -- statistics over the whole ``(C, u)`` block, affine
  parameters per field (shared across the group axis).
* :class:`RegularAdaLayerNorm` -- the same, with scale/shift per field predicted from an
  invariant conditioning vector (paper App. B: timestep conditioning; broadcast over u).
* :class:`PointwiseNonlinearity` -- any elementwise function commutes with the
  permutation matrices rho_reg(g), so ReLU/GELU/SiLU are equivariant on regular fields.
* :class:`RegularMLP` -- Linear -> nonlinearity -> Linear, all block-circulant.
* :class:`RegularMultiheadAttention` -- Q/K/V regular -> regular; scores are the
  geometric inner product <q, k> = sum_g q[g] . k[g] (invariant because rho_reg(g) is
  orthogonal), so attention output transforms like V (paper Sec. 3.3, "Equivariant
  Attention").  Heads are split on field boundaries.
* :class:`InvariantQKAttention` -- cross-attention to *invariant* context tokens: Q and K
  in the trivial representation, V regular (paper Sec. 3.3, the base VLA + EquiActor case).
* :class:`GroupPool` -- mean or max over the group axis: regular fields -> invariants.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .group import check_order
from .linear import EquivariantLinear, RegularLinear, _fourier_apply, _fourier_weights, _memoised, circulant_expand
from .reps import Rep

__all__ = [
    "to_fields", "from_fields", "RegularLayerNorm", "RegularAdaLayerNorm", "PointwiseNonlinearity",
    "RegularMLP", "RegularMultiheadAttention", "InvariantQKAttention", "GroupPool",
]


def _check_fields(x: torch.Tensor, fields: int, u: int, who: str) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim == 0 or x.shape[-1] != fields * u:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{who} expected features of size {fields} fields x u={u} = {fields * u} on the last axis, got {shape}")


def to_fields(x: torch.Tensor, u: int) -> torch.Tensor:
    """View ``(..., C*u)`` regular features as ``(..., C, u)`` (field-major, group last).

    >>> to_fields(torch.arange(6.), 3)
    tensor([[0., 1., 2.],
            [3., 4., 5.]])
    """
    u = check_order(u)
    if x.shape[-1] % u:
        raise ValueError(f"last axis {x.shape[-1]} is not a whole number of regular fields of C_{u} (size {u} each)")
    return x.unflatten(-1, (x.shape[-1] // u, u))


def from_fields(x: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_fields`: ``(..., C, u)`` -> ``(..., C*u)``."""
    return x.flatten(-2)


class RegularLayerNorm(nn.Module):
    """LayerNorm for ``fields`` regular fields of C_u.

    Input/output ``(..., fields*u)``.  Mean and variance are taken over all
    ``fields*u`` entries of a token (a permutation of entries within fields leaves
    them unchanged, so normalisation commutes with rho_reg(g)); the affine weight and
    bias are per field, shared over the group axis (a per-entry affine would break
    equivariance).
    """

    def __init__(self, fields: int, u: int, eps: float = 1e-5, affine: bool = True):
        super().__init__()
        self.fields, self.u, self.eps = fields, check_order(u), eps
        self._shape = (fields * self.u,)
        if affine:
            self.weight = nn.Parameter(torch.ones(fields))
            self.bias = nn.Parameter(torch.zeros(fields))
        else:
            self.register_parameter("weight", None)
            self.register_parameter("bias", None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (isinstance(x, torch.Tensor) and x.shape[-1:] == self._shape):
            _check_fields(x, self.fields, self.u, "RegularLayerNorm")
        params = self._parameters  # {"weight", "bias"}: read directly, this runs on every call
        w, b = params["weight"], params["bias"]
        if w is None:
            return F.layer_norm(x, self._shape, eps=self.eps)
        # per-field affine = per-entry affine with each field's value repeated u times,
        # so the fused kernel does normalisation and affine in one pass
        if torch.is_grad_enabled() and (w.requires_grad or b.requires_grad):
            # training: normalise over (fields, u) with the affine parameters expanded as
            # views (no copy; their gradient is the sum over the group axis)
            C, u = self.fields, self.u
            y = F.layer_norm(x.unflatten(-1, (C, u)), (C, u), w[:, None].expand(C, u), b[:, None].expand(C, u), self.eps)
            return y.flatten(-2)
        w, b = _memoised(self, "affine", params.values(), self._affine)
        return F.layer_norm(x, self._shape, w, b, self.eps)

    def _affine(self):
        return self.weight.repeat_interleave(self.u), self.bias.repeat_interleave(self.u)


class RegularAdaLayerNorm(nn.Module):
    """Adaptive LayerNorm on regular fields (DiT's adaLN, equivariant form).

    ``forward(x, cond)``: ``x`` ``(B, L, fields*u)``, ``cond`` ``(B, cond_dim)`` invariant
    (e.g. the flow-time embedding).  ``y = LN(x) * (1 + scale) + shift`` with
    ``scale, shift`` of shape ``(B, fields)`` predicted from ``cond`` by a plain linear
    layer and broadcast over the group axis -- an invariant per-field affine, hence
    equivariant.  Zero-initialised so it starts as a plain LayerNorm.
    """

    def __init__(self, fields: int, u: int, cond_dim: int, eps: float = 1e-5):
        super().__init__()
        self.fields, self.u = fields, check_order(u)
        self.norm = RegularLayerNorm(fields, u, eps=eps, affine=False)
        self.proj = nn.Linear(cond_dim, 2 * fields)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.proj(F.silu(cond)).chunk(2, dim=-1)  # (B, fields) each
        y = to_fields(self.norm(x), self.u)  # (B, L, fields, u)
        # y * (1 + scale) + shift in one fused op
        return from_fields(torch.addcmul(shift[:, None, :, None], y, 1 + scale[:, None, :, None]))


class PointwiseNonlinearity(nn.Module):
    """Apply an elementwise function (default GELU) to regular features; equivariant
    because rho_reg(g) only permutes coordinates.  Shape-preserving ``(..., C*u)``."""

    def __init__(self, fn=F.gelu):
        super().__init__()
        self.fn = fn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fn(x)


class RegularMLP(nn.Module):
    """Two-layer block-circulant MLP on regular fields: ``(..., in_fields*u)`` ->
    ``(..., out_fields*u)`` through ``hidden_fields`` and a pointwise nonlinearity."""

    def __init__(self, in_fields: int, hidden_fields: int, out_fields: int, u: int, fn=F.gelu, path: str = "auto"):
        super().__init__()
        self.fc1 = RegularLinear(in_fields, hidden_fields, u, path=path)
        self.act = PointwiseNonlinearity(fn)
        self.fc2 = RegularLinear(hidden_fields, out_fields, u, path=path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    # (B, L, heads * dh) -> (B, heads, L, dh); with field-major layout a contiguous
    # chunk of the feature axis is a whole number of fields.
    return x.unflatten(-1, (heads, x.shape[-1] // heads)).transpose(1, 2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    return x.transpose(1, 2).flatten(-2)


class RegularMultiheadAttention(nn.Module):
    """Multi-head attention between regular-field tokens (self or cross).

    ``forward(x, context=None, attn_mask=None)``: queries ``x`` ``(B, L, fields*u)``,
    keys/values ``context`` ``(B, S, kv_fields*u)`` (defaults to ``x``).  Q, K, V and the
    output projection are block-circulant; each head owns ``fields/heads`` whole
    fields, so its score q.k = sum_g q[g].k[g] is the geometric inner product and is
    invariant; the output then transforms like V: equivariant.  ``attn_mask`` is
    passed to ``scaled_dot_product_attention`` (bool, True = attend, shape
    broadcastable to ``(B, heads, L, S)``).

    In self-attention (no ``context``, or ``context is x``) Q, K and V are computed by
    one fused block-circulant layer whose weight is the concatenation of the three
    (``cat([q.weight, k.weight, v.weight])`` along the output fields; same function,
    same parameters and ``state_dict``), executed on the path of ``self.q`` (``path``:
    see :class:`cyclic.EquivariantLinear`).
    """

    def __init__(self, fields: int, heads: int, u: int, kv_fields: int | None = None, dropout: float = 0.0,
                 path: str = "auto"):
        super().__init__()
        kv_fields = fields if kv_fields is None else kv_fields
        if fields % heads:
            raise ValueError(f"heads must split on field boundaries: {fields} fields is not divisible by {heads} heads")
        self.fields, self.kv_fields, self.heads, self.u, self.dropout = fields, kv_fields, heads, check_order(u), dropout
        self.q = RegularLinear(fields, fields, u, path=path)
        self.k = RegularLinear(kv_fields, fields, u, path=path)
        self.v = RegularLinear(kv_fields, fields, u, path=path)
        self.out = RegularLinear(fields, fields, u, path=path)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, attn_mask=None) -> torch.Tensor:
        self_attn = context is None or context is x
        context = x if context is None else context
        _check_fields(x, self.fields, self.u, "RegularMultiheadAttention query")
        _check_fields(context, self.kv_fields, self.u, "RegularMultiheadAttention context")
        if self_attn and self.kv_fields == self.fields and all(m.bias is not None for m in (self.q, self.k, self.v)):
            q, k, v = self._qkv(x).chunk(3, dim=-1)
        else:
            q, k, v = self.q(x), self.k(context), self.v(context)
        q, k, v = (_split_heads(t, self.heads) for t in (q, k, v))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(_merge_heads(y))

    def _qkv(self, x: torch.Tensor) -> torch.Tensor:
        """Fused Q/K/V projection of ``x`` ``(..., fields*u)`` -> ``(..., 3*fields*u)``."""
        lins = (self.q, self.k, self.v)
        params = [p for m in lins for p in (m.weight, m.bias)]
        cat = lambda: (torch.cat([m.weight for m in lins]), torch.cat([m.bias for m in lins]))  # noqa: E731
        if self.q.path != "dense" and self.q._use_fourier(x):
            return _fourier_apply(x, *_memoised(self, "fourier", params, lambda: _fourier_weights(*cat())), self.u)

        def dense():
            w, b = cat()
            return circulant_expand(w), b.repeat_interleave(self.u)
        return F.linear(x, *_memoised(self, "dense", params, dense))


class InvariantQKAttention(nn.Module):
    """Cross-attention from regular-field queries to invariant context tokens.

    ``forward(x, context, attn_mask=None)``: ``x`` ``(B, L, fields*u)`` regular,
    ``context`` ``(B, S, ctx_dim)`` invariant.  Q = pool(x) projected to ``qk_dim``
    trivial channels (regular -> trivial), K = plain linear of the context (trivial ->
    trivial), V = context broadcast to regular fields (trivial -> regular); scores and V
    are invariant, so the output is invariant and adding it to an equivariant residual
    stream keeps it equivariant (paper Sec. 3.3, Q/K "projected to the trivial
    representation ... while V remains in regular representation").
    """

    def __init__(self, fields: int, heads: int, u: int, ctx_dim: int, qk_dim: int | None = None, dropout: float = 0.0):
        super().__init__()
        qk_dim = fields if qk_dim is None else qk_dim
        if qk_dim % heads or fields % heads:
            raise ValueError(f"qk_dim={qk_dim} and fields={fields} must both be divisible by heads={heads}")
        self.fields, self.heads, self.u, self.ctx_dim, self.dropout = fields, heads, check_order(u), ctx_dim, dropout
        self.q = EquivariantLinear(Rep.regular(u, fields), Rep.trivial(u, qk_dim))
        self.k = nn.Linear(ctx_dim, qk_dim)
        self.v = EquivariantLinear(Rep.trivial(u, ctx_dim), Rep.regular(u, fields))
        self.out = RegularLinear(fields, fields, u)

    def forward(self, x: torch.Tensor, context: torch.Tensor, attn_mask=None) -> torch.Tensor:
        _check_fields(x, self.fields, self.u, "InvariantQKAttention query")
        if context.shape[-1] != self.ctx_dim:
            raise ValueError(f"InvariantQKAttention expected invariant context with last axis {self.ctx_dim}, got {tuple(context.shape)}")
        q, k, v = (_split_heads(t, self.heads) for t in (self.q(x), self.k(context), self.v(context)))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(_merge_heads(y))


class GroupPool(nn.Module):
    """Pool regular fields over the group axis: ``(..., C*u)`` -> ``(..., C)`` invariants.

    ``mode="mean"`` or ``"max"``; both are invariant because rho_reg(g) permutes the
    u entries of each field.
    """

    def __init__(self, u: int, mode: str = "mean"):
        super().__init__()
        if mode not in ("mean", "max"):
            raise ValueError(f"GroupPool mode must be 'mean' or 'max', got {mode!r}")
        self.u, self.mode = check_order(u), mode

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = to_fields(x, self.u)
        return f.mean(-1) if self.mode == "mean" else f.amax(-1)
