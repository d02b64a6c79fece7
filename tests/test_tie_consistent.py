"""Tie-consistent token reassignment: C_8 / C_16 EquiVLA exact on every quarter turn.

The paper's tau~ is an independent nearest-neighbour argmin per group element; where two
patch centres are equally near (the 45-degree rotations of a square grid put the diagonal
centres on a Voronoi edge) its winner for h + u/4 is not its winner for h carried by the
exact quarter turn, and frame averaging is inexact even on quarter turns.  The
``"consistent"`` scheme (cyclic.grid module docstring) breaks each tie once per quarter-turn
orbit and carries it by rotation.  These tests prove the composition property on the grid,
check that image rotation commutes with the quarter turns, and measure the end-to-end
equivariance error of random-weight C_8 / C_16 EquiVLA policies on simulator scenes.
"""
import math
import time

import pytest
import torch

from cyclic.grid import (SCHEMES, align_all_tokens, check_scheme, displacement, exact_subgroup,
                         patch_centers, representation_defect, rotate_tokens, token_reassignment)
from cyclic.image import circular_mask, rotate_all, rotate_image

QUARTER_ORDERS = (4, 8, 12, 16)


def _exact_rot90(n, k):
    """The exact permutation of a quarter turn k, from the image itself: token j goes to P[j]."""
    ids = torch.arange(n * n).reshape(n, n)
    moved = torch.rot90(ids, k, dims=(0, 1)).flatten()   # moved[i] = token that lands at i
    P = torch.empty(n * n, dtype=torch.long)
    P[moved] = torch.arange(n * n)
    return P


# ----------------------------------------------------------------------------- the grid
@pytest.mark.parametrize("u", QUARTER_ORDERS)
def test_consistent_composes_with_quarter_turns(u):
    """tau~(h + u/4) = tau~(h) o tau(u/4) = tau(u/4) o tau~(h) for every h, and on the quarter
    turns tau~ is the exact permutation (the one torch.rot90 applies to the patch grid)."""
    q = u // 4
    for n in list(range(1, 11)) + [14, 16]:
        tau = token_reassignment(n, u, "consistent")
        for k in range(4):
            assert torch.equal(tau[k * q], _exact_rot90(n, k)), (n, u, k)
        for h in range(u):
            assert torch.equal(tau[(h + q) % u], tau[h][tau[q]]), (n, u, h)   # right: h then +90
            assert torch.equal(tau[(h + q) % u], tau[q][tau[h]]), (n, u, h)   # left
        # still a nearest-neighbour map: the same displacement as the paper's argmin
        dp, dc = displacement(n, u, "paper"), displacement(n, u, "consistent")
        assert float((dp - dc).abs().max()) < 1e-12
        # and the displacement is the definition's, for the chosen neighbour
        p = patch_centers(n)
        for h in range(u):
            t = 2 * math.pi * h / u
            R = torch.tensor([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]], dtype=torch.float64)
            assert torch.allclose(dc[h], (p[tau[h]] - p @ R.T).norm(dim=1), atol=1e-12)


@pytest.mark.parametrize("u", [2, 3, 5, 6, 10])
def test_consistent_general_orders(u):
    """For any u the scheme commutes with the subgroup the grid carries exactly (C_u cap C_4);
    for u | 4 and odd u it is the paper's table bit for bit."""
    c, s = exact_subgroup(u)
    for n in range(1, 10):
        tau, tp = token_reassignment(n, u, "consistent"), token_reassignment(n, u, "paper")
        for j in range(c):
            k = (j * s) % u
            for h in range(u):
                assert torch.equal(tau[(h + k) % u], tau[h][tau[k]])
                assert torch.equal(tau[(h + k) % u], tau[k][tau[h]])
        if s == u or s == 1:
            assert torch.equal(tau, tp)


def test_paper_scheme_breaks_the_composition_and_is_unchanged():
    """The paper's argmin fails tau~(h + 2) = tau~(h) o tau(2) for C_8 on even grids (the bug);
    its tables are unchanged (checksums of the pre-scheme implementation)."""
    for n in (4, 6, 8, 14, 16):
        tau = token_reassignment(n, 8, "paper")
        bad = sum(int((tau[(h + 2) % 8] != tau[h][tau[2]]).sum()) for h in range(8))
        assert bad > 0, n
    w = lambda t: int((t * torch.arange(1, t.numel() + 1).reshape(t.shape)).sum())
    # computed with the implementation before the scheme option existed
    assert [w(token_reassignment(n, 8, "paper")) for n in (4, 8, 14)] == [61498, 4133878, 119887275]
    assert w(token_reassignment(8, 16, "paper")) == 16525942
    assert w(token_reassignment(7, 12, "paper")) == 4153632
    assert token_reassignment(8, 8).equal(token_reassignment(8, 8, "consistent"))   # the default


@pytest.mark.parametrize("n", [14, 16, 24, 32])
def test_consistent_defect_table(n):
    """Beside Table tab:defect_values: same delta_max and max m, but every pair with a quarter
    turn composes exactly (nonzero pairs 16/64 = only 45-degree x 45-degree)."""
    rp, rc = representation_defect(n, 8, "paper"), representation_defect(n, 8, "consistent")
    assert abs(rp.delta_max - rc.delta_max) < 1e-12 and rp.max_mismatch == rc.max_mismatch
    assert rc.nonzero_pairs == 16 and rp.nonzero_pairs > 16
    m = rc.mismatch
    assert int(m[0::2].sum()) == 0 and int(m[:, 0::2].sum()) == 0
    assert all(r["exact_subgroup_m"] == 0 for r in rc.per_element())
    assert any(r["exact_subgroup_m"] > 0 for r in rp.per_element())


def test_scheme_argument_checked():
    assert check_scheme("paper") == "paper" and set(SCHEMES) == {"paper", "consistent", "bilinear"}
    for bad in ("Paper", None, 1):
        with pytest.raises(ValueError, match="reassignment scheme must be one of"):
            token_reassignment(4, 8, bad)
    with pytest.raises(ValueError, match="reassignment scheme"):
        align_all_tokens(torch.zeros(8, 16, 1), 4, 8, scheme="nearest")


def test_rotate_tokens_schemes_agree_on_quarter_turns():
    x = torch.randn(2, 64, 3)
    for u in (8, 16):
        for g in range(0, u, u // 4):
            assert torch.equal(rotate_tokens(x, 8, u, g, scheme="paper"), rotate_tokens(x, 8, u, g))


# ----------------------------------------------------------------------------- images
@pytest.mark.parametrize("u", [8, 12, 16])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.uint8])
@pytest.mark.parametrize("H", [31, 32])
def test_image_rotation_commutes_with_quarter_turns(u, dtype, H):
    """rotate(x, h + u/4) == rot90(rotate(x, h)) bit exactly (every h, mask or not), the mask is
    rot90-invariant, and resampling a rot90-rotated input agrees to float round-off."""
    torch.manual_seed(0)
    x = (torch.rand(2, 3, H, H, dtype=torch.float64) * 255).to(dtype)
    q = u // 4
    m = circular_mask(H, dtype=dtype)
    assert torch.equal(torch.rot90(m, 1, dims=(-2, -1)), m)
    for mask in (False, True):
        ys = rotate_all(x, u, mask=mask)
        for h in range(u):
            y = rotate_image(x, h, u, mask=mask)
            assert torch.equal(ys[:, h], y)
            assert torch.equal(rotate_image(x, h + q, u, mask=mask), torch.rot90(y, 1, dims=(-2, -1)))
        if dtype.is_floating_point:
            yr = rotate_all(torch.rot90(x, 1, dims=(-2, -1)), u, mask=mask)
            tol = 1e-5 * 255 if dtype == torch.float32 else 1e-12 * 255
            for h in range(u):
                assert float((yr[:, h] - ys[:, (h + q) % u]).abs().max()) <= tol


# ----------------------------------------------------------------------------- frame averaging
def _vit(dtype):
    from models.backbone import TinyViT
    torch.manual_seed(0)
    return TinyViT(image_size=32, patch=4, dim=8, depth=1, heads=2).to(dtype).eval()


def _fa_errors(u, scheme, dtype):
    from models.perceptor import act_tokens, frame_average
    vit = _vit(dtype)
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(1)).to(dtype)
    with torch.no_grad():
        z, _ = frame_average(vit, x, u, scheme=scheme)
        errs = []
        for g in range(0, u, u // 4):
            z2, _ = frame_average(vit, torch.rot90(x, g // (u // 4), dims=(-2, -1)), u, scheme=scheme)
            errs.append(float((z2 - act_tokens(z, g, u, 8)).abs().max() / z.abs().max()))
    return errs


@pytest.mark.parametrize("u", [8, 16])
def test_frame_average_exact_on_quarter_turns(u):
    """z_eq(g.x) = A(g) z_eq(x) on every quarter turn: float32 round-off with the consistent
    scheme (float64: ~1e-15), a visible error with the paper's."""
    e32 = _fa_errors(u, "consistent", torch.float32)
    e64 = _fa_errors(u, "consistent", torch.float64)
    ep = _fa_errors(u, "paper", torch.float32)
    print(f"C_{u} frame averaging, max rel error at 0/90/180/270 deg: consistent f32 "
          f"{[f'{e:.1e}' for e in e32]}, f64 {[f'{e:.1e}' for e in e64]}; paper f32 {[f'{e:.1e}' for e in ep]}")
    assert max(e32) <= 1e-5 and max(e64) <= 1e-12
    assert max(ep[1:]) > 1e-3


# ----------------------------------------------------------------------------- end to end
BK = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)


def _policy(u, **kw):
    from models.policy import build_policy
    torch.manual_seed(0)
    p = build_policy("equivla", u, fields=4, depth=1, heads=2, horizon=4, n_action_steps=4, backbone_kwargs=BK, **kw)
    p.fit_normalizer(torch.randn(200, 6) * 0.3, torch.randn(200, p.action_dim) * 0.1)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # random weights everywhere (un-zeroes adaLN / psi_inv inits too)
        for mod, std in ((p.actor, 0.1), (p.perceptor, 0.1)):
            for prm in mod.parameters():
                prm.add_(torch.randn(prm.shape, generator=g) * std)
    return p.eval()


def _scenes():
    """Rendered simulator observations (32 x 32, two tasks, two seeds), batched."""
    from scenes import rendered_scenes
    return rendered_scenes((("pick_place", 3), ("stack", 5)))


def chunk_errors(policy, obs, elements, scheme=None, monkeypatch=None):
    """Max relative error ``max |a(g.o) - rho(g) a(o)| / max |a(o)|`` of the action chunk per g,
    the observation rotated by the policy's exact operator (``rotate_observation``: rot90 of the
    rendered top image for quarter turns, the state by its representation), the same noise
    rotated.  ``scheme`` forces frame averaging's tie-breaking (else the policy's own)."""
    import models.policy as mp
    from models.perceptor import frame_average
    if scheme is not None:
        monkeypatch.setattr(mp, "frame_average", lambda *a, **k: frame_average(*a, **{**k, "scheme": scheme}))
    B = obs["state"].shape[0]
    noise = torch.randn(B, *policy.chunk_shape, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a0 = policy.predict_action_chunk(obs, noise=noise)
        out = {}
        for g in elements:
            ag = policy.predict_action_chunk(policy.rotate_observation(obs, g), noise=policy.rotate_actions(noise, g))
            target = policy.rotate_actions(a0, g)
            out[g] = float((ag - target).abs().max() / target.abs().max())
    if scheme is not None:
        monkeypatch.undo()
    return out


@pytest.mark.parametrize("u", [8, 16])
def test_equivla_exact_on_every_quarter_turn_end_to_end(u, monkeypatch):
    """Random-weight C_8 / C_16 EquiVLA on rendered simulator scenes: the action chunk of the
    rotated scene is the rotated chunk to float32 round-off (<= 1e-5 relative) on every quarter
    turn; the paper's tie-breaking is not (the bug this fixes); the 45-degree coset is reported."""
    t0 = time.perf_counter()
    p, obs = _policy(u), _scenes()
    q = u // 4
    quarter = list(range(q, u, q))
    odd = [1, q + 1] if q > 1 else []
    ec = chunk_errors(p, obs, quarter + odd)                       # the default: consistent
    ep = chunk_errors(p, obs, quarter + odd, "paper", monkeypatch)
    print(f"C_{u} EquiVLA end-to-end max rel chunk error per element (deg: consistent / paper): " + ", ".join(
        f"{360 * g / u:g}: {ec[g]:.1e} / {ep[g]:.1e}" for g in quarter + odd) + f" [{time.perf_counter() - t0:.1f}s]")
    assert max(ec[g] for g in quarter) <= 1e-5, ec
    assert max(ep[g] for g in quarter) > 1e-5, ep                # the paper's ties: inexact on 90 deg
    assert all(ec[g] > 1e-4 for g in odd)                         # the 45-degree coset stays approximate


# ----------------------------------------------------------------------------- CLI
def test_defect_cli_schemes(capsys):
    """--scheme paper (the default) keeps the paper's output; consistent / all add the new tables
    (all: every scheme, tests/test_bilinear_reassignment.py checks the bilinear one) and the
    per-element defect."""
    import json

    from cyclic.defect import main
    main(["--grid", "14", "16"])
    default = capsys.readouterr().out
    main(["--grid", "14", "16", "--scheme", "paper"])
    assert capsys.readouterr().out == default and "38/64" in default and "ties" not in default
    main(["--grid", "14", "16", "--scheme", "all"])
    out = capsys.readouterr().out
    assert "paper ties" in out and "consistent ties" in out and out.count("per element g") == 6
    assert "38/64" in out and "16/64" in out
    main(["--grid", "16", "--scheme", "all", "--json"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["scheme"] for r in rows] == ["paper", "consistent", "bilinear"]
    assert [r["nonzero_pairs"] for r in rows] == ["34/64", "16/64", "16/64"]
    pe = {r["scheme"]: r["per_element"] for r in rows}
    assert [e["max_m_right"] for e in pe["consistent"]][0::2] == [0, 0, 0, 0]
    assert [e["max_m_right"] for e in pe["paper"]][2::2] == [2, 2, 2]
