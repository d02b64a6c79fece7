"""A polar patch layout on which every C_u with u | n acts by an exact token permutation.

Issue 21, item 3 (beyond the paper).  On a square patch grid only the quarter turns map patch
centres onto patch centres; every other rotation needs the approximate token reassignment
tau~ of :mod:`cyclic.grid` and leaves the representation defect.  Here the image is sampled on
polar coordinates instead, so that a rotation by 2*pi/n is a shift of the angle index.

Layout (``n`` rings x ``n`` sectors, ``p`` samples per token side; ``N = n*n`` tokens, so the
token sequence has the shape of a square grid's and everything that reads ``(..., N, D)``
tokens works unchanged):

* The **polar image** of a square image ``x`` ``(..., C, H, W)`` is ``P = polar_image(x, n, p)``
  ``(..., C, n*p, n*p)``: row ``a`` is the radius ``rho_a = (a + 1/2) / (n p)`` and column ``c``
  the angle ``phi_c = 2 pi (c + 1/2) / (n p)`` (counter-clockwise from the +x axis, x right,
  y up, the image half-width = 1: the inscribed disk).  ``P[..., a, c] = x(s rho_a cos phi_c,
  s rho_a sin phi_c)`` with ``s = 1 - 2/H`` (the samples keep a pixel clear of the image
  edge), bilinear (``grid_sample``, ``align_corners=False``).
* Token ``i = r * n + s`` (ring r outward, sector s counter-clockwise) is the ``p x p`` block
  of rows ``r p .. r p + p - 1`` and columns ``s p .. s p + p - 1``: a ViT's row-major patches
  of P.  Its centre (:func:`polar_centers`) is radius ``(r + 1/2) / n`` at angle
  ``2 pi (s + 1/2) / n``.
* g = k in C_u (u | n) rotates counter-clockwise by 2 pi k / u.  For the rotated image
  ``(g.x)(q) = x(R_g^-1 q)``, so ``P(g.x)[a, c] = P(x)[a, c - k n p / u]``: the polar image
  of the rotated image is the polar image **rolled** by ``k n p / u`` columns
  (:func:`rotate_polar_image`), and its tokens are the tokens of P with the sector index
  shifted by ``k n / u``.  ``tau(g)(r n + s) = r n + (s + k n / u) mod n``
  (:func:`polar_permutation`) is an exact permutation and a homomorphism for every g: the
  representation defect of the token action is zero on all of C_u, not only on the quarter
  turns.

**Layout ``"polar2"``** (:data:`POLAR_LAYOUTS`): the same polar image cut into ``R = n/2``
rings x ``S = 2n`` sectors (n and p even): token ``i = r S + s`` is the ``(2p) x (p/2)`` block of
rows ``2 r p ..`` and columns ``s p / 2 ..`` (still ``p*p`` samples, so a ViT's patch embedding
has the same width), centred at radius ``(r + 1/2)/R``, angle ``2 pi (s + 1/2)/S``; C_u acts
exactly for every u dividing 2n, ``tau(g)(r S + s) = r S + (s + k S / u) mod S``.  Every
function here takes ``layout=`` (default ``"polar"``).  The outer ring's tokens span half the
arc of the n x n layout's (on n = 8 about 0.34 image half-widths, against 0.69 and a square
patch's 0.25), the inner rings' tokens are thin wedges, where the table has little area.

What stays approximate is the pixel grid of the camera: ``polar_image(rotate_image(x, g))``
equals ``rotate_polar_image(polar_image(x), g)`` to float round-off when g is a quarter turn
(the sample points are generated quarter by quarter with exact 90-degree rotations, and
bilinear interpolation commutes with rot90), and only up to the interpolation of the rotated
image otherwise.  Frame averaging on this layout (:func:`models.perceptor.frame_average` with a
polar patch encoder) rolls one polar image instead of resampling u rotated images, so its
output is exactly equivariant under the roll for every element, and the end-to-end error on a
45-degree rotated scene is the image interpolation's alone (no token displacement).

>>> polar_permutation(4, 4)[1]          # a quarter turn: every sector index + 1, per ring
tensor([ 1,  2,  3,  0,  5,  6,  7,  4,  9, 10, 11,  8, 13, 14, 15, 12])
>>> c = polar_centers(8).double()
>>> t = polar_permutation(8, 8)[1]      # 45 degrees: centres move by exactly R(pi/4)
>>> R = torch.tensor([[1., -1.], [1., 1.]], dtype=torch.float64) / 2 ** 0.5
>>> bool(torch.allclose(c[t], c @ R.T, atol=1e-6))
True
>>> x = torch.rand(1, 3, 32, 32)
>>> P = polar_image(x, 4, 8)
>>> P.shape
torch.Size([1, 3, 32, 32])
>>> from cyclic.image import rotate_image
>>> bool((polar_image(rotate_image(x, 1, 4), 4, 8) - rotate_polar_image(P, 4, 4, 1)).abs().max() < 1e-5)
True
>>> polar_shape(8, "polar2"), polar_patch(8, "polar2")
((4, 16), (16, 4))
>>> polar_permutation(2, 4, "polar2")[1]   # 1 ring x 4 sectors: a quarter turn shifts by one
tensor([1, 2, 3, 0])
"""
from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F

from .group import check_element, check_order

__all__ = ["LAYOUTS", "POLAR_LAYOUTS", "check_layout", "is_polar", "polar_shape", "polar_patch", "check_polar",
           "polar_centers", "polar_permutation", "rotate_polar_tokens",
           "align_all_polar_tokens", "polar_sample_points", "polar_image", "rotate_polar_image",
           "token_centers", "polar_defect"]

#: the polar layouts and their sector factor ``a``: ``n / a`` rings x ``a n`` sectors (``N = n*n``
#: tokens either way).  ``"polar2"`` halves the rings and doubles the sectors, so that an
#: outer-ring token spans half the arc (about 0.34 image half-widths on n = 8 instead of 0.69)
POLAR_LAYOUTS = {"polar": 1, "polar2": 2}
#: the patch layouts: the square grid of :mod:`cyclic.grid` and this module's polar ones
LAYOUTS = ("square",) + tuple(POLAR_LAYOUTS)


def check_layout(layout) -> str:
    """``layout`` if it is one of :data:`LAYOUTS`, else ``ValueError`` naming the choices."""
    if layout not in LAYOUTS:
        raise ValueError(f"patch layout must be one of {LAYOUTS}, got {layout!r}")
    return layout


def is_polar(layout) -> bool:
    """Whether ``layout`` (one of :data:`LAYOUTS`) is a polar one."""
    return check_layout(layout) in POLAR_LAYOUTS


def _factor(layout) -> int:
    if check_layout(layout) not in POLAR_LAYOUTS:
        raise ValueError(f"not a polar layout: {layout!r} (polar layouts: {tuple(POLAR_LAYOUTS)})")
    return POLAR_LAYOUTS[layout]


def check_polar(n, u=None, layout: str = "polar") -> int:
    """Validate ``n`` (int >= 1; ``N = n*n`` tokens; a multiple of the layout's sector factor
    ``a``) and, given ``u``, that C_u acts on the ``a n`` sectors by an exact shift (u divides
    ``a n``); returns n."""
    a = _factor(layout)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"polar layout: n (N = n*n tokens) must be an int >= 1, got {n!r}")
    if n % a:
        raise ValueError(f"layout {layout!r} has n/{a} rings: n = {n} is not a multiple of {a}")
    if u is not None:
        u = check_order(u)
        if (a * n) % u:
            raise ValueError(f"polar layout with {a * n} sectors: C_{u} does not act by a sector shift ({u} does "
                             f"not divide {a * n}); use a group order that divides {a * n}, or a larger n")
    return n


def polar_shape(n, layout: str = "polar") -> tuple[int, int]:
    """``(rings, sectors)`` of a polar layout with ``N = n*n`` tokens: ``(n/a, a n)``."""
    a = _factor(layout)
    n = check_polar(n, layout=layout)
    return n // a, n * a


def polar_patch(p, layout: str = "polar") -> tuple[int, int]:
    """``(rows, columns)`` of one token's block of the polar image for ``p`` samples per token
    side on the square grid (``p*p`` samples per token on every layout): ``(a p, p / a)``."""
    a = _factor(layout)
    if isinstance(p, bool) or not isinstance(p, int) or p < 1 or p % a:
        raise ValueError(f"layout {layout!r}: p (samples per token side) must be a positive multiple of {a}, "
                         f"got {p!r}")
    return a * p, p // a


@functools.lru_cache(maxsize=None)
def _centers(n: int, a: int = 1) -> torch.Tensor:
    R, S = n // a, n * a
    r = (torch.arange(R, dtype=torch.float64) + 0.5) / R
    phi = 2 * math.pi * (torch.arange(S, dtype=torch.float64) + 0.5) / S
    x = r[:, None] * torch.cos(phi)[None, :]
    y = r[:, None] * torch.sin(phi)[None, :]
    return torch.stack([x, y], -1).reshape(R * S, 2)


def polar_centers(n, layout: str = "polar") -> torch.Tensor:
    """``(N, 2)`` float64 token centres ``(x, y)`` (x right, y up, image half-width 1) of the
    polar layout with R rings and S sectors (:func:`polar_shape`): token ``r S + s`` at radius
    ``(r + 1/2)/R``, angle ``2 pi (s + 1/2)/S``."""
    return _centers(check_polar(n, layout=layout), _factor(layout)).clone()


def token_centers(n, layout: str = "square", dtype=torch.float32) -> torch.Tensor:
    """``(N, 2)`` token centres in units of the image half-width (x right, y up) of either
    layout: ``cyclic.patch_centers(n) / (n/2)`` for the square grid, :func:`polar_centers`
    for the polar one.  The one place the keypoint readouts and the pretraining heads get
    token positions from."""
    if is_polar(layout):
        return polar_centers(n, layout).to(dtype)
    from .grid import patch_centers
    return (patch_centers(n) / (n / 2.0)).to(dtype)


@functools.lru_cache(maxsize=None)
def _permutation(n: int, u: int, a: int = 1) -> torch.Tensor:
    R, S = n // a, n * a
    shift = S // u
    k = torch.arange(u)[:, None, None]
    r = torch.arange(R)[None, :, None]
    s = torch.arange(S)[None, None, :]
    return (r * S + (s + k * shift) % S).reshape(u, R * S)


def polar_permutation(n, u, layout: str = "polar") -> torch.Tensor:
    """``(u, N)`` int64: ``tau(g)(i)``, the token whose centre is ``R_g`` times token i's centre
    (the sector index + g S/u, the ring kept).  A homomorphism on all of C_u:
    ``tau(g)[tau(h)] == tau(g + h)`` exactly."""
    u = check_order(u)
    return _permutation(check_polar(n, u, layout), u, _factor(layout)).clone()


def _check_tokens(x, n: int, dim: int) -> int:
    # N = n*n tokens on every layout: the square grid's check (axis in range, its length)
    from .grid import _check_tokens as check
    return check(x, n, dim)


def rotate_polar_tokens(x: torch.Tensor, n, u, g, dim: int = -2, layout: str = "polar") -> torch.Tensor:
    """Act with g on polar tokens ``(..., N, D)`` (token axis ``dim``): token i moves to
    ``tau(g)(i)``, i.e. ``y[tau(g)(i)] = x[i]``, ``y = x[tau(-g)]`` -- the tokens of the rotated
    image when the patch encoder commutes with the roll (e.g. per-token features)."""
    u = check_order(u)
    n = check_polar(n, u, layout)
    g = check_element(g, u)
    d = _check_tokens(x, n, dim)
    return x.index_select(d, _permutation(n, u, _factor(layout))[(-g) % u].to(x.device))


def align_all_polar_tokens(x: torch.Tensor, n, u, layout: str = "polar") -> torch.Tensor:
    """The inner gather of Eq. fa_equi on a polar layout: ``x`` ``(..., u, N, D)`` with
    ``x[..., h, :, :]`` the tokens of the image rotated by h -> ``out[..., h, i] = x[..., h,
    tau(h)(i)]`` (the token of the rotated image that sits where token i's patch went).  Exact
    for every h: :func:`cyclic.grid.align_all_tokens` with the polar permutation."""
    u = check_order(u)
    n = check_polar(n, u, layout)
    if not isinstance(x, torch.Tensor) or x.dim() < 3 or x.shape[-3] != u:
        raise ValueError(f"expected tokens (..., u={u}, N, D), got {tuple(getattr(x, 'shape', ()))}")
    _check_tokens(x, n, -2)
    lead, N, D = x.shape[:-3], n * n, x.shape[-1]
    idx = _permutation(n, u, _factor(layout)).to(x.device)
    return torch.gather(x, -2, idx[:, :, None].expand(*lead, u, N, D))


@functools.lru_cache(maxsize=None)
def _sample_points(n: int, p: int) -> torch.Tensor:
    m = n * p
    if m % 4:
        # no quarter-turn structure to preserve: every column from its own angle
        phi = 2 * math.pi * (torch.arange(m, dtype=torch.float64) + 0.5) / m
        cs = torch.stack([torch.cos(phi), torch.sin(phi)], -1)
    else:
        # the first quarter from its angles, the other three by exact 90-degree rotations
        # (x, y) -> (-y, x), so the point set is invariant under rot90 bit for bit
        phi = 2 * math.pi * (torch.arange(m // 4, dtype=torch.float64) + 0.5) / m
        q = torch.stack([torch.cos(phi), torch.sin(phi)], -1)
        quarters = [q]
        for _ in range(3):
            q = torch.stack([-q[:, 1], q[:, 0]], -1)
            quarters.append(q)
        cs = torch.cat(quarters, 0)
    rho = (torch.arange(m, dtype=torch.float64) + 0.5) / m
    return rho[:, None, None] * cs[None, :, :]  # (m rows = radius, m cols = angle, 2 = (x, y))


def _check_np(n, p) -> tuple[int, int]:
    n = check_polar(n)
    if isinstance(p, bool) or not isinstance(p, int) or p < 1:
        raise ValueError(f"polar layout: p (samples per token side) must be an int >= 1, got {p!r}")
    return n, p


def polar_sample_points(n, p) -> torch.Tensor:
    """``(n p, n p, 2)`` float64 sample points ``(x, y)`` of the polar image (module docstring;
    x right, y up, image half-width 1)."""
    return _sample_points(*_check_np(n, p)).clone()


def polar_image(x: torch.Tensor, n, p) -> torch.Tensor:
    """The polar image ``(..., C, n p, n p)`` of square images ``x`` ``(..., C, H, W)`` (floating
    point; module docstring): bilinear samples at :func:`polar_sample_points` times ``1 - 2/H``."""
    if not isinstance(x, torch.Tensor) or x.dim() < 3:
        raise ValueError(f"polar_image expects images (..., C, H, W), got {tuple(getattr(x, 'shape', ()))}")
    if x.shape[-1] != x.shape[-2]:
        raise ValueError(f"polar_image expects square images, got H = {x.shape[-2]}, W = {x.shape[-1]}")
    if not x.is_floating_point():
        raise ValueError(f"polar_image expects floating-point images, got {x.dtype}")
    # scaled by (1 - 2/H): the outermost samples keep a pixel clear of the image edge, where
    # bilinear interpolation mixes in the zero padding -- at the edge midpoints and not on the
    # diagonals, a 45-degree asymmetry at the rim (of this sampling and of a resampled rotation)
    pts = _sample_points(*_check_np(n, p)) * (1 - 2 / x.shape[-1])  # the cached points, not a copy: read only
    m = pts.shape[0]
    # grid_sample's coordinates: x right, y DOWN (row 0 at the top), [-1, 1] over the image edges
    grid = torch.stack([pts[..., 0], -pts[..., 1]], -1).to(device=x.device, dtype=x.dtype)
    lead = x.shape[:-3]
    flat = x.reshape(-1, *x.shape[-3:])
    out = F.grid_sample(flat, grid[None].expand(flat.shape[0], m, m, 2), mode="bilinear", padding_mode="zeros",
                        align_corners=False)
    return out.reshape(*lead, x.shape[-3], m, m)


def rotate_polar_image(P: torch.Tensor, n, u, g, layout: str = "polar") -> torch.Tensor:
    """``g . P`` for polar images ``(..., C, n p, n p)``: the columns rolled by ``g n p / u``
    (exact, any dtype): ``polar_image(rotate(x, g)) = rotate_polar_image(polar_image(x), g)``.
    On every polar layout (the image is the same; only its cut into tokens differs) the roll is
    a whole number ``g S / u`` of sectors when u divides the S sectors (checked)."""
    u = check_order(u)
    n = check_polar(n, u, layout)
    g = check_element(g, u)
    S = polar_shape(n, layout)[1]
    if not isinstance(P, torch.Tensor) or P.dim() < 2 or P.shape[-1] != P.shape[-2] or P.shape[-1] % S:
        raise ValueError(f"expected polar images (..., C, n p, n p) with n = {n} and a multiple of {S} columns "
                         f"({layout}), got {tuple(getattr(P, 'shape', ()))}")
    return torch.roll(P, shifts=g * (P.shape[-1] // u), dims=-1)


def polar_defect(n, u, layout: str = "polar") -> dict:
    """The representation defect of the polar token action, computed (not assumed) the way
    :func:`cyclic.grid.representation_defect` computes the square grid's: ``delta_max`` = max over
    g, i of ``|p_tau(g)(i) - R_g p_i|`` in units of the ring spacing 1/R (float64: round-off),
    ``m(g, h) = #{i : tau(g) tau(h) i != tau(g + h) i}``, ``||D||_F = sqrt(2 max m)`` of the
    permutation matrices' difference, ``nonzero_pairs`` = pairs (g, h) with m > 0.  The keys of
    :meth:`cyclic.grid.DefectReport.as_dict` (+ ``layout``); ``ValueError`` unless u divides the
    layout's S sectors."""
    u = check_order(u)
    n = check_polar(n, u, layout)
    a = _factor(layout)
    tau, c = _permutation(n, u, a), _centers(n, a)
    delta = 0.0
    for g in range(u):
        th = 2 * math.pi * g / u
        R = torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]], dtype=torch.float64)
        delta = max(delta, float((c[tau[g]] - c @ R.T).norm(dim=1).max()) * (n // a))
    m = [[int((tau[g][tau[h]] != tau[(g + h) % u]).sum()) for h in range(u)] for g in range(u)]
    mx = max(max(r) for r in m)
    N = n * n
    return {"grid": n, "order": u, "tokens": N, "delta_max": round(delta, 4), "max_mismatch": mx,
            "mismatch_fraction": round(mx / N, 6), "defect_fro": round(math.sqrt(2 * mx), 4),
            "nonzero_pairs": f"{sum(v > 0 for r in m for v in r)}/{u * u}", "max_rel_fro": round(math.sqrt(2 * mx / N), 4),
            "layout": layout}
