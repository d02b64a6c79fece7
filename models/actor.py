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


def _fold_queries(q, n):
    """``(B*n, heads, L, dh) -> (B, heads, n*L, dh)``: the queries of the ``n`` rows ``b*n + j`` that
    share context ``b`` stacked along the query axis (each query attends independently, so
    attending to context ``b`` once with the stacked queries is the same function)."""
    return q if n == 1 else q.unflatten(0, (-1, n)).transpose(1, 2).flatten(2, 3)


def _unfold_queries(y, n):
    """The inverse of :func:`_fold_queries`: ``(B, heads, n*L, dh) -> (B*n, heads, L, dh)``."""
    return y if n == 1 else y.unflatten(2, (n, -1)).transpose(1, 2).flatten(0, 1)


def _mask_bias(mask, dtype):
    """Bool attention mask (True = attend) -> additive ``0 / -inf`` of the same (broadcastable) shape:
    ``s + bias`` is ``s.masked_fill(~mask, -inf)`` exactly, with a pass-through backward."""
    return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill_(~mask, float("-inf"))


def _attention(q, k, v, mask=None, dropout=0.0):
    """``softmax(q k^T / sqrt(dh) [masked]) v`` with q ``(B, h, L, dh)``, k/v ``(B, h, S, dh)``,
    ``mask`` None or bool broadcastable to ``(B, h, L, S)`` (True = attend).  The same function
    as ``F.scaled_dot_product_attention``; while autograd records (training) and without
    dropout it is written out as two matmuls and a softmax, which for these short sequences
    (tens of queries, <= a few hundred keys) runs forward + backward 2-3x faster on CPU than
    the fused kernel."""
    if not torch.is_grad_enabled() or dropout or torch.compiler.is_compiling():
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout)
    s = (q * q.shape[-1] ** -0.5) @ k.transpose(-1, -2)
    if mask is not None:
        s = s + _mask_bias(mask, s.dtype)
    return s.softmax(-1) @ v


def _split_attention(q, k_reg, v_reg, k_inv, v_inv, mask, u):
    """Attention of regular queries to ``[regular tokens; lifted invariant tokens]`` with the lifted
    tokens kept as their distinct values (the same function as attending to the concatenation
    ``[k_reg; k_inv (x) 1_u]``, ``[v_reg; v_inv (x) 1_u]``).

    Shapes: ``q`` ``(B, h, L, dh)`` with ``dh = f*u`` (f fields per head, field-major),
    ``k_reg``/``v_reg`` ``(B, h, S1, dh)``, ``k_inv``/``v_inv`` ``(B, h, S2, f)``, ``mask`` None
    or bool broadcastable to ``(B, h, L, S1 + S2)`` (True = attend).  A constant field's score is ``q . (k (x) 1_u) =
    (sum_g q[., g]) . k``, and its value contributes ``(a v) (x) 1_u``: the invariant tokens cost
    f instead of f*u per key.  One softmax over all S1 + S2 keys.  Returns ``(B, h, L, dh)``."""
    sc = q.shape[-1] ** -0.5
    q = q * sc
    s_reg = q @ k_reg.transpose(-1, -2)
    s_inv = q.unflatten(-1, (-1, u)).sum(-1) @ k_inv.transpose(-1, -2)
    s = torch.cat([s_reg, s_inv], -1)
    if mask is not None:
        s = s + _mask_bias(mask, s.dtype)
    S1 = k_reg.shape[-2]
    a = s.softmax(-1)
    return a[..., :S1] @ v_reg + (a[..., S1:] @ v_inv).repeat_interleave(u, dim=-1)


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
      tokens; their scores and values are not broadcast either (:func:`_split_attention`: a
      constant key meets the group-summed query, u times narrower);
    * in training the ``noise_samples`` draws of an observation share its context
      (``repeats``): their queries are stacked (:func:`_fold_queries`) and attend to the
      context's keys/values computed once, instead of to n copies of it;
    * while autograd records, attention is written out (:func:`_attention`), which for these
      short sequences is faster forward + backward on CPU than the fused kernel.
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
        k_reg, v_reg, k_inv, v_inv = self._context_parts(ctx)
        const = lambda t: t.repeat_interleave(u, dim=-1)  # noqa: E731  (B, h, S2, f) -> (B, h, S2, f*u)
        return torch.cat([k_reg, const(k_inv)], 2), torch.cat([v_reg, const(v_inv)], 2)

    def _context_parts(self, ctx):
        """Keys/values of ``ctx = (regular (B, S1, ctx_fields*u), invariant fields (B, S2, ctx_fields))``:
        ``(k_reg, v_reg)`` ``(B, heads, S1, dh)`` and the distinct values ``(k_inv, v_inv)`` ``(B, heads,
        S2, dh/u)`` of the constant keys/values of the lifted tokens."""
        a, h, u = self.cross, self.heads, self.u
        reg, inv = ctx  # the constant fields inv (x) 1_u
        out = []
        for lin in (a.k, a.v):
            W, b = _dense(lin)
            Ws = W[::u].unflatten(1, (-1, u)).sum(-1)  # (fields, ctx_fields): row sums of the circulant blocks
            out.append((_split_heads(F.linear(reg, W, b), h),
                        _split_heads(F.linear(inv, Ws, None if b is None else b[::u]), h)))
        (k_reg, k_inv), (v_reg, v_inv) = out
        return k_reg, v_reg, k_inv, v_inv

    def _self_attention(self, h):
        """``self.self_attn(h)`` (the same function) with the attention of :func:`_attention`."""
        a = self.self_attn
        if not torch.is_grad_enabled() or (a.dropout and a.training) or torch.compiler.is_compiling():
            return a(h)
        if a.kv_fields == a.fields and all(m.bias is not None for m in (a.q, a.k, a.v)):
            q, k, v = a._qkv(h).chunk(3, dim=-1)  # the module's own fused Q/K/V projection
        else:
            q, k, v = a.q(h), a.k(h), a.v(h)
        q, k, v = (_split_heads(t, a.heads) for t in (q, k, v))
        return a.out(_merge_heads(_attention(q, k, v)))

    def forward(self, x, c, ctx, ctx_mask, repeats: int = 1):
        """``x`` ``(B*repeats, L, fields*u)``, ``c`` ``(B*repeats, cond_dim)``; ``ctx`` (and ``ctx_mask``
        ``(B, S)``) of batch B: row ``b*repeats + j`` of ``x`` reads context ``b`` (its queries are
        stacked with those of the other rows of ``b``, :func:`_fold_queries`, so the context keys and
        values are computed once per observation)."""
        a, h, u = self.cross, self.heads, self.u
        drop = a.dropout if a.training else 0.0
        q = _fold_queries(_split_heads(a.q(self.n1(x, c)), h), repeats)
        mask = _ctx_mask(ctx_mask, h)
        if isinstance(ctx, tuple):  # (regular, invariant fields) from EquiActor.velocity
            if ctx[0].shape[-1] != self.ctx_width or ctx[1].shape[-1] != self.ctx_width // u:
                raise ValueError(f"EquiActor layer expected context parts of widths {self.ctx_width} and "
                                 f"{self.ctx_width // u}, got {tuple(ctx[0].shape)} and {tuple(ctx[1].shape)}")
            if drop:
                k, v = self._context_kv(ctx)
                y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=drop)
            else:
                y = _split_attention(q, *self._context_parts(ctx), mask, u)
        else:
            if ctx.shape[-1] != self.ctx_width:
                raise ValueError(f"EquiActor layer expected {self.context} context of width {self.ctx_width}, "
                                 f"got {tuple(ctx.shape)}")
            k, v = memo_context_kv(self, ctx, (a.k, a.v), self._context_kv)
            y = _attention(q, k, v, mask, drop)
        y = _merge_heads(_unfold_queries(y, repeats))
        if self.context == "invariant":
            y = y.repeat_interleave(u, dim=-1)  # invariant fields -> constant regular fields
        x = x + a.out(y)
        x = x + self._self_attention(self.n2(x, c))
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

    def velocity_prepared(self, noisy, k, ctx, ctx_mask, state, extra=None, context_repeats: int = 1):
        """:meth:`velocity` from a :meth:`prepare_context` (or ``_prepare_parts``) context."""
        B, H, A = noisy.shape
        n = int(context_repeats)
        cB = (ctx[0] if isinstance(ctx, tuple) else ctx).shape[0]
        if n < 1 or cB * n != B:
            raise ValueError(f"EquiActor: {B} noisy rows do not match a context batch of {cB} repeated "
                             f"context_repeats={context_repeats} times")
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
            x = layer(x, c, ctx, ctx_mask, n)
        return self.decoder(self.final_norm(x, c)[:, 1:])

    def velocity(self, noisy, k, context, state, context_mask=None, inv_context=None, inv_mask=None, extra=None,
                 context_repeats: int = 1):
        """Velocity field v_theta(a^k, k, z, s) (Eq. flow_loss / velocity_equivariance): (B, H, A).
        ``extra`` ``(B, extra_rep.dim)``: observation features of rep ``extra_rep`` (if built with one),
        encoded equivariantly into the state token.  ``context_repeats`` = n: ``noisy``, ``k``,
        ``state`` and ``extra`` have ``B*n`` rows, the context (and its masks) ``B``, row ``b*n + j``
        reading context ``b`` -- the same as repeating every context row n times
        (``repeat_interleave(n, 0)``), with the context normalised and projected once per row."""
        if self.context == "equivariant" and inv_context is not None and self.inv_lift is not None:
            ctx, mask = self._prepare_parts(context, context_mask, inv_context, inv_mask)
        else:
            ctx, mask = self.prepare_context(context, context_mask, inv_context, inv_mask)
        return self.velocity_prepared(noisy, k, ctx, mask, state, extra, context_repeats)

    forward = velocity
