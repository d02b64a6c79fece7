"""Representations of C_u and their direct sums (paper Sec. 3.1, "Representations").

A representation rho maps each group element g to an orthogonal matrix rho(g) with
rho(g) rho(h) = rho(gh).  We use four kinds of building blocks, written as tokens
in a compact spec string (in the spirit of e3nn's ``Irreps``):

``"0"``        the trivial rep rho_0: a scalar, rho_0(g) = 1.
``"w"``        the real irrep rho_w for 1 <= w <= u//2: the 2x2 rotation by w*theta_g,
               except that for even u, w = u/2 is the 1-D sign rep (-1)^g.
``"Rw"``       the 2-D rotation rep at frequency w >= 0 for *any* u: always 2x2,
               R(w*theta_g). It equals the irrep rho_w when 0 < w < u/2 and is
               reducible otherwise (R1 of C_2 is two copies of the sign rep).
               Physical vectors use it: an (x, y) offset is "R1" for every u.
``"reg"``      the regular rep rho_reg: R^u with rho_reg(g) cyclically shifting the
               coordinates, (rho_reg(g) x)[j] = x[(j - g) mod u].  It is *reducible*:
               it contains every irrep rho_w once (see :meth:`Rep.multiplicities`).

Each token is a :class:`Block` (kind ``"irrep"``, ``"rot"`` or ``"reg"``); only
``"irrep"`` blocks are irreducible (:meth:`Block.is_irreducible`).  ``Irrep`` is the
historic name of ``Block``, an alias kept for existing code.

A spec is a sum of ``MULTxTOKEN`` terms, in vector order, e.g.
``"3x0 + 2x1 + 1x2 + 4xreg"``.  A block of multiplicity m occupies m*d
consecutive coordinates laid out field-major: copy c, coordinate a sits at index
``offset + c*d + a``.  For ``reg`` this is the project-wide layout ``(..., channels, u)``
with the group index last.

>>> rep = Rep("3x0 + 2x1 + 4xreg", u=8)
>>> rep.dim, str(rep)
(39, '3x0 + 2x1 + 4xreg')
>>> M = rep.matrices()          # (u, dim, dim), one orthogonal matrix per element
>>> bool(torch.allclose(M[3] @ M[6], M[(3 + 6) % 8], atol=1e-6))
True
>>> Rep("1xR1 + 3x0", u=2).dim   # a 2-D vector rotating by 180 degrees under C_2
5
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from .group import check_element, check_int, check_order

__all__ = ["Block", "Irrep", "Rep", "regular_to_irreps_basis", "block_matrix"]


@dataclass(frozen=True)
class Block:
    """One building block of a representation spec: a term ``m x TOKEN`` of a
    :class:`Rep` is ``m`` copies of one ``Block``.

    A block is *not* necessarily irreducible: kind ``"irrep"`` is the real irrep rho_w
    (irreducible), kind ``"rot"`` the 2-D rotation ``R_w`` (reducible when w = 0 or
    2w = 0 mod u, see the module docstring) and kind ``"reg"`` the u-dimensional regular
    representation, which is the direct sum of all irreps (never irreducible for u > 1).
    :meth:`is_irreducible` tells which.

    Attributes:
        kind: ``"irrep"`` (rho_w), ``"rot"`` (R_w, 2-D rotation at frequency w) or ``"reg"``.
        w: the frequency (ignored for ``"reg"``; stored as 0).

    >>> Block.regular().dim(8), Block.regular().is_irreducible(8)
    (8, False)
    >>> Block.irrep(1).is_irreducible(8), Block.rot(4).is_irreducible(8)
    (True, False)
    """

    kind: str
    w: int = 0

    def __post_init__(self):
        if self.kind not in ("irrep", "rot", "reg"):
            raise ValueError(f"Block kind must be 'irrep', 'rot' or 'reg', got {self.kind!r}")
        object.__setattr__(self, "w", 0 if self.kind == "reg" else check_int(self.w, "frequency w", 0))

    # -- named constructors -------------------------------------------------------------
    @classmethod
    def irrep(cls, w: int) -> "Block":
        """The real irrep rho_w (token ``"w"``), 0 <= w <= u//2."""
        return cls("irrep", w)

    @classmethod
    def rot(cls, w: int) -> "Block":
        """The 2-D rotation block ``R_w`` (token ``"Rw"``), any w >= 0."""
        return cls("rot", w)

    @classmethod
    def regular(cls) -> "Block":
        """The regular representation (token ``"reg"``): u coordinates, cyclically shifted."""
        return cls("reg")

    def is_irreducible(self, u: int) -> bool:
        """Whether the block is an irreducible (real) representation of C_u: rho_w always;
        ``R_w`` only when ``w mod u`` is neither 0 nor u/2; the regular block only for u = 1
        (where it is the trivial rep)."""
        u = check_order(u)
        if self.kind == "irrep":
            return True
        if self.kind == "reg":
            return u == 1
        return self.w % u != 0 and 2 * (self.w % u) != u

    def dim(self, u: int) -> int:
        """Dimension of the block for the group order u."""
        if self.kind == "reg":
            return u
        if self.kind == "rot":
            return 2
        return 1 if (self.w == 0 or 2 * self.w == u) else 2

    def token(self) -> str:
        """The spec token of the block: ``"reg"``, ``"Rw"`` or the frequency ``"w"``."""
        return {"reg": "reg", "rot": f"R{self.w}", "irrep": f"{self.w}"}[self.kind]

    def matrices(self, u: int) -> np.ndarray:
        """All matrices of the block, float64 array (u, d, d); entry g is rho(g)."""
        return _block_matrices(self.kind, self.w, u)


#: Historic name of :class:`Block`, kept so existing code (``Irrep("reg")``,
#: ``isinstance(b, Irrep)``, ``from cyclic import Irrep``) works unchanged: it is the same
#: class, so instances, equality, hashing and ``isinstance`` are identical.  The name is
#: misleading -- a block need not be irreducible (the regular one never is for u > 1) --
#: so new code says ``Block``; :meth:`Block.is_irreducible` answers the question the old
#: name begged.
Irrep = Block


@lru_cache(maxsize=None)
def _block_matrices(kind: str, w: int, u: int) -> np.ndarray:
    g = np.arange(u)
    theta = 2.0 * np.pi * g / u
    if kind == "reg":
        # (rho_reg(g))[j, k] = 1 iff j = k + g mod u: a cyclic shift by g.
        eye = np.eye(u)
        out = np.stack([np.roll(eye, k, axis=0) for k in range(u)])
    elif kind == "irrep" and (w == 0 or 2 * w == u):
        out = np.cos(w * theta).round().reshape(u, 1, 1)  # 1 or (-1)^g
    else:
        c, s = np.cos(w * theta), np.sin(w * theta)
        # exact zeros/ones at quarter turns (cos(pi/2) is 6e-17 in floating point)
        c, s = (np.where(np.abs(v) < 1e-12, 0.0, np.where(np.abs(np.abs(v) - 1) < 1e-12, np.sign(v), v)) for v in (c, s))
        out = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    out.setflags(write=False)
    return out


_TERM = re.compile(r"^\s*(?:(\d+)\s*x\s*)?(reg|R\d+|\d+)\s*$")


def _parse(spec: str, u: int) -> tuple[tuple[int, Block], ...]:
    if not isinstance(spec, str):
        raise ValueError(f"a representation spec must be a string like '2x0 + 1x1 + 4xreg', got {spec!r}")
    terms = []
    if spec.strip() == "":
        return ()
    for part in spec.split("+"):
        m = _TERM.match(part)
        if m is None:
            raise ValueError(
                f"cannot parse term {part.strip()!r} of representation spec {spec!r}: expected "
                "'MULTxTOKEN' with TOKEN one of 'reg', a frequency like '1', or 'R1' (e.g. '3x0 + 2xreg')"
            )
        mult = int(m.group(1)) if m.group(1) is not None else 1
        tok = m.group(2)
        if tok == "reg":
            block = Block("reg")
        elif tok.startswith("R"):
            block = Block("rot", int(tok[1:]))
        else:
            w = int(tok)
            if w > u // 2:
                raise ValueError(
                    f"irrep frequency w must satisfy 0 <= w <= u//2 = {u // 2} for C_{u}, got w={w} in {spec!r} "
                    f"(rho_w and rho_(u-w) are equivalent; use 'R{w}' for a 2-D rotation at frequency {w})"
                )
            block = Block("irrep", w)
        if mult > 0:
            terms.append((mult, block))
    return tuple(terms)


class Rep:
    """A direct sum of representation blocks of C_u, parsed from a spec string.

    ``Rep(spec, u)``; immutable, hashable, printable back to a canonical spec string,
    and addable (``Rep("1x0", 4) + Rep("2xreg", 4)``).  Vectors transform along the
    last axis: a tensor ``x`` of shape ``(..., dim)`` is acted on by
    ``x @ rho(g).T`` (see :meth:`act`).

    Args:
        spec: e.g. ``"3x0 + 2x1 + 1xR1 + 4xreg"`` (see the module docstring).
        u: group order, an integer >= 1.
    """

    def __init__(self, spec: str, u: int):
        self.u = check_order(u)
        self.terms = _parse(spec, self.u)

    # -- constructors -------------------------------------------------------------
    @classmethod
    def trivial(cls, u: int, mult: int = 1) -> "Rep":
        """``mult`` copies of rho_0 (invariant scalars); ``mult`` an integer >= 0."""
        return cls(f"{check_int(mult, 'multiplicity', 0)}x0", u)

    @classmethod
    def regular(cls, u: int, mult: int = 1) -> "Rep":
        """``mult`` regular fields, laid out ``(..., mult, u)`` field-major; ``mult`` >= 0."""
        return cls(f"{check_int(mult, 'multiplicity', 0)}xreg", u)

    @classmethod
    def irrep(cls, u: int, w: int, mult: int = 1) -> "Rep":
        """``mult`` copies of the real irrep rho_w, 0 <= w <= u//2."""
        return cls(f"{check_int(mult, 'multiplicity', 0)}x{check_int(w, 'frequency w', 0)}", u)

    # -- basic properties ----------------------------------------------------------
    @property
    def dim(self) -> int:
        """Total dimension sum_i mult_i * dim_i."""
        return sum(m * b.dim(self.u) for m, b in self.terms)

    def slices(self) -> list[slice]:
        """One ``slice`` of the vector per term, in order."""
        out, start = [], 0
        for m, b in self.terms:
            n = m * b.dim(self.u)
            out.append(slice(start, start + n))
            start += n
        return out

    @property
    def is_regular(self) -> bool:
        """True if the rep is only regular fields (``"Cxreg"``)."""
        return len(self.terms) > 0 and all(b.kind == "reg" for _, b in self.terms)

    @property
    def num_regular_fields(self) -> int:
        """Number of regular fields (the total multiplicity of ``reg`` terms)."""
        return sum(m for m, b in self.terms if b.kind == "reg")

    def __str__(self) -> str:
        return " + ".join(f"{m}x{b.token()}" for m, b in self.terms)

    def __repr__(self) -> str:
        return f"Rep({str(self)!r}, u={self.u})"

    def __eq__(self, other) -> bool:
        return isinstance(other, Rep) and self.u == other.u and self.terms == other.terms

    def __hash__(self) -> int:
        return hash((self.u, self.terms))

    def __add__(self, other: "Rep") -> "Rep":
        if not isinstance(other, Rep):
            return NotImplemented
        if other.u != self.u:
            raise ValueError(f"cannot add representations of different groups: C_{self.u} and C_{other.u}")
        return Rep(" + ".join(s for s in (str(self), str(other)) if s), self.u)

    # -- matrices --------------------------------------------------------------------
    def matrices(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """All representation matrices, shape ``(u, dim, dim)``; entry g is rho(g)."""
        return torch.tensor(_rep_matrices(self.u, self.terms), dtype=dtype, device=device)

    def matrix(self, g: int, dtype=torch.float32, device=None) -> torch.Tensor:
        """rho(g), shape ``(dim, dim)``, block diagonal in spec order."""
        g = check_element(g, self.u)
        return self.matrices(dtype, device)[g]

    def check(self, x: torch.Tensor, name: str = "input") -> None:
        """Raise ``ValueError`` unless the last axis of ``x`` has size ``dim``."""
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.ndim == 0 or x.shape[-1] != self.dim:
            raise ValueError(
                f"{name} feature dimension does not match the representation {self} of C_{self.u}: "
                f"expected last axis of size {self.dim}, got shape {tuple(x.shape)}"
            )

    def act(self, g: int, x: torch.Tensor) -> torch.Tensor:
        """Apply rho(g) to ``x`` of shape ``(..., dim)``: returns ``x @ rho(g).T``.

        Regular blocks are applied as cyclic shifts (``torch.roll``), which is exact
        and cheap; other blocks as small matrix products (in float64 precision for
        float64 ``x``).  Integer (and bool) tensors are accepted only where rho(g) has
        integer entries (permutations, quarter turns); otherwise ``ValueError`` -- the
        matrix would be truncated to integers.
        """
        self.check(x)
        g = check_element(g, self.u)
        parts = []
        for (m, b), sl in zip(self.terms, self.slices()):
            xb = x[..., sl]
            if b.kind == "reg":
                xb = torch.roll(xb.unflatten(-1, (m, self.u)), shifts=g, dims=-1).flatten(-2)
            else:
                d = b.dim(self.u)
                Mg = b.matrices(self.u)[g]
                if not (x.is_floating_point() or x.is_complex()) and not np.array_equal(Mg, np.round(Mg)):
                    raise ValueError(
                        f"rho({g}) of the block {b.token()} of C_{self.u} has non-integer entries; act on a floating "
                        f"tensor, not {x.dtype}")
                M = torch.tensor(Mg, dtype=x.dtype, device=x.device)
                xb = (xb.unflatten(-1, (m, d)) @ M.T).flatten(-2)
            parts.append(xb)
        return torch.cat(parts, dim=-1) if parts else x

    def randn(self, *shape, generator=None, dtype=torch.float32, device=None) -> torch.Tensor:
        """Random test features of shape ``(*shape, dim)``."""
        return torch.randn(*shape, self.dim, generator=generator, dtype=dtype, device=device)

    def invariant_basis(self) -> torch.Tensor:
        """Orthonormal basis of the fixed subspace {v : rho(g) v = v for all g}, shape
        ``(k, dim)`` float64.  Biases of equivariant maps live here: trivial
        components, and the constant vector on each regular field."""
        return torch.tensor(_invariant_basis(self.u, self.terms))

    def multiplicities(self) -> dict[int, int]:
        """Isotypic decomposition: how many copies of each real irrep rho_w
        (0 <= w <= u//2) the representation contains.  The regular rep contains
        each irrep once (Peter-Weyl for C_u, counted over R).

        >>> Rep("1xreg", 8).multiplicities()
        {0: 1, 1: 1, 2: 1, 3: 1, 4: 1}
        >>> Rep("2xR1", 2).multiplicities()
        {0: 0, 1: 4}
        """
        out = {w: 0 for w in range(self.u // 2 + 1)}
        for m, b in self.terms:
            if b.kind == "reg":
                for w in out:
                    out[w] += m
            elif b.kind == "irrep":
                out[b.w] += m
            else:  # R_w: frequency w reduced mod u into 0..u//2
                w = b.w % self.u
                w = min(w, self.u - w)
                if w == 0 or 2 * w == self.u:
                    out[w] += 2 * m
                else:
                    out[w] += m
        return out


@lru_cache(maxsize=None)
def _rep_matrices(u: int, terms) -> np.ndarray:
    mats = [np.kron(np.eye(m), b.matrices(u)[g]) for g in range(u) for m, b in terms] if terms else []
    if not terms:
        return np.zeros((u, 0, 0))
    per_g = []
    k = len(terms)
    for g in range(u):
        per_g.append(block_matrix(mats[g * k:(g + 1) * k]))
    out = np.stack(per_g)
    out.setflags(write=False)
    return out


def block_matrix(blocks) -> np.ndarray:
    """Block-diagonal float64 matrix from a list of square arrays."""
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        d = b.shape[0]
        out[i:i + d, i:i + d] = b
        i += d
    return out


@lru_cache(maxsize=None)
def _invariant_basis(u: int, terms) -> np.ndarray:
    M = _rep_matrices(u, terms)
    d = M.shape[-1]
    if d == 0:
        return np.zeros((0, 0))
    P = M.mean(0)  # Reynolds projector onto the fixed subspace (orthogonal reps)
    U, s, _ = np.linalg.svd(P)
    k = int((s > 0.5).sum())  # P is an orthogonal projector: singular values 0 or 1
    basis = U[:, :k].T
    # Make the basis deterministic and readable: one unit vector per trivial
    # coordinate, the normalised constant vector per regular field.
    basis = _canonical_rows(basis)
    basis.setflags(write=False)
    return basis


def _canonical_rows(B: np.ndarray) -> np.ndarray:
    """Row-reduce an orthonormal basis to a canonical orthonormal one (RREF + QR)."""
    if B.shape[0] == 0:
        return B
    R = B.copy()
    rows, cols = R.shape
    piv_r = 0
    for c in range(cols):
        if piv_r == rows:
            break
        p = piv_r + int(np.argmax(np.abs(R[piv_r:, c])))
        if abs(R[p, c]) < 1e-9:
            continue
        R[[piv_r, p]] = R[[p, piv_r]]
        R[piv_r] /= R[piv_r, c]
        for r in range(rows):
            if r != piv_r:
                R[r] -= R[r, c] * R[piv_r]
        piv_r += 1
    Q, _ = np.linalg.qr(R.T)
    Q = Q * np.sign(np.sum(Q * R.T, axis=0, keepdims=True) + 1e-300)
    return Q.T


@lru_cache(maxsize=None)
def _real_dft(u: int) -> np.ndarray:
    rows = [np.full(u, 1.0 / math.sqrt(u))]
    g = np.arange(u)
    for w in range(1, (u - 1) // 2 + 1):
        rows.append(np.sqrt(2.0 / u) * np.cos(2 * np.pi * w * g / u))
        rows.append(np.sqrt(2.0 / u) * np.sin(2 * np.pi * w * g / u))
    if u % 2 == 0:
        rows.append(np.cos(np.pi * g) / math.sqrt(u))
    Q = np.stack(rows)
    Q.setflags(write=False)
    return Q


def regular_to_irreps_basis(u: int, dtype=torch.float64) -> tuple[torch.Tensor, Rep]:
    """The real DFT: an orthogonal ``(u, u)`` matrix Q with

        Q rho_reg(g) Q^T = (rho_0 + rho_1 + ... + rho_{u//2})(g)   for all g,

    i.e. it changes the regular representation into its irreducible blocks, each
    real irrep appearing once.  Returns ``(Q, irreps)`` with ``irreps`` the
    block-diagonal target, e.g. ``"1x0 + 1x1 + 1x2 + 1x3 + 1x4"`` for C_8.

    Row 0 is the constant (mean) component; rows (2w-1, 2w) hold cos/sin at
    frequency w; for even u the last row is the alternating (sign) component.

    >>> Q, irreps = regular_to_irreps_basis(6)
    >>> str(irreps)
    '1x0 + 1x1 + 1x2 + 1x3'
    >>> reg = Rep("1xreg", 6).matrices(torch.float64)
    >>> bool(torch.allclose(Q @ reg[1] @ Q.T, irreps.matrices(torch.float64)[1], atol=1e-12))
    True
    """
    u = check_order(u)
    Q = torch.tensor(_real_dft(u), dtype=dtype)
    irreps = Rep(" + ".join(f"1x{w}" for w in range(u // 2 + 1)), u)
    return Q, irreps
