"""Equivariance tests of the model architectures (issue 4, "Equivariance, tested")."""
import numpy as np
import pytest
import torch

from cyclic import Rep, rotate_image, rotate_tokens, token_reassignment
from models.actor import EquiActor
from models.backbone import Backbone, TinyViT
from models.equivariance import epsilon_eq
from models.normalize import Normalizer
from models.perceptor import EquivariantAdapter, act_tokens, frame_average
from models.policy import build_policy

BK = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)
SREP, AREP = "1xR1 + 1x0 + 1xR1 + 1x0", "1xR1 + 3x0"


def _perturb(m, std=0.2, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn(p.shape, generator=g) * std)  # also un-zeroes adaLN / psi_inv inits
    return m


def _obs(B=2, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return dict(top=torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=g),
                wrist=torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8, generator=g),
                state=torch.randn(B, 6, generator=g),
                instruction=["put the red block on the blue pad", "stack the green block on the cyan block"][:B])


def _policy(variant, u, control="relative", **kw):
    torch.manual_seed(0)
    p = build_policy(variant, u, control=control, fields=4, depth=1, heads=2, horizon=4, n_action_steps=kw.pop("n_action_steps", 4), backbone_kwargs=BK, **kw)
    A = p.action_dim
    p.fit_normalizer(torch.randn(200, 6) * 0.3, torch.randn(200, A) * 0.1)
    _perturb(p.actor, 0.1)
    if variant == "equivla":
        _perturb(p.perceptor, 0.1, seed=1)
    return p.eval()


@pytest.mark.parametrize("u", [4, 8, 16])
@pytest.mark.parametrize("control", ["relative", "absolute"])
def test_equiactor_invariant_context_velocity_and_chunk(u, control):
    """Prop. flow_equivariance: velocity and the whole Euler-integrated chunk, noise rotated."""
    arep = {"relative": AREP, "absolute": SREP}[control]
    torch.manual_seed(0)
    m = _perturb(EquiActor(u=u, fields=4, depth=2, heads=2, horizon=5, cond_dim=32, action_rep=arep, ctx_dim=8), 0.1).eval()
    ar, sr = Rep(arep, u), Rep(SREP, u)
    A = ar.dim
    a, s, ctx, k = torch.randn(3, 5, A), torch.randn(3, 6), torch.randn(3, 7, 8), torch.rand(3)
    mask = torch.ones(3, 7, dtype=torch.bool); mask[0, 5:] = False

    def chunk(x, st):
        for i in range(8):
            x = x + m.velocity(x, torch.full((3,), i / 8), ctx, st, mask) / 8
        return x
    with torch.no_grad():
        v, c = m.velocity(a, k, ctx, s, mask), chunk(a, s)
        for g in range(u):
            v2 = m.velocity(ar.act(g, a), k, ctx, sr.act(g, s), mask)
            torch.testing.assert_close(v2, ar.act(g, v), rtol=1e-4, atol=1e-4 * float(v.abs().max()))
            c2 = chunk(ar.act(g, a), sr.act(g, s))
            torch.testing.assert_close(c2, ar.act(g, c), rtol=1e-4, atol=1e-4 * float(c.abs().max()))


@pytest.mark.parametrize("u", [4, 8])
def test_equiactor_equivariant_context(u):
    torch.manual_seed(0)
    m = _perturb(EquiActor(u=u, fields=4, depth=1, heads=2, horizon=4, cond_dim=32, context="equivariant", ctx_fields=3,
                             ctx_dim=8), 0.1).eval()
    ar, sr, R = Rep(AREP, u), Rep(SREP, u), Rep("3xreg", u)
    a, s, ce, ci, k = torch.randn(2, 4, 5), torch.randn(2, 6), torch.randn(2, 6, 3 * u), torch.randn(2, 5, 8), torch.rand(2)
    with torch.no_grad():
        v = m.velocity(a, k, ce, s, inv_context=ci)
        for g in range(u):
            v2 = m.velocity(ar.act(g, a), k, R.act(g, ce), sr.act(g, s), inv_context=ci)
            torch.testing.assert_close(v2, ar.act(g, v), rtol=1e-4, atol=1e-4 * float(v.abs().max()))


@pytest.mark.parametrize("u", [4, 8])
def test_frame_average(u):
    """Eqs. fa_equi / fa_inv: z_inv exactly invariant for images rotated by the group's own
    resampler set; z_eq exactly equivariant for C_4, approximately for C_8 (App. defect)."""
    torch.manual_seed(0)
    vit = TinyViT(**{"image_size": 32, "patch": 4, "dim": 8, "depth": 1, "heads": 2}).eval()
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        z_eq, z_inv = frame_average(vit, x, u)
        assert z_eq.shape == (2, 64, 8 * u) and z_inv.shape == (2, 64, 8)
        for g in range(0, u, u // 4):  # rot90 multiples: exact image rotation
            z_eq2, z_inv2 = frame_average(vit, rotate_image(x, g, u), u)
            torch.testing.assert_close(z_inv2, z_inv, atol=1e-5, rtol=1e-5)
            err = (z_eq2 - act_tokens(z_eq, g, u, 8)).norm() / z_eq.norm()
            if u == 4:
                assert err < 1e-5
            else:  # C_4 subgroup of C_8: only the few tie-broken tokens of the 45-degree coset differ
                assert err < 0.15, err


def test_frame_average_c8_defect_bound():
    """Thm. approx_equivariance with a patch-mean 'ViT' (exactly rotation-covariant on rot90):
    the residual at C_4 angles is bounded by (1/|G|) sum_h ||D(g, h^-1)||_F ||f(h.x)||."""
    from cyclic import representation_defect, patch_means
    class PM(torch.nn.Module):
        grid, dim, image_size = 8, 3, 32
        def forward(self, x):
            return patch_means(x, 4)
    u, vit = 8, PM()
    x = torch.rand(1, 3, 32, 32)
    z, _ = frame_average(vit, x, u, mask=True)
    f = vit(torch.stack([rotate_image(x, h, u, mask=True)[0] for h in range(u)]))
    D = representation_defect(8, u).fro
    for g in (2, 4, 6):
        z2, _ = frame_average(vit, rotate_image(x, g, u, mask=True), u)
        eps = (z2 - act_tokens(z, g, u, 8)).norm()
        bound = sum(float(D[g, (-h) % u]) * float(f[h].norm()) for h in range(u)) / u
        assert float(eps) <= bound + 1e-4


def test_stochastic_frame_average_shapes_and_full_subset():
    vit = TinyViT(image_size=32, patch=4, dim=8, depth=1, heads=2).eval()
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        a = frame_average(vit, x, 8)
        b = frame_average(vit, x, 8, subset=list(range(8)))
        c = frame_average(vit, x, 8, subset=3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a[0], b[0]); torch.testing.assert_close(a[1], b[1])
    assert c[0].shape == a[0].shape and c[1].shape == a[1].shape


@pytest.mark.parametrize("u", [4, 8])
def test_adapter_equivariance(u):
    """Prop. adapter_equivariance (eq stream) and Eq. adapter_inv_out (inv stream invariant)."""
    torch.manual_seed(0)
    ad = _perturb(EquivariantAdapter(fields=4, u=u, ctx_dim=8, inv_dim=6), 0.3).eval()
    z = torch.randn(2, 16, 4 * u); ctx = torch.randn(2, 10, 8)
    lang = torch.zeros(2, 10, dtype=torch.bool); lang[:, 6:] = True
    valid = torch.ones(2, 10, dtype=torch.bool); valid[1, 9] = False
    with torch.no_grad():
        e, i = ad(z, ctx, lang, valid)
        R = Rep(f"4xreg", u)
        for g in range(u):  # rho_reg(g), plus the token permutation tau(g) where it is exact
            act = (lambda t: act_tokens(t, g, u, 4)) if (4 * g) % u == 0 else (lambda t: R.act(g, t))
            e2, i2 = ad(act(z), ctx, lang, valid)
            torch.testing.assert_close(e2, act(e), atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(i2, i, atol=1e-5, rtol=1e-5)


def test_equivla_c4_exact_end_to_end():
    p = _policy("equivla", 4)
    r = epsilon_eq(p, _obs())
    assert r["max"] < 1e-4 * max(r["scale"], 1.0), r


def test_equivla_c4_exact_with_relative_focus_features():
    """The goal-relative features (focus head on the keypoints, minus the gripper xy) keep
    EquiVLA C_4 exactly equivariant end to end."""
    p = _policy("equivla", 4, keypoints=2, focus_aux=True, focus_relative=True, grounding="none")
    assert p.actor.extra_rep.dim == 2 * 2 * 4 + 4
    r = epsilon_eq(p, _obs())
    assert r["max"] < 1e-4 * max(r["scale"], 1.0), r


def test_equivla_c4_exact_absolute_control():
    p = _policy("equivla", 4, control="absolute")
    r = epsilon_eq(p, _obs())
    assert r["max"] < 1e-4 * max(r["scale"], 1.0), r


def test_equivla_c8_per_angle_and_c4_subgroup():
    p = _policy("equivla", 8)
    r = epsilon_eq(p, _obs())
    pa = r["per_angle"]
    assert len(pa) == 8 and pa[0] < 1e-5
    even, odd = max(pa[2::2]), min(pa[1::2])
    assert even < 0.5 * odd, pa  # C_4 angles: near-zero defect; 45-degree coset carries the error
    assert r["mean"] < 0.5 * r["scale"]


def test_equiactor_variant_exact_with_fixed_context():
    """Base VLA + EquiActor: equivariant to float precision when the (invariant) context is held
    fixed, i.e. only state and noise rotate (Cor. e2e with Delta = 0).  Built without spatial
    keypoints: those are rho_1 vectors of the image, not invariant context."""
    p = _policy("equiactor", 8, keypoints=0, focus_aux=False, focus_relative=False)
    obs = _obs()
    feats = p.encode_frames(obs["top"], obs["wrist"])
    noise = torch.randn(2, 4, 5)
    a0 = p.predict_action_chunk(obs, noise=noise, features=feats)
    for g in range(8):
        o = dict(obs, state=p.state_rep.act(g, obs["state"]))
        ag = p.predict_action_chunk(o, noise=p.rotate_actions(noise, g), features=feats)
        torch.testing.assert_close(ag, p.rotate_actions(a0, g), atol=1e-4 * float(a0.abs().max()), rtol=1e-4)


def test_epsilon_eq_baseline_is_not_equivariant():
    r = epsilon_eq(_policy("baseline", 4), _obs())
    assert r["mean"] > 1e-3 and len(r["per_angle"]) == 4 and r["angles_deg"] == [0.0, 90.0, 180.0, 270.0]


@pytest.mark.parametrize("spec", [SREP, AREP, "1xR1 + 3x0 + 1x2"])
def test_normalizer_equivariance(spec):
    u = 8
    rep = Rep(spec, u)
    x = torch.randn(300, rep.dim) * 2 + 0.5
    if spec == SREP:
        yaw = torch.rand(300) * 6.28
        x[:, 3], x[:, 4] = yaw.cos(), yaw.sin()
    nz = Normalizer(rep, u).fit(x)
    for g in range(u):
        torch.testing.assert_close(nz.normalize(rep.act(g, x)), rep.act(g, nz.normalize(x)), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(nz.unnormalize(nz.normalize(x)), x, atol=1e-5, rtol=1e-5)
    if spec == SREP:
        assert torch.all(nz.scale[3:5] == 1) and torch.all(nz.offset[3:5] == 0)  # cos/sin left as is
        assert nz.scale[0] == nz.scale[1] and nz.offset[0] == 0


def test_patch_position_features_equivariant():
    """The context position embedding's features transform by POSITION_REP under tau(g) (exact for C_4)."""
    from cyclic import Rep, rotate_tokens
    from models.perceptor import POSITION_REP, patch_position_features
    for n in (3, 4, 8):
        f = patch_position_features(n, torch.float64)
        rep = Rep(POSITION_REP, 4)
        for g in range(4):
            # A(g) E = E: carrying token j's features to position tau(g)(j) and rotating them by
            # rho(g) reproduces the table, i.e. f[tau(g) j] = rho(g) f[j]
            moved = rotate_tokens(f, n, 4, g)
            torch.testing.assert_close(rep.act(g, moved), f, atol=1e-12, rtol=0)


# ----------------------------------------------------------------------------- spatial keypoints
@pytest.mark.parametrize("u", [1, 2, 4])
def test_regular_spatial_keypoints_exact_for_u_dividing_4(u):
    """q(A(g) z) = rho_reg(g) q(z) for every g when tau~ is exact (u | 4), to float precision."""
    from cyclic import Rep
    from models.perceptor import RegularSpatialKeypoints, act_tokens
    torch.manual_seed(0)
    m = RegularSpatialKeypoints(3, 5, u, 6)
    _perturb(m, 0.5)
    z = torch.randn(2, 36, 3 * u)
    y = m(z)
    assert y.shape == (2, 2 * 5 * u)
    out = Rep.regular(u, 10)
    for g in range(u):
        torch.testing.assert_close(m(act_tokens(z, g, u, 6)), out.act(g, y), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("u", [3, 8])
def test_regular_spatial_keypoints_approximate_report(u):
    """For u not dividing 4 the token map is approximate (grid defect); the error is reported and
    it vanishes on the elements of the C_4 subgroup (u = 8, even g)."""
    from cyclic import Rep
    from models.perceptor import RegularSpatialKeypoints, act_tokens
    torch.manual_seed(0)
    m = RegularSpatialKeypoints(3, 4, u, 8)
    z = torch.randn(4, 64, 3 * u)
    with torch.no_grad():
        y = m(z)
    out = Rep.regular(u, 8)
    with torch.no_grad():
        errs = [float((m(act_tokens(z, g, u, 8)) - out.act(g, y)).abs().max()) for g in range(u)]
    print(f"C_{u} keypoint equivariance error per element: {[round(e, 4) for e in errs]}")
    assert errs[0] < 1e-6
    if u == 8:
        assert max(errs[0::2]) < 1e-5
    assert max(errs) < 2.0  # keypoints live in the unit square scaled by sqrt(2)


def test_spatial_keypoints_rotate_as_rho1_under_exact_token_rotation():
    from cyclic import Rep, rotate_tokens
    from models.perceptor import SpatialKeypoints
    torch.manual_seed(0)
    m = SpatialKeypoints(8, 3, 4)
    z = torch.randn(2, 16, 8)
    y = m(z)
    r1 = Rep("3xR1", 4)
    for g in range(4):
        torch.testing.assert_close(m(rotate_tokens(z, 4, 4, g)), r1.act(g, y), atol=1e-5, rtol=1e-5)


def test_spatial_keypoints_bad_input():
    from models.perceptor import RegularSpatialKeypoints, SpatialKeypoints
    with pytest.raises(ValueError, match="SpatialKeypoints"):
        SpatialKeypoints(8, 3, 4)(torch.randn(2, 15, 8))
    with pytest.raises(ValueError, match="RegularSpatialKeypoints"):
        RegularSpatialKeypoints(2, 3, 4, 4)(torch.randn(2, 16, 7))
