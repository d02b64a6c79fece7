"""Language-grounded EquiVLA perception (``PolicyConfig.grounding="fused"``, issue 20 item 1).

Property tests of the two new parts -- the per-token language gate on the equivariant tokens
and the spatial-softmax keypoints of the fused frame-averaged tokens -- over every group
element and several orders, odd and even, and end to end: C_4 exact on random and on
simulator-rendered scenes, C_8 / C_16 exact on every quarter turn, the 45-degree coset reported.
"""
import numpy as np
import pytest
import torch

from cyclic import Rep, rotate_tokens
from models.equivariance import epsilon_eq
from models.perceptor import GroundedTokenGate, SpatialKeypoints, aligned_invariant, unit_patch_centers
from models.policy import PolicyConfig, build_policy

BK = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)


def _random_weights(p, std=0.1, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # un-zeroes the zero-initialised gate, adaLN and psi_inv too
        for mod in (p.actor, p.perceptor, p.token_gate, p.ground_keypoints):
            if mod is not None:
                for prm in mod.parameters():
                    prm.add_(torch.randn(prm.shape, generator=g) * std)
    return p


def _policy(u, control="relative", keypoints=2, **kw):
    torch.manual_seed(0)
    p = build_policy("equivla", u, control=control, fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     keypoints=keypoints, grounding="fused", backbone_kwargs=BK, **kw)
    p.fit_normalizer(torch.randn(200, 6) * 0.3, torch.randn(200, p.action_dim) * 0.1)
    return _random_weights(p).eval()


def _obs(B=3, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return dict(top=torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=g),
                wrist=torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=g),
                state=torch.randn(B, 6, generator=g),
                instruction=["put the red block on the blue pad", "stack the green block on the cyan block",
                             "put the blue block on the red pad"][:B])


def _scenes():
    """Rendered simulator observations (32 x 32; pick_place has three blocks and two pads)."""
    from scenes import rendered_scenes
    return rendered_scenes((("pick_place", 3), ("pick_place", 8), ("stack", 5)))


# ----------------------------------------------------------------------------- the gate
@pytest.mark.parametrize("u", [1, 2, 3, 4, 5, 8])
@pytest.mark.parametrize("lead", [(2,), (1, 3)])
def test_token_gate_commutes_with_every_token_permutation_and_group_element(u, lead):
    """gate(pi (x) rho_reg(g) eq, pi grounded) = pi (x) rho_reg(g) gate(eq, grounded) for every g
    of C_u and a random token permutation pi (the gate is an invariant scalar per token and
    field), to float precision, for odd and even u and any leading shape."""
    torch.manual_seed(u)
    C, N, Dc = 3, 9, 5
    gate = GroundedTokenGate(Dc, C, u)
    with torch.no_grad():
        for prm in gate.parameters():
            prm.normal_()
    eq, grounded = torch.randn(*lead, N, C * u), torch.randn(*lead, N, Dc)
    rep = Rep.regular(u, C)
    out = gate(eq, grounded)
    for g in range(u):
        perm = torch.randperm(N)
        got = gate(rep.act(g, eq)[..., perm, :], grounded[..., perm, :])
        torch.testing.assert_close(got, rep.act(g, out)[..., perm, :], atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("u", [1, 2, 3, 4, 5, 8])
@pytest.mark.parametrize("lead", [(2,), (1, 3)])
def test_aligned_invariant_is_invariant_per_token_and_follows_the_token_permutation(u, lead):
    """aligned_invariant(pi (x) rho_reg(g) z) = pi aligned_invariant(z) for every g of C_u and a
    random token permutation pi, to float precision, odd and even u, any leading shape; and it is
    u times the slot mean (the mean of the u aligned copies, since z_eq carries a 1/u)."""
    torch.manual_seed(u)
    D, N = 3, 7
    z = torch.randn(*lead, N, D * u)
    rep = Rep.regular(u, D)
    out = aligned_invariant(z, u)
    assert out.shape == (*lead, N, D)
    torch.testing.assert_close(out, z.unflatten(-1, (D, u)).sum(-1))
    for g in range(u):
        perm = torch.randperm(N)
        torch.testing.assert_close(aligned_invariant(rep.act(g, z)[..., perm, :], u), out[..., perm, :],
                                   atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="multiple of u"):
        aligned_invariant(torch.randn(2, N, 7), 2)


def test_token_gate_starts_as_identity_and_checks_shapes():
    gate = GroundedTokenGate(5, 3, 4)
    eq = torch.randn(2, 9, 12)
    torch.testing.assert_close(gate(eq, torch.randn(2, 9, 5)), eq)
    with pytest.raises(ValueError, match="GroundedTokenGate expects"):
        gate(eq, torch.randn(2, 8, 5))
    with pytest.raises(ValueError, match="GroundedTokenGate expects"):
        gate(torch.randn(2, 9, 10), torch.randn(2, 9, 5))


@pytest.mark.parametrize("n", [4, 5, 8])
def test_fused_keypoints_rotate_as_rho1_under_every_quarter_turn(n):
    """Invariant logits over the token grid: rotating the grid by tau(g) (exact for quarter
    turns, any n) rotates every keypoint by R(g pi/2)."""
    torch.manual_seed(n)
    kp = SpatialKeypoints(6, 3, n)
    with torch.no_grad():
        for prm in kp.parameters():
            prm.normal_()
    z = torch.randn(2, n * n, 6)
    p0 = kp(z).reshape(2, 3, 2)
    for g in range(4):
        th = g * np.pi / 2
        R = torch.tensor([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]], dtype=torch.float32)
        pg = kp(rotate_tokens(z, n, 4, g)).reshape(2, 3, 2)
        torch.testing.assert_close(pg, p0 @ R.T, atol=1e-5, rtol=1e-5)
    assert unit_patch_centers(n).abs().max() <= 1.0


# ----------------------------------------------------------------------------- end to end
@pytest.mark.parametrize("control", ["relative", "absolute"])
def test_fused_grounding_c4_exact_end_to_end(control):
    p = _policy(4, control=control)
    assert p.keypoint_rep.dim == 2 * 2 * 4 + 2 * 2        # 2K regular fields + K rho_1 vectors
    r = epsilon_eq(p, _obs())
    assert r["max"] < 1e-4 * max(r["scale"], 1.0), r


def test_fused_grounding_c4_exact_without_keypoints():
    """keypoints=0: the token gate alone (no keypoint readout) stays exact."""
    p = _policy(4, keypoints=0, focus_aux=False, focus_relative=False)
    assert p.ground_keypoints is None and p.token_gate is not None
    r = epsilon_eq(p, _obs())
    assert r["max"] < 1e-4 * max(r["scale"], 1.0), r


@pytest.mark.parametrize("u", [8, 16])
def test_fused_grounding_exact_on_every_quarter_turn_of_simulator_scenes(u):
    """Random-weight C_8 / C_16 grounded EquiVLA on rendered scenes: exact (<= 1e-5 relative) on
    every quarter turn; the 45-degree coset is approximate and reported (printed)."""
    p, obs = _policy(u), _scenes()
    q = u // 4
    quarter, odd = list(range(q, u, q)), [1, q + 1]
    r = epsilon_eq(p, obs, elements=quarter + odd)
    pa = dict(zip(r["elements"], r["per_angle"]))
    print(f"C_{u} grounded EquiVLA epsilon_eq per element / scale {r['scale']:.3f}: "
          + ", ".join(f"{360 * g / u:g} deg: {pa[g]:.1e}" for g in quarter + odd))
    assert max(pa[g] for g in quarter) <= 1e-5 * r["scale"], pa
    assert min(pa[g] for g in odd) > 1e-4 * r["scale"], pa


def test_the_instruction_moves_the_fused_keypoints():
    """The grounded readout depends on the instruction (the paper's keypoints see language only
    through global gates); the same scene with two instructions gives different keypoints."""
    p, obs = _policy(4), _scenes()
    with torch.no_grad():
        f = p.encode_frames(obs["top"], obs["wrist"])
        k1 = p.context(f, obs["instruction"], 3)[-1]
        k2 = p.context(f, ["put the green block on the yellow pad"] * 3, 3)[-1]
    kp_dim = 2 * 2
    assert (k1[:, -kp_dim:] - k2[:, -kp_dim:]).abs().max() > 1e-4


def test_grounding_is_validated():
    with pytest.raises(ValueError, match="grounding"):
        PolicyConfig(grounding="attention")
    with pytest.raises(ValueError, match="EquiVLA perception"):
        PolicyConfig(variant="baseline", grounding="fused")
    assert PolicyConfig(variant="equivla", grounding="fused").grounding == "fused"
    # '' (the default) resolves per variant, so `--variant baseline` needs no extra flag
    assert PolicyConfig(variant="equivla").grounding == "fused"
    assert PolicyConfig(variant="baseline").grounding == "none"
    assert PolicyConfig(variant="equiactor").grounding == "none"


def test_grounded_policy_trains_saves_and_loads(tmp_path):
    from models.policy import from_pretrained, save_pretrained
    p = _policy(4).train()
    obs = _obs(B=2)
    batch = dict(obs, actions=torch.randn(2, 4, p.action_dim) * 0.1, focus_xy=torch.randn(2, 2, 2) * 0.1)
    loss, info = p(batch, noise_samples=2)
    loss.backward()
    assert p.token_gate.W.weight.grad.abs().sum() > 0 and p.ground_keypoints.logits.weight.grad.abs().sum() > 0
    assert "focus_loss" in info
    save_pretrained(p.eval(), tmp_path / "pol")
    q = from_pretrained(tmp_path / "pol")
    assert q.config.grounding == "fused"
    noise = torch.randn(2, *p.chunk_shape)
    torch.testing.assert_close(q.predict_action_chunk(obs, noise=noise), p.predict_action_chunk(obs, noise=noise))
