"""Weight-tied equivariant linear maps between any two representations of C_u.

A linear map W: V_in -> V_out is equivariant when W rho_in(g) = rho_out(g) W for all
g (paper Sec. 3.1; escnn's ``R2Conv``/``Linear`` in the 1x1 case).  The equivariant
maps form a vector space Hom_G(V_in, V_out); we parametrise W by a basis of it, so
the number of free parameters is exactly dim Hom_G(V_in, V_out) -- the minimum.

Block by block (a direct sum maps block to block):

* regular -> regular: block-circulant. W[(o, j), (i, k)] = w[o, i, (j - k) mod u],
  so a layer from C_in to C_out regular fields has C_out * C_in * u parameters
  (instead of C_out * C_in * u^2 for a dense layer).
* trivial -> regular: broadcast a scalar to the constant field (1 parameter).
* regular -> trivial: pool (sum over the group axis, 1 parameter).
* irreps <-> regular, irreps <-> irreps: the commutant computed from the Reynolds
  projector  P(E) = 1/|G| sum_g rho_out(g) E rho_in(g)^-1 , which projects any
  matrix E onto Hom_G (rho_w <-> reg goes "through the change of basis": the
  resulting maps are rows/columns of the real DFT, see ``regular_to_irreps_basis``).

A bias is added only in the fixed subspace of rho_out (trivial coordinates, and a
constant per regular field), the only place an equivariant bias can live.

Two execution paths for regular -> regular (``path=`` of :class:`EquivariantLinear`):

* ``"dense"``: expand ``w`` to the block-circulant ``(C_out*u, C_in*u)`` matrix W with
  one ``index_select`` (the gradient is summed back along the circulant diagonals by a
  gather + sum, see :func:`circulant_expand`) and call ``F.linear``; in CPU inference
  (no grad) W is memoised (checked against a snapshot of the parameters, see
  :func:`_memoised`), so it costs one ``nn.Linear`` call plus a parameter comparison.
* ``"fourier"``: the real DFT along the group axis diagonalises every circulant block
  (``y[o] = sum_i w[o, i] (*) x[i]`` is a circular convolution, so
  ``DFT(y)[o, f] = sum_i DFT(w)[o, i, f] DFT(x)[i, f]``): frequencies 0 and u/2 mix the
  fields with a real ``C_out x C_in`` matrix, each other pair (f, u - f) with one complex
  (2x2 real) matrix -- about ``2u`` instead of ``u^2`` multiply-adds per
  ``(C_out, C_in)`` pair, see :func:`fourier_regular_linear`.
* ``"auto"`` (default): ``"fourier"`` where it was measured faster on CPU (u >= 8 and
  widths >= 512, or u >= 4 and widths >= 1024; see :func:`auto_path`), else
  ``"dense"``.  Both paths compute the same function to float round-off, with the same
  parameters and ``state_dict``.

Layout and contract: input ``(..., in_rep.dim)`` with any number of leading dims (none
included), regular blocks laid out ``(..., channels, u)`` flattened (group index
fastest); every layer satisfies ``f(rho_in(g) x) = rho_out(g) f(x)`` for all g in C_u,
to float round-off in the layer's dtype (float64 layers to ~1e-15 relative: the Hom
bases are computed in float64 and every constant buffer is re-derived from that float64
original whenever the module changes dtype or device, see ``EquivariantLinear._apply``).

>>> import torch
>>> from cyclic import Rep
>>> lin = EquivariantLinear(Rep("2xreg", 8), Rep("3xreg", 8))
>>> lin.num_free_parameters()        # 3*2*8 weights + 3 biases
51
>>> x = Rep("2xreg", 8).randn(5)
>>> y1 = lin(Rep("2xreg", 8).act(3, x)); y2 = Rep("3xreg", 8).act(3, lin(x))
>>> bool(torch.allclose(y1, y2, atol=1e-6))
True

Why one file of over 500 lines: the Hom-space bases, the two execution paths (dense
block-circulant and Fourier) and the layer that picks between them share private helpers and
one memo; split apart, each part would import the others' internals.
"""
from __future__ import annotations

import contextlib
import math
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ._fields import RepModule, regular_fields
from .group import check_int
from .reps import Block, Rep, _canonical_rows

__all__ = ["EquivariantLinear", "RegularLinear", "hom_basis", "circulant_expand", "fourier_regular_linear",
           "auto_path", "fixed_subspace_basis", "PATHS"]

#: the execution paths ``path=`` of :class:`EquivariantLinear` accepts (module docstring)
PATHS = ("auto", "dense", "fourier")


@lru_cache(maxsize=None)
def _hom_basis_np(kin: Block, kout: Block, u: int) -> np.ndarray:
    Min, Mout = kin.matrices(u), kout.matrices(u)
    di, do = Min.shape[-1], Mout.shape[-1]
    if kin.kind == "reg" and kout.kind == "reg":
        # The circulant basis, ordered so that parameter s multiplies the shift
        # matrix with ones where (j - k) mod u == s (j: output, k: input index).
        j = np.arange(u)[:, None]
        k = np.arange(u)[None, :]
        out = np.stack([((j - k) % u == s).astype(np.float64) for s in range(u)])
        out.setflags(write=False)
        return out
    # Reynolds projector on vec(E) (row-major): vec(A E B^T) = kron(A, B) vec(E).
    P = np.mean([np.kron(Mout[g], Min[g]) for g in range(u)], axis=0)
    U, s, _ = np.linalg.svd(P)
    k = int((s > 0.5).sum())
    if k == 0:
        return np.zeros((0, do, di))
    B = _canonical_rows(U[:, :k].T)
    B = B / np.abs(B).max(axis=1, keepdims=True)  # readable: largest entry is +-1
    # Drop SVD round-off where the exact entry is 0 or +-1, keep every other entry at full
    # float64 precision (rounding to a fixed number of decimals would cost equivariance:
    # cos(2 pi / 5) rounded to 12 decimals is off by 4e-13).
    B = np.where(np.abs(B) < 1e-12, 0.0, B)
    B = np.where(np.abs(np.abs(B) - 1.0) < 1e-12, np.sign(B), B) + 0.0
    out = B.reshape(k, do, di)
    out.setflags(write=False)
    return out


def hom_basis(in_block: Block, out_block: Block, u: int, dtype=torch.float64) -> torch.Tensor:
    """Basis of Hom_G(block_in, block_out), shape ``(n_basis, d_out, d_in)``: every
    ``B = basis[k]`` satisfies ``B rho_in(g) = rho_out(g) B`` for all g.

    For regular -> regular it is the u cyclic shift matrices (circulants); otherwise
    the range of the Reynolds projector (see the module docstring), computed in float64
    (exact to float64 round-off, ~1e-16) and then cast once to ``dtype``.

    >>> from cyclic.reps import Block
    >>> hom_basis(Block("irrep", 0), Block("reg"), 4)[0, :, 0]   # broadcast
    tensor([1., 1., 1., 1.], dtype=torch.float64)
    >>> hom_basis(Block("irrep", 1), Block("irrep", 2), 8).shape[0]   # Schur: no map
    0
    """
    return torch.tensor(_hom_basis_np(in_block, out_block, u), dtype=dtype)


# ---------------------------------------------------------------------------------------
# Dense path: the block-circulant matrix from its first columns.
#
#   W[(o, j), (i, k)] = w[o, i, (j - k) mod u]        (o, j: output field / group index;
#                                                      i, k: input field / group index)
#
# For a fixed output field o, row block W[o] = W.view(C_out, u, C_in * u)[o] is a gather
# of the C_in * u entries of w[o] with a (u, C_in * u) index table that does not depend
# on o, so W is one ``index_select`` along dim 1 of ``w.view(C_out, C_in * u)``.  The
# gradient is  dL/dw[o, i, s] = sum_j G[o, j, i, (j - s) mod u]  (G = dL/dW viewed
# (C_out, u, C_in, u)): again one index_select (over the flattened (j, i, k) axis of G)
# followed by a sum over j.  Both index tables have only u * C_in * u entries.


def _circulant_tables_impl(ci: int, u: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    j = torch.arange(u, device=device).view(u, 1, 1)
    i = torch.arange(ci, device=device).view(1, ci, 1)
    k = torch.arange(u, device=device).view(1, 1, u)  # input group index (forward) / shift s (backward)
    fwd = (i * u + (j - k) % u).reshape(-1)  # [j, i, k] -> flat index of w[o, i, (j - k) mod u] in w[o]
    bwd = (j * ci * u + i * u + (j - k) % u).reshape(-1)  # [j, i, s] -> flat index of G[o, j, i, (j - s) mod u]
    return fwd, bwd


@lru_cache(maxsize=128)
def _circulant_tables_cached(ci: int, u: int, device):
    # built outside inference mode: an inference tensor in a cache would make every later
    # autograd use fail ("Inference tensors cannot be saved for backward")
    with torch.inference_mode(False):
        return _circulant_tables_impl(ci, u, device)


def _circulant_tables(ci: int, u: int, device):
    # under torch.compile the (tiny) tables are traced as ops rather than read from a cache
    if torch.compiler.is_compiling():
        return _circulant_tables_impl(ci, u, device)
    return _circulant_tables_cached(ci, u, device)


def _repeat_index_impl(n: int, u: int, device) -> torch.Tensor:
    return torch.arange(n * u, device=device) // u  # [0]*u + [1]*u + ...


@lru_cache(maxsize=128)
def _repeat_index_cached(n: int, u: int, device):
    with torch.inference_mode(False):  # see _circulant_tables_cached
        return _repeat_index_impl(n, u, device)


def _repeat_fields(v: torch.Tensor, u: int) -> torch.Tensor:
    """``(n,)`` -> ``(n*u,)``, each entry repeated u times (one value per regular field
    broadcast over its u group entries, the layout ``(..., n, u)`` flattened): the same
    values as ``v.repeat_interleave(u)``, as one ``index_select`` -- a single autograd node
    (``repeat_interleave`` records four), which matters for the per-call cost of small
    layers in training."""
    n = v.shape[0]
    if torch.compiler.is_compiling():
        return torch.index_select(v, 0, _repeat_index_impl(n, u, v.device))
    return torch.index_select(v, 0, _repeat_index_cached(n, u, v.device))


class _CirculantExpand(torch.autograd.Function):
    """w (C_out, C_in, u) -> W (C_out*u, C_in*u) with the gather/sum backward above
    (at dense width 1536 the scatter-add backward autograd derives for ``torch.take`` /
    ``index_select`` measured 2.5-7x slower)."""

    @staticmethod
    def forward(ctx, w):
        co, ci, u = w.shape
        ctx.shape = (co, ci, u)
        fwd, _ = _circulant_tables(ci, u, w.device)
        return torch.index_select(w.reshape(co, ci * u), 1, fwd).view(co * u, ci * u)

    @staticmethod
    def backward(ctx, g):
        co, ci, u = ctx.shape
        _, bwd = _circulant_tables(ci, u, g.device)
        return torch.index_select(g.reshape(co, u * ci * u), 1, bwd).view(co, u, ci, u).sum(1)


def circulant_expand(w: torch.Tensor) -> torch.Tensor:
    """Block-circulant dense matrix of ``w`` (shape ``(C_out, C_in, u)``):
    ``W[(o, j), (i, k)] = w[o, i, (j - k) mod u]``, shape ``(C_out*u, C_in*u)``, rows and
    columns field-major (group index fastest).  Differentiable in ``w``.

    >>> circulant_expand(torch.tensor([[[1., 2., 3.]]]))
    tensor([[1., 3., 2.],
            [2., 1., 3.],
            [3., 2., 1.]])
    """
    if not isinstance(w, torch.Tensor) or w.ndim != 3:
        raise ValueError(f"circulant_expand expects w of shape (C_out, C_in, u), got {tuple(getattr(w, 'shape', ()))}")
    co, ci, u = w.shape
    if (w.numel() * u < _CUSTOM_BACKWARD_MIN or torch.compiler.is_compiling()
            or not (w.requires_grad and torch.is_grad_enabled()) or torch._C._are_functorch_transforms_active()):
        # plain op: traceable, autograd derives its (scatter-add) backward; below the
        # threshold that is cheaper than the Python-level autograd.Function call
        fwd, _ = _circulant_tables(ci, u, w.device)
        return torch.index_select(w.reshape(co, ci * u), 1, fwd).view(co * u, ci * u)
    return _CirculantExpand.apply(w)


_CUSTOM_BACKWARD_MIN = 1 << 17  # entries of W from which the gather + sum backward pays off


# ---------------------------------------------------------------------------------------
# Fourier path.  With the real DFT along the group axis,
#
#   X_f[n, i] = sum_k x[n, i, k] e^{-2 pi i f k / u},   W_f[o, i] = sum_s w[o, i, s] e^{-2 pi i f s / u},
#
# the circulant map y[n, o, j] = sum_{i, k} w[o, i, (j - k) mod u] x[n, i, k] (a circular
# convolution over the group axis) becomes  Y_f = X_f W_f^T  for each frequency f:
# f = 0 (and f = u/2 for even u) are real C_in -> C_out matrices; for 1 <= f <= (u-1)/2,
# with W_f = A_f + i B_f and X_f = Z_re + i Z_im,
#   Re Y_f = Z_re A_f^T - Z_im B_f^T,   Im Y_f = Z_re B_f^T + Z_im A_f^T
# (frequencies u - f are the complex conjugates and are not computed).  Then
#   y[j] = 1/u (sum_{f real} Y_f cos(2 pi f j/u) + 2 sum_{f complex} (Re Y_f cos - Im Y_f sin)(2 pi f j/u)).
#
# All three steps are GEMMs: the forward DFT as (u, u) @ x.view(N*C_in, u)^T, which also
# puts the coefficient axis first -- layout Z (coef, N, C_in), coefficients ordered
# [real frequencies, then (re_f, im_f) for f = 1..h]; the mixing as batched matmuls over
# frequencies; the inverse DFT as (N*C_out, coef) @ (coef, u) GEMMs accumulated into
# the (N, C_out, u) output.  The bias (constant per output field) lives at f = 0 only.


def _fourier_mats_impl(u: int, dtype, device):
    """(D, R, IA, IB, nr, h): forward real-DFT rows D (u, u) (coefficients [real
    frequencies 0 (and u/2), then re_f, im_f for f = 1..h]), and the inverse-DFT rows for
    the real-frequency products R (nr, u) and for the complex ones IA / IB (2h, u)."""
    h = (u - 1) // 2  # complex frequencies 1..h
    real = [0] + ([u // 2] if u % 2 == 0 else [])
    ang = 2 * math.pi * torch.arange(u, dtype=torch.float64, device=device) / u
    rows = [torch.cos(f * ang) for f in real]
    inv_real = [torch.cos(f * ang) / u for f in real]
    inv_a, inv_b = [], []
    for f in range(1, h + 1):
        c, s = torch.cos(f * ang), torch.sin(f * ang)
        rows += [c, -s]  # re_f, im_f rows of the forward DFT
        inv_a += [2 * c / u, -2 * s / u]  # y += P_A[f, re] * 2cos/u + P_A[f, im] * (-2 sin/u)
        inv_b += [-2 * s / u, -2 * c / u]  # y += P_B[f, re] * (-2 sin/u) - P_B[f, im] * 2cos/u
    empty = ang.new_zeros(0, u)
    mats = [torch.stack(rows), torch.stack(inv_real), torch.stack(inv_a) if h else empty,
            torch.stack(inv_b) if h else empty]
    return (*(m.to(dtype) for m in mats), len(real), h)


@lru_cache(maxsize=64)
def _fourier_mats_cached(u: int, dtype, device):
    with torch.inference_mode(False):  # see _circulant_tables_cached
        return _fourier_mats_impl(u, dtype, device)


def _fourier_mats(u: int, dtype, device):
    if torch.compiler.is_compiling():
        return _fourier_mats_impl(u, dtype, device)
    return _fourier_mats_cached(u, dtype, device)


def _fourier_weights(w: torch.Tensor, b: torch.Tensor | None):
    """Frequency-domain weights of w (C_out, C_in, u): WR (nr, C_in, C_out) for the real
    frequencies, WA / WB (h, C_in, C_out) = A_f^T / B_f^T for the complex ones, and the
    bias as the f = 0 offset (nr, 1, C_out) (None without bias)."""
    co, ci, u = w.shape
    D, _, _, _, nr, h = _fourier_mats(u, w.dtype, w.device)
    Wc = (w.reshape(co * ci, u) @ D.t()).view(co, ci, u).permute(2, 1, 0)  # (coef, C_in, C_out)
    WR = Wc[:nr].contiguous()
    WA, WB = Wc[nr::2][:h].contiguous(), Wc[nr + 1::2].contiguous()
    off = None
    if b is not None:
        off = (b * u).view(1, 1, co)
        if nr == 2:
            off = torch.cat([off, torch.zeros_like(off)])
    return WR, WA, WB, off


def _fourier_apply(x: torch.Tensor, WR, WA, WB, off, u: int) -> torch.Tensor:
    ci, co = WR.shape[1], WR.shape[2]
    D, R, IA, IB, nr, h = _fourier_mats(u, WR.dtype, WR.device)
    lead = x.shape[:-1]
    x2 = x.reshape(-1, u)  # (N*C_in, u)
    N = x2.shape[0] // ci
    Z = (D @ x2.t()).view(u, N, ci)  # (coef, N, C_in)
    PR = torch.bmm(Z[:nr], WR) if off is None else torch.baddbmm(off, Z[:nr], WR)  # (nr, N, C_out)
    y = PR.view(nr, N * co).t() @ R  # (N*C_out, u)
    if h:
        Zc = Z[nr:].view(h, 2 * N, ci)  # rows [re_f; im_f] of each complex frequency
        PA = torch.bmm(Zc, WA).view(2 * h, N * co)  # [Z_re A^T; Z_im A^T]
        PB = torch.bmm(Zc, WB).view(2 * h, N * co)  # [Z_re B^T; Z_im B^T]
        y = torch.addmm(torch.addmm(y, PA.t(), IA), PB.t(), IB)
    return y.view(*lead, co * u)


def fourier_regular_linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    """The block-circulant layer ``y = W x + b`` computed in the irrep (real-DFT) basis.

    ``x``: ``(..., C_in*u)`` (fields ``(C_in, u)``, group index fastest); ``w``:
    ``(C_out, C_in, u)`` with ``W[(o, j), (i, k)] = w[o, i, (j - k) mod u]``; ``b``:
    ``(C_out,)``, added to every group index of its field.  Returns ``(..., C_out*u)``,
    equal to ``F.linear(x, circulant_expand(w), b.repeat_interleave(u))`` to float
    round-off.  The DFT of each circulant block ``w[o, i, :]`` diagonalises it, so the
    fields are mixed frequency by frequency (real ``C_out x C_in`` matrices at f = 0 and
    u/2, complex ones -- 4 real GEMMs of that size -- at each 1 <= f < u/2): about
    ``2u`` instead of ``u^2`` multiply-adds per field pair, plus three thin GEMMs for
    the transforms (O(u) per entry of x and y).

    >>> w, x = torch.randn(3, 2, 8), torch.randn(5, 16)
    >>> y = fourier_regular_linear(x, w)
    >>> bool(torch.allclose(y, x @ circulant_expand(w).T, atol=1e-5))
    True
    """
    if not isinstance(w, torch.Tensor) or w.ndim != 3:
        raise ValueError(f"fourier_regular_linear expects w of shape (C_out, C_in, u), got {tuple(getattr(w, 'shape', ()))}")
    co, ci, u = w.shape
    if not isinstance(x, torch.Tensor) or x.ndim == 0 or x.shape[-1] != ci * u:
        raise ValueError(f"fourier_regular_linear expected input with last axis {ci * u} ({ci} fields x u={u}), "
                         f"got {tuple(getattr(x, 'shape', ()))}")
    if b is not None and (not isinstance(b, torch.Tensor) or b.shape != (co,)):
        raise ValueError(f"fourier_regular_linear expects a bias of shape ({co},), got {tuple(getattr(b, 'shape', ()))}")
    return _fourier_apply(x, *_fourier_weights(w, b), u)


def _num_fixed(rep: Rep) -> int:
    """dim of the fixed subspace: one per trivial coordinate, per regular field, and
    2 per R_w block with w = 0 mod u (rho_w, w >= 1, and other R_w fix nothing)."""
    n = 0
    for m, b in rep.terms:
        if b.kind == "reg" or (b.kind == "irrep" and b.w == 0):
            n += m
        elif b.kind == "rot" and b.w % rep.u == 0:
            n += 2 * m
    return n


def fixed_subspace_basis(rep: Rep) -> torch.Tensor:
    """Basis of {v : rho(g) v = v for all g} as rows with max entry 1, shape ``(k, dim)``
    float64: e_i per trivial coordinate (and per coordinate of an R_w with w = 0 mod u),
    the all-ones vector on each regular field, in coordinate order.  The same rows as
    ``rep.invariant_basis()`` rescaled to max entry 1, built block by block (no
    ``dim x dim`` matrices, so it is instant for wide reps).

    >>> fixed_subspace_basis(Rep("1x0 + 1x1 + 1xreg", 4))
    tensor([[1., 0., 0., 0., 0., 0., 0.],
            [0., 0., 0., 1., 1., 1., 1.]], dtype=torch.float64)
    """
    return torch.tensor(_fixed_subspace_np(rep))


def _fixed_subspace_np(rep: Rep) -> np.ndarray:
    out = np.zeros((_num_fixed(rep), rep.dim))
    r = 0
    for (m, b), sl in zip(rep.terms, rep.slices()):
        d = b.dim(rep.u)
        if b.kind == "reg":
            for c in range(m):
                out[r, sl.start + c * d: sl.start + (c + 1) * d] = 1.0
                r += 1
        elif (b.kind == "irrep" and b.w == 0) or (b.kind == "rot" and b.w % rep.u == 0):
            for c in range(m * d):
                out[r, sl.start + c] = 1.0
                r += 1
    return out


def auto_path(in_fields: int, out_fields: int, u: int) -> str:
    """The execution path ``path="auto"`` picks for a regular -> regular layer.

    ``"fourier"`` when the narrower dense width ``min(in_fields, out_fields) * u`` is at
    least 512 for u >= 8, or at least 1024 for 4 <= u < 8; else ``"dense"``.  Measured
    with ``bench/bench_layers.py`` (CPU, rows 64 and 2048, training and inference): there
    the Fourier path was 0.3-0.9x the time of the dense-expanded one; below those widths,
    and for u <= 3, the transforms and the small per-frequency GEMMs cost more than the
    saved multiply-adds.  Independent of the number of rows, so a layer always runs the
    same arithmetic.

    >>> auto_path(16, 16, 8), auto_path(64, 64, 8), auto_path(128, 128, 4), auto_path(256, 256, 4)
    ('dense', 'fourier', 'dense', 'fourier')
    """
    if u < 4:
        return "dense"
    return "fourier" if min(in_fields, out_fields) * u >= (512 if u >= 8 else 1024) else "dense"


def _check_layer_args(in_rep, out_rep, bias) -> None:
    """Check the arguments of :class:`EquivariantLinear`: two ``Rep`` of the same C_u and a
    bool ``bias``."""
    if not isinstance(in_rep, Rep) or not isinstance(out_rep, Rep):
        raise ValueError(f"in_rep and out_rep must be cyclic.Rep, got {type(in_rep).__name__} and {type(out_rep).__name__}")
    if in_rep.u != out_rep.u:
        raise ValueError(
            f"mismatched group orders: in_rep is a representation of C_{in_rep.u}, out_rep of C_{out_rep.u}"
        )
    if not isinstance(bias, (bool, np.bool_)):
        raise ValueError(f"bias must be True or False, got {bias!r}")


class EquivariantLinear(RepModule):
    """Equivariant linear layer ``y = W x + b`` from ``in_rep`` to ``out_rep``.

    Input ``(..., in_rep.dim)`` with any number of leading dims (none included), output
    ``(..., out_rep.dim)``; regular fields are laid out ``(..., channels, u)`` flattened
    (group index fastest).  Contract: ``f(rho_in(g) x) = rho_out(g) f(x)`` for every g;
    ``in_rep`` / ``out_rep`` are attributes and :meth:`check_equivariance` verifies the
    contract over all of C_u (:class:`cyclic._fields.RepModule`, shared by every module).

    Parameters (one ``state_dict`` in train and eval mode; the bases are
    non-persistent buffers recomputed from the reps):

    * pure regular -> regular: ``weight`` of shape ``(C_out, C_in, u)``, the
      block-circulant first columns, and ``bias`` of shape ``(C_out,)``;
    * otherwise ``weight_{j}_{i}`` of shape ``(m_out_j, m_in_i, n_basis_ji)`` for each
      pair (output term j, input term i) with a non-zero Hom space, and ``bias`` of
      shape ``(k,)`` with k the dimension of rho_out's fixed subspace.

    dtype and device: the constant buffers (Hom bases, bias basis) follow the module
    through ``.to()`` / ``.double()`` / ``.half()`` / ``.to_empty()`` and are re-derived
    from their float64 originals on every such conversion (never upcast from float32), so
    a float64 layer is equivariant to float64 round-off.  A layer without parameters (a
    zero map: Hom_G(in, out) = 0 and no bias) keeps a 0-element buffer ``_dtype_ref`` so
    its output still follows the module's dtype and device.

    Under autograd the weights are assembled from the parameters on every call (one
    ``index_select`` for the circulant case, or the frequency-domain weights on the
    Fourier path), so they always reflect the parameters; in inference (no grad) they
    are memoised, see :func:`_memoised`.  :meth:`to_linear` exports a plain
    ``nn.Linear`` computing exactly the same function.

    Args:
        in_rep, out_rep: representations of the same C_u.
        bias: add an equivariant bias (ignored when rho_out has no fixed vectors).
        path: how a pure regular -> regular layer is executed (same function, same
            parameters): ``"dense"`` (block-circulant matrix + ``F.linear``),
            ``"fourier"`` (irrep basis, :func:`fourier_regular_linear`) or ``"auto"``
            (:func:`auto_path`; ``"dense"`` under autocast and ``torch.compile``).  May be
            changed later (validated on assignment); other layers accept only ``"auto"``
            and ``"dense"``.
    """

    def __init__(self, in_rep: Rep, out_rep: Rep, bias: bool = True, path: str = "auto"):
        super().__init__()
        _check_layer_args(in_rep, out_rep, bias)
        self.in_rep, self.out_rep, self.u = in_rep, out_rep, in_rep.u
        self.in_features, self.out_features = in_rep.dim, out_rep.dim
        fan_in = max(in_rep.dim, 1)
        self.circulant = in_rep.is_regular and out_rep.is_regular
        self.path = path  # validated by the property setter
        dtype = torch.get_default_dtype()  # parameters and buffers alike
        if self.circulant:
            ci, co, u = in_rep.num_regular_fields, out_rep.num_regular_fields, self.u
            bound = 1.0 / math.sqrt(fan_in)
            # dense[(o, j), (i, k)] = weight[o, i, (j - k) mod u]  (circulant_expand)
            self.weight = nn.Parameter(torch.empty(co, ci, u).uniform_(-bound, bound))
            self._pairs = {}
        else:
            self._init_block_weights(fan_in, dtype)
        self._init_bias(bias, dtype)
        # every tensor the weights are built from, by attribute name (read through getattr
        # when a parametrization or a pruning hook has replaced the plain parameter)
        self._param_names = tuple(self._parameters)
        if next(self.parameters(), None) is None:
            # a zero map without parameters: this empty buffer carries the module's dtype and
            # device through .to() / .double() so the (zero) output follows them
            self.register_buffer("_dtype_ref", torch.zeros(0, dtype=dtype), persistent=False)
        # path="auto" decision for this layer's shape (see auto_path)
        self._auto_fourier = self.circulant and auto_path(
            in_rep.num_regular_fields, out_rep.num_regular_fields, self.u) == "fourier"

    def _init_block_weights(self, fan_in: int, dtype) -> None:
        """The general (not pure regular) case: for each pair (output term j, input term i)
        with a non-zero Hom space, a parameter ``weight_{j}_{i}`` ``(m_out_j, m_in_i,
        n_basis_ji)`` (Kaiming-uniform-matched init, drawn in pair order) and the basis buffer
        ``_basis_{j}_{i}`` ``(n_basis_ji, d_out_j, d_in_i)``; ``_pairs`` maps ``"j_i"`` to
        ``(d_out_j, d_in_i)``."""
        self._pairs = {}  # "j_i" -> (d_out, d_in) of the block pair with a non-zero Hom space
        for jj, ((mo, bo), so) in enumerate(zip(self.out_rep.terms, self.out_rep.slices())):
            for ii, ((mi, bi), si) in enumerate(zip(self.in_rep.terms, self.in_rep.slices())):
                exact = _hom_basis_np(bi, bo, self.u)  # float64 original, cached per block pair
                nb = exact.shape[0]
                if nb == 0:
                    continue
                do, di = exact.shape[1], exact.shape[2]
                # Variance so that E||block||_F^2 matches a dense Kaiming-uniform init.
                norm2 = float((exact ** 2).sum())
                bound = math.sqrt(3.0 * do * di / (fan_in * norm2))
                name = f"weight_{jj}_{ii}"
                self.register_parameter(name, nn.Parameter(torch.empty(mo, mi, nb).uniform_(-bound, bound)))
                self.register_buffer(f"_basis_{jj}_{ii}", torch.tensor(exact, dtype=dtype), persistent=False)
                self._pairs[f"{jj}_{ii}"] = (do, di)

    def _init_bias(self, bias: bool, dtype) -> None:
        """``bias`` ``(k,)`` zeros (k = dim of rho_out's fixed subspace; ``None`` when k = 0 or
        not ``bias``) and the ``_bias_basis`` buffer ``(k, out_rep.dim)`` mapping it to the
        output (``None`` for pure regular outputs, where the bias is repeated per field)."""
        # The fixed subspace of rho_out, one row per bias parameter (max entry 1, so each
        # parameter is the value it adds) -- built block by block, see fixed_subspace_basis.
        k = _num_fixed(self.out_rep)
        if bias and k > 0:
            self.bias = nn.Parameter(torch.zeros(k))
        else:
            self.register_parameter("bias", None)
        # for pure regular outputs the fixed subspace is one constant per field, in field
        # order: a repeat instead of a matmul (same function), and no basis buffer.
        self._bias_repeat = self.circulant and self.bias is not None
        if self.bias is not None and not self._bias_repeat:
            self.register_buffer("_bias_basis", torch.tensor(_fixed_subspace_np(self.out_rep), dtype=dtype),
                                 persistent=False)
        else:
            self._bias_basis = None

    # -- execution path (a validated plain attribute) -------------------------------------
    @property
    def path(self) -> str:
        """``"auto"``, ``"dense"`` or (pure regular layers only) ``"fourier"``."""
        d = self.__dict__
        return d["_path"] if "_path" in d else d.get("path", "auto")

    @path.setter
    def path(self, value: str) -> None:
        if value not in PATHS or (value == "fourier" and not self.circulant):
            allowed = PATHS if self.circulant else ("auto", "dense")
            raise ValueError(f"path must be one of {allowed} for {self.in_rep} -> {self.out_rep}, got {value!r}")
        self.__dict__["_path"] = value
        self.__dict__.pop("_dense_only", None)  # re-derived on the next call (see forward)

    # -- dtype / device of the constant buffers -------------------------------------------
    def _exact_buffer(self, name: str) -> np.ndarray:
        """The float64 original of the constant buffer ``name``."""
        if name == "_bias_basis":
            return _fixed_subspace_np(self.out_rep)
        jj, ii = map(int, name[len("_basis_"):].split("_"))
        return _hom_basis_np(self.in_rep.terms[ii][1], self.out_rep.terms[jj][1], self.u)

    def _apply(self, fn, recurse=True):
        # nn.Module converts buffers with fn: float32 -> float64 by upcasting (keeping the
        # float32 rounding of cos(2 pi k / u)), and to_empty() leaves them uninitialised.
        # Afterwards every constant buffer is made equal to its float64 original rounded
        # once to the buffer's (new) dtype -- in place, so share_memory() etc. keep their
        # storage, and only where it differs.
        out = super()._apply(fn, recurse)
        for name, buf in self._buffers.items():
            if (buf is None or not buf.is_floating_point() or not buf.numel() or buf.device.type == "meta"
                    or not (name == "_bias_basis" or name.startswith("_basis_"))):
                continue
            with torch.no_grad():
                exact = torch.tensor(self._exact_buffer(name), dtype=buf.dtype, device=buf.device)
                if not torch.equal(buf, exact):
                    try:
                        buf.copy_(exact)
                    except RuntimeError:  # e.g. an inference tensor outside inference mode
                        self._buffers[name] = exact
        return out

    def _basis(self, key: str, like: torch.Tensor) -> torch.Tensor:
        B = self._buffers[f"_basis_{key}"]
        if B.dtype == like.dtype and B.device == like.device:
            return B
        # parameters and buffers in different dtypes (a parameter cast on its own): round
        # from the float64 original rather than from the buffer
        return torch.tensor(self._exact_buffer(f"_basis_{key}"), dtype=like.dtype, device=like.device)

    def dense_weight(self) -> torch.Tensor:
        """The full ``(out_dim, in_dim)`` matrix W (differentiable in the parameters);
        ``W rho_in(g) = rho_out(g) W`` for every g."""
        if self.circulant:
            return circulant_expand(self.weight)
        rows = []
        for jj, ((mo, bo), so) in enumerate(zip(self.out_rep.terms, self.out_rep.slices())):
            row = []
            for ii, ((mi, bi), si) in enumerate(zip(self.in_rep.terms, self.in_rep.slices())):
                key = f"{jj}_{ii}"
                if key in self._pairs:
                    p = getattr(self, f"weight_{key}")
                    do, di = self._pairs[key]
                    if bo.kind == "reg" and bi.kind == "reg":  # the circulant basis: one gather
                        row.append(circulant_expand(p))
                        continue
                    row.append(torch.einsum("oib,bxy->oxiy", p, self._basis(key, p)).reshape(mo * do, mi * di))
                else:
                    row.append(self._new_zeros(so.stop - so.start, si.stop - si.start))
            rows.append(torch.cat(row, dim=1) if row else self._new_zeros(so.stop - so.start, 0))
        if not rows:
            return self._new_zeros(0, self.in_features)
        return torch.cat(rows, dim=0)

    def _new_zeros(self, rows: int, cols: int) -> torch.Tensor:
        ref = next(self.parameters(), None)
        if ref is None:
            ref = self._buffers.get("_dtype_ref")
        dtype = ref.dtype if ref is not None else torch.get_default_dtype()
        device = ref.device if ref is not None else None
        return torch.zeros(rows, cols, dtype=dtype, device=device)

    def dense_bias(self) -> torch.Tensor | None:
        """The full ``(out_dim,)`` bias vector (in the fixed subspace of rho_out), or None."""
        if self.bias is None:
            return None
        if self._bias_repeat:
            return _repeat_fields(self.bias, self.u)
        return self.bias @ self._bias_basis.to(self.bias.dtype)  # 0/1 entries: exact in any dtype

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``(..., in_rep.dim)`` -> ``(..., out_rep.dim)``, any leading dims."""
        if not isinstance(x, torch.Tensor) or x.ndim == 0 or x.shape[-1] != self.in_features:
            raise ValueError(
                f"EquivariantLinear expected input with last axis {self.in_features} ({self.in_rep} of C_{self.u}), "
                f"i.e. (..., {self.in_features}), got "
                f"{tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__}"
            )
        d = self.__dict__
        dense_only = d.get("_dense_only")
        if dense_only is None:  # first call, or the path was changed
            path = self.path
            dense_only = d["_dense_only"] = self.circulant and (
                path == "dense" or (path == "auto" and not self._auto_fourier))
        if dense_only:  # a regular -> regular layer that runs the dense path whatever the call
            return self._circulant_dense(x)
        if self.path != "dense" and self._use_fourier(x):
            return _fourier_apply(x, *self._weights("fourier"), self.u)
        return F.linear(x, *self._weights())

    def _circulant_dense(self, x: torch.Tensor) -> torch.Tensor:
        """The dense path of a regular -> regular layer, ``x`` ``(..., C_in*u)`` ->
        ``(..., C_out*u)``, with as little per-call work as possible: it is what small
        layers spend their time on.  In training (a parameter needs its gradient) the
        weight is one ``index_select`` of ``weight`` (:func:`circulant_expand`) and the bias
        one ``index_select`` of ``bias`` (:func:`_repeat_fields`), three autograd nodes in
        all besides ``F.linear``; otherwise the memo (:func:`_memoised`).  Parametrized or
        pruned parameters, torch.compile and functorch transforms take the general path."""
        params = self._parameters
        if "weight" not in params or "bias" not in params or torch.compiler.is_compiling():
            return F.linear(x, *self._weights())
        w, b = params["weight"], params["bias"]
        if torch.is_grad_enabled() and (w.requires_grad or (b is not None and b.requires_grad)):
            self.__dict__["_cache"] = None  # as _memoised: no stale memo kept while training
            return F.linear(x, circulant_expand(w), None if b is None else _repeat_fields(b, self.u))
        return F.linear(x, *_memoised(self, "dense", (w, b), self._dense_weights))

    def _use_fourier(self, x: torch.Tensor) -> bool:
        """Whether this call runs on the Fourier path (``path`` is not ``"dense"``)."""
        if self.path == "fourier":
            return True
        # "auto": only where measured faster, and never under autocast (the dense GEMM
        # runs in bf16 there) or torch.compile / torch.export (traced graphs keep the
        # plain F.linear form)
        return (self._auto_fourier and not torch.compiler.is_compiling()
                and not torch.is_autocast_enabled(x.device.type))

    def _weights(self, path: str = "dense"):
        """The weights for the forward pass: ``(W, b)`` (dense) or the frequency-domain
        ``(WR, WA, WB, bias offset)`` (fourier, see :func:`_fourier_weights`).  Under
        autograd they are rebuilt every call; in CPU inference they are memoised in a
        plain attribute -- not a buffer, so the state_dict is unchanged -- and reused
        only while every parameter and buffer still equals the snapshot the memo was
        built from (see :func:`_memoised`), however it was mutated."""
        return _memoised(self, path, self._memo_tensors(),
                         self._dense_weights if path == "dense" else self._fourier_weights)

    def _memo_tensors(self) -> list:
        """The tensors the weights are a deterministic function of: the effective parameters
        (``self.weight`` etc. as the forward pass reads them -- through a parametrization
        (``torch.nn.utils.parametrize``) or a pruning hook if there is one) and the buffers."""
        params = self._parameters
        out = [params[n] if n in params else getattr(self, n) for n in self._param_names]
        out += self._buffers.values()
        return out

    def _dense_weights(self):
        return self.dense_weight(), self.dense_bias()

    def _fourier_weights(self):
        return _fourier_weights(self.weight, self.bias)

    def num_free_parameters(self) -> int:
        """Number of trainable scalars (= dim Hom_G(in, out) + dim of the bias space)."""
        return sum(p.numel() for p in self.parameters())

    def num_dense_parameters(self) -> int:
        """Parameters a plain ``nn.Linear`` of the same shape would have."""
        return self.out_features * self.in_features + (self.out_features if self.bias is not None else 0)

    @torch.no_grad()
    def to_linear(self) -> nn.Linear:
        """Export to a plain ``nn.Linear`` with the same dense weight and bias (same dtype
        and device as the module); it computes exactly the same function."""
        W = self.dense_weight()
        lin = nn.Linear(self.in_features, self.out_features, bias=self.bias is not None,
                        device=W.device, dtype=W.dtype)
        lin.weight.copy_(W)
        if self.bias is not None:
            lin.bias.copy_(self.dense_bias())
        return lin

    def extra_repr(self) -> str:
        return f"{self.in_rep} -> {self.out_rep} (C_{self.u}), free parameters={self.num_free_parameters()}"


_PLAIN = (torch.Tensor, nn.Parameter)


def _can_memoise(tensors) -> bool:
    """Whether :func:`_memoised` may reuse a memo: plain CPU tensors, no parameter that
    autograd tracks, and no tracing (torch.compile / export) or functorch transform."""
    if torch.compiler.is_compiling() or torch._C._are_functorch_transforms_active():
        return False
    grad = torch.is_grad_enabled()
    for t in tensors:
        if type(t) not in _PLAIN or t.device.type != "cpu" or (grad and t.requires_grad):
            return False
    return True


def _memoised(owner: nn.Module, tag, tensors, build):
    """``build()``, memoised on ``owner`` while no parameter needs a gradient.

    ``build`` must be a deterministic function of the values of ``tensors`` (parameters
    and constant buffers; None entries are skipped).  One slot per ``tag`` (e.g. the
    dense and the Fourier weights, so alternating paths -- autocast on and off -- do not
    rebuild).  A memo is reused only if every tensor has the same dtype (and, being on the
    CPU, device) and is ``torch.equal`` to a snapshot (a copy) taken when the memo was
    built -- equal values imply equal shapes -- so it is correct however a parameter was
    changed: optimizer steps, ``load_state_dict``, ``p.copy_``, ``p.data.mul_`` (the EMA
    idiom, which bypasses the version counter, so a memo keyed on ``p._version`` would go
    stale), writes through ``numpy()`` aliases, ``.to()``.  Comparing costs one read of
    the parameters, a fraction 1/u of building the expanded weight, and about a
    microsecond per tensor of fixed cost.

    Not memoised (rebuilt every call, so trivially correct): under autograd (the memo
    is dropped to free memory), under torch.compile / export and functorch transforms,
    for tensor subclasses, and off the CPU (there the comparison would synchronise the
    device on every call, which costs more than rebuilding asynchronously).  The memo is
    built outside inference mode, with autocast disabled (full precision: autocast casts
    at the use site), so it can later serve a call that tracks gradients of the input."""
    cache = owner.__dict__.get("_cache")
    if cache is not None:
        hit = cache.get(tag)
        if hit is not None and _memo_valid(hit[0], tensors):
            return hit[1]
    tensors = [t for t in tensors if t is not None]
    if torch.is_grad_enabled():
        for t in tensors:
            if t.requires_grad:
                owner.__dict__["_cache"] = None
                return build()
    if not _can_memoise(tensors):
        with _no_autocast(tensors):
            return build()
    if cache is None:
        cache = owner.__dict__["_cache"] = {}
    with torch.inference_mode(False), torch.no_grad(), _no_autocast(tensors):
        snapshot = tuple(t.detach().clone() for t in tensors)
        value = build()
    cache[tag] = (snapshot, value)
    return value


def _memo_valid(snapshot: tuple, tensors) -> bool:
    """Whether a memo built from ``snapshot`` (copies of the non-None ``tensors`` then)
    may serve a call with ``tensors`` now: the conditions of :func:`_can_memoise`, and each
    tensor of the snapshot's dtype and ``torch.equal`` to it.  Written for the per-call
    cost (it runs on every memoised call): no lists, no device objects."""
    if torch.compiler.is_compiling() or torch._C._are_functorch_transforms_active():
        return False
    grad = torch.is_grad_enabled()
    n = 0
    for t in tensors:
        if t is None:
            continue
        if n == len(snapshot):
            return False
        s = snapshot[n]
        n += 1
        if (type(t) not in _PLAIN or not t.is_cpu or (grad and t.requires_grad) or t.dtype != s.dtype
                or not torch.equal(t, s)):
            return False
    return n == len(snapshot)


def _device_type(params) -> str:
    for p in params:
        if p is not None:
            return p.device.type
    return "cpu"


def _no_autocast(params):
    """Autocast disabled on the parameters' device (a no-op context on devices without
    autocast, e.g. ``meta``)."""
    dev = _device_type(params)
    if _autocast_available(dev):
        return torch.autocast(dev, enabled=False)
    return contextlib.nullcontext()


def _autocast_available(dev: str) -> bool:
    check = getattr(torch.amp, "is_autocast_available", None)
    return dev in ("cpu", "cuda") if check is None else bool(check(dev))


def RegularLinear(in_fields: int | Rep, out_fields: int | Rep, u: int | None = None, bias: bool = True,
                  path: str = "auto") -> EquivariantLinear:
    """Shorthand for ``EquivariantLinear(Rep(f"{in_fields}xreg", u), Rep(f"{out_fields}xreg", u))``:
    the block-circulant regular -> regular layer, input ``(..., in_fields*u)`` (fields laid
    out ``(..., in_fields, u)``), output ``(..., out_fields*u)``, with
    ``f(rho_reg(g) x) = rho_reg(g) f(x)``; ``path`` as in :class:`EquivariantLinear`
    (``"dense"``, ``"fourier"`` or ``"auto"``).

    ``in_fields``, ``out_fields``: all-regular :class:`Rep` of one C_u (canonical:
    ``RegularLinear(in_rep, out_rep)``, ``u`` omitted or equal to their order; any other rep
    raises ``ValueError`` -- :class:`EquivariantLinear` takes those), or integers >= 1 with
    ``u`` the group order (legacy).  Either way the layer's reps are ``Rep.regular(u, n)``
    and the parameters are the same."""
    if isinstance(in_fields, Rep) or isinstance(out_fields, Rep):
        reps = [r for r in (in_fields, out_fields) if isinstance(r, Rep)]
        if len(reps) != 2:
            raise ValueError(f"RegularLinear: pass both in_rep and out_rep as cyclic.Rep (or both as integers with "
                             f"u), got {type(in_fields).__name__} and {type(out_fields).__name__}")
        if in_fields.u != out_fields.u:
            raise ValueError(f"RegularLinear: in_rep is a representation of C_{in_fields.u}, out_rep of "
                             f"C_{out_fields.u}")
        if u is not None and (isinstance(u, bool) or not isinstance(u, int) or u != in_fields.u):
            raise ValueError(f"RegularLinear: built from reps of C_{in_fields.u}, which fix u; got u={u!r} as well")
        u = in_fields.u
        in_fields = regular_fields(in_fields, "RegularLinear", "in_rep")
        out_fields = regular_fields(out_fields, "RegularLinear", "out_rep")
    elif u is None:
        raise ValueError("RegularLinear(in_fields, out_fields, u) needs the group order u (or build from "
                         "representations: RegularLinear(Rep.regular(u, C_in), Rep.regular(u, C_out)))")
    in_fields, out_fields = check_int(in_fields, "in_fields"), check_int(out_fields, "out_fields")
    return EquivariantLinear(Rep.regular(u, in_fields), Rep.regular(u, out_fields), bias=bias, path=path)
