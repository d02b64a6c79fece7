"""``experiments.diagnostics.grasp_yaw --first-frames``: the axis readout measured on the first
frame of seeded scenes, where the gripper's yaw is random against the object's (on pre-grasp
demonstration frames the two mostly coincide and cannot tell an axis readout from a gripper-yaw
readout apart).  A tiny random-weight policy with the axis readout, through the CLI."""
import json
import math

import numpy as np
import torch

from models.policy import build_policy, save_pretrained

from scripts import load_script

BK = dict(image_size=64, patch=8, vit_dim=16, vit_depth=1, heads=2)


def test_first_frames_measure_the_axis_against_the_object_and_the_gripper(tmp_path, capsys):
    grasp_yaw = load_script("experiments/diagnostics/grasp_yaw.py")
    from sim.env import TASK_SPECS, TabletopEnv
    torch.manual_seed(0)
    p = build_policy("equivla", 4, control="absolute", fields=2, depth=1, heads=1, horizon=4, n_action_steps=4,
                     keypoints=2, backbone_kwargs=BK, axis_aux=True, axis_hint=True)
    g = torch.Generator().manual_seed(1)
    p.fit_normalizer(torch.randn(100, 6, generator=g) * 0.3, torch.randn(100, 6, generator=g) * 0.3)
    save_pretrained(p.eval(), tmp_path / "pol", extra={"run": {"tasks": "align", "start_radius": 0.1}})
    assert grasp_yaw.main(["--run", str(tmp_path / "pol"), "--first-frames", "3", "--seed-base", "900000"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["frames"] == 3 and "demo" not in res
    for k in ("policy", "axis", "hint", "gripper", "axis_vs_gripper", "dest_axis"):
        assert 0.0 <= res[k]["median"] <= 90.0
    # the gripper's angle is the scene's own: recompute it from the env
    env = TabletopEnv("align", control="absolute", start_radius=0.1)
    d = []
    for sd in range(900000, 900003):
        o, info = env.reset(seed=sd)
        e = math.atan2(o["state"][4], o["state"][3]) - float(info["object_yaw"][TASK_SPECS["align"].mover])
        d.append(math.degrees(abs((e + math.pi / 2) % math.pi - math.pi / 2)))
    env.close()
    assert res["gripper"]["median"] == round(float(np.median(d)), 1)


def test_exactly_one_source_of_frames(tmp_path):
    import pytest
    grasp_yaw = load_script("experiments/diagnostics/grasp_yaw.py")
    with pytest.raises(SystemExit):
        grasp_yaw.main(["--run", str(tmp_path)])
