"""Smoke tests of train.py and eval.py on a tiny dataset (fast, CPU)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import train  # noqa: E402


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One tiny dataset + backbone shared by the tests of this module."""
    d = tmp_path_factory.mktemp("train")
    return {"data": str(d / "data"), "backbone": str(d / "backbone.safetensors"), "cache": str(d / "cache"), "root": d}


def tiny_args(shared, out, variant="equivla", steps=4, **extra):
    args = ["--variant", variant, "--tasks", "pick_place", "--episodes", "3", "--data-dir", shared["data"],
            "--backbone", shared["backbone"], "--pretrain-steps", "3", "--pretrain-scenes", "8", "--cache-dir", shared["cache"],
            "--steps", str(steps), "--batch-size", "4", "--out", str(out), "--fields", "2", "--depth", "1",
            "--heads", "1", "--ckpt-every", "2", "--log-every", "1", "--eval-episodes", "0", "--group-order", "4",
            "--no-bf16"]
    for k, v in extra.items():
        args += [f"--{k.replace('_', '-')}", str(v)]
    return args


@pytest.mark.parametrize("variant", ["baseline", "equiactor", "equivla"])
def test_smoke_each_variant(shared, variant):
    out = shared["root"] / f"run-{variant}"
    train.main(tiny_args(shared, out, variant))
    state = json.loads((out / "ckpt" / "state.json").read_text())
    assert state["step"] == 4
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3, 4] and all(x["loss"] == x["loss"] for x in lines)
    assert (out / "model.safetensors").exists() and (out / "config.json").exists()


def test_rerun_resumes_and_refuses_incompatible(shared, capsys):
    out = shared["root"] / "run-resume"
    train.main(tiny_args(shared, out, steps=2))
    train.main(tiny_args(shared, out, steps=4))  # same command with more steps continues
    assert "resumed from" in capsys.readouterr().out
    assert json.loads((out / "ckpt" / "state.json").read_text())["step"] == 4
    with pytest.raises(SystemExit, match="group_order: checkpoint has 4, this run asks for 8"):
        train.main(tiny_args(shared, out, steps=6)[:-3] + ["--group-order", "8", "--no-bf16"])
    with pytest.raises(SystemExit, match="variant"):
        train.main(tiny_args(shared, out, "baseline", steps=6))
    with pytest.raises(SystemExit, match="holds no checkpoint"):
        train.main(tiny_args(shared, shared["root"] / "run-empty", steps=2) + ["--resume"])


def test_refuses_checkpoint_from_before_an_architecture_option(shared):
    """A checkpoint whose policy config lacks a field (written before the option existed) is
    refused with the field named, not crashed on in load_state_dict."""
    out = shared["root"] / "run-old-format"
    train.main(tiny_args(shared, out, steps=2))
    sj = out / "ckpt" / "state.json"
    state = json.loads(sj.read_text())
    del state["policy_config"]["keypoints"]
    sj.write_text(json.dumps(state))
    with pytest.raises(SystemExit, match=r"policy keypoints: checkpoint has '\(absent\)', this run builds 8"):
        train.main(tiny_args(shared, out, steps=4))


def test_kill_and_resume(shared):
    out = shared["root"] / "run-kill"
    train.main(tiny_args(shared, out, steps=1))  # data, backbone and cache exist from here on
    cmd = [sys.executable, str(ROOT / "train.py")] + tiny_args(shared, out, steps=400)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    state_file = out / "ckpt" / "state.json"
    t0 = time.time()
    try:
        while time.time() - t0 < 120:
            if state_file.exists() and json.loads(state_file.read_text())["step"] >= 6:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    killed_at = json.loads(state_file.read_text())["step"]
    assert 6 <= killed_at < 400
    train.main(tiny_args(shared, out, steps=killed_at + 2))
    assert json.loads(state_file.read_text())["step"] == killed_at + 2
    assert not list((out / "ckpt").glob("*.tmp"))


def test_torchrun_two_processes(shared):
    out = shared["root"] / "run-ddp"
    train.main(tiny_args(shared, out, steps=1))  # prepare data/backbone/cache in-process first
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533",
           str(ROOT / "train.py")] + tiny_args(shared, out, steps=3)
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads((out / "ckpt" / "state.json").read_text())["step"] == 3


def test_eval_subcommands(shared, capsys):
    import eval as ev
    out = shared["root"] / "run-equivla"
    if not (out / "model.safetensors").exists():
        train.main(tiny_args(shared, out))
    capsys.readouterr()  # drop the training log
    ev.main(["success", "--run", str(out), "--episodes", "2", "--workers", "1", "--json"])
    r = json.loads(capsys.readouterr().out)
    res = r["results"][str(out)]
    assert res["episodes"] == 2 and 0 <= res["success_rate"] <= 1
    ev.main(["equivariance", "--run", str(out), "--observations", "2", "--json"])
    r = json.loads(capsys.readouterr().out)["results"][str(out)]
    assert len(r["per_angle"]) == 4 and r["per_angle"][0] < 1e-4
    ev.main(["orientation-shift", "--run", str(out), "--episodes", "1", "--workers", "1", "--angles", "-5", "5",
             "--json"])
    assert set(json.loads(capsys.readouterr().out)["success_rate"][str(out)]) == {"-5", "5"}
    ev.main(["latency", "--orders", "4", "--rounds", "1", "--json"])
    rows = json.loads(capsys.readouterr().out)["results"]
    assert {r["variant"] for r in rows} == {"baseline", "equiactor", "equivla"}


def test_rotation_eval_draws_scenes_from_the_training_distribution():
    """A --narrow run is evaluated on narrow scenes (then rotated); a full-table run on the full table."""
    import math
    import types

    import eval as ev
    from train import NARROW_SECTOR, NARROW_YAW
    kw = ev.training_scene_kwargs(types.SimpleNamespace(run_config={"narrow": True}))
    assert kw["sector"] == [math.radians(x) for x in NARROW_SECTOR]
    assert kw["yaw_range"] == [math.radians(x) for x in NARROW_YAW]
    # runs from before --start-radius existed started at the table centre
    assert ev.training_scene_kwargs(types.SimpleNamespace(run_config={"narrow": False})) == {"start_radius": 0.0}
    rc = {"narrow": True, "start_radius": 0.1}
    assert ev.training_scene_kwargs(types.SimpleNamespace(run_config=rc), narrow=False) == {"start_radius": 0.1}
    assert ev.training_scene_kwargs(types.SimpleNamespace(run_config=rc))["start_radius"] == 0.1


def test_dataset_from_other_scenes_is_refused(tmp_path):
    """A dataset collected with another gripper start disk is not silently reused."""
    import pytest

    import sim
    from train import Config, ensure_data
    sim.collect.collect("place", 1, tmp_path / "place-relative", workers=1, progress=False,
                        env_kwargs={"start_radius": 0.0})
    with pytest.raises(SystemExit, match="start_radius"):
        ensure_data(Config(data_dir=str(tmp_path), episodes=1, start_radius=0.1), ["place"])
    assert ensure_data(Config(data_dir=str(tmp_path), episodes=1, start_radius=0.0), ["place"])


def test_instruction_override_replaces_what_the_policy_reads():
    """eval.py's language ablation: the policy reads the override, the env keeps its own task;
    "" and the shared-memory bug's "aaaa..." tokenize identically (one <unk>)."""
    import types

    import numpy as np
    import torch

    import eval as ev
    import sim
    from models.backbone import Tokenizer

    class Recorder:
        config = types.SimpleNamespace(n_action_steps=4, control="relative", focus_oracle=False)

        def __init__(self):
            self.seen = []

        def predict_action_chunk(self, batch):
            self.seen += list(batch["instruction"])
            return torch.zeros(len(batch["instruction"]), 4, 5)  # (B, horizon, action dim)

    pol = Recorder()
    r = ev.rollout_task(pol, "place", episodes=1, workers=1, instruction=None)
    real = set(pol.seen)
    assert len(real) == 1 and "block" in next(iter(real)) and "instruction_override" not in r
    pol.seen.clear()
    r = ev.rollout_task(pol, "place", episodes=1, workers=1, instruction="")
    assert set(pol.seen) == {""} and r["instruction_override"] == ""
    assert r["mean_length"] > 0
    assert r["seeds"] == [sim.EVAL_SEED_BASE] * 2  # evaluation scenes by default
    r = ev.rollout_task(pol, "place", episodes=1, workers=1, seed_base=0)  # --seed-base 0: a demo's scene
    assert r["seeds"] == [0, 0]
    with pytest.raises(ValueError, match="seed_base must be a non-negative integer"):
        ev.rollout_task(pol, "place", episodes=1, workers=1, seed_base=-1)
    with pytest.raises(TypeError, match="instruction must be a str"):
        ev.rollout_task(pol, "place", episodes=1, workers=1, instruction=3)
    tok = Tokenizer()
    a, b = tok.encode(["a" * 120]), tok.encode([""])
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert np.asarray(a[1]).sum() == 1
