"""Tests for cyclic.grid (patch-grid geometry, tau~, defect) and the cyclic.defect CLI."""
import json
import math
import os
import subprocess
import sys

import pytest
import torch
from hypothesis import given, settings, strategies as st

from cyclic.grid import (
    align_all_tokens, align_tokens, check_grid, representation_defect, displacement, grid_from_tokens,
    max_displacement, patch_centers, rotate_tokens, token_reassignment,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Published values of Table tab:defect_values (EquiVLA appendix), C_8, unit spacing:
# n: (N, delta_max, max m, m/N in %, ||D||_F, non-zero pairs)
PAPER_TABLE = {
    14: (196, 2.74, 68, 34.7, 11.66, "38/64"),
    16: (256, 3.15, 80, 31.2, 12.65, "34/64"),
    24: (576, 4.79, 176, 30.6, 18.76, "38/64"),
    32: (1024, 6.44, 328, 32.0, 25.61, "38/64"),
}


# ----------------------------------------------------------------------------- geometry
def test_patch_centers_layout():
    p = patch_centers(3)
    assert p.shape == (9, 2) and p.dtype == torch.float64
    assert p[0].tolist() == [-1.0, 1.0]      # token 0: top-left, y up
    assert p[2].tolist() == [1.0, 1.0]       # token 2: top-right
    assert p[6].tolist() == [-1.0, -1.0]     # token 6: bottom-left
    assert p[4].tolist() == [0.0, 0.0]
    assert torch.allclose(patch_centers(4).mean(0), torch.zeros(2, dtype=torch.float64))


def test_reassignment_doc_example_and_direction():
    # +90 deg CCW: top-left -> bottom-left, top-right -> top-left, ...
    assert token_reassignment(2, 4)[1].tolist() == [2, 0, 3, 1]
    assert token_reassignment(2, 4)[0].tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7])
@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_rotate_tokens_matches_rot90_sign(n, k):
    """One pixel per patch: rotating the token sequence == torch.rot90 of the image (k=1 is +90 CCW)."""
    img = torch.arange(n * n, dtype=torch.float64).reshape(n, n)
    expected = torch.rot90(img, k, dims=(-2, -1)).reshape(n * n, 1)
    assert torch.equal(rotate_tokens(img.reshape(n * n, 1), n, 4, k), expected)
    # the same rotation as an element of C_8 (k quarter turns = 2k eighths)
    assert torch.equal(rotate_tokens(img.reshape(n * n, 1), n, 8, 2 * k), expected)


@pytest.mark.parametrize("u", [1, 2, 4])
@pytest.mark.parametrize("n", range(1, 13))
def test_exact_cases_zero_defect_and_homomorphism(n, u):
    """Prop. exact_cases (a): for u | 4, tau is a permutation-valued homomorphism, delta = 0, Delta = 0."""
    tau = token_reassignment(n, u)
    N = n * n
    assert tau.shape == (u, N) and tau.dtype == torch.long
    ar = torch.arange(N)
    for h in range(u):
        assert torch.equal(tau[h].sort().values, ar)
    for g in range(u):
        for h in range(u):
            assert torch.equal(tau[g][tau[h]], tau[(g + h) % u])
    assert float(displacement(n, u).abs().max()) == 0.0
    r = representation_defect(n, u)
    assert r.max_mismatch == 0 and r.nonzero_pairs == 0 and r.defect_fro == 0.0
    assert r.total_pairs == u * u and r.tokens == N and r.delta_max == 0.0


@pytest.mark.parametrize("n", sorted(PAPER_TABLE))
def test_paper_defect_table(n):
    """Reproduce Table tab:defect_values (hard-coded published values, rounded as printed)."""
    N, dmax, mmax, pct, fro, nz = PAPER_TABLE[n]
    r = representation_defect(n, 8, "paper")  # the paper's scheme reproduces its table
    assert (r.grid, r.order, r.tokens) == (n, 8, N)
    assert abs(r.delta_max - dmax) <= 0.005 + 1e-12
    assert r.max_mismatch == mmax
    assert abs(100 * r.mismatch_fraction - pct) <= 0.05 + 1e-9
    assert abs(r.defect_fro - fro) <= 0.005 + 1e-12
    assert f"{r.nonzero_pairs}/{r.total_pairs}" == nz
    assert r.as_dict()["nonzero_pairs"] == nz
    assert math.isclose(r.defect_fro, math.sqrt(2 * r.max_mismatch))
    assert abs(max_displacement(n, 8) - r.delta_max) == 0.0
    # per-pair info is consistent (Prop. exact_cases (d))
    assert r.mismatch.shape == (8, 8) and torch.allclose(r.fro, torch.sqrt(2.0 * r.mismatch.double()))
    g, h = r.worst_pair
    assert int(r.mismatch[g, h]) == mmax


@pytest.mark.parametrize("n", [5, 6, 14, 16])
def test_c8_coset_structure(n):
    """Prop. exact_cases (b, c) and the table caption: all C_4 x C_4 pairs have m = 0."""
    r = representation_defect(n, 8)
    m = r.mismatch
    even = torch.arange(0, 8, 2)
    assert int(m[even][:, even].abs().sum()) == 0
    assert int(m[0].sum()) == 0 and int(m[:, 0].sum()) == 0         # identity composes exactly
    d = displacement(n, 8)
    assert float(d[even].abs().max()) == 0.0                         # delta_h = 0 on C_4
    assert r.max_mismatch > 0 and r.max_mismatch <= r.tokens


@pytest.mark.parametrize("n,u", [(6, 8), (9, 8), (14, 8), (7, 3), (8, 6), (10, 16)])
def test_displacement_defect_connection(n, u):
    """Prop. exact_cases (e): a mismatch at i needs delta_h(i) + delta_g(tau_h(i)) + delta_gh(i) >= p = 1."""
    tau, d = token_reassignment(n, u), displacement(n, u)
    m = representation_defect(n, u).mismatch
    e = torch.arange(u)
    gh = (e[:, None] + e[None, :]) % u
    bound = d[None, :, :] + d[:, tau] + d[gh]          # (g, h, i): delta_h(i) + delta_g(tau_h(i)) + delta_gh(i)
    allowed = (bound >= 1 - 1e-9).sum(-1)
    assert bool((m <= allowed).all())
    # and the displacement is what the definition says
    p = patch_centers(n)
    for h in range(u):
        t = 2 * math.pi * h / u
        q = p @ torch.tensor([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]], dtype=torch.float64)
        dist = torch.cdist(q, p)
        assert torch.allclose(d[h], (p[tau[h]] - q).norm(dim=-1), atol=1e-12)
        assert torch.allclose(d[h], dist.min(dim=1).values, atol=1e-6)   # cdist is matmul-based, ~1e-7


def test_reassignment_is_cached_but_safe():
    a = token_reassignment(6, 8)
    a.zero_()
    b = token_reassignment(6, 8)
    assert int(b.max()) > 0
    d = displacement(6, 8)
    d.fill_(-1)
    assert float(displacement(6, 8).min()) >= 0
    p = patch_centers(3)
    p.zero_()
    assert patch_centers(3)[0].tolist() == [-1.0, 1.0]


# ----------------------------------------------------------------------------- apply side
@pytest.mark.parametrize("n", [1, 2, 3, 6])
@pytest.mark.parametrize("u", [1, 2, 4])
def test_rotate_is_pushforward_and_action(n, u):
    torch.manual_seed(0)
    x = torch.randn(2, n * n, 5)
    tau = token_reassignment(n, u)
    for g in range(u):
        y = rotate_tokens(x, n, u, g)
        push = torch.empty_like(x)
        push[:, tau[g]] = x                              # token j moves to tau(g)(j)
        assert torch.equal(y, push)
        assert torch.equal(align_tokens(y, n, u, g), x)  # align undoes rotate (exact cases)
        for h in range(u):
            assert torch.equal(rotate_tokens(y, n, u, h), rotate_tokens(x, n, u, g + h))


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 9), g=st.integers(-10, 10), h=st.integers(-10, 10), u=st.sampled_from([1, 2, 4]))
def test_rotate_tokens_homomorphism_property(n, g, h, u):
    x = torch.arange(n * n * 2, dtype=torch.float32).reshape(n * n, 2)
    assert torch.equal(rotate_tokens(rotate_tokens(x, n, u, g), n, u, h), rotate_tokens(x, n, u, g + h))


def test_rotate_tokens_pullback_definition_u8():
    n, u = 6, 8
    x = torch.randn(3, n * n, 4)
    tau = token_reassignment(n, u)
    for g in range(u):
        y = rotate_tokens(x, n, u, g)
        assert torch.equal(y, x[:, tau[(-g) % u]])
        assert torch.equal(align_tokens(x, n, u, g), x[:, tau[g]])


def test_token_dim_argument():
    x = torch.randn(2, 9, 4, 3)                 # regular-field layout (B, N, C, u): tokens on dim 1
    y = rotate_tokens(x, 3, 4, 1, dim=1)
    assert torch.equal(y, rotate_tokens(x.transpose(1, 2), 3, 4, 1).transpose(1, 2))
    assert torch.equal(align_tokens(y, 3, 4, 1, dim=-3), x)


@pytest.mark.parametrize("u", [1, 3, 4, 8])
def test_align_all_tokens(u):
    n = 5
    x = torch.randn(2, u, n * n, 3)
    out = align_all_tokens(x, n, u)
    assert out.shape == x.shape
    for h in range(u):
        assert torch.equal(out[:, h], align_tokens(x[:, h], n, u, h))
    if 4 % u == 0:
        base = torch.randn(2, n * n, 3)
        stack = torch.stack([rotate_tokens(base, n, u, h) for h in range(u)], dim=1)
        assert torch.equal(align_all_tokens(stack, n, u), base[:, None].expand_as(stack))


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("bad", [0, -1, 2.5, "3", True, None])
def test_bad_grid(bad):
    with pytest.raises(ValueError, match="grid size n must be an integer >= 1"):
        check_grid(bad)
    with pytest.raises(ValueError):
        token_reassignment(bad, 4)
    with pytest.raises(ValueError):
        representation_defect(bad, 8)


def test_bad_order_and_element():
    with pytest.raises(ValueError, match="group order"):
        token_reassignment(4, 0)
    with pytest.raises(ValueError, match="group element"):
        rotate_tokens(torch.zeros(16, 1), 4, 4, 0.5)
    assert check_grid(4.0) == 4


def test_token_count_mismatch_message():
    with pytest.raises(ValueError, match=r"expected N = n\*n = 64 tokens, got 60"):
        rotate_tokens(torch.zeros(2, 60, 3), 8, 8, 1)
    with pytest.raises(ValueError, match=r"expected N = n\*n = 64 tokens, got 60"):
        align_tokens(torch.zeros(60, 3), 8, 4, 1)
    with pytest.raises(ValueError, match="expected u = 4 group elements"):
        align_all_tokens(torch.zeros(1, 3, 16, 2), 4, 4)
    with pytest.raises(ValueError, match="out of range"):
        rotate_tokens(torch.zeros(16, 1), 4, 4, 1, dim=5)


def test_grid_from_tokens():
    assert grid_from_tokens(1) == 1 and grid_from_tokens(256) == 16
    with pytest.raises(ValueError, match=r"square number of tokens.*got N = 60"):
        grid_from_tokens(60)
    for bad in (0, -4, 2.5, True):
        with pytest.raises(ValueError):
            grid_from_tokens(bad)


# ----------------------------------------------------------------------------- CLI
def _cli(*args):
    return subprocess.run([sys.executable, "-m", "cyclic.defect", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


def test_cli_json_reproduces_table():
    r = _cli("--grid", "14", "16", "24", "32", "--order", "8", "--json")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 4
    keys = ["grid", "order", "tokens", "delta_max", "max_mismatch", "mismatch_fraction", "defect_fro",
            "nonzero_pairs"]
    for line, n in zip(lines, sorted(PAPER_TABLE)):
        obj = json.loads(line)
        assert list(obj) == keys
        N, dmax, mmax, pct, fro, nz = PAPER_TABLE[n]
        assert obj["grid"] == n and obj["order"] == 8 and obj["tokens"] == N
        assert round(obj["delta_max"], 2) == dmax and obj["max_mismatch"] == mmax
        assert 0 <= obj["mismatch_fraction"] <= 1 and abs(100 * obj["mismatch_fraction"] - pct) <= 0.05 + 1e-9
        assert abs(obj["defect_fro"] - fro) <= 0.005 and obj["nonzero_pairs"] == nz


def test_cli_table_and_errors(capsys):
    from cyclic.defect import main
    assert main(["--grid", "4", "16", "--order", "8"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 4 and "34/64" in out[-1] and out[-1].split()[0] == "16"
    assert out[-2].split()[:2] == ["4", "16"] and out[-2].split()[-1] == "34/64"
    for args, msg in [(["--grid", "0"], "grid size must be an integer >= 1"),
                      (["--grid", "4", "--order", "0"], "group order must be an integer >= 1"),
                      (["--grid", "x"], "grid size must be an integer"),
                      (["--order", "-3"], "group order must be an integer >= 1")]:
        with pytest.raises(SystemExit) as e:
            main(args)
        assert e.value.code == 2 and msg in capsys.readouterr().err, args
    r = _cli("--grid", "14", "0")                      # and through the real entry point
    assert r.returncode == 2 and "grid size must be an integer >= 1, got 0" in r.stderr
