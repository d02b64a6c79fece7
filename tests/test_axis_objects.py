"""One axis pool per named object with one shared map (``PolicyConfig.axis_objects``, issue 20).

The readout pools regular token fields with two invariant attention channels (object to move,
destination), reads each pooled field with the *same* equivariant map (regular -> rho_2), and
hands the pools' positions (rho_1) to the keypoints; the positions are trained towards the
focus points.  Every part must be equivariant: the map for every element of every C_u, the
whole policy exactly on C_4 and on the quarter turns of C_8 (rendered scenes), the pool loss
invariant.  Also the upper-bound diagnostic ``axis_oracle`` (the true axes, privileged).
"""
import math

import pytest
import torch

from cyclic import Rep
from models.equivariance import epsilon_eq
from models.policy import AXIS_POOL_REP, AXIS_REP, PolicyConfig, build_policy, from_pretrained, save_pretrained

from test_axis import _rot
from test_grounding import BK, _obs, _policy, _scenes


def _readout(p, obs):
    """``(positions (B, 2, 2), axes (B, 2, 2))`` of the axis readout for observations ``obs``."""
    with torch.no_grad():
        f = p.encode_frames(obs["top"], obs["wrist"])
        kp = p.context(f, obs["instruction"], len(obs["instruction"]))[-1]
    return kp[:, -8:-4].reshape(-1, 2, 2), kp[:, -4:].reshape(-1, 2, 2)


def test_axis_objects_layout_and_validation():
    p = _policy(4, control="absolute", axis_aux=True, axis_objects=True)
    assert str(p.keypoint_rep).endswith(f"{AXIS_POOL_REP} + {AXIS_REP}")
    assert p.axis_keypoints.keypoints == 2 and p.axis_scale is not None
    assert p.axis_head.out_rep == Rep("1xR2", 4) and p.axis_head.in_rep == Rep.regular(4, p.config.fields)
    assert PolicyConfig().axis_objects is False
    with pytest.raises(ValueError, match="axis_objects needs axis_aux"):
        PolicyConfig(axis_objects=True)
    with pytest.raises(ValueError, match="leave axis_attention at 0"):
        PolicyConfig(axis_aux=True, axis_objects=True, axis_attention=2)


@pytest.mark.parametrize("u", [2, 3, 4, 5, 6, 8])
def test_shared_map_is_equivariant_for_every_element_and_reads_both_pools_alike(u):
    """Tokens permuted (any permutation, with the logits' tokens permuted alike) and every
    regular field shifted by g: the positions are the permuted grid's (the weights permute), each
    axis row turns by rho_2(g); one map serves both pools (same pooled field -> same row)."""
    p = _policy(u, control="absolute", axis_aux=True, axis_objects=True)
    g0 = torch.Generator().manual_seed(u)
    B, N, C, Dc = 3, p.backbone.num_tokens, p.config.fields, p.backbone.dim
    logits = torch.randn(B, N, Dc, generator=g0)
    feats = torch.randn(B, N, C * u, generator=g0)
    with torch.no_grad():
        out = p.axis_readout(None, logits, feats)
        pos, ax = out[:, :4].reshape(B, 2, 2), out[:, 4:].reshape(B, 2, 2)
        w = p.axis_keypoints.weights(logits)
        pooled = torch.einsum("bnk,bnf->bkf", w, feats)
        for j in range(2):                                   # one shared map, applied per pool
            torch.testing.assert_close(ax[:, j], p.axis_head(pooled[:, j]), atol=1e-6, rtol=1e-6)
        r2 = Rep("1xR2", u)
        perm = torch.randperm(N, generator=g0)
        for g in range(u):
            shifted = feats.reshape(B, N, C, u).roll(g, dims=-1).reshape(B, N, C * u)
            o = p.axis_readout(None, logits[:, perm], shifted[:, perm])
            torch.testing.assert_close(o[:, 4:].reshape(B, 2, 2), r2.act(g, ax), atol=1e-5, rtol=1e-5)
            # the weights permute with the tokens: the same positions on the permuted centres
            wp = p.axis_keypoints.weights(logits[:, perm])
            torch.testing.assert_close(torch.einsum("bnk,nc->bkc", wp, p.axis_keypoints.pos[perm]), pos,
                                       atol=1e-6, rtol=1e-6)
    assert ax.abs().max() > 1e-3 and pos.abs().max() > 1e-4


def test_regular_shift_convention_matches_the_rep():
    """The test above shifts regular fields by ``roll(g)``; check that is ``Rep.regular``'s action."""
    u, C = 5, 3
    x = torch.randn(2, C * u)
    reg = Rep.regular(u, C)
    for g in range(u):
        torch.testing.assert_close(reg.act(g, x), x.reshape(2, C, u).roll(g, dims=-1).reshape(2, C * u))


def test_axis_objects_c4_exact_end_to_end():
    p = _policy(4, control="absolute", axis_aux=True, axis_objects=True, axis_hint=True)
    r = epsilon_eq(p, _obs())
    assert r["max"] < 1e-4 * max(r["scale"], 1.0), r


def test_axis_objects_exact_on_every_quarter_turn_of_c8_scenes():
    p = _policy(8, control="absolute", axis_aux=True, axis_objects=True, axis_hint=True)
    r = epsilon_eq(p, _scenes(), elements=[2, 4, 6])
    assert r["max"] <= 1e-5 * r["scale"], r


@pytest.mark.parametrize("u", [4, 8])
def test_pools_turn_with_rendered_scenes(u):
    """Scenes rotated by an exact quarter turn g: both pool positions turn by R(g theta), both
    axes by R(2 g theta)."""
    p, obs = _policy(u, control="absolute", axis_aux=True, axis_objects=True), _scenes()
    p0, a0 = _readout(p, obs)
    assert p0.abs().max() > 1e-4 and a0.abs().max() > 1e-3
    for g in range(u // 4, u, u // 4):
        pg, ag = _readout(p, p.rotate_observation(obs, g))
        th = 2 * math.pi * g / u
        torch.testing.assert_close(pg, p0 @ _rot(th).T, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(ag, a0 @ _rot(2 * th).T, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("u", [2, 3, 4, 5, 8])
def test_pool_loss_value_weighting_and_invariance(u):
    """The pool loss is the focus loss's weighted squared error of ``axis_scale`` x positions
    against the focus points, unchanged when positions, targets and the gripper xy (rho_1) turn by
    any g of C_u."""
    from models.policy import FOCUS_SCALE, Policy
    g0 = torch.Generator().manual_seed(u)
    B = 5
    kp = torch.randn(B, 11, generator=g0)
    s = torch.randn(B, 6, generator=g0) * 0.1
    fxy = torch.randn(B, 2, 2, generator=g0) * 0.1
    fxy[0, 0] = s[0, :2]                                   # a point the gripper is at: weight 0
    fake = type("P", (), {"axis_scale": torch.tensor(1.3)})()
    loss = Policy._axis_pool_loss(fake, kp, s, fxy, 0.05, "cpu")
    pred, tgt = 1.3 * kp[:, -8:-4].reshape(B, 2, 2), fxy / FOCUS_SCALE
    w = ((fxy - s[:, None, :2]).norm(dim=-1) / 0.05).clamp(max=1.0)
    assert float(w[0, 0]) == 0.0
    se = ((pred - tgt) ** 2).sum(-1)
    torch.testing.assert_close(loss, (se * w).sum() / (2 * w.sum()), atol=1e-6, rtol=1e-5)
    r1 = Rep("1xR1", u)
    for g in range(u):
        kpg = kp.clone()
        kpg[:, -8:-4] = r1.act(g, kp[:, -8:-4].reshape(B, 2, 2)).reshape(B, 4)
        sg = s.clone()
        sg[:, :2] = r1.act(g, s[:, :2])
        torch.testing.assert_close(Policy._axis_pool_loss(fake, kpg, sg, r1.act(g, fxy), 0.05, "cpu"), loss,
                                   atol=1e-5, rtol=1e-5)
    assert Policy._axis_pool_loss(type("P", (), {"axis_scale": None})(), kp, s, fxy, 0.05, "cpu") is None


@pytest.mark.parametrize("variant", ["equivla", "equiactor", "baseline"])
def test_pool_loss_trains_the_pools_and_the_scale(variant):
    torch.manual_seed(0)
    p = build_policy(variant, 4, control="absolute", fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     keypoints=2, backbone_kwargs=BK, axis_aux=True, axis_objects=True, axis_hint=True)
    p.fit_normalizer(torch.randn(200, 6) * 0.3, torch.randn(200, p.action_dim) * 0.1)
    obs = _obs(B=2)
    batch = dict(obs, actions=torch.randn(2, 4, p.action_dim) * 0.1, focus_xy=torch.randn(2, 2, 2) * 0.1,
                 focus_axis=torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[0.6, 0.8], [float("nan")] * 2]]))
    loss, info = p(batch, focus_near=0.05)
    assert info["axis_pool_loss"] > 0 and info["axis_loss"] > 0
    loss.backward()
    assert float(p.axis_scale.grad.abs()) > 0
    assert sum(float(q.grad.abs().sum()) for q in p.axis_keypoints.parameters()) > 0
    assert sum(float(q.grad.abs().sum()) for q in p.axis_head.parameters()) > 0
    _, info2 = p({k: v for k, v in batch.items() if k != "focus_xy"})
    assert "axis_pool_loss" not in info2


def test_axis_objects_policy_saves_and_loads(tmp_path):
    p = _policy(4, control="absolute", axis_aux=True, axis_objects=True, axis_hint=True)
    with torch.no_grad():
        p.axis_scale.fill_(1.7)
    save_pretrained(p, tmp_path / "pol")
    q = from_pretrained(tmp_path / "pol")
    assert q.config.axis_objects and float(q.axis_scale.detach()) == pytest.approx(1.7)
    obs = _obs(B=2)
    noise = torch.randn(2, *p.chunk_shape)
    torch.testing.assert_close(q.predict_action_chunk(obs, noise=noise), p.predict_action_chunk(obs, noise=noise))


# ----------------------------------------------------------------------------- axis oracle (diagnostic)
def test_env_info_carries_the_training_targets_focus_axis():
    import numpy as np
    from sim.data import focus_axis
    from sim.env import TabletopEnv
    for task, defined in (("align", True), ("place", False)):
        env = TabletopEnv(task, control="absolute", image_size=32)
        _, info = env.reset(seed=3)
        expect = focus_axis(info["object_yaw"][None], [task], np.zeros(1, np.int64))[0]
        np.testing.assert_array_equal(info["focus_axis"], np.nan_to_num(expect))   # undefined rows: 0
        assert info["focus_axis"].shape == (2, 2) and np.isfinite(expect).all() == defined
        assert (np.abs(info["focus_axis"]).sum(-1) > 0.99).all() == defined
        env.close()


def test_axis_oracle_feeds_the_true_axes_and_is_refused_where_privileged_state_is_absent():
    from models.export import PolicyProgram
    p = _policy(4, control="absolute", axis_aux=True, axis_hint=True, axis_oracle=True)
    assert p.privileged_keys == ("focus_axis",)
    obs = _obs(B=2)
    true = torch.tensor([[[1.0, 0.0], [float("nan")] * 2], [[0.6, 0.8], [0.0, 1.0]]])
    noise = torch.randn(2, *p.chunk_shape)
    a = p.predict_action_chunk(dict(obs, focus_axis=true), noise=noise)
    b = p.predict_action_chunk(dict(obs, focus_axis=-true), noise=noise)
    assert torch.isfinite(a).all() and not torch.allclose(a, b)        # the head reads the true axes
    kp = torch.randn(2, p.keypoint_rep.dim)
    extra = p.head_extra(kp, obs["state"], focus_axis=true)
    # defined rows replaced by the true axes, the undefined one (NaN) keeps the prediction
    expect = torch.where(torch.isfinite(true), true, kp[:, -4:].reshape(2, 2, 2)).reshape(2, 4)
    torch.testing.assert_close(extra[:, p.keypoint_rep.dim - 4:p.keypoint_rep.dim], expect)
    zero = torch.where(torch.isfinite(true), true, torch.zeros(()))   # the env's undefined rows: zero vectors
    torch.testing.assert_close(p.head_extra(kp, obs["state"], focus_axis=zero), extra)
    with pytest.raises(ValueError, match="focus_axis"):
        p.predict_action_chunk(obs, noise=noise)
    with pytest.raises(ValueError, match="axis_oracle"):
        PolicyProgram(p)
    with pytest.raises(ValueError, match="axis_oracle needs axis_aux"):
        PolicyConfig(axis_oracle=True)
    loss, info = p(dict(obs, focus_axis=true, actions=torch.randn(2, 4, p.action_dim) * 0.1,
                        focus_xy=torch.randn(2, 2, 2) * 0.1))
    assert math.isfinite(float(loss.detach())) and info["axis_loss"] > 0       # the axis head still trains


def test_axis_teacher_feeds_the_true_axes_in_training_only():
    """``axis_teacher``: the loss's head sees the training targets where defined (the flow loss
    changes with them), inference ignores any ``focus_axis`` (nothing privileged is read)."""
    p = _policy(4, control="absolute", axis_aux=True, axis_hint=True, axis_teacher=True)
    assert p.privileged_keys == ()
    obs = _obs(B=2)
    tgt = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[0.6, 0.8], [float("nan")] * 2]])
    batch = dict(obs, actions=torch.randn(2, 4, p.action_dim) * 0.1, focus_xy=torch.randn(2, 2, 2) * 0.1)
    torch.manual_seed(3)
    _, a = p(dict(batch, focus_axis=tgt))
    torch.manual_seed(3)
    _, b = p(dict(batch, focus_axis=-tgt))
    assert a["loss"] != pytest.approx(b["loss"], rel=1e-6)            # the head read the targets
    noise = torch.randn(2, *p.chunk_shape)
    torch.testing.assert_close(p.predict_action_chunk(dict(obs, focus_axis=tgt), noise=noise),
                               p.predict_action_chunk(obs, noise=noise))
    with pytest.raises(ValueError, match="axis_teacher needs axis_aux"):
        PolicyConfig(axis_teacher=True)


def test_eval_axis_oracle_flag_needs_an_axis_run(tmp_path, capsys):
    """``eval.py --axis-oracle`` on a run without an axis readout is refused before any episode."""
    from scripts import load_script
    p = _policy(4, control="absolute")
    save_pretrained(p, tmp_path / "pol", extra={"run": {"tasks": "align", "start_radius": 0.1}})
    with pytest.raises(SystemExit):
        load_script("eval.py").main(["success", "--run", str(tmp_path / "pol"), "--episodes", "1", "--axis-oracle"])
    assert "needs a run trained with --axis-aux" in capsys.readouterr().err


def test_objects_teacher_anchor_combination_c4_exact_and_trains():
    from test_grounding import _random_weights
    from test_yaw_relative import _state, _unit_actions
    torch.manual_seed(0)
    p = build_policy("equivla", 4, control="absolute", fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     keypoints=2, grounding="fused", backbone_kwargs=BK, axis_aux=True, axis_hint=True,
                     axis_objects=True, axis_teacher=True, yaw_hint_anchor=True)
    g = torch.Generator().manual_seed(1)
    p.fit_normalizer(_state(200, g), _unit_actions((200, 4), g))
    p = _random_weights(p).eval()
    r = epsilon_eq(p, _obs())
    assert r["max"] < 1e-4 * max(r["scale"], 1.0), r
    obs = _obs(B=2)
    batch = dict(obs, actions=_unit_actions((2, 4), g), focus_xy=torch.randn(2, 2, 2) * 0.1,
                 focus_axis=torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[0.6, 0.8], [float("nan")] * 2]]))
    loss, info = p.train()(batch)
    loss.backward()
    assert math.isfinite(info["loss"]) and info["axis_pool_loss"] > 0
