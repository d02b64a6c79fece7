"""Tensor products of C_u fields and their exact Clebsch-Gordan decomposition.

For two representations rho_x, rho_y (any :class:`~cyclic.reps.Rep`), the bilinear map

    B(x, y) = C (x (x) y),     B(rho_x(g) x, rho_y(g) y) = rho_out(g) B(x, y)  for all g,

with C an orthogonal change of basis of R^(dx*dy), so ``|B(x, y)| = |x| |y|``.  C is built
block pair by block pair; every output coordinate is a sum of at most two products
``c * x_i * y_j`` (c in {+-1, +-1/sqrt 2}, or the entries of rho(j) for regular x 2-D pairs).

1. Each non-regular input block is first written in canonical irreps (rho_w, 0 <= w <= u//2,
   conventions of :mod:`cyclic.reps`): rho_w is kept; ``R_w`` with w' = w mod u is two
   trivials (w' = 0), two sign irreps (2w' = u), rho_w' (0 < w' < u/2) or, for u/2 < w' < u,
   ``F rho_(u-w') F`` with F = diag(1, -1) (since R(-phi) = F R(phi) F): coordinates
   (a, -b) in rho_(u-w').
2. Irrep x irrep, frequencies a, b (theta = 2*pi*g/u):

   * 1-D x 1-D (characters 1 or (-1)^g): the product, a 1-D irrep (sign x sign = trivial).
   * trivial x rho_b: y itself times x.
   * sign x rho_b (0 < b < u/2): (-1)^g R(b theta) = R((b + u/2) theta) = F R((u/2 - b) theta) F,
     so ``(x y_1, -x y_2)`` is in rho_(u/2 - b).
   * rho_a x rho_b (2-D x 2-D): with xi = x_1 + i x_2 -> e^{i a theta} xi and eta likewise,
     xi * eta turns at a + b and xi * conj(eta) at a - b:

         s = (x1 y1 - x2 y2, x1 y2 + x2 y1) / sqrt 2    at frequency a + b
         d = (x1 y1 + x2 y2, x2 y1 - x1 y2) / sqrt 2    at frequency a - b

     each folded: f' = f mod u; f' = 0 -> two trivials, 2f' = u -> two sign irreps,
     f' < u/2 -> rho_f', f' > u/2 -> negate the second coordinate, rho_(u - f').
3. Regular x anything: reg (x) V = dim(V) regular fields, exactly
   ``z[a, j] = x_j (rho_V(j)^T y)_a``  (a = 0..dim V - 1, j the group index): under g,
   ``z'[a, j] = x_(j-g) (rho_V(j)^T rho_V(g) y)_a = z[a, j - g]``.  For V = reg this is
   ``z[a, j] = x_j y_(j+a)``.  V (x) reg likewise with the roles swapped.

Output order: canonical irreps sorted by frequency (``"m0x0 + m1x1 + ... "``), then the
regular fields, so ``out_rep`` is a canonical spec.  The output multiplicities are those
of the character product chi_x(g) chi_y(g) (tested).

>>> import torch
>>> from cyclic import Rep
>>> out, tp = tensor_product(Rep("1x1", 8), Rep("1x2", 8))
>>> str(out)                                   # 1 (x) 2 = 1 + 3
'1x1 + 1x3'
>>> x, y = torch.randn(2), torch.randn(2)
>>> lhs = tp(Rep("1x1", 8).act(3, x), Rep("1x2", 8).act(3, y))
>>> bool(torch.allclose(lhs, out.act(3, tp(x, y)), atol=1e-6))
True
>>> str(tensor_product(Rep("1x2", 4), Rep("1x1", 4))[0])   # sign x vector = vector (u/2 - 1 = 1)
'1x1'
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from torch import nn

from .linear import EquivariantLinear
from .reps import Block, Rep

__all__ = ["tensor_product", "TensorProduct", "EquivariantBilinear"]

_S = 1.0 / math.sqrt(2.0)


def _canonical(b: Block, u: int) -> list[tuple[int, np.ndarray]]:
    """A non-regular block as canonical irreps: list of (w, Q) with Q (d_w, d_block),
    ``Q rho_block(g) = rho_w(g) Q``; the Q's stack to an orthogonal matrix."""
    if b.kind == "irrep":
        return [(b.w, np.eye(b.dim(u)))]
    w = b.w % u  # "rot": R_w
    if w == 0 or 2 * w == u:
        k = 0 if w == 0 else u // 2
        return [(k, np.array([[1.0, 0.0]])), (k, np.array([[0.0, 1.0]]))]
    if 2 * w < u:
        return [(w, np.eye(2))]
    return [(u - w, np.diag([1.0, -1.0]))]


def _fold(f: int, u: int, rows: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Rows (2, n) spanning a 2-D space rotating as R(f theta): canonical pieces."""
    f = f % u
    if f == 0:
        return [(0, rows[:1]), (0, rows[1:])]
    if 2 * f == u:
        return [(u // 2, rows[:1]), (u // 2, rows[1:])]
    if 2 * f < u:
        return [(f, rows)]
    return [(u - f, np.stack([rows[0], -rows[1]]))]


def _irrep_pair(a: int, b: int, u: int) -> list[tuple[int, np.ndarray]]:
    """rho_a (x) rho_b as canonical pieces (w, C) with C (d_w, d_a * d_b) acting on the
    row-major outer product vec(x y^T)."""
    da, db = Block("irrep", a).dim(u), Block("irrep", b).dim(u)
    if da == 1 and db == 1:
        return [(0 if a == b else u // 2, np.ones((1, 1)))]   # characters in {1, (-1)^g}
    if da == 1 or db == 1:
        one, two = (a, b) if da == 1 else (b, a)
        # vec index of (x_i y_j) is i*db + j; with the 1-D factor the two products are
        # simply coordinates 0 and 1 of the 2-D factor
        if one == 0:
            return [(two, np.eye(2))]
        return [(u // 2 - two, np.diag([1.0, -1.0]))]   # sign x rho_two
    # 2 x 2: vec = (x1y1, x1y2, x2y1, x2y2)
    s = _S * np.array([[1.0, 0.0, 0.0, -1.0], [0.0, 1.0, 1.0, 0.0]])
    d = _S * np.array([[1.0, 0.0, 0.0, 1.0], [0.0, -1.0, 1.0, 0.0]])
    return _fold(a + b, u, s) + _fold(a - b, u, d)


def _block_pair(bx: Block, by: Block, u: int):
    """Pieces (key, C) of bx (x) by with C (d_piece, dx * dy) on vec(x y^T); key is the
    canonical irrep frequency w, or "reg" for a regular field."""
    dx, dy = bx.dim(u), by.dim(u)
    if bx.kind == "reg" or by.kind == "reg":
        # z[a, j] = x_j (rho_V(j)^T y)_a   (x regular), or with x and y swapped
        swap = bx.kind != "reg"
        other = bx if swap else by
        dv = other.dim(u)
        R = other.matrices(u)  # (u, dv, dv)
        pieces = []
        for a in range(dv):
            C = np.zeros((u, dx, dy))
            for j in range(u):
                row = R[j].T[a]            # (rho_V(j)^T)_a, over V's coordinates
                if swap:
                    C[j, :, j] = row        # y regular: z[a, j] = y_j (rho_x(j)^T x)_a
                else:
                    C[j, j, :] = row
            pieces.append(("reg", C.reshape(u, dx * dy)))
        return pieces
    pieces = []
    for wa, Qa in _canonical(bx, u):
        for wb, Qb in _canonical(by, u):
            for w, C in _irrep_pair(wa, wb, u):
                pieces.append((w, C @ np.kron(Qa, Qb)))
    return pieces


def _clean(C: np.ndarray) -> np.ndarray:
    C = np.where(np.abs(C) < 1e-13, 0.0, C)
    return np.where(np.abs(np.abs(C) - 1.0) < 1e-13, np.sign(C), C) + 0.0


@lru_cache(maxsize=None)
def _plan(u: int, x_terms, y_terms):
    """(out spec, I, J, coef) with out[o] = sum_t coef[o, t] x[I[o, t]] y[J[o, t]]."""
    def starts(terms):
        out, at = [], 0
        for m, b in terms:
            out.append(at)
            at += m * b.dim(u)
        return out

    pieces = []  # (sort key, order, rows: one list of (i, j, c) per output coordinate)
    for (mx, bx), sx in zip(x_terms, starts(x_terms)):
        ddx = bx.dim(u)
        for (my, by), sy in zip(y_terms, starts(y_terms)):
            ddy = by.dim(u)
            block = _block_pair(bx, by, u)
            for cx in range(mx):
                for cy in range(my):
                    ox, oy = sx + cx * ddx, sy + cy * ddy
                    for key, C in block:
                        C = _clean(C).reshape(-1, ddx, ddy)
                        rows = []
                        for r in range(C.shape[0]):
                            nz = np.argwhere(C[r] != 0.0)
                            rows.append([(ox + int(i), oy + int(j), float(C[r, i, j])) for i, j in nz])
                        pieces.append(((1, 0) if key == "reg" else (0, key), len(pieces), rows))
    pieces.sort(key=lambda p: (p[0], p[1]))
    counts: dict = {}
    for k, _, _ in pieces:
        counts[k] = counts.get(k, 0) + 1
    spec = " + ".join(f"{n}x{'reg' if k == (1, 0) else k[1]}" for k, n in sorted(counts.items()))
    rows = [r for _, _, rs in pieces for r in rs]
    T = max((len(r) for r in rows), default=1)
    n = len(rows)
    I = np.zeros((n, T), dtype=np.int64)
    J = np.zeros((n, T), dtype=np.int64)
    Cf = np.zeros((n, T))
    for o, r in enumerate(rows):
        for t, (i, j, c) in enumerate(r):
            I[o, t], J[o, t], Cf[o, t] = i, j, c
    for a in (I, J, Cf):
        a.setflags(write=False)
    return spec, I, J, Cf


class TensorProduct(nn.Module):
    """The exact equivariant bilinear map ``B: V_x x V_y -> V_out`` (no parameters).

    ``forward(x, y)``: ``x`` ``(..., x_rep.dim)``, ``y`` ``(..., y_rep.dim)`` with
    broadcastable leading dims -> ``(..., out_rep.dim)``; regular blocks in the usual
    ``(..., channels, u)`` layout.  Contract: ``B(rho_x(g) x, rho_y(g) y) = rho_out(g) B(x, y)``
    for every g, to float round-off (coefficients rounded once from float64 to the input
    dtype), and ``|B(x, y)| = |x| |y|`` (C is orthogonal).  See the module docstring for
    the decomposition.  For feature maps ``(..., dim, H, W)`` move the channel axis last.
    """

    def __init__(self, x_rep: Rep, y_rep: Rep):
        super().__init__()
        if not isinstance(x_rep, Rep) or not isinstance(y_rep, Rep):
            raise ValueError(f"x_rep and y_rep must be cyclic.Rep, got {type(x_rep).__name__} and {type(y_rep).__name__}")
        if x_rep.u != y_rep.u:
            raise ValueError(f"mismatched group orders: x_rep is a representation of C_{x_rep.u}, y_rep of C_{y_rep.u}")
        self.x_rep, self.y_rep, self.u = x_rep, y_rep, x_rep.u
        spec, I, J, C = _plan(self.u, x_rep.terms, y_rep.terms)
        self.out_rep = Rep(spec, self.u)
        self.register_buffer("_i", torch.from_numpy(I.copy()), persistent=False)
        self.register_buffer("_j", torch.from_numpy(J.copy()), persistent=False)
        self._coef64 = torch.from_numpy(C.copy())  # float64 original (not a buffer: never downcast/upcast)
        self._coef_cache: dict = {}

    def coefficients(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """``(out_dim, T)`` coefficients: ``out[o] = sum_t coef[o, t] x[I[o, t]] y[J[o, t]]``."""
        key = (dtype, torch.device(device) if device is not None else torch.device("cpu"))
        c = self._coef_cache.get(key)
        if c is None:
            c = self._coef_cache[key] = self._coef64.to(dtype=dtype, device=key[1])
        return c

    def dense(self, dtype=torch.float64) -> torch.Tensor:
        """The dense ``(out_dim, x_dim, y_dim)`` tensor C: ``B(x, y)_o = sum_ij C[o, i, j] x_i y_j``."""
        n, T = self._i.shape
        D = torch.zeros(n, self.x_rep.dim, self.y_rep.dim, dtype=dtype)
        o = torch.arange(n).repeat_interleave(T)
        D.index_put_((o, self._i.reshape(-1).cpu(), self._j.reshape(-1).cpu()),
                     self.coefficients(dtype).reshape(-1), accumulate=True)
        return D

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``x`` ``(..., x_rep.dim)``, ``y`` ``(..., y_rep.dim)`` (broadcastable leading dims) -> ``(...,
        out_rep.dim)``."""
        self.x_rep.check(x, "x")
        self.y_rep.check(y, "y")
        c = self.coefficients(torch.promote_types(x.dtype, y.dtype), x.device)
        return (x[..., self._i] * y[..., self._j] * c).sum(-1)

    def extra_repr(self) -> str:
        return f"({self.x_rep}) (x) ({self.y_rep}) -> {self.out_rep} (C_{self.u})"


def tensor_product(x_rep: Rep, y_rep: Rep) -> tuple[Rep, TensorProduct]:
    """``(out_rep, B)``: the decomposition of rho_x (x) rho_y into canonical irreps (sorted
    by frequency) and regular fields, and the exact equivariant bilinear map
    :class:`TensorProduct` onto it.

    >>> out, _ = tensor_product(Rep("1x1 + 1xreg", 6), Rep("1x3", 6))
    >>> str(out)          # 1 (x) sign = rho_(3-1) = rho_2;  reg (x) sign = reg
    '1x2 + 1xreg'
    """
    tp = TensorProduct(x_rep, y_rep)
    return tp.out_rep, tp


class EquivariantBilinear(nn.Module):
    """Learnable equivariant bilinear layer ``f(x, y) = L(B(x, y))``: the exact tensor
    product :class:`TensorProduct` followed by :class:`~cyclic.linear.EquivariantLinear`
    from its ``out_rep`` to ``out_rep``.  Every equivariant bilinear map V_x x V_y -> V_out
    is of this form (B is an isomorphism onto V_x (x) V_y), so the parametrisation is
    complete.  Contract: ``f(rho_x(g) x, rho_y(g) y) = rho_out(g) f(x, y)``.
    """

    def __init__(self, x_rep: Rep, y_rep: Rep, out_rep: Rep, bias: bool = False):
        super().__init__()
        self.tp = TensorProduct(x_rep, y_rep)
        if not isinstance(out_rep, Rep):
            raise ValueError(f"out_rep must be a cyclic.Rep, got {type(out_rep).__name__}")
        self.x_rep, self.y_rep, self.out_rep = x_rep, y_rep, out_rep
        self.linear = EquivariantLinear(self.tp.out_rep, out_rep, bias=bias)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``x`` ``(..., x_rep.dim)``, ``y`` ``(..., y_rep.dim)`` -> ``(..., out_rep.dim)``: ``linear(tp(x, y))``."""
        return self.linear(self.tp(x, y))
