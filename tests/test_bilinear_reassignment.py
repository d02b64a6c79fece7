"""The bilinear token resampling (issue 21): T(h) interpolates tokens between patch centres.

``scheme="bilinear"`` (cyclic.grid module docstring) replaces the nearest-neighbour index table
tau~(h) by the matrix ``T(h)[i, j] = L(p_j - clamp(R_h p_i))`` (bilinear tent kernel L).  These
tests check, against formulas written out here and the exact quarter-turn permutations of
``torch.rot90``: the rows are that kernel; on the quarter turns T is the exact permutation and
it commutes with them for every element and every group order; the apply functions are the
matrices; a smooth token field is rotated to second order (nearest neighbour: first order);
frame averaging and a random-weight C_8 / C_16 EquiVLA stay exact on every quarter turn end to
end; the defect, the CLI, the policy config, the exported program, the measurement command
(experiments.diagnostics.reassignment_error) and the walkthrough subsection.
"""
import doctest
import json
import math
import re

import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

from cyclic.grid import (DEFECT_TOL, PERMUTATION_SCHEMES, SCHEMES, align_all_tokens, align_tokens, displacement,
                         exact_subgroup, max_displacement, patch_centers, representation_defect, rotate_tokens,
                         token_reassignment, token_resampling)
from scripts import ROOT, load_script
from test_tie_consistent import _exact_rot90, _fa_errors, _policy, _scenes, chunk_errors

ORDERS = (2, 3, 4, 5, 6, 8, 12, 16)
GRIDS = tuple(range(1, 10)) + (14, 16)
SETTINGS = dict(deadline=None, derandomize=True, database=None, print_blob=False, max_examples=40,
                suppress_health_check=[HealthCheck.too_slow])


def _quarter_elements(u):
    c, s = exact_subgroup(u)
    return [(j * s, j * 4 // c) for j in range(c)]   # (element, number of quarter turns)


def _perm_matrix(P):
    """The matrix of the exact quarter turn P = tau(k) (token j goes to P[j]) in T's convention
    (``align(x) = T @ x``): row i has its 1 at column P[i]."""
    M = torch.zeros(P.numel(), P.numel(), dtype=torch.float64)
    M[torch.arange(P.numel()), P] = 1.0
    return M


def _tent_rows(n, u, h):
    """T(h) from its definition, written out independently: clamp R_h p_i to the hull, then
    ``L(p_j - c_i) = max(0, 1 - |dx|) max(0, 1 - |dy|)`` for every j."""
    p = patch_centers(n)
    t = 2 * math.pi * h / u
    R = torch.tensor([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]], dtype=torch.float64)
    half = (n - 1) / 2
    c = (p @ R.T).clamp(-half, half)                              # (N, 2)
    d = p[None, :, :] - c[:, None, :]                             # (N, N, 2)
    return (1 - d[..., 0].abs()).clamp_min(0) * (1 - d[..., 1].abs()).clamp_min(0)


# ----------------------------------------------------------------------------- the operator
@pytest.mark.parametrize("u", ORDERS)
def test_rows_are_the_bilinear_kernel(u):
    """Every row is the tent kernel around the clamped rotated centre (to 1e-12; bit-exactness on
    the quarter turns is the next test), non-negative, sums to 1, has at most 4 non-zeros, and its
    centroid is the clamped centre (the displacement reported is that centroid's distance)."""
    for n in GRIDS:
        T = token_resampling(n, u, "bilinear")
        p = patch_centers(n)
        half = (n - 1) / 2
        for h in range(u):
            assert torch.allclose(T[h], _tent_rows(n, u, h), atol=1e-12, rtol=0), (n, u, h)
            assert (T[h] >= 0).all() and (T[h].count_nonzero(dim=1) <= 4).all()
            assert torch.allclose(T[h].sum(1), torch.ones(n * n, dtype=torch.float64), atol=1e-14)
            t = 2 * math.pi * h / u
            q = p @ torch.tensor([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]], dtype=torch.float64).T
            assert torch.allclose(T[h] @ p, q.clamp(-half, half), atol=1e-12)
            assert torch.allclose(displacement(n, u, "bilinear")[h], (q.clamp(-half, half) - q).norm(dim=1),
                                  atol=1e-12)


@pytest.mark.parametrize("u", ORDERS)
def test_exact_on_and_commutes_with_the_quarter_turns(u):
    """On C_u cap C_4 T is the exact permutation (the one torch.rot90 applies to the patch grid,
    bit for bit), and T(h + k) = P(k) T(h) = T(h) P(k) bit for bit for every h and quarter turn k;
    for u odd only the identity is exact (T(0) = I)."""
    for n in GRIDS:
        T = token_resampling(n, u, "bilinear")
        for k, turns in _quarter_elements(u):
            P = _exact_rot90(n, turns)
            assert torch.equal(T[k], _perm_matrix(P)), (n, u, k)
            for h in range(u):   # P(k) T(h) = T(h)[P] and T(h) P(k) = T(h)[:, P^-1]: exact products
                assert torch.equal(T[(h + k) % u], T[h][P]), (n, u, h, k)
                assert torch.equal(T[(h + k) % u], T[h][:, torch.argsort(P)]), (n, u, h, k)
        assert torch.equal(T[0], torch.eye(n * n, dtype=torch.float64))


def test_agrees_with_nearest_where_the_grid_is_exact():
    """For u | 4 every scheme is the same exact permutation; for u = 8 the bilinear and nearest
    matrices differ exactly on the 45-degree coset."""
    for n in (1, 2, 5, 8):
        for u in (1, 2, 4):
            assert torch.equal(token_resampling(n, u, "bilinear"), token_resampling(n, u, "consistent"))
    Tb, Tc = token_resampling(8, 8, "bilinear"), token_resampling(8, 8, "consistent")
    assert [bool(torch.equal(Tb[h], Tc[h])) for h in range(8)] == [True, False] * 4
    for s in PERMUTATION_SCHEMES:   # token_resampling of a permutation scheme is its index table
        tau = token_reassignment(6, 8, s)
        assert torch.equal(token_resampling(6, 8, s).argmax(-1), tau)


# ----------------------------------------------------------------------------- apply side
leads = st.lists(st.integers(1, 3), min_size=0, max_size=2).map(tuple)


@settings(**SETTINGS)
@given(u=st.sampled_from(ORDERS), n=st.sampled_from((1, 2, 3, 4, 5, 8)), lead=leads, D=st.integers(1, 3),
       trail=st.integers(0, 1), dtype=st.sampled_from((torch.float32, torch.float64)), seed=st.integers(0, 99))
def test_apply_functions_are_the_matrices(u, n, lead, D, trail, dtype, seed):
    """align_tokens / rotate_tokens / align_all_tokens (random leading shapes, token axis not
    always second to last) apply T(h) / T(-g) / T(h) per copy: equal to the dense matmul."""
    g = torch.Generator().manual_seed(seed)
    N = n * n
    T = token_resampling(n, u, "bilinear").to(dtype)
    tol = dict(atol=1e-5, rtol=1e-5) if dtype == torch.float32 else dict(atol=1e-12, rtol=1e-12)
    x = torch.randn(*lead, N, D, *([2] * trail), generator=g, dtype=torch.float64).to(dtype)
    dim = -2 - trail
    xm = x.movedim(dim, -1)                                   # (..., N) with the token axis last
    for h in range(u):
        want = (xm @ T[h].T).movedim(-1, dim)
        assert torch.allclose(align_tokens(x, n, u, h, dim=dim, scheme="bilinear"), want, **tol)
        want_rot = (xm @ T[(-h) % u].T).movedim(-1, dim)
        assert torch.allclose(rotate_tokens(x, n, u, h, dim=dim, scheme="bilinear"), want_rot, **tol)
    xs = torch.randn(*lead, u, N, D, generator=g, dtype=torch.float64).to(dtype)
    out = align_all_tokens(xs, n, u, scheme="bilinear")
    assert out.shape == xs.shape and out.dtype == dtype
    assert torch.allclose(out, torch.einsum("hij,...hjd->...hid", T, xs), **tol)
    for h in range(u):   # the batched and the single-copy paths: the same arithmetic
        assert torch.equal(out[..., h, :, :], align_tokens(xs[..., h, :, :], n, u, h, scheme="bilinear"))


@settings(**SETTINGS)
@given(u=st.sampled_from((4, 8, 12, 16)), n=st.sampled_from((2, 3, 6, 8)), lead=leads,
       dtype=st.sampled_from((torch.float32, torch.float64)), seed=st.integers(0, 99))
def test_quarter_turn_commutes_on_tokens_bit_exactly(u, n, lead, dtype, seed):
    """For float tokens: aligning copy h + k equals aligning copy h of the quarter-turned tokens,
    bit for bit (rows mapped onto each other by a quarter turn are computed identically), and
    rotating by a quarter turn is the exact permutation."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*lead, n * n, 3, generator=g, dtype=torch.float64).to(dtype)
    q = u // 4
    for turns in range(4):
        k = turns * q
        xk = x.index_select(-2, torch.argsort(_exact_rot90(n, turns)))   # tokens of the quarter-turned image
        assert torch.equal(rotate_tokens(x, n, u, k, scheme="bilinear"), xk)
        for h in range(u):
            lhs = align_tokens(xk, n, u, (h + k) % u, scheme="bilinear")
            assert torch.equal(lhs, align_tokens(x, n, u, h, scheme="bilinear")), (u, n, h, k)


def test_smooth_field_is_rotated_to_second_order():
    """A smooth analytic field sampled at the patch centres (domain [-1, 1]^2): T(h) gives its
    values at R_h p_i with an error O(spacing^2) -- smaller than nearest neighbour's, which is
    O(spacing) -- and a linear field exactly, at every non-quarter element of C_8 and C_16 and
    every grid, on the tokens whose rotated centre lies inside the grid (through align_tokens,
    the 4-neighbour apply path)."""
    def field(q):
        return torch.sin(1.7 * q[:, 0] + 0.3) * torch.cos(1.1 * q[:, 1] - 0.4) + 0.5 * q[:, 0] * q[:, 1]

    for u in (8, 16):
        errs = {}
        for n in (8, 16, 32):
            p = patch_centers(n) / (n / 2)
            f, lin_f = field(p)[:, None], (2 * p[:, 0] - 3 * p[:, 1] + 1)[:, None]
            for h in range(u):
                if (4 * h) % u == 0:
                    continue
                t = 2 * math.pi * h / u
                q = p @ torch.tensor([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]],
                                     dtype=torch.float64).T
                inside = q.abs().max(dim=1).values <= p.max() + 1e-12
                eb = float((align_tokens(f, n, u, h, scheme="bilinear")[:, 0] - field(q))[inside].abs().max())
                en = float((align_tokens(f, n, u, h, scheme="consistent")[:, 0] - field(q))[inside].abs().max())
                lin = align_tokens(lin_f, n, u, h, scheme="bilinear")[:, 0] - (2 * q[:, 0] - 3 * q[:, 1] + 1)
                assert float(lin[inside].abs().max()) < 1e-12
                assert eb < en, (u, n, h, eb, en)
                errs[n, h] = (eb, en)
        for h in {h for _, h in errs}:
            for n in (8, 16):   # halving the spacing: bilinear error / 4 (here > 3), nearest / 2 (here < 3)
                rb = errs[n, h][0] / errs[2 * n, h][0]
                rn = errs[n, h][1] / errs[2 * n, h][1]
                assert rb > 3.0 and rn < 3.0, (u, n, h, rb, rn)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="token_resampling"):
        token_reassignment(8, 8, "bilinear")
    with pytest.raises(ValueError, match="floating-point"):
        rotate_tokens(torch.arange(64).reshape(64, 1), 8, 8, 1, scheme="bilinear")
    with pytest.raises(ValueError, match="floating-point"):
        align_all_tokens(torch.zeros(8, 64, 1, dtype=torch.long), 8, 8, scheme="bilinear")
    with pytest.raises(ValueError, match="reassignment scheme must be one of"):
        token_resampling(8, 8, "bicubic")
    with pytest.raises(ValueError, match="group order"):
        token_resampling(8, 0, "bilinear")
    with pytest.raises(ValueError, match="expected u = 8 group elements"):
        align_all_tokens(torch.zeros(4, 64, 1), 8, 8, scheme="bilinear")
    with pytest.raises(ValueError, match="expected N = n\\*n = 64 tokens"):
        align_tokens(torch.zeros(49, 1), 8, 8, 1, scheme="bilinear")
    assert SCHEMES == PERMUTATION_SCHEMES + ("bilinear",)


# ----------------------------------------------------------------------------- defect and CLI
@pytest.mark.parametrize("u", (3, 6, 8, 16))
def test_defect_of_the_resampling(u):
    """D(g, h) = T(h) T(g) - T(g + h) (dense, here) matches the report; it vanishes on every pair
    with a quarter turn and not elsewhere on the 45-degree coset; for the permutation schemes the
    relative figure is sqrt(2 m / N)."""
    n = 6
    T = token_resampling(n, u, "bilinear")
    r = representation_defect(n, u, "bilinear")
    K = {k for k, _ in _quarter_elements(u)}
    for g in range(u):
        for h in range(u):
            D = T[h] @ T[g] - T[(g + h) % u]
            assert math.isclose(float(r.fro[g, h]), float(torch.linalg.norm(D)), abs_tol=1e-12)
            assert math.isclose(float(r.rel_fro[g, h]), float(torch.linalg.norm(D) / torch.linalg.norm(T[(g + h) % u])),
                                abs_tol=1e-12)
            assert int(r.mismatch[g, h]) == int((D.abs() > DEFECT_TOL).any(dim=1).sum())
            if g in K or h in K:
                assert float(r.fro[g, h]) == 0.0
    assert all(e["exact_subgroup_m"] == 0 for e in r.per_element())
    assert r.delta_max == max_displacement(n, u, "bilinear")
    rc = representation_defect(n, u, "consistent")
    assert torch.allclose(rc.rel_fro, torch.sqrt(2.0 * rc.mismatch.double() / n ** 2))
    if u == 8:   # smaller than nearest neighbour's on the 45 x 45-degree pairs, but not zero
        assert 0 < r.max_rel_fro < rc.max_rel_fro


def test_defect_cli_prints_every_scheme(capsys):
    from cyclic.defect import main
    main(["--grid", "8", "--scheme", "all"])
    out = capsys.readouterr().out
    assert out.count("per element g") == 3 and "bilinear token resampling" in out and "bilinear resampling" in out
    assert "consistent ties" in out and "paper ties" in out
    main(["--grid", "8", "16", "--scheme", "bilinear", "--per-element", "--json"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["scheme"] for r in rows] == ["bilinear", "bilinear"] and [r["grid"] for r in rows] == [8, 16]
    for r in rows:
        assert r["nonzero_pairs"] == "16/64" and 0 < r["max_rel_fro"] < 1
        pe = r["per_element"]
        assert [e["max_rel_fro_right"] == 0 for e in pe] == [True, False] * 4
        assert all(e["exact_subgroup_m"] == 0 for e in pe)


# ----------------------------------------------------------------------------- end to end
@pytest.mark.parametrize("u", [8, 16])
def test_frame_average_exact_on_quarter_turns(u):
    """z_eq(g.x) = A(g) z_eq(x) with the bilinear scheme on every quarter turn: float32 round-off
    (<= 1e-5 relative), float64 <= 1e-12."""
    e32, e64 = _fa_errors(u, "bilinear", torch.float32), _fa_errors(u, "bilinear", torch.float64)
    assert max(e32) <= 1e-5 and max(e64) <= 1e-12, (e32, e64)


def test_frame_average_subset_matches_the_full_average():
    """Stochastic frame averaging with the bilinear scheme: the sampled slots of z_eq are those of
    the full frame average; z_inv is the mean of the sampled copies."""
    from models.backbone import TinyViT
    from models.perceptor import frame_average
    torch.manual_seed(0)
    vit = TinyViT(image_size=32, patch=4, dim=8, depth=1, heads=2).eval()
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    elems = [0, 3, 5]
    with torch.no_grad():
        z, _ = frame_average(vit, x, 8, scheme="bilinear")
        zs, _ = frame_average(vit, x, 8, subset=elems, scheme="bilinear")
    slots = [(-h) % 8 for h in elems]
    a, b = z.unflatten(-1, (-1, 8))[..., slots], zs.unflatten(-1, (-1, 8))[..., slots]
    assert torch.allclose(a, b, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("u", [8, 16])
def test_equivla_bilinear_exact_on_every_quarter_turn_end_to_end(u):
    """A random-weight C_8 / C_16 EquiVLA with ``reassignment="bilinear"`` (the config path) on
    rendered simulator scenes: the chunk of the rotated scene is the rotated chunk to float32
    round-off (<= 1e-5 relative) on every quarter turn; the other elements stay approximate."""
    p, obs = _policy(u, reassignment="bilinear"), _scenes()
    assert p.config.reassignment == "bilinear"
    q = u // 4
    quarter, odd = list(range(q, u, q)), [1, q + 1]
    e = chunk_errors(p, obs, quarter + odd)
    print(f"C_{u} EquiVLA (bilinear) max rel chunk error per element: "
          + ", ".join(f"{360 * g / u:g} deg: {e[g]:.1e}" for g in quarter + odd))
    assert max(e[g] for g in quarter) <= 1e-5, e
    assert all(e[g] > 1e-4 for g in odd), e


def test_policy_config_threads_the_scheme(tmp_path):
    """``PolicyConfig.reassignment`` accepts every scheme (the default stays "consistent"), refuses
    others by name, reaches frame averaging, and survives save_pretrained / from_pretrained --
    as the older schemes do."""
    from models.policy import PolicyConfig, from_pretrained
    assert PolicyConfig().reassignment == "consistent"
    with pytest.raises(ValueError, match="reassignment='nearest' is not allowed: expected one of "
                                         "'consistent', 'paper', 'bilinear'"):
        PolicyConfig(reassignment="nearest")
    obs = _scenes()
    feats = {}
    for scheme in ("paper", "bilinear"):
        p = _policy(8, reassignment=scheme)
        p.save_pretrained(tmp_path / scheme)
        back = from_pretrained(tmp_path / scheme)
        assert back.config.reassignment == scheme
        feats[scheme] = back.encode_frames(obs["top"], obs["wrist"])["z_eq"]
        assert torch.equal(feats[scheme], p.encode_frames(obs["top"], obs["wrist"])["z_eq"])
    # the same weights, different resampling of the 45-degree copies only
    zp, zb = feats["paper"].unflatten(-1, (-1, 8)), feats["bilinear"].unflatten(-1, (-1, 8))
    assert torch.equal(zp[..., 0], zb[..., 0]) and not torch.allclose(zp[..., 1], zb[..., 1])


def test_exported_program_with_bilinear_matches_the_policy():
    """torch.export of a bilinear EquiVLA (the 4-neighbour tables are warmed before tracing): the
    program's chunk is the eager policy's."""
    from models.export import export_policy, run_program
    p, obs = _policy(8, reassignment="bilinear"), _scenes()
    B = obs["state"].shape[0]
    noise = torch.randn(B, *p.chunk_shape, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        want = p.predict_action_chunk(obs, noise=noise)
    got = run_program(export_policy(p, batch=B), p, obs, noise)
    assert torch.allclose(got, want, atol=1e-6, rtol=1e-6)


# ----------------------------------------------------------------------------- walkthrough
def test_walkthrough_bilinear_section_runs():
    """The walkthrough's subsection on the bilinear resampling is self-contained and its
    examples pass (the whole file also runs under ``--doctest-glob``)."""
    text = (ROOT / "docs" / "walkthrough.md").read_text()
    m = re.search(r"^### Bilinear resampling between patch centres\n(.*?)^## ", text, re.S | re.M)
    assert m, "docs/walkthrough.md lost its bilinear subsection"
    test = doctest.DocTestParser().get_doctest(m.group(1), {}, "walkthrough-bilinear", "docs/walkthrough.md",
                                               text[:m.start()].count("\n"))
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    runner.run(test)
    res = runner.summarize(verbose=False)
    assert res.attempted >= 10 and res.failed == 0, res


# ----------------------------------------------------------------------------- the measurement
def test_reassignment_error_command_runs(capsys, tmp_path):
    """experiments.diagnostics.reassignment_error (reduced: C_8, one scene, 32 pixels, the bilinear
    scheme) prints one JSON object per source; exact on the quarter turns (the simulator renders
    a quarter-turned scene as the rot90 of its image), approximate elsewhere."""
    main = load_script("experiments/diagnostics/reassignment_error.py").main
    assert main(["--orders", "8", "--schemes", "bilinear", "--tasks", "pick_place", "--seeds", "0",
                 "--image-size", "32"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(r["scheme"], r["source"]) for r in rows] == [("bilinear", "sim"), ("bilinear", "image")]
    for r in rows:
        assert r["order"] == 8 and r["scenes"] == 1 and len(r["chunk"]) == 8 and r["chunk"][0] == 0.0
        assert r["backbone"] == "random" and r["weight_seed"] == 0
        assert r["chunk_quarter_max"] <= 1e-5 and r["z_eq_quarter_max"] <= 1e-5
        assert r["chunk_odd_mean"] > 1e-4 and r["z_inv_odd_mean"] > 0
    saved = tmp_path / "out.jsonl"
    saved.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main(["--table", str(saved)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert len(table) == 3 and table[2].startswith("| C_8 | random | 0 | bilinear | ")
    assert f"{rows[0]['chunk'][1]:.3f} / {rows[1]['chunk'][1]:.3f}" in table[2]
