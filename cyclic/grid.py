"""Patch-grid geometry of C_u: token reassignment tau~, displacement and defect.

Paper Sec. 3.2 ("Token-level Frame Averaging") and Appendix "Equivariance Analysis",
"Geometric Characterization of the Defect" (Def. displacement, Prop. exact_cases,
Table tab:defect_values).

Conventions (used by every function here and by :mod:`cyclic.image`):

* A ViT on an image of n*p x n*p pixels with p x p patches gives N = n*n tokens.
  Token index ``i = row * n + col`` (row-major; row 0 is the **top** row of the image
  as displayed, col 0 the left column).  A token sequence has shape ``(..., N, D)``:
  the token axis is second to last unless a function says otherwise.
* Patch centre of token i, unit spacing, centred on the image centre:
  ``p_i = (x, y) = (col - (n-1)/2, (n-1)/2 - row)`` -- x to the right, **y up**.
* g = k in C_u acts on the plane by the counter-clockwise rotation R_k = R(2*pi*k/u).
  With y up this is counter-clockwise as displayed, the direction of
  ``torch.rot90(img, k, dims=(-2, -1))`` for u = 4 (see :func:`cyclic.image.rotate_image`).
* ``tau~(h)(i) = argmin_j || p_j - R_h p_i ||`` (nearest grid point; "Token-level Frame
  Averaging" / Notation tau~).  For u | 4 it is an exact permutation and a
  homomorphism, tau(g) o tau(h) = tau(g + h) (Prop. exact_cases (a)).

Schemes (``scheme=`` of every function here; :data:`SCHEMES`, default :data:`DEFAULT_SCHEME`
= ``"consistent"``).  Where R_h p_i is equally near two grid points (a tie: the 45-degree
rotations of a square grid put the diagonal patch centres exactly on a Voronoi edge) the
argmin has to pick one, and the two schemes pick differently:

* ``"paper"``: an independent argmin per group element h (the convention below).  Its tie
  winners are not rotation-consistent: for C_8, ``tau~(h + 2) != tau~(h) o tau(2)`` on a few
  tokens, so frame averaging is inexact even on the quarter turns.  Reproduces Table
  tab:defect_values (``python3 -m cyclic.defect --scheme paper``, the CLI's default).
* ``"consistent"``: the grid carries the subgroup K = C_u cap C_4 = {0, s, .., (c-1) s}
  exactly (``c, s = exact_subgroup(u)``).  For each coset representative h0 in [0, s) the
  argmin is taken only at the lowest-index token of every K-orbit of tokens and carried to
  the rest of the orbit by the exact quarter-turn permutations,
  ``tau~(h0)(tau(k) r) = tau(k) tau~(h0)(r)``; the other elements follow by
  ``tau~(h0 + j s) = tau~(h0) o tau(j s)``.  Then for every h and every k in K
  ``tau~(h + k) = tau~(h) o tau(k) = tau(k) o tau~(h)`` (the defect vanishes on every pair
  with an element of K, so frame averaging is exact on the quarter turns), every row is
  still a nearest-neighbour map (R_k is an isometry of the grid: same displacements), the
  rows on K are the exact permutations and, for u | 4 or u odd, the table equals the
  paper's bit for bit.  Only K-orbits are needed: no token but the centre of an odd grid is
  fixed by a quarter turn (and the centre has no tie), so the carried choice is well defined.
* ``"bilinear"``: not a permutation but a linear resampling (issue 21).  tau~(h) becomes the
  ``(N, N)`` matrix T(h) with ``T(h)[i, j] = L(p_j - clamp(R_h p_i))``, the bilinear "tent"
  kernel ``L(dx, dy) = max(0, 1 - |dx|) max(0, 1 - |dy|)``: output token i is the bilinear
  interpolation of the (at most) 4 patch centres around the rotated centre.  ``clamp`` clips
  each coordinate to the grid's hull ``[-(n-1)/2, (n-1)/2]`` (border padding; within one
  spacing of the hull the same as renormalising the weights over the neighbours inside it):
  a rotated corner token outside the hull takes the nearest border interpolation, as the
  nearest-neighbour schemes take the nearest border token.  Every row is a convex
  combination (rows sum to 1, constants are kept) with its weights' centroid at
  clamp(R_h p_i), so it reproduces linear
  token fields exactly and smooth ones to O(spacing^2) (nearest neighbour: O(spacing)).  L and
  clamp are invariant under the quarter turns, so mathematically ``T(h + k) = P(k) T(h) =
  T(h) P(k)`` for k in K (P(k) the exact permutation matrix); in floating point this is made
  exact by the consistent scheme's construction: rows are computed at the lowest-index token
  of every K-orbit for the coset representatives h0 in [0, s) and carried by the exact
  permutations, and on K every row is the exact permutation (weight 1.0).  Applied as a
  4-neighbour gather and weighted sum (the permutation schemes keep their index gather);
  :func:`token_resampling` gives the matrices of every scheme.

Numerical convention that reproduces Table tab:defect_values exactly: R_h p is computed
elementwise in float64 as ``(c*x - s*y, s*x + c*y)`` with ``c, s = cos, sin(2*pi*h/u)``
(exact 0/+-1 for multiples of 90 degrees, which only makes their delta exactly 0),
the distance as ``sqrt(dx*dx + dy*dy)`` and the argmin takes the first (lowest-index)
minimum.  For u = 8 on even grids the 45-degree images of the diagonal patch centres lie
exactly on a Voronoi edge (two nearest grid points); which one wins is decided by float64
rounding of this formula.  Other, mathematically equal, formulas (``torch.cdist``, squared
distances, rounding + clamping, exact tie-breaking to the lowest index) change the tie
winners and give a different count of non-zero pairs (and max m smaller by one).

>>> token_reassignment(2, 4)[1]          # 90 deg CCW: TL->BL, TR->TL, BL->BR, BR->TR
tensor([2, 0, 3, 1])
>>> x = torch.arange(4.).reshape(4, 1)   # tokens 0..3 of a 2 x 2 grid, D = 1
>>> rotate_tokens(x, 2, 4, 1).flatten()  # = patch order of torch.rot90 of the image
tensor([1., 3., 0., 2.])
>>> r = representation_defect(14, 8, scheme="paper")
>>> r.tokens, round(r.delta_max, 2), r.max_mismatch, round(r.defect_fro, 2), r.nonzero_pairs
(196, 2.74, 68, 11.66, 38)
>>> tau = token_reassignment(8, 8)                     # consistent: quarter turns carry the ties
>>> all(torch.equal(tau[(h + 2) % 8], tau[h][tau[2]]) for h in range(8))
True
>>> tau = token_reassignment(8, 8, scheme="paper")
>>> [int((tau[(h + 2) % 8] != tau[h][tau[2]]).sum()) for h in range(8)]
[0, 0, 0, 2, 0, 0, 0, 2]
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import torch

from .group import check_element, check_order

__all__ = [
    "check_grid", "grid_from_tokens", "patch_centers", "token_reassignment", "displacement",
    "max_displacement", "DefectReport", "representation_defect", "rotate_tokens", "align_tokens",
    "align_all_tokens", "SCHEMES", "PERMUTATION_SCHEMES", "DEFAULT_SCHEME", "check_scheme", "exact_subgroup",
    "token_resampling", "DEFECT_TOL",
]

#: the schemes whose tau~ is a nearest-neighbour index table (module docstring, "Schemes")
PERMUTATION_SCHEMES = ("consistent", "paper")
#: every token reassignment scheme: the tie-breakings and the bilinear resampling (module docstring, "Schemes")
SCHEMES = PERMUTATION_SCHEMES + ("bilinear",)
#: the scheme every function here uses unless told otherwise
DEFAULT_SCHEME = "consistent"
#: a row of a resampling defect D(g, h) counts as non-zero above this (absolute, float64 weights)
DEFECT_TOL = 1e-12


# ----------------------------------------------------------------------------- validation
def check_grid(n) -> int:
    """Validate a grid side n (an integer >= 1); returns it as ``int``.

    >>> check_grid(14)
    14
    >>> check_grid(0)
    Traceback (most recent call last):
    ...
    ValueError: grid size n must be an integer >= 1, got 0
    """
    ok = not isinstance(n, bool)
    if ok:
        try:
            ok = int(n) == n and int(n) >= 1
        except (TypeError, ValueError):
            ok = False
    if not ok:
        raise ValueError(f"grid size n must be an integer >= 1, got {n!r}")
    return int(n)


def grid_from_tokens(N) -> int:
    """Side n of the square grid with N = n*n tokens; ``ValueError`` if N is not a square.

    >>> grid_from_tokens(196)
    14
    >>> grid_from_tokens(60)
    Traceback (most recent call last):
    ...
    ValueError: expected a square number of tokens N = n*n, got N = 60 (7*7 = 49, 8*8 = 64)
    """
    if isinstance(N, bool):
        raise ValueError(f"number of tokens must be an integer >= 1, got {N!r}")
    try:
        ok = int(N) == N and int(N) >= 1
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"number of tokens must be an integer >= 1, got {N!r}")
    N = int(N)
    n = math.isqrt(N)
    if n * n != N:
        raise ValueError(
            f"expected a square number of tokens N = n*n, got N = {N} ({n}*{n} = {n * n}, {n + 1}*{n + 1} = {(n + 1) ** 2})")
    return n


def _check_tokens(x: torch.Tensor, n: int, dim: int) -> int:
    """Check that ``x.shape[dim] == n*n``; returns the normalised (non-negative) dim."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"expected a torch.Tensor of tokens, got {type(x).__name__}")
    if x.dim() == 0:
        raise ValueError("expected a token tensor with a token axis, got a 0-d tensor")
    try:
        d = dim % x.dim() if -x.dim() <= dim < x.dim() else None
    except TypeError:
        d = None
    if d is None:
        raise ValueError(f"token axis dim={dim!r} is out of range for a tensor of shape {tuple(x.shape)}")
    if x.shape[d] != n * n:
        raise ValueError(
            f"expected N = n*n = {n * n} tokens, got {x.shape[d]} (n = {n}, token axis {dim}, shape {tuple(x.shape)})")
    return d


# ----------------------------------------------------------------------------- geometry
def patch_centers(n) -> torch.Tensor:
    """Patch centres of an n x n grid, shape ``(N, 2)`` float64, row-major tokens.

    ``p_i = (col - (n-1)/2, (n-1)/2 - row)`` for ``i = row*n + col`` (x right, y up,
    unit spacing p = 1, centred on the image centre; Def. displacement).

    >>> patch_centers(2)
    tensor([[-0.5000,  0.5000],
            [ 0.5000,  0.5000],
            [-0.5000, -0.5000],
            [ 0.5000, -0.5000]], dtype=torch.float64)
    """
    return _centers(check_grid(n)).clone()


@functools.lru_cache(maxsize=None)
def _centers(n: int) -> torch.Tensor:
    # cached tensors are built outside inference mode (and on the CPU, whatever the
    # default device): an inference tensor in a cache would make every later autograd
    # use of it fail ("Inference tensors cannot be saved for backward")
    with torch.inference_mode(False), torch.device("cpu"):
        return _centers_impl(n)


def _centers_impl(n: int) -> torch.Tensor:
    r = torch.arange(n, dtype=torch.float64)
    row, col = torch.meshgrid(r, r, indexing="ij")
    c = (n - 1) / 2.0
    return torch.stack([col - c, c - row], dim=-1).reshape(n * n, 2)


def check_scheme(scheme) -> str:
    """Validate a reassignment scheme name (one of :data:`SCHEMES`); returns it.

    >>> check_scheme("paper")
    'paper'
    >>> check_scheme("index")
    Traceback (most recent call last):
    ...
    ValueError: reassignment scheme must be one of ('consistent', 'paper', 'bilinear'), got 'index'
    """
    if not isinstance(scheme, str) or scheme not in SCHEMES:
        raise ValueError(f"reassignment scheme must be one of {SCHEMES}, got {scheme!r}")
    return scheme


def exact_subgroup(u) -> tuple[int, int]:
    """``(c, s)``: the subgroup of C_u that the square grid carries exactly is
    C_u cap C_4 = {0, s, 2s, ..., (c-1)s} with ``c = gcd(u, 4)`` and ``s = u // c``
    (multiples of 90 degrees; element ``j*s`` is ``j*4//c`` quarter turns).

    >>> exact_subgroup(8), exact_subgroup(6), exact_subgroup(4), exact_subgroup(3)
    ((4, 2), (2, 3), (4, 1), (1, 3))
    """
    u = check_order(u)
    c = math.gcd(u, 4)
    return c, u // c


@functools.lru_cache(maxsize=64)
def _tables(n: int, u: int, scheme: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Cached (tau~ (u, N) int64, delta (u, N) float64) on the CPU.  Internal: never mutate."""
    with torch.inference_mode(False), torch.device("cpu"):  # see _centers
        if scheme == "paper":
            return _tables_impl(n, u)
        return _consistent_impl(n, u)


def _consistent_impl(n: int, u: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The "consistent" scheme (module docstring): ties broken once per orbit of the exact
    subgroup K = C_u cap C_4 and carried by its exact permutations, then extended from the
    coset representatives h0 in [0, s) by ``tau~(h0 + j*s) = tau~(h0) o tau(j*s)``."""
    tau_p, _ = _tables(n, u, "paper")
    c, s = exact_subgroup(u)
    N = n * n
    P = tau_p[torch.arange(c) * s]                      # (c, N): exact permutations tau(j*s)
    orbit = P                                            # orbit[j, i] = tau(j*s)(i)
    rep = orbit.min(dim=0).values                        # representative: lowest index in the orbit
    jstar = orbit.argmin(dim=0)                          # tau(jstar*s)(i) = rep(i)
    back = (-jstar) % c                                  # tau(back*s)(rep(i)) = i
    tau = torch.empty(u, N, dtype=torch.long)
    for h0 in range(s):
        t0 = P[back, tau_p[h0][rep]]                     # tau(back*s)(tau_paper(h0)(rep(i)))
        for j in range(c):
            tau[h0 + j * s] = t0[P[j]]                   # tau~(h0 + j*s) = tau~(h0) o tau(j*s)
    # both-sided consistency holds by construction (only the centre of an odd grid is fixed by
    # a rotation in K, and it has no tie); checked once per cached table
    for j in range(1, c):
        if not torch.equal(tau[:, P[j]], P[j][tau]):
            raise RuntimeError(f"internal error: consistent reassignment for n={n}, u={u} does not "
                               f"commute with the exact rotation {j * s}")
    delta = _displacement(n, u, tau[:, :, None])  # delta_h(i) = || p_{tau~(h)(i)} - R_h p_i ||
    return tau, delta


def _displacement(n: int, u: int, idx: torch.Tensor, w: torch.Tensor | None = None) -> torch.Tensor:
    """``(u, N)`` float64 delta_h(i) = || sum_k w[h, i, k] p_{idx[h, i, k]} - R_h p_i || (Def.
    displacement): ``idx`` ``(u, N, K)`` source tokens of each output token, ``w`` ``(u, N, K)``
    their weights (None: one source of weight 1, a permutation's)."""
    p = _centers(n)
    x, y = p[:, 0], p[:, 1]
    delta = torch.empty(u, p.shape[0], dtype=torch.float64)
    for h in range(u):
        cs, sn = _cos_sin(h, u)
        src = p[idx[h]]  # (N, K, 2)
        cen = src[:, 0] if w is None else (w[h, :, :, None] * src).sum(dim=1)  # (N, 2)
        dx, dy = cen[:, 0] - (cs * x - sn * y), cen[:, 1] - (sn * x + cs * y)
        delta[h] = torch.sqrt(dx * dx + dy * dy)
    return delta


def _cos_sin(h: int, u: int) -> tuple[float, float]:
    if (4 * h) % u == 0:        # multiples of 90 deg: exact cos/sin, so delta == 0 exactly
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[(4 * h) // u]
    th = 2.0 * math.pi * h / u
    return math.cos(th), math.sin(th)


def _tables_impl(n: int, u: int) -> tuple[torch.Tensor, torch.Tensor]:
    p = _centers(n)
    N = n * n
    x, y = p[:, 0], p[:, 1]
    tau = torch.empty(u, N, dtype=torch.long)
    delta = torch.empty(u, N, dtype=torch.float64)
    # chunk the (rows x N) distance matrix to bound memory on large grids
    chunk = max(1, (1 << 22) // N)
    for h in range(u):  # loop over group elements (not tokens)
        c, s = _cos_sin(h, u)       # exact 0/+-1 for multiples of 90 deg
        qx = c * x - s * y          # R_h p_i, elementwise (see module docstring)
        qy = s * x + c * y
        for a in range(0, N, chunk):
            dx = qx[a:a + chunk, None] - x[None, :]
            dy = qy[a:a + chunk, None] - y[None, :]
            d = torch.sqrt(dx * dx + dy * dy)   # (rows, N): || R_h p_i - p_j ||
            idx = d.argmin(dim=1)               # first minimal index on ties
            tau[h, a:a + chunk] = idx
            delta[h, a:a + chunk] = d.gather(1, idx[:, None])[:, 0]
    return tau, delta


def _check_permutation_scheme(scheme, what: str) -> str:
    """:func:`check_scheme`, and refuse the bilinear scheme where an index table is needed."""
    if check_scheme(scheme) not in PERMUTATION_SCHEMES:
        raise ValueError(f"{what} is an index table of the nearest-neighbour schemes {PERMUTATION_SCHEMES}; "
                         f"scheme {scheme!r} is a resampling (each token a weighted mean of 4): use "
                         f"token_resampling(n, u, {scheme!r}) for its (u, N, N) matrices")
    return scheme


@functools.lru_cache(maxsize=64)
def _bilinear(n: int, u: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cached sparse T(h) of the bilinear scheme on the CPU: ``idx`` ``(u, N, 4)`` int64 and
    ``w`` ``(u, N, 4)`` float64 with ``T(h)[i, idx[h, i, k]] += w[h, i, k]``, and the displacement
    ``delta`` ``(u, N)`` float64 of the weights' centroid.  Internal: never mutate."""
    with torch.inference_mode(False), torch.device("cpu"):  # see _centers
        return _bilinear_impl(n, u)


def _bilinear_rows(n: int, u: int, h: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of T(h) from the geometry: the 4 grid neighbours of clamp(R_h p_i) and their bilinear
    weights, ``(N, 4)`` int64 and float64; a row with a weight of exactly 1 is made one-hot
    ``([j, j, j, j], [1, 0, 0, 0])`` (the exact grid points: every row on the quarter turns, the
    centre of an odd grid), so that a quarter turn maps it onto itself index for index."""
    p = _centers(n)
    x, y = p[:, 0], p[:, 1]
    cs, sn = _cos_sin(h, u)
    c = (n - 1) / 2.0
    col = (cs * x - sn * y + c).clamp(0.0, n - 1.0)      # continuous column / row of R_h p_i,
    row = (c - (sn * x + cs * y)).clamp(0.0, n - 1.0)    # clamped to the grid's hull
    c0 = col.floor().clamp(0, max(n - 2, 0))
    r0 = row.floor().clamp(0, max(n - 2, 0))
    fx, fy = col - c0, row - r0                          # in [0, 1]
    c0, r0 = c0.long(), r0.long()
    c1, r1 = (c0 + 1).clamp(max=n - 1), (r0 + 1).clamp(max=n - 1)
    idx = torch.stack([r0 * n + c0, r0 * n + c1, r1 * n + c0, r1 * n + c1], dim=1)
    w = torch.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], dim=1)
    one = (w == 1.0).any(dim=1)
    if bool(one.any()):
        j = idx[one].gather(1, w[one].argmax(dim=1, keepdim=True))
        idx[one] = j.expand(-1, 4)
        w[one] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    return idx, w


def _bilinear_impl(n: int, u: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The "bilinear" scheme (module docstring): rows of T(h0) computed at the lowest-index token
    of every orbit of K = C_u cap C_4 and carried by the exact permutations,
    ``T(h0)[tau(k) i, tau(k) j] = T(h0)[i, j]``, then ``T(h0 + j s) = P(j s) T(h0)``."""
    tau_c, _ = _tables(n, u, "consistent")               # rows j*s: the exact permutations tau(j*s)
    c, s = exact_subgroup(u)
    N = n * n
    P = tau_c[torch.arange(c) * s]                      # (c, N): P[j, i] = tau(j*s)(i)
    rep = P.min(dim=0).values                           # lowest index of the orbit of i
    back = (-P.argmin(dim=0)) % c                       # tau(back(i)*s)(rep(i)) = i
    idx = torch.empty(u, N, 4, dtype=torch.long)
    w = torch.empty(u, N, 4, dtype=torch.float64)
    for h0 in range(s):
        gi, gw = _bilinear_rows(n, u, h0)
        i0 = P[back[:, None], gi[rep]]                   # row i = tau(back*s) applied to row rep(i)
        w0 = gw[rep]
        for j in range(c):
            idx[h0 + j * s], w[h0 + j * s] = i0[P[j]], w0[P[j]]   # T(h0 + j*s) = P(j*s) T(h0)
    # checked once per cached table: every row commutes with the exact quarter turns index for
    # index (T(h)[tau(k) i, tau(k) j] = T(h)[i, j]) and the quarter turns are the permutations
    for j in range(c):
        if not (torch.equal(idx[:, P[j]], P[j][idx]) and torch.equal(w[:, P[j]], w)) or \
                not torch.equal(idx[j * s, :, 0], P[j]) or not bool((w[j * s, :, 0] == 1.0).all()):
            raise RuntimeError(f"internal error: bilinear resampling for n={n}, u={u} does not commute "
                               f"with the exact rotation {j * s}")
    delta = _displacement(n, u, idx, w)  # the centroid's displacement
    return idx, w, delta


def token_resampling(n, u, scheme: str = DEFAULT_SCHEME) -> torch.Tensor:
    """tau~ as linear operators: ``T`` of shape ``(u, N, N)`` float64 with ``align(x_rot) =
    T[h] @ x_rot`` on tokens ``(N, D)`` (the re-indexing of Eq. fa_equi).

    For the nearest-neighbour schemes ``T[h, i, tau~(h)(i)] = 1`` (one-hot rows, the matrix of
    :func:`token_reassignment`; tau~(g) o tau~(h) has the matrix ``T[h] @ T[g]``); for
    ``"bilinear"`` row i holds the bilinear weights of the 4 patch centres around
    clamp(R_h p_i) (module docstring, "Schemes").  Every row sums to 1.  Dense: N*N*u entries
    (8 MiB for n = 16, u = 8); the apply functions use the index / 4-neighbour form instead.

    >>> T = token_resampling(2, 8, "bilinear")
    >>> T[1]                     # 45 deg: each rotated centre, clamped, halfway between two
    tensor([[0.5000, 0.0000, 0.5000, 0.0000],
            [0.5000, 0.5000, 0.0000, 0.0000],
            [0.0000, 0.0000, 0.5000, 0.5000],
            [0.0000, 0.5000, 0.0000, 0.5000]], dtype=torch.float64)
    >>> torch.equal(T[2], token_resampling(2, 4)[1])     # 90 deg: the exact permutation
    True
    """
    n, u, scheme = check_grid(n), check_order(u), check_scheme(scheme)
    N = n * n
    T = torch.zeros(u, N, N, dtype=torch.float64)
    if scheme in PERMUTATION_SCHEMES:
        T.scatter_(2, _tables(n, u, scheme)[0][:, :, None], 1.0)
    else:
        idx, w, _ = _bilinear(n, u)
        T.scatter_add_(2, idx, w)
    return T


def token_reassignment(n, u, scheme: str = DEFAULT_SCHEME) -> torch.Tensor:
    """Nearest-neighbour token reassignment tau~, shape ``(u, N)`` int64.

    ``tau[h, i] = tau~(h)(i) = argmin_j || p_j - R_h p_i ||`` ("Token-level Frame
    Averaging", Notation tau~): the grid position token i lands on when the image is
    rotated by h.  For u | 4 every row is an exact permutation and
    ``tau[(g+h) % u] == tau[g][tau[h]]`` (Prop. exact_cases (a)); for other u rows
    need not be permutations.  ``scheme`` breaks ties (module docstring): with
    ``"consistent"`` (default) ``tau[(h+k) % u] == tau[h][tau[k]] == tau[k][tau[h]]`` for
    every h and every k in the exact subgroup (multiples of 90 degrees); ``"paper"`` is the
    paper's independent argmin; ``"bilinear"`` is not an index table (``ValueError``: see
    :func:`token_resampling`).  Cached per (n, u, scheme); a fresh copy is returned.

    >>> token_reassignment(3, 4)[1].reshape(3, 3)   # where each token goes under +90 deg
    tensor([[6, 3, 0],
            [7, 4, 1],
            [8, 5, 2]])
    """
    return _tables(check_grid(n), check_order(u), _check_permutation_scheme(scheme, "token_reassignment"))[0].clone()


def _delta(n, u, scheme) -> torch.Tensor:
    n, u, scheme = check_grid(n), check_order(u), check_scheme(scheme)
    return _tables(n, u, scheme)[1] if scheme in PERMUTATION_SCHEMES else _bilinear(n, u)[2]


def displacement(n, u, scheme: str = DEFAULT_SCHEME) -> torch.Tensor:
    """Spatial displacement delta, shape ``(u, N)`` float64 (Def. displacement).

    ``delta[h, i] = || p_{tau~(h)(i)} - R_h p_i ||_2``; zero for u | 4 (Prop. exact_cases (a)).
    Both tie-breakings give the same values up to float round-off (a tie is a tie).  For
    ``"bilinear"`` the same with the centroid ``sum_j T[h, i, j] p_j`` of row i in place of
    p_{tau~(h)(i)}: zero up to round-off inside the grid's hull, the clamp's distance outside.

    >>> float(displacement(4, 4).max())
    0.0
    """
    return _delta(n, u, scheme).clone()


def max_displacement(n, u, scheme: str = DEFAULT_SCHEME) -> float:
    """delta_max = max over h, i of delta_h(i) (Def. displacement; Table tab:defect_values).

    >>> round(max_displacement(16, 8), 2)
    3.15
    """
    return float(_delta(n, u, scheme).max())


# ----------------------------------------------------------------------------- defect
@dataclass(frozen=True)
class DefectReport:
    """Representation defect of tau~ on an n x n grid for C_u (Def. defect,
    Prop. exact_cases (d), Table tab:defect_values).

    With T(h) the ``(N, N)`` matrices of :func:`token_resampling` the defect of a pair is the
    matrix ``D(g, h) = T(h) T(g) - T(g + h)`` (T(h) T(g) is the matrix of tau~(g) o tau~(h)):
    for a permutation scheme its non-zero rows are the tokens where the composition differs
    and ``||D||_F = sqrt(2 m)`` (Prop. exact_cases (d)); for ``"bilinear"`` the same
    definitions apply to the resampling matrices, with a row counted when an entry exceeds
    :data:`DEFECT_TOL` in absolute value.

    Attributes:
        grid: n.  order: u.  tokens: N = n*n.
        delta_max: max displacement (Def. displacement; :func:`displacement`).
        mismatch: ``(u, u)`` int64, ``mismatch[g, h] = m(g, h)`` = the number of non-zero rows
            of D(g, h) (permutations: ``#{i : tau~(g)(tau~(h)(i)) != tau~(g+h)(i)}``).
        fro: ``(u, u)`` float64, ``||D(g, h)||_F`` (permutations: ``sqrt(2 m(g, h))``).
        rel_fro: ``(u, u)`` float64, ``||D(g, h)||_F / ||T(g + h)||_F`` (permutations:
            ``sqrt(2 m / N)``), the figure that compares across schemes.
        max_mismatch: max m.  mismatch_fraction: max m / N.  defect_fro: max ||D||_F.
        nonzero_pairs: number of pairs (g, h) with m > 0.  total_pairs: u*u.
        worst_pair: the first (g, h) (row-major) attaining max m.
        scheme: the scheme of tau~ (:data:`SCHEMES`).
        delta_per_element: ``(u,)`` float64, ``max_i delta_g(i)`` for every g.
    """

    grid: int
    order: int
    tokens: int
    delta_max: float
    mismatch: torch.Tensor = field(repr=False)
    fro: torch.Tensor = field(repr=False)
    max_mismatch: int
    mismatch_fraction: float
    defect_fro: float
    nonzero_pairs: int
    total_pairs: int
    worst_pair: tuple
    scheme: str = "paper"
    delta_per_element: torch.Tensor = field(default=None, repr=False)
    rel_fro: torch.Tensor = field(default=None, repr=False)

    @property
    def max_rel_fro(self) -> float:
        """max over (g, h) of ``||D(g, h)||_F / ||T(g + h)||_F``."""
        return float(self.rel_fro.max())

    def as_dict(self, digits: int = 4) -> dict:
        """The summary row of Table tab:defect_values as a JSON-ready dict (the CLI's keys, and
        ``max_rel_fro``: :attr:`max_rel_fro`).

        >>> representation_defect(16, 8, "paper").as_dict()["nonzero_pairs"]
        '34/64'
        """
        return {
            "grid": self.grid,
            "order": self.order,
            "tokens": self.tokens,
            "delta_max": round(self.delta_max, digits),
            "max_mismatch": self.max_mismatch,
            "mismatch_fraction": round(self.mismatch_fraction, 6),
            "defect_fro": round(self.defect_fro, digits),
            "nonzero_pairs": f"{self.nonzero_pairs}/{self.total_pairs}",
            "max_rel_fro": round(self.max_rel_fro, digits),
        }

    def per_element(self, digits: int = 4) -> list[dict]:
        """Per group element g: the defect that matters when the input is rotated by g.

        Keys: ``g``, ``degrees``, ``delta_max`` (max_i delta_g(i)), ``max_m_left`` (max_h
        m(g, h)), ``max_m_right`` (max_h m(h, g)), ``mean_fro_right`` ((1/u) sum_h ||D(h, g)||_F),
        ``max_rel_fro_right`` (max_h ||D(h, g)||_F / ||T(h + g)||_F) and ``exact_subgroup_m`` (max
        over k in C_u cap C_4 of m(g, k) + m(k, g): zero for every g exactly when tau~ commutes
        with the grid's exact quarter turns, which the "consistent" and "bilinear" schemes
        guarantee).  Frame averaging's residual at g is governed by the
        column m(., g): ``tau~(h + g) = tau~(h) o tau~(g)`` for every h makes it exact at g.

        >>> [r["max_m_right"] for r in representation_defect(8, 8, "consistent").per_element()]
        [0, 24, 0, 24, 0, 24, 0, 24]
        >>> [r["max_m_right"] for r in representation_defect(8, 8, "paper").per_element()]
        [0, 23, 2, 23, 2, 24, 2, 24]
        """
        u = self.order
        c, s = exact_subgroup(u)
        K = [j * s for j in range(c)]
        m = self.mismatch
        rows = []
        for g in range(u):
            rows.append({
                "g": g, "degrees": round(360.0 * g / u, 6),
                "delta_max": round(float(self.delta_per_element[g]), digits),
                "max_m_left": int(m[g].max()), "max_m_right": int(m[:, g].max()),
                "mean_fro_right": round(float(self.fro[:, g].mean()), digits),
                "max_rel_fro_right": round(float(self.rel_fro[:, g].max()), digits),
                "exact_subgroup_m": max(int(m[g, k]) + int(m[k, g]) for k in K),
            })
        return rows


def _sparse_rows(cols: torch.Tensor, vals: torch.Tensor, N: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Coalesce a sparse (N, N) matrix given row by row (``cols``, ``vals`` of shape (N, k): row
    i has ``vals[i, l]`` at column ``cols[i, l]``, duplicates summed): (row, value) per entry."""
    key = (torch.arange(N)[:, None] * N + cols).flatten()
    uniq, inv = torch.unique(key, return_inverse=True)
    return uniq // N, torch.zeros(uniq.numel(), dtype=vals.dtype).index_add_(0, inv, vals.flatten())


def representation_defect(n, u, scheme: str = DEFAULT_SCHEME) -> DefectReport:
    """Defect of the token reassignment for all ordered pairs (g, h) in C_u.

    Implements Def. defect via Prop. exact_cases (d): ``m(g, h) = #{i : [tau~(g) o
    tau~(h)](i) != tau~(gh)(i)}`` and ``||D(g, h)||_F = sqrt(2 m)``; reproduces Table
    tab:defect_values for C_8 on n = 14, 16, 24, 32 with ``scheme="paper"`` (see module
    docstring for the floating-point convention and the schemes).  Zero for u | 4 (Prop. exact_cases (a)); for C_8 zero on
    C_4 x C_4 (Prop. exact_cases (c)).  For ``scheme="bilinear"`` the same figures of the
    matrices ``D(g, h) = T(h) T(g) - T(g + h)`` (:class:`DefectReport`): m counts the tokens
    whose row of D is non-zero, and ``rel_fro`` is the figure that compares with the
    permutation schemes.

    >>> r = representation_defect(32, 8, "paper")
    >>> r.max_mismatch, round(r.mismatch_fraction, 3), f"{r.nonzero_pairs}/{r.total_pairs}"
    (328, 0.32, '38/64')
    >>> representation_defect(5, 4).max_mismatch
    0
    >>> r = representation_defect(32, 8, "consistent")   # ties carried by the quarter turns
    >>> r.max_mismatch, f"{r.nonzero_pairs}/{r.total_pairs}"  # only 45-degree x 45-degree pairs
    (328, '16/64')
    >>> r = representation_defect(8, 8, "bilinear")       # D(g, h) = T(h) T(g) - T(g+h)
    >>> f"{r.nonzero_pairs}/{r.total_pairs}", round(r.max_rel_fro, 4), round(representation_defect(8, 8).max_rel_fro, 4)
    ('16/64', 0.6922, 0.866)
    """
    n, u, scheme = check_grid(n), check_order(u), check_scheme(scheme)
    N = n * n
    e = torch.arange(u)
    if scheme in PERMUTATION_SCHEMES:
        tau, delta = _tables(n, u, scheme)
        comp = tau[:, tau]                                # (g, h, i) -> tau[g, tau[h, i]]
        target = tau[(e[:, None] + e[None, :]) % u]       # (g, h, i) -> tau[g+h, i]
        m = (comp != target).sum(dim=-1)                  # (u, u)
        fro = torch.sqrt(2.0 * m.to(torch.float64))
        rel = fro / math.sqrt(N)
        defect_fro = math.sqrt(2 * int(m.max()))
    else:
        idx, w, delta = _bilinear(n, u)
        m = torch.empty(u, u, dtype=torch.long)
        fro = torch.empty(u, u, dtype=torch.float64)
        norm = torch.stack([_sparse_rows(idx[h], w[h], N)[1].square().sum().sqrt() for h in range(u)])
        for g in range(u):
            for h in range(u):
                # D(g, h) row by row from the sparse rows (<= 16 + 4 entries), never an (N, N) matrix:
                # (T(h) T(g))[i, idx[g][a, l]] += w[h][i, k] w[g][a, l] with a = idx[h][i, k]
                cols = torch.cat([idx[g][idx[h]].flatten(1), idx[(g + h) % u]], dim=1)   # (N, 20)
                vals = torch.cat([(w[h][:, :, None] * w[g][idx[h]]).flatten(1), -w[(g + h) % u]], dim=1)
                rows, dv = _sparse_rows(cols, vals, N)
                fro[g, h] = dv.square().sum().sqrt()
                m[g, h] = int(torch.unique(rows[dv.abs() > DEFECT_TOL]).numel())
        rel = fro / norm[(e[:, None] + e[None, :]) % u]
        defect_fro = float(fro.max())
    mmax = int(m.max())
    flat = int(torch.argmax((m == mmax).to(torch.int8)))
    return DefectReport(
        grid=n, order=u, tokens=N, delta_max=float(delta.max()), mismatch=m, fro=fro, max_mismatch=mmax,
        mismatch_fraction=mmax / N, defect_fro=defect_fro,
        nonzero_pairs=int((m > 0).sum()), total_pairs=u * u, worst_pair=(flat // u, flat % u),
        scheme=scheme, delta_per_element=delta.max(dim=1).values.clone(), rel_fro=rel,
    )


# ----------------------------------------------------------------------------- apply side
def _resample(x: torch.Tensor, n: int, u: int, h: int, d: int, scheme: str) -> torch.Tensor:
    """``T(h)`` applied on token axis d of x (``out[.., i, ..] = sum_j T(h)[i, j] x[.., j, ..]``):
    an index gather for the permutation schemes, 4 gathers and a weighted sum for "bilinear"
    (the 4 terms added in a fixed order, so rows that a quarter turn maps onto each other are
    computed with the same arithmetic: exact commutation survives in floating point)."""
    if scheme in PERMUTATION_SCHEMES:
        return x.index_select(d, _tables(n, u, scheme)[0][h].to(x.device))
    _check_floating(x)
    idx, w, _ = _bilinear(n, u)
    idx, w = idx[h].to(x.device), w[h].to(device=x.device, dtype=x.dtype)   # (N, 4)
    shape = (n * n,) + (1,) * (x.dim() - d - 1)
    out = x.index_select(d, idx[:, 0]) * w[:, 0].reshape(shape)
    for k in range(1, 4):
        out = out + x.index_select(d, idx[:, k]) * w[:, k].reshape(shape)
    return out


def _check_floating(x: torch.Tensor) -> None:
    if not x.is_floating_point():
        raise ValueError(f"the bilinear scheme interpolates tokens: expected a floating-point tensor, "
                         f"got dtype {x.dtype}")


def rotate_tokens(x: torch.Tensor, n, u, g, dim: int = -2, scheme: str = DEFAULT_SCHEME) -> torch.Tensor:
    """Act with g on a token sequence: pull-back gather ``y[i] = x[tau~(g^-1)(i)]``.

    Args:
        x: tokens ``(..., N, D)`` (token axis ``dim``, default second to last), N = n*n.
        n, u, g: grid side, group order, element (any integer, reduced mod u).
        scheme: the scheme of tau~ (:data:`SCHEMES`; all agree on quarter turns).  With
            ``"bilinear"`` (floating-point x only) ``y = T(-g) x``, the bilinear resampling.
    Returns:
        y of the same shape: output position i takes the token sitting where
        R_g^-1 p_i lands (bilinear: the interpolation of the tokens around it).  For u | 4
        this is the exact push-forward permutation tau(g) of Sec. 3.2 / Prop.
        exact_equivariance (token j moves to tau(g)(j)), and for patch tokens it matches
        :func:`cyclic.image.rotate_image` exactly.

    >>> x = torch.arange(9.).reshape(9, 1)
    >>> rotate_tokens(x, 3, 4, 1).reshape(3, 3)
    tensor([[2., 5., 8.],
            [1., 4., 7.],
            [0., 3., 6.]])
    """
    n, u = check_grid(n), check_order(u)
    g = check_element(g, u)
    d = _check_tokens(x, n, dim)
    return _resample(x, n, u, (-g) % u, d, check_scheme(scheme))


def align_tokens(x_rot: torch.Tensor, n, u, h, dim: int = -2, scheme: str = DEFAULT_SCHEME) -> torch.Tensor:
    """Undo a rotation by h on tokens (the tau(h^-1) gather of Eq. fa_equi).

    ``out[..., i, :] = x_rot[..., tau~(h)(i), :]``: given the tokens of the image rotated
    by h, return them at canonical positions.  Shapes ``(..., N, D)`` -> ``(..., N, D)``.
    For u | 4, ``align_tokens(rotate_tokens(x, n, u, g), n, u, g) == x`` exactly.  With
    ``scheme="bilinear"`` (floating-point only) ``out = T(h) x_rot`` (:func:`token_resampling`).

    >>> x = torch.randn(2, 16, 3)
    >>> torch.equal(align_tokens(rotate_tokens(x, 4, 4, 3), 4, 4, 3), x)
    True
    """
    n, u = check_grid(n), check_order(u)
    h = check_element(h, u)
    d = _check_tokens(x_rot, n, dim)
    return _resample(x_rot, n, u, h, d, check_scheme(scheme))


def align_all_tokens(x: torch.Tensor, n, u, scheme: str = DEFAULT_SCHEME) -> torch.Tensor:
    """Batched :func:`align_tokens` over all of C_u (the inner gather of Eq. fa_equi).

    Args:
        x: ``(..., u, N, D)``; ``x[..., h, :, :]`` are the tokens of the image rotated by h
           (e.g. a ViT applied to :func:`cyclic.image.rotate_all`).
    Returns:
        ``(..., u, N, D)`` with ``out[..., h, i, :] = x[..., h, tau~(h)(i), :]``; with
        ``scheme="bilinear"`` (floating-point x) ``out[..., h, :, :] = T(h) x[..., h, :, :]``
        (4 gathers and a weighted sum, :func:`token_resampling`).  The invariant frame
        average (Eq. fa_inv) is ``x.mean(-3)``; Eq. fa_equi also applies rho_reg(h^-1) to
        the features, which is not done here.

    >>> x = torch.randn(16, 5)
    >>> xs = torch.stack([rotate_tokens(x, 4, 4, h) for h in range(4)])   # (u, N, D)
    >>> torch.equal(align_all_tokens(xs, 4, 4), x.expand(4, 16, 5))
    True
    """
    n, u = check_grid(n), check_order(u)
    if not isinstance(x, torch.Tensor) or x.dim() < 3:
        raise ValueError(f"expected tokens of shape (..., u, N, D), got {tuple(getattr(x, 'shape', ()))}")
    if x.shape[-3] != u:
        raise ValueError(f"expected u = {u} group elements on axis -3, got {x.shape[-3]} (shape {tuple(x.shape)})")
    _check_tokens(x, n, -2)
    lead, N, D = x.shape[:-3], n * n, x.shape[-1]
    if check_scheme(scheme) in PERMUTATION_SCHEMES:
        idx = _tables(n, u, scheme)[0].to(x.device)   # (u, N)
        return torch.gather(x, -2, idx[:, :, None].expand(*lead, u, N, D))
    _check_floating(x)
    idx, w, _ = _bilinear(n, u)
    idx, w = idx.to(x.device), w.to(device=x.device, dtype=x.dtype)   # (u, N, 4)
    out = torch.gather(x, -2, idx[:, :, 0, None].expand(*lead, u, N, D)) * w[:, :, 0, None]
    for k in range(1, 4):   # fixed order of the 4 terms (see _resample)
        out = out + torch.gather(x, -2, idx[:, :, k, None].expand(*lead, u, N, D)) * w[:, :, k, None]
    return out
