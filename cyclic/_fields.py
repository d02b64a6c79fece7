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
        # categories whose coordinates are one contiguous run [a, b) in order: gather is a slice
        # (a view) and assemble a concatenation for them
        self.span = {}
        for c in CATEGORIES:
            flat = self.index[c].reshape(-1)
            if flat.numel() and torch.equal(flat, torch.arange(int(flat[0]), int(flat[0]) + flat.numel())):
                self.span[c] = (int(flat[0]), int(flat[0]) + flat.numel())
        self._cat_of = {id(self.index[c]): c for c in CATEGORIES}

    def count(self, cat: str) -> int:
        return int(self.index[cat].shape[0])

    def gather(self, x: torch.Tensor, cat: str) -> torch.Tensor:
        """``(..., dim)`` -> ``(..., n, d)``, the fields of category ``cat`` (a view of ``x`` when
        they are one contiguous run, :attr:`span`; a copy otherwise)."""
        idx = self.index[cat]
        sp = self.span.get(cat)
        if sp is not None:
            return x[..., sp[0]:sp[1]].unflatten(-1, tuple(idx.shape))
        return x[..., idx.reshape(-1).to(x.device)].unflatten(-1, tuple(idx.shape))

    def assemble(self, parts, like: torch.Tensor) -> torch.Tensor:
        """:func:`assemble` of ``parts`` = [(``self.index[cat]``, values (..., k))] into this layout's
        ``(..., rep.dim)``.  When every part's category is a contiguous run (:attr:`span`) and the
        runs tile the rep, the values are concatenated in coordinate order (the one part returned
        as it is): the same tensor as :func:`assemble`'s gather, without the gather."""
        runs = []
        for idx, v in parts:
            sp = self.span.get(self._cat_of.get(id(idx)))
            if sp is None:
                return assemble(parts, self.rep.dim, like)
            runs.append((sp, v))
        runs.sort(key=lambda r: r[0][0])
        end = 0
        for (a, b), _ in runs:
            if a != end:
                return assemble(parts, self.rep.dim, like)
            end = b
        if end != self.rep.dim or not runs:
            return assemble(parts, self.rep.dim, like)
        return runs[0][1] if len(runs) == 1 else torch.cat([v for _, v in runs], dim=-1)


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
    """Base class of every typed module of :mod:`cyclic`: a map from ``in_rep`` to
    ``out_rep`` (both :class:`cyclic.Rep` of the same C_u).

    Contract: ``f(rho_in(g) x) = rho_out(g) f(x)`` for every g in C_u, with ``x`` of
    shape ``(..., in_rep.dim)`` (features last, any leading dims; regular fields laid out
    ``(..., channels, u)`` flattened) and ``f(x)`` of shape ``(..., out_rep.dim)``.

    Provides, in one place for all modules:

    * the attributes ``in_rep``, ``out_rep`` (``None`` only for the two rep-agnostic legacy
      forms ``PointwiseNonlinearity(fn)`` and ``GroupPool(u)``) and ``u``;
    * :meth:`_check_input`: ``ValueError`` naming the module, the expected and the actual
      shape when the last axis does not match ``in_rep``;
    * :meth:`check_equivariance`: :func:`cyclic.check_equivariance` over every group
      element on seeded random input.  Modules with a sequence axis or extra inputs
      (attention context, adaLN conditioning) override :meth:`_equivariance_inputs`.
    """

    def _set_reps(self, in_rep: Rep | None, out_rep: Rep | None) -> None:
        if in_rep is None and out_rep is None:  # rep-agnostic legacy form: no reps, no checks
            self.in_rep = self.out_rep = None
            return
        for name, r in (("in_rep", in_rep), ("out_rep", out_rep)):
            if not isinstance(r, Rep):
                raise ValueError(f"{type(self).__name__}: {name} must be a cyclic.Rep, got {type(r).__name__}")
        if in_rep.u != out_rep.u:
            raise ValueError(f"{type(self).__name__}: in_rep is a representation of C_{in_rep.u}, out_rep of "
                             f"C_{out_rep.u}")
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

    # -- equivariance check ------------------------------------------------------------------
    def _equivariance_inputs(self, probe, batch: int, gen: torch.Generator, dtype):
        """The checks to run: a list of ``(fn, in_action, out_action, x)``, each handed to
        :func:`cyclic.check_equivariance`.  Default: ``probe`` itself on ``(batch,
        in_rep.dim)``; overridden by modules with a sequence axis or extra inputs."""
        return [(probe, self.in_rep, self.out_rep, self.in_rep.randn(batch, generator=gen, dtype=dtype))]

    @torch.no_grad()
    def check_equivariance(self, batch: int = 4, dtype=torch.float64, seed: int = 0,
                           x: torch.Tensor | None = None) -> EquivarianceResult:
        """Verify the contract ``f(rho_in(g) x) = rho_out(g) f(x)`` for every g in C_u.

        Runs :func:`cyclic.check_equivariance` on a ``dtype`` copy of this module (in its
        current train/eval mode; the module itself and its running statistics are not
        touched) over every element of C_u, on seeded random input of ``batch`` samples
        (or on ``x``, which replaces the main input; extra inputs -- attention context,
        adaLN conditioning -- are still drawn at random).  Returns the
        :class:`cyclic.EquivarianceResult` (truthy when passed; the worst one when the
        module has several checks, e.g. self- and cross-attention)."""
        if self.in_rep is None or self.out_rep is None:
            raise ValueError(f"{type(self).__name__} was built without a representation (the rep-agnostic legacy "
                             f"form), so there is nothing to check against; build it with "
                             f"{type(self).__name__}.from_rep(rep, ...)")
        probe = copy.deepcopy(self).to(dtype)
        gen = torch.Generator().manual_seed(seed)
        worst = None
        for fn, act_in, act_out, x0 in self._equivariance_inputs(probe, batch, gen, dtype):
            if x is not None:
                x0 = _replace_main(x0, x.to(dtype))
            res = check_equivariance(fn, act_in, act_out, x=x0, u=self.u)
            if worst is None or res.max_rel > worst.max_rel:
                worst = res
        return worst

    def extra_repr(self) -> str:
        if getattr(self, "in_rep", None) is None:
            return "rep-agnostic (legacy form, no in_rep/out_rep)"
        return f"in_rep={self.in_rep}, out_rep={self.out_rep}, u={self.u}"


def _replace_main(x0, x):
    """``x`` in place of the main input of a check input (a tensor, or a tuple whose first
    entry is the main input)."""
    return (x, *x0[1:]) if isinstance(x0, tuple) else x


def same_rep(a: Rep, b: Rep) -> bool:
    """Whether two reps are the same representation *in the same coordinates*: same C_u
    and the same block sequence once adjacent terms of one block are merged
    (``"2xreg + 3xreg"`` equals ``"5xreg"``; ``"1x0 + 1xreg"`` does not equal
    ``"1xreg + 1x0"``)."""
    return isinstance(a, Rep) and isinstance(b, Rep) and a.u == b.u and _merged(a) == _merged(b)


def _merged(rep: Rep):
    out = []
    for m, blk in rep.terms:
        if out and out[-1][1] == blk:
            out[-1] = (out[-1][0] + m, blk)
        else:
            out.append((m, blk))
    return out


def regular_fields(rep, who: str, what: str = "rep") -> int:
    """The number of regular fields of ``rep``; ``ValueError`` naming ``who`` and the
    offending terms unless ``rep`` is a :class:`cyclic.Rep` made only of regular fields."""
    if not isinstance(rep, Rep):
        raise ValueError(f"{who}: {what} must be a cyclic.Rep, got {type(rep).__name__}")
    bad = [f"{m}x{b.token()}" for m, b in rep.terms if b.kind != "reg"]
    if bad or not rep.terms:
        why = f"it has the non-regular terms {' + '.join(bad)}" if bad else "it is empty"
        raise ValueError(f"{who} acts on regular fields only: {what} must be a sum of regular fields like "
                         f"Rep('4xreg', u={rep.u}), but {what} = {str(rep) or '(empty)'} and {why} (for mixed "
                         f"representations see cyclic.EquivariantLinear, cyclic.EquivariantLayerNorm, "
                         f"cyclic.NormNonlinearity)")
    return rep.num_regular_fields


def trivial_dim(rep, who: str, what: str, u: int) -> int:
    """The dimension of ``rep`` if it is a :class:`cyclic.Rep` of C_u made only of trivial
    blocks (token ``"0"``), else ``ValueError`` naming ``who``; an int passes through."""
    if not isinstance(rep, Rep):
        return rep
    bad = [f"{m}x{b.token()}" for m, b in rep.terms if not (b.kind == "irrep" and b.w == 0)]
    if bad or rep.u != u:
        why = f"it has the non-trivial terms {' + '.join(bad)}" if bad else f"it is a rep of C_{rep.u}"
        raise ValueError(f"{who}: {what} must be invariant, a Rep of trivial fields like Rep('16x0', u={u}), but "
                         f"{what} = {rep} and {why}")
    return rep.dim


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
