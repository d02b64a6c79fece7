"""Property tests of the exact building blocks for non-regular fields (issue 18, item 2):
cyclic.nonlin (norm / gated / Fourier nonlinearities), cyclic.norm (batch / layer norm),
cyclic.subgroup (restriction, quotient, induction, invariant pooling).

Every equivariance property is checked at *every* element of C_u, for odd and even
orders, on random direct sums of trivial, sign, 2-D irreps, ``R_w`` blocks and regular
fields (seeded generator), with random leading shapes; float64 to 1e-9 (relative to the
output's scale) and float32 spot checks to 1e-5.
"""
import copy
import math
import random

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from cyclic import (
    EquivariantBatchNorm, EquivariantLayerNorm, EquivariantLinear, FourierNonlinearity, GatedNonlinearity, GroupPool,
    GroupPooling, NormNonlinearity, RegularLayerNorm, Rep, fourier_sampling_matrix, induced_matrices,
    invariant_pool, quotient_matrices, quotient_rep, regular_to_irreps_basis, restrict, restrict_module,
)

ORDERS = [1, 2, 3, 4, 5, 6, 8]
SEEDS = [0, 1, 2]
LEADS = [(), (3,), (2, 5)]
TOL = {torch.float64: 1e-9, torch.float32: 1e-5}


def random_rep(u, seed, max_terms=4, kinds=("0", "sign", "irrep", "rot", "reg")):
    """A random direct sum of trivial, sign (even u), 2-D irreps, R_w blocks and regular fields."""
    rng = random.Random(seed * 1000 + u)
    tokens = []
    for k in kinds:
        if k == "0":
            tokens.append("0")
        elif k == "sign" and u % 2 == 0:
            tokens.append(str(u // 2))
        elif k == "irrep":
            tokens += [str(w) for w in range(1, (u - 1) // 2 + 1)]
        elif k == "rot":
            tokens += [f"R{w}" for w in range(0, u + 2)]
        elif k == "reg":
            tokens.append("reg")
    n = rng.randint(1, max_terms)
    return Rep(" + ".join(f"{rng.randint(1, 3)}x{rng.choice(tokens)}" for _ in range(n)), u)


def randn(shape, dtype=torch.float64, seed=0):
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(dtype)


def randomize(m, seed, std=0.5, positive=()):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in m.named_parameters():
            v = torch.randn(p.shape, generator=g, dtype=torch.float64) * std
            p.copy_((1 + v.abs()) if name in positive else v)
    return m


def equivariance_error(f, rin, rout, x):
    """max over g of |f(rho_in(g) x) - rho_out(g) f(x)|, relative to max(1, max |f(x)|)."""
    with torch.no_grad():
        y = f(x)
        scale = max(1.0, float(y.abs().max()) if y.numel() else 0.0)
        errs = [float((f(rin.act(g, x)) - rout.act(g, y)).abs().max()) if y.numel() else 0.0 for g in range(rin.u)]
    return max(errs) / scale


def assert_exact(f, rin, rout, lead=(2, 5), seed=0, dtype=torch.float64, what=""):
    x = randn((*lead, rin.dim), dtype, seed)
    err = equivariance_error(f.to(dtype), rin, rout, x)
    assert err <= TOL[dtype], (what, str(rin), str(rout), lead, dtype, err)
    return err


# ------------------------------------------------------------------------- nonlinearities

@pytest.mark.parametrize("u", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
def test_norm_nonlinearity_equivariant(u, seed):
    rep = random_rep(u, seed)
    for trivial, regular, fn in [("pointwise", "pointwise", F.relu), ("norm", "norm", torch.tanh),
                                 ("pointwise", "norm", F.gelu)]:
        m = randomize(NormNonlinearity(rep, fn=fn, trivial=trivial, regular=regular), seed)
        for lead in LEADS:
            assert_exact(m, rep, rep, lead, seed, what=(trivial, regular))
        res = m.check_equivariance()
        assert res and res.max_rel <= 1e-9
        assert_exact(m, rep, rep, (4,), seed, torch.float32)
        m.double()


def test_norm_nonlinearity_maths():
    u = 8
    rep = Rep("1x0 + 1x2 + 1x4 + 1xreg", u)  # trivial, 2-D, sign, regular
    m = NormNonlinearity(rep, fn=F.relu).double()
    with torch.no_grad():
        m.norm_bias.copy_(torch.tensor([-0.5, -1.0]))  # category order: sign field, plane field
        m.pointwise_bias.copy_(torch.tensor([0.25, -0.5]))  # trivial coordinate, regular field
    x = torch.tensor([-1.0, 3.0, 4.0, -2.0] + list(range(-4, 4)), dtype=torch.float64)
    y = m(x)
    assert y[0] == F.relu(torch.tensor(-1.0 + 0.25))
    torch.testing.assert_close(y[1:3], torch.tensor([3.0, 4.0], dtype=torch.float64) * (5 - 1) / 5)  # direction kept
    assert y[3] == -(2.0 - 0.5)  # sign field: sign(x) relu(|x| + b), an odd function
    torch.testing.assert_close(y[4:], F.relu(torch.arange(-4.0, 4.0, dtype=torch.float64) - 0.5))
    # safe at 0: zero output, finite gradient
    z = torch.zeros(rep.dim, dtype=torch.float64, requires_grad=True)
    out = NormNonlinearity(rep, fn=torch.tanh).double()(z)
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(z.grad).all() and float(out.detach()[1:4].abs().max()) == 0.0


@pytest.mark.parametrize("u", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
def test_gated_nonlinearity(u, seed):
    rep = random_rep(u, seed)
    for gates in ("nontrivial", "all"):
        m = GatedNonlinearity(rep, gates=gates)
        assert m.out_rep == rep and m.in_rep.dim == rep.dim + m.num_gates
        assert str(m.in_rep).startswith(str(rep))
        for lead in LEADS:
            assert_exact(m, m.in_rep, rep, lead, seed, what=gates)
        assert m.check_equivariance()
        assert_exact(m, m.in_rep, rep, (4,), seed, torch.float32)
        m.double()
    # the maths on one instance: gated field times sigmoid(gate), trivial field through relu
    rep = Rep("1x0 + 1xR1", u)
    m = GatedNonlinearity(rep)
    x = torch.tensor([-2.0, 3.0, 4.0, 0.5])
    torch.testing.assert_close(m(x), torch.tensor([0.0, 3.0 * torch.sigmoid(torch.tensor(0.5)),
                                                   4.0 * torch.sigmoid(torch.tensor(0.5))]))


def _band(u, seed, C):
    rng = random.Random(seed + 17 * u)
    freqs = sorted(rng.sample(range(u // 2 + 1), rng.randint(1, u // 2 + 1)))
    rng.shuffle(freqs)
    return Rep(" + ".join(f"{C}x{w}" for w in freqs), u)


@pytest.mark.parametrize("u", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
def test_fourier_nonlinearity_exact_for_multiples_of_u(u, seed):
    rep = _band(u, seed, C=1 + seed % 3)
    for N in (u, 2 * u, 3 * u):
        m = FourierNonlinearity(rep, N=N, fn=F.elu)
        assert m.exact
        for lead in LEADS:
            assert_exact(m, rep, rep, lead, seed, what=N)
        assert m.check_equivariance()
        assert_exact(m, rep, rep, (4,), seed, torch.float32)
        m.double()


@pytest.mark.parametrize("u", [2, 3, 4, 5, 6, 8])
def test_fourier_nonlinearity_n_equals_u_is_the_regular_rep(u):
    """With every frequency and N == u the samples are the regular field Q^T x, so the module
    is Q relu(Q^T x) -- a pointwise nonlinearity on regular fields seen in the irrep basis."""
    rep = Rep(" + ".join(f"1x{w}" for w in range(u // 2 + 1)), u)
    Q, irreps = regular_to_irreps_basis(u)
    assert irreps == rep
    torch.testing.assert_close(torch.tensor(fourier_sampling_matrix(rep, u)), Q.T, rtol=0, atol=1e-12)
    x = randn((6, rep.dim))
    torch.testing.assert_close(FourierNonlinearity(rep, N=u)(x), F.relu(x @ Q) @ Q.T, rtol=0, atol=1e-12)


def test_fourier_nonlinearity_not_a_multiple_is_approximate():
    rep = Rep("2x0 + 2x1 + 2x2", 8)
    m = FourierNonlinearity(rep, N=12)
    assert not m.exact
    err = m.check_equivariance().max_rel
    print(f"\nFourierNonlinearity C_8, N=12 (not a multiple of 8): max rel equivariance error {err:.3e}")
    assert 1e-6 < err < 0.5


def test_fourier_nonlinearity_vs_continuous_so2():
    """Error against the continuous ideal: sample the band-limited function densely (4096
    points, where the quadrature error is negligible), apply relu, project onto the band."""
    u, C = 8, 3
    rep = Rep(f"{C}x0 + {C}x1 + {C}x2", u)  # frequencies < u/2: the same functions as SO(2)
    x = randn((64, rep.dim), seed=3)
    ideal = FourierNonlinearity(rep, N=4096)(x)
    errs = {}
    for N in (8, 16, 32, 64, 128, 256):
        errs[N] = float((FourierNonlinearity(rep, N=N)(x) - ideal).norm() / ideal.norm())
    print("\nFourierNonlinearity relu, C_8 band {0,1,2}: relative L2 error vs continuous SO(2) ideal:",
          ", ".join(f"N={N}: {e:.2e}" for N, e in errs.items()))
    assert errs[8] < 0.5 and errs[256] < 2e-3 and errs[256] < errs[32] < errs[8]


# -------------------------------------------------------------------------- normalisation

@pytest.mark.parametrize("u", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
def test_batch_norm_equivariant_train_and_eval(u, seed):
    rep = random_rep(u, seed)
    bn = randomize(EquivariantBatchNorm(rep, momentum=0.3), seed, positive=("weight",)).double()
    for lead in [(6,), (2, 5)]:  # train mode: one g acting on the whole batch
        bn.train()
        assert_exact(bn, rep, rep, lead, seed, what="train")
    for step in range(3):  # move the running statistics away from their initial values
        bn(randn((16, rep.dim), seed=100 + step) * 3 + 1)
    assert int(bn.num_batches_tracked) > 3
    bn.eval()
    for lead in LEADS:
        assert_exact(bn, rep, rep, lead, seed, what="eval")
    assert bn.check_equivariance()
    bn.train()
    before = {k: v.clone() for k, v in bn.state_dict().items()}
    assert bn.check_equivariance(batch=8)  # runs on a copy: running stats untouched
    assert all(torch.equal(before[k], v) for k, v in bn.state_dict().items())
    bn.float().eval()
    assert_exact(bn, rep, rep, (4,), seed, torch.float32)


def test_batch_norm_statistics_and_eval_uses_running_stats():
    u = 6
    rep = Rep("2x0 + 1x1 + 1x3 + 2xreg + 1xR2", u)
    bn = EquivariantBatchNorm(rep, momentum=0.25, eps=1e-6, affine=False).double()
    x = randn((500, rep.dim), seed=5) * 2 + 0.5
    y = bn(x)
    # trivial coordinates: mean 0 variance 1; norm fields: mean square per component 1
    torch.testing.assert_close(y[:, :2].mean(0), torch.zeros(2, dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(y[:, :2].var(0, unbiased=False), torch.ones(2, dtype=torch.float64), atol=1e-5, rtol=0)
    for sl in (slice(2, 4), slice(4, 5), slice(17, 19)):  # rho_1, sign, R2
        assert abs(float(y[:, sl].pow(2).sum(-1).mean() / (sl.stop - sl.start)) - 1) < 1e-5
    # 2-D fields are not centred: the output is a scalar multiple of the input
    torch.testing.assert_close(y[:, 2:4] / x[:, 2:4], (y[:, 2:4] / x[:, 2:4])[:1].expand(500, 2))
    # running stats: (1 - m) * init + m * batch stat
    sq = x[:, 2:4].pow(2).mean(-1).mean()
    torch.testing.assert_close(bn.running_sq[1], 0.75 + 0.25 * sq)  # order: sign, rho_1, R2
    torch.testing.assert_close(bn.running_mean[:2], 0.25 * x[:, :2].mean(0))
    torch.testing.assert_close(bn.running_var[:2], 0.75 + 0.25 * x[:, :2].var(0, unbiased=True))
    # eval mode: the running statistics, not the batch's
    bn.eval()
    x2 = randn((3, rep.dim), seed=6)
    y2 = bn(x2)
    torch.testing.assert_close(y2[:, :2], (x2[:, :2] - bn.running_mean[:2]) / torch.sqrt(bn.running_var[:2] + 1e-6))
    torch.testing.assert_close(y2[:, 2:4], x2[:, 2:4] / torch.sqrt(bn.running_sq[1] + 1e-6))
    torch.testing.assert_close(y2[:, 4], x2[:, 4] / torch.sqrt(bn.running_sq[0] + 1e-6))
    r = x2[:, 5:17].unflatten(-1, (2, u))
    torch.testing.assert_close(y2[:, 5:17].unflatten(-1, (2, u)),
                               (r - bn.running_mean[2:, None]) / torch.sqrt(bn.running_var[2:, None] + 1e-6))
    assert torch.equal(bn(x2[1]), y2[1])  # a single sample works in eval mode


@pytest.mark.parametrize("u,spec", [(8, "2x1 + 1x4 + 3x3 + 1xR2 + 2x4"), (5, "3x1 + 2x2"), (6, "2x3 + 1xR1 + 1x1"),
                                     (2, "3x1")])
def test_batch_norm_norm_only_whole_tensor_path_equals_the_per_field_loop(u, spec):
    """A rep of sign / 2-D fields only takes one whole-tensor pass (``_norm_only``); it gives
    the per-category loop's outputs, running statistics and gradients (to float rounding), and
    is exact for every g in train and eval mode."""
    rep = Rep(spec, u)
    fast = randomize(EquivariantBatchNorm(rep, momentum=0.3), 2, positive=("weight",)).double()
    assert fast._norm_only
    loop = copy.deepcopy(fast)
    loop._norm_only = False
    for step in range(3):
        x = (randn((2, 9, rep.dim), seed=step) * 2 + 0.5).requires_grad_(True)
        xl = x.detach().clone().requires_grad_(True)
        y, yl = fast(x), loop(xl)
        torch.testing.assert_close(y, yl, rtol=1e-12, atol=1e-12)
        w = randn(y.shape, seed=50 + step)
        (y * w).sum().backward(), (yl * w).sum().backward()
        torch.testing.assert_close(x.grad, xl.grad, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(fast.weight.grad, loop.weight.grad, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(fast.running_sq, loop.running_sq, rtol=1e-12, atol=0)
    assert_exact(copy.deepcopy(fast), rep, rep, (6,), 0, what="train")  # a copy: it updates running_sq
    fast.eval(), loop.eval()
    x = randn((4, rep.dim), seed=9)
    torch.testing.assert_close(fast(x), loop(x), rtol=1e-12, atol=1e-12)
    for lead in LEADS:
        assert_exact(fast, rep, rep, lead, 0, what="eval")
    fast.float()
    torch.testing.assert_close(fast(x.float()), loop.float()(x.float()))


@pytest.mark.parametrize("u", [1, 3, 4, 8])
def test_batch_norm_matches_torch_on_regular_and_trivial(u):
    C = 3
    for rep, view in [(Rep.regular(u, C), lambda x: x.unflatten(-1, (C, u))), (Rep.trivial(u, C), lambda x: x)]:
        ours = randomize(EquivariantBatchNorm(rep, momentum=0.2), 1, positive=("weight",)).double()
        ref = nn.BatchNorm1d(C, momentum=0.2).double()
        ref.load_state_dict(ours.state_dict())  # same names and shapes
        for step in range(3):
            x = randn((7, rep.dim), seed=step) * 2 + 1
            torch.testing.assert_close(ours(x), ref(view(x)).flatten(1))
        for k, v in ref.state_dict().items():
            torch.testing.assert_close(ours.state_dict()[k], v)
        ours.eval(), ref.eval()
        x = randn((4, rep.dim), seed=9)
        torch.testing.assert_close(ours(x), ref(view(x)).flatten(1))


@pytest.mark.parametrize("u", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
def test_layer_norm_equivariant(u, seed):
    rep = random_rep(u, seed)
    for affine in (True, False):
        ln = EquivariantLayerNorm(rep, affine=affine)
        if affine:
            randomize(ln, seed)
        for lead in LEADS:
            assert_exact(ln, rep, rep, lead, seed, what=affine)
        assert ln.check_equivariance()
        assert_exact(ln, rep, rep, (4,), seed, torch.float32)
        ln.double()


@pytest.mark.parametrize("u", [1, 2, 5, 8])
def test_layer_norm_matches_regular_layer_norm_and_torch(u):
    C = 3
    ours = randomize(EquivariantLayerNorm(Rep.regular(u, C)), 2).double()
    ref = RegularLayerNorm(C, u).double()
    ref.load_state_dict(ours.state_dict())
    x = randn((2, 4, C * u), seed=u)
    torch.testing.assert_close(ours(x), ref(x), rtol=0, atol=1e-12)
    ours = randomize(EquivariantLayerNorm(Rep.trivial(u, 5)), 3).double()
    ref = nn.LayerNorm(5).double()
    ref.load_state_dict(ours.state_dict())
    x = randn((4, 5), seed=u)
    torch.testing.assert_close(ours(x), ref(x), rtol=0, atol=1e-12)
    # mixed rep: overall mean square after normalisation is 1 (no affine)
    rep = Rep("2x0 + 1xR1 + 1xreg", u)
    y = EquivariantLayerNorm(rep, eps=0.0, affine=False)(randn((10, rep.dim), seed=1))
    torch.testing.assert_close(y.pow(2).mean(-1), torch.ones(10, dtype=torch.float64))


# -------------------------------------------------------------------- subgroups, pooling

def divisors(u):
    return [d for d in range(1, u + 1) if u % d == 0]


@pytest.mark.parametrize("u", ORDERS + [12])
@pytest.mark.parametrize("seed", SEEDS)
def test_restrict_change_of_basis(u, seed):
    rep = random_rep(u, seed)
    M = rep.matrices(torch.float64)
    for d in divisors(u):
        rd, Q = restrict(rep, d)
        s = u // d
        assert rd.u == d and rd.dim == rep.dim and Q.shape == (rep.dim, rep.dim)
        torch.testing.assert_close(Q @ Q.T, torch.eye(rep.dim, dtype=torch.float64), rtol=0, atol=0)
        Md = rd.matrices(torch.float64)
        for h in range(d):
            torch.testing.assert_close(Md[h], Q @ M[h * s] @ Q.T, rtol=0, atol=1e-12)
        # only canonical irreps and regular fields of C_d come out
        assert all(b.kind in ("irrep", "reg") for _, b in rd.terms)


def test_restrict_examples():
    # 2-D irreps fold (k -> k mod d, d - k equivalent), split at 0 and d/2; sign irrep; regular
    assert str(restrict(Rep("1x3", 8), 4)[0]) == "1x1"
    reflection = torch.diag(torch.tensor([1.0, -1.0], dtype=torch.float64))  # Q = F = diag(1, -1)
    torch.testing.assert_close(restrict(Rep("1x3", 8), 4)[1], reflection)
    assert str(restrict(Rep("1x2", 8), 4)[0]) == "2x2"  # rho_2 of C_8 on C_4: R(pi h) = (-1)^h I
    assert str(restrict(Rep("1x2", 8), 2)[0]) == "2x0"
    assert str(restrict(Rep("1x3", 6), 2)[0]) == "1x1"  # sign of C_6 -> sign of C_2 (s = 3 odd)
    assert str(restrict(Rep("1x3", 6), 3)[0]) == "1x0"  # (s = 2 even)
    assert str(restrict(Rep("2xreg", 8), 2)[0]) == "8xreg"
    assert restrict(Rep("1xreg", 6), 6)[0] == Rep("1xreg", 6)
    with pytest.raises(ValueError, match="divides"):
        restrict(Rep("1x1", 8), 3)


@pytest.mark.parametrize("u", [4, 6, 8])
def test_restrict_module(u):
    rin, rout = random_rep(u, 1), random_rep(u, 2)
    lin = randomize(EquivariantLinear(rin, rout), 0).double()
    for d in divisors(u):
        rm = restrict_module(lin, d)
        assert rm.in_rep.u == d
        assert_exact(rm, rm.in_rep, rm.out_rep, (2, 3), 0)
        assert rm.check_equivariance()
        # the restricted module is the same function in the restricted basis
        _, Qi = restrict(rin, d)
        _, Qo = restrict(rout, d)
        x = randn((3, rin.dim))
        torch.testing.assert_close(rm(x @ Qi.T), lin(x) @ Qo.T)
    nl = restrict_module(NormNonlinearity(rin), 2)
    assert nl.check_equivariance()


@pytest.mark.parametrize("u", ORDERS + [12])
def test_quotient_and_induction(u):
    for d in divisors(u):
        s = u // d
        P = quotient_matrices(u, d)
        assert P.shape == (u, s, s)
        for g in range(u):
            for h in range(u):
                assert torch.equal(P[g] @ P[h], P[(g + h) % u])
        rep, Q = quotient_rep(u, d)
        assert rep.u == u and rep.dim == s
        M = rep.matrices(torch.float64)
        for g in range(u):
            torch.testing.assert_close(Q @ P[g] @ Q.T, M[g], rtol=0, atol=1e-12)
        if d == 1:
            assert torch.equal(P, Rep("1xreg", u).matrices(torch.float64))
        # Ind of the trivial rep is the quotient rep
        assert torch.equal(induced_matrices(Rep("1x0", d), u), P)
        # Ind of the regular rep of C_d is the regular rep of C_u in restrict's layout
        _, Qr = restrict(Rep("1xreg", u), d)
        Ir = induced_matrices(Rep("1xreg", d), u)
        Mr = Rep("1xreg", u).matrices(torch.float64)
        for g in range(u):
            torch.testing.assert_close(Ir[g], Qr @ Mr[g] @ Qr.T, rtol=0, atol=0)
        # a random rep of C_d: Ind is a homomorphism and Frobenius reciprocity holds
        sig = random_rep(d, u + d)
        I = induced_matrices(sig, u)
        for g in range(u):
            for h in range(u):
                torch.testing.assert_close(I[g] @ I[h], I[(g + h) % u], rtol=0, atol=1e-12)
        tau = random_rep(u, d + 7)
        chi_ind = torch.stack([I[g].trace() for g in range(u)])
        chi_tau = torch.stack([m.trace() for m in tau.matrices(torch.float64)])
        res_tau = torch.stack([tau.matrices(torch.float64)[h * s].trace() for h in range(d)])
        chi_sig = torch.stack([m.trace() for m in sig.matrices(torch.float64)])
        torch.testing.assert_close((chi_ind * chi_tau).mean(), (chi_sig * res_tau).mean(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("u", ORDERS)
@pytest.mark.parametrize("seed", SEEDS)
def test_group_pooling_invariant(u, seed):
    rep = random_rep(u, seed)
    for mode in ("max", "mean"):
        pool = GroupPooling(rep, mode)
        n_fields = sum(m for m, _ in rep.terms)
        assert pool.out_rep == Rep.trivial(u, n_fields)
        for lead in LEADS:
            assert_exact(pool, rep, pool.out_rep, lead, seed, what=mode)
            x = randn((*lead, rep.dim), seed=seed)
            assert torch.equal(invariant_pool(x, rep, mode), pool(x))
        assert pool.check_equivariance()
        assert_exact(pool, rep, pool.out_rep, (4,), seed, torch.float32)


def test_group_pooling_values_and_regular_reuse():
    u = 4
    x = torch.randn(3, 2 * u, dtype=torch.float64)
    for mode in ("max", "mean"):
        assert torch.equal(GroupPooling(Rep.regular(u, 2), mode)(x), GroupPool(u, mode)(x))
    rep = Rep("1x0 + 1x2 + 1x1 + 1xreg", u)  # trivial, sign, 2-D, regular
    x = torch.tensor([-1.5, -2.0, 3.0, 4.0, 1.0, 5.0, 2.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(GroupPooling(rep, "max")(x), torch.tensor([-1.5, 2.0, 5.0, 5.0], dtype=torch.float64))
    torch.testing.assert_close(GroupPooling(rep, "mean")(x)[-1], torch.tensor(2.0, dtype=torch.float64))


# ---------------------------------------------------------------------------- gradients

def test_gradcheck_float64():
    """Autograd through every block agrees with finite differences (float64, small)."""
    rep = Rep("1x0 + 1x1 + 1x2 + 1xreg + 1xR3", 4)
    mods = [randomize(NormNonlinearity(rep, fn=torch.tanh, trivial="norm"), 0),
            GatedNonlinearity(rep), FourierNonlinearity(Rep("2x0 + 2x1 + 2x2", 4), N=8, fn=torch.tanh),
            randomize(EquivariantBatchNorm(rep), 1, positive=("weight",)), randomize(EquivariantLayerNorm(rep), 2),
            GroupPooling(rep, "mean"), restrict_module(randomize(EquivariantLinear(rep, rep), 3), 2)]
    for m in mods:
        m.double()
        x = randn((3, m.in_rep.dim), seed=4).requires_grad_(True)
        assert torch.autograd.gradcheck(m, (x,)), type(m).__name__
        y = m(x)
        params = [p for p in m.parameters() if p.requires_grad]
        if params:
            grads = torch.autograd.grad(y.pow(2).sum(), params, allow_unused=True)
            assert all(g is None or torch.isfinite(g).all() for g in grads)


# ------------------------------------------------------------------------------- errors

def _modules(rep):
    return [NormNonlinearity(rep), GatedNonlinearity(rep), EquivariantBatchNorm(rep), EquivariantLayerNorm(rep),
            GroupPooling(rep), restrict_module(NormNonlinearity(rep), 2)]


def test_shape_and_type_errors():
    rep = Rep("1x0 + 1x1 + 1x2 + 1xreg", 4)
    mods = _modules(rep) + [FourierNonlinearity(Rep("1x0 + 1x1 + 1x2", 4), N=8)]
    for m in mods:
        name, dim = type(m).__name__, m.in_rep.dim
        with pytest.raises(ValueError, match=rf"{name}.*\(\.\.\., {dim}\).*got shape \(2, {dim + 1}\)"):
            m(torch.zeros(2, dim + 1))
        with pytest.raises(ValueError, match=name):
            m(torch.tensor(1.0))
        with pytest.raises(ValueError, match=name):
            m([0.0] * dim)
        with pytest.raises(ValueError, match="floating"):
            m(torch.zeros(2, dim, dtype=torch.long))
    with pytest.raises(ValueError, match="more than one sample"):
        EquivariantBatchNorm(rep).train()(torch.zeros(rep.dim))
    bad = [
        lambda: NormNonlinearity(rep, trivial="relu"), lambda: NormNonlinearity(rep, fn=3),
        lambda: NormNonlinearity("1x0", 4), lambda: GatedNonlinearity(rep, gates="some"),
        lambda: FourierNonlinearity(Rep("1x0 + 2x1", 4)), lambda: FourierNonlinearity(Rep("1xreg", 4)),
        lambda: FourierNonlinearity(Rep("1x0 + 1x1 + 1x2", 4), N=2),
        lambda: EquivariantBatchNorm(rep, momentum=1.5), lambda: EquivariantLayerNorm(rep, eps=-1.0),
        lambda: GroupPooling(rep, "sum"), lambda: quotient_matrices(8, 3), lambda: restrict_module(nn.Identity(), 2),
        lambda: induced_matrices(Rep("1x0", 3), 8),
    ]
    for make in bad:
        with pytest.raises(ValueError):
            make()


def test_float32_modules_on_float32_input():
    """Default-dtype modules (float32) on float32 input: the spot check the models will hit."""
    rep = Rep("2x0 + 1x1 + 1x4 + 1xR3 + 2xreg", 8)
    for m in _modules(rep) + [FourierNonlinearity(Rep("2x0 + 2x1 + 2x2 + 2x3", 8), N=16)]:
        m.eval()
        x = randn((5, m.in_rep.dim), torch.float32, 1)
        assert m(x).dtype == torch.float32
        err = equivariance_error(m, m.in_rep, m.out_rep, x)
        assert err <= 1e-5, (type(m).__name__, err)
        assert m.check_equivariance(dtype=torch.float32).max_rel <= 1e-5
        assert math.isfinite(err)


@pytest.mark.parametrize("u", [3, 4, 6, 8])
@pytest.mark.parametrize("spec", ["8xreg", "5x0", "3x1 + 1x0 + 2x1", "2x0 + 1x1 + 2xreg + 1xR2", "1xreg + 2x0 + 1xreg"])
def test_field_layout_views_and_concatenation_equal_the_gather(u, spec):
    """``FieldLayout.gather`` slices the categories that are one contiguous run (``span``) and
    ``FieldLayout.assemble`` concatenates tiling runs: both give exactly the tensors of the
    generic index gather / :func:`assemble`, for contiguous and interleaved layouts alike."""
    from cyclic._fields import CATEGORIES, FieldLayout, assemble
    rep = Rep(spec, u)
    lay = FieldLayout(rep)
    x = randn((3, 2, rep.dim), seed=u)
    parts = []
    for c in CATEGORIES:
        if not lay.count(c):
            continue
        idx = lay.index[c]
        ref = x[..., idx.reshape(-1)].unflatten(-1, tuple(idx.shape))
        assert torch.equal(lay.gather(x, c), ref)
        if c in lay.span:
            a, b = lay.span[c]
            assert torch.equal(idx.reshape(-1), torch.arange(a, b))
        parts.append((idx, 2.0 * ref.flatten(-2)))
    for order in (parts, parts[::-1]):
        assert torch.equal(lay.assemble(order, x), assemble(order, rep.dim, x))
    assert torch.equal(lay.assemble(parts, x), 2.0 * x)
