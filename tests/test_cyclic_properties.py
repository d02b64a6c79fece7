"""Property-based tests of every public ``cyclic`` module over random representations.

Hypothesis draws the group order (1..16, odd and even), representations built from
trivial, real irreps (including the sign irrep ``u/2`` for even u), 2-D rotation blocks
``R_w`` and regular fields with random multiplicities, random leading shapes (none, one,
several) and the dtype (float32 / float64).  For each module:

* equivariance ``f(rho_in(g) x) = rho_out(g) f(x)`` at every g in C_u (float32 to 1e-5,
  float64 to 1e-12, relative to the output's scale);
* agreement of execution paths: ``path="dense"`` / ``"fourier"`` / ``"auto"``, autograd vs
  no-grad, memoised vs freshly built (bit-exact where the arithmetic is the same), the
  exported dense equivalents (``to_linear``, ``dense_weight``, ``dense_bias``);
* gradients: ``gradcheck`` in float64 on small instances, dense vs Fourier gradients;
* ``state_dict`` round trips into a freshly built module: identical outputs.

Reproducible (``derandomize=True``, no example database) and sized to run in about a
minute on two cores.
"""
import copy
import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import HealthCheck, given, settings, strategies as st

from cyclic import (
    EquivariantLinear, GroupPool, InvariantQKAttention, PointwiseNonlinearity, RegularAdaLayerNorm,
    RegularLayerNorm, RegularLinear, RegularMLP, RegularMultiheadAttention, Rep, to_fields,
)

SETTINGS = dict(deadline=None, derandomize=True, database=None, print_blob=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
TOL = {torch.float32: 1e-5, torch.float64: 1e-12}

orders = st.integers(1, 16)
dtypes = st.sampled_from([torch.float32, torch.float64])
leads = st.lists(st.integers(1, 3), min_size=0, max_size=3).map(tuple)
seq_leads = st.lists(st.integers(1, 2), min_size=0, max_size=2).map(tuple)


@st.composite
def reps(draw, u, max_terms=3, allow_empty=False):
    """A random direct sum of trivial, irreps rho_w (w <= u//2, the sign irrep for even u),
    R_w rotation blocks (any w) and regular fields."""
    tokens = ["0", "reg", "reg"] + [str(w) for w in range(1, u // 2 + 1)] + [f"R{w}" for w in range(0, u + 2)]
    n = draw(st.integers(0 if allow_empty else 1, max_terms))
    terms = [f"{draw(st.integers(1, 2))}x{draw(st.sampled_from(tokens))}" for _ in range(n)]
    return Rep(" + ".join(terms), u)


def seeded(seed):
    return torch.Generator().manual_seed(seed)


def randomize(m, seed, std=0.5):
    g = seeded(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float64) * std)
    return m


def randn(shape, dtype, seed):
    return torch.randn(shape, generator=seeded(seed), dtype=torch.float64).to(dtype)


def assert_equivariant(f, act_in, act_out, x, u, dtype, what=""):
    """max over g and entries of |f(g.x) - g.f(x)| <= tol * max |f(x)|."""
    with torch.no_grad():
        y = f(x)
        scale = float(y.abs().max()) if y.numel() else 0.0
        for g in range(u):
            err = f(act_in(g, x)) - act_out(g, y)
            err = float(err.abs().max()) if err.numel() else 0.0
            assert err <= TOL[dtype] * max(scale, 1e-30), (what, g, err, scale)


def assert_close(a, b, dtype, scale=None):
    tol = TOL[dtype] * (1.0 if scale is None else scale)
    torch.testing.assert_close(a, b, rtol=TOL[dtype], atol=tol)


def fresh(m):
    """The same module without any memo (a deep copy with the caches dropped)."""
    new = copy.deepcopy(m)
    for sub in new.modules():
        sub.__dict__.pop("_cache", None)
    return new


def reg_act(u):
    return lambda g, x: torch.roll(to_fields(x, u), g, dims=-1).flatten(-2)


# ----------------------------------------------------------------------------------- linear

@settings(max_examples=100, **SETTINGS)
@given(data=st.data(), u=orders, lead=leads, dtype=dtypes, bias=st.booleans(), seed=st.integers(0, 2 ** 16))
def test_equivariant_linear(data, u, lead, dtype, bias, seed):
    rin = data.draw(reps(u, allow_empty=True), label="in")
    rout = data.draw(reps(u, allow_empty=True), label="out")
    lin = randomize(EquivariantLinear(rin, rout, bias=bias), seed).to(dtype)
    x = randn((*lead, rin.dim), dtype, seed + 1)
    assert_equivariant(lin, rin.act, rout.act, x, u, dtype, f"{rin} -> {rout}")
    with torch.no_grad():
        y_nograd = lin(x)
        y_memo = lin(x)  # second call: from the memo
        W, b = lin.dense_weight(), lin.dense_bias()
        y_def = x @ W.T + (0 if b is None else b)
        y_export = lin.to_linear()(x)
    y_grad = lin(x)
    assert y_grad.shape == (*lead, rout.dim) and y_grad.dtype == dtype
    assert torch.equal(y_grad.detach(), y_nograd) and torch.equal(y_memo, y_nograd)
    scale = float(y_def.abs().max()) if y_def.numel() else 1.0
    assert_close(y_nograd, y_def, dtype, scale)
    assert_close(y_export, y_nograd, dtype, scale)
    # the dense weight commutes with the representation matrices
    Mi, Mo = rin.matrices(torch.float64), rout.matrices(torch.float64)
    Wd = W.double()
    if Wd.numel():
        assert float((Wd @ Mi - Mo @ Wd).abs().max()) <= TOL[dtype] * max(float(Wd.abs().max()), 1.0) * 10
    # state_dict round trip into a freshly built (differently initialised) layer
    other = EquivariantLinear(rin, rout, bias=bias).to(dtype)
    other.load_state_dict(lin.state_dict())
    with torch.no_grad():
        assert torch.equal(other(x), y_nograd)
        assert torch.equal(fresh(lin)(x), y_nograd)


@settings(max_examples=60, **SETTINGS)
@given(u=orders, ci=st.integers(1, 4), co=st.integers(1, 4), lead=leads, dtype=dtypes, seed=st.integers(0, 2 ** 16))
def test_regular_linear_paths(u, ci, co, lead, dtype, seed):
    dense = randomize(RegularLinear(ci, co, u, path="dense"), seed).to(dtype)
    fourier = RegularLinear(ci, co, u, path="fourier").to(dtype)
    auto = RegularLinear(ci, co, u).to(dtype)
    fourier.load_state_dict(dense.state_dict())
    auto.load_state_dict(dense.state_dict())
    x = randn((*lead, ci * u), dtype, seed + 1)
    rin, rout = Rep.regular(u, ci), Rep.regular(u, co)
    assert_equivariant(fourier, rin.act, rout.act, x, u, dtype, "fourier")
    assert_equivariant(dense, rin.act, rout.act, x, u, dtype, "dense")
    with torch.no_grad():
        yd, yf, ya = dense(x), fourier(x), auto(x)
        yf_memo = fourier(x)
    scale = float(yd.abs().max())
    assert_close(yf, yd, dtype, scale)
    assert torch.equal(ya, yf if auto._auto_fourier else yd)
    assert torch.equal(fourier(x).detach(), yf) and torch.equal(yf_memo, yf)
    # gradients of the two paths agree
    grads = []
    gy = randn((*lead, co * u), dtype, seed + 2)
    for m in (dense, fourier):
        xi = x.clone().requires_grad_(True)
        m.zero_grad()
        m(xi).backward(gy)
        grads.append((xi.grad, m.weight.grad, m.bias.grad))
    for a, b in zip(*grads):
        assert_close(b, a, dtype, float(a.abs().max()))
    # switching the path attribute gives the other path's function
    fourier.path = "dense"
    with torch.no_grad():
        assert torch.equal(fourier(x), yd)


@settings(max_examples=20, **SETTINGS)
@given(data=st.data(), u=st.integers(1, 8), seed=st.integers(0, 2 ** 16))
def test_linear_gradcheck(data, u, seed):
    rin = data.draw(reps(u, max_terms=2), label="in")
    rout = data.draw(reps(u, max_terms=2), label="out")
    lin = randomize(EquivariantLinear(rin, rout), seed).double()
    names = [n for n, _ in lin.named_parameters()]
    x = randn((2, rin.dim), torch.float64, seed + 1).requires_grad_(True)
    params = tuple(p.detach().clone().requires_grad_(True) for p in lin.parameters())

    def f(x, *ps):
        return torch.func.functional_call(lin, dict(zip(names, ps)), (x,))
    assert torch.autograd.gradcheck(f, (x, *params))
    for path in ("dense", "fourier"):
        reg = randomize(RegularLinear(2, 2, u, path=path), seed).double()
        xr = randn((2, 2 * u), torch.float64, seed + 2).requires_grad_(True)
        rn = [n for n, _ in reg.named_parameters()]
        rp = tuple(p.detach().clone().requires_grad_(True) for p in reg.parameters())
        assert torch.autograd.gradcheck(lambda x, *ps: torch.func.functional_call(reg, dict(zip(rn, ps)), (x,)),
                                        (xr, *rp))


# ------------------------------------------------------------------------------ layer norms

@settings(max_examples=50, **SETTINGS)
@given(u=orders, fields=st.integers(1, 4), lead=leads, dtype=dtypes, affine=st.booleans(), seed=st.integers(0, 2 ** 16))
def test_regular_layernorm(u, fields, lead, dtype, affine, seed):
    ln = RegularLayerNorm(fields, u, affine=affine).to(dtype)
    if affine:
        randomize(ln, seed)
    x = randn((*lead, fields * u), dtype, seed + 1) * 3 + 1
    rep = Rep.regular(u, fields)
    for mode in (True, False):
        ln.train(mode)
        assert_equivariant(ln, rep.act, rep.act, x, u, dtype, "layernorm")
    with torch.no_grad():
        y = ln(x)
        y_memo = ln(x)
        ref = F.layer_norm(x, (fields * u,), eps=ln.eps)
        if affine:
            ref = (ref.unflatten(-1, (fields, u)) * ln.weight[:, None] + ln.bias[:, None]).flatten(-2)
    assert torch.equal(y, y_memo)
    assert_close(y, ref, dtype, 10.0)
    assert_close(ln(x).detach(), y, dtype, 10.0)  # training kernel (unflattened) vs fused affine
    other = RegularLayerNorm(fields, u, affine=affine).to(dtype)
    other.load_state_dict(ln.state_dict())
    with torch.no_grad():
        assert torch.equal(other(x), y) and torch.equal(fresh(ln)(x), y)


@settings(max_examples=50, **SETTINGS)
@given(u=orders, fields=st.integers(1, 3), cond_dim=st.integers(1, 4), lead=seq_leads, L=st.integers(1, 3),
       dtype=dtypes, per_token=st.booleans(), seed=st.integers(0, 2 ** 16))
def test_regular_ada_layernorm(u, fields, cond_dim, lead, L, dtype, per_token, seed):
    m = randomize(RegularAdaLayerNorm(fields, u, cond_dim), seed).to(dtype)
    x = randn((*lead, L, fields * u), dtype, seed + 1)
    cond = randn((*lead, L, cond_dim) if per_token else (*lead, cond_dim), dtype, seed + 2)
    rep = Rep.regular(u, fields)
    assert_equivariant(lambda t: m(t, cond), rep.act, rep.act, x, u, dtype, "adaln")
    with torch.no_grad():
        y = m(x, cond)
        scale, shift = m.proj(F.silu(cond)).chunk(2, -1)
        if not per_token:
            scale, shift = scale[..., None, :], shift[..., None, :]
        ref = (F.layer_norm(x, (fields * u,), eps=m.norm.eps).unflatten(-1, (fields, u)) * (1 + scale[..., None])
               + shift[..., None]).flatten(-2)
    assert_close(y, ref, dtype, 10.0)
    assert torch.equal(m(x, cond).detach(), y)
    other = RegularAdaLayerNorm(fields, u, cond_dim).to(dtype)
    other.load_state_dict(m.state_dict())
    with torch.no_grad():
        assert torch.equal(other(x, cond), y)


# ------------------------------------------------------------------------------- MLP, pools

@settings(max_examples=40, **SETTINGS)
@given(u=orders, fi=st.integers(1, 3), fh=st.integers(1, 4), fo=st.integers(1, 3), lead=leads, dtype=dtypes,
       seed=st.integers(0, 2 ** 16))
def test_regular_mlp_pool_pointwise(u, fi, fh, fo, lead, dtype, seed):
    mlps = {p: RegularMLP(fi, fh, fo, u, path=p).to(dtype) for p in ("dense", "fourier", "auto")}
    randomize(mlps["dense"], seed)
    for p in ("fourier", "auto"):
        mlps[p].load_state_dict(mlps["dense"].state_dict())
    x = randn((*lead, fi * u), dtype, seed + 1)
    rin, rout = Rep.regular(u, fi), Rep.regular(u, fo)
    for p, m in mlps.items():
        assert_equivariant(m, rin.act, rout.act, x, u, dtype, f"mlp {p}")
    with torch.no_grad():
        yd = mlps["dense"](x)
        assert_close(mlps["fourier"](x), yd, dtype, float(yd.abs().max()))
        assert torch.equal(mlps["dense"](x), yd)
    assert torch.equal(mlps["dense"](x).detach(), yd)
    # pooling is invariant, pointwise nonlinearities equivariant
    triv = Rep.trivial(u, fi)
    for mode in ("mean", "max"):
        assert_equivariant(GroupPool(u, mode), rin.act, triv.act, x, u, dtype, f"pool {mode}")
    torch.testing.assert_close(GroupPool(u)(x), to_fields(x, u).mean(-1), rtol=0, atol=0)
    for fn in (F.gelu, F.relu, torch.tanh):
        assert_equivariant(PointwiseNonlinearity(fn), rin.act, rin.act, x, u, dtype, "pointwise")
    with torch.no_grad():
        ref = F.linear(F.gelu(F.linear(x, mlps["dense"].fc1.dense_weight(), mlps["dense"].fc1.dense_bias())),
                       mlps["dense"].fc2.dense_weight(), mlps["dense"].fc2.dense_bias())
    assert_close(yd, ref, dtype, float(ref.abs().max()))


# -------------------------------------------------------------------------------- attention

def reference_attention(x, ctx, q, k, v, out, heads, mask=None):
    """Head by head from the dense weights, one (L, D) sequence at a time."""
    lead = x.shape[:-2]
    xs, cs = x.reshape(-1, *x.shape[-2:]), ctx.reshape(-1, *ctx.shape[-2:])
    ys = []
    for xi, ci in zip(xs, cs):
        Q, K, V = (F.linear(t, m.dense_weight(), m.dense_bias()) for t, m in ((xi, q), (ci, k), (ci, v)))
        dq, dv = Q.shape[-1] // heads, V.shape[-1] // heads
        hs = []
        for h in range(heads):
            s = Q[:, h * dq:(h + 1) * dq] @ K[:, h * dq:(h + 1) * dq].T / math.sqrt(dq)
            if mask is not None:
                s = s.masked_fill(~mask, float("-inf"))
            hs.append(torch.softmax(s, -1) @ V[:, h * dv:(h + 1) * dv])
        ys.append(F.linear(torch.cat(hs, -1), out.dense_weight(), out.dense_bias()))
    return torch.stack(ys).reshape(*lead, *ys[0].shape)


@settings(max_examples=60, **SETTINGS)
@given(u=orders, heads=st.integers(1, 2), fph=st.integers(1, 2), kv=st.integers(1, 3), lead=seq_leads,
       L=st.integers(1, 4), S=st.integers(1, 4), dtype=dtypes, path=st.sampled_from(["dense", "fourier", "auto"]),
       masked=st.booleans(), seed=st.integers(0, 2 ** 16))
def test_regular_multihead_attention(u, heads, fph, kv, lead, L, S, dtype, path, masked, seed):
    fields = heads * fph
    attn = randomize(RegularMultiheadAttention(fields, heads, u, path=path), seed, std=0.3).to(dtype)
    cross = randomize(RegularMultiheadAttention(fields, heads, u, kv_fields=kv, path=path), seed + 1, std=0.3).to(dtype)
    x = randn((*lead, L, fields * u), dtype, seed + 2)
    ctx = randn((*lead, S, kv * u), dtype, seed + 3)
    mask = None
    if masked:
        mask = torch.rand(L, L, generator=seeded(seed)) > 0.4
        mask[:, 0] = True
    rep, crep = Rep.regular(u, fields), Rep.regular(u, kv)
    assert_equivariant(lambda t: attn(t, attn_mask=mask), rep.act, rep.act, x, u, dtype, "self")
    with torch.no_grad():  # cross attention: the context rotates together with the queries
        yc = cross(x, ctx)
        for g in range(u):
            err = cross(rep.act(g, x), crep.act(g, ctx)) - rep.act(g, yc)
            assert float(err.abs().max()) <= TOL[dtype] * float(yc.abs().max()), ("cross", g)
        y = attn(x, attn_mask=mask)
        y_memo = attn(x, attn_mask=mask)
        ref = reference_attention(x, x, attn.q, attn.k, attn.v, attn.out, heads, mask)
        ref_c = reference_attention(x, ctx, cross.q, cross.k, cross.v, cross.out, heads)
    assert torch.equal(y, y_memo)
    assert_close(y, ref, dtype, float(ref.abs().max()))
    assert_close(yc, ref_c, dtype, float(ref_c.abs().max()))
    assert_close(attn(x, attn_mask=mask).detach(), y, dtype, float(y.abs().max()))  # autograd path
    with torch.no_grad():
        assert_close(attn(x, x.clone(), attn_mask=mask), y, dtype, float(y.abs().max()))  # unfused projections
    other = RegularMultiheadAttention(fields, heads, u, path="dense").to(dtype)
    other.load_state_dict(attn.state_dict())
    with torch.no_grad():
        assert_close(other(x, attn_mask=mask), y, dtype, float(y.abs().max()))  # other path, same parameters
        assert torch.equal(fresh(attn)(x, attn_mask=mask), y)


@settings(max_examples=40, **SETTINGS)
@given(u=orders, heads=st.integers(1, 2), fph=st.integers(1, 2), qph=st.integers(1, 2), ctx_dim=st.integers(1, 4),
       lead=seq_leads, L=st.integers(1, 3), S=st.integers(1, 4), dtype=dtypes, seed=st.integers(0, 2 ** 16))
def test_invariant_qk_attention(u, heads, fph, qph, ctx_dim, lead, L, S, dtype, seed):
    fields = heads * fph
    m = randomize(InvariantQKAttention(fields, heads, u, ctx_dim, qk_dim=heads * qph), seed, std=0.3).to(dtype)
    x = randn((*lead, L, fields * u), dtype, seed + 1)
    ctx = randn((*lead, S, ctx_dim), dtype, seed + 2)
    rep = Rep.regular(u, fields)
    identity = lambda g, t: t  # noqa: E731  -- the output is invariant
    assert_equivariant(lambda t: m(t, ctx), rep.act, identity, x, u, dtype, "invariant qk")
    assert_equivariant(lambda t: m(t, ctx), rep.act, rep.act, x, u, dtype, "invariant qk (constant fields)")
    with torch.no_grad():
        y = m(x, ctx)
        ref = reference_attention(x, ctx, m.q, _Plain(m.k), m.v, m.out, heads)
    assert_close(y, ref, dtype, float(ref.abs().max()))
    f = to_fields(y, u)
    assert_close(f, f[..., :1].expand_as(f), dtype, float(f.abs().max()))
    other = InvariantQKAttention(fields, heads, u, ctx_dim, qk_dim=heads * qph).to(dtype)
    other.load_state_dict(m.state_dict())
    with torch.no_grad():
        assert torch.equal(other(x, ctx), y)


class _Plain:
    """dense_weight / dense_bias view of a plain nn.Linear (for reference_attention)."""

    def __init__(self, lin):
        self.lin = lin

    def dense_weight(self):
        return self.lin.weight

    def dense_bias(self):
        return self.lin.bias


# --------------------------------------------------------------------------------- gradcheck

@settings(max_examples=10, **SETTINGS)
@given(u=st.integers(1, 6), seed=st.integers(0, 2 ** 16))
def test_blocks_gradcheck(u, seed):
    torch.manual_seed(seed)
    ln = randomize(RegularLayerNorm(2, u), seed).double()
    ada = randomize(RegularAdaLayerNorm(2, u, 3), seed).double()
    attn = randomize(RegularMultiheadAttention(2, 2, u), seed, std=0.3).double()
    inv = randomize(InvariantQKAttention(2, 1, u, 3), seed, std=0.3).double()
    x = randn((2, 2 * u), torch.float64, seed + 1).requires_grad_(True)
    xs = randn((2, 2 * u), torch.float64, seed + 2).requires_grad_(True)  # a (L, D) sequence
    cond = randn((3,), torch.float64, seed + 3).requires_grad_(True)
    ctx = randn((2, 3), torch.float64, seed + 4).requires_grad_(True)
    assert torch.autograd.gradcheck(ln, (x,))
    assert torch.autograd.gradcheck(ada, (xs, cond))
    assert torch.autograd.gradcheck(attn, (xs,))
    assert torch.autograd.gradcheck(inv, (xs, ctx))
    names = [n for n, _ in attn.named_parameters()]
    ps = tuple(p.detach().clone().requires_grad_(True) for p in attn.parameters())
    assert torch.autograd.gradcheck(lambda *p: torch.func.functional_call(attn, dict(zip(names, p)), (xs.detach(),)), ps)


@pytest.mark.parametrize("u", [3, 8])
def test_properties_hold_after_dtype_round_trip(u):
    """float32 -> float64 -> float32 keeps every module's function (buffers re-derived)."""
    rin, rout = Rep(f"1x0 + 1x{u // 2} + 1xR1 + 1xreg", u), Rep("1xR2 + 2xreg + 1x1", u)
    lin = randomize(EquivariantLinear(rin, rout), 0)
    x = randn((3, rin.dim), torch.float32, 1)
    with torch.no_grad():
        y = lin(x)
        lin.double().float()
        assert torch.equal(lin(x), y)
        lin.double()
    assert_equivariant(lin, rin.act, rout.act, x.double(), u, torch.float64)
