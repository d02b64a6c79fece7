"""Fast execution paths of the regular -> regular layer and the blocks built on it:

* the block-circulant expansion (index_select forward, gather + sum backward) against
  the definition W[(o, j), (i, k)] = w[o, i, (j - k) mod u];
* the Fourier (irrep-basis) path against the dense path: same outputs, same gradients,
  equivariance for every g, odd and even u;
* the fused Q/K/V projection of self-attention and the fused-affine RegularLayerNorm
  against their unfused definitions.
No timing asserts (bench/bench_layers.py measures speed).
"""
import pytest
import torch
import torch.nn.functional as F

from cyclic import (
    EquivariantLinear, RegularLayerNorm, RegularLinear, RegularMLP, RegularMultiheadAttention, Rep,
    check_equivariance,
)
from cyclic.linear import _CirculantExpand, auto_path, circulant_expand, fixed_subspace_basis, fourier_regular_linear

FOURIER_ORDERS = [1, 2, 3, 4, 5, 6, 8, 16]


def reference_dense(w):
    """W[(o, j), (i, k)] = w[o, i, (j - k) mod u], written out with loops."""
    co, ci, u = w.shape
    W = torch.empty(co, u, ci, u, dtype=w.dtype)
    for j in range(u):
        for k in range(u):
            W[:, j, :, k] = w[:, :, (j - k) % u]
    return W.reshape(co * u, ci * u)


@pytest.mark.parametrize("u", FOURIER_ORDERS)
def test_circulant_expand_matches_definition_and_gradient(u):
    torch.manual_seed(u)
    w = torch.randn(3, 2, u, dtype=torch.float64, requires_grad=True)
    torch.testing.assert_close(circulant_expand(w), reference_dense(w.detach()), rtol=0, atol=0)
    G = torch.randn(3 * u, 2 * u, dtype=torch.float64)
    (g_fast,) = torch.autograd.grad(circulant_expand(w), w, G)
    (g_ref,) = torch.autograd.grad(reference_dense(w), w, G)  # autograd through the loops
    torch.testing.assert_close(g_fast, g_ref)
    assert torch.autograd.gradcheck(circulant_expand, (w,))
    # the custom autograd.Function (used from 2^17 entries of W on) on the same small case
    torch.testing.assert_close(_CirculantExpand.apply(w), reference_dense(w.detach()), rtol=0, atol=0)
    (g_custom,) = torch.autograd.grad(_CirculantExpand.apply(w), w, G)
    torch.testing.assert_close(g_custom, g_ref)
    assert torch.autograd.gradcheck(_CirculantExpand.apply, (w,))
    with torch.no_grad():  # the no-grad branch (plain index_select) agrees too
        torch.testing.assert_close(circulant_expand(w), reference_dense(w), rtol=0, atol=0)


def test_circulant_expand_large_layer_gradient():
    torch.manual_seed(0)
    lin = RegularLinear(40, 24, 16, path="dense")  # 24*16 x 40*16 = 245760 entries: custom backward
    assert lin.weight.numel() * 16 >= 1 << 17
    x = torch.randn(5, 640)
    g = torch.randn(5, 384)
    lin(x).backward(g)
    W = reference_dense(lin.weight.detach()).requires_grad_(True)
    F.linear(x, W).backward(g)
    (g_ref,) = torch.autograd.grad(reference_dense(lin.weight), lin.weight, W.grad)
    torch.testing.assert_close(lin.weight.grad, g_ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("u", [1, 2, 3, 4, 6])
def test_fixed_subspace_basis_matches_invariant_basis(u):
    for spec in ["3x0", "2xreg", f"1x0 + 2xreg + 1x{u // 2}", f"1xR{u} + 1xR1 + 2x0", "1xR0 + 1xreg", f"1x{u // 2} + 1xreg"]:
        rep = Rep(spec, u)
        ref = rep.invariant_basis()
        if ref.shape[0]:
            ref = ref / ref.abs().amax(dim=1, keepdim=True)
        torch.testing.assert_close(fixed_subspace_basis(rep), ref.reshape(-1, rep.dim), rtol=0, atol=1e-9)
        lin = EquivariantLinear(Rep("2x0 + 1xreg", u), rep)
        with torch.no_grad():
            if lin.bias is not None:
                lin.bias.normal_()
        res = check_equivariance(lin, Rep("2x0 + 1xreg", u), rep, batch=4)
        assert res.max_rel < 1e-5, (u, spec, res)


def pair(ci, co, u, dtype=torch.float64, seed=0):
    torch.manual_seed(seed)
    dense = RegularLinear(ci, co, u, path="dense").to(dtype)
    fourier = RegularLinear(ci, co, u, path="fourier").to(dtype)
    with torch.no_grad():
        dense.weight.normal_()
        dense.bias.normal_()
    fourier.load_state_dict(dense.state_dict())
    return dense, fourier


@pytest.mark.parametrize("u", FOURIER_ORDERS)
def test_fourier_path_equals_dense_path(u):
    dense, fourier = pair(3, 5, u)
    x = torch.randn(7, 3 * u, dtype=torch.float64)
    for mode in ("train", "eval"):
        dense.train(mode == "train"), fourier.train(mode == "train")
        torch.testing.assert_close(fourier(x), dense(x), rtol=1e-12, atol=1e-12)
        with torch.no_grad():  # memoised frequency-domain weights
            torch.testing.assert_close(fourier(x), dense(x), rtol=1e-12, atol=1e-12)
    # float32, leading dims, no bias, the functional form
    d32, f32 = (m.float() for m in pair(4, 2, u))
    x32 = torch.randn(2, 3, 4 * u)
    torch.testing.assert_close(f32(x32), d32(x32), rtol=1e-5, atol=1e-5)
    w = torch.randn(2, 4, u)
    torch.testing.assert_close(fourier_regular_linear(x32, w), F.linear(x32, circulant_expand(w)), rtol=1e-5, atol=1e-5)
    nb = RegularLinear(4, 2, u, bias=False, path="fourier")
    torch.testing.assert_close(nb(x32), F.linear(x32, nb.dense_weight()), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("u", FOURIER_ORDERS)
def test_fourier_path_equivariant_for_all_g(u):
    _, fourier = pair(3, 4, u, dtype=torch.float32, seed=u)
    rin, rout = Rep.regular(u, 3), Rep.regular(u, 4)
    for mode in ("train", "eval"):
        fourier.train(mode == "train")
        res = check_equivariance(fourier, rin, rout, batch=6)  # max over every g in C_u
        assert res.max_rel < 1e-5, (u, mode, res)
    x = rin.randn(5)
    with torch.no_grad():
        y = fourier(x)
        for g in range(u):
            torch.testing.assert_close(fourier(rin.act(g, x)), rout.act(g, y), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("u", FOURIER_ORDERS)
def test_fourier_path_gradients_match_dense(u):
    dense, fourier = pair(3, 4, u)
    x = torch.randn(6, 3 * u, dtype=torch.float64)
    g = torch.randn(6, 4 * u, dtype=torch.float64)
    grads = []
    for m in (dense, fourier):
        xi = x.clone().requires_grad_(True)
        m.zero_grad()
        m(xi).backward(g)
        grads.append((xi.grad, m.weight.grad, m.bias.grad))
    for a, b in zip(*grads):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)
    w = fourier.weight.detach().clone().requires_grad_(True)
    b = fourier.bias.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fourier_regular_linear, (x[:2].clone().requires_grad_(True), w, b))


def test_fourier_memo_follows_parameter_updates_and_state_dict_unchanged():
    dense, fourier = pair(4, 4, 8, dtype=torch.float32)
    assert list(fourier.state_dict()) == ["weight", "bias"] == list(dense.state_dict())
    x = torch.randn(3, 32)
    with torch.no_grad():
        y1 = fourier(x)
        fourier.weight.add_(0.5)  # in place, as an optimizer step
        y2 = fourier(x)
    assert not torch.allclose(y1, y2)
    torch.testing.assert_close(y2, fourier.to_linear()(x), rtol=1e-5, atol=1e-5)
    fourier.load_state_dict(dense.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(fourier(x), dense(x), rtol=1e-5, atol=1e-5)
    fourier.path = "dense"  # a plain attribute; the memo is keyed on the path
    with torch.no_grad():
        torch.testing.assert_close(fourier(x), dense(x), rtol=1e-6, atol=1e-6)


def test_fourier_empty_batch_autocast_and_compile():
    _, fourier = pair(4, 3, 8, dtype=torch.float32)
    assert fourier(torch.randn(0, 32)).shape == (0, 24)
    x = torch.randn(5, 32)
    ref = fourier(x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = fourier(x)
    assert torch.isfinite(y).all()
    torch.testing.assert_close(y.float(), ref, rtol=0.05, atol=0.1)
    compiled = torch.compile(fourier, backend="eager")
    xg = x.clone().requires_grad_(True)
    out = compiled(xg)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    out.sum().backward()
    assert fourier.weight.grad is not None and xg.grad is not None


def test_path_argument_and_auto_rule():
    with pytest.raises(ValueError, match="path must be one of"):
        RegularLinear(2, 2, 4, path="fft")
    with pytest.raises(ValueError, match="path must be one of"):
        EquivariantLinear(Rep("2x0 + 1xreg", 4), Rep("1xreg", 4), path="fourier")
    assert EquivariantLinear(Rep("2x0 + 1xreg", 4), Rep("1xreg", 4), path="dense").path == "dense"
    assert auto_path(4, 4, 4) == "dense"
    expected = {(2, 3, 8): "dense", (64, 64, 16): "fourier", (32, 64, 16): "fourier", (16, 256, 8): "dense",
                (64, 64, 8): "fourier", (128, 128, 4): "dense", (256, 256, 4): "fourier", (1024, 1024, 3): "dense"}
    for (ci, co, u), path in expected.items():
        assert auto_path(ci, co, u) == path, (ci, co, u)
        assert RegularLinear(ci, co, u)._auto_fourier == (path == "fourier")
    lin = RegularLinear(128, 128, 8)  # auto: fourier at this size, same function as dense
    x = torch.randn(3, 1024)
    torch.testing.assert_close(lin(x), F.linear(x, lin.dense_weight(), lin.dense_bias()), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("u", [1, 3, 4, 8])
@pytest.mark.parametrize("path", ["dense", "fourier"])
def test_fused_qkv_attention_matches_unfused(u, path):
    torch.manual_seed(u)
    attn = RegularMultiheadAttention(4, 2, u, path=path)
    with torch.no_grad():
        for p in attn.parameters():
            p.normal_(0, 0.3)
    x = Rep.regular(u, 4).randn(3, 5)

    def unfused(x):
        q, k, v = (F.linear(x, m.dense_weight(), m.dense_bias()).unflatten(-1, (2, 2 * u)).transpose(1, 2)
                   for m in (attn.q, attn.k, attn.v))
        y = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).flatten(-2)
        return F.linear(y, attn.out.dense_weight(), attn.out.dense_bias())

    ref = unfused(x)
    torch.testing.assert_close(attn(x), ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(attn(x, x), ref, rtol=1e-5, atol=1e-5)  # context is x: fused too
    torch.testing.assert_close(attn(x, x.clone()), ref, rtol=1e-5, atol=1e-5)  # separate projections
    attn.eval()
    with torch.no_grad():
        torch.testing.assert_close(attn(x), ref, rtol=1e-5, atol=1e-5)
        attn.k.weight.add_(0.1)  # memo of the fused weight follows each of q, k, v
        torch.testing.assert_close(attn(x), unfused(x), rtol=1e-5, atol=1e-5)
    # gradients reach every projection
    attn.train()
    attn(x).sum().backward()
    assert all(p.grad is not None for p in attn.parameters())
    assert sorted(attn.state_dict()) == sorted(f"{n}.{p}" for n in ("q", "k", "v", "out") for p in ("weight", "bias"))


@pytest.mark.parametrize("u", [1, 2, 5, 8])
def test_layernorm_fused_affine_matches_definition(u):
    torch.manual_seed(0)
    ln = RegularLayerNorm(3, u)
    with torch.no_grad():
        ln.weight.normal_()
        ln.bias.normal_()
    x = torch.randn(4, 2, 3 * u)
    ref = (F.layer_norm(x, (3 * u,)).unflatten(-1, (3, u)) * ln.weight[:, None] + ln.bias[:, None]).flatten(-2)
    torch.testing.assert_close(ln(x), ref)
    with torch.no_grad():
        torch.testing.assert_close(ln.eval()(x), ref)
        ln.weight.mul_(2)
        ref2 = (F.layer_norm(x, (3 * u,)).unflatten(-1, (3, u)) * ln.weight[:, None] + ln.bias[:, None]).flatten(-2)
        torch.testing.assert_close(ln(x), ref2)
    with pytest.raises(ValueError, match="expected features of size"):
        ln(torch.zeros(2, 3 * u + 1))
    # gradients (training path: affine parameters expanded as views) match the definition
    ln.train()
    xg = x.clone().requires_grad_(True)
    g = torch.randn_like(x)
    ln.zero_grad()
    ln(xg).backward(g)
    w, b = ln.weight.detach().clone().requires_grad_(True), ln.bias.detach().clone().requires_grad_(True)
    xr = x.clone().requires_grad_(True)
    ((F.layer_norm(xr, (3 * u,)).unflatten(-1, (3, u)) * w[:, None] + b[:, None]).flatten(-2)).backward(g)
    for a, r in ((xg.grad, xr.grad), (ln.weight.grad, w.grad), (ln.bias.grad, b.grad)):
        torch.testing.assert_close(a, r, rtol=1e-5, atol=1e-5)
    assert ln(x[0, 0]).shape == (3 * u,)  # a single token


@pytest.mark.parametrize("path", ["dense", "fourier"])
def test_mlp_paths_equivariant(path):
    u = 8
    mlp = RegularMLP(3, 6, 2, u, path=path)
    res = check_equivariance(mlp, Rep.regular(u, 3), Rep.regular(u, 2), batch=5)
    assert res.max_rel < 1e-5, res
