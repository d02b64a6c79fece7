"""A generic equivariance checker (escnn-style ``check_equivariance``).

For a function f and group actions on its input and output it measures, for every
group element g, the residual  || f(rho_in(g) x) - rho_out(g) f(x) ||  -- the quantity
the paper's Eq. (epsilon-eq) averages.  Exact modules give float round-off;
approximate ones (e.g. C_8 frame averaging on a square patch grid) give their error.

>>> import torch
>>> from cyclic import Rep, RegularLinear
>>> res = check_equivariance(RegularLinear(2, 3, 5), Rep("2xreg", 5), Rep("3xreg", 5))
>>> res.max_rel < 1e-5
True
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Union

import torch

from .group import check_element, check_int, check_order
from .reps import Rep

__all__ = ["EquivarianceResult", "check_equivariance"]

Action = Union[Rep, Callable[[int, torch.Tensor], torch.Tensor]]


@dataclass
class EquivarianceResult:
    """Outcome of :func:`check_equivariance`.

    Attributes:
        max_abs: max over g and entries of |f(g.x) - g.f(x)|.
        max_rel: ``max_abs`` divided by max |f(x)| (scale-free).
        per_element: per group element g, the max absolute error.
        mean_norm: per g, the mean over the batch of the L2 norm of the residual
            (flattened per sample) -- the per-angle epsilon_eq of the paper.
    """

    max_abs: float
    max_rel: float
    per_element: list = field(default_factory=list)
    mean_norm: list = field(default_factory=list)

    def __bool__(self) -> bool:  # truthy when the check passed at the default tolerance
        return self.max_rel < 1e-5


def _as_action(a: Action, u: int, name: str):
    if isinstance(a, Rep):
        if a.u != u:
            raise ValueError(f"{name} is a representation of C_{a.u}, but the check is over C_{u}")
        return a.act
    if callable(a):
        return a
    raise ValueError(f"{name} must be a cyclic.Rep or a callable (g, x) -> g.x, got {type(a).__name__}")


@torch.no_grad()
def check_equivariance(
    fn: Callable[[torch.Tensor], torch.Tensor],
    in_rep: Action,
    out_rep: Action,
    x: torch.Tensor | None = None,
    u: int | None = None,
    batch: int = 4,
    elements=None,
    generator: torch.Generator | None = None,
    dtype=torch.float32,
) -> EquivarianceResult:
    """Test ``fn(rho_in(g) x) == rho_out(g) fn(x)`` for every g (or ``elements``).

    Args:
        fn: a module or function of one tensor.  Put it in the mode you want checked
            (``.train()`` / ``.eval()``); stochastic modules must be seeded by the caller.
        in_rep, out_rep: each a :class:`Rep` (acting on the last axis) or a callable
            ``(g, x) -> x'`` for custom actions (token permutations, images, ...).
        x: test input, non-empty; default ``in_rep.randn(batch)`` (features last,
            regular fields laid out ``(..., channels, u)``).
        u: group order (default: taken from ``in_rep``/``out_rep`` if one is a Rep).
        elements: which g to test (default all of C_u).
    Returns:
        :class:`EquivarianceResult` with the max absolute/relative error and per-g errors.
    """
    if u is None:
        reps = [r for r in (in_rep, out_rep) if isinstance(r, Rep)]
        if not reps:
            raise ValueError("pass u= when neither in_rep nor out_rep is a cyclic.Rep")
        u = reps[0].u
    u = check_order(u)
    act_in, act_out = _as_action(in_rep, u, "in_rep"), _as_action(out_rep, u, "out_rep")
    if x is None:
        if not isinstance(in_rep, Rep):
            raise ValueError("pass x= when in_rep is a callable")
        x = in_rep.randn(check_int(batch, "batch"), generator=generator, dtype=dtype)
    if isinstance(x, torch.Tensor) and x.numel() == 0:
        raise ValueError(f"the test input x is empty (shape {tuple(x.shape)}): the check would pass vacuously")
    gs = list(range(u)) if elements is None else [check_element(g, u) for g in elements]
    if not gs:
        raise ValueError("elements is empty: the check would pass vacuously")
    y = fn(x)
    scale = float(y.abs().max()) if y.numel() else 0.0
    per, norms = [], []
    for g in gs:
        r = fn(act_in(g, x)) - act_out(g, y)
        per.append(float(r.abs().max()) if r.numel() else 0.0)
        norms.append(float(r.reshape(r.shape[0], -1).norm(dim=1).mean()) if r.ndim and r.numel() else 0.0)
    max_abs = max(per) if per else 0.0
    return EquivarianceResult(max_abs, max_abs / max(scale, 1e-30), per, norms)
