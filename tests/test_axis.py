"""Long-axis orientation readout (``PolicyConfig.axis_aux``, issue 20 item 2: why `align` fails).

The targets (:func:`sim.data.focus_axis`) are rho_2 vectors; the EquiVLA readout pools regular
token fields with invariant attention weights, so it must be exactly equivariant wherever the
grounded EquiVLA is (C_4 end to end, the quarter turns of C_8 on rendered scenes), and its two
vectors must turn by 2 g theta when the scene turns by g.
"""
import math

import numpy as np
import pytest
import torch

from models.equivariance import epsilon_eq
from models.policy import AXIS_REP, PolicyConfig, build_policy
from sim.data import focus_axis
from sim.env import TASK_SPECS

from test_grounding import BK, _obs, _policy, _scenes


def _axis(p, obs):
    """The axis head's two rho_2 vectors ``(B, 2, 2)`` for observations ``obs``."""
    with torch.no_grad():
        f = p.encode_frames(obs["top"], obs["wrist"])
        kp = p.context(f, obs["instruction"], len(obs["instruction"]))[-1]
    return kp[:, -4:].reshape(-1, 2, 2)


def _rot(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s], [s, c]], dtype=torch.float32)


# ----------------------------------------------------------------------------- targets
def test_focus_axis_targets_are_rho2_and_only_for_long_objects():
    rng = np.random.default_rng(0)
    tasks = ["align", "place", "align", "stack"]
    lengths = [3, 2, 4, 2]
    frame_episode = np.repeat(np.arange(4), lengths)
    K = 5
    yaw = rng.uniform(-math.pi, math.pi, (len(frame_episode), K)).astype(np.float32)
    out = focus_axis(yaw, tasks, frame_episode)
    assert out.shape == (len(frame_episode), 2, 2) and out.dtype == np.float32
    spec = TASK_SPECS["align"]
    al = np.isin(frame_episode, [0, 2])
    for row, slot in enumerate((spec.mover, spec.dest)):  # bar and marker: (cos 2 yaw, sin 2 yaw)
        np.testing.assert_allclose(out[al, row, 0], np.cos(2 * yaw[al, slot]), atol=1e-6)
        np.testing.assert_allclose(out[al, row, 1], np.sin(2 * yaw[al, slot]), atol=1e-6)
    assert np.isnan(out[~al]).all()           # blocks (ambiguous by pi/2) and pads (round): undefined
    # a scene rotated by theta (every yaw + theta) turns each row by 2 theta; a half turn keeps it
    for theta in (0.3, math.pi / 2, math.pi):
        rotated = focus_axis(yaw + theta, tasks, frame_episode)
        R = np.array([[math.cos(2 * theta), -math.sin(2 * theta)], [math.sin(2 * theta), math.cos(2 * theta)]])
        np.testing.assert_allclose(rotated[al], out[al] @ R.T, atol=1e-5)
    # a task name the simulator does not know (an imported dataset): no targets, no error
    assert np.isnan(focus_axis(yaw[:3], ["someone-elses-task"], np.zeros(3, np.int64))).all()


# ----------------------------------------------------------------------------- equivariance
@pytest.mark.parametrize("attention", [0, 2])
def test_axis_readout_c4_exact_end_to_end(attention):
    p = _policy(4, control="absolute", axis_aux=True, axis_attention=attention)
    assert str(p.keypoint_rep).endswith(AXIS_REP)
    assert (p.axis_keypoints is not None) == bool(attention)
    r = epsilon_eq(p, _obs())
    assert r["max"] < 1e-4 * max(r["scale"], 1.0), r


@pytest.mark.parametrize("u,attention", [(4, 0), (8, 0), (8, 2)])
def test_axis_vectors_turn_by_twice_the_quarter_turn_of_rendered_scenes(u, attention):
    """Scenes rotated by the exact quarter turns g: the two predicted axes turn by R(2 g theta)
    (a half turn of the axis, i.e. they flip sign, for every quarter turn)."""
    p, obs = _policy(u, control="absolute", axis_aux=True, axis_attention=attention), _scenes()
    a0 = _axis(p, obs)
    assert a0.abs().max() > 1e-3                   # not trivially zero
    q = u // 4
    for g in range(q, u, q):
        ag = _axis(p, p.rotate_observation(obs, g))
        torch.testing.assert_close(ag, a0 @ _rot(2 * 2 * math.pi * g / u).T, atol=1e-5, rtol=1e-5)


def test_axis_readout_exact_on_every_quarter_turn_of_c8_scenes():
    p, obs = _policy(8, control="absolute", axis_aux=True), _scenes()
    r = epsilon_eq(p, obs, elements=[2, 4, 6])
    assert r["max"] <= 1e-5 * r["scale"], r


# ----------------------------------------------------------------------------- training
@pytest.mark.parametrize("variant,attention", [("equivla", 0), ("equiactor", 0), ("baseline", 0), ("equivla", 2),
                                               ("baseline", 2)])
def test_axis_loss_trains_the_axis_head_and_ignores_undefined_rows(variant, attention):
    torch.manual_seed(0)
    p = build_policy(variant, 4, control="absolute", fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     keypoints=2, backbone_kwargs=BK, axis_aux=True, axis_attention=attention)
    p.fit_normalizer(torch.randn(200, 6) * 0.3, torch.randn(200, p.action_dim) * 0.1)
    obs = _obs(B=2)
    nan = float("nan")
    tgt = torch.tensor([[[1.0, 0.0], [nan, nan]], [[0.0, 1.0], [0.6, 0.8]]])
    batch = dict(obs, actions=torch.randn(2, 4, p.action_dim) * 0.1, focus_xy=torch.randn(2, 2, 2) * 0.1,
                 focus_axis=tgt)
    torch.manual_seed(1)
    loss, info = p(batch)
    assert math.isfinite(info["axis_loss"]) and info["axis_loss"] > 0
    loss.backward()
    grads = [prm.grad for prm in p.axis_head.parameters() if prm.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0
    # the undefined row does not enter the loss: changing its (NaN) target changes nothing
    p.zero_grad()
    with torch.no_grad():
        pred = p.context(p.encode_frames(obs["top"], obs["wrist"]), obs["instruction"], 2)[-1][:, -4:].reshape(2, 2, 2)
    ok = torch.isfinite(tgt).all(-1)
    expect = (((pred - torch.nan_to_num(tgt)) ** 2).sum(-1) * ok).sum() / (2 * ok.sum())
    torch.manual_seed(1)
    _, info2 = p(dict(batch, focus_axis=torch.nan_to_num(tgt, nan=5.0).where(ok[..., None], torch.tensor(nan))))
    assert info2["axis_loss"] == pytest.approx(float(expect), rel=1e-5)
    # forward passes axis_near on to the loss: re-weighted by the gripper's yaw of each state
    torch.manual_seed(1)
    _, info4 = p(batch, axis_near=45.0)
    assert math.isfinite(info4["axis_loss"]) and info4["axis_loss"] != pytest.approx(info["axis_loss"], rel=1e-4)
    # without targets in the batch the loss is simply absent
    _, info3 = p({k: v for k, v in batch.items() if k != "focus_axis"})
    assert "axis_loss" not in info3


@pytest.mark.parametrize("u", [2, 3, 4, 5, 8])
def test_axis_near_gives_no_credit_for_reading_the_gripper_and_is_invariant(u):
    """``axis_near``: a row whose axis lies on the gripper's yaw (mod 180 degrees) has weight 0, one
    ``axis_near`` or more away weight 1, in between ``angle / axis_near``; the weights and the
    loss are unchanged when targets (rho_2), predictions (rho_2) and the gripper's yaw (rho_1) are
    rotated by any g of C_u; undefined rows stay out."""
    from cyclic import Rep
    from models.policy import Policy
    torch.manual_seed(0)
    B = 6
    gam = torch.rand(B) * 2 * math.pi
    s = torch.zeros(B, 6)
    s[:, 3], s[:, 4] = torch.cos(gam), torch.sin(gam)
    # row 0 at the gripper's yaw (+ pi: the same axis), row 1 at 0, 10, 20, 45, 80, 90 degrees from it
    off = torch.tensor([0.0, 10.0, 20.0, 45.0, 80.0, 90.0]) * math.pi / 180
    phi = torch.stack([gam + math.pi, gam + off], 1)
    tgt = torch.stack([torch.cos(2 * phi), torch.sin(2 * phi)], -1)        # (B, 2, 2)
    tgt[5, 0] = float("nan")
    pred = torch.randn(B, 2, 2)
    kp = torch.cat([torch.randn(B, 3), pred.reshape(B, 4)], 1)
    head = type("H", (), {})()
    fake = type("P", (), {"axis_head": head})()
    loss = Policy._axis_loss(fake, kp, tgt, "cpu", s, axis_near=20.0)
    w = torch.stack([torch.zeros(B), (off * 180 / math.pi / 20.0).clamp(max=1)], 1)
    w[5, 0] = 0
    se = ((pred - torch.nan_to_num(tgt)) ** 2).sum(-1)
    torch.testing.assert_close(loss, (se * w).sum() / (2 * w.sum()), atol=1e-5, rtol=1e-5)
    r1, r2 = Rep("1xR1", u), Rep("1xR2", u)
    for g in range(u):
        sg = s.clone()
        sg[:, 3:5] = r1.act(g, s[:, 3:5])
        kpg = torch.cat([kp[:, :3], r2.act(g, pred).reshape(B, 4)], 1)
        lg = Policy._axis_loss(fake, kpg, r2.act(g, tgt), "cpu", sg, axis_near=20.0)
        torch.testing.assert_close(lg, loss, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="raw state"):
        Policy._axis_loss(fake, kp, tgt, "cpu", None, axis_near=20.0)


@pytest.mark.parametrize("u", [2, 3, 4, 8])
def test_axis_near_open_keeps_the_held_frames_and_is_invariant(u):
    """``axis_near_open``: frames whose finger width lies in ``HOLD_WIDTH`` (holding) keep weight 1
    on every defined row, open frames get ``axis_near``'s weights; invariant under every g of
    C_u (the width is an invariant); without ``axis_near`` the training config refuses it."""
    from cyclic import Rep
    from models.policy import HOLD_WIDTH, Policy
    torch.manual_seed(1)
    B = 6
    gam = torch.rand(B) * 2 * math.pi
    s = torch.zeros(B, 6)
    s[:, 3], s[:, 4] = torch.cos(gam), torch.sin(gam)
    held = torch.tensor([True, False, True, False, True, False])
    s[:, 5] = torch.where(held, torch.tensor(sum(HOLD_WIDTH) / 2), torch.tensor(HOLD_WIDTH[1] + 0.01))
    off = torch.tensor([0.0, 5.0, 10.0, 30.0, 0.0, 15.0]) * math.pi / 180
    phi = torch.stack([gam, gam + off], 1)                                   # row 0 on the gripper's yaw
    tgt = torch.stack([torch.cos(2 * phi), torch.sin(2 * phi)], -1)
    tgt[4, 1] = float("nan")
    pred = torch.randn(B, 2, 2)
    kp = torch.cat([torch.randn(B, 3), pred.reshape(B, 4)], 1)
    fake = type("P", (), {"axis_head": type("H", (), {})()})()
    loss = Policy._axis_loss(fake, kp, tgt, "cpu", s, axis_near=20.0, axis_near_open=True)
    w_open = torch.stack([torch.zeros(B), (off * 180 / math.pi / 20.0).clamp(max=1)], 1)
    w = torch.where(held[:, None], torch.ones(B, 2), w_open)
    w[4, 1] = 0
    se = ((pred - torch.nan_to_num(tgt)) ** 2).sum(-1)
    torch.testing.assert_close(loss, (se * w).sum() / (2 * w.sum()), atol=1e-5, rtol=1e-5)
    # differs from plain axis_near exactly because the held rows count
    plain = Policy._axis_loss(fake, kp, tgt, "cpu", s, axis_near=20.0)
    torch.testing.assert_close(plain, (se * w_open * ~tgt.isnan().any(-1)).sum()
                               / (2 * (w_open * ~tgt.isnan().any(-1)).sum()), atol=1e-5, rtol=1e-5)
    assert not torch.isclose(plain, loss)
    r1, r2 = Rep("1xR1", u), Rep("1xR2", u)
    for g in range(u):
        sg = s.clone()
        sg[:, 3:5] = r1.act(g, s[:, 3:5])
        kpg = torch.cat([kp[:, :3], r2.act(g, pred).reshape(B, 4)], 1)
        lg = Policy._axis_loss(fake, kpg, r2.act(g, tgt), "cpu", sg, axis_near=20.0, axis_near_open=True)
        torch.testing.assert_close(lg, loss, atol=1e-5, rtol=1e-5)
    from scripts import load_script
    train = load_script("train.py")
    with pytest.raises(ValueError, match="axis_near_open"):
        train.Config(axis_near_open=True)
    assert train.Config(axis_near_open=True, axis_near=20.0).axis_near_open


def test_axis_aux_is_validated_and_off_by_default():
    assert PolicyConfig().axis_aux is False
    with pytest.raises(ValueError, match="axis_aux needs keypoints"):
        PolicyConfig(axis_aux=True, keypoints=0, focus_aux=False, focus_relative=False)
    with pytest.raises(ValueError, match="grounding='fused'"):
        PolicyConfig(variant="equivla", grounding="none", axis_aux=True)
    with pytest.raises(ValueError, match="axis_attention needs axis_aux"):
        PolicyConfig(axis_attention=2)


def test_axis_policy_saves_and_loads(tmp_path):
    from models.policy import from_pretrained, save_pretrained
    p = _policy(4, control="absolute", axis_aux=True)
    save_pretrained(p, tmp_path / "pol")
    q = from_pretrained(tmp_path / "pol")
    assert q.config.axis_aux and q.axis_head is not None
    obs = _obs(B=2)
    noise = torch.randn(2, *p.chunk_shape)
    torch.testing.assert_close(q.predict_action_chunk(obs, noise=noise), p.predict_action_chunk(obs, noise=noise))


# ----------------------------------------------------------------------------- yaw hints (axis_hint)
def _hint_inputs(B, seed):
    g = torch.Generator().manual_seed(seed)
    phi, psi, gamma = (torch.rand(3, B, generator=g) * 2 - 1) * math.pi
    r = 0.5 + torch.rand(2, B, generator=g)  # the predicted axes need not be unit vectors
    axes = torch.stack([r[0] * torch.cos(2 * phi), r[0] * torch.sin(2 * phi),
                        r[1] * torch.cos(2 * psi), r[1] * torch.sin(2 * psi)], -1)
    state = torch.randn(B, 6, generator=g)
    state[:, 3], state[:, 4] = torch.cos(gamma), torch.sin(gamma)
    return axes, state, phi, psi, gamma


def _wrap_half(x):
    """x wrapped to (-pi/2, pi/2] (a turn modulo a half turn)."""
    return x - math.pi * torch.round(x / math.pi)


def test_yaw_hints_are_the_experts_turns():
    """The grasp hint is the member of {phi + k pi} nearest the gripper's yaw (sim.experts'
    choice), the place hint the gripper turned by the object-to-destination angle mod pi."""
    from models.policy import yaw_hints
    axes, state, phi, psi, gamma = _hint_inputs(64, 0)
    h = yaw_hints(axes, state)
    assert h.shape == (64, 8)
    t_g = gamma + _wrap_half(phi - gamma)
    t_p = gamma + _wrap_half(psi - phi)
    torch.testing.assert_close(h[:, 0:2], torch.stack([torch.cos(t_g), torch.sin(t_g)], -1), atol=1e-5, rtol=0)
    torch.testing.assert_close(h[:, 2:4], torch.stack([torch.cos(t_p), torch.sin(t_p)], -1), atol=1e-5, rtol=0)
    assert (h[:, 4] >= 0).all() and (h[:, 6] >= 0).all()          # turns of at most a quarter turn
    with pytest.raises(ValueError, match="yaw_hints needs"):
        yaw_hints(axes[:, :2], state)


@pytest.mark.parametrize("u", [2, 3, 4, 5, 8])
def test_yaw_hints_are_equivariant_for_every_group_element(u):
    """Rotating the scene by g (axes by R(2 g theta), the gripper's yaw by R(g theta)): the two
    targets turn by R(g theta) (rho_1), the turns' cos/sin are unchanged (invariant)."""
    from models.policy import HINT_REP, yaw_hints
    from cyclic import Rep
    axes, state, *_ = _hint_inputs(32, u)
    h0 = yaw_hints(axes, state)
    rep = Rep(HINT_REP, u)
    for g in range(u):
        th = 2 * math.pi * g / u
        ax = torch.cat([axes[:, 0:2] @ _rot(2 * th).T, axes[:, 2:4] @ _rot(2 * th).T], -1)
        st = state.clone()
        st[:, 3:5] = state[:, 3:5] @ _rot(th).T
        torch.testing.assert_close(yaw_hints(ax, st), rep.act(g, h0), atol=2e-5, rtol=0)


def test_axis_hint_c4_exact_end_to_end_and_validated(tmp_path):
    from models.policy import from_pretrained, save_pretrained
    p = _policy(4, control="absolute", axis_aux=True, axis_hint=True)
    r = epsilon_eq(p, _obs())
    assert r["max"] < 1e-4 * max(r["scale"], 1.0), r
    with pytest.raises(ValueError, match="axis_hint needs axis_aux"):
        PolicyConfig(axis_hint=True)
    save_pretrained(p, tmp_path / "pol")
    q = from_pretrained(tmp_path / "pol")
    obs = _obs(B=2)
    noise = torch.randn(2, *p.chunk_shape)
    torch.testing.assert_close(q.predict_action_chunk(obs, noise=noise), p.predict_action_chunk(obs, noise=noise))


@pytest.mark.parametrize("variant", ["equivla", "equiactor", "baseline"])
def test_axis_hint_trains_and_samples_for_every_variant(variant):
    """The hints are extra head inputs: the loss and the sampler run, and the hints change the
    actions (the head reads them); no gradient flows through them (the axes have their own loss)."""
    torch.manual_seed(0)
    p = build_policy(variant, 4, control="absolute", fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     keypoints=2, backbone_kwargs=BK, axis_aux=True, axis_hint=True)
    p.fit_normalizer(torch.randn(200, 6) * 0.3, torch.randn(200, p.action_dim) * 0.1)
    obs = _obs(B=2)
    batch = dict(obs, actions=torch.randn(2, 4, p.action_dim) * 0.1, focus_xy=torch.randn(2, 2, 2) * 0.1)
    loss, _ = p(batch)
    loss.backward()
    from models.policy import yaw_hints
    axes = torch.randn(2, 4, requires_grad=True)
    assert not yaw_hints(axes, obs["state"]).requires_grad        # no gradient through the hints
    noise = torch.randn(2, *p.chunk_shape)
    a = p.predict_action_chunk(obs, noise=noise)
    turned = dict(obs, state=obs["state"].clone())
    turned["state"][:, 3:5] = turned["state"][:, 3:5].flip(-1)   # another gripper yaw: other hints
    assert a.shape == (2, 4, p.action_dim) and not torch.allclose(p.predict_action_chunk(turned, noise=noise), a)
