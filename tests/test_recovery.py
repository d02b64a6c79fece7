"""Recovery demonstrations (issue 20): a deliberate first miss, only the regrasp recorded.

Closed-loop failures of trained policies were missed grasps followed by hovering with closed
fingers (``experiments.diagnostics.trace_episode``): the demonstrations never showed a miss.
"""
import math

import numpy as np
import pytest

import sim
from scenes import assert_absolute_actions_rotate
from sim import scene as S
from sim.env import rot2
from sim.experts import MISS_OFFSET


@pytest.mark.parametrize("task", ["place", "pick_place", "stack", "align"])
def test_recovery_episode_starts_closed_on_nothing_and_succeeds(task):
    env = sim.TabletopEnv(task, control="absolute", start_radius=0.1)
    for seed in (sim.RECOVERY_SEED_BASE, sim.RECOVERY_SEED_BASE + 1):
        full = sim.run_episode(env, seed, record=True)
        ep = sim.run_episode(env, seed, record=True, recovery=True)
        assert ep["success"] and ep["start"] > 0
        assert ep["length"] == len(ep["actions_absolute"]) == len(ep["state"]) == len(ep["top"])
        s0 = ep["state"][0]
        assert s0[5] < 0.01                                   # fingers closed on nothing
        assert s0[2] > 0.1                                    # at carry height, after the lift
        mover = env.spec_task.mover
        assert ep["object_pos"][0, mover, 2] < S.BLOCK_HALF + 0.01  # the object is still on the table
        assert ep["actions_absolute"][0, 5] < 0                  # the first recorded action opens
        # without the miss the same seed needs no regrasp
        assert full["success"] and full["length"] < ep["start"] + ep["length"]


def test_first_grasp_is_planned_beside_the_object_along_the_jaws():
    env = sim.TabletopEnv("place")
    obs, info = env.reset(seed=3)
    e = sim.Expert("place", seed=3, miss_first=True)
    e.reset(obs, info)
    p = np.asarray(info["object_pos"][0][:2], np.float64)
    d = e.grasp_xy - p
    jaw = rot2(e.grasp_yaw) @ np.array([1.0, 0.0])
    assert MISS_OFFSET[0] - 0.005 <= abs(float(d @ jaw)) <= MISS_OFFSET[1] + 0.005
    assert abs(float(d @ (rot2(math.pi / 2) @ jaw))) < 0.006  # across the jaws: only the usual noise


@pytest.mark.parametrize("theta", [math.pi / 2, math.radians(37)])
def test_recovery_demonstrations_are_equivariant(theta):
    env = sim.TabletopEnv("place", control="absolute")
    a0 = sim.run_episode(env, 11, record=True, recovery=True)
    a1 = sim.run_episode(env, 11, options={"rotation": theta}, record=True, recovery=True)
    assert a0["start"] == a1["start"]
    n = min(20, a0["length"], a1["length"])
    assert_absolute_actions_rotate(a0["actions_absolute"][:n], a1["actions_absolute"][:n], theta)


def test_train_config_checks_recovery_episodes():
    from scripts import load_script
    train = load_script("train.py")
    with pytest.raises((ValueError, SystemExit)):
        train.parse_args(["--recovery-episodes", "-1"])
    assert train.parse_args(["--recovery-episodes", "7"]).recovery_episodes == 7


def test_trace_episode_prints_one_line_per_chunk(tmp_path, capsys):
    """The failure tracer replays an evaluation episode chunk by chunk (tiny random policy)."""
    import json

    import torch

    from models.policy import build_policy, save_pretrained
    from scripts import load_script
    torch.manual_seed(0)
    p = build_policy("equivla", 4, fields=2, depth=1, heads=1, horizon=8, n_action_steps=8,
                     backbone_kwargs=dict(image_size=64, patch=8, vit_dim=16, vit_depth=1, heads=2))
    p.fit_normalizer(torch.randn(50, 6) * 0.1, torch.randn(50, p.action_dim) * 0.1)
    save_pretrained(p, tmp_path / "pol", extra={"run": {"tasks": "place", "start_radius": 0.1}})
    tr = load_script("experiments/diagnostics/trace_episode.py")
    tr.main(["--run", str(tmp_path / "pol"), "--scene-seed", str(sim.RECOVERY_SEED_BASE)])
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    chunks, end = lines[:-1], lines[-1]
    assert end["steps"] <= 120 and len(chunks) == math.ceil(end["steps"] / 8)
    assert all(len(c["focus_pred"]) == 2 and len(c["first_action"]) == p.action_dim for c in chunks)
    assert end["instruction"].startswith("put the")
