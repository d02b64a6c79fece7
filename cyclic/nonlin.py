r"""Exact nonlinearities for fields that are not (only) regular.

An entrywise function commutes with permutation matrices, so it is equivariant on
regular fields (:class:`cyclic.PointwiseNonlinearity`), but not on a 2-D irrep (a
rotation mixes the two coordinates) nor on the sign irrep (rho(g) = -1 for odd g:
``relu(-x) != -relu(x)``).  Three standard remedies, each exactly equivariant:

* :class:`NormNonlinearity` -- act on the invariant norm of each field, keep its direction.
* :class:`GatedNonlinearity` -- multiply each field by an invariant gate sigmoid(s).
* :class:`FourierNonlinearity` -- read band-limited irrep coefficients as a function on
  the circle, sample it on N points, apply fn pointwise there, project back.

Every module: input and output ``(..., rep.dim)``, features last, any leading dims
(none included); contract ``f(rho_in(g) x) = rho_out(g) f(x)`` for every g in C_u;
``in_rep`` / ``out_rep`` attributes; ``check_equivariance()`` runs
:func:`cyclic.check_equivariance` over all of C_u.

>>> import torch
>>> from cyclic import Rep
>>> nl = NormNonlinearity(Rep("2x0 + 1x1 + 1x4 + 1xreg", 8))
>>> bool(nl.check_equivariance())
True
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ._fields import FieldLayout, RepModule, assemble, check_fn, const
from .group import check_int
from .reps import Rep

__all__ = ["NormNonlinearity", "GatedNonlinearity", "FourierNonlinearity", "fourier_sampling_matrix"]


def _safe_norm(x: torch.Tensor, eps: float) -> torch.Tensor:
    # sqrt(max(|x|^2, eps^2)) over the last axis: the exact norm for |x| >= eps, finite
    # (value and gradient) at 0
    return (x * x).sum(-1, keepdim=True).clamp_min(eps * eps).sqrt()


class NormNonlinearity(RepModule):
    r"""Norm nonlinearity on any representation: ``(..., rep.dim)`` -> ``(..., rep.dim)``.

    For each field x_f treated *by its norm* (sign fields, 2-D fields -- irreps rho_w with
    0 < w < u/2 and rotation blocks ``R_w`` -- and, with ``regular="norm"``, regular
    fields; with ``trivial="norm"`` also trivial scalars):

        x_f  ->  x_f * fn(|x_f| + b_f) / |x_f|          (|x_f| clamped below at ``eps``),

    so the direction x_f/|x_f| is kept and only the length changes.  rho(g) is orthogonal
    on every block, so |rho(g) x_f| = |x_f| and the output is rho(g) times the output at x:
    ``f(rho(g) x) = rho(g) f(x)``.  On a 1-D sign field this is sign(x) fn(|x| + b), an odd
    function, as the sign irrep requires.  At x_f = 0 the output is 0 (the clamp keeps the
    value and the gradient finite).

    Fields treated *pointwise*: ``fn(x + b)`` entrywise, with b per trivial coordinate, or
    one b per regular field broadcast over its u entries (a per-entry bias would not be
    invariant) -- trivial fields by default (``trivial="pointwise"``: any function of an
    invariant is invariant) and regular fields by default (``regular="pointwise"``:
    entrywise functions commute with permutations).

    Args:
        rep: the representation (input and output).
        fn: a scalar function, applied entrywise (default ``F.relu``; note relu(|x| + b)
            with b = 0 is the identity on norms: the learnable bias, initialised to 0, makes
            it nonlinear).
        bias: learn the biases b: ``norm_bias``, one per norm field, in category order
            (sign fields, 2-D fields, then trivial and regular ones if treated by norm; rep
            order within a category), and ``pointwise_bias``, one per pointwise trivial
            coordinate then one per pointwise regular field.
        trivial, regular: ``"pointwise"`` or ``"norm"``.
        eps: lower clamp of the norm, > 0.
    """

    def __init__(self, rep: Rep, fn=F.relu, bias: bool = True, trivial: str = "pointwise",
                 regular: str = "pointwise", eps: float = 1e-12):
        super().__init__()
        self._set_reps(rep, rep)
        for name, v in (("trivial", trivial), ("regular", regular)):
            if v not in ("pointwise", "norm"):
                raise ValueError(f"NormNonlinearity: {name} must be 'pointwise' or 'norm', got {v!r}")
        if not (isinstance(eps, (int, float)) and eps > 0):
            raise ValueError(f"NormNonlinearity: eps must be a number > 0, got {eps!r}")
        self.fn, self.eps = check_fn(fn, "NormNonlinearity"), float(eps)
        self.trivial, self.regular = trivial, regular
        self.layout = lay = FieldLayout(rep)
        self.norm_cats = ["sign", "plane"] + (["trivial"] if trivial == "norm" else []) + (
            ["regular"] if regular == "norm" else [])
        self.point_cats = [c for c in ("trivial", "regular") if c not in self.norm_cats]
        n_norm = sum(lay.count(c) for c in self.norm_cats)
        n_point = sum(lay.count(c) for c in self.point_cats)
        if bias:
            self.norm_bias = nn.Parameter(torch.zeros(n_norm))
            self.pointwise_bias = nn.Parameter(torch.zeros(n_point))
        else:
            self.register_parameter("norm_bias", None)
            self.register_parameter("pointwise_bias", None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., rep.dim)`` -> ``(..., rep.dim)``."""
        self._check_input(x)
        lay, parts = self.layout, []
        nb, pb = self.norm_bias, self.pointwise_bias
        i = 0
        for c in self.norm_cats:
            n = lay.count(c)
            if n == 0:
                continue
            xf = lay.gather(x, c)  # (..., n, d)
            r = _safe_norm(xf, self.eps)  # (..., n, 1)
            a = r if nb is None else r + nb[i:i + n, None].to(x.dtype)
            parts.append((lay.index[c], (xf * (self.fn(a) / r)).flatten(-2)))
            i += n
        i = 0
        for c in self.point_cats:
            n = lay.count(c)
            if n == 0:
                continue
            xf = lay.gather(x, c)
            a = xf if pb is None else xf + pb[i:i + n, None].to(x.dtype)
            parts.append((lay.index[c], self.fn(a).flatten(-2)))
            i += n
        return lay.assemble(parts, x)


class GatedNonlinearity(RepModule):
    r"""Gated nonlinearity: ``in_rep = rep + n x 0`` -> ``out_rep = rep``, i.e.
    ``(..., rep.dim + n)`` -> ``(..., rep.dim)``, features last, any leading dims.

    The input is the fields to be gated (``rep``, first) followed by ``n`` trivial gate
    scalars s_1..s_n (the *last* n coordinates), one per gated field, in field order.
    Output: gated field f_i -> f_i * gate_fn(s_i); non-gated fields (trivial fields of
    ``rep`` when ``gates="nontrivial"``) -> ``scalar_fn`` entrywise.  The gates are
    invariant, so gate_fn(s_i) is an invariant scalar and scaling commutes with rho(g):
    ``f(rho_in(g) x) = rho(g) f(x)`` (the gates drop out of the output).

    Args:
        rep: representation of the fields to gate (the output representation).
        gates: ``"nontrivial"`` (default: every sign, 2-D and regular field of ``rep`` gets
            one gate; trivial fields go through ``scalar_fn``) or ``"all"`` (every field,
            trivial scalars included, gets a gate).
        gate_fn: default ``torch.sigmoid``.  scalar_fn: default ``F.relu``.

    ``num_gates`` is n; ``in_rep`` is ``rep`` with ``"n x 0"`` appended.
    """

    def __init__(self, rep: Rep, gates: str = "nontrivial", gate_fn=torch.sigmoid, scalar_fn=F.relu):
        super().__init__()
        if not isinstance(rep, Rep):
            raise ValueError(f"GatedNonlinearity: rep must be a cyclic.Rep, got {type(rep).__name__}")
        if gates not in ("nontrivial", "all"):
            raise ValueError(f"GatedNonlinearity: gates must be 'nontrivial' or 'all', got {gates!r}")
        self.gate_fn, self.scalar_fn = check_fn(gate_fn, "GatedNonlinearity"), check_fn(scalar_fn, "GatedNonlinearity")
        lay = FieldLayout(rep)
        gated = [f for f in lay.fields if gates == "all" or f[0] != "trivial"]
        free = [f for f in lay.fields if not (gates == "all" or f[0] != "trivial")]
        self.num_gates = len(gated)
        in_rep = rep + Rep.trivial(rep.u, self.num_gates) if self.num_gates else rep
        self._set_reps(in_rep, rep)
        self.gates = gates
        # gated coordinates, and for each of them the index of its gate (in the gate block)
        g_idx = [f[1] + a for f in gated for a in range(f[2])]
        g_of = [j for j, f in enumerate(gated) for _ in range(f[2])]
        self._gated = torch.tensor(g_idx, dtype=torch.long)
        self._gate_of = torch.tensor(g_of, dtype=torch.long) + rep.dim
        self._free = torch.tensor([f[1] for f in free], dtype=torch.long)
        # every coordinate of rep gated, in order (gates="all", or no trivial fields): the output is
        # x[..., :D] times the gates spread over their fields' coordinates, no gather of x or assembly
        self._all_gated = not free and g_idx == list(range(rep.dim))
        self._spread = torch.tensor(g_of, dtype=torch.long)  # coordinate -> its gate (0..n-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., rep.dim + n)`` (fields, then the n gates) -> ``(..., rep.dim)``."""
        self._check_input(x)
        dev = x.device
        D = self.out_rep.dim
        if self._all_gated and D:  # one gate_fn per gate, not per coordinate
            return x[..., :D] * self.gate_fn(x[..., D:])[..., self._spread.to(dev)]
        parts = []
        if self._gated.numel():
            parts.append((self._gated, x[..., self._gated.to(dev)] * self.gate_fn(x[..., self._gate_of.to(dev)])))
        if self._free.numel():
            parts.append((self._free, self.scalar_fn(x[..., self._free.to(dev)])))
        return assemble(parts, self.out_rep.dim, x)


def fourier_sampling_matrix(rep: Rep, N: int) -> np.ndarray:
    r"""The ``(N, K)`` float64 sampling matrix A of one band-limited channel whose
    coefficients are the irreps of ``rep`` (distinct frequencies, multiplicity 1; K = rep.dim).

    Sample n is at angle phi_n = 2 pi n / N; the columns are 1/sqrt(N) (w = 0),
    sqrt(2/N) (cos w phi_n, sin w phi_n) (2-D irrep w) and the cosine alone for the sign irrep
    w = u/2 (sqrt(2/N) cos, or 1/sqrt(N) cos when 2w = N).  For N == u and all frequencies
    0..u//2 this is exactly Q^T, Q = :func:`cyclic.regular_to_irreps_basis` (u): the samples
    are then the regular field whose irrep coefficients are the input.
    """
    cols = []
    phi = 2.0 * np.pi * np.arange(N) / N
    for _, b in rep.terms:
        w = b.w
        if w == 0:
            cols.append(np.full(N, 1.0 / np.sqrt(N)))
        else:
            s = 1.0 / np.sqrt(N) if 2 * w == N else np.sqrt(2.0 / N)
            cols.append(s * np.cos(w * phi))
            if 2 * w != rep.u:
                cols.append(s * np.sin(w * phi))
    return np.stack(cols, -1)


class FourierNonlinearity(RepModule):
    r"""Pointwise nonlinearity in the Fourier (sampled) domain: ``(..., rep.dim)`` -> same.

    ``rep`` must be ``C`` channels of one band: ``"Cxw_1 + Cxw_2 + ..."``, irreps with
    distinct frequencies w_j (0 <= w_j <= u//2) all of multiplicity C; channel c is copy c
    of every term.  Channel c's coefficients define the band-limited function

        f_c(phi) = sum_j <coefficients of w_j, basis of w_j at phi>    (columns of A below)

    on the circle; with A the ``(N, K)`` matrix of :func:`fourier_sampling_matrix`
    (samples at phi_n = 2 pi n / N), the module computes

        y_c = A^+ fn(A x_c),      A^+ = (A^T A)^-1 A^T  (least squares; = A^T for N a multiple of u).

    Why exact for N a multiple of u (N = m u): g in C_u rotates by 2 pi g / u = m g sample
    steps, and each block of A satisfies A rho(g) = P_(mg) A with P_k the cyclic shift of the
    N samples by k (rotating the coefficients of frequency w by w theta_g is the same as
    shifting the function f(phi) -> f(phi - theta_g)).  fn commutes with P (a permutation),
    and A^T P_k = rho(g) A^T, A^T A commutes with rho(g); so
    y(rho(g) x) = A^+ fn(P A x) = A^+ P fn(A x) = rho(g) y(x).  For N == u this is the
    regular representation exactly (A = Q^T, P = rho_reg).  For N not a multiple of u the
    grid is not mapped onto itself by C_u and the module is only approximately equivariant.

    As N -> infinity the sums become integrals and y tends to the continuous-SO(2) ideal
    (project fn(f) on the band); ``tests/test_cyclic_blocks.py`` prints the error vs N.
    (The sign irrep is 1-D for C_u, so it carries only the cos(u/2 phi) component.)

    Args:
        rep: as above.  N: number of samples, at least rep.dim / C (A must have full
            column rank).  fn: entrywise function (default ``F.relu``).
    """

    def __init__(self, rep: Rep, N: int | None = None, fn=F.relu):
        super().__init__()
        self._set_reps(rep, rep)
        self.fn = check_fn(fn, "FourierNonlinearity")
        terms = rep.terms
        if not terms or any(b.kind != "irrep" for _, b in terms):
            raise ValueError(f"FourierNonlinearity needs a rep made of irreps 'Cx0 + Cx1 + ...', got {rep}")
        mults = {m for m, _ in terms}
        freqs = [b.w for _, b in terms]
        if len(mults) != 1 or len(set(freqs)) != len(freqs):
            raise ValueError(f"FourierNonlinearity needs distinct frequencies of one multiplicity C (e.g. "
                             f"'2x0 + 2x1 + 2x2'), got {rep}")
        self.channels = mults.pop()
        band = Rep(" + ".join(f"1x{w}" for w in freqs), rep.u)
        self.band_dim = band.dim
        self.N = check_int(rep.u if N is None else N, "N")
        A = fourier_sampling_matrix(band, self.N)
        if np.linalg.matrix_rank(A) < A.shape[1]:
            raise ValueError(f"FourierNonlinearity: N={self.N} samples cannot resolve the band {band} "
                             f"(need a full-rank sampling matrix; take N >= {2 * max(freqs) + 1})")
        self._A, self._Ap = A, np.linalg.pinv(A)
        # channel c, band coordinate k  <->  rep coordinate perm[c, k]
        perm = np.zeros((self.channels, self.band_dim), dtype=np.int64)
        k = 0
        for (m, b), sl in zip(terms, rep.slices()):
            d = b.dim(rep.u)
            for c in range(m):
                perm[c, k:k + d] = np.arange(sl.start + c * d, sl.start + (c + 1) * d)
            k += d
        self._perm = torch.as_tensor(perm.reshape(-1))
        inv = torch.empty_like(self._perm)
        inv[self._perm] = torch.arange(self._perm.numel())
        self._inv = inv

    @property
    def exact(self) -> bool:
        """Whether the module is exactly C_u-equivariant (N a multiple of u)."""
        return self.N % self.u == 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., rep.dim)`` -> ``(..., rep.dim)``: ``A^+ fn(A x_c)`` per channel c."""
        self._check_input(x)
        A, Ap = const(self, "A", self._A, x), const(self, "Ap", self._Ap, x)
        xc = x[..., self._perm.to(x.device)].unflatten(-1, (self.channels, self.band_dim))  # (..., C, K)
        y = self.fn(xc @ A.T) @ Ap.T  # samples (..., C, N) -> coefficients (..., C, K)
        return y.flatten(-2)[..., self._inv.to(x.device)]

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, channels={self.channels}, N={self.N}"
