"""GR00T-style non-equivariant DiT action head (the baseline of the paper's comparisons).

Same interface, width (``fields*u``), depth and heads as :class:`models.actor.EquiActor` with
invariant context, but plain ``nn.Linear`` / ``nn.LayerNorm`` / attention: token stream
``[state token; H action tokens]`` of width W, per layer adaLN -> cross-attention to the
context tokens ``(B, S, ctx_dim)``, adaLN -> self-attention, adaLN -> MLP; adaLN scale/shift
from the flow-time embedding; learned position embeddings.
``velocity(noisy (B, H, A), k (B,), context (B, S, ctx_dim), state (B, S_dim), context_mask=None)
-> (B, H, A)``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .actor import TimeEmbedding, memo_context_kv

__all__ = ["BaselineDiT"]


class AdaLN(nn.Module):
    def __init__(self, dim, cond_dim):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.proj = nn.Linear(cond_dim, 2 * dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x, c):
        scale, shift = self.proj(F.silu(c)).chunk(2, -1)
        return self.norm(x) * (1 + scale[:, None]) + shift[:, None]


class Attention(nn.Module):
    def __init__(self, dim, heads, kv_dim=None):
        super().__init__()
        kv_dim = kv_dim or dim
        self.heads = heads
        self.q, self.k, self.v, self.out = (nn.Linear(dim, dim), nn.Linear(kv_dim, dim), nn.Linear(kv_dim, dim),
                                            nn.Linear(dim, dim))

    def _split(self, t):
        return t.unflatten(-1, (self.heads, -1)).transpose(1, 2)

    def context_kv(self, ctx):
        """Keys and values of ``ctx`` split into heads, ``(B, heads, S, dim / heads)`` each."""
        return self._split(self.k(ctx)), self._split(self.v(ctx))

    def forward(self, x, ctx=None, attn_mask=None, kv=None):
        """``kv``: precomputed :meth:`context_kv` of ``ctx`` (then ``ctx`` is not used)."""
        k, v = kv if kv is not None else self.context_kv(x if ctx is None else ctx)
        y = F.scaled_dot_product_attention(self._split(self.q(x)), k, v, attn_mask=attn_mask)
        return self.out(y.transpose(1, 2).flatten(-2))


class DiTLayer(nn.Module):
    def __init__(self, dim, heads, cond_dim, ctx_dim):
        super().__init__()
        self.n1, self.n2, self.n3 = AdaLN(dim, cond_dim), AdaLN(dim, cond_dim), AdaLN(dim, cond_dim)
        self.cross, self.self_attn = Attention(dim, heads, ctx_dim), Attention(dim, heads)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x, c, ctx, mask):
        # the context keys/values are computed once per action chunk at inference (memo_context_kv)
        kv = memo_context_kv(self, ctx, (self.cross.k, self.cross.v), self.cross.context_kv)
        x = x + self.cross(self.n1(x, c), attn_mask=None if mask is None else mask.bool()[:, None, None, :], kv=kv)
        x = x + self.self_attn(self.n2(x, c))
        return x + self.mlp(self.n3(x, c))


class BaselineDiT(nn.Module):
    """Plain DiT flow-matching head of width ``width`` (GR00T N1.5 style)."""

    def __init__(self, *, width: int, depth: int, heads: int, horizon: int, state_dim: int, action_dim: int,
                 cond_dim: int, ctx_dim: int = 64, extra_dim: int = 0):
        super().__init__()
        self.width, self.depth, self.heads, self.horizon = width, depth, heads, horizon
        self.state_dim, self.action_dim, self.ctx_dim = state_dim, action_dim, ctx_dim
        self.time = TimeEmbedding(cond_dim)
        self.state_enc = nn.Sequential(nn.Linear(state_dim, width), nn.GELU(), nn.Linear(width, width))
        self.action_in, self.time_in, self.action_mid = (nn.Linear(action_dim, width), nn.Linear(cond_dim, width),
                                                         nn.Linear(width, width))
        self.pos = nn.Parameter(torch.randn(1, horizon + 1, width) * 0.02)
        self.extra_dim = extra_dim  # optional extra observation features (keypoints) added to the state token
        self.extra_in = nn.Linear(extra_dim, width) if extra_dim else None
        self.ctx_norm = nn.LayerNorm(ctx_dim)
        self.layers = nn.ModuleList([DiTLayer(width, heads, cond_dim, ctx_dim) for _ in range(depth)])
        self.final_norm = AdaLN(width, cond_dim)
        self.decoder = nn.Sequential(nn.Linear(width, width), nn.GELU(), nn.Linear(width, action_dim))

    def prepare_context(self, context, context_mask=None, inv_context=None, inv_mask=None):
        if context.shape[-1] != self.ctx_dim:
            raise ValueError(f"BaselineDiT expects context of width {self.ctx_dim}, got {tuple(context.shape)}")
        return self.ctx_norm(context), context_mask

    def velocity_prepared(self, noisy, k, ctx, ctx_mask, state, extra=None):
        B, H, A = noisy.shape
        if H != self.horizon or A != self.action_dim:
            raise ValueError(f"BaselineDiT expects noisy actions (B, {self.horizon}, {self.action_dim}), got {tuple(noisy.shape)}")
        if state.shape[-1] != self.state_dim:
            raise ValueError(f"BaselineDiT expects state (B, {self.state_dim}), got {tuple(state.shape)}")
        c = self.time(k)
        a = self.action_mid(F.gelu(self.action_in(noisy) + self.time_in(c)[:, None]))
        s = self.state_enc(state)
        if self.extra_in is not None:
            if extra is None or extra.shape[-1] != self.extra_dim:
                raise ValueError(f"this BaselineDiT needs extra features (B, {self.extra_dim}), "
                                 f"got {None if extra is None else tuple(extra.shape)}")
            s = s + self.extra_in(extra)
        x = torch.cat([s[:, None], a], 1) + self.pos
        for layer in self.layers:
            x = layer(x, c, ctx, ctx_mask)
        return self.decoder(self.final_norm(x, c)[:, 1:])

    def velocity(self, noisy, k, context, state, context_mask=None, inv_context=None, inv_mask=None, extra=None):
        ctx, mask = self.prepare_context(context, context_mask)
        return self.velocity_prepared(noisy, k, ctx, mask, state, extra)

    forward = velocity
