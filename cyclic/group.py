"""The cyclic group C_u of planar rotations (paper Sec. 3.1, "Symmetry Group").

C_u = {1, r, r^2, ..., r^(u-1)} with r the rotation by 360/u degrees.  We write an
element r^k simply as the integer k in {0, ..., u-1}; composition is addition mod u,
the inverse of k is -k mod u, and k acts on the plane as the counter-clockwise
rotation by the angle 2*pi*k/u.

>>> G = CyclicGroup(8)
>>> G.compose(5, 6), G.inverse(3), round(G.angle(2), 6)
(3, 5, 1.570796)
>>> list(CyclicGroup(3).elements())
[0, 1, 2]
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["CyclicGroup", "check_order", "check_element"]


def check_int(value, name: str, minimum: int = 1) -> int:
    """Validate an integer argument (a number of fields, heads, a width): an integer
    ``>= minimum`` (integral floats such as ``4.0`` are accepted, ``bool`` is not).
    Returns it as ``int``; raises ``ValueError`` naming the argument otherwise.

    >>> check_int(3, "fields")
    3
    >>> check_int(0, "heads")
    Traceback (most recent call last):
    ...
    ValueError: heads must be an integer >= 1, got 0
    """
    ok = not isinstance(value, bool)
    if ok:
        try:
            ok = int(value) == value and int(value) >= minimum
        except (TypeError, ValueError, OverflowError):
            ok = False
    if not ok:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_order(u) -> int:
    """Validate a group order: an integer u >= 1.  Returns it as ``int``.

    Raises ``ValueError`` naming what was expected and what was given.

    >>> check_order(4)
    4
    >>> check_order(0)
    Traceback (most recent call last):
    ...
    ValueError: group order u must be an integer >= 1, got 0
    """
    if isinstance(u, bool) or not isinstance(u, int) or u < 1:
        try:
            ok = int(u) == u and int(u) >= 1 and not isinstance(u, bool)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"group order u must be an integer >= 1, got {u!r}")
        u = int(u)
    return u


def check_element(g, u: int) -> int:
    """Validate a group element of C_u given as an integer; returns ``g mod u``.

    Any integer is accepted and reduced mod u (so -1 is the inverse of the
    generator); non-integers raise ``ValueError``.
    """
    if isinstance(g, bool) or not isinstance(g, int):
        try:
            if int(g) != g:
                raise ValueError
            g = int(g)
        except (TypeError, ValueError):
            raise ValueError(f"group element must be an integer (k means rotation by 2*pi*k/{u}), got {g!r}") from None
    return g % u


@dataclass(frozen=True)
class CyclicGroup:
    """The cyclic group C_u, elements are integers mod u.

    Attributes:
        order: u, the number of rotations (u >= 1).
    """

    order: int

    def __post_init__(self):
        object.__setattr__(self, "order", check_order(self.order))

    def __len__(self) -> int:
        return self.order

    def elements(self) -> range:
        """All elements 0, ..., u-1 (k is the rotation by 2*pi*k/u)."""
        return range(self.order)

    def compose(self, g: int, h: int) -> int:
        """The product g*h, i.e. rotate by h then by g: (g + h) mod u."""
        return (check_element(g, self.order) + check_element(h, self.order)) % self.order

    def inverse(self, g: int) -> int:
        """The inverse g^-1 = -g mod u."""
        return (-check_element(g, self.order)) % self.order

    def angle(self, g: int) -> float:
        """Rotation angle of g in radians, 2*pi*g/u, counter-clockwise."""
        return 2.0 * math.pi * check_element(g, self.order) / self.order

    def degrees(self, g: int) -> float:
        """Rotation angle of g in degrees, 360*g/u."""
        return 360.0 * check_element(g, self.order) / self.order

    def is_subgroup_element(self, g: int, v: int) -> bool:
        """Whether g lies in the subgroup C_v of C_u (requires v | u).

        >>> [g for g in CyclicGroup(8).elements() if CyclicGroup(8).is_subgroup_element(g, 4)]
        [0, 2, 4, 6]
        """
        v = check_order(v)
        if self.order % v:
            raise ValueError(f"C_{v} is a subgroup of C_{self.order} only if {v} divides {self.order}")
        return check_element(g, self.order) % (self.order // v) == 0

    def __repr__(self) -> str:
        return f"CyclicGroup({self.order})"
