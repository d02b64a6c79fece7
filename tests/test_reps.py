"""Representations are homomorphisms into orthogonal matrices; the real DFT block-diagonalises rho_reg."""
import pytest
import torch

from cyclic import CyclicGroup, Rep, regular_to_irreps_basis
from conftest import ORDERS


def specs(u):
    out = ["1x0", "1xreg", "3x0 + 2xreg", "1xR1 + 3x0", "2xR2 + 1xreg + 1x0"]
    out += [f"1x{w}" for w in range(u // 2 + 1)]
    out.append(" + ".join(f"{w + 1}x{w}" for w in range(u // 2 + 1)) + " + 2xreg")
    return out


@pytest.mark.parametrize("u", ORDERS)
def test_homomorphism_and_orthogonality(u):
    for spec in specs(u):
        rep = Rep(spec, u)
        M = rep.matrices(torch.float64)
        assert M.shape == (u, rep.dim, rep.dim)
        eye = torch.eye(rep.dim, dtype=torch.float64)
        torch.testing.assert_close(M[0], eye)
        for g in range(u):
            torch.testing.assert_close(M[g] @ M[g].T, eye, atol=1e-12, rtol=0)
            for h in range(u):
                torch.testing.assert_close(M[g] @ M[h], M[(g + h) % u], atol=1e-12, rtol=0)


@pytest.mark.parametrize("u", ORDERS)
def test_act_matches_matrix(u):
    rep = Rep("2x0 + 1xR1 + 3xreg" + (" + 1x1" if u > 1 else ""), u)
    x = rep.randn(7, dtype=torch.float64)
    for g in range(u):
        torch.testing.assert_close(rep.act(g, x), x @ rep.matrix(g, torch.float64).T, atol=1e-12, rtol=0)


def test_regular_is_cyclic_shift_as_in_paper():
    # paper: rho_reg(r^m) x = (x_{u-m+1}, ..., x_u, x_1, ..., x_{u-m})
    rep = Rep("1xreg", 5)
    x = torch.arange(1.0, 6.0)
    assert rep.act(2, x).tolist() == [4.0, 5.0, 1.0, 2.0, 3.0]


def test_irrep_dimensions():
    assert Rep("1x0", 8).dim == 1 and Rep("1x4", 8).dim == 1 and Rep("1x3", 8).dim == 2
    assert Rep("1x1", 2).dim == 1 and Rep("1xR1", 2).dim == 2
    assert Rep("1x1", 5).dim == 2 and Rep("1x2", 5).dim == 2
    # the sign rep of an even group
    torch.testing.assert_close(Rep("1x2", 4).matrices()[:, 0, 0], torch.tensor([1.0, -1.0, 1.0, -1.0]))


@pytest.mark.parametrize("u", ORDERS)
def test_real_dft_block_diagonalises_regular(u):
    Q, irreps = regular_to_irreps_basis(u)
    torch.testing.assert_close(Q @ Q.T, torch.eye(u, dtype=torch.float64), atol=1e-12, rtol=0)
    reg = Rep("1xreg", u).matrices(torch.float64)
    target = irreps.matrices(torch.float64)
    for g in range(u):
        torch.testing.assert_close(Q @ reg[g] @ Q.T, target[g], atol=1e-12, rtol=0)
    assert irreps.dim == u
    assert Rep("1xreg", u).multiplicities() == {w: 1 for w in range(u // 2 + 1)}


def test_spec_round_trip_and_add():
    rep = Rep("3x0+2x1 + 1xR2+ 4xreg", 8)
    assert str(rep) == "3x0 + 2x1 + 1xR2 + 4xreg"
    assert Rep(str(rep), 8) == rep and hash(Rep(str(rep), 8)) == hash(rep)
    both = Rep("1x0", 4) + Rep("2xreg", 4)
    assert str(both) == "1x0 + 2xreg" and both.dim == 9
    assert [s.stop - s.start for s in rep.slices()] == [3, 4, 2, 32]


def test_invariant_basis():
    rep = Rep("2x0 + 1x1 + 2xreg", 4)
    B = rep.invariant_basis()
    assert B.shape == (4, rep.dim)  # 2 trivial + one constant per regular field
    M = rep.matrices(torch.float64)
    for g in range(4):
        torch.testing.assert_close(B @ M[g].T, B, atol=1e-12, rtol=0)


@pytest.mark.parametrize(
    "spec,u,msg",
    [
        ("1x5", 8, "0 <= w <= u//2"),
        ("2xfoo", 4, "cannot parse"),
        ("x", 4, "cannot parse"),
    ],
)
def test_bad_specs(spec, u, msg):
    with pytest.raises(ValueError, match=msg):
        Rep(spec, u)


@pytest.mark.parametrize("u", [0, -3, 2.5, "4", True])
def test_bad_group_order(u):
    with pytest.raises(ValueError, match="group order"):
        Rep("1xreg", u)
    with pytest.raises(ValueError, match="group order"):
        CyclicGroup(u)


def test_wrong_feature_dim_and_mixed_groups():
    rep = Rep("2xreg", 4)
    with pytest.raises(ValueError, match="expected last axis of size 8, got shape"):
        rep.act(1, torch.zeros(3, 7))
    with pytest.raises(ValueError, match="different groups"):
        Rep("1x0", 4) + Rep("1x0", 8)
    with pytest.raises(ValueError, match="group element"):
        rep.act(0.5, torch.zeros(8))


def test_group_basics():
    G = CyclicGroup(6)
    assert [G.compose(g, G.inverse(g)) for g in G.elements()] == [0] * 6
    assert G.degrees(1) == 60.0 and len(G) == 6
