"""Private helpers shared by :mod:`cyclic.nonlin`, :mod:`cyclic.norm` and :mod:`cyclic.subgroup`.

A *field* is one copy of one block of a :class:`cyclic.Rep` (copy c of the term
``m x TOKEN`` occupies ``offset + c*d .. offset + c*d + d - 1``).  Every field falls in
one of four categories, which decide what an exact nonlinearity / normalisation may do
with it:

``"trivial"``  a copy of rho_0 (token ``"0"``): 1-D, invariant -- any function of it is fine.
``"sign"``     a copy of the sign irrep (token ``"u/2"``, u even): 1-D, rho(g) = (-1)^g;
               only odd functions / functions of |x| times x commute with it.
``"plane"``    a 2-D block, the irrep rho_w (0 < w < u/2) or a rotation block ``R_w``
               (any w): rho(g) is a rotation, so only |x| is invariant.
``"regular"``  a regular field (token ``"reg"``), ``u`` coordinates permuted by rho(g);
               entrywise functions commute with it, and its mean is invariant.

:class:`FieldLayout` holds, per category, the coordinates of its fields as an index
tensor ``(n_fields, d)`` (rep order within a category), and :class:`RepModule` is the
base class of the new blocks (in/out reps, input checks, ``check_equivariance``).
"""
from __future__ import annotations

import copy

import torch
from torch import nn

from .check import EquivarianceResult, check_equivariance
from .reps import Rep

CATEGORIES = ("trivial", "regular", "sign", "plane")


def field_category(kind: str, w: int, u: int) -> str:
    """The category of a block (see the module docstring)."""
    if kind == "reg":
        return "regular"
    if kind == "rot":
        return "plane"
    if w == 0:
        return "trivial"
    if 2 * w == u:
        return "sign"
    return "plane"


class FieldLayout:
    """Coordinates of the fields of ``rep`` grouped by category.

    Attributes:
        fields: list of ``(category, first_coordinate, d)`` in rep order.
        index: dict category -> LongTensor ``(n, d)`` (coordinates of each field of that
            category, rep order); ``d`` is 1, 1, 2, u for trivial, sign, plane, regular.
        order: dict category -> LongTensor ``(n,)``: position of each of those fields in
            ``fields`` (rep order).
    """

    def __init__(self, rep: Rep):
        if not isinstance(rep, Rep):
            raise ValueError(f"expected a cyclic.Rep, got {type(rep).__name__}")
        self.rep, self.u = rep, rep.u
        self.fields = []
        for (m, b), sl in zip(rep.terms, rep.slices()):
            cat, d = field_category(b.kind, b.w, rep.u), b.dim(rep.u)
            for c in range(m):
                self.fields.append((cat, sl.start + c * d, d))
        dims = {"trivial": 1, "sign": 1, "plane": 2, "regular": rep.u}
        self.index, self.order = {}, {}
        for cat in CATEGORIES:
            pos = [i for i, f in enumerate(self.fields) if f[0] == cat]
            d = dims[cat]
            self.index[cat] = torch.tensor([[self.fields[i][1] + a for a in range(d)] for i in pos],
                                           dtype=torch.long).reshape(len(pos), d)
            self.order[cat] = torch.tensor(pos, dtype=torch.long)

    def count(self, cat: str) -> int:
        return int(self.index[cat].shape[0])

    def gather(self, x: torch.Tensor, cat: str) -> torch.Tensor:
        """``(..., dim)`` -> ``(..., n, d)``, the fields of category ``cat``."""
        idx = self.index[cat]
        return x[..., idx.reshape(-1).to(x.device)].unflatten(-1, tuple(idx.shape))


def assemble(parts, dim: int, like: torch.Tensor) -> torch.Tensor:
    """Put ``parts`` = [(index LongTensor (k,), values (..., k))] covering each of the
    ``dim`` coordinates exactly once back into one ``(..., dim)`` tensor (differentiable:
    a concatenation and one gather by the inverse permutation)."""
    parts = [(i, v) for i, v in parts if i.numel()]
    if not parts:
        return like.new_zeros((*like.shape[:-1], dim))
    perm = torch.cat([i.reshape(-1) for i, _ in parts])
    vals = torch.cat([v for _, v in parts], dim=-1)
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(perm.numel())
    return vals[..., inv.to(vals.device)]


class RepModule(nn.Module):
    """Base class: a module from ``in_rep`` to ``out_rep`` (both :class:`cyclic.Rep` of
    the same C_u) with an input check and :meth:`check_equivariance`."""

    def _set_reps(self, in_rep: Rep, out_rep: Rep) -> None:
        for name, r in (("in_rep", in_rep), ("out_rep", out_rep)):
            if not isinstance(r, Rep):
                raise ValueError(f"{type(self).__name__}: {name} must be a cyclic.Rep, got {type(r).__name__}")
        self.in_rep, self.out_rep, self.u = in_rep, out_rep, in_rep.u

    def _check_input(self, x) -> None:
        name, rep = type(self).__name__, self.in_rep
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} expected a torch.Tensor of shape (..., {rep.dim}) for in_rep {rep} of "
                             f"C_{rep.u}, got {type(x).__name__}")
        if x.ndim == 0 or x.shape[-1] != rep.dim:
            raise ValueError(f"{name} expected input of shape (..., {rep.dim}) (in_rep {rep} of C_{rep.u}, features "
                             f"last), got shape {tuple(x.shape)} (last axis {x.shape[-1] if x.ndim else 'missing'})")
        if not x.is_floating_point():
            raise ValueError(f"{name} expected a floating-point tensor, got dtype {x.dtype}")

    @torch.no_grad()
    def check_equivariance(self, batch: int = 4, dtype=torch.float64, seed: int = 0,
                           x: torch.Tensor | None = None) -> EquivarianceResult:
        """Run :func:`cyclic.check_equivariance` on a float copy of this module (in its
        current train/eval mode; the module itself and its running statistics are not
        touched) over every element of C_u, on seeded random input ``(batch, in_rep.dim)``
        (or ``x``).  Returns the :class:`cyclic.EquivarianceResult` (truthy when passed)."""
        probe = copy.deepcopy(self).to(dtype)
        gen = torch.Generator().manual_seed(seed)
        if x is None:
            x = self.in_rep.randn(batch, generator=gen, dtype=dtype)
        return check_equivariance(probe, self.in_rep, self.out_rep, x=x.to(dtype))

    def extra_repr(self) -> str:
        return f"in_rep={self.in_rep}, out_rep={self.out_rep}, u={self.u}"


def check_fn(fn, who: str):
    if not callable(fn):
        raise ValueError(f"{who} needs a callable fn, got {fn!r}")
    return fn


def const(owner, name: str, array, like: torch.Tensor) -> torch.Tensor:
    """A constant float64 numpy array as a tensor of ``like``'s dtype and device (cached)."""
    cache = owner.__dict__.setdefault("_const_cache", {})
    key = (name, like.dtype, like.device)
    t = cache.get(key)
    if t is None:
        t = torch.as_tensor(array, dtype=like.dtype, device=like.device)
        cache[key] = t
    return t
