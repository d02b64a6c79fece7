"""cyclic: a from-scratch toolkit for C_u-equivariant deep learning in pure PyTorch.

Group, representations (direct sums of blocks: trivial, irreps, 2-D rotations and the
regular rep, which is a ``Block`` but not an irrep; ``Irrep`` is the historic alias), weight-tied
equivariant linear maps, transformer blocks in regular feature space, patch-grid
token permutations with their representation defect, image rotation, and an
equivariance checker.  Conventions: features last; a regular field block is laid
out ``(..., channels, u)`` flattened (group index fastest); g = k is the
counter-clockwise rotation by 2*pi*k/u.  Representations are the one currency: every
module exposes ``in_rep`` / ``out_rep``, checks its input width, has ``check_equivariance()``
and is built from its reps (``RegularLayerNorm.from_rep(rep)``, ...; the integer
signatures still work); :func:`compose` chains modules checking ``out_rep == in_rep``.
See docs/walkthrough.md.
"""
from .group import CyclicGroup, check_element, check_order
from .reps import Block, Irrep, Rep, regular_to_irreps_basis
from .linear import EquivariantLinear, RegularLinear, hom_basis
from .nn import (
    GroupPool, InvariantQKAttention, PointwiseNonlinearity, RegularAdaLayerNorm, RegularLayerNorm,
    RegularMLP, RegularMultiheadAttention, from_fields, to_fields,
)
from .check import EquivarianceResult, check_equivariance

__version__ = "0.1.0"

__all__ = [
    "CyclicGroup", "check_order", "check_element", "Block", "Irrep", "Rep", "regular_to_irreps_basis",
    "EquivariantLinear", "RegularLinear", "hom_basis", "GroupPool", "InvariantQKAttention",
    "PointwiseNonlinearity", "RegularAdaLayerNorm", "RegularLayerNorm", "RegularMLP",
    "RegularMultiheadAttention", "from_fields", "to_fields", "EquivarianceResult", "check_equivariance",
]

# geometry and images are added by cyclic.grid / cyclic.image (imported lazily below
# so a partial checkout still imports).
try:  # pragma: no cover - exercised once the modules exist
    from .grid import *  # noqa: F401,F403
    from .grid import __all__ as _grid_all
    from .image import *  # noqa: F401,F403
    from .image import __all__ as _image_all
    __all__ += list(_grid_all) + list(_image_all)
except ImportError:  # pragma: no cover
    pass

# group convolutions on pixel grids and tensor products (cyclic.conv, cyclic.tensor)
from .conv import GroupConv2d, GroupPooling2d, LiftingConv2d, rotate_fields  # noqa: E402
from .tensor import EquivariantBilinear, TensorProduct, tensor_product  # noqa: E402
__all__ += ["LiftingConv2d", "GroupConv2d", "GroupPooling2d", "rotate_fields", "TensorProduct",
            "tensor_product", "EquivariantBilinear"]

# exact blocks for non-regular fields (issue 18): nonlinearities, normalisation, subgroups
from .nonlin import FourierNonlinearity, GatedNonlinearity, NormNonlinearity, fourier_sampling_matrix  # noqa: E402
from .norm import EquivariantBatchNorm, EquivariantLayerNorm  # noqa: E402
from .subgroup import (  # noqa: E402
    GroupPooling, RestrictedModule, induced_matrices, invariant_pool, quotient_matrices, quotient_rep, restrict,
    restrict_module,
)
__all__ += [
    "NormNonlinearity", "GatedNonlinearity", "FourierNonlinearity", "fourier_sampling_matrix",
    "EquivariantBatchNorm", "EquivariantLayerNorm", "restrict", "restrict_module", "RestrictedModule",
    "quotient_matrices", "quotient_rep", "induced_matrices", "GroupPooling", "invariant_pool",
]

# typed composition: chains whose in_rep/out_rep are checked where built (issue 18 item 1)
from .sequential import Sequential, compose  # noqa: E402
__all__ += ["Sequential", "compose"]

# the polar patch layout, on which every C_u with u | n acts by an exact permutation (issue 21 item 3)
from .polar import (  # noqa: E402
    LAYOUTS, POLAR_LAYOUTS, align_all_polar_tokens, check_layout, check_polar, is_polar, polar_centers, polar_defect,
    polar_image, polar_patch, polar_permutation, polar_sample_points, polar_shape, rotate_polar_image,
    rotate_polar_tokens, token_centers,
)
__all__ += ["LAYOUTS", "POLAR_LAYOUTS", "check_layout", "is_polar", "polar_shape", "polar_patch", "check_polar",
            "polar_centers", "polar_permutation", "rotate_polar_tokens", "align_all_polar_tokens",
            "polar_sample_points", "polar_image", "rotate_polar_image", "token_centers", "polar_defect"]

# whole-model export to plain torch modules (issue 18 item 3, issue 22 item 3)
from .export import export, is_cyclic_module  # noqa: E402
__all__ += ["export", "is_cyclic_module"]
