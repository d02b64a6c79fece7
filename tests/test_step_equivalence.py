"""The training step's fast paths (issue 19) compute the same loss and gradients as the reference
formulation they replaced, kept here as the slow reference path:

* the EquiActor's context shared by the ``noise_samples`` draws of an observation
  (``velocity(..., context_repeats=n)``; reference: every context row repeated n times);
* the cross-attention to ``[regular tokens; lifted invariant tokens]`` with the invariant keys
  and values kept as their distinct values (``models.actor._split_attention``; reference: the
  concatenated keys/values through ``F.scaled_dot_product_attention``);
* the written-out attention while autograd records (``_attention``, ``_self_attention``;
  reference: ``F.scaled_dot_product_attention`` and the ``RegularMultiheadAttention`` module);
* the adapter's gates split into per-observation and per-token column blocks, and the gates
  broadcast over the group axis (reference: the concatenations and ``repeat_interleave`` of
  the paper's equations).

For EquiVLA C_4 and C_8, grounded (``"fused"``) and paper (``"none"``) perception, with and
without axis_aux / axis_hint / yaw_relative, and for EquiActor and the baseline; 2 noise samples
(and 1, 3); every parameter perturbed (the zero-initialised gates would hide the adapter's and the
token gate's paths), so every path carries gradient.  Plus the sampler's chunk.
"""
import math

import pytest
import torch
import torch.nn.functional as F

import models.actor as actor_mod
from models.actor import EquiActor, EquiActorLayer
from models.perceptor import EquivariantAdapter, GroundedTokenGate
from models.policy import build_policy

BK = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2, dim=24)
RECIPE = dict(axis_aux=True, axis_hint=True, yaw_relative=True)


# ---------------------------------------------------------------- the reference formulation
def _ref_attention(q, k, v, mask=None, dropout=0.0):
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout)


def _ref_split_attention(q, k_reg, v_reg, k_inv, v_inv, mask, u):
    const = lambda t: t.repeat_interleave(u, dim=-1)  # noqa: E731
    k, v = torch.cat([k_reg, const(k_inv)], 2), torch.cat([v_reg, const(v_inv)], 2)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


def _ref_self_attention(self, h):
    return self.self_attn(h)


def _ref_adapter(self, z_eq, z_ctx, lang, valid):
    B, N, _ = z_eq.shape
    s_lang = self._masked_mean(z_ctx, lang & valid)
    s_vis = self._masked_mean(z_ctx, ~lang & valid)
    zbar = self.pool(z_eq)
    alpha = torch.sigmoid(self.W_gate(torch.cat([s_lang[:, None].expand(B, N, -1),
                                                 s_vis[:, None].expand(B, N, -1), zbar], -1)))
    alpha = alpha.repeat_interleave(self.u, dim=-1)
    sem = self.W_s((s_lang + s_vis) / 2)[:, None]
    z_eq_out = alpha * sem + (1 - alpha) * self.W_g(z_eq)
    s_eq = self.pool(z_eq_out).mean(1)
    se = s_eq[:, None].expand(B, z_ctx.shape[1], -1)
    beta = torch.sigmoid(self.W_gate_inv(torch.cat([z_ctx, se], -1)))
    return z_eq_out, beta * self.W_tok(z_ctx) + (1 - beta) * self.W_ctx(se)


def _ref_gate(self, eq, grounded):
    return eq * (2 * torch.sigmoid(self.W(grounded))).repeat_interleave(self.u, dim=-1)


_fast_velocity = EquiActor.velocity


def _ref_velocity(self, noisy, k, context, state, context_mask=None, inv_context=None, inv_mask=None, extra=None,
                  context_repeats=1):
    rep = lambda t: None if t is None else t.repeat_interleave(context_repeats, dim=0)  # noqa: E731
    return _fast_velocity(self, noisy, k, rep(context), state, rep(context_mask), rep(inv_context), rep(inv_mask),
                          extra)


@pytest.fixture
def reference(monkeypatch):
    """A function that switches the models to the reference formulation (for the rest of the test)."""
    def use():
        monkeypatch.setattr(actor_mod, "_attention", _ref_attention)
        monkeypatch.setattr(actor_mod, "_split_attention", _ref_split_attention)
        monkeypatch.setattr(EquiActorLayer, "_self_attention", _ref_self_attention)
        monkeypatch.setattr(EquiActor, "velocity", _ref_velocity)
        monkeypatch.setattr(EquiActor, "forward", _ref_velocity)
        monkeypatch.setattr(EquivariantAdapter, "forward", _ref_adapter)
        monkeypatch.setattr(GroundedTokenGate, "forward", _ref_gate)
    return use


# ---------------------------------------------------------------- policies and batches
def _policy(variant, u, **kw):
    torch.manual_seed(0)
    p = build_policy(variant, u, control="absolute", fields=4, depth=2, heads=2, horizon=4, n_action_steps=4,
                     keypoints=2, backbone_kwargs=BK, **kw)
    g = torch.Generator().manual_seed(1)
    a = torch.randn(200, 4, 6, generator=g) * 0.1
    t = torch.rand(200, 4, generator=g) * 2 * math.pi
    a[..., 3], a[..., 4] = t.cos(), t.sin()
    p.fit_normalizer(torch.randn(200, 6, generator=g) * 0.3, a)
    with torch.no_grad():  # every path live: perturb all trainable weights (incl. the zero-initialised ones)
        for prm in p.parameters():
            if prm.requires_grad:
                prm.add_(torch.randn(prm.shape, generator=g) * 0.1)
    return p.train()


def _batch(p, B=5):
    g = torch.Generator().manual_seed(2)
    size = p.backbone.image_size
    a = torch.randn(B, 4, 6, generator=g) * 0.1
    t = torch.rand(B, 4, generator=g) * 2 * math.pi
    a[..., 3], a[..., 4] = t.cos(), t.sin()
    s = torch.randn(B, 6, generator=g) * 0.3
    ts = torch.rand(B, generator=g) * 2 * math.pi
    s[:, 3], s[:, 4] = ts.cos(), ts.sin()
    axis = torch.randn(B, 2, 2, generator=g)
    axis[0, 1] = float("nan")
    pad = torch.zeros(B, 4, dtype=torch.bool)
    pad[1, 2:] = True
    with torch.no_grad():
        feats = p.encode_frames(torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=g),
                                torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=g))
    words = ["put the red block on the blue pad", "stack the green block", "align the bar with the pad"]
    return dict(features=feats, state=s, actions=a, action_pad=pad, instruction=[words[i % 3] for i in range(B)],
                focus_xy=torch.randn(B, 2, 2, generator=g) * 0.1, focus_axis=axis)


def _loss_grads(p, batch, n):
    p.zero_grad(set_to_none=True)
    torch.manual_seed(7)
    loss, _ = p(batch, noise_samples=n, focus_near=0.05)
    loss.backward()
    return loss.detach(), {k: q.grad.clone() for k, q in p.named_parameters() if q.grad is not None}


def _assert_same(p, batch, n, reference):
    loss, grads = _loss_grads(p, batch, n)
    reference()
    ref_loss, ref_grads = _loss_grads(p, batch, n)
    torch.testing.assert_close(loss, ref_loss, rtol=1e-5, atol=1e-6)
    assert set(grads) == set(ref_grads) and grads
    scale = max(float(g.abs().max()) for g in ref_grads.values())
    for k in grads:  # every gradient to float round-off of the largest one
        torch.testing.assert_close(grads[k], ref_grads[k], rtol=1e-4, atol=1e-5 * scale, msg=lambda m: f"{k}: {m}")


CASES = [(u, grounding, opts) for u in (4, 8) for grounding, opts in
         [("fused", {}), ("fused", RECIPE), ("none", {}), ("none", dict(yaw_relative=True))]]


@pytest.mark.parametrize("u,grounding,opts", CASES, ids=[f"C{u}-{g}-{'recipe' if o else 'plain'}" for u, g, o in CASES])
def test_equivla_step_matches_reference(u, grounding, opts, reference):
    p = _policy("equivla", u, grounding=grounding, **opts)
    _assert_same(p, _batch(p), 2, reference)


@pytest.mark.parametrize("n", [1, 3])
def test_noise_samples_match_reference(n, reference):
    p = _policy("equivla", 8, grounding="fused", **RECIPE)
    _assert_same(p, _batch(p), n, reference)


@pytest.mark.parametrize("variant", ["equiactor", "baseline"])
@pytest.mark.parametrize("opts", [{}, RECIPE], ids=["plain", "recipe"])
def test_other_variants_step_matches_reference(variant, opts, reference):
    p = _policy(variant, 8, **opts)
    _assert_same(p, _batch(p), 2, reference)


@pytest.mark.parametrize("u,grounding", [(4, "none"), (8, "fused")])
def test_chunk_matches_reference(u, grounding, reference):
    """``predict_action_chunk`` (no autograd: the fused attention kernels, the adapter's split gates)."""
    p = _policy("equivla", u, grounding=grounding, **(RECIPE if grounding == "fused" else {})).eval()
    b = _batch(p, 3)
    obs = dict(features=b["features"], state=b["state"], instruction=b["instruction"])
    noise = torch.randn(3, 4, 6, generator=torch.Generator().manual_seed(3))
    fast = p.predict_action_chunk(obs, noise=noise, features=b["features"])
    reference()
    torch.testing.assert_close(fast, p.predict_action_chunk(obs, noise=noise, features=b["features"]),
                               rtol=1e-5, atol=1e-6)


def test_context_repeats_is_checked():
    p = _policy("equivla", 4, grounding="none")
    a = p.actor
    with pytest.raises(ValueError, match="context_repeats"):
        a.velocity(torch.randn(5, 4, 6), torch.rand(5), torch.randn(2, p.backbone.num_tokens, a.ctx_fields * 4),
                   torch.randn(5, 6), context_repeats=2, extra=torch.randn(5, a.extra_rep.dim))
