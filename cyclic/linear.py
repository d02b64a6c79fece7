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

>>> import torch
>>> from cyclic import Rep
>>> lin = EquivariantLinear(Rep("2xreg", 8), Rep("3xreg", 8))
>>> lin.num_free_parameters()        # 3*2*8 weights + 3 biases
51
>>> x = Rep("2xreg", 8).randn(5)
>>> y1 = lin(Rep("2xreg", 8).act(3, x)); y2 = Rep("3xreg", 8).act(3, lin(x))
>>> bool(torch.allclose(y1, y2, atol=1e-6))
True
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .reps import Irrep, Rep, _canonical_rows

__all__ = ["EquivariantLinear", "RegularLinear", "hom_basis"]


@lru_cache(maxsize=None)
def _hom_basis_np(kin: Irrep, kout: Irrep, u: int) -> np.ndarray:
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
    B = np.round(B, 12) + 0.0  # drop SVD round-off (keeps e.g. cos 45 deg to 1e-12)
    out = B.reshape(k, do, di)
    out.setflags(write=False)
    return out


def hom_basis(in_block: Irrep, out_block: Irrep, u: int, dtype=torch.float64) -> torch.Tensor:
    """Basis of Hom_G(block_in, block_out), shape ``(n_basis, d_out, d_in)``.

    For regular -> regular it is the u cyclic shift matrices (circulants); otherwise
    the range of the Reynolds projector (see the module docstring).

    >>> from cyclic.reps import Irrep
    >>> hom_basis(Irrep("irrep", 0), Irrep("reg"), 4)[0, :, 0]   # broadcast
    tensor([1., 1., 1., 1.], dtype=torch.float64)
    >>> hom_basis(Irrep("irrep", 1), Irrep("irrep", 2), 8).shape[0]   # Schur: no map
    0
    """
    return torch.tensor(_hom_basis_np(in_block, out_block, u), dtype=dtype)


class EquivariantLinear(nn.Module):
    """Equivariant linear layer ``y = W x + b`` from ``in_rep`` to ``out_rep``.

    Input ``(..., in_rep.dim)``, output ``(..., out_rep.dim)``; regular fields are
    laid out ``(..., channels, u)`` flattened (group index fastest).

    Parameters (one ``state_dict`` in train and eval mode; the bases are
    non-persistent buffers recomputed from the reps):

    * pure regular -> regular: ``weight`` of shape ``(C_out, C_in, u)``, the
      block-circulant first columns, and ``bias`` of shape ``(C_out,)``;
    * otherwise ``weight_{j}_{i}`` of shape ``(m_out_j, m_in_i, n_basis_ji)`` for each
      pair (output term j, input term i) with a non-zero Hom space, and ``bias`` of
      shape ``(k,)`` with k the dimension of rho_out's fixed subspace.

    The dense weight is assembled on every call (a gather for the circulant case),
    so it always reflects the parameters; :meth:`to_linear` exports a plain
    ``nn.Linear`` computing exactly the same function.

    Args:
        in_rep, out_rep: representations of the same C_u.
        bias: add an equivariant bias (ignored when rho_out has no fixed vectors).
    """

    def __init__(self, in_rep: Rep, out_rep: Rep, bias: bool = True):
        super().__init__()
        if not isinstance(in_rep, Rep) or not isinstance(out_rep, Rep):
            raise ValueError(f"in_rep and out_rep must be cyclic.Rep, got {type(in_rep).__name__} and {type(out_rep).__name__}")
        if in_rep.u != out_rep.u:
            raise ValueError(
                f"mismatched group orders: in_rep is a representation of C_{in_rep.u}, out_rep of C_{out_rep.u}"
            )
        self.in_rep, self.out_rep, self.u = in_rep, out_rep, in_rep.u
        self.in_features, self.out_features = in_rep.dim, out_rep.dim
        fan_in = max(in_rep.dim, 1)
        self.circulant = in_rep.is_regular and out_rep.is_regular
        if self.circulant:
            ci, co, u = in_rep.num_regular_fields, out_rep.num_regular_fields, self.u
            bound = 1.0 / math.sqrt(fan_in)
            self.weight = nn.Parameter(torch.empty(co, ci, u).uniform_(-bound, bound))
            # dense[(o, j), (i, k)] = weight[o, i, (j - k) mod u]  ->  one flat gather.
            o = torch.arange(co).view(co, 1, 1, 1)
            j = torch.arange(u).view(1, u, 1, 1)
            i = torch.arange(ci).view(1, 1, ci, 1)
            k = torch.arange(u).view(1, 1, 1, u)
            flat = (o * ci + i) * u + (j - k) % u
            self.register_buffer("_index", flat.reshape(co * u, ci * u), persistent=False)
            self._pairs = {}
        else:
            self._pairs = {}  # "j_i" -> (d_out, d_in) of the block pair with a non-zero Hom space
            for jj, ((mo, bo), so) in enumerate(zip(out_rep.terms, out_rep.slices())):
                for ii, ((mi, bi), si) in enumerate(zip(in_rep.terms, in_rep.slices())):
                    basis = hom_basis(bi, bo, self.u, torch.float32)
                    nb = basis.shape[0]
                    if nb == 0:
                        continue
                    do, di = basis.shape[1], basis.shape[2]
                    # Variance so that E||block||_F^2 matches a dense Kaiming-uniform init.
                    norm2 = float((basis.double() ** 2).sum())
                    bound = math.sqrt(3.0 * do * di / (fan_in * norm2))
                    name = f"weight_{jj}_{ii}"
                    self.register_parameter(name, nn.Parameter(torch.empty(mo, mi, nb).uniform_(-bound, bound)))
                    self.register_buffer(f"_basis_{jj}_{ii}", basis, persistent=False)
                    self._pairs[f"{jj}_{ii}"] = (do, di)
        inv = out_rep.invariant_basis()  # (k, dim_out), orthonormal rows
        if inv.shape[0] > 0:  # rescale so each bias parameter is the value it adds (max entry 1)
            inv = inv / inv.abs().amax(dim=1, keepdim=True)
        inv = inv.float()
        if bias and inv.shape[0] > 0:
            self.bias = nn.Parameter(torch.zeros(inv.shape[0]))
            self.register_buffer("_bias_basis", inv, persistent=False)
        else:
            self.register_parameter("bias", None)
            self._bias_basis = None
        if self.circulant and self.bias is not None:
            # for pure regular outputs the fixed subspace is one constant per field,
            # in field order; use a repeat instead of a matmul (same function).
            self._bias_repeat = True
        else:
            self._bias_repeat = False

    def dense_weight(self) -> torch.Tensor:
        """The full ``(out_dim, in_dim)`` matrix W (differentiable in the parameters)."""
        if self.circulant:
            return torch.take(self.weight, self._index)
        rows = []
        for jj, ((mo, bo), so) in enumerate(zip(self.out_rep.terms, self.out_rep.slices())):
            row = []
            for ii, ((mi, bi), si) in enumerate(zip(self.in_rep.terms, self.in_rep.slices())):
                key = f"{jj}_{ii}"
                if key in self._pairs:
                    p = getattr(self, f"weight_{key}")
                    B = getattr(self, f"_basis_{key}").to(p.dtype)
                    do, di = self._pairs[key]
                    row.append(torch.einsum("oib,bxy->oxiy", p, B).reshape(mo * do, mi * di))
                else:
                    row.append(self._new_zeros(so.stop - so.start, si.stop - si.start))
            rows.append(torch.cat(row, dim=1) if row else self._new_zeros(so.stop - so.start, 0))
        if not rows:
            return self._new_zeros(0, self.in_features)
        return torch.cat(rows, dim=0)

    def _new_zeros(self, rows: int, cols: int) -> torch.Tensor:
        ref = next(self.parameters(), None)
        dtype = ref.dtype if ref is not None else torch.float32
        device = ref.device if ref is not None else None
        return torch.zeros(rows, cols, dtype=dtype, device=device)

    def dense_bias(self) -> torch.Tensor | None:
        """The full ``(out_dim,)`` bias vector (in the fixed subspace of rho_out), or None."""
        if self.bias is None:
            return None
        if self._bias_repeat:
            return self.bias.repeat_interleave(self.u)
        return self.bias @ self._bias_basis.to(self.bias.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``(..., in_rep.dim)`` -> ``(..., out_rep.dim)``."""
        if x.shape[-1] != self.in_features:
            raise ValueError(
                f"EquivariantLinear expected input with last axis {self.in_features} ({self.in_rep} of C_{self.u}), "
                f"got shape {tuple(x.shape)}"
            )
        return F.linear(x, *self._weights())

    def _weights(self):
        """(W, b) for the forward pass.  Under autograd they are rebuilt every call; in
        inference (no grad) they are memoised in a plain attribute -- not a buffer, so
        the state_dict is unchanged -- keyed on the parameters' in-place version
        counters, so an optimizer step or ``load_state_dict`` invalidates it."""
        params = list(self.parameters())
        if torch.is_grad_enabled() and any(p.requires_grad for p in params) or torch.compiler.is_compiling():
            self._cache = None
            return self.dense_weight(), self.dense_bias()
        key = tuple((p.data_ptr(), p._version, p.dtype, p.device) for p in params)
        cache = getattr(self, "_cache", None)
        if cache is None or cache[0] != key:
            with torch.no_grad():
                cache = (key, self.dense_weight(), self.dense_bias())
            self._cache = cache
        return cache[1], cache[2]

    def num_free_parameters(self) -> int:
        """Number of trainable scalars (= dim Hom_G(in, out) + dim of the bias space)."""
        return sum(p.numel() for p in self.parameters())

    def num_dense_parameters(self) -> int:
        """Parameters a plain ``nn.Linear`` of the same shape would have."""
        return self.out_features * self.in_features + (self.out_features if self.bias is not None else 0)

    @torch.no_grad()
    def to_linear(self) -> nn.Linear:
        """Export to a plain ``nn.Linear`` with the same dense weight and bias."""
        W = self.dense_weight()
        lin = nn.Linear(self.in_features, self.out_features, bias=self.bias is not None,
                        device=W.device, dtype=W.dtype)
        lin.weight.copy_(W)
        if self.bias is not None:
            lin.bias.copy_(self.dense_bias())
        return lin

    def extra_repr(self) -> str:
        return f"{self.in_rep} -> {self.out_rep} (C_{self.u}), free parameters={self.num_free_parameters()}"


def RegularLinear(in_fields: int, out_fields: int, u: int, bias: bool = True) -> EquivariantLinear:
    """Shorthand for ``EquivariantLinear(Rep(f"{in_fields}xreg", u), Rep(f"{out_fields}xreg", u))``:
    the block-circulant regular -> regular layer, input ``(..., in_fields*u)``."""
    return EquivariantLinear(Rep.regular(u, in_fields), Rep.regular(u, out_fields), bias=bias)
