"""Tests for cyclic.conv (lifting / group convolutions on pixel grids) and cyclic.tensor
(tensor products of C_u fields).

Convolutions: over every group order in ORDERS (odd and even) and every element whose
image rotation is exact (quarter turns: all of C_u for u in {1, 2, 4}, the even elements of
C_8, 0 and 3 of C_6, the identity for u = 3, 5) the contract
``f(rotate_fields(x, g, in_rep)) == rotate_fields(f(x), g, out_rep)`` holds to float
round-off (1e-5 relative in float32, 1e-9 in float64), with random leading batch shapes,
odd and even image and kernel sizes and several paddings.  On the other elements (the
kernels are interpolated) the error is measured on smooth images, printed, and bounded
loosely.  Tensor products: random representation pairs (seeded), exact in float64.
"""
import copy
import math
import random

import pytest
import torch
import torch.nn.functional as F

from cyclic import Rep, RegularLinear
from cyclic.conv import (
    GroupConv2d, GroupPooling2d, LiftingConv2d, exact_elements, kernel_rotation_matrices, rotate_fields,
)
from cyclic.conv import _bilinear_rotation, _rot90_perm
from cyclic.image import circular_mask, rotate_image
from cyclic.tensor import EquivariantBilinear, TensorProduct, tensor_product

ORDERS = [1, 2, 3, 4, 5, 6, 8]
TOL = {torch.float32: 1e-5, torch.float64: 1e-9}
LEADS = [(), (2,), (1, 3)]


def gen(seed):
    return torch.Generator().manual_seed(seed)


def randomize(m, seed):
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=gen(seed), dtype=torch.float64) * 0.3)
    return m


def rel_err(a, b, scale):
    return float((a - b).detach().abs().max()) / max(float(torch.as_tensor(scale).detach()), 1e-30)


def smooth_images(lead, C, H, seed=0, blobs=6):
    """Sums of signed Gaussian blobs inside the inscribed disk (smooth: bilinear-friendly)."""
    g = gen(seed)
    yy, xx = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(H) + 0.5, indexing="ij")
    n = math.prod(lead) * C
    img = torch.zeros(n, H, H, dtype=torch.float64)
    for b in range(n):
        for _ in range(blobs):
            cx, cy = torch.rand(2, generator=g, dtype=torch.float64) * H * 0.5 + H * 0.25
            s = H * (0.06 + 0.08 * torch.rand(1, generator=g, dtype=torch.float64))
            a = torch.rand(1, generator=g, dtype=torch.float64) * 2 - 1
            img[b] += a * torch.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s ** 2))
    return (img * circular_mask(H, dtype=torch.float64)).reshape(*lead, C, H, H)


# ----------------------------------------------------------------------------- kernel rotation
@pytest.mark.parametrize("ks", [1, 2, 3, 4, 5])
def test_bilinear_kernel_rotation_agrees_with_rot90_direction(ks):
    """The interpolating rotation at 90/180/270 degrees is the rot90 permutation: the
    kernel turns counter-clockwise as displayed, like cyclic.image.rotate_image."""
    P = _rot90_perm(ks)
    K = torch.randn(ks, ks, generator=gen(ks), dtype=torch.float64)
    assert torch.equal(torch.from_numpy(P) @ K.flatten(), torch.rot90(K, 1, dims=(-2, -1)).flatten())
    for q in (1, 2, 3):
        B = torch.from_numpy(_bilinear_rotation(ks, q * math.pi / 2))
        assert (B - torch.from_numpy(P).matrix_power(q)).abs().max() < 1e-12
    # a dot up and to the right of the centre, (x, y) = (1, 1), turned CCW by 45 degrees
    # moves to (0, sqrt 2): the centroid of the interpolated kernel sits there
    if ks == 5:
        B = torch.from_numpy(_bilinear_rotation(5, math.pi / 4))
        dot = torch.zeros(5, 5, dtype=torch.float64)
        dot[1, 3] = 1.0
        out = (B @ dot.flatten()).view(5, 5)
        rows, cols = torch.meshgrid(torch.arange(5.0, dtype=torch.float64), torch.arange(5.0, dtype=torch.float64),
                                    indexing="ij")
        cx, cy = float((out * (cols - 2)).sum() / out.sum()), float((out * (2 - rows)).sum() / out.sum())
        assert abs(cx) < 1e-12 and abs(cy - math.sqrt(2)) < 0.25, (cx, cy)


@pytest.mark.parametrize("u", ORDERS)
@pytest.mark.parametrize("ks", [3, 5])
def test_kernel_rotation_matrices_structure(u, ks):
    M = kernel_rotation_matrices(ks, u)
    P = torch.from_numpy(_rot90_perm(ks))
    assert M.shape == (u, ks * ks, ks * ks)
    exact = u // math.gcd(u, 4) == 1
    if exact:  # pure permutations, quarter turns
        for k in range(u):
            assert torch.equal(M[k], P.matrix_power((4 * k) // u))
    else:      # M_0 is the disk mask; cosets of the quarter turns carried by rot90
        assert torch.equal(M[0], torch.diag(circular_mask(ks, dtype=torch.float64).flatten()))
        s = u // math.gcd(u, 4)
        for k in range(u - s):
            assert torch.equal(M[k + s], P.matrix_power(4 // math.gcd(u, 4)) @ M[k])


@pytest.mark.parametrize("u", [3, 5, 8])
@pytest.mark.parametrize("ks", [3, 4, 5])
def test_steerable_rotation_is_a_coefficient_rotation(u, ks):
    """Rotating the steerable basis maps its span onto itself: M_k = M_0 D_k with D_k a
    block rotation of the coefficients (cos/sin(m phi) pairs turn by m*theta), to float64
    round-off -- the rotated kernels are exactly the sampled rotated continuous kernels, and
    k -> D_k is a group action (D_k D_l = D_(k+l))."""
    M = kernel_rotation_matrices(ks, u, "steerable")
    D = [torch.linalg.lstsq(M[0], M[k]).solution for k in range(u)]
    for k in range(u):
        assert (M[0] @ D[k] - M[k]).abs().max() < 1e-12
        assert torch.allclose(D[k] @ D[k].T, torch.eye(D[k].shape[0], dtype=torch.float64), atol=1e-10)  # orthogonal
        for l in range(u):
            assert (D[k] @ D[l] - D[(k + l) % u]).abs().max() < 1e-10
    assert M.shape[-1] == {3: 6, 4: 6, 5: 13}[ks]


# ----------------------------------------------------------------------------- layout
def test_lifting_layout_group_index_fastest():
    """Channel o*u + k of the lifting output is conv2d with rot90^k of base kernel o."""
    u, C, Fo = 4, 2, 3
    m = randomize(LiftingConv2d(C, Fo, u, kernel_size=3, bias=False), 1).double()
    x = torch.randn(2, C, 7, 7, generator=gen(2), dtype=torch.float64)
    y = m(x)
    for o in range(Fo):
        for k in range(u):
            ref = F.conv2d(x, torch.rot90(m.weight[o:o + 1], k, dims=(-2, -1)), padding=1)
            assert torch.allclose(y[:, o * u + k: o * u + k + 1], ref, atol=1e-12)


def test_group_conv_1x1_is_regular_linear_per_pixel():
    """A 1x1 group convolution is the repo's block-circulant RegularLinear at every pixel
    (its weight index s = output - input is our (input - output) mod u)."""
    u, Fi, Fo = 5, 2, 3
    conv = randomize(GroupConv2d(Fi, Fo, u, kernel_size=1, padding=0, basis="pixel"), 3).double()
    lin = RegularLinear(Fi, Fo, u).double()
    with torch.no_grad():
        lin.weight.copy_(conv.weight[:, :, (-torch.arange(u)) % u, 0, 0])
        lin.bias.copy_(conv.bias)
    x = torch.randn(2, Fi * u, 4, 4, generator=gen(4), dtype=torch.float64)
    ref = lin(x.movedim(1, -1)).movedim(-1, 1)
    assert torch.allclose(conv(x), ref, atol=1e-12)


# ----------------------------------------------------------------------------- exact equivariance
CONFIGS = [  # (kernel_size, padding, H)
    (3, None, 9), (4, 1, 8), (5, 0, 11), (3, 2, 6),
]


@pytest.mark.parametrize("u", ORDERS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("basis", ["pixel", "steerable"])
def test_exact_equivariance_on_quarter_turns(u, dtype, basis):
    """f(g . x) = g . f(x) to round-off for every quarter turn in C_u, both layers, both
    kernel bases, random leading shapes, odd/even kernels and images, several paddings;
    g rotates the map and shifts the group index."""
    for ci, (ks, pad, H) in enumerate(CONFIGS):
        lead = LEADS[ci % len(LEADS)]
        lift = randomize(LiftingConv2d(3, 2, u, kernel_size=ks, padding=pad, basis=basis), ci).to(dtype)
        conv = randomize(GroupConv2d(2, 2, u, kernel_size=ks, padding=pad, basis=basis), ci + 10).to(dtype)
        x = torch.randn(*lead, 3, H, H, generator=gen(ci), dtype=torch.float64).to(dtype)
        with torch.no_grad():
            y = lift(x)
            z = conv(y)
            assert y.shape == (*lead, 2 * u, *y.shape[-2:]) and z.shape[:-2] == (*lead, 2 * u)
            for g in exact_elements(u):
                xg = rotate_image(x, g, u)
                yg = lift(xg)
                assert rel_err(yg, rotate_fields(y, g, lift.out_rep), y.abs().max()) <= TOL[dtype], (u, g, ks)
                zg = conv(rotate_fields(y, g, conv.in_rep))
                assert rel_err(zg, rotate_fields(z, g, conv.out_rep), z.abs().max()) <= TOL[dtype], (u, g, ks)


@pytest.mark.parametrize("u", ORDERS)
def test_check_equivariance_method(u):
    for m in (LiftingConv2d(2, 3, u), GroupConv2d(2, 2, u, kernel_size=5)):
        assert m.check_equivariance() < 1e-5
        assert m.double().check_equivariance() < 1e-12


def test_regular_shift_direction():
    """A quarter turn moves the response of field o at group slot k to slot k + g (the
    regular rep of cyclic.reps: (rho(g) x)[j] = x[j - g]), at the rotated pixel."""
    u = 4
    lift = LiftingConv2d(1, 1, u, kernel_size=3, bias=False).double()
    with torch.no_grad():
        lift.weight.zero_()
        lift.weight[0, 0, 1, 2] = 1.0            # an edge detector looking to the right
    x = torch.zeros(1, 1, 7, 7, dtype=torch.float64)
    x[0, 0, 3, 4] = 1.0                          # a dot right of centre
    y = lift(x)
    assert y[0, 0, 3, 3] == 1.0                  # slot 0 fires at the centre
    yg = lift(rotate_image(x, 1, u))             # the dot is now above the centre
    assert yg[0, 1, 3, 3] == 1.0 and yg[0, 0, 3, 3] == 0.0   # ... and slot 0 + 1 fires


def test_invariant_network_and_pooling():
    """lift -> group conv -> group pooling: the pooled maps rotate as plain images."""
    for u in (4, 8):
        net = torch.nn.Sequential(LiftingConv2d(3, 4, u), torch.nn.ReLU(), GroupConv2d(4, 2, u),
                                  GroupPooling2d(2, u, mode="max")).double()
        x = torch.randn(2, 3, 10, 10, generator=gen(u), dtype=torch.float64)
        with torch.no_grad():
            y = net(x)
            assert y.shape == (2, 2, 10, 10)
            for g in exact_elements(u):
                assert rel_err(net(rotate_image(x, g, u)), rotate_image(y, g, u), y.abs().max()) < 1e-12
        pool = GroupPooling2d(2, u, mode="mean")
        z = torch.randn(3, 2 * u, 5, 5, dtype=torch.float64)
        assert torch.allclose(pool(z), z.unflatten(1, (2, u)).mean(2))
        for g in exact_elements(u):
            assert torch.allclose(pool(rotate_fields(z, g, pool.in_rep)), rotate_image(pool(z), g, u))


# ----------------------------------------------------------------------------- interpolated elements
def _interp_errors(m, x):
    """Per g: max |f(g.x) - g.f(x)| over the inner disk (away from the frame and the padded
    border) relative to max |f(x)| there; g.x resamples for non-quarter turns."""
    H = x.shape[-1]
    ks = m.kernel_size
    c = torch.arange(H, dtype=torch.float64) + 0.5 - H / 2
    inner = ((c[:, None] ** 2 + c[None, :] ** 2) <= (H / 2 - ks) ** 2).double()
    with torch.no_grad():
        y = m(x)
        scale = (y * inner).abs().max()
        return [rel_err(m(rotate_fields(x, g, m.in_rep)) * inner, rotate_fields(y, g, m.out_rep) * inner, scale)
                for g in range(m.u)]


@pytest.mark.parametrize("u", [3, 5, 6, 8])
def test_interpolated_equivariance_error_reported(u, capsys):
    """Non-quarter-turn elements: the images are resampled and the kernels interpolated, so
    the layers are only approximately equivariant.  Measured on smooth disk-masked 41 x 41
    images with random weights, for both kernel bases (``"steerable"``, the default for
    these u, and ``"pixel"``: free kernels rotated by masked bilinear interpolation),
    against a control that does not rotate the kernels at all (every group slot uses the
    unrotated base kernel).  Printed; bounded loosely and honestly: the steerable basis
    must beat the control clearly, the bilinear pixel kernels only have to stay bounded
    (on random kernels they are about as bad as the control)."""
    H = 41
    lines = []
    for ks in (3, 5):
        for kind in ("lift", "group"):
            for basis in ("steerable", "pixel"):
                m = (LiftingConv2d(3, 4, u, kernel_size=ks, basis=basis) if kind == "lift" else
                     GroupConv2d(3, 3, u, kernel_size=ks, basis=basis))
                m = randomize(m, ks + u).double()
                x = smooth_images((2,), m.in_channels, H, seed=u + ks)
                errs = _interp_errors(m, x)
                for g in exact_elements(u):
                    assert errs[g] < 1e-9, (u, g, errs[g])
                inexact = [e for g, e in enumerate(errs) if g not in exact_elements(u)]
                ctrl = copy.deepcopy(m)
                ctrl._rot = m._rot[:1].expand(u, -1, -1).clone()       # every slot: the base kernel
                cerrs = [e for g, e in enumerate(_interp_errors(ctrl, x)) if g not in exact_elements(u)]
                lines.append(f"u={u} ks={ks} {kind:5s} {basis:9s}: non-quarter-turn rel err max {max(inexact):.4f} "
                             f"mean {sum(inexact) / len(inexact):.4f} | unrotated control max {max(cerrs):.4f}")
                if basis == "steerable":
                    assert max(inexact) < 0.1, lines[-1]
                    assert max(inexact) < 0.3 * min(cerrs), lines[-1]
                else:
                    assert max(inexact) < 0.6, lines[-1]
    with capsys.disabled():
        print("\n" + "\n".join(lines))


def test_interpolated_kernels_are_masked_and_grads_flow():
    m = GroupConv2d(2, 2, 8, kernel_size=5, basis="pixel")
    x = torch.randn(1, 16, 9, 9)
    m(x).square().sum().backward()
    outside = circular_mask(5) == 0
    assert m.weight.grad[..., outside].abs().max() == 0          # corners of the disk get no gradient
    assert m.weight.grad[..., ~outside].abs().max() > 0
    assert m.kernel()[..., outside].abs().max() == 0
    # exact orders: no mask, every kernel entry used
    m4 = LiftingConv2d(1, 1, 4, kernel_size=5)
    m4(torch.randn(1, 1, 9, 9)).sum().backward()
    assert (m4.weight.grad != 0).all()


def test_dtype_round_trip_rederives_interpolation_matrices():
    for basis in ("pixel", "steerable"):
        m = LiftingConv2d(1, 1, 8, kernel_size=5, basis=basis).float().double()
        assert m._rot.dtype == torch.float64
        assert torch.equal(m._rot, kernel_rotation_matrices(5, 8, basis))
        assert m.state_dict().keys() == {"weight", "bias"}


# ----------------------------------------------------------------------------- validation
def test_value_errors():
    lift, conv = LiftingConv2d(3, 2, 4), GroupConv2d(2, 2, 4)
    with pytest.raises(ValueError, match="input channels"):
        lift(torch.randn(1, 4, 5, 5))
    with pytest.raises(ValueError, match="input channels"):
        conv(torch.randn(1, 3, 5, 5))                     # 3 is not 2 fields x 4
    with pytest.raises(ValueError, match="at least 3 dims"):
        lift(torch.randn(5, 5))
    with pytest.raises(ValueError, match="torch.Tensor"):
        lift([[1.0]])
    for bad in (dict(kernel_size=0), dict(padding=-1), dict(bias="yes"), dict(u=0), dict(basis="fourier")):
        kw = dict(u=4, kernel_size=3)
        kw.update(bad)
        with pytest.raises(ValueError):
            LiftingConv2d(3, 2, **kw)
        with pytest.raises(ValueError):
            GroupConv2d(2, 2, **kw)
    with pytest.raises(ValueError):
        LiftingConv2d(0, 2, 4)
    with pytest.raises(ValueError):
        GroupConv2d(2, 1.5, 4)
    with pytest.raises(ValueError, match="mode"):
        GroupPooling2d(2, 4, mode="sum")
    with pytest.raises(ValueError, match="regular"):
        GroupPooling2d(2, 4)(torch.randn(1, 7, 3, 3))
    with pytest.raises(ValueError, match="feature map"):
        rotate_fields(torch.randn(1, 3, 4, 4), 1, Rep("1xreg", 4))
    with pytest.raises(ValueError, match="square"):
        rotate_fields(torch.randn(1, 4, 4, 5), 1, Rep("1xreg", 4))


# ----------------------------------------------------------------------------- tensor products
def random_rep(rng, u, max_terms=3):
    tokens = ["0", "reg"] + [str(w) for w in range(1, u // 2 + 1)] + [f"R{w}" for w in range(0, u + 2)]
    return Rep(" + ".join(f"{rng.randint(1, 2)}x{rng.choice(tokens)}" for _ in range(rng.randint(1, max_terms))), u)


def characters(rep):
    return torch.einsum("gii->g", rep.matrices(torch.float64))


@pytest.mark.parametrize("u", ORDERS)
def test_tensor_product_random_pairs_exact(u):
    """Equivariance in float64 (1e-12 relative) at every g, norm preservation |B(x,y)| =
    |x||y|, characters chi_out = chi_x chi_y, broadcasting of leading dims, dense form."""
    rng = random.Random(u)
    for trial in range(12):
        xr, yr = random_rep(rng, u), random_rep(rng, u)
        out, tp = tensor_product(xr, yr)
        assert out.dim == xr.dim * yr.dim
        assert torch.allclose(characters(out), characters(xr) * characters(yr), atol=1e-9), (xr, yr, out)
        lead = LEADS[trial % len(LEADS)]
        x = xr.randn(*lead, generator=gen(trial), dtype=torch.float64)
        y = yr.randn(*lead, generator=gen(trial + 100), dtype=torch.float64)
        z = tp(x, y)
        assert z.shape == (*lead, out.dim)
        assert torch.allclose(z.norm(dim=-1), x.norm(dim=-1) * y.norm(dim=-1), rtol=1e-12)
        scale = float(z.abs().max())
        for g in range(u):
            assert rel_err(tp(xr.act(g, x), yr.act(g, y)), out.act(g, z), scale) <= 1e-12, (xr, yr, g)
        D = tp.dense()
        assert torch.allclose(torch.einsum("oij,...i,...j->...o", D, x, y), z, atol=1e-12)
        # broadcasting: one y against a batch of x
        assert torch.allclose(tp(x, y[(0,) * len(lead)] if lead else y), torch.stack(
            [tp(xi, y[(0,) * len(lead)] if lead else y) for xi in x.reshape(-1, xr.dim)]).reshape(*lead, out.dim))


@pytest.mark.parametrize("u,a,b,expected", [
    (8, "1", "2", "1x1 + 1x3"), (8, "1", "3", "1x2 + 2x4"), (8, "3", "3", "2x0 + 1x2"),
    (8, "4", "1", "1x3"), (8, "4", "4", "1x0"), (8, "R7", "0", "1x1"), (8, "R4", "0", "2x4"),
    (5, "2", "2", "2x0 + 1x1"), (5, "1", "2", "1x1 + 1x2"), (6, "1", "2", "1x1 + 2x3"),
    (3, "1", "1", "2x0 + 1x1"), (2, "1", "1", "1x0"), (1, "0", "0", "1x0"),
    (4, "1", "reg", "2xreg"), (4, "reg", "reg", "4xreg"), (4, "reg", "2", "1xreg"),
])
def test_tensor_product_decomposition_table(u, a, b, expected):
    """a+b and |a-b| folded into 0..u//2; 2-D pieces at frequency 0 or u/2 split in two."""
    out, tp = tensor_product(Rep(f"1x{a}", u), Rep(f"1x{b}", u))
    assert str(out) == expected


def test_tensor_product_float32_and_bilinear_layer():
    xr, yr, outr = Rep("1x1 + 1xreg", 6), Rep("2x2 + 1x3", 6), Rep("2xreg + 1x1 + 1x0", 6)
    out, tp = tensor_product(xr, yr)
    x, y = xr.randn(4, generator=gen(0)), yr.randn(4, generator=gen(1))
    z = tp(x, y)
    assert z.dtype == torch.float32
    for g in range(6):
        assert rel_err(tp(xr.act(g, x), yr.act(g, y)), out.act(g, z), z.abs().max()) <= 1e-5
    layer = randomize(EquivariantBilinear(xr, yr, outr, bias=True), 5).double()
    xd, yd = x.double().requires_grad_(), y.double()
    w = layer(xd, yd)
    assert w.shape == (4, outr.dim)
    for g in range(6):
        assert rel_err(layer(xr.act(g, xd), yr.act(g, yd)), outr.act(g, w), w.abs().max()) <= 1e-12
    w.square().sum().backward()
    assert xd.grad.abs().max() > 0 and all(p.grad is not None for p in layer.parameters())


def test_tensor_product_value_errors():
    with pytest.raises(ValueError, match="group orders"):
        TensorProduct(Rep("1x1", 4), Rep("1x1", 8))
    with pytest.raises(ValueError, match="cyclic.Rep"):
        TensorProduct("1x1", Rep("1x1", 4))
    tp = TensorProduct(Rep("1x1", 4), Rep("1xreg", 4))
    with pytest.raises(ValueError, match="feature dimension"):
        tp(torch.randn(3), torch.randn(4))
    with pytest.raises(ValueError, match="feature dimension"):
        tp(torch.randn(2), torch.randn(5))
    with pytest.raises(ValueError, match="out_rep"):
        EquivariantBilinear(Rep("1x1", 4), Rep("1x1", 4), "1x0")
