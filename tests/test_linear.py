"""Equivariant linear maps: exact equivariance for every g, minimal parameter count, export, compile."""
import pytest
import torch
from torch import nn

from cyclic import EquivariantLinear, RegularLinear, Rep, check_equivariance
from conftest import ORDERS


def hom_dim(a: Rep, b: Rep) -> int:
    """dim Hom_G(a, b) = sum_w m_a(w) m_b(w) dim End(rho_w) (End is 1-D for real 1-D irreps, 2-D otherwise)."""
    ma, mb, u = a.multiplicities(), b.multiplicities(), a.u
    return sum(ma[w] * mb[w] * (1 if (w == 0 or 2 * w == u) else 2) for w in ma)


def pairs(u):
    irr = " + ".join(f"1x{w}" for w in range(u // 2 + 1))
    return [
        ("2xreg", "3xreg"),
        ("3x0", "2xreg"),  # broadcast
        ("2xreg", "3x0"),  # pool
        (irr, "2xreg"),  # irreps -> regular through the change of basis
        ("2xreg", irr),
        ("1xR1 + 2x0", "3xreg"),  # the action/state reps of the sim
        ("2x0 + 1xreg + 1xR1", "1xR1 + 1xreg + 2x0"),
        ("1xR2 + 1xR1", "1xR1 + 1xR2"),
    ]


@pytest.mark.parametrize("u", ORDERS)
def test_equivariance_all_pairs(u):
    torch.manual_seed(u)
    for a, b in pairs(u):
        rin, rout = Rep(a, u), Rep(b, u)
        lin = EquivariantLinear(rin, rout)
        with torch.no_grad():  # non-trivial bias so its equivariance is tested too
            if lin.bias is not None:
                lin.bias.normal_()
        for mode in ("train", "eval"):
            getattr(lin, mode)()
            res = check_equivariance(lin, rin, rout, batch=6)
            assert res.max_rel < 1e-5, (u, a, b, mode, res)
        dense = lin.to_linear()
        assert type(dense) is nn.Linear
        res = check_equivariance(dense, rin, rout, batch=6)
        assert res.max_rel < 1e-5, (u, a, b, "exported", res)
        x = rin.randn(3)
        torch.testing.assert_close(dense(x), lin(x))


@pytest.mark.parametrize("u", ORDERS)
def test_minimal_parameter_count(u):
    for a, b in pairs(u):
        rin, rout = Rep(a, u), Rep(b, u)
        lin = EquivariantLinear(rin, rout, bias=False)
        assert lin.num_free_parameters() == hom_dim(rin, rout), (u, a, b)
        # and the parametrisation is injective: the dense weights of the basis are independent
        W = torch.stack([EquivariantLinear(rin, rout, bias=False).dense_weight().flatten() for _ in range(lin.num_free_parameters() + 2)])
        assert torch.linalg.matrix_rank(W.double(), atol=1e-5).item() == lin.num_free_parameters()


def test_regular_param_layout_is_block_circulant():
    u, ci, co = 8, 24, 48
    lin = RegularLinear(ci, co, u)
    assert lin.weight.shape == (co, ci, u) and lin.bias.shape == (co,)
    assert lin.num_free_parameters() == co * ci * u + co
    W = lin.dense_weight().detach().reshape(co, u, ci, u)
    for j in range(u):
        for k in range(u):
            torch.testing.assert_close(W[:, j, :, k], lin.weight.detach()[:, :, (j - k) % u])
    b = lin.dense_bias().detach().reshape(co, u)
    assert torch.equal(b, lin.bias.detach()[:, None].expand(co, u))


def test_state_dict_same_in_train_and_eval():
    lin = EquivariantLinear(Rep("2x0 + 1xreg", 4), Rep("1xR1 + 2xreg", 4))
    keys_train = list(lin.train().state_dict())
    keys_eval = list(lin.eval().state_dict())
    assert keys_train == keys_eval
    assert not any(k.startswith("_") for k in keys_train)
    lin2 = EquivariantLinear(Rep("2x0 + 1xreg", 4), Rep("1xR1 + 2xreg", 4))
    lin2.load_state_dict(lin.state_dict())
    x = torch.randn(3, lin.in_features)
    torch.testing.assert_close(lin2(x), lin(x))


def test_init_scale_matches_dense_linear():
    torch.manual_seed(0)
    x = torch.randn(4096, 32 * 8)
    y_eq = RegularLinear(32, 32, 8, bias=False)(x).std().item()
    y_dense = nn.Linear(256, 256, bias=False)(x).std().item()
    assert 0.7 < y_eq / y_dense < 1.4
    mixed = EquivariantLinear(Rep("64x0 + 8xreg", 8), Rep("4xreg + 16x1", 8), bias=False)
    y_mixed = mixed(torch.randn(4096, mixed.in_features)).std().item()
    assert 0.5 < y_mixed / y_dense < 2.0


def test_bad_inputs():
    with pytest.raises(ValueError, match="mismatched group orders"):
        EquivariantLinear(Rep("1xreg", 4), Rep("1xreg", 8))
    lin = RegularLinear(2, 2, 4)
    with pytest.raises(ValueError, match="expected input with last axis 8"):
        lin(torch.zeros(3, 7))
    with pytest.raises(ValueError, match="must be cyclic.Rep"):
        EquivariantLinear("1xreg", Rep("1xreg", 4))


def test_torch_export():
    lin = EquivariantLinear(Rep("2x0 + 2xreg", 4), Rep("1xR1 + 3xreg", 4))
    x = torch.randn(5, lin.in_features)
    ep = torch.export.export(lin, (x,))
    torch.testing.assert_close(ep.module()(x), lin(x))


def test_torch_compile():
    lin = RegularLinear(3, 4, 8)
    x = torch.randn(5, 24, requires_grad=True)
    compiled = torch.compile(lin, backend="eager")  # graph capture without a C++ toolchain in CI
    y = compiled(x)
    torch.testing.assert_close(y, lin(x))
    y.sum().backward()
    assert lin.weight.grad is not None and x.grad is not None


@pytest.mark.slow
def test_torch_compile_inductor():
    lin = EquivariantLinear(Rep("2x0 + 2xreg", 4), Rep("1xR1 + 3xreg", 4))
    x = torch.randn(5, lin.in_features)
    torch.testing.assert_close(torch.compile(lin)(x), lin(x))


def test_inference_cache_follows_parameter_updates():
    lin = EquivariantLinear(Rep("1x0 + 2xreg", 4), Rep("3xreg", 4))
    x = torch.randn(3, lin.in_features)
    with torch.no_grad():
        y1 = lin(x)
        for p in lin.parameters():
            p.add_(0.5)  # in-place update, as an optimizer step does
        y2 = lin(x)
    assert not torch.allclose(y1, y2)
    torch.testing.assert_close(y2, lin.to_linear()(x))
    sd = {k: v + 1 for k, v in lin.state_dict().items()}
    lin.load_state_dict(sd)
    with torch.no_grad():
        torch.testing.assert_close(lin(x), lin.to_linear()(x))
