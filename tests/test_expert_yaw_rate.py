"""``yaw_rate`` of the scripted experts (``sim.experts.Expert``): the largest yaw turn per step.

With the env's limit (``MAX_DYAW``, the default) the expert is on the object's axis within 1-4
steps of the start, so almost no demonstration frame shows the gripper off it.  A smaller rate
spreads the turn over the approach.  Tests: the turn per step is bounded and the episodes still
succeed; the default is the old expert exactly; the expert stays equivariant; train.py never
trains on a collection of another rate (recording and resuming: test_collection_settings)."""
import math

import numpy as np
import pytest

import sim
from scenes import assert_absolute_actions_rotate
from sim.data import read_index
from sim.env import MAX_DYAW
from sim.experts import check_yaw_rate


@pytest.mark.parametrize("task", ["align", "stack"])
def test_the_turn_per_step_is_bounded_and_the_episode_succeeds(task):
    env = sim.TabletopEnv(task, control="absolute", image_size=32)
    ep = sim.run_episode(env, 3, yaw_rate=0.1)
    assert ep["success"]
    dyaw = np.abs(ep["actions_relative"][:, 3])
    assert dyaw.max() <= 0.1 + 1e-6
    default = sim.run_episode(env, 3)
    assert default["success"] and np.abs(default["actions_relative"][:, 3]).max() <= MAX_DYAW + 1e-6
    # the gripper is off the object's axis for longer: more frames a readout of the axis can learn from
    m = env.unwrapped.spec_task.mover
    period = math.pi if task == "align" else math.pi / 2

    def off(e):
        g = np.arctan2(e["state"][:, 4], e["state"][:, 3])
        d = np.abs((g - e["object_yaw"][:, m] + period / 2) % period - period / 2)
        return int((d > math.radians(10)).sum())
    assert off(ep) >= off(default)
    env.close()


def test_the_default_is_the_env_limit_exactly():
    env = sim.TabletopEnv("align", control="absolute", image_size=32)
    a = sim.run_episode(env, 5)
    b = sim.run_episode(env, 5, yaw_rate=MAX_DYAW)
    env.close()
    np.testing.assert_array_equal(a["actions_absolute"], b["actions_absolute"])
    np.testing.assert_array_equal(a["top"], b["top"])


@pytest.mark.parametrize("theta", [math.pi / 2, math.radians(37)])
def test_a_slow_expert_is_equivariant(theta):
    env = sim.TabletopEnv("align", control="absolute", image_size=32)
    a0 = sim.run_episode(env, 8, yaw_rate=0.1)
    a1 = sim.run_episode(env, 8, options={"rotation": theta}, yaw_rate=0.1)
    env.close()
    n = min(25, a0["length"], a1["length"])
    assert_absolute_actions_rotate(a0["actions_absolute"][:n], a1["actions_absolute"][:n], theta)


@pytest.mark.parametrize("bad", [0, -0.1, MAX_DYAW + 0.01, float("nan"), True, "0.1"])
def test_bad_rates_are_refused(bad):
    with pytest.raises(ValueError, match="yaw_rate"):
        check_yaw_rate(bad)


def test_train_refuses_a_dataset_of_another_rate(tmp_path):
    from scripts import load_script
    train = load_script("train.py")
    with pytest.raises((ValueError, SystemExit)):
        train.parse_args(["--expert-yaw-rate", "0.9"])
    cfg = train.parse_args(["--tasks", "align", "--data-dir", str(tmp_path), "--episodes", "1",
                            "--recovery-episodes", "0", "--expert-yaw-rate", "0.1"])
    assert cfg.expert_yaw_rate == 0.1
    dirs = train.ensure_data(cfg, ["align"])
    assert read_index(dirs[0])["expert_yaw_rate"] == 0.1
    other = train.parse_args(["--tasks", "align", "--data-dir", str(tmp_path), "--episodes", "1",
                              "--recovery-episodes", "0"])
    with pytest.raises(SystemExit, match="expert_yaw_rate"):
        train.ensure_data(other, ["align"])


def test_expert_alignment_diagnostic_counts_frames_off_the_axis():
    from scripts import load_script
    measure = load_script("experiments/diagnostics/expert_alignment.py").measure
    fast, slow = measure("align", 2), measure("align", 2, yaw_rate=0.1)
    for r in (fast, slow):
        assert r["successes"] == 2 and r["frames"] > 20
        assert 0 <= r["frac_off_45deg"] <= r["frac_off_20deg"] <= r["frac_off_10deg"] <= 1
    assert slow["frac_off_10deg"] > fast["frac_off_10deg"]
