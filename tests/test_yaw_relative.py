"""``PolicyConfig.yaw_relative`` (beyond the paper): the action head predicts each step's yaw as
the turn from the gripper's yaw at the observation, ``r = y conj(c)``, and the policy turns it
back, ``y = r c``.

Property tests of the two maps over every group element of several orders (odd and even) and
leading shapes, the flow target's invariance, end-to-end exactness (C_4 on random and on
simulator-rendered scenes), validation, save/load, and training and sampling for every variant.
"""
import math

import pytest
import torch

from cyclic import Rep
from models.equivariance import epsilon_eq
from models.policy import HOLD_WIDTH, YAW_RELATIVE_REP, PolicyConfig, build_policy
from sim.env import ACTION_REPS, STATE_REP

from test_grounding import BK, _obs, _random_weights, _scenes


def _unit_actions(shape, gen):
    """Random absolute actions ``(*shape, 6)`` whose yaw entries are unit (cos, sin) vectors."""
    a = torch.randn(*shape, 6, generator=gen) * 0.1
    t = (torch.rand(shape, generator=gen) * 2 - 1) * math.pi
    a[..., 3], a[..., 4] = torch.cos(t), torch.sin(t)
    return a


def _state(B, gen):
    s = torch.randn(B, 6, generator=gen) * 0.3
    t = (torch.rand(B, generator=gen) * 2 - 1) * math.pi
    s[:, 3], s[:, 4] = torch.cos(t), torch.sin(t)
    return s


def _policy(variant="equivla", u=4, **kw):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    p = build_policy(variant, u, control="absolute", fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     keypoints=2, backbone_kwargs=BK, yaw_relative=True, **kw)
    p.fit_normalizer(_state(200, g), _unit_actions((200, 4), g))
    return p


@pytest.mark.parametrize("u", [2, 3, 4, 5, 8])
@pytest.mark.parametrize("horizon", [1, 5])
def test_yaw_maps_are_inverse_and_the_head_side_is_invariant(u, horizon):
    """``yaw_from_head(yaw_to_head(a, s), s) == a``; rotating actions and state by any g of C_u
    (the env's action rep, ``sim.STATE_REP``) moves the head side by ``YAW_RELATIVE_REP`` (the
    yaw turn is invariant, the xy stays rho_1)."""
    p = _policy(u=u)
    g0 = torch.Generator().manual_seed(u)
    a, s = _unit_actions((3, horizon), g0), _state(3, g0)
    h = p.yaw_to_head(a, p.yaw_anchor(s))
    torch.testing.assert_close(p.yaw_from_head(h, p.yaw_anchor(s)), a, atol=1e-6, rtol=0)
    torch.testing.assert_close(h[..., 3:5].norm(dim=-1), torch.ones(3, horizon), atol=1e-6, rtol=0)
    act, st, head = Rep(ACTION_REPS["absolute"], u), Rep(STATE_REP, u), Rep(YAW_RELATIVE_REP, u)
    for g in range(u):
        hg = p.yaw_to_head(act.act(g, a), p.yaw_anchor(st.act(g, s)))
        torch.testing.assert_close(hg, head.act(g, h), atol=2e-6, rtol=0)
        torch.testing.assert_close(hg[..., 3:5], h[..., 3:5], atol=2e-6, rtol=0)


def test_the_head_target_is_the_turn_whatever_the_gripper_yaw():
    """Actions that turn the gripper by a fixed delta from wherever it points give one and the
    same head target (cos delta, sin delta): "keep turning by delta" is a constant to learn."""
    p = _policy()
    g = torch.Generator().manual_seed(3)
    s = _state(16, g)
    delta = 0.4
    gam = torch.atan2(s[:, 4], s[:, 3])
    a = _unit_actions((16, 1), g)
    a[:, 0, 3], a[:, 0, 4] = torch.cos(gam + delta), torch.sin(gam + delta)
    h = p.yaw_to_head(a, p.yaw_anchor(s))[:, 0, 3:5]
    torch.testing.assert_close(h, torch.tensor([[math.cos(delta), math.sin(delta)]]).expand(16, 2),
                               atol=1e-6, rtol=0)


def test_yaw_relative_c4_exact_end_to_end():
    """C_4 end to end (EquiVLA, grounded perception): the chunk rotates exactly with the scene
    on random observations and on simulator-rendered ones (noise rotated by ``rotate_noise``)."""
    p = _random_weights(_policy()).eval()
    for obs in (_obs(), _scenes()):
        r = epsilon_eq(p, obs)
        assert r["max"] < 1e-4 * max(r["scale"], 1.0), r
    # the noise lives on the head's side: rotating it as an action breaks the identity
    obs = _obs(B=2)
    noise = torch.randn(2, *p.chunk_shape)
    a0 = p.predict_action_chunk(obs, noise=noise)
    ag = p.predict_action_chunk(p.rotate_observation(obs, 1), noise=p.rotate_noise(noise, 1))
    torch.testing.assert_close(ag, p.rotate_actions(a0, 1), atol=1e-4, rtol=1e-4)
    wrong = p.predict_action_chunk(p.rotate_observation(obs, 1), noise=p.rotate_actions(noise, 1))
    assert not torch.allclose(wrong, p.rotate_actions(a0, 1), atol=1e-3)


def test_yaw_relative_is_validated():
    with pytest.raises(ValueError, match="yaw_relative needs control='absolute'"):
        PolicyConfig(control="relative", yaw_relative=True)
    assert PolicyConfig().yaw_relative is False
    p = build_policy("baseline", 4, control="absolute", fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     keypoints=2, backbone_kwargs=BK, yaw_relative=True)
    with pytest.raises(ValueError, match="unit"):          # yaw entries that are not (cos, sin)
        p.fit_normalizer(torch.randn(50, 6), torch.randn(50, 4, 6))


def test_yaw_relative_policy_saves_and_loads(tmp_path):
    from models.policy import from_pretrained, save_pretrained
    p = _random_weights(_policy(axis_aux=True, axis_hint=True)).eval()
    save_pretrained(p, tmp_path / "pol")
    q = from_pretrained(tmp_path / "pol")
    assert q.config.yaw_relative and str(q.head_action_rep) == YAW_RELATIVE_REP
    obs = _obs(B=2)
    noise = torch.randn(2, *p.chunk_shape)
    torch.testing.assert_close(q.predict_action_chunk(obs, noise=noise), p.predict_action_chunk(obs, noise=noise))


@pytest.mark.parametrize("variant", ["equivla", "equiactor", "baseline"])
def test_yaw_relative_trains_and_samples_for_every_variant(variant):
    """The loss backpropagates and the sampler returns actions of the env's layout; the head's
    yaw output is read relative to the gripper (a quarter-turned gripper turns it by a quarter)."""
    p = _policy(variant)
    g = torch.Generator().manual_seed(5)
    obs = _obs(B=2)
    obs["state"] = _state(2, g)
    batch = dict(obs, actions=_unit_actions((2, 4), g), focus_xy=torch.randn(2, 2, 2) * 0.1)
    loss, info = p(batch)
    loss.backward()
    assert math.isfinite(info["loss"])
    noise = torch.randn(2, *p.chunk_shape)
    a = p.predict_action_chunk(obs, noise=noise)
    assert a.shape == (2, 4, 6) and torch.isfinite(a).all()
    # the head's yaw output is read in the gripper's frame: the same head output with the
    # gripper turned by a quarter turn comes out turned by exactly that quarter turn
    s = obs["state"]
    x = torch.randn(2, 4, 6, generator=g)
    turned = s.clone()
    turned[:, 3], turned[:, 4] = -s[:, 4], s[:, 3]
    y0, y1 = p.yaw_from_head(x, p.yaw_anchor(s))[..., 3:5], p.yaw_from_head(x, p.yaw_anchor(turned))[..., 3:5]
    torch.testing.assert_close(y1, torch.stack([-y0[..., 1], y0[..., 0]], -1), atol=1e-6, rtol=0)


# ----------------------------------------------------------------------------- yaw_hint_anchor
def _hint_policy(variant="equivla", u=4):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    p = build_policy(variant, u, control="absolute", fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     keypoints=2, backbone_kwargs=BK, axis_aux=True, axis_hint=True, yaw_hint_anchor=True)
    p.fit_normalizer(_state(200, g), _unit_actions((200, 4), g))
    return p


def _hint_state(B, gen):
    """Raw states with unit yaws and finger widths drawn from open (0.08), holding a bar (0.02) or
    a block (0.047), and closed on nothing (0)."""
    s = _state(B, gen)
    s[:, 5] = torch.tensor([0.08, 0.02, 0.047, 0.0])[torch.randint(0, 4, (B,), generator=gen)]
    return s


def _unit_extra(B, gen, dim=12):
    """Head extra features whose last 8 entries are unit hint pairs (as :func:`yaw_hints` gives)."""
    e = torch.randn(B, dim, generator=gen)
    for i in range(4):
        t = (torch.rand(B, generator=gen) * 2 - 1) * math.pi
        e[:, dim - 8 + 2 * i], e[:, dim - 7 + 2 * i] = torch.cos(t), torch.sin(t)
    return e


def test_hint_anchor_picks_the_grasp_hint_unless_holding():
    """Open or closed on nothing: the grasp target ``c d_g``; holding a bar or a block: the place
    target ``c d_p`` (``HOLD_WIDTH``)."""
    p = _hint_policy()
    g = torch.Generator().manual_seed(2)
    s, e = _hint_state(64, g), _unit_extra(64, g)
    anchor = p.yaw_anchor(s, e)
    holding = (s[:, 5] > HOLD_WIDTH[0]) & (s[:, 5] < HOLD_WIDTH[1])
    assert holding.any() and (~holding).any()
    torch.testing.assert_close(anchor[holding], e[holding, -6:-4])
    torch.testing.assert_close(anchor[~holding], e[~holding, -8:-6])
    with pytest.raises(ValueError, match="axis_hint"):
        p.yaw_anchor(s, None)


@pytest.mark.parametrize("u", [2, 3, 4, 5, 8])
def test_hint_anchor_rotates_as_rho1_for_every_group_element(u):
    """Rotating state (``sim.STATE_REP``) and hints (their rho_1 targets; the invariant turns stay)
    by any g of C_u rotates the anchor by rho_1(g), so the head's yaw target is invariant."""
    p = _hint_policy(u=u)
    g0 = torch.Generator().manual_seed(u)
    s, e, a = _hint_state(16, g0), _unit_extra(16, g0), _unit_actions((16, 3), g0)
    st, r1 = Rep(STATE_REP, u), Rep("1xR1", u)
    act, head = Rep(ACTION_REPS["absolute"], u), Rep(YAW_RELATIVE_REP, u)
    anchor, h = p.yaw_anchor(s, e), p.yaw_to_head(a, p.yaw_anchor(s, e))
    torch.testing.assert_close(p.yaw_from_head(h, anchor), a, atol=1e-6, rtol=0)
    for g in range(u):
        eg = e.clone()
        eg[:, -8:-6], eg[:, -6:-4] = r1.act(g, e[:, -8:-6]), r1.act(g, e[:, -6:-4])
        ag = p.yaw_anchor(st.act(g, s), eg)
        torch.testing.assert_close(ag, r1.act(g, anchor), atol=2e-6, rtol=0)
        torch.testing.assert_close(p.yaw_to_head(act.act(g, a), ag), head.act(g, h), atol=2e-6, rtol=0)


def test_following_the_hint_is_the_heads_zero():
    """An open gripper commanded to the grasp hint's yaw gives the head target (1, 0) whatever
    the gripper's and the hint's yaws: "go to the hint" is a constant to learn."""
    p = _hint_policy()
    g = torch.Generator().manual_seed(4)
    s, e = _hint_state(32, g), _unit_extra(32, g)
    s[:, 5] = 0.08
    a = _unit_actions((32, 2), g)
    a[..., 3:5] = e[:, None, -8:-6]
    h = p.yaw_to_head(a, p.yaw_anchor(s, e))[..., 3:5]
    torch.testing.assert_close(h, torch.tensor([1.0, 0.0]).expand(32, 2, 2), atol=1e-6, rtol=0)


def test_hint_anchor_c4_exact_end_to_end():
    """C_4 end to end (EquiVLA, grounded perception, axis readout and hints) on random and on
    simulator-rendered scenes, with every finger-width case in the states."""
    p = _random_weights(_hint_policy()).eval()
    g = torch.Generator().manual_seed(6)
    for obs in (_obs(), _scenes()):
        obs = dict(obs, state=_hint_state(len(obs["instruction"]), g))
        r = epsilon_eq(p, obs)
        assert r["max"] < 1e-4 * max(r["scale"], 1.0), r


def test_hint_anchor_is_validated():
    with pytest.raises(ValueError, match="yaw_hint_anchor needs axis_hint"):
        PolicyConfig(control="absolute", keypoints=2, axis_aux=True, yaw_hint_anchor=True)
    with pytest.raises(ValueError, match="yaw_hint_anchor needs control='absolute'"):
        PolicyConfig(control="relative", axis_aux=True, axis_hint=True, yaw_hint_anchor=True)
    with pytest.raises(ValueError, match="choose one"):
        PolicyConfig(control="absolute", axis_aux=True, axis_hint=True, yaw_hint_anchor=True, yaw_relative=True)
    assert PolicyConfig().yaw_hint_anchor is False


@pytest.mark.parametrize("variant", ["equivla", "equiactor", "baseline"])
def test_hint_anchor_trains_samples_and_reloads(variant, tmp_path):
    from models.policy import from_pretrained, save_pretrained
    p = _hint_policy(variant)
    g = torch.Generator().manual_seed(5)
    obs = dict(_obs(B=2), state=_hint_state(2, g))
    batch = dict(obs, actions=_unit_actions((2, 4), g), focus_xy=torch.randn(2, 2, 2) * 0.1,
                 focus_axis=torch.randn(2, 2, 2))
    loss, info = p(batch)
    loss.backward()
    assert math.isfinite(info["loss"]) and math.isfinite(info["axis_loss"])
    p.eval()
    noise = torch.randn(2, *p.chunk_shape)
    a = p.predict_action_chunk(obs, noise=noise)
    assert a.shape == (2, 4, 6) and torch.isfinite(a).all()
    save_pretrained(p, tmp_path / "pol")
    q = from_pretrained(tmp_path / "pol")
    assert q.config.yaw_hint_anchor and str(q.head_action_rep) == YAW_RELATIVE_REP
    torch.testing.assert_close(q.predict_action_chunk(obs, noise=noise), a)


def test_hold_width_separates_holding_from_open_and_empty_in_expert_episodes():
    """``HOLD_WIDTH`` against the simulator: in expert episodes of ``align`` (a bar) and ``stack``
    (a block) the width is inside it on every step where the object to move is lifted 1 cm
    or more off its rest, and outside it before the first grasp."""
    import numpy as np
    from sim import scene as S
    from sim.env import TabletopEnv
    from sim.experts import run_episode
    for task, rest in (("align", S.BAR_HALF[2]), ("stack", S.BLOCK_HALF)):
        env = TabletopEnv(task, control="absolute", image_size=32)
        ep = run_episode(env, seed=7)
        env.close()
        assert ep["success"]
        w = ep["state"][:, 5]
        holding = (w > HOLD_WIDTH[0]) & (w < HOLD_WIDTH[1])
        m = env.unwrapped.spec_task.mover
        lifted = ep["object_pos"][:, m, 2] > rest + 0.01
        assert lifted.any() and (holding[lifted]).all(), task
        first_close = int(np.argmax(holding))
        assert first_close > 0 and not holding[:first_close].any()
