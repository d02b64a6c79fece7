"""Typed composition: chains of modules whose representations are checked where they are built.

:class:`Sequential` is a ``torch.nn.Sequential`` (same ``forward``, same ``state_dict`` keys
``"0.weight"``, ...) that also knows its representations: it checks, when built and on every
``append`` / ``insert`` / ``extend`` / item assignment / deletion, that each module's
``out_rep`` equals the next module's ``in_rep``, and raises ``ValueError`` naming the two
positions and both reps otherwise -- so a mismatch is caught where it is made, not at the
first forward pass.  ``in_rep`` is the first module's, ``out_rep`` the last one's, and
contract ``f(rho_in(g) x) = rho_out(g) f(x)`` follows from the members' contracts;
:meth:`Sequential.check_equivariance` verifies it.  :func:`compose` is the function form.

Reps are compared up to merging adjacent terms of one block (``"2xreg + 3xreg"`` is
``"5xreg"``, the same coordinates); a different order of blocks is a different layout and
does not match.  Every member must expose ``in_rep`` / ``out_rep`` (every cyclic module
built from a representation does); a plain torch module (``nn.GELU()``) or a rep-agnostic
legacy module (``PointwiseNonlinearity(fn)``, ``GroupPool(u)``) raises ``ValueError``
suggesting the typed form.

>>> from cyclic import Rep, RegularLinear, RegularLayerNorm, PointwiseNonlinearity, GroupPool
>>> r2, r4 = Rep.regular(8, 2), Rep.regular(8, 4)
>>> net = compose(RegularLinear(r2, r4), PointwiseNonlinearity.from_rep(r4), RegularLayerNorm(r4), GroupPool(r4))
>>> str(net.in_rep), str(net.out_rep), bool(net.check_equivariance())
('2xreg', '4x0', True)
>>> compose(RegularLinear(r2, r4), RegularLayerNorm(r2))
Traceback (most recent call last):
...
ValueError: cyclic.Sequential: module 0 (EquivariantLinear) has out_rep 4xreg of C_8, but module 1 (RegularLayerNorm) has in_rep 2xreg of C_8
"""
from __future__ import annotations

from collections import OrderedDict

from torch import nn

from ._fields import RepModule, same_rep

__all__ = ["Sequential", "compose"]


def _reps_of(i: int, m) -> tuple:
    name = type(m).__name__
    if not isinstance(m, nn.Module):
        raise ValueError(f"cyclic.Sequential: item {i} is not a torch.nn.Module, got {name}")
    rin, rout = getattr(m, "in_rep", None), getattr(m, "out_rep", None)
    if rin is None or rout is None:
        hint = (f"build it from a representation ({name}.from_rep(rep, ...))" if hasattr(type(m), "from_rep") else
                "wrap an elementwise activation as cyclic.PointwiseNonlinearity.from_rep(rep, fn)")
        raise ValueError(f"cyclic.Sequential: module {i} ({name}) has no in_rep/out_rep, so the chain cannot be "
                         f"checked; {hint}")
    return rin, rout


def _validate(mods) -> None:
    if not mods:
        raise ValueError("cyclic.Sequential needs at least one module (its in_rep/out_rep come from its members)")
    prev = None
    for i, m in enumerate(mods):
        rin, rout = _reps_of(i, m)
        if prev is not None and not same_rep(prev[1], rin):
            j, pm = prev[0], prev[2]
            raise ValueError(f"cyclic.Sequential: module {j} ({type(pm).__name__}) has out_rep {prev[1]} of "
                             f"C_{prev[1].u}, but module {i} ({type(m).__name__}) has in_rep {rin} of C_{rin.u}")
        prev = (i, rout, m)


class Sequential(nn.Sequential, RepModule):
    """``nn.Sequential`` of typed modules with ``out_rep`` of each equal to ``in_rep`` of the
    next, checked on construction and on every mutation (see the module docstring).

    Input ``(..., in_rep.dim)``, output ``(..., out_rep.dim)``; members with a token axis
    (self-attention) need ``(..., L, dim)``.  Members taking extra inputs (adaLN's ``cond``,
    a cross-attention context) type-check but cannot run in ``forward``, like in
    ``nn.Sequential``."""

    def __init__(self, *args):
        mods = list(args[0].values()) if len(args) == 1 and isinstance(args[0], OrderedDict) else list(args)
        _validate(mods)
        super().__init__(*args)

    @property
    def in_rep(self):
        """The first module's ``in_rep``."""
        return self[0].in_rep

    @property
    def out_rep(self):
        """The last module's ``out_rep``."""
        return self[-1].out_rep

    @property
    def u(self) -> int:
        """The group order u of the chain's representations."""
        return self[0].in_rep.u

    # -- mutation: validate the would-be chain first, then mutate -------------------------
    def append(self, module: nn.Module) -> "Sequential":
        """Append ``module`` (its ``in_rep`` must match the current ``out_rep``; ``ValueError``
        otherwise, the chain unchanged); returns self."""
        _validate([*self, module])
        return super().append(module)

    def extend(self, sequential) -> "Sequential":
        """Append every module of ``sequential`` in order, after checking the whole extended
        chain (``ValueError`` and no change on a mismatch); returns self."""
        new = list(sequential)
        _validate([*self, *new])
        return super().extend(new)

    def insert(self, index: int, module: nn.Module) -> "Sequential":
        """Insert ``module`` before position ``index`` (negative counts from the end), after
        checking the new chain (``ValueError`` and no change on a mismatch, ``IndexError``
        out of range); returns self."""
        mods = list(self)
        n = len(mods)
        if not -n <= index <= n:
            raise IndexError(f"Index out of range: {index}")
        mods.insert(index if index >= 0 else n + index, module)
        _validate(mods)
        return super().insert(index, module)

    def __setitem__(self, idx, module) -> None:
        mods = list(self)
        mods[idx] = module
        _validate(mods)
        super().__setitem__(idx, module)

    def __delitem__(self, idx) -> None:
        mods = list(self)
        del mods[idx]
        _validate(mods)
        super().__delitem__(idx)

    def _equivariance_inputs(self, probe, batch, gen, dtype):
        # (batch, L, dim): token-wise members accept any leading dims, attention needs L
        return [(probe, self.in_rep, self.out_rep, self.in_rep.randn(batch, 3, generator=gen, dtype=dtype))]

    def extra_repr(self) -> str:
        return f"in_rep={self.in_rep}, out_rep={self.out_rep}, u={self.u}"


def compose(*modules: nn.Module) -> Sequential:
    """Chain typed modules into a :class:`Sequential`, raising ``ValueError`` at once where
    ``modules[i].out_rep != modules[i + 1].in_rep`` (or a module has no reps)."""
    return Sequential(*modules)
