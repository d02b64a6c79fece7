"""Equivariant building blocks for transformers in regular feature space.

All modules act on plain tensors with features last.  A token carrying C regular
fields of C_u has C*u features laid out ``(..., C, u)`` flattened (group index
fastest); rho_reg(g) acts on it by rolling every field by g (see ``Rep.act``).
Every module satisfies the contract ``f(rho_in(g) x) = rho_out(g) f(x)`` for all g in
C_u (acting on every token), to float round-off.

Shapes: token-wise modules take ``(..., C*u)`` with any number of leading dims (none
included); the attention modules take sequences ``(..., L, C*u)`` with any number of
leading dims (none included: a single ``(L, C*u)`` sequence), and their context must
have the same leading dims.  Anything else raises ``ValueError`` naming the expected
layout -- nothing is broadcast silently.

* :class:`RegularLayerNorm` -- statistics over the whole ``(C, u)`` block, affine
  parameters per field (shared across the group axis).
* :class:`RegularAdaLayerNorm` -- the same, with scale/shift per field predicted from an
  invariant conditioning vector (paper App. B: timestep conditioning; broadcast over u).
* :class:`PointwiseNonlinearity` -- any elementwise function commutes with the
  permutation matrices rho_reg(g), so ReLU/GELU/SiLU are equivariant on regular fields.
* :class:`RegularMLP` -- Linear -> nonlinearity -> Linear, all block-circulant.
* :class:`RegularMultiheadAttention` -- Q/K/V regular -> regular; scores are the
  geometric inner product <q, k> = sum_g q[g] . k[g] (invariant because rho_reg(g) is
  orthogonal), so attention output transforms like V (paper Sec. 3.3, "Equivariant
  Attention").  Heads are split on field boundaries.
* :class:`InvariantQKAttention` -- cross-attention to *invariant* context tokens: Q and K
  in the trivial representation, V regular (paper Sec. 3.3, the base VLA + EquiActor case).
* :class:`GroupPool` -- mean or max over the group axis: regular fields -> invariants.

Representations are the currency (as ``Irreps`` in e3nn, ``FieldType`` in escnn): every
module exposes ``in_rep`` / ``out_rep`` (:class:`cyclic.Rep`), checks at call time that
the last axis matches ``in_rep`` (``ValueError`` naming the module, expected and got), and
has ``check_equivariance()`` (:class:`cyclic._fields.RepModule`).  The canonical way to
build a module is from its representation(s), which carry the group order u::

    RegularLayerNorm.from_rep(rep)                      RegularLayerNorm(rep)
    RegularAdaLayerNorm.from_rep(rep, cond_dim)         RegularAdaLayerNorm(rep, cond_dim=...)
    PointwiseNonlinearity.from_rep(rep, fn)             PointwiseNonlinearity(fn, rep=rep)
    RegularMLP.from_rep(in_rep, hidden_rep, out_rep)    RegularMLP(in_rep, hidden_rep, out_rep)
    RegularMultiheadAttention.from_rep(rep, heads, context_rep)
    InvariantQKAttention.from_rep(rep, heads, context_rep)
    GroupPool.from_rep(rep, mode)                       GroupPool(rep, mode)
    RegularLinear(in_rep, out_rep)                      (cyclic.EquivariantLinear for any reps)

``rep`` must be all-regular (``"Cxreg"``, or a sum of regular terms); anything else
raises ``ValueError`` naming the offending terms.  Conditioning / invariant context may be
an int or a trivial ``Rep`` (``"Dx0"``).  With a Rep first, pass the remaining arguments by
keyword (a positional ``u`` must equal ``rep.u``).  The legacy integer signatures keep
working unchanged -- with u at their historic positions: ``RegularLayerNorm(fields, u)``,
``RegularAdaLayerNorm(fields, u, cond_dim)``, ``RegularLinear(in_fields, out_fields, u)``,
``RegularMultiheadAttention(fields, heads, u)``, ``InvariantQKAttention(fields, heads, u,
ctx_dim)``, ``RegularMLP(in_fields, hidden_fields, out_fields, u)``, ``GroupPool(u)`` --
and build the same parameters, drawn in the same order (same seed, same state_dict, same
outputs).  ``PointwiseNonlinearity(fn)`` and ``GroupPool(u)`` built without a rep stay
rep-agnostic (any number of fields; ``in_rep is None``).  :func:`cyclic.compose` chains
modules and checks ``a.out_rep == b.in_rep`` where the chain is built.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ._fields import RepModule, regular_fields, trivial_dim
from .group import check_int, check_order
from .linear import (EquivariantLinear, RegularLinear, _fourier_apply, _fourier_weights, _memoised, _repeat_fields,
                     circulant_expand)
from .reps import Rep

__all__ = [
    "to_fields", "from_fields", "RegularLayerNorm", "RegularAdaLayerNorm", "PointwiseNonlinearity",
    "RegularMLP", "RegularMultiheadAttention", "InvariantQKAttention", "GroupPool",
]


def _shape(x):
    return tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__


def _check_fields(x: torch.Tensor, fields: int, u: int, who: str) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim == 0 or x.shape[-1] != fields * u:
        raise ValueError(f"{who} expected features of size {fields} fields x u={u} = {fields * u} on the last axis, "
                         f"i.e. (..., {fields * u}), got {_shape(x)}")


def _check_sequence(x: torch.Tensor, fields: int, u: int, who: str) -> None:
    _check_fields(x, fields, u, who)
    if x.ndim < 2:
        raise ValueError(f"{who} expected a sequence (..., L, {fields * u}) with a token axis L, got {_shape(x)} "
                         f"(a single token is x[..., None, :])")


def _check_context(context: torch.Tensor, x: torch.Tensor, width: int, who: str) -> None:
    if not isinstance(context, torch.Tensor) or context.ndim == 0 or context.shape[-1] != width:
        raise ValueError(f"{who} expected context (..., S, {width}), got {_shape(context)}")
    if context.ndim != x.ndim or context.shape[:-2] != x.shape[:-2]:
        raise ValueError(f"{who} expected context (..., S, {width}) with the same leading dims as the queries "
                         f"{tuple(x.shape[:-2])} (no broadcasting), got context {tuple(context.shape)} for queries "
                         f"{tuple(x.shape)}")


def _check_mask(mask, lead, heads: int, L: int, S: int, who: str) -> None:
    """attn_mask: ``(L, S)`` or ``(*lead, heads, L, S)`` with size-1 axes allowed, i.e.
    broadcastable to the score shape without enlarging it."""
    if mask is None:
        return
    target = (*lead, heads, L, S)
    ok = isinstance(mask, torch.Tensor) and mask.ndim in (2, len(target))
    if ok:
        try:
            ok = tuple(torch.broadcast_shapes(mask.shape, target)) == target
        except RuntimeError:
            ok = False
    if not ok:
        raise ValueError(
            f"{who}: attn_mask must have shape (L, S) = {(L, S)} or (..., heads, L, S) = {target} (size-1 axes "
            f"broadcast), got {_shape(mask)}; a per-sample mask (B, L, S) needs its head axis: mask[:, None]")


def _check_dropout(p) -> float:
    if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
        raise ValueError(f"dropout must be a probability in [0, 1], got {p!r}")
    return float(p)


def _resolve_fields(fields, u, who: str, name: str = "fields") -> tuple[int, int]:
    """``(fields, u)`` from either a regular :class:`Rep` (then ``u`` must be None or equal
    ``rep.u``) or the legacy integers ``fields`` and ``u``."""
    if isinstance(fields, Rep):
        n = regular_fields(fields, who, name)
        if u is not None and (isinstance(u, bool) or not isinstance(u, int) or u != fields.u):
            raise ValueError(f"{who}: built from {name} = {fields} of C_{fields.u}, which fixes u; got u={u!r} as "
                             f"well (pass the other arguments by keyword, or use {who}.from_rep)")
        return n, fields.u
    if u is None:
        raise ValueError(f"{who}: pass the group order u with the integer {name}={fields!r}, or build from a "
                         f"representation: {who}(Rep.regular(u, {fields!r}), ...)")
    return check_int(fields, name), check_order(u)


def _check_fn(fn, who: str):
    if not callable(fn):
        raise ValueError(f"{who} needs an elementwise callable fn (e.g. torch.nn.functional.gelu), got {fn!r}")
    return fn


def _check_permutation_rep(rep, who: str) -> None:
    """``ValueError`` unless every rho(g) of ``rep`` is a permutation matrix (regular fields,
    trivial scalars, R_w with w = 0 mod u): the reps entrywise functions commute with."""
    if not isinstance(rep, Rep):
        raise ValueError(f"{who}: rep must be a cyclic.Rep, got {type(rep).__name__}")
    bad = [f"{m}x{b.token()}" for m, b in rep.terms
           if not (b.kind == "reg" or (b.kind == "irrep" and b.w == 0) or (b.kind == "rot" and b.w % rep.u == 0))]
    if bad or rep.dim == 0:
        why = f"its terms {' + '.join(bad)} rotate or flip signs" if bad else "it is empty"
        raise ValueError(f"{who} applies fn entry by entry, which is equivariant only on permutation "
                         f"representations (regular fields 'reg', trivial scalars '0'); rep = {str(rep) or '(empty)'} "
                         f"of C_{rep.u} is not: {why} (use cyclic.NormNonlinearity or cyclic.GatedNonlinearity)")


def to_fields(x: torch.Tensor, u: int) -> torch.Tensor:
    """View ``(..., C*u)`` regular features as ``(..., C, u)`` (field-major, group last).

    >>> to_fields(torch.arange(6.), 3)
    tensor([[0., 1., 2.],
            [3., 4., 5.]])
    """
    u = check_order(u)
    if not isinstance(x, torch.Tensor) or x.ndim == 0:
        raise ValueError(f"to_fields expects regular features (..., C*{u}), got {_shape(x)}")
    if x.shape[-1] % u:
        raise ValueError(f"last axis {x.shape[-1]} is not a whole number of regular fields of C_{u} (size {u} each)")
    return x.unflatten(-1, (x.shape[-1] // u, u))


def from_fields(x: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_fields`: ``(..., C, u)`` -> ``(..., C*u)``."""
    if not isinstance(x, torch.Tensor) or x.ndim < 2:
        raise ValueError(f"from_fields expects fields (..., C, u), got {_shape(x)}")
    return x.flatten(-2)


class RegularLayerNorm(RepModule):
    """LayerNorm for ``fields`` regular fields of C_u: ``in_rep = out_rep = Rep.regular(u,
    fields)``, contract ``f(rho_reg(g) x) = rho_reg(g) f(x)``.

    Input/output ``(..., fields*u)`` (fields laid out ``(..., fields, u)``), any leading
    dims.  Mean and variance are taken over all ``fields*u`` entries of a token (a
    permutation of entries within fields leaves them unchanged, so normalisation commutes
    with rho_reg(g): ``f(rho_reg(g) x) = rho_reg(g) f(x)``); the affine weight and bias
    are per field, shared over the group axis (a per-entry affine would break
    equivariance).  In CPU inference the expanded affine is memoised like
    :class:`cyclic.EquivariantLinear`'s weights (checked against a parameter snapshot).

    Args:
        fields: an all-regular :class:`cyclic.Rep` (canonical; ``u`` then omitted), or the
            number of regular fields, an integer >= 1, with ``u`` the group order (legacy).
        eps: added to the variance, a finite float >= 0.  affine: learn weight and bias.
    """

    def __init__(self, fields: int | Rep, u: int | None = None, eps: float = 1e-5, affine: bool = True):
        super().__init__()
        fields, u = _resolve_fields(fields, u, "RegularLayerNorm", "rep" if isinstance(fields, Rep) else "fields")
        if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not (math.isfinite(eps) and eps >= 0):
            raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
        self.fields, self.u, self.eps = fields, check_order(u), float(eps)
        self._set_reps(Rep.regular(self.u, fields), Rep.regular(self.u, fields))
        self._shape = (fields * self.u,)
        if affine:
            self.weight = nn.Parameter(torch.ones(fields))
            self.bias = nn.Parameter(torch.zeros(fields))
        else:
            self.register_parameter("weight", None)
            self.register_parameter("bias", None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., fields*u)`` -> ``(..., fields*u)``."""
        if not (isinstance(x, torch.Tensor) and x.shape[-1:] == self._shape):
            _check_fields(x, self.fields, self.u, "RegularLayerNorm")
        params = self._parameters  # {"weight", "bias"}: read directly, this runs on every call
        if "weight" in params and "bias" in params:
            w, b = params["weight"], params["bias"]
        else:  # a parametrization or pruning hook replaced a parameter: read it as forward does
            w, b = self.weight, self.bias
        if w is None:
            return F.layer_norm(x, self._shape, eps=self.eps)
        # per-field affine = per-entry affine with each field's value repeated u times,
        # so the fused kernel does normalisation and affine in one pass, as nn.LayerNorm
        if torch.is_grad_enabled() and (w.requires_grad or b.requires_grad):
            # training: each parameter expanded by one index_select (one autograd node
            # each; the gradient is summed back over the group axis by its backward)
            return F.layer_norm(x, self._shape, _repeat_fields(w, self.u), _repeat_fields(b, self.u), self.eps)
        w, b = _memoised(self, "affine", (w, b), self._affine)
        return F.layer_norm(x, self._shape, w, b, self.eps)

    def _affine(self):
        """The per-entry affine ``(fields*u,)`` weight and bias (each field's value repeated u times)."""
        return _repeat_fields(self.weight, self.u), _repeat_fields(self.bias, self.u)

    @classmethod
    def from_rep(cls, rep: Rep, *, eps: float = 1e-5, affine: bool = True) -> "RegularLayerNorm":
        """Build from an all-regular ``rep`` (``ValueError`` otherwise)."""
        return cls(rep, eps=eps, affine=affine)


class RegularAdaLayerNorm(RepModule):
    """Adaptive LayerNorm on regular fields (DiT's adaLN, equivariant form):
    ``in_rep = out_rep = Rep.regular(u, fields)``, ``cond_rep = Rep.trivial(u, cond_dim)``.

    ``forward(x, cond)``: ``x`` ``(..., L, fields*u)`` (fields laid out
    ``(..., L, fields, u)``), ``cond`` invariant (e.g. the flow-time embedding), either
    ``(..., cond_dim)`` -- one vector per sequence, broadcast over the L tokens (the
    leading dims must equal ``x.shape[:-2]``; DiT's ``(B, L, D)`` with ``(B, cond_dim)``)
    -- or ``(..., L, cond_dim)`` -- one per token (leading dims ``x.shape[:-1]``).  A
    single token ``x`` ``(fields*u,)`` takes ``cond`` ``(cond_dim,)``.  Any other shape
    raises ``ValueError`` (no silent broadcasting).

    ``y = LN(x) * (1 + scale) + shift`` with ``scale, shift`` per field predicted from
    ``cond`` by a plain linear layer and broadcast over the group axis -- an invariant
    per-field affine, hence ``f(rho_reg(g) x, cond) = rho_reg(g) f(x, cond)``.
    Zero-initialised so it starts as a plain LayerNorm.

    Args: ``fields``: an all-regular :class:`cyclic.Rep` (canonical; ``u`` omitted, other
    arguments by keyword) or the number of fields with ``u`` (legacy); ``cond_dim``: the
    conditioning width, an int >= 1 or a trivial Rep (``"Dx0"``); ``eps`` as in
    :class:`RegularLayerNorm`.
    """

    def __init__(self, fields: int | Rep, u: int | None = None, cond_dim: int | Rep | None = None, eps: float = 1e-5):
        super().__init__()
        self.fields, self.u = _resolve_fields(fields, u, "RegularAdaLayerNorm",
                                              "rep" if isinstance(fields, Rep) else "fields")
        if cond_dim is None:
            raise ValueError("RegularAdaLayerNorm needs cond_dim, the width of the invariant conditioning vector")
        self.cond_dim = check_int(trivial_dim(cond_dim, "RegularAdaLayerNorm", "cond_dim", self.u), "cond_dim")
        self._set_reps(Rep.regular(self.u, self.fields), Rep.regular(self.u, self.fields))
        self.cond_rep = Rep.trivial(self.u, self.cond_dim)
        self.norm = RegularLayerNorm(fields, u, eps=eps, affine=False)
        self.proj = nn.Linear(self.cond_dim, 2 * self.fields)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """``x`` ``(..., L, fields*u)`` (or one token ``(fields*u,)``), ``cond`` ``(..., cond_dim)`` or ``(..., L,
        cond_dim)`` -> ``(..., L, fields*u)``."""
        _check_fields(x, self.fields, self.u, "RegularAdaLayerNorm")
        if not isinstance(cond, torch.Tensor) or cond.ndim == 0 or cond.shape[-1] != self.cond_dim:
            raise ValueError(f"RegularAdaLayerNorm expected cond (..., {self.cond_dim}), got {_shape(cond)}")
        lead = cond.shape[:-1]
        if lead == x.shape[:-1]:
            per_token = True
        elif x.ndim >= 2 and lead == x.shape[:-2]:
            per_token = False
        else:
            raise ValueError(
                f"RegularAdaLayerNorm: cond {tuple(cond.shape)} does not match x {tuple(x.shape)}: expected cond "
                f"{(*x.shape[:-2], self.cond_dim)} (one per sequence) or {(*x.shape[:-1], self.cond_dim)} (one per token)")
        scale, shift = self.proj(F.silu(cond)).chunk(2, dim=-1)  # (..., [L,] fields) each
        if per_token:
            scale, shift = scale[..., None], shift[..., None]  # (..., L, fields, 1)
        else:
            scale, shift = scale[..., None, :, None], shift[..., None, :, None]  # (..., 1, fields, 1)
        y = to_fields(self.norm(x), self.u)  # (..., L, fields, u)
        # y * (1 + scale) + shift in one fused op
        return from_fields(torch.addcmul(shift, y, 1 + scale))

    @classmethod
    def from_rep(cls, rep: Rep, cond_dim: int | Rep, *, eps: float = 1e-5) -> "RegularAdaLayerNorm":
        """Build from an all-regular ``rep`` and the conditioning width (int or trivial Rep)."""
        return cls(rep, cond_dim=cond_dim, eps=eps)

    def _equivariance_inputs(self, probe, batch, gen, dtype):
        # x (batch, L, dim) with one invariant cond per sequence, and one per token
        x = self.in_rep.randn(batch, 3, generator=gen, dtype=dtype)
        c_seq = self.cond_rep.randn(batch, generator=gen, dtype=dtype)
        c_tok = self.cond_rep.randn(batch, 3, generator=gen, dtype=dtype)
        return [(lambda t, c=c: probe(t, c), self.in_rep, self.out_rep, x) for c in (c_seq, c_tok)]


class PointwiseNonlinearity(RepModule):
    """Apply an elementwise function (default GELU) to regular features; equivariant
    because rho_reg(g) only permutes coordinates: ``fn(rho_reg(g) x) = rho_reg(g) fn(x)``.
    Shape-preserving ``(..., C*u)``, any leading dims.  ``fn`` must act entry by entry
    (ReLU, GELU, SiLU, ...); a function mixing entries (softmax) is not equivariant.

    Built with a representation (``PointwiseNonlinearity.from_rep(rep, fn)``, or
    ``PointwiseNonlinearity(fn, rep=rep)``, or ``PointwiseNonlinearity(rep, fn)``),
    ``in_rep = out_rep = rep`` and the last axis is checked.  ``rep`` may be any
    *permutation* representation -- regular fields, trivial scalars (``"0"``) and ``R_w``
    blocks with w = 0 mod u -- since entrywise functions commute exactly with permutation
    matrices; irreps rho_w (w > 0) and other ``R_w`` raise ``ValueError`` (use
    :class:`cyclic.NormNonlinearity` / :class:`cyclic.GatedNonlinearity` there).  The legacy
    ``PointwiseNonlinearity(fn)`` is rep-agnostic: any width, ``in_rep is None``.
    """

    def __init__(self, fn=F.gelu, rep: Rep | None = None):
        super().__init__()
        if isinstance(fn, Rep):  # PointwiseNonlinearity(rep) / PointwiseNonlinearity(rep, fn)
            fn, rep = (F.gelu if rep is None else rep), fn
        self.fn = _check_fn(fn, "PointwiseNonlinearity")
        if rep is not None:
            _check_permutation_rep(rep, "PointwiseNonlinearity")
        self._set_reps(rep, rep)
        self._dim = None if rep is None else rep.dim

    @classmethod
    def from_rep(cls, rep: Rep, fn=F.gelu) -> "PointwiseNonlinearity":
        """Build for the permutation representation ``rep`` (see the class docstring)."""
        if not isinstance(rep, Rep):
            raise ValueError(f"PointwiseNonlinearity.from_rep expects a cyclic.Rep, got {type(rep).__name__}")
        return cls(fn, rep=rep)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``fn`` entrywise: ``(..., dim)`` -> ``(..., dim)``."""
        d = self.__dict__.get("_dim")
        if d is not None and not (isinstance(x, torch.Tensor) and x.ndim and x.shape[-1] == d):
            raise ValueError(f"PointwiseNonlinearity expected input of shape (..., {d}) (in_rep {self.in_rep} of "
                             f"C_{self.u}, features last), got {_shape(x)}")
        return self.fn(x)


class RegularMLP(RepModule):
    """Two-layer block-circulant MLP on regular fields: ``(..., in_fields*u)`` ->
    ``(..., out_fields*u)`` (fields laid out ``(..., C, u)``, any leading dims) through
    ``hidden_fields`` and a pointwise nonlinearity; ``f(rho_reg(g) x) = rho_reg(g) f(x)``.

    Canonical: ``RegularMLP(in_rep, hidden_rep, out_rep=None)`` / :meth:`from_rep` with
    all-regular reps (``out_rep`` defaults to ``in_rep``; ``u`` omitted); legacy:
    ``RegularMLP(in_fields, hidden_fields, out_fields, u)``.  ``in_rep`` / ``out_rep`` are
    those of ``fc1`` / ``fc2``."""

    def __init__(self, in_fields: int | Rep, hidden_fields: int | Rep, out_fields: int | Rep | None = None,
                 u: int | None = None, fn=F.gelu, path: str = "auto"):
        super().__init__()
        if isinstance(in_fields, Rep):
            if not isinstance(hidden_fields, Rep) or not (out_fields is None or isinstance(out_fields, Rep)):
                raise ValueError("RegularMLP built from in_rep needs hidden (and out) as Reps too, e.g. "
                                 f"RegularMLP(in_rep, Rep.regular({in_fields.u}, 4 * C)), got hidden "
                                 f"{type(hidden_fields).__name__} and out {type(out_fields).__name__}")
            out_fields = in_fields if out_fields is None else out_fields
            reps = (in_fields, hidden_fields, out_fields)
            if len({r.u for r in reps}) != 1:
                raise ValueError(f"RegularMLP: in, hidden and out reps must be of one group, got C_"
                                 f"{', C_'.join(str(r.u) for r in reps)}")
            in_fields, hidden_fields, out_fields = (
                regular_fields(r, "RegularMLP", n) for r, n in zip(reps, ("in_rep", "hidden_rep", "out_rep")))
            u = _resolve_fields(reps[0], u, "RegularMLP", "in_rep")[1]
        elif out_fields is None or u is None:
            raise ValueError("RegularMLP(in_fields, hidden_fields, out_fields, u) needs out_fields and u (or build "
                             "from representations: RegularMLP(in_rep, hidden_rep, out_rep))")
        self.fc1 = RegularLinear(in_fields, check_int(hidden_fields, "hidden_fields"), u, path=path)
        self.act = PointwiseNonlinearity(_check_fn(fn, "RegularMLP"), rep=self.fc1.out_rep)
        self.fc2 = RegularLinear(hidden_fields, out_fields, u, path=path)
        self._set_reps(self.fc1.in_rep, self.fc2.out_rep)
        self.hidden_rep = self.fc1.out_rep

    @classmethod
    def from_rep(cls, in_rep: Rep, hidden_rep: Rep, out_rep: Rep | None = None, *, fn=F.gelu,
                 path: str = "auto") -> "RegularMLP":
        """Build from all-regular reps; ``out_rep`` defaults to ``in_rep``."""
        if not isinstance(in_rep, Rep):
            raise ValueError(f"RegularMLP.from_rep expects in_rep a cyclic.Rep, got {type(in_rep).__name__}")
        return cls(in_rep, hidden_rep, out_rep, fn=fn, path=path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., in_fields*u)`` -> ``(..., out_fields*u)``: ``fc2(act(fc1(x)))``."""
        if not (isinstance(x, torch.Tensor) and x.ndim and x.shape[-1] == self.fc1.in_features):
            _check_fields(x, self.fc1.in_rep.num_regular_fields, self.u, "RegularMLP")
        return self.fc2(self.act(self.fc1(x)))


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    # (..., L, heads * dh) -> (..., heads, L, dh) for any leading dims; with the field-major
    # layout a contiguous chunk of the feature axis is a whole number of fields.
    return x.unflatten(-1, (heads, x.shape[-1] // heads)).transpose(-3, -2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    # (..., heads, L, dh) -> (..., L, heads * dh)
    return x.transpose(-3, -2).flatten(-2)


class RegularMultiheadAttention(RepModule):
    """Multi-head attention between regular-field tokens (self or cross).

    ``forward(x, context=None, attn_mask=None)``: queries ``x`` ``(..., L, fields*u)``,
    keys/values ``context`` ``(..., S, kv_fields*u)`` (defaults to ``x``) with the same
    leading dims (any number, none included); output ``(..., L, fields*u)``; fields laid
    out ``(..., C, u)``.  Q, K, V and the output projection are block-circulant; each head
    owns ``fields/heads`` whole fields, so its score q.k = sum_g q[g].k[g] is the geometric
    inner product and is invariant; the output then transforms like V: with g acting on
    every token of x and context, ``f(rho(g) x, rho(g) c) = rho(g) f(x, c)``.
    ``attn_mask`` is passed to ``scaled_dot_product_attention`` (bool, True = attend, or
    additive float), shape ``(L, S)`` or ``(..., heads, L, S)`` with size-1 axes allowed;
    other shapes raise ``ValueError``.

    In self-attention (no ``context``, or ``context is x``) Q, K and V are computed by
    one fused block-circulant layer whose weight is the concatenation of the three
    (``cat([q.weight, k.weight, v.weight])`` along the output fields; same function,
    same parameters and ``state_dict``), executed on the path of ``self.q`` (``path``:
    see :class:`cyclic.EquivariantLinear`).

    Representations: ``in_rep = out_rep = Rep.regular(u, fields)`` (queries and output),
    ``context_rep = Rep.regular(u, kv_fields)`` (keys/values).

    Args: fields: an all-regular :class:`cyclic.Rep` (canonical; ``u`` omitted, the rest by
    keyword) or the number of fields with ``u`` (legacy); heads: integer >= 1 dividing the
    fields; kv_fields: the context, an all-regular Rep or an integer >= 1 (default: the
    query fields); dropout: attention dropout probability in [0, 1] (training only).
    """

    def __init__(self, fields: int | Rep, heads: int, u: int | None = None, kv_fields: int | Rep | None = None,
                 dropout: float = 0.0, path: str = "auto"):
        super().__init__()
        fields, u = _resolve_fields(fields, u, "RegularMultiheadAttention",
                                    "rep" if isinstance(fields, Rep) else "fields")
        heads = check_int(heads, "heads")
        if isinstance(kv_fields, Rep):
            if kv_fields.u != u:
                raise ValueError(f"RegularMultiheadAttention: context_rep is a representation of C_{kv_fields.u}, the "
                                 f"queries of C_{u}")
            kv_fields = regular_fields(kv_fields, "RegularMultiheadAttention", "context_rep")
        kv_fields = fields if kv_fields is None else check_int(kv_fields, "kv_fields")
        if fields % heads:
            raise ValueError(f"heads must split on field boundaries: {fields} fields is not divisible by {heads} heads")
        self.fields, self.kv_fields, self.heads, self.u = fields, kv_fields, heads, check_order(u)
        self._set_reps(Rep.regular(self.u, fields), Rep.regular(self.u, fields))
        self.context_rep = Rep.regular(self.u, kv_fields)
        self.dropout = _check_dropout(dropout)
        self.q = RegularLinear(fields, fields, u, path=path)
        self.k = RegularLinear(kv_fields, fields, u, path=path)
        self.v = RegularLinear(kv_fields, fields, u, path=path)
        self.out = RegularLinear(fields, fields, u, path=path)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None, attn_mask=None) -> torch.Tensor:
        """``x`` ``(..., L, fields*u)``, ``context`` ``(..., S, kv_fields*u)`` (None: self-attention on ``x``),
        ``attn_mask`` ``(L, S)`` or ``(..., heads, L, S)`` -> ``(..., L, fields*u)``."""
        self_attn = context is None or context is x
        context = x if context is None else context
        _check_sequence(x, self.fields, self.u, "RegularMultiheadAttention query")
        _check_fields(context, self.kv_fields, self.u, "RegularMultiheadAttention context")
        _check_context(context, x, self.kv_fields * self.u, "RegularMultiheadAttention")
        _check_mask(attn_mask, x.shape[:-2], self.heads, x.shape[-2], context.shape[-2], "RegularMultiheadAttention")
        if self_attn and self.kv_fields == self.fields and all(m.bias is not None for m in (self.q, self.k, self.v)):
            q, k, v = self._qkv(x).chunk(3, dim=-1)
        else:
            q, k, v = self.q(x), self.k(context), self.v(context)
        q, k, v = (_split_heads(t, self.heads) for t in (q, k, v))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(_merge_heads(y))

    @classmethod
    def from_rep(cls, rep: Rep, heads: int, context_rep: Rep | None = None, *, dropout: float = 0.0,
                 path: str = "auto") -> "RegularMultiheadAttention":
        """Build from the all-regular query rep ``rep`` and (cross-attention) ``context_rep``."""
        if not isinstance(rep, Rep):
            raise ValueError(f"RegularMultiheadAttention.from_rep expects a cyclic.Rep, got {type(rep).__name__}")
        if context_rep is not None and not isinstance(context_rep, Rep):
            raise ValueError(f"RegularMultiheadAttention.from_rep: context_rep must be a cyclic.Rep or None, got "
                             f"{type(context_rep).__name__}")
        return cls(rep, heads, kv_fields=context_rep, dropout=dropout, path=path)

    def _equivariance_inputs(self, probe, batch, gen, dtype):
        # cross-attention (x, context), both rotated by g; plus self-attention (the fused
        # Q/K/V path) when the context has the query width
        x = self.in_rep.randn(batch, 3, generator=gen, dtype=dtype)
        c = self.context_rep.randn(batch, 4, generator=gen, dtype=dtype)
        act = lambda g, xc: (self.in_rep.act(g, xc[0]), self.context_rep.act(g, xc[1]))  # noqa: E731
        checks = [(lambda xc: probe(xc[0], xc[1]), act, self.out_rep, (x, c))]
        if self.kv_fields == self.fields:
            checks.append((probe, self.in_rep, self.out_rep, x))
        return checks

    def _qkv(self, x: torch.Tensor) -> torch.Tensor:
        """Fused Q/K/V projection of ``x`` ``(..., fields*u)`` -> ``(..., 3*fields*u)``."""
        lins = (self.q, self.k, self.v)
        params = [p for m in lins for p in (m.weight, m.bias)]
        cat = lambda: (torch.cat([m.weight for m in lins]), torch.cat([m.bias for m in lins]))  # noqa: E731
        if self.q.path != "dense" and self.q._use_fourier(x):
            return _fourier_apply(x, *_memoised(self, "fourier", params, lambda: _fourier_weights(*cat())), self.u)

        def dense():
            w, b = cat()
            return circulant_expand(w), _repeat_fields(b, self.u)
        return F.linear(x, *_memoised(self, "dense", params, dense))


class InvariantQKAttention(RepModule):
    """Cross-attention from regular-field queries to invariant context tokens.

    ``forward(x, context, attn_mask=None)``: ``x`` ``(..., L, fields*u)`` regular (fields
    laid out ``(..., C, u)``), ``context`` ``(..., S, ctx_dim)`` invariant, same leading
    dims (any number, none included); output ``(..., L, fields*u)``.  Q = pool(x)
    projected to ``qk_dim`` trivial channels (regular -> trivial), K = plain linear of the
    context (trivial -> trivial), V = context broadcast to regular fields (trivial ->
    regular); scores and V are invariant, so the output is invariant,
    ``f(rho_reg(g) x, c) = f(x, c)``, and adding it to an equivariant residual stream
    keeps it equivariant (paper Sec. 3.3, Q/K "projected to the trivial representation
    ... while V remains in regular representation").  ``attn_mask`` as in
    :class:`RegularMultiheadAttention`.

    Representations: ``in_rep = out_rep = Rep.regular(u, fields)``, ``context_rep =
    Rep.trivial(u, ctx_dim)``.  Args: ``fields``: an all-regular :class:`cyclic.Rep`
    (canonical; ``u`` omitted, the rest by keyword) or the number of fields with ``u``
    (legacy); ``ctx_dim``: an int >= 1 or a trivial Rep (``"Dx0"``); ``qk_dim``: trivial
    Q/K channels (default ``fields``), ``heads`` dividing it and ``fields``.
    """

    def __init__(self, fields: int | Rep, heads: int, u: int | None = None, ctx_dim: int | Rep | None = None,
                 qk_dim: int | None = None, dropout: float = 0.0):
        super().__init__()
        fields, u = _resolve_fields(fields, u, "InvariantQKAttention", "rep" if isinstance(fields, Rep) else "fields")
        if ctx_dim is None:
            raise ValueError("InvariantQKAttention needs ctx_dim, the width of the invariant context tokens")
        ctx_dim = trivial_dim(ctx_dim, "InvariantQKAttention", "context_rep", u)
        heads, ctx_dim = check_int(heads, "heads"), check_int(ctx_dim, "ctx_dim")
        qk_dim = fields if qk_dim is None else check_int(qk_dim, "qk_dim")
        if qk_dim % heads or fields % heads:
            raise ValueError(f"qk_dim={qk_dim} and fields={fields} must both be divisible by heads={heads}")
        self.fields, self.heads, self.u, self.ctx_dim = fields, heads, check_order(u), ctx_dim
        self.dropout = _check_dropout(dropout)
        self.q = EquivariantLinear(Rep.regular(u, fields), Rep.trivial(u, qk_dim))
        self.k = nn.Linear(ctx_dim, qk_dim)
        self.v = EquivariantLinear(Rep.trivial(u, ctx_dim), Rep.regular(u, fields))
        self.out = RegularLinear(fields, fields, u)
        self._set_reps(Rep.regular(self.u, fields), Rep.regular(self.u, fields))
        self.context_rep = Rep.trivial(self.u, ctx_dim)

    @classmethod
    def from_rep(cls, rep: Rep, heads: int, context_rep: Rep | int, *, qk_dim: int | None = None,
                 dropout: float = 0.0) -> "InvariantQKAttention":
        """Build from the all-regular query rep and the invariant context (trivial Rep or width)."""
        if not isinstance(rep, Rep):
            raise ValueError(f"InvariantQKAttention.from_rep expects a cyclic.Rep, got {type(rep).__name__}")
        return cls(rep, heads, ctx_dim=context_rep, qk_dim=qk_dim, dropout=dropout)

    def _equivariance_inputs(self, probe, batch, gen, dtype):
        # the context is invariant: it stays fixed while g acts on the queries
        x = self.in_rep.randn(batch, 3, generator=gen, dtype=dtype)
        c = self.context_rep.randn(batch, 4, generator=gen, dtype=dtype)
        return [(lambda t: probe(t, c), self.in_rep, self.out_rep, x)]

    def forward(self, x: torch.Tensor, context: torch.Tensor, attn_mask=None) -> torch.Tensor:
        """``x`` ``(..., L, fields*u)``, invariant ``context`` ``(..., S, ctx_dim)`` -> ``(..., L, fields*u)``
        (invariant)."""
        _check_sequence(x, self.fields, self.u, "InvariantQKAttention query")
        if not isinstance(context, torch.Tensor) or context.ndim == 0 or context.shape[-1] != self.ctx_dim:
            raise ValueError(f"InvariantQKAttention expected invariant context with last axis {self.ctx_dim}, "
                             f"i.e. (..., S, {self.ctx_dim}), got {_shape(context)}")
        _check_context(context, x, self.ctx_dim, "InvariantQKAttention")
        _check_mask(attn_mask, x.shape[:-2], self.heads, x.shape[-2], context.shape[-2], "InvariantQKAttention")
        q, k, v = (_split_heads(t, self.heads) for t in (self.q(x), self.k(context), self.v(context)))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(_merge_heads(y))


class GroupPool(RepModule):
    """Pool regular fields over the group axis: ``(..., C*u)`` -> ``(..., C)`` invariants
    (fields laid out ``(..., C, u)``, any leading dims): ``f(rho_reg(g) x) = f(x)``, i.e.
    ``in_rep = Rep.regular(u, C)``, ``out_rep = Rep.trivial(u, C)``.

    ``mode="mean"`` or ``"max"``; both are invariant because rho_reg(g) permutes the
    u entries of each field.  Canonical: ``GroupPool(rep)`` / ``GroupPool.from_rep(rep)``
    with an all-regular ``rep`` (the width is then checked); the legacy ``GroupPool(u)``
    is rep-agnostic (any number of fields, ``in_rep is None``).
    """

    def __init__(self, u: int | Rep, mode: str = "mean"):
        super().__init__()
        if mode not in ("mean", "max"):
            raise ValueError(f"GroupPool mode must be 'mean' or 'max', got {mode!r}")
        if isinstance(u, Rep):
            fields, u = regular_fields(u, "GroupPool", "rep"), u.u
            self._set_reps(Rep.regular(u, fields), Rep.trivial(u, fields))
        else:
            self._set_reps(None, None)
        self.u, self.mode = check_order(u), mode

    @classmethod
    def from_rep(cls, rep: Rep, mode: str = "mean") -> "GroupPool":
        """Build from an all-regular ``rep`` (``ValueError`` otherwise)."""
        if not isinstance(rep, Rep):
            raise ValueError(f"GroupPool.from_rep expects a cyclic.Rep, got {type(rep).__name__}")
        return cls(rep, mode)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., C*u)`` -> ``(..., C)``: mean or max over each field's u entries."""
        rep = self.__dict__.get("in_rep")
        if rep is not None:
            _check_fields(x, rep.num_regular_fields, self.u, "GroupPool")
        elif not isinstance(x, torch.Tensor) or x.ndim == 0 or x.shape[-1] % self.u:
            raise ValueError(f"GroupPool expected regular features (..., C*{self.u}), got {_shape(x)}: the last axis "
                             f"is not a whole number of regular fields of C_{self.u} (size {self.u} each)")
        f = to_fields(x, self.u)
        return f.mean(-1) if self.mode == "mean" else f.amax(-1)
