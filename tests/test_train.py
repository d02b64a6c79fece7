"""Smoke tests of train.py and eval.py on a tiny dataset (fast, CPU)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

from scripts import load_script  # noqa: E402

train = load_script("train.py")


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One tiny dataset + backbone shared by the tests of this module."""
    d = tmp_path_factory.mktemp("train")
    return {"data": str(d / "data"), "backbone": str(d / "backbone.safetensors"), "cache": str(d / "cache"), "root": d}


def tiny_args(shared, out, variant="equivla", steps=4, **extra):
    args = ["--variant", variant, "--tasks", "pick_place", "--episodes", "3", "--data-dir", shared["data"],
            "--backbone", shared["backbone"], "--pretrain-steps", "3", "--pretrain-scenes", "8", "--recovery-episodes", "1", "--cache-dir", shared["cache"],
            "--steps", str(steps), "--batch-size", "4", "--out", str(out), "--fields", "2", "--depth", "1",
            "--heads", "1", "--ckpt-every", "2", "--log-every", "1", "--eval-episodes", "0", "--group-order", "4",
            "--no-bf16"]
    for k, v in extra.items():
        args += [f"--{k.replace('_', '-')}", str(v)]
    return args


def latest_step(out):
    from models.training import latest_checkpoint
    d = latest_checkpoint(out)
    return None if d is None else json.loads((d / "state.json").read_text())["step"]


@pytest.mark.parametrize("variant", ["baseline", "equiactor", "equivla"])
def test_smoke_each_variant(shared, variant):
    out = shared["root"] / f"run-{variant}"
    train.main(tiny_args(shared, out, variant))
    assert latest_step(out) == 4
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3, 4] and all(x["loss"] == x["loss"] for x in lines)
    assert (out / "policy" / "model.safetensors").exists() and (out / "config.json").exists()
    assert json.loads((out / "config.json").read_text())["config"]["policy"]["variant"] == variant


def test_rerun_resumes_and_refuses_incompatible(shared, capsys):
    out = shared["root"] / "run-resume"
    train.main(tiny_args(shared, out, steps=2))
    train.main(tiny_args(shared, out, steps=4))  # same command with more steps continues
    assert "resumed from" in capsys.readouterr().out
    assert latest_step(out) == 4
    with pytest.raises(SystemExit, match="policy group_order: checkpoint has 4, this run builds 8"):
        train.main(tiny_args(shared, out, steps=6)[:-3] + ["--group-order", "8", "--no-bf16"])
    with pytest.raises(SystemExit, match="variant"):
        train.main(tiny_args(shared, out, "baseline", steps=6))
    with pytest.raises(SystemExit, match="holds no checkpoint"):
        train.main(tiny_args(shared, shared["root"] / "run-empty", steps=2) + ["--resume"])


def test_edited_checkpoint_is_refused_by_its_digest(shared):
    """A checkpoint whose files were edited or corrupted is refused, naming the file, not loaded."""
    from models.training import latest_checkpoint
    out = shared["root"] / "run-edited"
    train.main(tiny_args(shared, out, steps=2))
    cj = latest_checkpoint(out) / "policy" / "config.json"
    cfg = json.loads(cj.read_text())
    cfg["policy"]["keypoints"] = 4
    cj.write_text(json.dumps(cfg))
    with pytest.raises(SystemExit, match=r"checksum mismatch in .*config.json"):
        train.main(tiny_args(shared, out, steps=4))


def test_kill_and_resume(shared):
    out = shared["root"] / "run-kill"
    train.main(tiny_args(shared, out, steps=1))  # data, backbone and cache exist from here on
    cmd = [sys.executable, str(ROOT / "train.py")] + tiny_args(shared, out, steps=400)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    try:
        while time.time() - t0 < 120:
            try:
                if (latest_step(out) or 0) >= 6:
                    break
            except Exception:  # latest.json being replaced at this instant
                pass
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    killed_at = latest_step(out)
    assert 6 <= killed_at < 400
    train.main(tiny_args(shared, out, steps=killed_at + 2))
    assert latest_step(out) == killed_at + 2
    # only the latest step directory is kept; a killed writer's temporary directory is its own name
    steps = sorted(p.name for p in (out / "checkpoint").iterdir() if p.name.startswith("step-"))
    assert steps == [f"step-{killed_at + 2:06d}"]
    logged = [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert logged == sorted(set(logged)) and logged[-1] == killed_at + 2  # each step logged once


def test_torchrun_two_processes(shared):
    out = shared["root"] / "run-ddp"
    train.main(tiny_args(shared, out, steps=1))  # prepare data/backbone/cache in-process first
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533",
           str(ROOT / "train.py")] + tiny_args(shared, out, steps=3)
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert latest_step(out) == 3


def test_eval_subcommands(shared, capsys):
    ev = load_script("eval.py")
    out = shared["root"] / "run-equivla"
    if not (out / "policy").exists():
        train.main(tiny_args(shared, out))
    capsys.readouterr()  # drop the training log
    ev.main(["success", "--run", str(out), "--episodes", "2", "--workers", "1", "--json"])
    r = json.loads(capsys.readouterr().out)
    res = r["results"][str(out)]
    assert res["episodes"] == 2 and 0 <= res["success_rate"] <= 1
    # seeded: the same command prints the same per-episode outcomes (the same --workers: another
    # worker count batches the policy's calls differently, equal only up to float round-off,
    # which a random policy's flailing episodes can amplify; sim/rollout.py's docstring)
    ev.main(["success", "--run", str(out), "--episodes", "2", "--workers", "1", "--json"])
    again = json.loads(capsys.readouterr().out)["results"][str(out)]
    assert [t["per_episode"] for t in again["tasks"].values()] == [t["per_episode"] for t in res["tasks"].values()]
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

    ev = load_script("eval.py")
    from sim.env import NARROW_SECTOR_DEG, NARROW_YAW_DEG
    kw = ev.training_scene_kwargs(types.SimpleNamespace(run_config={"narrow": True}))
    assert kw["sector"] == [math.radians(x) for x in NARROW_SECTOR_DEG]
    assert kw["yaw_range"] == [math.radians(x) for x in NARROW_YAW_DEG]
    assert ev.training_scene_kwargs(types.SimpleNamespace(run_config={"narrow": False})) == {"start_radius": 0.0}
    rc = {"narrow": True, "start_radius": 0.1}
    assert ev.training_scene_kwargs(types.SimpleNamespace(run_config=rc), narrow=False) == {"start_radius": 0.1}
    assert ev.training_scene_kwargs(types.SimpleNamespace(run_config=rc))["start_radius"] == 0.1


def test_dataset_from_other_scenes_is_refused(tmp_path):
    """A dataset collected with another gripper start disk is not silently reused."""
    import pytest

    import sim
    Config, ensure_data = train.Config, train.ensure_data
    sim.collect.collect("place", 1, tmp_path / "place-absolute", control="absolute", workers=1, progress=False,
                        env_kwargs={"start_radius": 0.0})
    with pytest.raises(SystemExit, match="start_radius"):
        ensure_data(Config(data_dir=str(tmp_path), episodes=1, recovery_episodes=0, start_radius=0.1), ["place"])
    assert ensure_data(Config(data_dir=str(tmp_path), episodes=1, recovery_episodes=0, start_radius=0.0), ["place"])


def test_empty_instruction_tokenizes_like_the_old_shared_memory_bug():
    """"" and the gymnasium shared-memory bug's "aaaa..." tokenize identically (one <unk>): the
    language ablation (``--instruction ""``) shows the policy what it saw during that bug."""
    import numpy as np
    import torch

    from models.backbone import Tokenizer
    tok = Tokenizer()
    a, b = tok.encode(["a" * 120]), tok.encode([""])
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert np.asarray(a[1]).sum() == 1


def _trainable(policy):
    return [p.detach().clone() for p in policy.parameters() if p.requires_grad]


def test_ema_update_resume_and_saved_policy(shared, tmp_path):
    """--ema: the moving average follows ema <- d ema + (1 - d) w after every step
    (d = min(ema, (1 + t) / (10 + t))), is checkpointed and restored on resume, and is what
    the saved policy holds; an interrupted run ends with the uninterrupted run's average."""
    import shutil

    import safeio
    from models.policy import from_pretrained
    from models.training import latest_checkpoint

    def ckpt(out):
        d = latest_checkpoint(out)
        e, _ = safeio.load_safetensors(d / "ema.safetensors")
        return _trainable(from_pretrained(d / "policy")), [e[str(i)] for i in range(len(e))]

    plain = tmp_path / "run-plain"  # first: the shared data, backbone and cache exist after it, so the
    train.main(tiny_args(shared, plain, steps=1))  # runs below all start from the same initialisation
    out = tmp_path / "run-ema"
    train.main(tiny_args(shared, out, steps=1, ema=0.9))
    w1, e1 = ckpt(out)
    saved1 = _trainable(from_pretrained(out / "policy"))
    assert all(torch.equal(a, b) for a, b in zip(saved1, e1))  # the saved policy is the average
    assert any(not torch.equal(a, b) for a, b in zip(w1, e1))  # which is not the raw weights
    shutil.rmtree(out / "policy")
    train.main(tiny_args(shared, out, steps=2, ema=0.9))  # resumes at step 1
    w2, e2 = ckpt(out)
    d2 = train.ema_decay(train.Config(ema=0.9), 2)
    assert d2 == 3 / 12
    for a, b, w in zip(e2, e1, w2):
        torch.testing.assert_close(a, d2 * b + (1 - d2) * w, rtol=1e-6, atol=1e-7)
    saved2 = _trainable(from_pretrained(out / "policy"))
    assert all(torch.equal(a, b) for a, b in zip(saved2, e2))
    straight = tmp_path / "run-ema-straight"
    train.main(tiny_args(shared, straight, steps=2, ema=0.9))
    for a, b in zip(_trainable(from_pretrained(straight / "policy")), saved2):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    # the average and the flag must agree on resume, either way
    with pytest.raises(SystemExit, match="keeps a moving average"):
        train.main(tiny_args(shared, out, steps=3))
    with pytest.raises(SystemExit, match="keeps no moving average"):
        train.main(tiny_args(shared, plain, steps=2, ema=0.9))
    for bad in ("1.5", "-0.1", "nan"):
        with pytest.raises(SystemExit):
            train.parse_args(["--ema", bad])



def test_same_policy_whether_data_and_backbone_were_made_in_process_or_found(tmp_path):
    """A first run collects its data and pretrains its backbone in-process; the same command
    rerun (into another --out) finds both on disk.  The two trained policies are identical: the
    collection and the pretraining do not consume the global RNG the policy is initialised from."""
    from safetensors.torch import load_file
    own = {"data": str(tmp_path / "data"), "backbone": str(tmp_path / "bb.safetensors"), "cache": str(tmp_path / "cache")}
    train.main(tiny_args(own, tmp_path / "first", steps=1))
    train.main(tiny_args(own, tmp_path / "again", steps=1))
    a = load_file(str(tmp_path / "first" / "policy" / "model.safetensors"))
    b = load_file(str(tmp_path / "again" / "policy" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
