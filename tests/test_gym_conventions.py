"""gymnasium conventions of the tabletop (issue 22, item 5): render size and camera apart from the
observation size, the registered time limit (one limit: the env's own truncation equals
gymnasium's TimeLimit), gym.make_vec on the registered ids, gymnasium seeding, check_env."""
import warnings

import gymnasium as gym
import numpy as np
import pytest

import sim


def test_render_size_and_camera_are_separate_from_observations():
    env = gym.make("EquiVLA/Place-v0", render_mode="rgb_array", width=480, height=480)
    obs, _ = env.reset(seed=3)
    assert obs["top"].shape == (64, 64, 3) and obs["wrist"].shape == (64, 64, 3)
    img = env.render()
    assert img.shape == (480, 480, 3) and img.dtype == np.uint8
    # the same view as the observation: 480 px averaged down 2x to 240 vs a 240 px render of top
    big = env.unwrapped.render_view("top").astype(float)
    assert np.array_equal(big, img)
    e2 = sim.TabletopEnv("place", width=240, height=240)
    e2.reset(seed=3)
    mid = e2.render_view().astype(float)
    half = big.reshape(240, 2, 240, 2, 3).mean(axis=(1, 3))
    assert np.abs(half - mid).mean() < 6.0
    assert e2.render() is None                                     # render_mode None: nothing
    np.testing.assert_array_equal(sim.TabletopEnv("place").reset(seed=3)[0]["top"], obs["top"])
    e2.close()
    env.close()
    w = gym.make("EquiVLA/Place-v0", render_mode="rgb_array", width=96, height=72, camera="wrist")
    w.reset(seed=3)
    wi = w.render()
    assert wi.shape == (72, 96, 3)
    assert np.abs(wi.astype(float) - w.unwrapped.render_view("top").astype(float)).mean() > 5  # another view
    w.close()


@pytest.mark.parametrize("kw, word", [({"camera": "side"}, "camera"), ({"width": 0}, "width"),
                                      ({"height": -3}, "height"), ({"width": 2.5}, "width"),
                                      ({"max_steps": 0}, "max_steps"), ({"image_size": True}, "image_size")])
def test_bad_render_and_limit_arguments_raise(kw, word):
    with pytest.raises(ValueError, match=word):
        sim.TabletopEnv("place", **kw)


def test_registered_time_limit_is_the_task_spec():
    for spec in sim.TASK_SPECS.values():
        assert gym.spec(spec.gym_id).max_episode_steps == spec.max_steps
        env = gym.make(spec.gym_id)
        assert env.spec.max_episode_steps == spec.max_steps == env.unwrapped.max_steps
        env.close()


def test_wrapped_and_bare_env_truncate_identically():
    """gym.make (TimeLimit at the same limit) and a bare TabletopEnv return the same steps, truncated
    from exactly step max_steps on, with no second count: the rollout (vector env of gym.make envs)
    and expert collection (bare env) see one episode end."""
    n = 5
    wrapped = gym.make("EquiVLA/Place-v0", max_steps=n, max_episode_steps=n)
    bare = sim.TabletopEnv("place", max_steps=n)
    wrapped.reset(seed=9)
    bare.reset(seed=9)
    expert = sim.make_expert("place", seed=9)
    obs, info = bare.reset(seed=9)
    expert.reset(obs, info)
    wrapped.reset(seed=9)
    for t in range(1, n + 1):
        a = expert.act(obs, info)
        ow, rw, tw, trw, iw = wrapped.step(a)
        obs, r, te, tr, info = bare.step(a)
        assert (rw, tw, trw) == (r, te, tr)
        np.testing.assert_array_equal(ow["state"], obs["state"])
        assert tr == (t >= n)
    with pytest.raises(ValueError, match="disagree"):
        sim.env.time_limit_kwargs("place", {"max_steps": 5, "max_episode_steps": 6})
    assert sim.env.time_limit_kwargs("place", {"max_steps": 7}) == {"max_steps": 7, "max_episode_steps": 7}
    assert sim.env.time_limit_kwargs("place", {})["max_episode_steps"] == sim.task_spec("place").max_steps


def test_make_vec_on_registered_ids():
    """gym.make_vec's default mode is the registered vector_entry_point (sim.make_vec_env: the
    instruction strings intact); the sync mode works too; both match single envs seed by seed."""
    want = []
    for s in (5, 6):
        e = sim.TabletopEnv("place")
        o, _ = e.reset(seed=s)
        want.append(o)
        e.close()
    for mode in (None, "sync"):
        kw = {} if mode is None else {"vectorization_mode": mode}
        v = gym.make_vec("EquiVLA/Place-v0", num_envs=2, max_steps=3, **kw)
        try:
            obs, _ = v.reset(seed=5)      # gymnasium: env i gets seed 5 + i
            assert list(obs["instruction"]) == [w["instruction"] for w in want]
            np.testing.assert_array_equal(obs["top"][1], want[1]["top"])
            for t in range(3):
                _, _, te, tr, _ = v.step(np.zeros((2, 5), np.float32))
            assert tr.all() and not te.any()
        finally:
            v.close()


def test_seeding_follows_gymnasium():
    """reset(seed=s) fixes the scene; unseeded resets continue the seeded generator."""
    a, b = sim.TabletopEnv("pick_place"), sim.TabletopEnv("pick_place")
    _, i1 = a.reset(seed=21)
    _, i2 = a.reset()
    _, i3 = a.reset()
    _, j1 = b.reset(seed=21)
    _, j2 = b.reset()
    _, j3 = b.reset()
    for x, y in ((i1, j1), (i2, j2), (i3, j3)):
        np.testing.assert_array_equal(x["object_pos"], y["object_pos"])
        assert x["object_colors"] == y["object_colors"]
    assert not np.allclose(i1["object_pos"], i2["object_pos"])    # the stream moves on
    assert not np.allclose(i2["object_pos"], i3["object_pos"])
    _, k1 = a.reset(seed=21)                                       # re-seeding restarts it
    np.testing.assert_array_equal(k1["object_pos"], i1["object_pos"])
    assert i1["seed"] == 21 and i2["seed"] == -1


def test_check_env_with_a_render_size():
    from gymnasium.utils.env_checker import check_env
    env = gym.make("EquiVLA/Place-v0", render_mode="rgb_array", width=128, height=96, camera="wrist")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()
