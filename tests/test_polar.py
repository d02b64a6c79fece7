"""The polar patch layout (issue 21 item 3, cyclic.polar): exact token permutations for every
C_u with u | n, the polar image, frame averaging exact on all of C_u, the policy end to end on
rendered scenes (exact on quarter turns, the 45-degree coset reported), and the app's plumbing."""
import math
import time

import numpy as np
import pytest
import torch

from cyclic import (align_all_polar_tokens, polar_centers, polar_image, polar_patch, polar_permutation,
                    polar_sample_points, polar_shape, rotate_image, rotate_polar_image, rotate_polar_tokens,
                    token_centers)
from models.backbone import Backbone, TinyViT
from models.perceptor import act_tokens, frame_average

# (n, u, layout): odd and even ring counts, every divisor order, including u = 1 and u = n; the
# polar2 layout (n/2 rings x 2n sectors) with every divisor of its 2n sectors
CASES = ([(n, u, "polar") for n in (3, 4, 6, 8, 9) for u in range(1, n + 1) if n % u == 0]
         + [(n, u, "polar2") for n in (2, 6, 8) for u in range(1, 2 * n + 1) if (2 * n) % u == 0])


def _rot(theta):
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s], [s, c]], dtype=torch.float64)


@pytest.mark.parametrize("n,u,layout", CASES)
def test_permutation_is_an_exact_rotation_of_the_centres_and_a_homomorphism(n, u, layout):
    tau, c = polar_permutation(n, u, layout), polar_centers(n, layout)
    assert tau.shape == (u, n * n) and torch.equal(tau[0], torch.arange(n * n))
    for g in range(u):
        assert torch.equal(tau[g].sort().values, torch.arange(n * n))               # a permutation
        assert torch.allclose(c[tau[g]], c @ _rot(2 * math.pi * g / u).T, atol=1e-12)  # R_g p_i = p_tau(g)(i)
        for h in range(u):
            assert torch.equal(tau[g][tau[h]], tau[(g + h) % u])                   # tau(g) o tau(h) = tau(g + h)


@pytest.mark.parametrize("n,u,layout", [(6, 3, "polar"), (8, 8, "polar"), (9, 9, "polar"), (4, 2, "polar"),
                                         (6, 4, "polar2"), (8, 16, "polar2"), (6, 3, "polar2")])
def test_token_action_and_alignment(n, u, layout):
    """``rotate_polar_tokens`` is a representation on random leading shapes; ``align_all_polar_tokens``
    undoes it copy by copy."""
    torch.manual_seed(n * 10 + u)
    x = torch.randn(2, 3, n * n, 5, dtype=torch.float64)
    for g in range(u):
        for h in range(u):
            assert torch.equal(rotate_polar_tokens(rotate_polar_tokens(x, n, u, h, layout=layout), n, u, g,
                                                   layout=layout),
                               rotate_polar_tokens(x, n, u, g + h, layout=layout))
    copies = torch.stack([rotate_polar_tokens(x, n, u, h, layout=layout) for h in range(u)], -3)  # (2, 3, u, N, 5)
    assert torch.equal(align_all_polar_tokens(copies, n, u, layout), x[..., None, :, :].expand_as(copies))


def test_bad_orders_and_shapes_are_refused():
    with pytest.raises(ValueError, match="C_16 does not act by a sector shift"):
        polar_permutation(8, 16)
    with pytest.raises(ValueError, match="C_3 .*does not"):
        rotate_polar_tokens(torch.zeros(64, 2), 8, 3, 1)
    with pytest.raises(ValueError, match="= 64 tokens, got 63"):
        rotate_polar_tokens(torch.zeros(63, 2), 8, 4, 1)
    with pytest.raises(ValueError, match="n .*int >= 1"):
        polar_centers(0)
    with pytest.raises(ValueError, match="square"):
        polar_image(torch.zeros(1, 3, 8, 9), 2, 4)
    # polar2: n/2 rings (n even), 2n sectors, blocks of (2p) x (p/2) samples
    assert polar_shape(8, "polar2") == (4, 16) and polar_patch(8, "polar2") == (16, 4)
    with pytest.raises(ValueError, match="not a multiple of 2"):
        polar_centers(5, "polar2")
    with pytest.raises(ValueError, match="multiple of 2"):
        polar_patch(3, "polar2")
    with pytest.raises(ValueError, match="C_32 does not act by a sector shift"):
        polar_permutation(8, 32, "polar2")
    with pytest.raises(ValueError, match="patch layout must be one of"):
        polar_centers(8, "hex")
    with pytest.raises(ValueError, match="not a polar layout"):
        polar_permutation(8, 4, "square")
    with pytest.raises(ValueError, match="out of range"):
        rotate_polar_tokens(torch.zeros(64, 2), 8, 4, 1, dim=2)
    with pytest.raises(ValueError, match="floating"):
        polar_image(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), 2, 4)
    with pytest.raises(ValueError, match="patch layout"):
        TinyViT(image_size=32, patch=4, dim=8, depth=1, heads=2, layout="hex")


def test_sample_points_and_centres_conventions():
    """Rows are radii (inside the inscribed disk), columns counter-clockwise angles; each token's
    centre is the centre of its samples' (radius, angle) box; a quarter of the columns is an exact
    quarter turn of the points."""
    n, p = 4, 8
    pts = polar_sample_points(n, p)
    rho = pts.norm(dim=-1)
    assert float(rho.max()) < 1 and torch.allclose(rho[:, 0], (torch.arange(n * p) + 0.5).double() / (n * p))
    phi = torch.atan2(pts[0, :, 1], pts[0, :, 0]) % (2 * math.pi)
    assert torch.all(phi[1:] > phi[:-1])                                   # counter-clockwise
    q = n * p // 4
    assert torch.equal(pts[:, q:2 * q], torch.stack([-pts[:, :q, 1], pts[:, :q, 0]], -1))  # bit exact
    c = polar_centers(n).reshape(n, n, 2)
    assert torch.allclose(c[1, 2].norm(), torch.tensor(1.5 / n, dtype=torch.float64))
    assert math.isclose(math.atan2(float(c[1, 2, 1]), float(c[1, 2, 0])) % (2 * math.pi), 2 * math.pi * 2.5 / n,
                        abs_tol=1e-12)
    assert torch.equal(token_centers(n, "polar", torch.float64), polar_centers(n))
    from cyclic import patch_centers
    assert torch.equal(token_centers(8), (patch_centers(8) / 4).float())


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_polar_image_commutes_with_quarter_turns_exactly(dtype, tol):
    """``polar_image(rot90^k x) == roll(polar_image(x))`` to round-off, for every quarter turn
    and C_4 / C_8 / C_16 orders whose quarter turns those are; off the quarter turns it is the
    interpolation of the rotated image only, reported."""
    torch.manual_seed(0)
    x = torch.rand(2, 3, 32, 32, dtype=dtype)
    P = polar_image(x, 8, 4)
    for u in (4, 8):
        for g in range(0, u, u // 4):
            err = (polar_image(rotate_image(x, g, u), 8, 4) - rotate_polar_image(P, 8, u, g)).abs().max()
            assert float(err) <= tol, (u, g, float(err))
    # a smooth image (low frequencies only): the 45-degree rotation is close, not exact
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, 64, dtype=dtype), torch.linspace(-1, 1, 64, dtype=dtype),
                            indexing="ij")
    smooth = torch.stack([torch.cos(2 * xx + yy), torch.sin(3 * yy - xx), xx * yy])[None]
    e45 = float((polar_image(rotate_image(smooth, 1, 8), 8, 8) - rotate_polar_image(polar_image(smooth, 8, 8), 8, 8, 1))
                .abs().max())
    print(f"polar image, smooth 64 px image, 45 degrees: max abs error {e45:.2e}")
    assert 0 < e45 < 0.02


@pytest.mark.parametrize("n,u,layout", [(6, 2, "polar"), (6, 3, "polar"), (6, 6, "polar"), (8, 4, "polar"),
                                         (8, 8, "polar"), (6, 4, "polar2"), (6, 3, "polar2"), (8, 16, "polar2")])
def test_frame_averaging_is_exact_on_every_element(n, u, layout):
    """Random polar TinyViT, float64: frame averaging of the polar image rolled by g is ``A(g)``
    of the original's (``z_eq``) and the same (``z_inv``) for EVERY g of C_u, u dividing the
    sectors -- odd and even orders (polar2: C_4 on 6 x 6 tokens and C_16 on 8 x 8, which the
    n x n layout does not carry), batch sizes 1 and 3."""
    torch.manual_seed(u)
    vit = TinyViT(image_size=4 * n, patch=4, dim=8, depth=1, heads=2, layout=layout).double().eval()
    lay = layout

    class OnPolar(torch.nn.Module):  # the same encoder, fed polar images directly
        layout, grid = lay, n

        def patch_pixels(self, P):
            return P

        def encode(self, P):
            return vit.encode(P)

    for B in (1, 3):
        P = vit.patch_pixels(torch.rand(B, 3, 4 * n, 4 * n, dtype=torch.float64))
        with torch.no_grad():
            z0, i0 = frame_average(OnPolar(), P, u)
            for g in range(u):
                zg, ig = frame_average(OnPolar(), rotate_polar_image(P, n, u, g, layout), u)
                assert torch.allclose(zg, act_tokens(z0, g, u, n, layout=layout), atol=1e-12, rtol=0), g
                assert torch.allclose(ig, i0, atol=1e-12, rtol=0), g
    # the same path from square images: frame_average(vit, x) samples the polar image once
    x = torch.rand(2, 3, 4 * n, 4 * n, dtype=torch.float64)
    with torch.no_grad():
        assert torch.equal(frame_average(vit, x, u)[0], frame_average(OnPolar(), vit.patch_pixels(x), u)[0])
    with pytest.raises(ValueError, match="does not act by a sector shift"):
        frame_average(vit, x, 5 if (2 * n) % 5 else 7)


BK = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)


def _policy(u, layout, seed=0):
    from models.policy import build_policy
    torch.manual_seed(seed)
    p = build_policy("equivla", u, fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     backbone_kwargs={**BK, "layout": layout})
    p.fit_normalizer(torch.randn(200, 6) * 0.3, torch.randn(200, p.action_dim) * 0.1)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # random weights everywhere (un-zeroes adaLN / psi_inv / gate inits too)
        for mod in (p.actor, p.perceptor):
            for prm in mod.parameters():
                prm.add_(torch.randn(prm.shape, generator=g) * 0.1)
    return p.eval()


@pytest.mark.parametrize("u,layout", [(4, "polar"), (8, "polar"), (8, "polar2"), (16, "polar2")])
def test_polar_equivla_exact_on_quarter_turns_end_to_end(u, layout):
    """Random-weight C_4 / C_8 EquiVLA (grounded perception, the app's default) on a polar
    backbone, and C_8 / C_16 on the polar2 layout's 16 sectors, on rendered simulator scenes:
    the action chunk of the scene rotated by the policy's exact operator (rot90 of the top image)
    is the rotated chunk to <= 1e-5 on every quarter turn; the other elements (image
    interpolation, no token displacement left) are reported beside the square grid's."""
    from scenes import rendered_scenes
    from test_tie_consistent import chunk_errors
    t0 = time.perf_counter()
    obs = rendered_scenes((("pick_place", 3), ("stack", 5)))
    q = u // 4
    els = list(range(1, u))
    pol = chunk_errors(_policy(u, layout), obs, els)
    sq = chunk_errors(_policy(u, "square"), obs, els)
    print(f"C_{u} end-to-end max rel chunk error (deg: {layout} / square): "
          + ", ".join(f"{360 * g / u:g}: {pol[g]:.1e} / {sq[g]:.1e}" for g in els) + f" [{time.perf_counter() - t0:.1f}s]")
    assert max(pol[g] for g in els if g % q == 0) <= 1e-5, pol
    assert all(math.isfinite(v) for v in pol.values())


def test_policy_refuses_an_order_the_polar_layout_does_not_carry():
    from models.policy import build_policy
    with pytest.raises(ValueError, match="C_16 does not act by a sector shift"):
        build_policy("equivla", 16, fields=2, depth=1, heads=1, horizon=4, n_action_steps=4,
                     backbone_kwargs={**BK, "layout": "polar"})


@pytest.mark.parametrize("layout", ["polar", "polar2"])
def test_polar_backbone_saves_loads_and_pretrains(tmp_path, layout):
    """The layout is part of the backbone's config (square backbones keep the metadata they had);
    a tiny pretraining runs on it (reconstruction of the polar patches) and lowers its loss; the
    wrist tokens pool over the layout's token grid."""
    sq = Backbone(**BK)
    assert "layout" not in sq.config()["vit"] and sq.layout == "square"
    rng = np.random.default_rng(0)
    N = 40
    top = np.zeros((N, 32, 32, 3), np.uint8)
    focus = rng.uniform(-0.2, 0.2, (N, 2, 2)).astype(np.float32)
    for i in range(N):
        c = ((focus[i, 0] / 0.3) * 10 + 16).astype(int)
        top[i, 32 - c[1] - 2: 32 - c[1] + 2, c[0] - 2:c[0] + 2] = 255
    frames = dict(top=top, wrist=top.copy(), focus_xy=focus, instruction=["put the red block on the blue pad"] * N)
    from models.pretrain import pretrain_backbone
    bb = pretrain_backbone(frames, steps=30, batch=8, log_every=10, log=None, progress=False, half_width=0.22,
                           layout=layout, **BK)
    assert bb.layout == layout and bb.pretrain_log[-1]["rec"] < bb.pretrain_log[0]["rec"]
    bb.save(tmp_path / "polar.safetensors")
    back = Backbone.load(tmp_path / "polar.safetensors")
    assert back.layout == layout and back.fingerprint() == bb.fingerprint()
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(back.vit(x), bb.vit(x))
        t = bb.vit(x)  # (2, 64, D), row-major over token_grid
        rows, cols = bb.token_grid
        assert (rows, cols) == ((8, 8) if layout == "polar" else (4, 16))
        grid = t.transpose(1, 2).reshape(2, -1, rows, cols)  # wrist pooling: mean over equal blocks
        want = grid.reshape(2, -1, 4, rows // 4, 4, cols // 4).mean((3, 5)).flatten(2).transpose(1, 2)
        assert torch.allclose(bb.wrist_tokens(x), want, atol=1e-6)


def test_train_patch_layout_flag_is_checked_before_any_work(tmp_path, capsys):
    from scripts import load_script
    train = load_script("train.py")
    bb_path = tmp_path / "bb.safetensors"
    Backbone(**BK).save(bb_path)  # a square backbone
    args = ["--backbone", str(bb_path), "--data-dir", str(tmp_path / "data"), "--out", str(tmp_path / "run"),
            "--cache-dir", str(tmp_path / "cache")]
    with pytest.raises(SystemExit, match="has the square patch layout, this run asks for --patch-layout polar"):
        train.check_paths(train.parse_args(args + ["--patch-layout", "polar"]))
    train.check_paths(train.parse_args(args))  # the matching layout passes
    with pytest.raises(SystemExit):
        train.parse_args(args + ["--patch-layout", "hex"])
    assert "hex" in capsys.readouterr().err
    assert not (tmp_path / "data").exists()


def test_defect_cli_polar_layout(capsys):
    """``python3 -m cyclic.defect --layout polar``: the defect computed from the permutation tables
    is zero for every u | n (odd and even), and an order that does not divide n is refused."""
    import json

    from cyclic.defect import main
    main(["--grid", "6", "9", "12", "--order", "3", "--layout", "polar", "--json"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["grid"] for r in rows] == [6, 9, 12]
    assert all(r["max_mismatch"] == 0 and r["delta_max"] == 0 and r["nonzero_pairs"] == "0/9" for r in rows)
    main(["--grid", "8", "--layout", "polar"])
    assert "0/64" in capsys.readouterr().out
    main(["--grid", "8", "--order", "16", "--layout", "polar2", "--json"])  # C_16 on 4 rings x 16 sectors
    r = json.loads(capsys.readouterr().out)
    assert r["layout"] == "polar2" and r["max_mismatch"] == 0 and r["delta_max"] == 0 and r["nonzero_pairs"] == "0/256"
    with pytest.raises(SystemExit):
        main(["--grid", "6", "--order", "4", "--layout", "polar"])
    assert "does not act by a sector shift" in capsys.readouterr().err


def test_reassignment_error_command_measures_the_polar_layout(capsys):
    """``experiments.diagnostics.reassignment_error --schemes polar`` (reduced: C_8, one scene, the
    default 64 pixels, whose 8 x 8 polar grid carries C_8): the polar layout's tokens and chunk are exact on the quarter turns from both sources,
    z_eq too, and the table names the row ``polar``."""
    from scripts import load_script
    main = load_script("experiments/diagnostics/reassignment_error.py").main
    assert main(["--orders", "8", "--schemes", "polar", "--tasks", "pick_place", "--seeds", "0"]) == 0
    import json
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(r["scheme"], r["source"]) for r in rows] == [("polar", "sim"), ("polar", "image")]
    for r in rows:
        assert r["chunk_quarter_max"] <= 1e-5 and r["z_eq_quarter_max"] <= 1e-5 and r["z_al_quarter_max"] <= 1e-5
        assert r["chunk_odd_mean"] > 1e-4


@pytest.mark.parametrize("n,u,layout", [(8, 8, "polar"), (6, 3, "polar"), (6, 6, "polar"), (8, 4, "polar"),
                                         (8, 16, "polar2"), (6, 4, "polar2")])
def test_keypoint_readouts_on_the_polar_layout_exact_on_every_element(n, u, layout):
    """``RegularSpatialKeypoints`` (regular fields -> 2K regular fields) and ``SpatialKeypoints``
    (invariant logits -> K rho_1 vectors) on polar token centres: exact for EVERY g of C_u (u | n),
    odd and even orders, where the square grid is exact only on the quarter turns.  float32, the
    reference precision (the position and rotation buffers are float32)."""
    from cyclic import Rep
    from models.perceptor import RegularSpatialKeypoints, SpatialKeypoints
    torch.manual_seed(n + u)
    reg = RegularSpatialKeypoints(3, 4, u, n, layout)
    inv = SpatialKeypoints(5, 3, n, layout)
    with torch.no_grad():
        for mod in (reg, inv):
            for prm in mod.parameters():
                prm.add_(torch.randn(prm.shape) * 0.5)
    z = torch.randn(2, n * n, 3 * u)
    f = torch.randn(3, n * n, 5)
    with torch.no_grad():
        yr, yi = reg(z), inv(f)
        for g in range(u):
            assert torch.allclose(reg(act_tokens(z, g, u, n, layout=layout)), Rep.regular(u, 8).act(g, yr),
                                  atol=1e-5, rtol=1e-5), g
            assert torch.allclose(inv(rotate_polar_tokens(f, n, u, g, layout=layout)), Rep("3xR1", u).act(g, yi),
                                  atol=1e-5, rtol=1e-5), g
