"""Tests for cyclic.image (image rotation by C_u) and its consistency with cyclic.grid."""
import math

import pytest
import torch

from cyclic.grid import align_tokens, patch_centers, rotate_tokens, token_reassignment
from cyclic.image import circular_mask, patch_means, rotate_all, rotate_image


def smooth_images(B=2, C=3, H=48, seed=0, blobs=5):
    """Sum of wide Gaussian blobs, values ~[0, 2]: smooth enough for bilinear resampling."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(H) + 0.5, indexing="ij")
    img = torch.zeros(B, C, H, H)
    for b in range(B):
        for c in range(C):
            for _ in range(blobs):
                cx, cy = torch.rand(2, generator=g) * H * 0.6 + H * 0.2
                s = H * (0.08 + 0.1 * torch.rand(1, generator=g))
                img[b, c] += torch.rand(1, generator=g) * torch.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s ** 2))
    return img


# ----------------------------------------------------------------------------- direction & exactness
def test_rot90_direction_is_ccw_as_displayed():
    x = torch.zeros(1, 1, 5, 5)
    x[..., 0, 4] = 1.0                                   # dot in the top-right corner
    assert rotate_image(x, 1, 4)[0, 0, 0, 0] == 1.0      # +90 deg CCW -> top-left
    assert rotate_image(x, 1, 4, force_resample=True)[0, 0, 0, 0] > 0.999
    assert rotate_image(x, -1, 4)[0, 0, 4, 4] == 1.0     # -90 deg -> bottom-right


@pytest.mark.parametrize("u,g", [(4, 0), (4, 1), (4, 2), (4, 3), (2, 1), (8, 2), (8, 6), (16, 12), (1, 0)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.uint8])
def test_quarter_turns_are_rot90(u, g, dtype):
    x = (torch.rand(2, 3, 10, 10) * 255).to(dtype)
    assert torch.equal(rotate_image(x, g, u), torch.rot90(x, 4 * g // u, dims=(-2, -1)))
    assert rotate_image(x, g, u).dtype == dtype


@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("H", [7, 16, 33])
def test_resample_path_matches_rot90(k, H):
    """The affine_grid/grid_sample path with the quarter-turn angle reproduces rot90 (~1e-5)."""
    x = torch.rand(2, 3, H, H)
    y = rotate_image(x, k, 4, force_resample=True)
    assert (y - torch.rot90(x, k, dims=(-2, -1))).abs().max() < 1e-5
    y8 = rotate_image(x.double(), 2 * k, 8, force_resample=True)
    assert (y8 - torch.rot90(x.double(), k, dims=(-2, -1))).abs().max() < 1e-12


def test_45_degree_moves_blob_to_tau_position():
    """At a non-quarter angle the bilinear path moves a blob to the patch tau~(g)(i) predicts."""
    n, p, u = 8, 6, 8
    H = n * p
    yy, xx = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(H) + 0.5, indexing="ij")
    tau = token_reassignment(n, u)
    pc = patch_centers(n)
    checked = 0
    for g in (1, 3):
        t = 2 * math.pi * g / u
        q = pc @ torch.tensor([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]], dtype=torch.float64)
        d2 = torch.cdist(q, pc).topk(2, largest=False).values
        # tokens whose rotated centre stays inside the grid and has a clear nearest grid point
        ok = (q.abs().max(1).values <= (n - 1) / 2) & (d2[:, 1] - d2[:, 0] > 0.2)
        for i in ok.nonzero()[:, 0].tolist():
            row, col = divmod(i, n)
            cy, cx = row * p + p / 2, col * p + p / 2
            img = torch.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 4.0)[None, None]
            checked += 1
            tok = patch_means(rotate_image(img, g, u), p)[0, :, 0]
            assert int(tok.argmax()) == int(tau[g, i]), (i, g)
    assert checked >= 20


# ----------------------------------------------------------------------------- homomorphism
@pytest.mark.parametrize("u", [1, 2, 4])
@pytest.mark.parametrize("dtype", [torch.float32, torch.uint8])
def test_homomorphism_exact(u, dtype):
    x = (torch.rand(2, 3, 9, 9) * 255).to(dtype)
    for g in range(u):
        for h in range(u):
            assert torch.equal(rotate_image(rotate_image(x, g, u), h, u), rotate_image(x, g + h, u))
            assert torch.equal(rotate_image(rotate_image(x, g, u, mask=True), h, u, mask=True),
                               rotate_image(x, g + h, u, mask=True))


def test_homomorphism_approximate_c8():
    """C_8 with bilinear resampling is only approximately a homomorphism; report and bound it."""
    H = 48
    x = smooth_images(H=H)
    c = torch.arange(H) + 0.5 - H / 2
    inner = ((c[:, None] ** 2 + c[None, :] ** 2) <= (H / 2 - 2) ** 2).float()   # away from the disk edge
    worst_max = worst_mean = 0.0
    for g in range(8):
        for h in range(8):
            a = rotate_image(rotate_image(x, g, 8, mask=True), h, 8, mask=True)
            b = rotate_image(x, g + h, 8, mask=True)
            e = (a - b).abs() * inner
            worst_max = max(worst_max, float(e.max()))
            worst_mean = max(worst_mean, float(e.sum() / (inner.sum() * x.shape[0] * x.shape[1])))
            if g % 2 == 0 and h % 2 == 0:
                assert torch.equal(a, b)                   # C_4 subgroup stays exact
    print(f"C_8 bilinear homomorphism error on smooth images (max |x| ~ {float(x.max()):.2f}): "
          f"max {worst_max:.2e}, mean {worst_mean:.2e}")
    assert worst_max < 0.05 and worst_mean < 5e-3


# ----------------------------------------------------------------------------- mask
@pytest.mark.parametrize("H", [1, 2, 5, 8, 15])
def test_circular_mask(H):
    m = circular_mask(H)
    assert m.shape == (H, H) and m.dtype == torch.float32
    assert set(m.unique().tolist()) <= {0.0, 1.0}
    for k in range(4):
        assert torch.equal(torch.rot90(m, k), m)
    assert torch.equal(m, m.flip(0)) and torch.equal(m, m.T)
    assert m[H // 2, H // 2] == 1
    if H >= 5:
        assert m[0, 0] == 0


def test_mask_applied_to_input_and_output():
    x = torch.rand(2, 3, 16, 16) + 0.5
    m = circular_mask(16)
    for g in range(8):
        y = rotate_image(x, g, 8, mask=True)
        assert float((y * (1 - m)).abs().max()) == 0.0
        assert torch.equal(y, rotate_image(x * m, g, 8) * m)
    xu = (torch.rand(1, 1, 8, 8) * 255).to(torch.uint8)
    assert torch.equal(rotate_image(xu, 1, 4, mask=True), torch.rot90(xu * circular_mask(8, dtype=torch.uint8), 1, (-2, -1)))


# ----------------------------------------------------------------------------- rotate_all
@pytest.mark.parametrize("u", [1, 3, 4, 8])
@pytest.mark.parametrize("mask", [False, True])
def test_rotate_all_matches_rotate_image(u, mask):
    x = torch.rand(2, 3, 12, 12)
    y = rotate_all(x, u, mask=mask)
    assert y.shape == (2, u, 3, 12, 12) and y.is_contiguous()
    for h in range(u):
        assert torch.equal(y[:, h], rotate_image(x, h, u, mask=mask))


def test_rotate_all_shapes_and_dtypes():
    x = (torch.rand(3, 10, 10) * 255).to(torch.uint8)        # (C, H, W) -> (u, C, H, W)
    y = rotate_all(x, 8)
    assert y.shape == (8, 3, 10, 10) and y.dtype == torch.uint8
    for h in range(8):
        assert torch.equal(y[h], rotate_image(x, h, 8))
    with pytest.raises(ValueError, match="at least 3 dims"):
        rotate_all(torch.rand(8, 8), 4)


# ----------------------------------------------------------------------------- dtypes
def test_uint8_bilinear_is_rounded_float_path():
    x = (torch.rand(2, 3, 16, 16) * 255).to(torch.uint8)
    for g in (1, 3, 5):
        y = rotate_image(x, g, 8)
        ref = rotate_image(x.float(), g, 8).round().clamp(0, 255).to(torch.uint8)
        assert y.dtype == torch.uint8 and torch.equal(y, ref)
    xb = torch.rand(1, 1, 4, 4) > 0.5
    assert torch.equal(rotate_image(xb, 1, 4), torch.rot90(xb, 1, (-2, -1)))   # exact path: any dtype
    with pytest.raises(ValueError, match="floating or integer dtype"):
        rotate_image(xb, 1, 8)


def test_leading_dims_and_modes():
    x = torch.rand(2, 2, 3, 8, 8)
    y = rotate_image(x, 1, 8)
    assert y.shape == x.shape
    assert torch.equal(y[1, 0], rotate_image(x[1, 0], 1, 8))
    assert torch.equal(rotate_image(x[0, 0, 0], 3, 8), rotate_image(x[0, 0, 0][None, None], 3, 8)[0, 0])
    for mode in ("nearest", "bicubic"):
        assert rotate_image(x, 1, 8, mode=mode).shape == x.shape


# ----------------------------------------------------------------------------- bad input
def test_bad_inputs():
    with pytest.raises(ValueError, match="H == W, got H = 8, W = 6"):
        rotate_image(torch.rand(1, 1, 8, 6), 1, 8)
    with pytest.raises(ValueError, match="H == W"):
        rotate_image(torch.rand(1, 1, 8, 6), 0, 4)            # required always, even for 0 / 180 deg
    with pytest.raises(ValueError, match="H == W"):
        rotate_all(torch.rand(1, 1, 8, 6), 4)
    with pytest.raises(ValueError, match="mode"):
        rotate_image(torch.rand(1, 1, 8, 8), 1, 8, mode="area")
    with pytest.raises(ValueError, match="group order"):
        rotate_image(torch.rand(1, 1, 8, 8), 1, 0)
    with pytest.raises(ValueError, match="group element"):
        rotate_image(torch.rand(1, 1, 8, 8), 0.5, 8)
    with pytest.raises(ValueError, match="not a multiple of the patch size"):
        patch_means(torch.rand(1, 3, 10, 10), 4)
    with pytest.raises(ValueError):
        circular_mask(0)


# ----------------------------------------------------------------------------- image <-> token geometry
def test_patch_means_layout():
    n, p = 3, 2
    x = torch.zeros(1, 1, n * p, n * p)
    x[..., 0:2, 4:6] = 1.0                                     # patch row 0, col 2
    t = patch_means(x, p)
    assert t.shape == (1, 9, 1) and int(t[0, :, 0].argmax()) == 2
    assert patch_centers(n)[2].tolist() == [1.0, 1.0]          # top-right in (x right, y up)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
@pytest.mark.parametrize("p", [1, 2, 3, 4])
def test_image_and_token_rotation_agree_c4(n, p):
    """Pins the convention: patch_means(rotate_image(x, g)) == rotate_tokens(patch_means(x), g), exactly."""
    torch.manual_seed(n * 10 + p)
    x = torch.randint(0, 256, (2, 3, n * p, n * p)).float()    # integer-valued: exact means
    t = patch_means(x, p)
    assert t.shape == (2, n * n, 3)
    for g in range(4):
        xr = rotate_image(x, g, 4)
        assert torch.equal(patch_means(xr, p), rotate_tokens(t, n, 4, g))
        assert torch.equal(align_tokens(patch_means(xr, p), n, 4, g), t)
        # the same through C_8's C_4 subgroup and through rotate_all
        assert torch.equal(patch_means(rotate_image(x, 2 * g, 8), p), rotate_tokens(t, n, 8, 2 * g))
    ya = rotate_all(x, 4)
    for g in range(4):
        assert torch.equal(patch_means(ya[:, g], p), rotate_tokens(t, n, 4, g))
    xf = torch.rand(1, 2, n * p, n * p, dtype=torch.float64)   # arbitrary floats: equal to rounding
    for g in range(4):
        assert torch.allclose(patch_means(rotate_image(xf, g, 4), p), rotate_tokens(patch_means(xf, p), n, 4, g),
                              atol=1e-12, rtol=0)


def test_token_frame_average_exact_c4():
    """Eq. fa_equi / fa_inv with f = patch means (rho_reg part omitted): exact for C_4."""
    n, p, u = 4, 3, 4
    x = torch.randint(0, 10, (2, 1, n * p, n * p)).float()

    def fa(img):
        toks = torch.stack([patch_means(img_h, p) for img_h in rotate_all(img, u).unbind(1)], dim=1)
        from cyclic.grid import align_all_tokens
        return align_all_tokens(toks, n, u).mean(1), toks.mean(1)

    z_eq, z_inv = fa(x)
    for g in range(u):
        z_eq_g, z_inv_g = fa(rotate_image(x, g, u))
        assert torch.allclose(z_eq_g, rotate_tokens(z_eq, n, u, g), atol=1e-5)
        assert torch.allclose(z_inv_g, z_inv, atol=1e-5)
