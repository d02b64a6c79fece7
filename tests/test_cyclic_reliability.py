"""Regression tests for reliability defects of ``cyclic`` found by adversarial testing.

Each test names the defect it covers; all of them failed before the fix.

1. the inference memo of expanded weights went stale when a parameter was mutated
   behind its version counter (``p.data.mul_``, the EMA idiom) -- now checked against
   a snapshot of the values it was built from;
2. attention / adaptive LayerNorm silently mixed axes on input that is not
   ``(B, L, D)`` -- now every module takes ``(..., L, D)`` (or ``(..., D)``) with any
   number of leading dims, and rejects what it cannot read with ``ValueError``;
3. zero maps could not be cast (``.double()``) and float64 layers with non-regular
   blocks were only ~1e-8 equivariant (float32 basis buffers) -- buffers now follow the
   module's dtype/device, rebuilt from the float64 originals;
4. further defects: inference-mode tensors in module-level caches, functorch
   transforms, unvalidated arguments, empty image batches, integer actions.
"""
import copy
import itertools
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from cyclic import (
    EquivariantLinear, GroupPool, InvariantQKAttention, PointwiseNonlinearity, RegularAdaLayerNorm,
    RegularLayerNorm, RegularLinear, RegularMLP, RegularMultiheadAttention, Rep, check_equivariance,
    from_fields, hom_basis, rotate_all, rotate_image, rotate_tokens, align_all_tokens, to_fields,
)
from cyclic.linear import circulant_expand
from cyclic.reps import Irrep


def randomize(m, std=0.5, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * std)
    return m


def dense_ref(lin, x):
    """The definition: x @ W^T + b from the exported dense weight and bias."""
    with torch.no_grad():
        W, b = lin.dense_weight(), lin.dense_bias()
        return x @ W.T + (0 if b is None else b)


def fresh_like(m):
    """A freshly built module with the same state (no memo)."""
    new = copy.deepcopy(m)
    new.__dict__.pop("_cache", None)
    for sub in new.modules():
        sub.__dict__.pop("_cache", None)
    return new


# --------------------------------------------------------------------------------------------
# 1. stale inference memo

def _memo_modules(u=4):
    return {
        "mixed": EquivariantLinear(Rep("1x0 + 2xreg + 1xR1", u), Rep("3xreg + 1x1", u)),
        "regular_dense": RegularLinear(3, 5, u, path="dense"),
        "regular_fourier": RegularLinear(3, 5, u, path="fourier"),
    }


MUTATIONS = {
    "ema_data_mul_add": lambda p, o: p.data.mul_(0.9).add_(0.1 * o),
    "data_copy": lambda p, o: p.data.copy_(o),
    "copy_no_grad": lambda p, o: p.copy_(o),
    "numpy_alias": lambda p, o: np.copyto(p.detach().numpy(), o.numpy()),
    "detach_inplace": lambda p, o: p.detach().add_(o),
}


@pytest.mark.parametrize("how", list(MUTATIONS))
def test_memo_follows_every_inplace_mutation(how):
    """Defect 1: the memo was keyed on ``_version``; ``p.data.mul_`` bypasses it."""
    x = torch.randn(6, 100)
    for name, lin in _memo_modules().items():
        randomize(lin).eval()
        xi = x[:, :lin.in_features]
        with torch.no_grad():
            lin(xi)  # build the memo
            for p in lin.parameters():
                MUTATIONS[how](p, torch.randn_like(p))
            y = lin(xi)
        torch.testing.assert_close(y, dense_ref(lin, xi), rtol=1e-5, atol=1e-5, msg=f"{name} {how}")
        with torch.no_grad():
            assert torch.equal(y, fresh_like(lin)(xi)), (name, how)


@pytest.mark.parametrize("how", list(MUTATIONS))
def test_memo_layernorm_and_fused_qkv_follow_inplace_mutation(how):
    """Defect 1 for the other memo owners: RegularLayerNorm's affine, the fused Q/K/V."""
    u = 4
    ln = randomize(RegularLayerNorm(3, u)).eval()
    attn = randomize(RegularMultiheadAttention(4, 2, u), std=0.3).eval()
    x, xa = torch.randn(2, 5, 3 * u), torch.randn(2, 5, 4 * u)
    for m, xi in ((ln, x), (attn, xa)):
        with torch.no_grad():
            m(xi)
            for p in m.parameters():
                MUTATIONS[how](p, torch.randn_like(p) * 0.3)
            y = m(xi)
            assert torch.equal(y, fresh_like(m)(xi)), (type(m).__name__, how)


@pytest.mark.parametrize("how", list(MUTATIONS))
def test_memo_convolutions_follow_inplace_mutation(how):
    """The convolutions' inference memo of the stacked kernel (pixel rot90 at C_4, the
    steerable matrices at C_6): after any in-place change of a parameter the output equals a
    fresh module's, and under autograd the kernel is rebuilt so gradients reach the weight."""
    from cyclic import GroupConv2d, LiftingConv2d
    for m, c in ((LiftingConv2d(3, 2, 4), 3), (GroupConv2d(2, 3, 4), 8), (LiftingConv2d(3, 2, 6), 3),
                 (GroupConv2d(2, 3, 6), 12)):
        randomize(m).eval()  # eval() builds the memo
        assert m.__dict__.get("_cache"), type(m).__name__
        x = torch.randn(2, c, 9, 9)
        with torch.no_grad():
            torch.testing.assert_close(m(x), F.conv2d(x, m.kernel(), m.bias.repeat_interleave(m.u), padding=1))
            for p in m.parameters():
                MUTATIONS[how](p, torch.randn_like(p))
            y = m(x)
            assert torch.equal(y, fresh_like(m)(x)), (type(m).__name__, m.u, how)
        m.train()
        m(x).square().sum().backward()
        assert m.weight.grad is not None and m.weight.grad.abs().sum() > 0
        assert m.__dict__.get("_cache") is None  # dropped under autograd


def test_memo_load_state_dict_into_live_eval_module():
    lin = randomize(EquivariantLinear(Rep("2x0 + 1xreg + 1x1", 6), Rep("2xreg + 1xR2", 6))).eval()
    other = randomize(EquivariantLinear(Rep("2x0 + 1xreg + 1x1", 6), Rep("2xreg + 1xR2", 6)), seed=1)
    x = torch.randn(4, lin.in_features)
    with torch.no_grad():
        lin(x)
        lin.load_state_dict(other.state_dict())
        y = lin(x)
    assert torch.equal(y, other.eval()(x))
    torch.testing.assert_close(y, dense_ref(other, x))


def test_memo_optimizer_step_then_eval():
    lin = randomize(RegularLinear(2, 3, 5))
    attn = randomize(RegularMultiheadAttention(2, 1, 5), std=0.3)
    x = torch.randn(3, 4, 10)
    for m in (lin, attn):
        m.eval()
        with torch.no_grad():
            m(x)
        m.train()
        opt = torch.optim.SGD(m.parameters(), lr=0.5)
        m(x).square().sum().backward()
        opt.step()
        m.eval()
        with torch.no_grad():
            assert torch.equal(m(x), fresh_like(m)(x)), type(m).__name__
    # an EMA copy updated with the usual torch._foreach / .data idiom
    ema = copy.deepcopy(lin).eval()
    with torch.no_grad():
        ema(x)
        for pe, p in zip(ema.parameters(), lin.parameters()):
            pe.data.mul_(0.5).add_(p.data, alpha=0.5)
        torch.testing.assert_close(ema(x), dense_ref(ema, x))


def test_memo_dtype_and_device_conversion():
    lin = randomize(EquivariantLinear(Rep("1x0 + 1x1 + 1xreg", 5), Rep("1xreg + 1x2", 5))).eval()
    x = torch.randn(3, lin.in_features, dtype=torch.float64)
    with torch.no_grad():
        lin(x.float())
        lin.double()
        y = lin(x)
        assert y.dtype == torch.float64
        torch.testing.assert_close(y, dense_ref(lin, x), rtol=1e-12, atol=1e-12)
        lin.to(torch.float32)
        assert lin(x.float()).dtype == torch.float32
        lin.to("cpu", torch.float64)
        torch.testing.assert_close(lin(x), dense_ref(lin, x), rtol=1e-12, atol=1e-12)


def test_memo_follows_parametrizations_and_pruning():
    """Defect 1 (found while fixing it): with ``torch.nn.utils.parametrize`` the parameter
    ``weight`` leaves ``_parameters``, so the memo keyed on ``_parameters`` never saw the
    parametrization's ``original`` change and kept the old weights."""
    from torch.nn.utils import parametrize, prune

    class Scale(nn.Module):
        def forward(self, w):
            return 2 * w

    u = 4
    x = torch.randn(3, 5, 4 * u)
    mods = [RegularLinear(4, 3, u, path="dense"), RegularLinear(4, 3, u, path="fourier"),
            EquivariantLinear(Rep("4xreg", u), Rep("1x1 + 2xreg", u)), RegularLayerNorm(4, u),
            RegularMultiheadAttention(4, 2, u)]
    for i, m in enumerate(mods):
        randomize(m, std=0.3, seed=i).eval()
        target = m.q if isinstance(m, RegularMultiheadAttention) else m
        name = next(n for n, _ in target.named_parameters() if n.startswith("weight"))
        parametrize.register_parametrization(target, name, Scale())
        with torch.no_grad():
            m(x)
            getattr(target.parametrizations, name).original.add_(0.5)
            y = m(x)
            parametrize.remove_parametrizations(target, name)  # leaves the parametrized value
            assert torch.equal(y, fresh_like(m)(x)), type(m).__name__
    lin = randomize(RegularLinear(4, 3, u)).eval()
    prune.l1_unstructured(lin, "weight", amount=0.5)  # weight = weight_orig * weight_mask (a hook)
    with torch.no_grad():
        lin(x)
        lin.weight_orig.data.mul_(-1)
        y = lin(x)
        torch.testing.assert_close(y, x @ circulant_expand(lin.weight_orig * lin.weight_mask).T
                                   + lin.bias.repeat_interleave(u))


# --------------------------------------------------------------------------------------------
# 2. leading shapes

def ref_attention(x, ctx, q, k, v, out, heads, mask=None):
    """Multi-head attention of one (L, D) sequence against one (S, Dk) context, written
    out head by head from the dense weights (no head-splitting helpers)."""
    Q, K, V = (F.linear(t, m.dense_weight(), m.dense_bias()) for t, m in ((x, q), (ctx, k), (ctx, v)))
    dq, dv = Q.shape[-1] // heads, V.shape[-1] // heads
    ys = []
    for h in range(heads):
        s = Q[:, h * dq:(h + 1) * dq] @ K[:, h * dq:(h + 1) * dq].T / math.sqrt(dq)
        if mask is not None:
            s = s.masked_fill(~mask, float("-inf"))
        ys.append(torch.softmax(s, -1) @ V[:, h * dv:(h + 1) * dv])
    return F.linear(torch.cat(ys, -1), out.dense_weight(), out.dense_bias())


def per_sequence(fn, *xs):
    """Reference: apply fn to every (L, D) sequence of (..., L, D) inputs by a loop."""
    lead = xs[0].shape[:-2]
    flat = [t.reshape(-1, *t.shape[-2:]) for t in xs]
    ys = [fn(*(t[i] for t in flat)) for i in range(flat[0].shape[0])]
    return torch.stack(ys).reshape(*lead, *ys[0].shape)


LEADS = [(), (3,), (2, 3)]


@pytest.mark.parametrize("lead", LEADS)
def test_self_and_cross_attention_any_leading_shape(lead):
    """Defect 2: ``_split_heads`` transposed axes 1 and 2, so (T, D) and (B1, B2, T, D)
    input attended over the wrong axis."""
    torch.manual_seed(0)
    u, C = 4, 4
    attn = randomize(RegularMultiheadAttention(C, 2, u), std=0.3)
    cross = randomize(RegularMultiheadAttention(C, 2, u, kv_fields=2), std=0.3, seed=1)
    x, ctx = torch.randn(*lead, 5, C * u), torch.randn(*lead, 7, 2 * u)
    mask = torch.rand(5, 5) > 0.3
    mask[:, 0] = True
    with torch.no_grad():
        for grad in (True, False):
            with torch.set_grad_enabled(grad):
                torch.testing.assert_close(
                    attn(x), per_sequence(lambda a: ref_attention(a, a, attn.q, attn.k, attn.v, attn.out, 2), x))
                torch.testing.assert_close(
                    attn(x, attn_mask=mask),
                    per_sequence(lambda a: ref_attention(a, a, attn.q, attn.k, attn.v, attn.out, 2, mask), x))
                torch.testing.assert_close(
                    cross(x, ctx),
                    per_sequence(lambda a, c: ref_attention(a, c, cross.q, cross.k, cross.v, cross.out, 2), x, ctx))
    rep = Rep.regular(u, C)
    res = check_equivariance(attn, rep, rep, x=x)
    assert res.max_rel < 1e-5, res


@pytest.mark.parametrize("lead", LEADS)
def test_invariant_qk_attention_any_leading_shape(lead):
    u, C = 4, 4
    m = randomize(InvariantQKAttention(C, 2, u, ctx_dim=6, qk_dim=4), std=0.3)
    x, ctx = torch.randn(*lead, 5, C * u), torch.randn(*lead, 7, 6)

    def ref(a, c):
        q = F.linear(a, m.q.dense_weight(), m.q.dense_bias())
        k = m.k(c)
        v = F.linear(c, m.v.dense_weight(), m.v.dense_bias())
        ys = []
        for h in range(2):
            s = q[:, 2 * h:2 * h + 2] @ k[:, 2 * h:2 * h + 2].T / math.sqrt(2)
            ys.append(torch.softmax(s, -1) @ v[:, h * 2 * u:(h + 1) * 2 * u])
        return F.linear(torch.cat(ys, -1), m.out.dense_weight(), m.out.dense_bias())
    with torch.no_grad():
        torch.testing.assert_close(m(x, ctx), per_sequence(ref, x, ctx))


@pytest.mark.parametrize("lead", LEADS)
def test_ada_layernorm_any_leading_shape(lead):
    """Defect 2: ``shift[:, None, :, None]`` assumed x (B, L, D) and cond (B, cond_dim)."""
    u, C = 4, 3
    m = randomize(RegularAdaLayerNorm(C, u, 5))
    x = torch.randn(*lead, 6, C * u)
    cond_seq, cond_tok = torch.randn(*lead, 5), torch.randn(*lead, 6, 5)

    def ref(a, c):  # one sequence (L, D), cond (cond_dim,) or (L, cond_dim)
        scale, shift = m.proj(F.silu(c)).chunk(2, -1)
        y = F.layer_norm(a, (C * u,), eps=m.norm.eps).unflatten(-1, (C, u))
        return (y * (1 + scale[..., None]) + shift[..., None]).flatten(-2)
    with torch.no_grad():
        torch.testing.assert_close(m(x, cond_seq), per_sequence(lambda a, c: ref(a, c[0]), x, cond_seq[..., None, :]))
        torch.testing.assert_close(m(x, cond_tok), per_sequence(ref, x, cond_tok))
    # a single token with its own cond
    torch.testing.assert_close(m(x[..., 0, :], cond_tok[..., 0, :]), m(x, cond_tok)[..., 0, :])
    rep = Rep.regular(u, C)
    res = check_equivariance(lambda t: m(t, cond_seq), rep, rep, x=x, u=u)
    assert res.max_rel < 1e-5


def test_shape_errors_name_the_expected_layout():
    u = 4
    attn = RegularMultiheadAttention(4, 2, u)
    with pytest.raises(ValueError, match=r"\(\.\.\., L, "):
        attn(torch.randn(16))  # a single token: no sequence axis
    with pytest.raises(ValueError, match="leading"):
        attn(torch.randn(2, 5, 16), torch.randn(3, 5, 16))  # batch mismatch, not broadcast
    with pytest.raises(ValueError, match="leading"):
        attn(torch.randn(2, 5, 16), torch.randn(5, 16))
    with pytest.raises(ValueError, match="attn_mask"):
        attn(torch.randn(2, 5, 16), attn_mask=torch.ones(2, 5, 5, dtype=torch.bool))  # (B, L, S): no head axis
    with pytest.raises(ValueError, match="attn_mask"):
        attn(torch.randn(2, 5, 16), attn_mask=torch.ones(5, 4, dtype=torch.bool))
    inv = InvariantQKAttention(4, 2, u, ctx_dim=3)
    with pytest.raises(ValueError, match=r"\(\.\.\., L, "):
        inv(torch.randn(16), torch.randn(2, 3))
    with pytest.raises(ValueError, match="leading"):
        inv(torch.randn(2, 5, 16), torch.randn(1, 2, 3))
    ada = RegularAdaLayerNorm(4, u, 3)
    with pytest.raises(ValueError, match="cond"):
        ada(torch.randn(2, 5, 16), torch.randn(3, 3))
    with pytest.raises(ValueError, match="cond"):
        ada(torch.randn(2, 5, 16), torch.randn(2, 5, 4))
    with pytest.raises(ValueError, match="cond"):
        ada(torch.randn(5, 16), torch.randn(1, 3))  # would broadcast silently
    for bad in (torch.tensor(1.0), 3.0):
        with pytest.raises(ValueError):
            RegularLinear(1, 1, 4)(bad)
        with pytest.raises(ValueError):
            GroupPool(4)(bad)
        with pytest.raises(ValueError):
            to_fields(bad, 4)
        with pytest.raises(ValueError):
            RegularLayerNorm(1, 4)(bad)
    with pytest.raises(ValueError):
        from_fields(torch.randn(4))


@pytest.mark.parametrize("lead", LEADS)
def test_pointwise_modules_any_leading_shape(lead):
    u = 4
    x = torch.randn(*lead, 12)
    x2 = x.reshape(-1, 12)
    mods = [randomize(RegularLayerNorm(3, u)), RegularMLP(3, 4, 2, u), RegularLinear(3, 2, u, path="fourier"),
            EquivariantLinear(Rep("1xR1 + 1xreg + 6x0", u), Rep("2x1 + 1xreg", u)), GroupPool(u), GroupPool(u, "max"),
            PointwiseNonlinearity()]
    with torch.no_grad():
        for m in mods:
            y = m(x)
            torch.testing.assert_close(y, m(x2).reshape(*lead, -1), rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------------
# 3. dtype / device of buffers

ZERO_MAPS = [("1xR1", "3x0", 4), ("1x1", "1x2", 8), ("2x1", "1x0 + 1x3", 6), ("", "2x1", 4), ("1xreg", "", 4)]


@pytest.mark.parametrize("spec_in,spec_out,u", ZERO_MAPS)
@pytest.mark.parametrize("bias", [True, False])
def test_zero_maps_cast_with_the_module(spec_in, spec_out, u, bias):
    """Defect 3: a parameterless layer stayed float32 after ``.double()``."""
    rin, rout = Rep(spec_in, u), Rep(spec_out, u)
    lin = EquivariantLinear(rin, rout, bias=bias)
    for mode in ("train", "eval"):
        lin.train(mode == "train")
        for dtype in (torch.float64, torch.float16, torch.float32, torch.bfloat16):
            lin.to(dtype)
            x = torch.randn(3, rin.dim).to(dtype)
            for grad in (True, False):
                with torch.set_grad_enabled(grad):
                    y = lin(x)
                assert y.dtype == dtype and y.shape == (3, rout.dim), (dtype, y.dtype)
            assert lin.dense_weight().dtype == dtype
            assert lin.to_linear().weight.dtype == dtype
    lin.double()
    assert lin(torch.randn(2, rin.dim, dtype=torch.float64)).dtype == torch.float64


def _mixed_pairs(u):
    irr = " + ".join(f"1x{w}" for w in range(u // 2 + 1))
    return [(irr, "2xreg"), ("2xreg", irr), ("1xR1 + 2x0", "1xreg + 1xR1"), ("1xR2 + 1xR1", "1xR1 + 1xR2 + 1x0"),
            (f"1x{u // 2} + 1xR3", f"2x{u // 2} + 1xR3 + 1xreg")]


@pytest.mark.parametrize("u", [3, 5, 6, 7, 8, 12])
def test_float64_equivariance_for_non_regular_blocks(u):
    """Defect 3: bases were float32 buffers, so ``.double()`` layers were ~1e-8 equivariant."""
    torch.manual_seed(u)
    for a, b in _mixed_pairs(u):
        rin, rout = Rep(a, u), Rep(b, u)
        lin = randomize(EquivariantLinear(rin, rout).double())
        for mode in ("train", "eval"):
            lin.train(mode == "train")
            res = check_equivariance(lin, rin, rout, dtype=torch.float64, batch=4)
            assert res.max_rel < 1e-12, (u, a, b, mode, res.max_rel)
        for name, buf in lin.named_buffers():
            assert buf.dtype == torch.float64, name
        # the buffers are the float64 bases, not float32 ones upcast
        for key in lin._pairs:
            jj, ii = map(int, key.split("_"))
            B = hom_basis(rin.terms[ii][1], rout.terms[jj][1], u)
            assert torch.equal(getattr(lin, f"_basis_{key}"), B)
        lin.float().double()  # the round trip through float32 keeps them exact
        for key in lin._pairs:
            jj, ii = map(int, key.split("_"))
            assert torch.equal(getattr(lin, f"_basis_{key}"), hom_basis(rin.terms[ii][1], rout.terms[jj][1], u))
        lin.half()
        assert all(b.dtype == torch.float16 for b in lin.buffers())


def test_default_dtype_float64_layer_is_exact():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        rin, rout = Rep("1x1 + 1xR2 + 1xreg", 5), Rep("2x2 + 1xreg", 5)
        lin = randomize(EquivariantLinear(rin, rout))
        assert all(t.dtype == torch.float64 for t in itertools.chain(lin.parameters(), lin.buffers()))
        res = check_equivariance(lin, rin, rout, dtype=torch.float64)
        assert res.max_rel < 1e-12, res
    finally:
        torch.set_default_dtype(old)


def test_hom_basis_exact_to_float64_roundoff():
    """Defect 3 (root): the bases were rounded to 12 decimals, so even the float64
    basis was only ~1e-12 equivariant."""
    worst = 0.0
    for u in (5, 7, 8, 12):
        blocks = [Irrep("irrep", w) for w in range(u // 2 + 1)] + [Irrep("rot", w) for w in (0, 1, 3, u)] + [Irrep("reg")]
        for a, b in itertools.product(blocks, blocks):
            B = hom_basis(a, b, u)
            Mi, Mo = torch.tensor(a.matrices(u)), torch.tensor(b.matrices(u))
            if B.shape[0]:
                worst = max(worst, float((B[:, None] @ Mi[None] - Mo[None] @ B[:, None]).abs().max()))
    assert worst < 1e-14, worst


def test_buffers_follow_to_empty_and_meta():
    with torch.device("meta"):
        lin = EquivariantLinear(Rep("1x1 + 1xreg", 5), Rep("1xreg + 1x2", 5))
    lin.to_empty(device="cpu")
    for key in lin._pairs:
        jj, ii = map(int, key.split("_"))
        assert torch.equal(getattr(lin, f"_basis_{key}"),
                           hom_basis(lin.in_rep.terms[ii][1], lin.out_rep.terms[jj][1], 5).float())


def test_buffers_stay_shared_after_share_memory():
    lin = EquivariantLinear(Rep("1x1 + 1xreg", 5), Rep("1xreg + 1x2", 5)).share_memory()
    assert all(b.is_shared() for b in lin.buffers())


# --------------------------------------------------------------------------------------------
# 4. further defects

def test_meta_device_inference():
    """Shape inference on the meta device crashed in the memo (``torch.autocast("meta")``)."""
    with torch.device("meta"):
        lin = EquivariantLinear(Rep("1x1 + 1xreg", 4), Rep("1xreg", 4)).eval()
        attn = RegularMultiheadAttention(2, 1, 4).eval()
        ln = RegularLayerNorm(2, 4).eval()
        with torch.no_grad():
            assert lin(torch.randn(3, 6)).shape == (3, 4)
            assert attn(torch.randn(2, 3, 8)).shape == (2, 3, 8)
            assert ln(torch.randn(3, 8)).shape == (3, 8)


def test_caches_survive_inference_mode():
    """Module-level caches (circulant index tables, DFT matrices, grid tables) and the
    memo were filled with inference tensors under ``torch.inference_mode()``; any later
    autograd use then raised 'Inference tensors cannot be saved for backward'."""
    for u, path in ((7, "dense"), (9, "fourier")):
        lin = RegularLinear(3, 5, u, path=path)
        with torch.inference_mode():
            lin(torch.randn(2, 3 * u))
        lin(torch.randn(2, 3 * u)).sum().backward()
        assert lin.weight.grad is not None
    frozen = RegularLinear(3, 5, 6).requires_grad_(False)  # memo used with grad enabled
    ln = RegularLayerNorm(3, 6).requires_grad_(False)
    with torch.inference_mode():
        frozen(torch.randn(2, 18))
        ln(torch.randn(2, 18))
    xg = torch.randn(2, 18, requires_grad=True)
    (frozen(xg).sum() + ln(xg).square().sum()).backward()
    assert xg.grad is not None
    with torch.inference_mode():
        rotate_tokens(torch.randn(25, 3), 5, 8, 1)
        align_all_tokens(torch.randn(8, 36, 2), 6, 8)
    xg = torch.randn(25, 3, requires_grad=True)
    rotate_tokens(xg, 5, 8, 1).sum().backward()
    xg = torch.randn(8, 36, 2, requires_grad=True)
    align_all_tokens(xg, 6, 8).sum().backward()


def test_memo_under_functorch_transforms():
    """``torch.func.vmap`` over stacked parameters (model ensembling) crashed in the memo
    key (``data_ptr`` of a batched tensor)."""
    lin = randomize(RegularLinear(2, 2, 4)).eval()
    params = {k: torch.stack([v, 2 * v]) for k, v in lin.named_parameters()}
    x = torch.randn(3, 8)
    with torch.no_grad():
        out = torch.func.vmap(lambda p, t: torch.func.functional_call(lin, p, (t,)), in_dims=(0, None))(params, x)
        ref = torch.stack([F.linear(x, lin.dense_weight() * s, lin.dense_bias() * s) for s in (1, 2)])
    torch.testing.assert_close(out, ref)
    lin.requires_grad_(False)
    jac = torch.func.jacrev(lin)(x[0])
    torch.testing.assert_close(jac, lin.dense_weight())


def test_path_attribute_is_validated():
    lin = EquivariantLinear(Rep("1x0 + 1xreg", 4), Rep("1xreg", 4))
    with pytest.raises(ValueError, match="path must be one of"):
        lin.path = "fourier"  # used to fail later with AttributeError: no 'weight'
    reg = RegularLinear(2, 2, 4)
    reg.path = "fourier"
    assert reg.path == "fourier"
    with pytest.raises(ValueError, match="path must be one of"):
        reg.path = "fft"


@pytest.mark.parametrize("make", [
    lambda: RegularLinear(0, 3, 4), lambda: RegularLinear(2, -1, 4), lambda: RegularLinear(2.5, 3, 4),
    lambda: RegularLinear(True, 3, 4), lambda: RegularLinear(2, 2, 0), lambda: RegularLinear(2, 2, 4.5),
    lambda: RegularLayerNorm(0, 4), lambda: RegularLayerNorm(-1, 4), lambda: RegularLayerNorm(2, 4, eps=-1.0),
    lambda: RegularLayerNorm(2, 4, eps=float("nan")),
    lambda: RegularAdaLayerNorm(0, 4, 3), lambda: RegularAdaLayerNorm(2, 4, 0),
    lambda: RegularMLP(2, 0, 2, 4), lambda: RegularMLP(2, 2, 2, 4, fn="gelu"),
    lambda: RegularMultiheadAttention(4, 0, 4), lambda: RegularMultiheadAttention(4, -2, 4),
    lambda: RegularMultiheadAttention(4, 2.5, 4), lambda: RegularMultiheadAttention(4, 2, 4, kv_fields=0),
    lambda: RegularMultiheadAttention(4, 2, 4, dropout=1.5), lambda: RegularMultiheadAttention(4, 2, 4, dropout=-0.1),
    lambda: RegularMultiheadAttention(0, 1, 4),
    lambda: InvariantQKAttention(2, 1, 4, 0), lambda: InvariantQKAttention(2, 0, 4, 3),
    lambda: InvariantQKAttention(2, 1, 4, 3, qk_dim=0), lambda: InvariantQKAttention(2, 1, 4, 3, dropout=2.0),
    lambda: GroupPool(0), lambda: GroupPool(-3), lambda: PointwiseNonlinearity(fn=None),
    lambda: EquivariantLinear(Rep("1xreg", 4), Rep("1xreg", 4), bias="yes"),
    lambda: Rep.regular(4, -1), lambda: Rep.trivial(4, 1.5), lambda: Rep.irrep(4, 3),
    lambda: Irrep("foo"), lambda: Irrep("rot", -1), lambda: Irrep("irrep", 1.5),
])
def test_bad_arguments_raise_value_error(make):
    with pytest.raises(ValueError):
        make()


def test_integer_action_is_exact_or_rejected():
    """``Rep.act`` cast cos(45 deg) to an integer dtype and returned zeros."""
    with pytest.raises(ValueError, match="floating"):
        Rep("1x1", 8).act(1, torch.tensor([1, 0]))
    # permutations and quarter turns are exact on integers
    assert torch.equal(Rep("1x1 + 1xreg", 4).act(1, torch.tensor([1, 0, 1, 2, 3, 4])), torch.tensor([0, 1, 4, 1, 2, 3]))


def test_check_equivariance_rejects_vacuous_checks():
    """``batch=0``, an empty ``x`` or ``elements=[]`` made any function 'pass'."""
    rin, rout = Rep("1xreg", 4), Rep("1xreg", 4)
    not_equivariant = lambda t: t * torch.arange(4.0)  # noqa: E731
    assert check_equivariance(not_equivariant, rin, rout).max_rel > 0.1
    for kwargs in (dict(batch=0), dict(x=torch.zeros(0, 4)), dict(elements=[]), dict(elements=[0.5])):
        with pytest.raises(ValueError):
            check_equivariance(not_equivariant, rin, rout, **kwargs)


def test_image_rotation_of_empty_batches():
    """``grid_sample`` rejects zero-size batches: resampled rotations of (0, C, H, W) crashed."""
    x = torch.zeros(0, 3, 8, 8)
    assert rotate_image(x, 1, 8).shape == x.shape
    assert rotate_all(x, 8).shape == (0, 8, 3, 8, 8)
    assert rotate_all(torch.zeros(2, 0, 8, 8), 6).shape == (2, 6, 0, 8, 8)
