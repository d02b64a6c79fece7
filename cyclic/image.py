"""Rotating images by g in C_u (the action h . x of Sec. 3.2, Eq. fa_equi / fa_inv).

Conventions (shared with :mod:`cyclic.grid`):

* Images are ``(..., C, H, W)`` tensors (canonically ``(B, C, H, W)``), row 0 at the
  top as displayed.  Square images ``H == W`` are required for **every** rotation
  (also 180 degrees, for simplicity); anything else raises ``ValueError``.
* g = k rotates counter-clockwise as displayed by 2*pi*k/u, the direction of
  ``torch.rot90(x, 1, dims=(-2, -1))`` for a quarter turn.  When 4*g/u is an integer the
  rotation is the exact pixel permutation ``torch.rot90(x, 4*g//u, dims=(-2, -1))``
  (any dtype, bit exact, a homomorphism); otherwise it is resampled with
  ``affine_grid`` + ``grid_sample`` (``align_corners=False``, zero padding) -- once per
  coset of the quarter-turn subgroup: g = g0 + j*s (``c, s = cyclic.grid.exact_subgroup(u)``,
  0 < g0 < s) is ``rot90^(j*4/c)`` of the resampled rotation by g0, so
  ``rotate_image(x, g + s, u) == rot90(rotate_image(x, g, u), 4/c)`` bit exactly for every g
  (for u divisible by 4: rotation by g + u/4 is rot90 of rotation by g).  Resampling the
  rotated input, ``rotate_image(rot90(x), g)`` vs ``rot90(rotate_image(x, g))``, agrees to
  float round-off only (``grid_sample`` visits the four bilinear corners in a fixed order).
* dtypes: floating tensors are resampled in their own dtype.  Integer tensors (e.g.
  uint8 images) are resampled in float32 (float64 for 32/64-bit integers), then rounded
  to nearest, clamped to the dtype's range and cast back.  bool/complex are rejected on
  the resampling path.
* ``mask=True`` multiplies input and output by :func:`circular_mask` (inscribed disk),
  which makes the image domain rotation-symmetric and removes frame-corner artefacts.
* :func:`patch_means` maps an image to the ``(..., N, C)`` token layout of
  :mod:`cyclic.grid` (token ``row*n + col``), so for C_4
  ``patch_means(rotate_image(x, g, 4), p) == rotate_tokens(patch_means(x, p), n, 4, g)``.

>>> x = torch.arange(4.).reshape(1, 1, 2, 2)      # [[0, 1], [2, 3]]
>>> rotate_image(x, 1, 4)                         # +90 deg CCW, == torch.rot90
tensor([[[[1., 3.],
          [0., 2.]]]])
>>> torch.allclose(rotate_image(x, 1, 4, force_resample=True), rotate_image(x, 1, 4), atol=1e-6)
True
>>> rotate_all(x, 8).shape
torch.Size([1, 8, 1, 2, 2])
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .group import check_element, check_order

__all__ = ["circular_mask", "rotate_image", "rotate_all", "patch_means"]

_MODES = ("bilinear", "nearest", "bicubic")
_QUARTER = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))  # (cos, sin) of k * 90 deg


def _check_image(x, name: str = "x", min_dim: int = 2) -> tuple[int, int]:
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() < min_dim:
        raise ValueError(f"{name} must have at least {min_dim} dims (..., H, W), got shape {tuple(x.shape)}")
    H, W = x.shape[-2], x.shape[-1]
    if H != W:
        raise ValueError(f"image rotation requires square images H == W, got H = {H}, W = {W}")
    if H == 0:
        raise ValueError(f"{name} has an empty image (H = W = 0)")
    return H, W


def circular_mask(H: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Inscribed-disk mask, shape ``(H, H)``: 1 where the pixel centre lies within radius
    H/2 of the image centre, else 0.  Exactly invariant under ``rot90``.

    >>> circular_mask(4, dtype=torch.int64)
    tensor([[0, 1, 1, 0],
            [1, 1, 1, 1],
            [1, 1, 1, 1],
            [0, 1, 1, 0]])
    """
    if isinstance(H, bool) or not isinstance(H, int) or H < 1:
        raise ValueError(f"mask size H must be an integer >= 1, got {H!r}")
    c = torch.arange(H, dtype=torch.float64, device=device) + 0.5 - H / 2.0
    inside = c[:, None] ** 2 + c[None, :] ** 2 <= (H / 2.0) ** 2
    return inside.to(dtype)


def _theta(gs, u: int, dtype, device) -> torch.Tensor:
    """affine_grid matrices ``(k, 2, 3)`` rotating CCW as displayed by 2*pi*g/u.

    affine_grid uses normalised (x right, y down) coordinates and samples the input at
    theta @ (x_out, y_out, 1).  CCW-as-displayed by t (y up) means sampling at R(-t) q;
    conjugating by the y-flip gives [[c, -s], [s, c]] in (x right, y down) coordinates.
    """
    rows = []
    for g in gs:
        if (4 * g) % u == 0:
            c, s = _QUARTER[(4 * g) // u]
        else:
            t = 2.0 * math.pi * g / u
            c, s = math.cos(t), math.sin(t)
        rows.append([[c, -s, 0.0], [s, c, 0.0]])
    return torch.tensor(rows, dtype=dtype, device=device)


def _work_dtype(dtype):
    if dtype.is_floating_point:
        return dtype
    if dtype == torch.bool or dtype.is_complex:
        raise ValueError(f"bilinear rotation needs a real floating or integer dtype, got {dtype}")
    return torch.float64 if dtype in (torch.int32, torch.int64) else torch.float32


def _cast_back(y: torch.Tensor, dtype) -> torch.Tensor:
    if dtype.is_floating_point:
        return y
    info = torch.iinfo(dtype)
    return y.round().clamp_(info.min, info.max).to(dtype)


def _coset(g: int, u: int) -> tuple[int, int]:
    """``(g0, k)`` with rotation by g = quarter turns ``k`` after rotation by g0 in [0, s)."""
    c = math.gcd(u, 4)
    s = u // c
    return g % s, (g // s) * (4 // c)


def _resample(x: torch.Tensor, gs, u: int, mode: str) -> torch.Tensor:
    """Resample x ``(..., H, W)`` by each g in gs; returns ``(len(gs), ..., H, W)``."""
    H, W = x.shape[-2:]
    lead = x.shape[:-2]
    wd = _work_dtype(x.dtype)
    k = len(gs)
    if x.numel() == 0:  # grid_sample rejects empty batches; nothing to resample
        return x.new_zeros((k, *lead, H, W))
    xf = x.reshape(1, -1, H, W).to(wd)                     # (1, M, H, W): one grid per rotation
    theta = _theta(gs, u, wd, x.device)
    grid = F.affine_grid(theta, [k, xf.shape[1], H, W], align_corners=False)
    y = F.grid_sample(xf.expand(k, -1, -1, -1), grid, mode=mode, padding_mode="zeros",
                      align_corners=False)
    return _cast_back(y, x.dtype).reshape(k, *lead, H, W)


def rotate_image(x: torch.Tensor, g, u, mode: str = "bilinear", mask: bool = False,
                 force_resample: bool = False) -> torch.Tensor:
    """Rotate images by g in C_u, counter-clockwise as displayed (the action g . x).

    Args:
        x: ``(..., H, W)`` with H == W, canonically ``(B, C, H, W)``; float or integer dtype.
        g, u: group element (any integer, reduced mod u) and group order.
        mode: ``grid_sample`` mode for non-quarter-turn angles: "bilinear" (default),
            "nearest" or "bicubic".
        mask: multiply input and output by the inscribed-disk :func:`circular_mask`.
        force_resample: use ``grid_sample`` even when 4*g/u is an integer (for testing the
            resampling path against ``torch.rot90``).
    Returns:
        Tensor of the same shape and dtype.  Exact ``torch.rot90(x, 4*g//u, dims=(-2, -1))``
        when 4*g/u is an integer (and not force_resample).

    >>> x = torch.zeros(1, 1, 3, 3); x[..., 0, 2] = 1.    # a dot top-right
    >>> rotate_image(x, 2, 8)[0, 0]                      # 90 deg CCW: now top-left
    tensor([[1., 0., 0.],
            [0., 0., 0.],
            [0., 0., 0.]])
    """
    H, _ = _check_image(x)
    u = check_order(u)
    g = check_element(g, u)
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    m = circular_mask(H, device=x.device, dtype=x.dtype) if mask else None
    if m is not None:
        x = x * m
    if force_resample:
        y = _resample(x, [g], u, mode)[0]
        return y if m is None else y * m
    g0, k = _coset(g, u)                      # g0 == 0 exactly when 4*g/u is an integer
    y = x if g0 == 0 else _resample(x, [g0], u, mode)[0]
    y = torch.rot90(y, k, dims=(-2, -1)) if k % 4 else y
    return y if m is None else y * m          # mask is rot90-invariant; keeps the contract


def rotate_all(x: torch.Tensor, u, mask: bool = False, mode: str = "bilinear") -> torch.Tensor:
    """All |G| rotations of a batch: ``(..., C, H, W)`` -> ``(..., u, C, H, W)``.

    ``out[..., h, :, :, :] == rotate_image(x, h, u, mode, mask)`` (bit exact): rot90 for the
    quarter turns, one batched ``grid_sample`` call for the coset representatives
    0 < g0 < s (u/4 - 1 of them for u divisible by 4) and rot90 of those for the rest.  This is the
    stack ``{h . x}_{h in G}`` that Eq. fa_equi / fa_inv feed to the frozen ViT.

    >>> x = torch.rand(2, 3, 8, 8)
    >>> y = rotate_all(x, 4)
    >>> y.shape, torch.equal(y[:, 1], torch.rot90(x, 1, dims=(-2, -1)))
    (torch.Size([2, 4, 3, 8, 8]), True)
    """
    H, W = _check_image(x, min_dim=3)
    u = check_order(u)
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    m = circular_mask(H, device=x.device, dtype=x.dtype) if mask else None
    if m is not None:
        x = x * m
    lead = x.shape[:-3]
    out = torch.empty((u,) + tuple(x.shape), dtype=x.dtype, device=x.device)
    s = u // math.gcd(u, 4)
    res = _resample(x, list(range(1, s)), u, mode) if s > 1 else None   # (s-1, ..., C, H, W)
    for h in range(u):
        g0, k = _coset(h, u)
        y = x if g0 == 0 else res[g0 - 1]
        out[h] = torch.rot90(y, k, dims=(-2, -1)) if k % 4 else y
    if m is not None:
        out = out * m
    return out.movedim(0, len(lead)).contiguous()


def patch_means(x: torch.Tensor, patch: int) -> torch.Tensor:
    """Average-pool p x p patches into a token sequence: ``(..., C, n*p, n*p)`` -> ``(..., N, C)``.

    Token ``i = row*n + col`` (row 0 top), matching :mod:`cyclic.grid`.  Integer images are
    averaged in float32.  The simplest "ViT" with exactly known geometry: for C_4,
    ``patch_means(rotate_image(x, g, 4), p) == rotate_tokens(patch_means(x, p), n, 4, g)``.

    >>> x = torch.arange(16.).reshape(1, 4, 4)          # C = 1, n = 2, p = 2
    >>> patch_means(x, 2).flatten()
    tensor([ 2.5000,  4.5000, 10.5000, 12.5000])
    """
    H, W = _check_image(x, min_dim=3)
    if isinstance(patch, bool) or not isinstance(patch, int) or patch < 1:
        raise ValueError(f"patch size must be an integer >= 1, got {patch!r}")
    if H % patch:
        raise ValueError(f"image side H = {H} is not a multiple of the patch size {patch}")
    n = H // patch
    if not x.dtype.is_floating_point:
        x = x.to(torch.float32)
    t = x.reshape(*x.shape[:-2], n, patch, n, patch).mean(dim=(-3, -1))   # (..., C, n, n)
    return t.flatten(-2).transpose(-1, -2)
