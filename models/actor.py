"""EquiActor (paper Sec. 3.3, App. B): an SO(2)-equivariant flow-matching Diffusion Transformer.

Token stream ``[state token; H action tokens]``, each ``fields`` regular fields of C_u
(width ``fields*u``, layout ``(fields, u)`` flattened).  Per layer: adaLN -> equivariant
cross-attention to the context, adaLN -> equivariant self-attention, adaLN -> regular MLP
(all residual).  Scores are geometric inner products (invariant); adaLN scale/shift come from
the invariant flow-time embedding, broadcast over the group axis; learned position embeddings
live in the trivial representation and are projected trivial -> regular.  The state encoder,
action encoder and decoder are :class:`cyclic.EquivariantLinear` maps between the sim's
representations (rho_0, rho_1 and, if a spec asks for it, rho_2 blocks; Eq. action_repr) and
regular fields.  Hence Eq. (velocity_equivariance):
``v(rho_a(g) a, k, A(g) z, rho_s(g) s) = rho_a(g) v(a, k, z, s)``.

Context modes: ``"invariant"`` (base VLA + EquiActor: invariant tokens ``(B, S, ctx_dim)``;
:class:`cyclic.InvariantQKAttention`, Q/K trivial, V regular) and ``"equivariant"`` (EquiVLA:
regular tokens ``(B, S, ctx_fields*u)`` plus optional invariant tokens ``(B, S', inv_ctx_dim)``
lifted trivial -> regular and concatenated; :class:`cyclic.RegularMultiheadAttention`).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from cyclic import (EquivariantLinear, InvariantQKAttention, Rep, RegularAdaLayerNorm, RegularLayerNorm,
                    RegularLinear, RegularMLP, RegularMultiheadAttention)

__all__ = ["EquiActor", "timestep_embedding", "TimeEmbedding", "STATE_REP", "ACTION_REPS"]

STATE_REP = "1xR1 + 1x0 + 1xR1 + 1x0"
ACTION_REPS = {"relative": "1xR1 + 3x0", "absolute": "1xR1 + 1x0 + 1xR1 + 1x0"}


def timestep_embedding(k: torch.Tensor, dim: int, scale: float = 1000.0) -> torch.Tensor:
    """Sinusoidal embedding of flow time ``k`` (B,) in [0, 1] -> ``(B, dim)`` (k scaled by 1000)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=k.device) / half)
    a = (k.float() * scale)[:, None] * freqs[None]
    return torch.cat([torch.cos(a), torch.sin(a)], -1).to(k.dtype if k.is_floating_point() else torch.float32)


class TimeEmbedding(nn.Module):
    """Sinusoid -> MLP: flow time (B,) -> invariant conditioning (B, dim)."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, k):
        return self.mlp(timestep_embedding(k, self.dim))


def _dense(lin):
    """``(W, b)`` of an :class:`cyclic.EquivariantLinear` (its built dense matrix and bias) or of the
    plain ``nn.Linear`` that :func:`cyclic.export` makes of it (the same values)."""
    if isinstance(lin, nn.Linear):
        return lin.weight, lin.bias
    return lin.dense_weight(), lin.dense_bias()


def _ctx_mask(mask, heads):
    return None if mask is None else mask.bool()[:, None, None, :]


def _split_heads(t, heads):
    # (B, L, heads * dh) -> (B, heads, L, dh), as cyclic.nn's attention modules split heads
    return t.unflatten(-1, (heads, t.shape[-1] // heads)).transpose(1, 2)


def _merge_heads(t):
    return t.transpose(1, 2).flatten(-2)


def clear_context_memos(module: nn.Module) -> None:
    """Drop every :func:`memo_context_kv` memo under ``module``: a policy calls this at the start
    and end of each action chunk, so a memo never outlives the chunk it was made for (and never
    sees a parameter changed between chunks, however it was changed)."""
    for m in module.modules():
        if m.__dict__.get("_kv_memo") is not None:
            m._kv_memo = None


def memo_context_kv(owner, ctx, modules, project):
    """``project(ctx)`` -- the cross-attention keys/values of the (constant) context -- memoised
    on ``owner`` across the Euler steps of one action chunk.

    Only without autograd (inference; training always recomputes) and not while compiling or
    for inference-mode tensors (no version counter).  The memo holds a reference to ``ctx``
    itself and is reused only for the *same* tensor object with an unchanged version counter,
    the same parameters of ``modules`` (data pointer and version: an optimizer step or
    ``load_state_dict`` invalidates it) and the same autocast state, so it always returns what
    ``project(ctx)`` would.  A plain attribute, not a buffer: the state_dict is unchanged."""
    if torch.compiler.is_compiling():
        return project(ctx)
    if torch.is_grad_enabled() or ctx.is_inference():
        if owner.__dict__.get("_kv_memo") is not None:
            owner._kv_memo = None
        return project(ctx)
    dev = ctx.device.type
    key = (ctx._version, torch.is_autocast_enabled(dev), torch.get_autocast_dtype(dev),
           tuple((p.data_ptr(), p._version, p.dtype, p.device) for m in modules for p in m.parameters()))
    memo = owner.__dict__.get("_kv_memo")
    if memo is None or memo[0] is not ctx or memo[1] != key:
        memo = (ctx, key, project(ctx))
        owner._kv_memo = memo
    return memo[2]


class EquiActorLayer(nn.Module):
    """adaLN -> cross-attention to the context, adaLN -> self-attention, adaLN -> MLP (residual).

    The cross-attention is computed here from the submodules of ``self.cross`` (the same
    function as ``self.cross(h, ctx, attn_mask)``) for three performance reasons:

    * the context keys/values are the same at every Euler step of a chunk, so at inference
      they are computed once per chunk (:func:`memo_context_kv`);
    * invariant context (:class:`cyclic.InvariantQKAttention`): V = trivial -> regular is
      constant over the group axis of every field (the only equivariant maps from a trivial
      rep into a regular field), so attention is taken over the ``fields`` distinct V channels
      and the result broadcast over the group axis -- u times less V work, and Q/K/V head widths
      equal, which keeps ``scaled_dot_product_attention`` on its fused kernel instead of the
      (copy-heavy) math fallback it takes for mismatched head widths;
    * equivariant context with lifted invariant tokens, passed as ``ctx = (regular tokens,
      invariant fields)`` by :meth:`EquiActor.velocity`: a lifted token is constant over the
      group axis of every field, and a block-circulant map sends constant fields to constant
      fields (through the row sums of its circulant blocks), so its keys/values are computed
      from the ``ctx_fields`` distinct values and broadcast -- u^2 times less work for those
      tokens.
    """

    def __init__(self, fields, heads, u, cond_dim, context, ctx_fields, ctx_dim):
        super().__init__()
        self.context = context
        self.n1 = RegularAdaLayerNorm(fields, u, cond_dim)
        if context == "equivariant":
            self.cross = RegularMultiheadAttention(fields, heads, u, kv_fields=ctx_fields)
        else:
            self.cross = InvariantQKAttention(fields, heads, u, ctx_dim)
        self.n2 = RegularAdaLayerNorm(fields, u, cond_dim)
        self.self_attn = RegularMultiheadAttention(fields, heads, u)
        self.n3 = RegularAdaLayerNorm(fields, u, cond_dim)
        self.mlp = RegularMLP(fields, 2 * fields, fields, u)
        self.heads, self.u = heads, u
        self.ctx_width = ctx_fields * u if context == "equivariant" else ctx_dim

    def _context_kv(self, ctx):
        a, h, u = self.cross, self.heads, self.u
        if self.context == "invariant":
            W, b = _dense(a.v)  # (fields*u, ctx_dim); the u rows of a field are equal
            v = F.linear(ctx, W[::u], None if b is None else b[::u])  # (B, S, fields)
            return _split_heads(a.k(ctx), h), _split_heads(v, h)
        if not isinstance(ctx, tuple):
            return _split_heads(a.k(ctx), h), _split_heads(a.v(ctx), h)
        reg, inv = ctx  # (B, S1, ctx_fields*u) regular, (B, S2, ctx_fields): the constant fields inv (x) 1_u
        kv = []
        for lin in (a.k, a.v):
            W, b = _dense(lin)
            Ws = W[::u].unflatten(1, (-1, u)).sum(-1)  # (fields, ctx_fields): row sums of the circulant blocks
            const = F.linear(inv, Ws, None if b is None else b[::u]).repeat_interleave(u, dim=-1)
            kv.append(_split_heads(torch.cat([F.linear(reg, W, b), const], 1), h))
        return tuple(kv)

    def forward(self, x, c, ctx, ctx_mask):
        a = self.cross
        if isinstance(ctx, tuple):  # (regular, invariant fields) from EquiActor.velocity
            if ctx[0].shape[-1] != self.ctx_width or ctx[1].shape[-1] != self.ctx_width // self.u:
                raise ValueError(f"EquiActor layer expected context parts of widths {self.ctx_width} and "
                                 f"{self.ctx_width // self.u}, got {tuple(ctx[0].shape)} and {tuple(ctx[1].shape)}")
            k, v = self._context_kv(ctx)
        else:
            if ctx.shape[-1] != self.ctx_width:
                raise ValueError(f"EquiActor layer expected {self.context} context of width {self.ctx_width}, "
                                 f"got {tuple(ctx.shape)}")
            k, v = memo_context_kv(self, ctx, (a.k, a.v), self._context_kv)
        q = _split_heads(a.q(self.n1(x, c)), self.heads)
        y = _merge_heads(F.scaled_dot_product_attention(q, k, v, attn_mask=_ctx_mask(ctx_mask, self.heads),
                                                        dropout_p=a.dropout if a.training else 0.0))
        if self.context == "invariant":
            y = y.repeat_interleave(self.u, dim=-1)  # invariant fields -> constant regular fields
        x = x + a.out(y)
        x = x + self.self_attn(self.n2(x, c))
        return x + self.mlp(self.n3(x, c))


class EquiActor(nn.Module):
    """Equivariant flow-matching DiT action head.

    Args:
        u: group order.  fields: regular fields per token (width ``fields*u``).  depth, heads.
        horizon: action chunk length H.
        state_rep, action_rep: spec strings of the (normalised) state and action vectors
            (defaults: the sim's ``STATE_REP`` and relative-control ``ACTION_REPS``).
        context: ``"invariant"`` or ``"equivariant"`` (see module docstring).
        ctx_dim: width of invariant context tokens (``"invariant"``) or of the optional invariant
            tokens lifted to regular (``"equivariant"``; 0 = none).
        ctx_fields: regular fields of equivariant context tokens (``"equivariant"``).
        cond_dim: flow-time embedding width.

    ``velocity(noisy (B, H, A), k (B,), context, state (B, S), context_mask=None, inv_context=None,
    inv_mask=None) -> (B, H, A)``; context ``(B, S_c, ctx_dim)`` (invariant mode) or
    ``(B, S_c, ctx_fields*u)`` (equivariant mode); masks ``(B, S_c)`` bool, True = attend.
    """

    def __init__(self, *, u: int, fields: int, depth: int, heads: int, horizon: int, cond_dim: int,
                 state_rep: str = STATE_REP, action_rep: str = ACTION_REPS["relative"], context: str = "invariant",
                 ctx_dim: int = 64, ctx_fields: int | None = None, extra_rep: str | None = None):
        super().__init__()
        if context not in ("invariant", "equivariant"):
            raise ValueError(f"context must be 'invariant' or 'equivariant', got {context!r}")
        self.u, self.fields, self.depth, self.heads, self.horizon = u, fields, depth, heads, horizon
        self.context, self.ctx_dim = context, ctx_dim
        self.ctx_fields = fields if ctx_fields is None else ctx_fields
        self.state_rep, self.action_rep = Rep(str(state_rep), u), Rep(str(action_rep), u)
        reg = Rep.regular(u, fields)
        self.time = TimeEmbedding(cond_dim)
        self.state_enc = nn.Sequential(EquivariantLinear(self.state_rep, reg), nn.GELU(), RegularLinear(fields, fields, u))
        self.action_in = EquivariantLinear(self.action_rep, reg)
        # optional extra observation features (e.g. spatial keypoints) added to the state token
        self.extra_rep = Rep(str(extra_rep), u) if extra_rep else None
        self.extra_in = EquivariantLinear(self.extra_rep, reg) if extra_rep else None
        self.time_in = EquivariantLinear(Rep.trivial(u, cond_dim), reg)
        self.action_mid = RegularLinear(fields, fields, u)
        self.pos = nn.Parameter(torch.randn(1, horizon + 1, fields) * 0.02)  # trivial rep
        self.pos_proj = EquivariantLinear(Rep.trivial(u, fields), reg, bias=False)
        if context == "equivariant":
            self.ctx_norm = RegularLayerNorm(self.ctx_fields, u)
            self.inv_lift = (nn.Sequential(nn.LayerNorm(ctx_dim), EquivariantLinear(Rep.trivial(u, ctx_dim),
                                                                                   Rep.regular(u, self.ctx_fields)))
                             if ctx_dim else None)
        else:
            self.ctx_norm = nn.LayerNorm(ctx_dim)
        self.layers = nn.ModuleList([EquiActorLayer(fields, heads, u, cond_dim, context, self.ctx_fields, ctx_dim)
                                     for _ in range(depth)])
        self.final_norm = RegularAdaLayerNorm(fields, u, cond_dim)
        self.decoder = nn.Sequential(RegularLinear(fields, fields, u), nn.GELU(), EquivariantLinear(reg, self.action_rep))

    def prepare_context(self, context, context_mask=None, inv_context=None, inv_mask=None):
        """Normalise (and in equivariant mode lift + concatenate) the context once per chunk;
        returns ``(ctx, mask)`` for :meth:`velocity_prepared` (reused over the Euler steps)."""
        if self.context == "invariant":
            if context.shape[-1] != self.ctx_dim:
                raise ValueError(f"EquiActor expects invariant context of width {self.ctx_dim}, got {tuple(context.shape)}")
            return self.ctx_norm(context), context_mask
        if context.shape[-1] != self.ctx_fields * self.u:
            raise ValueError(f"EquiActor (C_{self.u}) expects equivariant context of width {self.ctx_fields}x{self.u}"
                             f" = {self.ctx_fields * self.u}, got {tuple(context.shape)}")
        ctx, mask = self.ctx_norm(context), context_mask
        if inv_context is not None:
            if self.inv_lift is None:
                raise ValueError("this EquiActor was built with ctx_dim=0 and takes no invariant context")
            ctx = torch.cat([ctx, self.inv_lift(inv_context)], 1)
            mask = self._cat_masks(context, context_mask, inv_context, inv_mask)
        return ctx, mask

    @staticmethod
    def _cat_masks(context, mask, inv_context, inv_mask):
        if mask is None and inv_mask is None:
            return None
        B, dev = context.shape[0], context.device
        m1 = mask if mask is not None else torch.ones(B, context.shape[1], dtype=torch.bool, device=dev)
        m2 = inv_mask if inv_mask is not None else torch.ones(B, inv_context.shape[1], dtype=torch.bool, device=dev)
        return torch.cat([m1.bool(), m2.bool()], 1)

    def _prepare_parts(self, context, context_mask, inv_context, inv_mask):
        """Equivariant mode with invariant tokens: :meth:`prepare_context` with the lifted tokens
        left as their ``ctx_fields`` invariant values (the lift is constant over the group axis);
        the layers broadcast their keys/values (same function, less work)."""
        if context.shape[-1] != self.ctx_fields * self.u:
            return self.prepare_context(context, context_mask, inv_context, inv_mask)  # raises
        lift = self.inv_lift[1]
        W, b = _dense(lift)  # (ctx_fields*u, ctx_dim), the u rows of a field equal
        inv = F.linear(self.inv_lift[0](inv_context), W[::self.u], None if b is None else b[::self.u])
        return (self.ctx_norm(context), inv), self._cat_masks(context, context_mask, inv_context, inv_mask)

    def velocity_prepared(self, noisy, k, ctx, ctx_mask, state, extra=None):
        B, H, A = noisy.shape
        if H != self.horizon or A != self.action_rep.dim:
            raise ValueError(f"EquiActor expects noisy actions (B, {self.horizon}, {self.action_rep.dim}), got {tuple(noisy.shape)}")
        if state.shape[-1] != self.state_rep.dim:
            raise ValueError(f"EquiActor expects state (B, {self.state_rep.dim}), got {tuple(state.shape)}")
        c = self.time(k)
        s = self.state_enc(state)[:, None]  # (B, 1, W)
        if self.extra_in is not None:
            if extra is None or extra.shape[-1] != self.extra_rep.dim:
                raise ValueError(f"this EquiActor needs extra features of rep {self.extra_rep} "
                                 f"(B, {self.extra_rep.dim}), got {None if extra is None else tuple(extra.shape)}")
            s = s + self.extra_in(extra)[:, None]
        a = self.action_mid(F.gelu(self.action_in(noisy) + self.time_in(c)[:, None]))
        x = torch.cat([s, a], 1) + self.pos_proj(self.pos)
        for layer in self.layers:
            x = layer(x, c, ctx, ctx_mask)
        return self.decoder(self.final_norm(x, c)[:, 1:])

    def velocity(self, noisy, k, context, state, context_mask=None, inv_context=None, inv_mask=None, extra=None):
        """Velocity field v_theta(a^k, k, z, s) (Eq. flow_loss / velocity_equivariance): (B, H, A).
        ``extra`` ``(B, extra_rep.dim)``: observation features of rep ``extra_rep`` (if built with one),
        encoded equivariantly into the state token."""
        if self.context == "equivariant" and inv_context is not None and self.inv_lift is not None:
            ctx, mask = self._prepare_parts(context, context_mask, inv_context, inv_mask)
        else:
            ctx, mask = self.prepare_context(context, context_mask, inv_context, inv_mask)
        return self.velocity_prepared(noisy, k, ctx, mask, state, extra)

    forward = velocity
