"""Issue 18 item 1: every module speaks representations.

Every regular-field module (and EquivariantLinear / RegularLinear) is built from its
representation(s), exposes ``in_rep`` / ``out_rep``, checks the last axis at call time, has
``check_equivariance()``; the legacy integer constructors build the very same module (same
parameters for the same seed, same outputs); ``cyclic.compose`` checks ``out_rep == in_rep``
where a chain is built; the regular block is a ``Block``, not an irrep (``Irrep`` an alias).
"""
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import cyclic
from cyclic import (
    Block, EquivariantLinear, GroupPool, InvariantQKAttention, Irrep, PointwiseNonlinearity, RegularAdaLayerNorm,
    RegularLayerNorm, RegularLinear, RegularMLP, RegularMultiheadAttention, Rep, Sequential, compose,
)

ORDERS = (1, 2, 3, 5, 8)


def randomize(module, seed=0):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    return module


def typed_modules(u):
    """name -> (module built rep-first, expected in_rep, expected out_rep, needs a token axis)."""
    R = lambda c: Rep.regular(u, c)  # noqa: E731
    T = lambda c: Rep.trivial(u, c)  # noqa: E731
    return {
        "layernorm": (RegularLayerNorm.from_rep(R(3)), R(3), R(3), False),
        "layernorm_ctor": (RegularLayerNorm(R(3), eps=1e-6, affine=False), R(3), R(3), False),
        "adaln": (RegularAdaLayerNorm.from_rep(R(3), T(5)), R(3), R(3), True),
        "pointwise": (PointwiseNonlinearity.from_rep(R(3), F.silu), R(3), R(3), False),
        "pointwise_mixed": (PointwiseNonlinearity(Rep("2x0 + 2xreg", u), torch.relu), Rep("2x0 + 2xreg", u),
                            Rep("2x0 + 2xreg", u), False),
        "mlp": (RegularMLP.from_rep(R(3), R(6), R(2)), R(3), R(2), False),
        "mlp_ctor": (RegularMLP(R(3), R(4)), R(3), R(3), False),
        "self_attn": (RegularMultiheadAttention.from_rep(R(4), 2), R(4), R(4), True),
        "cross_attn": (RegularMultiheadAttention.from_rep(R(4), 2, R(2)), R(4), R(4), True),
        "inv_qk_attn": (InvariantQKAttention.from_rep(R(4), 2, T(5), qk_dim=6), R(4), R(4), True),
        "pool_mean": (GroupPool.from_rep(R(3)), R(3), T(3), False),
        "pool_max": (GroupPool(R(3), "max"), R(3), T(3), False),
        "regular_linear": (RegularLinear(R(3), R(2)), R(3), R(2), False),
        "equivariant_linear": (EquivariantLinear(Rep("1xR1 + 2x0 + 1xreg", u), Rep("1x0 + 2xreg", u)),
                               Rep("1xR1 + 2x0 + 1xreg", u), Rep("1x0 + 2xreg", u), False),
    }


# ---------------------------------------------------------------------------------- naming
def test_regular_block_is_a_block_not_an_irrep():
    assert Irrep is Block  # the historic name is an alias: isinstance / equality unchanged
    for u in ORDERS:
        blk = Rep("1xreg", u).terms[0][1]
        assert type(blk) is Block and isinstance(blk, Irrep) and blk == Irrep("reg") == Block.regular()
        assert hash(blk) == hash(Irrep("reg"))
        assert blk.is_irreducible(u) == (u == 1)
        assert all(Block.irrep(w).is_irreducible(u) for w in range(u // 2 + 1))
        assert Rep("1xreg", u).multiplicities() == {w: 1 for w in range(u // 2 + 1)}
    assert not Block.rot(2).is_irreducible(4) and Block.rot(1).is_irreducible(8) and not Block.rot(1).is_irreducible(2)
    assert repr(Block.regular()) == "Block(kind='reg', w=0)"
    with pytest.raises(ValueError, match="Block kind"):
        Block("regular")
    assert "Block" in cyclic.__all__ and "Irrep" in cyclic.__all__


# ---------------------------------------------------------------------- reps and contracts
@pytest.mark.parametrize("u", ORDERS)
def test_rep_first_modules_expose_reps_and_pass_check_equivariance(u):
    for name, (m, rin, rout, _) in typed_modules(u).items():
        assert m.in_rep == rin and m.out_rep == rout and m.u == u, name
        randomize(m)
        for mode in ("train", "eval"):
            getattr(m, mode)()
            res = m.check_equivariance()
            assert res and res.max_rel < 1e-9 and len(res.per_element) == u, (name, mode, res)
            assert m.training == (mode == "train")  # the check ran on a copy


def test_check_equivariance_catches_a_broken_module():
    class Broken(cyclic._fields.RepModule):  # scales the group axis unevenly: not equivariant
        def __init__(self, u):
            super().__init__()
            self._set_reps(Rep.regular(u, 2), Rep.regular(u, 2))

        def forward(self, x):
            return x * torch.arange(1, x.shape[-1] + 1, dtype=x.dtype)

    res = Broken(4).check_equivariance()
    assert not res and res.max_rel > 0.1
    assert Broken(1).check_equivariance()  # C_1: every map is equivariant


@pytest.mark.parametrize("u", ORDERS)
def test_legacy_constructors_expose_the_same_reps(u):
    R = lambda c: Rep.regular(u, c)  # noqa: E731
    assert RegularLayerNorm(3, u).in_rep == R(3)
    ada = RegularAdaLayerNorm(3, u, 5)
    assert ada.in_rep == ada.out_rep == R(3) and ada.cond_rep == Rep.trivial(u, 5)
    mlp = RegularMLP(3, 6, 2, u)
    assert (mlp.in_rep, mlp.hidden_rep, mlp.out_rep) == (R(3), R(6), R(2)) and mlp.act.in_rep == R(6)
    mha = RegularMultiheadAttention(4, 2, u, kv_fields=2)
    assert mha.in_rep == mha.out_rep == R(4) and mha.context_rep == R(2)
    iqk = InvariantQKAttention(4, 2, u, ctx_dim=5)
    assert iqk.in_rep == R(4) and iqk.context_rep == Rep.trivial(u, 5)
    assert RegularLinear(3, 2, u).in_rep == R(3)
    # the two rep-agnostic legacy forms: no reps, any width, and no check to run
    for m in (PointwiseNonlinearity(), GroupPool(u)):
        assert m.in_rep is None and m.out_rep is None
        assert m(torch.randn(2, 3 * u)).shape[-1] in (3 * u, 3) and m(torch.randn(5 * u)).shape[-1] in (5 * u, 5)
        with pytest.raises(ValueError, match="from_rep"):
            m.check_equivariance()


# --------------------------------------------------------- old and new constructors agree
def _pairs(u):
    R = lambda c: Rep.regular(u, c)  # noqa: E731
    T = lambda c: Rep.trivial(u, c)  # noqa: E731
    return {
        "layernorm": (lambda: RegularLayerNorm(3, u, 1e-6), lambda: RegularLayerNorm(R(3), eps=1e-6),
                      lambda: RegularLayerNorm(R(3), u, eps=1e-6)),
        "adaln": (lambda: RegularAdaLayerNorm(3, u, 5), lambda: RegularAdaLayerNorm.from_rep(R(3), 5),
                  lambda: RegularAdaLayerNorm(R(3), cond_dim=T(5))),
        "pointwise": (lambda: PointwiseNonlinearity(F.silu), lambda: PointwiseNonlinearity.from_rep(R(3), F.silu),
                      lambda: PointwiseNonlinearity(R(3), F.silu)),
        "mlp": (lambda: RegularMLP(3, 6, 2, u), lambda: RegularMLP.from_rep(R(3), R(6), R(2)),
                lambda: RegularMLP(R(3), R(6), R(2))),
        "self_attn": (lambda: RegularMultiheadAttention(4, 2, u), lambda: RegularMultiheadAttention.from_rep(R(4), 2),
                      lambda: RegularMultiheadAttention(R(4), 2)),
        "cross_attn": (lambda: RegularMultiheadAttention(4, 2, u, kv_fields=2),
                       lambda: RegularMultiheadAttention.from_rep(R(4), 2, R(2)),
                       lambda: RegularMultiheadAttention(R(4), 2, kv_fields=R(2))),
        "inv_qk_attn": (lambda: InvariantQKAttention(4, 2, u, 5, qk_dim=6),
                        lambda: InvariantQKAttention.from_rep(R(4), 2, T(5), qk_dim=6),
                        lambda: InvariantQKAttention(R(4), 2, ctx_dim=5, qk_dim=6)),
        "pool": (lambda: GroupPool(u, "max"), lambda: GroupPool.from_rep(R(3), "max"), lambda: GroupPool(R(3), "max")),
        "regular_linear": (lambda: RegularLinear(3, 2, u), lambda: RegularLinear(R(3), R(2)),
                           lambda: RegularLinear(R(3), R(2), u)),
    }


def _call(name, m, u, gen):
    """Run ``m`` on seeded inputs of the layout its contract names."""
    if name in ("self_attn", "cross_attn", "inv_qk_attn", "adaln"):
        x = torch.randn(2, 3, m.in_rep.dim, generator=gen)
        if name == "adaln":
            return m(x, torch.randn(2, m.cond_dim, generator=gen))
        if name == "self_attn":
            return m(x)
        return m(x, torch.randn(2, 4, m.context_rep.dim, generator=gen))
    return m(torch.randn(2, 3 * u, generator=gen))


@pytest.mark.parametrize("u", ORDERS)
def test_old_and_new_constructors_build_identical_modules(u):
    for name, makers in _pairs(u).items():
        built = []
        for make in makers:
            torch.manual_seed(1234)  # the parameters are drawn from the global RNG, in the same order
            built.append(make())
        ref = built[0]
        sd = ref.state_dict()
        for m in built[1:]:
            assert type(m) is type(ref), name
            other = m.state_dict()
            assert list(other) == list(sd), name
            assert all(torch.equal(sd[k], other[k]) for k in sd), name
        for train in (True, False):
            outs = []
            for m in built:
                m.train(train)
                with torch.set_grad_enabled(train):
                    outs.append(_call(name, m, u, torch.Generator().manual_seed(7)))
            assert all(torch.equal(outs[0], o) for o in outs[1:]), (name, train)


# ------------------------------------------------------------------------ shapes and errors
@pytest.mark.parametrize("u", ORDERS)
def test_random_leading_shapes(u):
    gen = torch.Generator().manual_seed(u)
    for name, (m, rin, rout, seq) in typed_modules(u).items():
        for _ in range(3):
            lead = tuple(int(n) for n in torch.randint(1, 4, (int(torch.randint(0, 3, (1,), generator=gen)),),
                                                       generator=gen))
            if seq:
                lead = lead + (int(torch.randint(1, 5, (1,), generator=gen)),)  # the token axis L
            x = rin.randn(*lead, generator=gen)
            if name == "adaln":
                y = m(x, m.cond_rep.randn(*lead[:-1], generator=gen))
            elif name in ("cross_attn", "inv_qk_attn"):
                y = m(x, m.context_rep.randn(*lead[:-1], 2, generator=gen))
            else:
                y = m(x)
            assert y.shape == (*lead, rout.dim), (name, lead)


@pytest.mark.parametrize("u", ORDERS)
def test_wrong_last_dimension_raises_naming_module_expected_and_got(u):
    names = {"layernorm": "RegularLayerNorm", "layernorm_ctor": "RegularLayerNorm", "adaln": "RegularAdaLayerNorm",
             "pointwise": "PointwiseNonlinearity", "pointwise_mixed": "PointwiseNonlinearity", "mlp": "RegularMLP",
             "mlp_ctor": "RegularMLP", "self_attn": "RegularMultiheadAttention",
             "cross_attn": "RegularMultiheadAttention", "inv_qk_attn": "InvariantQKAttention",
             "pool_mean": "GroupPool", "pool_max": "GroupPool", "regular_linear": "EquivariantLinear",
             "equivariant_linear": "EquivariantLinear"}
    for name, (m, rin, rout, seq) in typed_modules(u).items():
        bad = torch.randn(2, 3, rin.dim + u)  # one regular field too many
        args = {"adaln": (torch.randn(2, 5),), "cross_attn": (torch.randn(2, 4, 2 * u),),
                "inv_qk_attn": (torch.randn(2, 4, 5),)}.get(name, ())
        with pytest.raises(ValueError) as err:
            m(bad, *args)
        msg = str(err.value)
        assert names[name] in msg and str(rin.dim) in msg and str(tuple(bad.shape)) in msg, (name, msg)


@pytest.mark.parametrize("u", ORDERS)
def test_non_regular_or_inconsistent_reps_are_rejected(u):
    mixed = Rep("1x0 + 2xreg", u)
    for make in (lambda: RegularLayerNorm(mixed), lambda: RegularLayerNorm.from_rep(mixed),
                 lambda: RegularAdaLayerNorm.from_rep(mixed, 4), lambda: RegularMLP.from_rep(mixed, mixed),
                 lambda: RegularMultiheadAttention.from_rep(mixed, 1),
                 lambda: InvariantQKAttention.from_rep(mixed, 1, 3),
                 lambda: GroupPool.from_rep(mixed), lambda: RegularLinear(mixed, Rep.regular(u, 2))):
        with pytest.raises(ValueError, match=r"regular fields only.*1x0"):
            make()
    R = Rep.regular(u, 2)
    with pytest.raises(ValueError, match="fixes u"):
        RegularLayerNorm(R, u + 1)
    with pytest.raises(ValueError, match="fixes u"):
        RegularMultiheadAttention(R, 1, R)  # a Rep in the u slot: the context goes by keyword
    with pytest.raises(ValueError, match="C_"):
        RegularMultiheadAttention.from_rep(R, 1, Rep.regular(u + 1, 2))
    with pytest.raises(ValueError, match="C_"):
        RegularLinear(R, Rep.regular(u + 1, 2))
    with pytest.raises(ValueError, match="invariant"):
        RegularAdaLayerNorm.from_rep(R, Rep.regular(u, 1))
    with pytest.raises(ValueError, match="invariant"):
        InvariantQKAttention.from_rep(R, 1, Rep.trivial(u + 1, 3))
    with pytest.raises(ValueError, match="group order u"):
        RegularLayerNorm(2)
    with pytest.raises(ValueError, match="Reps too"):
        RegularMLP(R, 4)
    with pytest.raises(ValueError, match="empty"):
        RegularLayerNorm(Rep("", u))
    if u >= 2:  # rho_1 rotates (u >= 3) or flips signs (u = 2): not a permutation rep
        with pytest.raises(ValueError, match="permutation"):
            PointwiseNonlinearity.from_rep(Rep("1x1 + 1xreg", u))


# ----------------------------------------------------------------------------- composition
@pytest.mark.parametrize("u", ORDERS)
def test_compose_checks_reps_where_the_chain_is_built(u):
    R = lambda c: Rep.regular(u, c)  # noqa: E731
    torch.manual_seed(0)
    mods = [RegularLinear(R(2), R(4)), PointwiseNonlinearity.from_rep(R(4)), RegularLayerNorm(R(4)),
            RegularMultiheadAttention.from_rep(R(4), 2), RegularMLP.from_rep(R(4), R(8)), GroupPool.from_rep(R(4))]
    for m in mods:
        randomize(m)
    net = compose(*mods)
    assert isinstance(net, Sequential) and isinstance(net, nn.Sequential)
    assert net.in_rep == R(2) and net.out_rep == Rep.trivial(u, 4) and net.u == u
    x = R(2).randn(3, 5)
    y = x
    for m in mods:
        y = m(y)
    assert torch.equal(net(x), y)
    assert list(net.state_dict()) == list(nn.Sequential(*mods).state_dict())
    assert net.check_equivariance().max_rel < 1e-9
    plain = cyclic.export(net)
    assert type(plain) is nn.Sequential and not any(cyclic.is_cyclic_module(m) for m in plain.modules())
    with torch.no_grad():
        torch.testing.assert_close(plain(x), net(x), rtol=1e-6, atol=1e-6)

    # a mismatch is an error where it is made, naming both modules and reps
    with pytest.raises(ValueError, match=r"module 0 \(EquivariantLinear\) has out_rep 4xreg.*module 1 "
                                         r"\(RegularLayerNorm\) has in_rep 2xreg"):
        compose(RegularLinear(R(2), R(4)), RegularLayerNorm(R(2)))
    n = len(net)
    for mutate in (lambda: net.append(RegularLayerNorm(R(4))), lambda: net.insert(1, RegularLayerNorm(R(2))),
                   lambda: net.extend([GroupPool(R(1))]), lambda: net.__setitem__(2, RegularLayerNorm(R(3)))):
        with pytest.raises(ValueError, match="cyclic.Sequential"):
            mutate()
        assert len(net) == n  # the chain is left unchanged
    chain = compose(RegularLinear(R(2), R(4)), RegularLinear(R(4), R(3)), RegularLayerNorm(R(3)))
    with pytest.raises(ValueError, match=r"out_rep 4xreg.*in_rep 3xreg"):
        del chain[1]
    assert len(chain) == 3
    del net[1]  # removing the pointwise nonlinearity keeps 4xreg -> 4xreg: fine
    assert len(net) == n - 1
    net.insert(1, PointwiseNonlinearity.from_rep(R(4)))
    net.append(EquivariantLinear(Rep.trivial(u, 4), Rep("1xR1", u)))
    assert net.out_rep == Rep("1xR1", u) and net.check_equivariance()

    # untyped members are refused with a hint
    with pytest.raises(ValueError, match="PointwiseNonlinearity.from_rep"):
        compose(RegularLinear(R(2), R(4)), nn.GELU())
    with pytest.raises(ValueError, match=r"GroupPool.from_rep"):
        compose(RegularLinear(R(2), R(4)), GroupPool(u))
    with pytest.raises(ValueError, match="at least one"):
        compose()
    # the same coordinates written differently match; a different block order does not
    compose(RegularLinear(R(2), Rep("2xreg + 3xreg", u)), RegularLayerNorm(R(5)))
    with pytest.raises(ValueError):
        compose(EquivariantLinear(R(1), Rep("1x0 + 1xreg", u)), PointwiseNonlinearity.from_rep(Rep("1xreg + 1x0", u)))
