"""Tests for the rotation-symmetric MuJoCo tabletop (sim/)."""
import json
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import sim
from sim import data as D
from sim import scene as S
from sim.env import rot2

SHORT = list(sim.TASK_SPECS)  # place, pick_place, stack, align


def _mad(a, b):
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).mean())


# ----------------------------------------------------------------------------- API / gymnasium
def test_registration_and_reps():
    assert len(sim.TASKS) >= 3
    for t in sim.TASKS:
        assert t in gym.registry
    assert sim.STATE_REP == "1xR1 + 1x0 + 1xR1 + 1x0"
    assert sim.ACTION_REPS == {"relative": "1xR1 + 3x0", "absolute": "1xR1 + 1x0 + 1xR1 + 1x0"}
    import os
    assert os.environ.get("MUJOCO_GL")


@pytest.mark.parametrize("gym_id", sim.TASKS)
def test_check_env(gym_id):
    from gymnasium.utils.env_checker import check_env
    env = gym.make(gym_id, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert obs["top"].shape == (64, 64, 3) and obs["top"].dtype == np.uint8
    assert obs["wrist"].shape == (64, 64, 3)
    assert obs["state"].shape == (6,) and obs["state"].dtype == np.float32
    assert isinstance(obs["instruction"], str) and len(obs["instruction"]) > 5
    K = len(info["object_kinds"])
    assert info["object_pos"].shape == (K, 3) and info["object_yaw"].shape == (K,)
    assert info["focus_xy"].shape == (2, 2) and info["focus_xy"].dtype == np.float32
    assert env.render().shape == (64, 64, 3)
    env.close()


def test_absolute_control_and_image_size():
    from gymnasium.utils.env_checker import check_env
    env = gym.make("EquiVLA/Stack-v0", control="absolute", image_size=32).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # absolute actions are in metres (z in [Z_MIN, Z_MAX]), not a normalised box
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space")
        check_env(env)
    obs, _ = env.reset(seed=1)
    assert obs["top"].shape == (32, 32, 3)
    tgt = np.array([0.05, -0.03, 0.15, 0.0, 1.0, -1.0], np.float32)
    for _ in range(10):
        obs, *_ = env.step(tgt)
    np.testing.assert_allclose(obs["state"][:5], tgt[:5], atol=1e-5)


def test_instructions_name_colours():
    env = sim.TabletopEnv("pick_place")
    _, info = env.reset(seed=5)
    c = info["object_colors"]
    assert env.instruction == f"put the {c[0]} block on the {c[1]} pad"
    np.testing.assert_allclose(info["focus_xy"], info["object_pos"][[0, 1], :2], atol=1e-6)


def test_reset_determinism():
    a, b = sim.TabletopEnv("align"), sim.TabletopEnv("align")
    oa, ia = a.reset(seed=42)
    ob, ib = b.reset(seed=42)
    assert np.array_equal(oa["top"], ob["top"]) and oa["instruction"] == ob["instruction"]
    np.testing.assert_array_equal(ia["object_pos"], ib["object_pos"])
    act = np.array([0.01, -0.02, -0.01, 0.1, 0.5], np.float32)
    for _ in range(3):
        oa, *_ = a.step(act)
        ob, *_ = b.step(act)
    assert np.array_equal(oa["top"], ob["top"])
    _, ic = b.reset(seed=43)
    assert not np.allclose(ia["object_pos"], ic["object_pos"])


def test_bad_actions_raise():
    env = sim.TabletopEnv("pick_place")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        env.step(np.zeros(6, np.float32))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0, np.nan, 0, 0, 0], np.float32))
    with pytest.raises(ValueError, match="control"):
        sim.TabletopEnv("pick_place", control="joint")
    with pytest.raises(ValueError, match="unknown task"):
        sim.TabletopEnv("juggle")


def test_workspace_clipping_is_a_disk():
    env = sim.TabletopEnv("pick_place")
    env.reset(seed=0)
    d = np.array([1.0, 1.0]) / math.sqrt(2) * sim.env.MAX_DXY
    for _ in range(20):
        obs, *_ = env.step(np.array([d[0], d[1], 0.2, 0, -1], np.float32))
    assert abs(np.linalg.norm(obs["state"][:2]) - S.WORKSPACE_RADIUS) < 1e-5
    assert abs(obs["state"][2] - S.Z_MAX) < 1e-6


def test_physics_blowup_sets_flag_not_crash(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # mujoco writes MUJOCO_LOG.TXT into the working directory
    env = sim.TabletopEnv("stack")
    env.reset(seed=0)
    st = env.get_state()
    st["qvel"][:] = 1e12
    env.set_state(st)
    obs, r, term, trunc, info = env.step(np.zeros(5, np.float32))
    assert info["physics_error"] and term
    assert env.observation_space.contains(obs)


def test_time_limit_truncates():
    env = sim.TabletopEnv("pick_place", max_steps=3)
    env.reset(seed=0)
    out = [env.step(np.zeros(5, np.float32)) for _ in range(3)]
    assert out[-1][3] and not out[-1][2] and not out[0][3]


def test_async_vector_env():
    """The vector env returns each worker's observation intact, the instruction string included
    (gymnasium's shared-memory path once turned every instruction into "aaaa...")."""
    envs = sim.make_vec_env("pick_place", 2)
    try:
        obs, info = envs.reset(seed=[0, 1])
        assert obs["top"].shape == (2, 64, 64, 3) and len(obs["instruction"]) == 2
        want = []
        for s in (0, 1):
            env = sim.TabletopEnv("pick_place")
            o, _ = env.reset(seed=s)
            want.append(o)
            env.close()
        assert list(obs["instruction"]) == [w["instruction"] for w in want]
        assert all(i.startswith("put the ") for i in obs["instruction"])
        np.testing.assert_array_equal(obs["top"][1], want[1]["top"])
        obs, r, te, tr, info = envs.step(np.zeros((2, 5), np.float32))
        assert obs["state"].shape == (2, 6)
        assert list(obs["instruction"]) == [w["instruction"] for w in want]
    finally:
        envs.close()


def test_vector_env_reset_after_an_ended_episode_is_not_overridden():
    """After an episode ends, reset(seed=s) then step(a) must be exactly a fresh env's reset(seed=s)
    and step(a).  gymnasium 1.4's next-step autoreset (with shared_memory=False) instead reset the
    worker again, unseeded, on that first step: every evaluation episode after a worker's first ran
    on another scene with its first action dropped."""
    envs = sim.make_vec_env("place", 1, max_steps=2)
    a = np.array([[0.02, -0.01, -0.01, 0.05, 1.0]], np.float32)
    try:
        envs.reset(seed=[0])
        for _ in range(2):
            _, _, te, tr, _ = envs.step(a)
        assert (te | tr)[0]  # the first episode has ended (time limit)
        envs.reset(seed=[1])
        obs, *_ = envs.step(a)
        env = sim.TabletopEnv("place", max_steps=2)
        env.reset(seed=1)
        want, *_ = env.step(a[0])
        env.close()
        np.testing.assert_array_equal(obs["state"][0], want["state"])
        np.testing.assert_array_equal(obs["top"][0], want["top"])
        assert obs["instruction"][0] == want["instruction"]
    finally:
        envs.close()


def test_narrow_distribution_options():
    env = sim.TabletopEnv("stack", sector=(0.0, math.pi), yaw_range=(0.0, 0.1))
    for s in range(5):
        _, info = env.reset(seed=s)
        ang = np.arctan2(info["object_pos"][:, 1], info["object_pos"][:, 0])
        assert np.all((ang >= -1e-6) & (ang <= math.pi + 1e-6))
        y = np.mod(info["object_yaw"], 2 * np.pi)
        assert np.all(y <= 0.1 + 1e-4)
        assert np.all(np.linalg.norm(info["object_pos"][:, :2], axis=1) <= S.POS_RADIUS + 1e-6)


def test_gripper_start_disk():
    """The gripper starts above a random point of the start disk (in the scene's sector), the
    same for a given seed; start_radius=0 is the table centre and keeps the object layout."""
    env = sim.TabletopEnv("place", sector=(0.0, math.pi / 2))
    starts = []
    for s in range(20):
        obs, _ = env.reset(seed=s)
        xy = obs["state"][:2]
        assert np.linalg.norm(xy) <= sim.env.START_RADIUS + 1e-6
        assert xy[0] >= -1e-6 and xy[1] >= -1e-6
        assert obs["state"][2] == pytest.approx(0.2, abs=2e-3)
        starts.append(xy)
    assert np.std(np.stack(starts), axis=0).min() > 0.01          # really spread out
    o1, _ = env.reset(seed=3)
    np.testing.assert_allclose(o1["state"][:2], starts[3], atol=1e-6)
    c = sim.TabletopEnv("place", sector=(0.0, math.pi / 2), start_radius=0.0)
    oc, ic = c.reset(seed=3)
    np.testing.assert_allclose(oc["state"][:2], 0.0, atol=1e-6)
    _, i1 = env.reset(seed=3)
    np.testing.assert_array_equal(ic["object_pos"], i1["object_pos"])  # same layout either way
    with pytest.raises(ValueError, match="start_radius"):
        sim.TabletopEnv("place", start_radius=0.5)


# ----------------------------------------------------------------------------- camera geometry
def test_top_camera_orientation_and_framing():
    """Image right = world +x, image up = world +y; workspace inside the inscribed circle."""
    env = sim.TabletopEnv("stack", image_size=64)
    obs, info = env.reset(seed=2)
    base = obs["top"]
    st = env.get_state()
    qa = st["free_qpos_adr"][1]  # object 0 (index 0 is the gripper)
    st["qpos"][qa + 2] = -0.3    # hide object 0 under the table
    env.set_state(st)
    hidden = env._render_cam("top")
    diff = np.abs(base.astype(int) - hidden.astype(int)).sum(-1) > 30
    rows, cols = np.nonzero(diff)
    x, y, z = info["object_pos"][0]
    scale = S.TOP_CAM_HEIGHT / (S.TOP_CAM_HEIGHT - (z + S.BLOCK_HALF))
    exp_col = (x * scale / S.TOP_HALF_WIDTH + 1) / 2 * 64
    exp_row = (1 - y * scale / S.TOP_HALF_WIDTH) / 2 * 64
    assert abs(cols.mean() + 0.5 - exp_col) < 2.0 and abs(rows.mean() + 0.5 - exp_row) < 2.0
    # framing: farthest object content radius fits inside the image circle
    assert S.POS_RADIUS + S.KINDS["marker"]["radius"] <= S.TOP_HALF_WIDTH + 1e-9
    assert S.TABLE_RADIUS > S.TOP_HALF_WIDTH * math.sqrt(2)  # table fills the frame
    assert S.BLOCK_HALF * 2 / (2 * S.TOP_HALF_WIDTH) * 64 > 6  # a block is > 6 px wide


# ----------------------------------------------------------------------------- rotation operator
def _state_close(a, b, atol=1e-9):
    for k in ("qpos", "qvel", "mocap_pos", "target"):
        x, y = np.array(a[k]), np.array(b[k])
        if k == "qpos":  # quaternions may differ by sign
            for qa in a["free_qpos_adr"]:
                q1, q2 = x[qa + 3:qa + 7].copy(), y[qa + 3:qa + 7].copy()
                if np.dot(q1, q2) < 0:
                    y[qa + 3:qa + 7] = -q2
        if k == "target":
            x[3], y[3] = 0.0, float(sim.wrap_angle(y[3] - x[3]))
        np.testing.assert_allclose(x, y, atol=atol, err_msg=k)
    qa, qb = a["mocap_quat"][0], b["mocap_quat"][0]
    assert abs(abs(np.dot(qa, qb)) - 1) < 1e-9


@pytest.mark.parametrize("g,h", [(0.3, 1.1), (math.pi / 2, math.pi), (5.0, 4.0), (-2.0, 0.7)])
def test_rotate_state_composition(g, h):
    env = sim.TabletopEnv("stack")
    env.reset(seed=7)
    for _ in range(3):
        env.step(np.array([0.02, 0.01, -0.02, 0.2, 0.3], np.float32))
    st = env.get_state()
    _state_close(sim.rotate_state(sim.rotate_state(st, g), h), sim.rotate_state(st, g + h))


def test_rotate_state_identity_and_inverse():
    env = sim.TabletopEnv("align")
    env.reset(seed=3)
    env.step(np.array([0.02, 0.01, -0.02, 0.2, 0.3], np.float32))
    st = env.get_state()
    r = sim.rotate_state(st, 2 * math.pi)
    for k in ("qpos", "qvel", "mocap_pos", "mocap_quat", "target"):
        np.testing.assert_array_equal(r[k], st[k])
    _state_close(sim.rotate_state(sim.rotate_state(st, 1.234), -1.234), st)
    # positions rotate as rho_1, heights invariant
    r = sim.rotate_state(st, 0.7)
    qa = st["free_qpos_adr"][1]
    np.testing.assert_allclose(r["qpos"][qa:qa + 2], rot2(0.7) @ st["qpos"][qa:qa + 2])
    assert r["qpos"][qa + 2] == st["qpos"][qa + 2]


def test_reset_rotation_equals_rotate_state():
    env = sim.TabletopEnv("pick_place")
    env.reset(seed=11)
    st = sim.rotate_state(env.get_state(), 0.9)
    env.reset(seed=11, options={"rotation": 0.9})
    _state_close(env.get_state(), st, atol=1e-12)


@pytest.mark.parametrize("task", SHORT)
def test_rendered_image_equivariance_90(task):
    env = sim.TabletopEnv(task)
    o0, i0 = env.reset(seed=4)
    for k in (1, 2, 3):
        ok, ik = env.reset(seed=4, options={"rotation": k * math.pi / 2})
        assert _mad(np.rot90(o0["top"], k=k, axes=(0, 1)), ok["top"]) < 0.5
        assert _mad(o0["wrist"], ok["wrist"]) < 0.5
        np.testing.assert_allclose(ok["state"][:2], rot2(k * math.pi / 2) @ o0["state"][:2],
                                   atol=1e-6)
        np.testing.assert_allclose(ok["state"][3:5], rot2(k * math.pi / 2) @ o0["state"][3:5],
                                   atol=1e-6)
        np.testing.assert_allclose(ik["focus_xy"], i0["focus_xy"] @ rot2(k * math.pi / 2).T,
                                   atol=1e-6)
    assert _mad(o0["top"], env.reset(seed=5)[0]["top"]) > 1.0  # the comparison is not vacuous


# ----------------------------------------------------------------------------- experts
@pytest.mark.parametrize("task", SHORT)
def test_expert_succeeds(task):
    env = sim.TabletopEnv(task)
    results = [sim.run_episode(env, s, record=False) for s in range(3)]
    assert all(r["success"] for r in results), [r["length"] for r in results]
    assert all(20 <= r["length"] <= 100 for r in results)


@pytest.mark.parametrize("task", SHORT)
@pytest.mark.parametrize("theta", [math.pi / 2, math.radians(37)])
@pytest.mark.parametrize("control", ["relative", "absolute"])
def test_expert_equivariance(task, theta, control):
    env = sim.TabletopEnv(task, control=control)
    a0 = sim.run_episode(env, 8, record=True)
    a1 = sim.run_episode(env, 8, options={"rotation": theta}, record=True)
    n = min(20, a0["length"], a1["length"])
    R = rot2(theta)
    rel0, rel1 = a0["actions_relative"][:n], a1["actions_relative"][:n]
    np.testing.assert_allclose(rel1[:, :2], rel0[:, :2] @ R.T, atol=1e-4)
    np.testing.assert_allclose(rel1[:, 2:], rel0[:, 2:], atol=1e-4)
    ab0, ab1 = a0["actions_absolute"][:n], a1["actions_absolute"][:n]
    np.testing.assert_allclose(ab1[:, :2], ab0[:, :2] @ R.T, atol=1e-4)
    np.testing.assert_allclose(ab1[:, 3:5], ab0[:, 3:5] @ R.T, atol=1e-4)
    np.testing.assert_allclose(ab1[:, [2, 5]], ab0[:, [2, 5]], atol=1e-4)
    assert a0["success"] and a1["success"]


def test_expert_demos_are_diverse():
    env = sim.TabletopEnv("pick_place")
    lens = {sim.run_episode(env, 0, expert_seed=s, record=False)["length"] for s in range(4)}
    assert len(lens) > 1


# ----------------------------------------------------------------------------- datasets
@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos") / "stack"
    summary = sim.collect.collect("stack", 5, root, workers=1, episodes_per_shard=2,
                                  progress=False)
    return root, summary


def test_collect_summary_and_index(small_dataset):
    root, s = small_dataset
    for k in ("task", "episodes", "success_rate", "steps", "seconds", "failures"):
        assert k in s
    assert s["task"] == "stack" and s["episodes"] == 5 and s["success_rate"] == 1.0
    idx = json.loads((root / "index.json").read_text())
    assert idx["control"] == "relative" and idx["fps"] == 10 and idx["image_size"] == 64
    assert len(idx["shards"]) == 3 and all(len(x["sha256"]) == 64 for x in idx["shards"])
    assert sorted(e["seed"] for e in idx["episodes"]) == [0, 1, 2, 3, 4]
    assert not list(root.glob("*.tmp"))


def test_dataset_round_trip(small_dataset):
    root, _ = small_dataset
    env = sim.TabletopEnv("stack")
    ep = sim.run_episode(env, 2, record=True)
    ds = D.DemoDataset(root, horizon=8, control="relative", obs_window=2)
    e = ds.seeds.index(2)
    st, L = ds.episode_start[e], ds.episode_length[e]
    assert L == ep["length"] and ds.instructions[e] == ep["instruction"]
    np.testing.assert_array_equal(ds.top[st:st + L], ep["top"])
    np.testing.assert_array_equal(ds.actions_absolute[st:st + L], ep["actions_absolute"])
    # sample structure and padding
    smp = ds[int(st + L - 3)]
    assert smp["top"].shape == (2, 64, 64, 3) and smp["actions"].shape == (8, 5)
    assert smp["action_pad"].tolist() == [False] * 3 + [True] * 5
    np.testing.assert_array_equal(smp["actions"][3:], np.repeat(ep["actions_relative"][-1:], 5, 0))
    first = ds[int(st)]
    np.testing.assert_array_equal(first["top"][0], first["top"][1])  # window padded at start
    assert first["task"] == "stack" and first["state"].shape == (6,)
    dsa = D.DemoDataset(root, horizon=4, control="absolute")
    assert dsa[0]["actions"].shape == (4, 6)
    # relative and absolute actions are consistent: abs_t = state_t pose + rel_t
    np.testing.assert_allclose(ep["actions_absolute"][:, :3],
                               ep["state"][:, :3] + ep["actions_relative"][:, :3], atol=1e-5)
    assert ds.frames()["top"].shape[0] == len(ds)


def test_data_fraction(small_dataset):
    root, _ = small_dataset
    d40 = D.DemoDataset(root, data_fraction=0.4)
    d100 = D.DemoDataset(root)
    assert d40.num_episodes == 2 and d100.num_episodes == 5
    assert set(d40.seeds) <= set(d100.seeds)


def test_checksum_and_missing_shard_errors(small_dataset, tmp_path):
    import shutil
    root, _ = small_dataset
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    shard = bad / "shard_00001.safetensors"
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(D.DatasetError, match="shard_00001"):
        D.DemoDataset(bad)
    shard.write_bytes(bytes(raw[: len(raw) // 3]))  # truncated
    with pytest.raises(D.DatasetError, match="shard_00001"):
        D.DemoDataset(bad)
    shard.unlink()
    with pytest.raises(D.DatasetError, match="missing.*shard_00001"):
        D.DemoDataset(bad)
    with pytest.raises(D.DatasetError, match="index"):
        D.DemoDataset(tmp_path / "nothing")


def test_interrupted_collection_is_safe_and_resumes(tmp_path, monkeypatch):
    root = tmp_path / "pp"
    calls = {"n": 0}
    real = D.write_shard

    def flaky(path, arrays):
        calls["n"] += 1
        if calls["n"] >= 2:  # the process "dies" half-way through writing the second shard
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_bytes(b"partial")
            raise KeyboardInterrupt
        return real(path, arrays)

    monkeypatch.setattr(D, "write_shard", flaky)
    with pytest.raises(KeyboardInterrupt):
        sim.collect.collect("pick_place", 4, root, workers=1, episodes_per_shard=2,
                            progress=False)
    idx = json.loads((root / "index.json").read_text())
    assert len(idx["shards"]) == 1 and not (root / "shard_00001.safetensors").exists()
    assert D.DemoDataset(root).num_episodes == 2  # what is indexed is readable
    monkeypatch.setattr(D, "write_shard", real)
    s = sim.collect.collect("pick_place", 4, root, workers=1, episodes_per_shard=2,
                            progress=False)
    assert s["new_episodes"] == 2 and s["episodes"] == 4
    # the dead run's temp file is not the rerun's to delete (it only removes its own): it is reported
    assert [p.name for p in root.glob("*.tmp")] == ["shard_00001.safetensors.tmp"]
    assert s["leftover_files"] == ["shard_00001.safetensors.tmp"]
    assert sorted(D.DemoDataset(root).seeds) == [0, 1, 2, 3]
    with pytest.raises(D.DatasetError, match="resume"):
        sim.collect.collect("pick_place", 4, root, control="absolute", workers=1,
                            progress=False)


def test_collect_rejects_eval_seeds(tmp_path):
    with pytest.raises(ValueError, match="seeds"):
        sim.collect.collect("stack", 2, tmp_path / "x", seed_start=sim.EVAL_SEED_BASE - 1,
                            progress=False)


def test_scene_frames_put_the_gripper_anywhere():
    """sim.collect.scene_frames: one rendered frame per seed, the gripper at random points of the
    workspace disk (so it is rarely on the block, unlike in demonstrations), focus_xy from the
    env, and only training seeds."""
    from sim import scene as S
    from sim.collect import scene_frames
    f = scene_frames("place", 6, seed_start=500_000, image_size=32)
    assert f["top"].shape == (6, 32, 32, 3) and f["top"].dtype == np.uint8
    assert f["wrist"].shape == (6, 32, 32, 3) and f["state"].shape == (6, 6) and f["focus_xy"].shape == (6, 2, 2)
    assert len(f["instruction"]) == 6 and all("block" in s for s in f["instruction"])
    assert (np.linalg.norm(f["state"][:, :2], axis=1) <= S.WORKSPACE_RADIUS + 1e-6).all()
    assert np.ptp(f["state"][:, 0]) > 0.02 and np.ptp(f["state"][:, 2]) > 0.01  # xy and height vary
    env = sim.TabletopEnv("place", image_size=32)
    _, info = env.reset(seed=500_003)
    np.testing.assert_allclose(f["focus_xy"][3], info["focus_xy"], atol=1e-6)
    assert f["instruction"][3] == env.instruction
    env.close()
    g = scene_frames("place", 6, seed_start=500_000, image_size=32)
    assert np.array_equal(f["top"], g["top"])  # deterministic
    with pytest.raises(ValueError, match="seeds"):
        scene_frames("place", 2, seed_start=sim.EVAL_SEED_BASE)
    with pytest.raises(ValueError, match="n must"):
        scene_frames("place", 0)


def test_scene_frames_progress_bar_and_summary(capsys):
    """scene_frames draws a tqdm bar on stderr and ends with a one-line summary (default);
    ``progress=False`` writes nothing there; the frames are the same either way."""
    from sim.collect import scene_frames
    quiet = scene_frames("place", 2, seed_start=500_000, image_size=16, progress=False)
    assert capsys.readouterr().err == ""
    shown = scene_frames("place", 2, seed_start=500_000, image_size=16)
    err = capsys.readouterr().err
    assert "render place" in err and err.rstrip().splitlines()[-1].startswith("rendered 2 scenes in ")
    assert np.array_equal(quiet["top"], shown["top"]) and np.array_equal(quiet["state"], shown["state"])


def test_place_gripper_teleports_and_checks_its_input():
    """TabletopEnv.place_gripper moves the commanded pose and the welded gripper body without
    stepping physics (objects stay put), and the wrist camera sees the difference."""
    env = sim.TabletopEnv("place", image_size=32)
    with pytest.raises(RuntimeError, match="reset"):
        env.place_gripper([0.0, 0.0, 0.1])
    obs0, info0 = env.reset(seed=7)
    obs = env.place_gripper([0.08, -0.05, 0.12], yaw=0.5)
    np.testing.assert_allclose(env.target_pose, [0.08, -0.05, 0.12, 0.5], atol=1e-9)
    np.testing.assert_allclose(obs["state"][:3], [0.08, -0.05, 0.12], atol=1e-6)
    ee = env.data.xpos[env.model.body("ee").id]
    assert np.linalg.norm(ee[:2] - [0.08, -0.05]) < 0.02  # the body itself moved, not only the target
    np.testing.assert_allclose(env.object_poses()[0], info0["object_pos"], atol=1e-6)
    assert not np.array_equal(obs["wrist"], obs0["wrist"])
    for bad in ([0.0, 0.0], [0.0, float("nan"), 0.1], [0.0, 0.0, 5.0]):
        with pytest.raises(ValueError, match="place_gripper"):
            env.place_gripper(bad)
    with pytest.raises(ValueError, match="yaw"):
        env.place_gripper([0.0, 0.0, 0.1], yaw=float("inf"))
    env.close()


def test_evaluation_env_replays_demonstrations_exactly(tmp_path):
    """Train/eval consistency, end to end: the vector env the evaluation uses, reset with a
    demonstration's seed, shows the recorded first frame and instruction, and replaying the
    recorded actions reproduces every recorded frame and succeeds, for consecutive episodes on
    one worker (the two evaluation bugs of 2026-12-13/16 each break this)."""
    from sim.collect import collect
    from safetensors.numpy import load_file

    out = tmp_path / "demos"
    collect("place", 2, str(out), control="relative", env_kwargs={"start_radius": 0.1}, progress=False)
    idx = json.loads((out / "index.json").read_text())
    envs = sim.make_vec_env("place", 1, control="relative", **idx["env_kwargs"])
    try:
        for ep in idx["episodes"]:
            d = load_file(str(out / ep["shard"]))
            rows = np.nonzero(d["episode"] == ep["id"])[0]
            obs, info = envs.reset(seed=[ep["seed"]])
            assert obs["instruction"][0] == ep["instruction"]
            success = False
            for r in rows:
                np.testing.assert_array_equal(obs["top"][0], d["top"][r])
                np.testing.assert_array_equal(obs["state"][0], d["state"][r])
                obs, _, te, tr, info = envs.step(d["actions_relative"][r][None])
                success |= bool(np.asarray(info["success"])[0])
            assert success and te[0]
    finally:
        envs.close()
