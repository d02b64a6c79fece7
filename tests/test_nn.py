"""Transformer blocks on regular fields: equivariance for every g, several u, train and eval mode."""
import pytest
import torch

from cyclic import (
    GroupPool, InvariantQKAttention, PointwiseNonlinearity, RegularAdaLayerNorm, RegularLayerNorm,
    RegularMLP, RegularMultiheadAttention, Rep, check_equivariance, from_fields, to_fields,
)
from conftest import ORDERS


def seq_act(rep):
    """rho_reg(g) on every token of a (B, L, C*u) sequence."""
    return lambda g, x: rep.act(g, x)


def randomize(module):
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0, 0.3)
    return module


@pytest.mark.parametrize("u", ORDERS)
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_blocks_equivariant(u, mode):
    torch.manual_seed(0)
    C = 4
    rep = Rep.regular(u, C)
    x = rep.randn(3, 5)  # (B, L, C*u)
    ctx_rep = Rep.regular(u, 2)
    ctx = ctx_rep.randn(3, 7)
    inv_ctx = torch.randn(3, 6, 10)
    cond = torch.randn(3, 9)
    blocks = {
        "layernorm": randomize(RegularLayerNorm(C, u)),
        "adaln": lambda x, m=randomize(RegularAdaLayerNorm(C, u, 9)): m(x, cond),
        "gelu": PointwiseNonlinearity(),
        "mlp": RegularMLP(C, 8, C, u),
        "self_attn": RegularMultiheadAttention(C, 2, u),
        "self_attn_masked": lambda x, m=RegularMultiheadAttention(C, 4, u): m(
            x, attn_mask=torch.tril(torch.ones(5, 5, dtype=torch.bool))),
        # cross attention: the context rotates together with the queries
        "cross_attn": None,
        "inv_qk_attn": lambda x, m=randomize(InvariantQKAttention(C, 2, u, ctx_dim=10, qk_dim=6)): m(x, inv_ctx),
    }
    for name, f in blocks.items():
        if name == "cross_attn":
            continue
        if isinstance(f, torch.nn.Module):
            getattr(f, mode)()
        res = check_equivariance(f, seq_act(rep), seq_act(rep), x=x, u=u)
        assert res.max_rel < 1e-5, (name, u, res)

    attn = RegularMultiheadAttention(C, 2, u, kv_fields=2)
    getattr(attn, mode)()
    joint = lambda g, xc: (rep.act(g, xc[0]), ctx_rep.act(g, xc[1]))
    y = attn(x, ctx)
    for g in range(u):
        xg, cg = joint(g, (x, ctx))
        torch.testing.assert_close(attn(xg, cg), rep.act(g, y), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("u", ORDERS)
def test_group_pool_invariant(u):
    rep = Rep.regular(u, 3)
    for mode in ("mean", "max"):
        res = check_equivariance(GroupPool(u, mode), rep, Rep.trivial(u, 3), batch=5)
        assert res.max_abs < 1e-6


def test_layernorm_statistics_and_affine_per_field():
    ln = RegularLayerNorm(3, 4)
    assert ln.weight.shape == (3,) and ln.bias.shape == (3,)
    y = RegularLayerNorm(3, 4, affine=False)(torch.randn(10, 12) * 5 + 2)
    torch.testing.assert_close(y.mean(-1), torch.zeros(10), atol=1e-5, rtol=0)


def test_invariant_qk_attention_output_invariant():
    u = 8
    m = randomize(InvariantQKAttention(4, 2, u, ctx_dim=10))
    x = Rep.regular(u, 4).randn(2, 3)
    ctx = torch.randn(2, 6, 10)
    y = m(x, ctx)
    # scores invariant and V broadcast: the output is constant over the group axis
    f = to_fields(y, u)
    torch.testing.assert_close(f, f[..., :1].expand_as(f), atol=1e-5, rtol=1e-5)


def test_field_helpers_and_bad_inputs():
    x = torch.randn(2, 12)
    assert torch.equal(from_fields(to_fields(x, 4)), x)
    with pytest.raises(ValueError, match="not a whole number of regular fields"):
        to_fields(torch.zeros(2, 10), 4)
    with pytest.raises(ValueError, match="divisible by 3 heads"):
        RegularMultiheadAttention(4, 3, 8)
    with pytest.raises(ValueError, match="expected features of size 4 fields x u=8 = 32"):
        RegularMultiheadAttention(4, 2, 8)(torch.zeros(1, 2, 30))
    with pytest.raises(ValueError, match="GroupPool mode"):
        GroupPool(4, "median")
