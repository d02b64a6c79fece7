"""Group convolutions on pixel grids: lifting (image -> regular fields) and regular -> regular.

Layouts and conventions (those of :mod:`cyclic.reps` and :mod:`cyclic.image`):

* Images and feature maps are ``(..., channels, H, W)`` (any leading dims, canonically
  ``(B, C, H, W)``), row 0 at the top as displayed.
* A regular feature map with F fields has ``F * u`` channels laid out field-major with the
  group index fastest -- channel ``f * u + j`` is field f at group element j -- the
  ``(..., channels, u)`` layout of :mod:`cyclic.reps`, here along the channel axis.
* g = k acts on images as :func:`cyclic.image.rotate_image` (counter-clockwise as displayed
  by 2*pi*k/u; ``torch.rot90(x, 4k/u, dims=(-2, -1))`` when 4k/u is an integer) and on the
  channels of a field by its per-pixel :class:`~cyclic.reps.Rep`: the full action on a
  feature map is ``(g . x) = rotate_image(rho(g) x)`` (:func:`rotate_fields`).  For a
  regular field, ``(rho_reg(g) x)[j] = x[(j - g) mod u]``: the group index shifts by +g.

Maths.  ``conv2d`` is a cross-correlation, ``(x * K)(p) = sum_q x(p + q) K(q)`` with p, q in
centred pixel coordinates.  Writing ``(R_g f)(p) = f(R_g^-1 p)`` for the rotation of a
function on the (centred, rotation-symmetric) grid,

    (R_g x) * (R_k K) = R_g ( x * (R_(k-g) K) )                                  (*)

(substitute q = R_g q').  Hence, with the kernel of group element k the base kernel
rotated by k:

* lifting:  ``y[o, k] = x * R_k W[o]``  gives  ``y(R_g x)[o, k] = R_g y(x)[o, k - g]``,
  i.e. ``f(g . x) = g . f(x)`` with the regular action on the output;
* group conv:  ``y[o, k] = sum_{i, j} x[i, j] * R_k W[o, i, (j - k) mod u]``; substituting
  the shifted input ``x'[i, j] = R_g x[i, j - g]`` and j' = j - g in (*) gives again
  ``y(g . x)[o, k] = R_g y(x)[o, k - g]``.

Exactness.  (*) needs ``R_k K`` to be a group action on kernels that agrees with the image
rotation.  For g with 4g/u an integer (quarter turns) both are ``torch.rot90``: exact, so
for u in {1, 2, 4} every element is exact to float round-off.  For other u the kernel of
element k is a fixed linear function ``M_k theta`` of the parameters theta (the matrices
``(u, ks*ks, n)`` are computed once in float64 and cached as a buffer), built per coset of
the quarter-turn subgroup like the images are: ``M_(k0 + j*s) = P^(j*4/c) M_k0``
(c = gcd(u, 4), s = u/c, P the rot90 permutation, 0 <= k0 < s).  Hence the quarter turns
in C_u (g = 0, u/4, u/2, 3u/4 when 4 | u; g = u/2 when u is even) remain exact to
round-off, whatever ``M_k0`` is.  Two choices of ``M_k0`` (``basis=``):

* ``"steerable"`` (default for u not dividing 4): theta are coefficients of a steerable
  basis -- Gaussian rings ``exp(-(|p| - r)^2 / (2 * 0.6^2))``, r = 0, 1, ..., (ks-1)//2, times
  ``cos(m phi)``, ``sin(m phi)`` with m <= r + 1 (m = 0 at r = 0), zero outside the inscribed
  disk.  ``M_k0`` samples the basis rotated by 2*pi*k0/u, which is exact in the continuum
  (rotating ``cos/sin(m phi)`` just mixes them), so the kernel really turns; what is left
  is sampling/aliasing and the image resampling: measured ~1-2.5% relative on smooth
  images (3x3 and 5x5 kernels, u = 3, 5, 6, 8), 13-44x less than not rotating the kernels.
  Fewer parameters than pixels (3x3: 6 of 9; 5x5: 13 of 25).
* ``"pixel"`` (default, and exact, for u in {1, 2, 4}): free ks x ks kernels; ``M_k0`` is
  bilinear interpolation at ``R(-2*pi*k0/u) p`` between two applications of the
  inscribed-disk mask (:func:`cyclic.image.circular_mask`; ``M_0`` is the mask, so the
  effective kernel is zero outside the disk, as in escnn's ``R2Conv``).  Bilinear
  interpolation is no group action on 3x3 / 5x5 kernels: on random kernels it is measured
  at 0.09-0.37 relative error on the non-quarter turns, often about as bad as not rotating.
  Kept for comparison and for exact orders.

``tests/test_cyclic_conv.py::test_interpolated_equivariance_error_reported`` prints the
per-u table.

Requirements for exactness on a quarter turn: square input (H == W), stride 1 (the only
stride offered), symmetric zero padding (any ``padding``, any ``kernel_size``: the output
grid is centred on the input grid).

Cost: one ``conv2d`` call per forward with the stacked ``(F_out*u, C_in, ks, ks)`` kernel
(built once per forward under autograd, memoised in CPU inference: ``torch.rot90`` of pixel kernels for u in {1, 2, 4}, one einsum
with the cached ``(u, ks*ks, n)`` matrices otherwise); ``bench/conv.py`` measures
~1.0-1.2x the time of an ``nn.Conv2d`` with the same channels.

>>> import torch
>>> from cyclic.image import rotate_image
>>> torch.manual_seed(0) and None
>>> lift = LiftingConv2d(3, 2, u=4, kernel_size=3)
>>> x = torch.randn(1, 3, 9, 9)
>>> y, y_rot = lift(x), lift(rotate_image(x, 1, 4))
>>> y.shape                                  # 2 fields x 4 group elements
torch.Size([1, 8, 9, 9])
>>> bool(torch.allclose(y_rot, rotate_fields(y, 1, lift.out_rep), atol=1e-5))
True
>>> lift.check_equivariance() < 1e-5
True
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .check import check_equivariance as _check_equivariance
from .group import check_element, check_int, check_order
from .image import _coset, circular_mask, rotate_image
from .linear import _memoised
from .reps import Rep

__all__ = ["LiftingConv2d", "GroupConv2d", "GroupPooling2d", "rotate_fields", "kernel_rotation_matrices",
           "exact_elements"]


def exact_elements(u: int) -> list[int]:
    """The g in C_u whose image rotation is an exact pixel permutation (4g/u an integer).

    >>> exact_elements(8), exact_elements(6), exact_elements(5)
    ([0, 2, 4, 6], [0, 3], [0])
    """
    u = check_order(u)
    return [g for g in range(u) if (4 * g) % u == 0]


def rotate_fields(x: torch.Tensor, g, rep: Rep, mode: str = "bilinear", mask: bool = False) -> torch.Tensor:
    """The action of g on a feature map ``x`` of shape ``(..., rep.dim, H, W)`` (H == W):
    ``rotate_image(rho(g) x, g)`` -- each pixel's channel vector is acted on by ``rep``
    (a cyclic shift of every regular field), then the map is rotated as an image
    (exact ``rot90`` for quarter turns, resampled otherwise; ``mode``/``mask`` as in
    :func:`cyclic.image.rotate_image`).

    >>> x = torch.arange(4.).view(1, 4, 1, 1)          # one regular field of C_4, 1 pixel
    >>> rotate_fields(x, 1, Rep("1xreg", 4)).flatten()
    tensor([3., 0., 1., 2.])
    """
    if not isinstance(rep, Rep):
        raise ValueError(f"rep must be a cyclic.Rep, got {type(rep).__name__}")
    if not isinstance(x, torch.Tensor) or x.ndim < 3 or x.shape[-3] != rep.dim:
        raise ValueError(f"rotate_fields expects a feature map (..., {rep.dim}, H, W) for {rep} of C_{rep.u}, "
                         f"got {tuple(getattr(x, 'shape', ()))}")
    g = check_element(g, rep.u)
    y = rep.act(g, x.movedim(-3, -1)).movedim(-1, -3)
    return rotate_image(y, g, rep.u, mode=mode, mask=mask)


# ------------------------------------------------------------------------------- kernel rotation
def _rot90_perm(ks: int) -> np.ndarray:
    """P with vec(rot90(K, 1, dims=(-2, -1))) = P vec(K), row-major vec."""
    idx = np.rot90(np.arange(ks * ks).reshape(ks, ks), 1).reshape(-1)  # np.rot90 == torch.rot90 on (-2, -1)
    P = np.zeros((ks * ks, ks * ks))
    P[np.arange(ks * ks), idx] = 1.0
    return P


def _bilinear_rotation(ks: int, t: float) -> np.ndarray:
    """B with vec(K rotated CCW-as-displayed by t) = B vec(K): bilinear samples of K at
    R(-t) p for each kernel pixel p (centred, y up), zero outside the kernel."""
    c = (ks - 1) / 2.0
    ct, st = math.cos(t), math.sin(t)
    B = np.zeros((ks * ks, ks * ks))
    for r in range(ks):
        for col in range(ks):
            x, y = col - c, c - r                      # y up
            qx, qy = ct * x + st * y, -st * x + ct * y  # R(-t) (x, y)
            fr, fc = c - qy, c + qx                     # back to (row, col)
            r0, c0 = math.floor(fr + 1e-12), math.floor(fc + 1e-12)
            dr, dc = fr - r0, fc - c0
            for rr, wr in ((r0, 1 - dr), (r0 + 1, dr)):
                for cc, wc in ((c0, 1 - dc), (c0 + 1, dc)):
                    w = wr * wc
                    if abs(w) > 1e-12 and 0 <= rr < ks and 0 <= cc < ks:
                        B[r * ks + col, rr * ks + cc] += w
    return B


def _steerable_samples(ks: int, t: float, sigma: float = 0.6) -> np.ndarray:
    """(ks*ks, n_basis): the steerable basis functions sampled at R(-t) p for every kernel
    pixel p, i.e. the basis rotated CCW by t; columns normalised at t = 0 (a cos/sin pair by
    its rms norm), zero outside the inscribed disk.  Functions: Gaussian rings g_r(|p|) = exp(-(|p| - r)^2 / (2 sigma^2)),
    r = 0, 1, ..., floor((ks-1)/2), times cos(m phi) / sin(m phi) for 0 <= m <= r + 1 (only
    m = 0 at r = 0; the angular factor is 0 at the centre pixel for m > 0).  The band limit
    m <= r + 1 was picked by measurement (tests/test_cyclic_conv.py): m <= 2r on a 5x5
    kernel aliases (non-quarter-turn error ~0.1 instead of ~0.02)."""
    c = (ks - 1) / 2.0
    rows, cols = np.meshgrid(np.arange(ks), np.arange(ks), indexing="ij")
    x, y = (cols - c).reshape(-1), (c - rows).reshape(-1)   # y up
    rad = np.hypot(x, y)
    phi = np.arctan2(y, x) - t                               # angle of R(-t) p
    mask = circular_mask(ks, dtype=torch.float64).reshape(-1).numpy()
    phi0 = np.arctan2(y, x)
    cols_t = []
    for r in range(int(math.floor(c + 1e-9)) + 1):
        g = np.exp(-((rad - r) ** 2) / (2 * sigma ** 2)) * mask
        for m in range(0, r + 2 if r else 1):
            fns = (np.cos,) if m == 0 else (np.cos, np.sin)
            ang = [np.where(rad < 1e-9, 1.0 if m == 0 else 0.0, fn(m * phi)) for fn in fns]
            ang0 = [np.where(rad < 1e-9, 1.0 if m == 0 else 0.0, fn(m * phi0)) for fn in fns]
            # one norm per (cos, sin) pair, so that rotating the kernel is an orthogonal
            # rotation of the coefficient pair (tested)
            n = math.sqrt(np.mean([np.sum((g * a) ** 2) for a in ang0]))
            if n > 1e-6:
                cols_t += [g * a / n for a in ang]
    return np.stack(cols_t, 1)


BASES = ("auto", "pixel", "steerable")


@lru_cache(maxsize=None)
def _kernel_rotation_np(ks: int, u: int, basis: str = "pixel") -> np.ndarray:
    """(u, ks*ks, n): matrix k maps the kernel parameters (n = ks*ks pixels, or the
    steerable coefficients) to the kernel rotated by k, flattened row-major."""
    P = _rot90_perm(ks)
    c = math.gcd(u, 4)
    s = u // c
    if basis == "steerable":
        base = [_steerable_samples(ks, 2 * math.pi * k0 / u) for k0 in range(s)]
    elif s == 1:
        base = [np.eye(ks * ks)]
    else:
        m = np.diag(circular_mask(ks, dtype=torch.float64).reshape(-1).numpy())
        base = [m @ _bilinear_rotation(ks, 2 * math.pi * k0 / u) @ m if k0 else m for k0 in range(s)]
    mats = []
    for k in range(u):
        k0, q = _coset(k, u)
        mats.append(np.linalg.matrix_power(P, q % 4) @ base[k0])
    out = np.stack(mats)
    out.setflags(write=False)
    return out


def kernel_rotation_matrices(kernel_size: int, u: int, basis: str = "pixel", dtype=torch.float64) -> torch.Tensor:
    """The ``(u, ks*ks, n)`` matrices M_k giving the (row-major flattened) kernel of group
    element k from the kernel parameters.  ``basis="pixel"`` (n = ks*ks): rot90
    permutations for u in {1, 2, 4}, otherwise the masked bilinear interpolation;
    ``"steerable"`` (n = number of basis functions): the sampled rotated steerable basis.
    Both are carried over the cosets of the quarter turns (``M_(k + u/4) = P M_k`` when
    4 | u), see the module docstring.

    >>> M = kernel_rotation_matrices(3, 4)
    >>> K = torch.arange(9.).view(3, 3)
    >>> torch.equal((M[1].float() @ K.flatten()).view(3, 3), torch.rot90(K, 1, dims=(-2, -1)))
    True
    >>> kernel_rotation_matrices(5, 8, "steerable").shape      # 1 + 5 + 7 basis functions
    torch.Size([8, 25, 13])
    """
    ks, u = check_int(kernel_size, "kernel_size"), check_order(u)
    if basis not in ("pixel", "steerable"):
        raise ValueError(f"basis must be 'pixel' or 'steerable', got {basis!r}")
    return torch.tensor(_kernel_rotation_np(ks, u, basis), dtype=dtype)


# ------------------------------------------------------------------------------- modules
class _RotConvBase(nn.Module):
    """Shared machinery: kernel rotation (rot90 or cached matrices), validation, checks."""

    def _setup(self, u, kernel_size, padding, bias, basis):
        self.u = check_order(u)
        self.kernel_size = check_int(kernel_size, "kernel_size")
        self.padding = self.kernel_size // 2 if padding is None else check_int(padding, "padding", 0)
        if not isinstance(bias, (bool, np.bool_)):
            raise ValueError(f"bias must be True or False, got {bias!r}")
        if basis not in BASES:
            raise ValueError(f"basis must be one of {BASES}, got {basis!r}")
        quarter_only = self.u // math.gcd(self.u, 4) == 1   # every element a quarter turn
        self.basis = ("pixel" if quarter_only else "steerable") if basis == "auto" else basis
        # exact rot90 of free pixel kernels (no buffer) vs. cached (u, ks*ks, n) matrices
        self.exact = quarter_only
        self._quarter = [(4 * k) // self.u for k in range(self.u)]
        self._use_rot90 = quarter_only and self.basis == "pixel"
        if not self._use_rot90:
            self.register_buffer("_rot", torch.tensor(self._rot_exact(), dtype=torch.get_default_dtype()),
                                 persistent=False)
        ks = self.kernel_size
        self._tail = (ks, ks) if self.basis == "pixel" else (self._rot.shape[-1],)

    def _rot_exact(self) -> np.ndarray:
        return _kernel_rotation_np(self.kernel_size, self.u, self.basis)

    def _init_weight(self, *lead: int, fan_in: int) -> nn.Parameter:
        """Uniform init with the bound of nn.Conv2d (1/sqrt(fan_in)) per kernel pixel; for the
        steerable basis rescaled so that E|kernel|^2 matches (basis columns have unit norm)."""
        kk = self.kernel_size ** 2
        bound = 1.0 / math.sqrt(fan_in * kk)
        if self.basis == "steerable":
            bound *= math.sqrt(kk / self._tail[0])
        return nn.Parameter(torch.empty(*lead, *self._tail).uniform_(-bound, bound))

    def _apply(self, fn, recurse=True):
        # re-derive the rotation matrices from their float64 originals after a dtype change
        # (an upcast float32 buffer would keep float32 rounding)
        out = super()._apply(fn, recurse)
        buf = self._buffers.get("_rot")
        if buf is not None and buf.is_floating_point() and buf.device.type != "meta":
            exact = torch.tensor(self._rot_exact(), dtype=buf.dtype, device=buf.device)
            if not torch.equal(buf, exact):
                self._buffers["_rot"] = exact
        return out

    def _rotate_stack(self, w: torch.Tensor, dim) -> torch.Tensor:
        """Kernels of ``w`` (parameters in the last dims: (ks, ks) pixels or (n,) steerable
        coefficients) rotated: slice k of ``dim`` by k, or when ``dim`` is None the u
        rotations of ``w`` stacked at dim 1.  Returns pixel kernels ``(..., ks, ks)``."""
        ks = self.kernel_size
        if self._use_rot90:
            if dim is None:
                return torch.stack([torch.rot90(w, q, dims=(-2, -1)) for q in self._quarter], dim=1)
            return torch.stack([torch.rot90(w.select(dim, k), q, dims=(-2, -1))
                                for k, q in enumerate(self._quarter)], dim=dim)
        M = self._rot.to(w.dtype)
        wf = w.flatten(-2) if self.basis == "pixel" else w
        if dim is None:   # w: (o, c, n)
            out = torch.einsum("kpq,ocq->okcp", M, wf)
        else:             # w: (o, i, k, j, n)
            out = torch.einsum("kpq,oikjq->oikjp", M, wf)
        return out.unflatten(-1, (ks, ks))

    def _check_input(self, x: torch.Tensor) -> tuple:
        name = type(self).__name__
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} expects a torch.Tensor, got {type(x).__name__}")
        if x.ndim < 3:
            raise ValueError(f"{name} expects a feature map (..., {self.in_channels}, H, W) with at least 3 dims, "
                             f"got shape {tuple(x.shape)}")
        if x.shape[-3] != self.in_channels:
            raise ValueError(f"{name} expected {self.in_channels} input channels ({self.in_rep} of C_{self.u}, "
                             f"axis -3), got shape {tuple(x.shape)}")
        return x.shape[:-3]

    def _conv_weights(self) -> tuple:
        """``(kernel, bias)`` of the one ``conv2d`` call: the stacked kernel of
        :meth:`kernel` and the per-field bias repeated over the u channels of each field."""
        return self.kernel(), None if self.bias is None else self.bias.repeat_interleave(self.u)

    def _memo_tensors(self) -> list:
        """What the conv weights are a deterministic function of: the parameters as the
        forward reads them (through a parametrization, if any) and the buffers (a replaced
        or mutated ``_rot`` invalidates the memo too)."""
        params = self._parameters
        return [params[n] if n in params else getattr(self, n) for n in ("weight", "bias")] + list(self._buffers.values())

    def train(self, mode: bool = True):
        """As ``nn.Module.train``; switching to eval mode also builds the inference memo of
        the stacked kernel now (on the CPU), as escnn's ``R2Conv`` expands its filter on
        ``.eval()``, so the first inference call does not pay for it."""
        out = super().train(mode)
        if not mode and self.weight.is_cpu:
            with torch.no_grad():
                _memoised(self, "conv", self._memo_tensors(), self._conv_weights)
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., in_channels, H, W)`` -> ``(..., out_fields * u, H', W')``: one ``conv2d``
        with the stacked kernel.  Under autograd the kernel is rebuilt on every call; in CPU
        inference it is memoised (:func:`cyclic.linear._memoised`: reused while every
        parameter and buffer equals the snapshot it was built from, however it was changed)."""
        lead = self._check_input(x)
        kernel, b = _memoised(self, "conv", self._memo_tensors(), self._conv_weights)
        if len(lead) == 1:
            return F.conv2d(x, kernel, b, padding=self.padding)
        y = F.conv2d(x.reshape(-1, *x.shape[-3:]), kernel, b, padding=self.padding)
        return y.reshape(*lead, *y.shape[-3:])

    def check_equivariance(self, size: int | None = None, batch: int = 2, elements=None, seed: int = 0,
                           mode: str = "bilinear") -> float:
        """Max relative error ``max_g |f(g . x) - g . f(x)| / max |f(x)|`` over random
        ``(batch, C, size, size)`` inputs (default size ``2 * kernel_size + 3``) in the module's
        dtype and device, for ``elements`` (default: every g whose image rotation is exact,
        :func:`exact_elements` -- there the error is float round-off, ~1e-7 in float32,
        ~1e-16 in float64).  Other elements resample white-noise images over the whole frame
        (``mode`` of :func:`cyclic.image.rotate_image`) and so measure mostly the resampling
        of noise and the frame corners; ``tests/test_cyclic_conv.py`` measures them on
        smooth images inside the inscribed disk instead."""
        p = next(self.parameters())
        size = 2 * self.kernel_size + 3 if size is None else check_int(size, "size")
        gen = torch.Generator().manual_seed(seed)
        x = torch.randn(batch, self.in_channels, size, size, generator=gen, dtype=torch.float64)
        x = x.to(dtype=p.dtype, device=p.device)
        els = exact_elements(self.u) if elements is None else elements
        res = _check_equivariance(
            self, lambda g, t: rotate_fields(t, g, self.in_rep, mode),
            lambda g, t: rotate_fields(t, g, self.out_rep, mode), x=x, u=self.u, elements=els)
        return res.max_rel

    def extra_repr(self) -> str:
        return (f"{self.in_rep} -> {self.out_rep} (C_{self.u}), kernel_size={self.kernel_size}, "
                f"padding={self.padding}, basis={self.basis}")


class LiftingConv2d(_RotConvBase):
    """Lifting convolution: an image with ``in_channels`` scalar channels -> ``out_fields``
    regular fields over C_u.

    ``(..., C, H, W)`` -> ``(..., out_fields * u, H', W')``, ``H' = H + 2*padding -
    kernel_size + 1``; output channel ``o * u + k`` is field o at group element k:

        y[o, k] = x * R_k W[o] + b[o]        (* = conv2d, a cross-correlation)

    with one learnable base kernel ``weight`` per field -- ``(out_fields, C, ks, ks)`` pixels,
    or ``(out_fields, C, n)`` steerable coefficients -- and a bias ``(out_fields,)`` shared
    by the u channels of a field (an invariant bias).
    Contract: ``f(rotate_image(x, g)) = rotate_fields(f(x), g, out_rep)``, i.e. the output
    map rotates and every field's group index shifts by +g (rho_reg); exact for the
    quarter turns (every g for u in {1, 2, 4}), approximate otherwise (interpolated,
    disk-masked kernels; see the module docstring).

    Attributes: ``in_rep = Rep.trivial(u, C)``, ``out_rep = Rep.regular(u, out_fields)``
    (per-pixel representations), ``exact`` (True for u in {1, 2, 4}).

    Args:
        in_channels, out_fields: integers >= 1.
        u: group order.
        kernel_size: side of the square kernel (odd sizes keep the centre on a pixel).
        padding: symmetric zero padding (default ``kernel_size // 2``).
        bias: learn the per-field bias.
        basis: ``"auto"`` (``"pixel"`` for u in {1, 2, 4}, else ``"steerable"``), ``"pixel"``
            or ``"steerable"`` -- how kernels are parametrised and rotated (module docstring).
    """

    def __init__(self, in_channels: int, out_fields: int, u: int, kernel_size: int = 3,
                 padding: int | None = None, bias: bool = True, basis: str = "auto"):
        super().__init__()
        self.in_channels = check_int(in_channels, "in_channels")
        self.out_fields = check_int(out_fields, "out_fields")
        self._setup(u, kernel_size, padding, bias, basis)
        self.in_rep, self.out_rep = Rep.trivial(self.u, self.in_channels), Rep.regular(self.u, self.out_fields)
        self.weight = self._init_weight(self.out_fields, self.in_channels, fan_in=self.in_channels)
        self.bias = nn.Parameter(torch.zeros(self.out_fields)) if bias else None

    def kernel(self) -> torch.Tensor:
        """The stacked ``(out_fields * u, C, ks, ks)`` kernel: row ``o*u + k`` is R_k W[o]."""
        return self._rotate_stack(self.weight, None).flatten(0, 1)


class GroupConv2d(_RotConvBase):
    """Regular -> regular group convolution over C_u.

    ``(..., in_fields * u, H, W)`` -> ``(..., out_fields * u, H', W')`` (channel ``f*u + j``:
    field f at group element j):

        y[o, k] = sum_{i, j} x[i, j] * R_k W[o, i, (j - k) mod u] + b[o]

    with learnable ``weight`` ``(out_fields, in_fields, u, ks, ks)`` (pixels; ``(..., u, n)``
    steerable coefficients) -- u kernels per field pair instead of the u^2 of a plain conv
    with the same channels -- and ``bias`` ``(out_fields,)``.  With 1x1 kernels this is
    :func:`cyclic.RegularLinear` at every pixel, whose weight ``w[o, i, s]`` multiplies
    output index minus input index s; here the third weight index is input minus output,
    ``w_linear[o, i, s] = weight[o, i, -s mod u]`` (tested).
    Contract: ``f(rotate_fields(x, g, in_rep)) = rotate_fields(f(x), g, out_rep)``; exact
    for the quarter turns (every g for u in {1, 2, 4}), approximate otherwise.

    Attributes: ``in_rep = Rep.regular(u, in_fields)``, ``out_rep = Rep.regular(u,
    out_fields)``, ``exact``.  Args as :class:`LiftingConv2d`.
    """

    def __init__(self, in_fields: int, out_fields: int, u: int, kernel_size: int = 3,
                 padding: int | None = None, bias: bool = True, basis: str = "auto"):
        super().__init__()
        self.in_fields = check_int(in_fields, "in_fields")
        self.out_fields = check_int(out_fields, "out_fields")
        self._setup(u, kernel_size, padding, bias, basis)
        self.in_channels = self.in_fields * self.u
        self.in_rep, self.out_rep = Rep.regular(self.u, self.in_fields), Rep.regular(self.u, self.out_fields)
        self.weight = self._init_weight(self.out_fields, self.in_fields, self.u, fan_in=self.in_channels)
        self.bias = nn.Parameter(torch.zeros(self.out_fields)) if bias else None
        j = torch.arange(self.u)
        self.register_buffer("_shift", (j[None, :] - j[:, None]) % self.u, persistent=False)  # [k, j] = (j-k) mod u

    def kernel(self) -> torch.Tensor:
        """The stacked ``(out_fields*u, in_fields*u, ks, ks)`` kernel: entry
        ``[(o, k), (i, j)] = R_k W[o, i, (j - k) mod u]``."""
        w = self.weight[:, :, self._shift]                  # (o, i, k, j, *params)
        w = self._rotate_stack(w, 2)                         # rotate slice k by k
        ks = self.kernel_size
        return w.permute(0, 2, 1, 3, 4, 5).reshape(self.out_fields * self.u, self.in_channels, ks, ks)


class GroupPooling2d(nn.Module):
    """Pool regular fields over the group axis per pixel: ``(..., F*u, H, W)`` ->
    ``(..., F, H, W)`` (``mode="max"`` or ``"mean"``).  Invariant on the channel axis
    (rho_reg permutes a field's u channels), so ``f(rotate_fields(x, g, in_rep)) =
    rotate_image(f(x), g)``: the output is F scalar (trivial) maps, ``out_rep =
    Rep.trivial(u, F)``."""

    def __init__(self, fields: int, u: int, mode: str = "max"):
        super().__init__()
        self.fields, self.u = check_int(fields, "fields"), check_order(u)
        if mode not in ("mean", "max"):
            raise ValueError(f"GroupPooling2d mode must be 'mean' or 'max', got {mode!r}")
        self.mode = mode
        self.in_rep, self.out_rep = Rep.regular(self.u, self.fields), Rep.trivial(self.u, self.fields)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., fields*u, H, W)`` -> ``(..., fields, H, W)``: max or mean over each field's u channels."""
        if not isinstance(x, torch.Tensor) or x.ndim < 3 or x.shape[-3] != self.fields * self.u:
            raise ValueError(f"GroupPooling2d expects (..., {self.fields * self.u}, H, W) ({self.fields} regular "
                             f"fields of C_{self.u}), got {tuple(getattr(x, 'shape', ()))}")
        f = x.unflatten(-3, (self.fields, self.u))
        return f.amax(-3) if self.mode == "max" else f.mean(-3)

    def extra_repr(self) -> str:
        return f"{self.fields}xreg -> {self.fields}x0 (C_{self.u}), mode={self.mode}"
