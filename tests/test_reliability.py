"""Reliability of the application layer (issue: no silent wrong answers, no lost data):
non-finite steps, digests on every file, atomic checkpoints under faults (kill, disk full),
validated settings, self-contained run directories, validated normaliser statistics."""
import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import safeio

ROOT = Path(__file__).resolve().parents[1]

from scripts import load_script  # noqa: E402

train = load_script("train.py")
from models import Policy, build_policy  # noqa: E402
from models.training import latest_checkpoint, load_training_state, save_training_state  # noqa: E402

BK = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    d = tmp_path_factory.mktemp("rel")
    return {"data": str(d / "data"), "backbone": str(d / "backbone.safetensors"), "cache": str(d / "cache"), "root": d}


def tiny(shared, out, steps=4, **extra):
    args = ["--variant", "equivla", "--tasks", "pick_place", "--episodes", "3", "--data-dir", shared["data"],
            "--backbone", shared["backbone"], "--pretrain-steps", "3", "--pretrain-scenes", "8", "--recovery-episodes", "1",
            "--cache-dir", shared["cache"], "--steps", str(steps), "--batch-size", "4", "--out", str(out),
            "--fields", "2", "--depth", "1", "--heads", "1", "--ckpt-every", "2", "--log-every", "1",
            "--eval-episodes", "0", "--group-order", "4", "--horizon", "8", "--n-action-steps", "4"]
    for k, v in extra.items():
        args += [f"--{k.replace('_', '-')}", str(v)]
    return args


def step_of(out):
    d = latest_checkpoint(out)
    return None if d is None else safeio.read_json(d / "state.json")["step"]


def all_finite(out):
    pol, opt, _ = load_training_state(out)
    return all(torch.isfinite(v).all() for v in pol.state_dict().values() if v.is_floating_point())


def flip_byte(path: Path, where: float = 0.5):
    raw = bytearray(path.read_bytes())
    raw[int(len(raw) * where)] ^= 0x10
    path.write_bytes(bytes(raw))


# ----------------------------------------------------------------------------- non-finite steps (defect 2)


def test_nan_loss_stops_naming_the_step_and_keeps_the_good_checkpoint(shared, monkeypatch):
    out = shared["root"] / "nan"
    train.main(tiny(shared, out, steps=2))
    good = (latest_checkpoint(out) / "policy" / "model.safetensors").read_bytes()
    real = Policy.forward
    calls = {"n": 0}

    def poisoned(self, batch, **kw):
        loss, info = real(self, batch, **kw)
        calls["n"] += 1
        return (loss * float("nan") if calls["n"] == 2 else loss), info  # the 2nd step after resume: step 4

    monkeypatch.setattr(Policy, "forward", poisoned)
    with pytest.raises(SystemExit, match="non-finite training step 4"):
        train.main(tiny(shared, out, steps=6))
    assert step_of(out) == 2 and (latest_checkpoint(out) / "policy" / "model.safetensors").read_bytes() == good
    assert all_finite(out)
    monkeypatch.setattr(Policy, "forward", real)
    train.main(tiny(shared, out, steps=6))  # the rerun completes from the good checkpoint
    assert step_of(out) == 6 and all_finite(out)


def test_diverging_learning_rate_is_stopped_before_a_checkpoint_holds_inf(shared):
    out = shared["root"] / "diverge"
    train.main(tiny(shared, out, steps=2))
    with pytest.raises(SystemExit, match="non-finite|not written"):
        train.main(tiny(shared, out, steps=40, lr=1e37, warmup=0))
    assert all_finite(out)


def test_non_finite_weights_are_never_saved(tmp_path):
    p = build_policy("equiactor", 4, fields=2, depth=1, heads=1, horizon=4, n_action_steps=2, backbone_kwargs=BK)
    p.fit_normalizer(torch.randn(20, 6), torch.randn(20, p.action_dim))
    with torch.no_grad():
        next(iter(p.actor.parameters())).view(-1)[0] = float("inf")
    with pytest.raises(ValueError, match="non-finite"):
        p.save_pretrained(tmp_path / "p")
    assert not (tmp_path / "p").exists() and not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- digests everywhere (defect 3)


def _files_of_a_run(shared, out):
    ck = latest_checkpoint(out)
    return {"backbone": Path(shared["backbone"]), "cache": next(Path(shared["cache"]).glob("features-*.safetensors")),
            "policy weights": ck / "policy" / "model.safetensors", "policy config": ck / "policy" / "config.json",
            "optimizer": ck / "optim.safetensors", "state": ck / "state.json",
            "latest": out / "checkpoint" / "latest.json"}


@pytest.mark.parametrize("kind", ["backbone", "cache", "policy weights", "policy config", "optimizer", "state",
                                  "latest"])
def test_a_flipped_byte_in_any_file_is_an_error_naming_it(shared, kind):
    out = shared["root"] / f"flip-{kind.replace(' ', '-')}"
    train.main(tiny(shared, out, steps=2))
    path = _files_of_a_run(shared, out)[kind]
    keep = path.read_bytes()
    try:
        flip_byte(path, 0.6)
        # a resumed run takes its backbone from the checkpoint: a new run is what reads the file
        again = shared["root"] / "flip-new" if kind == "backbone" else out
        with pytest.raises(SystemExit, match=path.name):
            train.main(tiny(shared, again, steps=4))
    finally:
        path.write_bytes(keep)
    train.main(tiny(shared, out, steps=4))  # intact again: resumes
    assert step_of(out) == 4


def test_truncated_and_undigested_safetensors_are_refused(tmp_path):
    p = tmp_path / "w.safetensors"
    safeio.save_safetensors(p, {"a": torch.randn(100)})
    raw = p.read_bytes()
    for cut in (4, 40, len(raw) - 3):
        p.write_bytes(raw[:cut])
        with pytest.raises(safeio.IntegrityError, match="w.safetensors"):
            safeio.load_safetensors(p)
    from safetensors.torch import save_file
    save_file({"a": torch.randn(3)}, str(p))  # a file without our digest (e.g. an old checkpoint)
    with pytest.raises(safeio.IntegrityError, match="no content digest"):
        safeio.load_safetensors(p)


def test_every_bit_flip_of_a_small_file_is_detected(tmp_path):
    p = tmp_path / "w.safetensors"
    safeio.save_safetensors(p, {"a": torch.randn(7), "b": torch.arange(3)}, {"config": '{"x": 1}'})
    raw = p.read_bytes()
    for i in range(len(raw)):
        for bit in (0, 5):
            bad = bytearray(raw)
            bad[i] ^= 1 << bit
            p.write_bytes(bytes(bad))
            with pytest.raises(safeio.IntegrityError):
                safeio.load_safetensors(p)


# ----------------------------------------------------------------------------- atomic checkpoints (defect 4)


def _policy_and_opt():
    torch.manual_seed(0)
    p = build_policy("equiactor", 4, fields=2, depth=1, heads=1, horizon=4, n_action_steps=2, backbone_kwargs=BK)
    p.fit_normalizer(torch.randn(20, 6), torch.randn(20, p.action_dim))
    opt = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=1e-3)
    for q in p.parameters():
        if q.requires_grad:
            q.grad = torch.randn_like(q)
    opt.step()
    return p, opt


@pytest.mark.parametrize("fault", ["model", "optim", "state", "manifest", "latest"])
def test_a_failed_write_anywhere_in_a_checkpoint_keeps_the_previous_one(tmp_path, monkeypatch, fault):
    """A write that fails (disk full) at any file of a checkpoint leaves the previous checkpoint
    the latest, intact and loadable, and no temporary file or directory behind."""
    p, opt = _policy_and_opt()
    save_training_state(tmp_path, p, opt, 2, {}, {"tag": "first"})
    before = sorted(x.name for x in (tmp_path / "checkpoint").iterdir())
    real_write = safeio.atomic_write

    def failing(path, data):
        name = Path(path).name
        hit = {"model": name == "model.safetensors", "optim": name == "optim.safetensors",
               "state": name == "state.json", "manifest": name == "manifest.json" and "step" in str(path)
               and "policy" not in str(path), "latest": name == "latest.json"}[fault]
        if hit:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_write(path, data)

    monkeypatch.setattr(safeio, "atomic_write", failing)
    with torch.no_grad():
        for q in p.parameters():
            q.add_(1.0)
    with pytest.raises(OSError, match="No space left"):
        save_training_state(tmp_path, p, opt, 4, {}, {"tag": "second"})
    monkeypatch.setattr(safeio, "atomic_write", real_write)
    after = sorted(x.name for x in (tmp_path / "checkpoint").iterdir())
    if fault == "latest":  # the new step directory is complete but not committed; it is replaced next time
        assert set(after) - set(before) == {"step-000004"}
    else:
        assert after == before
    assert not [x for x in (tmp_path / "checkpoint").rglob("*") if x.name.endswith(".tmp")]
    pol, _, state = load_training_state(tmp_path)
    assert state["step"] == 2 and pol.run_config["run"]["tag"] == "first"
    save_training_state(tmp_path, p, opt, 4, {}, {"tag": "second"})  # a rerun completes
    assert load_training_state(tmp_path)[2]["step"] == 4
    assert sorted(x.name for x in (tmp_path / "checkpoint").iterdir()) == ["latest.json", "step-000004"]


def test_save_pretrained_replaces_a_policy_directory_only_when_complete(tmp_path, monkeypatch):
    p, _ = _policy_and_opt()
    p.save_pretrained(tmp_path / "pol", extra={"run": {"v": 1}})
    real_write = safeio.write_manifest

    def failing(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(safeio, "write_manifest", failing)
    with pytest.raises(OSError):
        p.save_pretrained(tmp_path / "pol", extra={"run": {"v": 2}})
    monkeypatch.setattr(safeio, "write_manifest", real_write)
    assert Policy.from_pretrained(tmp_path / "pol").run_config["run"] == {"v": 1}
    assert sorted(x.name for x in tmp_path.iterdir()) == ["pol"]
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "mine.txt").write_text("a user's file")
    with pytest.raises(FileExistsError, match="not a policy directory"):
        p.save_pretrained(tmp_path / "other")
    assert (tmp_path / "other" / "mine.txt").read_text() == "a user's file"


def test_backbone_write_failing_with_disk_full_keeps_the_old_file(tmp_path, monkeypatch):
    from models.backbone import Backbone
    bb = Backbone(**BK)
    path = tmp_path / "bb.safetensors"
    bb.save(path)
    keep = path.read_bytes()

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space"):
        Backbone(**BK).save(path)
    monkeypatch.undo()
    assert path.read_bytes() == keep and sorted(x.name for x in tmp_path.iterdir()) == ["bb.safetensors"]
    assert Backbone.load(path).fingerprint() == bb.fingerprint()


# ----------------------------------------------------------------------------- normaliser (defect 8)


def test_fit_normalizer_validates_layouts():
    p = build_policy("equiactor", 4, fields=2, depth=1, heads=1, horizon=4, n_action_steps=2, backbone_kwargs=BK)
    A = p.action_dim
    for states, actions, what in [
        (torch.randn(20, 3, 2), torch.randn(20, A), "states must be"),     # 6 values per row, wrong layout
        (torch.randn(20, 7), torch.randn(20, A), "states must be"),
        (torch.randn(20, 6), torch.randn(20, A + 1), "actions must be"),
        (torch.randn(20, 6), torch.randn(A, 20), "actions must be"),
        (torch.randn(20, 6), torch.randn(20 * A), "actions must be"),
        (torch.randint(0, 3, (20, 6)), torch.randn(20, A), "floating point"),
        (torch.randn(0, 6), torch.randn(0, A), "empty"),
        (torch.full((20, 6), float("nan")), torch.randn(20, A), "NaN"),
        ([[0.0] * 6], torch.randn(20, A), "numpy array"),
    ]:
        with pytest.raises(ValueError, match=what):
            p.fit_normalizer(states, actions)
    p.fit_normalizer(torch.randn(20, 6), torch.randn(20, 4, A))  # (N, T, A) chunks are fine


def test_loaded_normaliser_statistics_are_checked(tmp_path):
    p, _ = _policy_and_opt()
    with torch.no_grad():
        p.action_norm.scale.zero_()
    p.save_pretrained(tmp_path / "pol")
    with pytest.raises(ValueError, match="zero scales"):
        Policy.from_pretrained(tmp_path / "pol")


# ----------------------------------------------------------------------------- settings (defects 10, 11)


@pytest.mark.parametrize("flags, msg", [
    (["--n-action-steps", "0"], "--n-action-steps 0"), (["--steps", "0"], "--steps 0"), (["--steps", "-3"], "--steps -3"),
    (["--batch-size", "0"], "--batch-size 0"), (["--group-order", "0"], "--group-order 0"),
    (["--tasks", "fly"], "unknown task 'fly'"), (["--variant", "gr00t"], "--variant 'gr00t'"),
    (["--horizon", "4"], "must be <= horizon=4"), (["--lr", "nan"], "--lr nan"), (["--data-fraction", "0"], "--data-fraction 0"),
    (["--heads", "3"], "--heads 3 must divide fields=16"), (["--keypoints", "0"], "focus_aux needs keypoints"),
    (["--start-radius", "5"], "--start-radius 5"), (["--eval-workers", "0"], "--eval-workers 0"),
    (["--control", "velocity"], "--control 'velocity'"),
])
def test_nonsense_settings_fail_at_once_naming_the_flag(tmp_path, capsys, flags, msg):
    with pytest.raises(SystemExit) as e:
        train.parse_args(["--out", str(tmp_path / "never")] + flags)
    assert e.value.code == 2 and msg in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_eval_refuses_bad_input_before_work(tmp_path, capsys):
    ev = load_script("eval.py")
    with pytest.raises(SystemExit, match="not a training run directory"):
        ev.main(["success", "--run", str(tmp_path / "missing")])
    for flags, msg in ([["--episodes", "0"], "--episodes: must be >= 1"], [["--workers", "-1"], "--workers: must be >= 1"],
                       [["--seed", "x"], "--seed: must be an integer"], [["--rotation", "inf"], "finite"],
                       [["--tasks", "fly"], "unknown task"]):
        with pytest.raises(SystemExit):
            ev.main(["success", "--run", str(tmp_path)] + flags)
        assert msg in capsys.readouterr().err


@pytest.mark.parametrize("cmd", [["train.py"], ["eval.py"], ["eval.py", "success"], ["eval.py", "rotation"],
                                 ["eval.py", "orientation-shift"], ["eval.py", "equivariance"], ["eval.py", "latency"],
                                 ["-m", "sim.collect"], ["-m", "experiments.pretrain_backbone"], ["-m", "cyclic.defect"]])
def test_every_help_works(cmd):
    r = subprocess.run([sys.executable] + cmd + ["--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "usage:" in r.stdout


def test_every_flag_has_a_help_text_and_shows_its_default():
    import argparse

    ev = load_script("eval.py")
    parsers = [ev.build_parser()]
    parsers += list(next(a for a in parsers[0]._actions if isinstance(a, argparse._SubParsersAction)).choices.values())
    for p in parsers:
        for a in p._actions:
            if a.option_strings and a.dest not in ("help",) and not isinstance(a, argparse._SubParsersAction):
                assert a.help, f"{p.prog} {a.option_strings} has no help text"
    import dataclasses
    assert all(f.metadata.get("help") for f in dataclasses.fields(train.Config))
    r = subprocess.run([sys.executable, "train.py", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "(default: 2000)" in r.stdout and "(default: equivla)" in r.stdout


# ----------------------------------------------------------------------------- self-contained runs (defect 12)


def test_a_copied_run_directory_evaluates_and_resumes_with_nothing_else(shared, tmp_path, capsys):
    ev = load_script("eval.py")
    out = shared["root"] / "portable"
    train.main(tiny(shared, out, steps=2))
    moved = tmp_path / "elsewhere" / "run"
    shutil.copytree(out, moved)
    shutil.rmtree(out)
    capsys.readouterr()
    ev.main(["success", "--run", str(moved), "--episodes", "1", "--workers", "1", "--json",
             "--video", str(tmp_path / "video")])
    res = json.loads(capsys.readouterr().out)["results"][str(moved)]
    assert res["episodes"] == 1
    videos = [v for t in res["tasks"].values() for v in t.get("videos", [])]
    assert videos and all(Path(v).is_file() and Path(v).stat().st_size > 0 for v in videos), res
    # resume with no backbone file, no cache and no data at hand: the checkpoint carries the
    # backbone; the demonstrations are recollected from their seeds
    fresh = {"data": str(tmp_path / "d"), "backbone": str(tmp_path / "no-backbone.safetensors"),
             "cache": str(tmp_path / "c"), "root": tmp_path}
    train.main(tiny(fresh, moved, steps=4))
    assert step_of(moved) == 4 and not Path(fresh["backbone"]).exists()
    assert "pretraining" not in capsys.readouterr().out


# ----------------------------------------------------------------------------- caches (defect 5, models side)


@pytest.mark.parametrize("variant", ["baseline", "equiactor", "equivla"])
def test_policy_outputs_follow_in_place_parameter_updates(variant):
    """EMA-style ``p.data`` updates between chunks change the next chunk exactly as a freshly
    built policy with those weights computes it (no memo -- cyclic's weights, the context K/V --
    goes stale)."""
    import copy
    torch.manual_seed(0)
    p = build_policy(variant, 4, fields=2, depth=1, heads=1, horizon=4, n_action_steps=2, backbone_kwargs=BK).eval()
    p.fit_normalizer(torch.randn(20, 6), torch.randn(20, p.action_dim))
    g = torch.Generator().manual_seed(1)
    obs = {"top": torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8, generator=g),
           "wrist": torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8, generator=g),
           "state": torch.randn(2, 6, generator=g), "instruction": ["put the red block on the blue pad"] * 2}
    noise = torch.randn(2, 4, p.action_dim, generator=g)
    p.predict_action_chunk(obs, noise=noise)  # fills every memo
    with torch.no_grad():
        for q in p.parameters():
            if q.requires_grad:
                q.data.mul_(0.9).add_(0.01)  # the EMA idiom: bypasses the version counter
    fresh = copy.deepcopy(p)
    for m in fresh.modules():
        m.__dict__.pop("_kv_memo", None)
        m.__dict__.pop("_cache", None)
    torch.testing.assert_close(p.predict_action_chunk(obs, noise=noise), fresh.predict_action_chunk(obs, noise=noise),
                               rtol=0, atol=0)


def test_run_flags_and_policy_flags_land_where_they_belong(tmp_path):
    """``--backbone`` is the run's backbone path (a policy's ``backbone`` is the architecture dict
    set when the policy is built); every policy flag lands in ``cfg.policy``."""
    cfg = train.parse_args(["--backbone", str(tmp_path / "bb.safetensors"), "--group-order", "4", "--horizon", "8",
                            "--n-action-steps", "4", "--out", str(tmp_path / "o")])
    assert cfg.backbone == str(tmp_path / "bb.safetensors") and cfg.policy.backbone == {}
    assert (cfg.policy.group_order, cfg.policy.horizon, cfg.policy.n_action_steps) == (4, 8, 4)
    import dataclasses

    from models import PolicyConfig
    assert {f.name for f in dataclasses.fields(train.Config)} & {f.name for f in dataclasses.fields(PolicyConfig)} \
        == {"backbone"}  # the one shared name, kept apart on purpose


def test_written_files_get_the_usual_permissions(tmp_path):
    """Files written through safeio get 0666 & ~umask like any other file (not mkstemp's 0600)."""
    import stat
    old = os.umask(0o022)
    try:
        p = safeio.atomic_write_text(tmp_path / "a.txt", "x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
    finally:
        os.umask(old)


def test_kill_during_pretraining_keeps_the_previous_backbone(shared, tmp_path):
    """kill -9 of a backbone pretraining at a random moment: the backbone file at --out is the
    previous good one (verified, same fingerprint) or, once the new one is complete, the new one;
    never a partial file; a rerun completes."""
    import random
    import signal
    import time

    from models.backbone import Backbone
    train.main(tiny(shared, shared["root"] / "for-pretrain", steps=1))  # the dataset exists from here on
    data = next(Path(shared["data"]).iterdir())
    out = tmp_path / "bb.safetensors"
    Backbone(image_size=64, patch=8, vit_dim=16, vit_depth=1, heads=2).save(out)
    before = Backbone.load(out).fingerprint()
    cmd = [sys.executable, "-m", "experiments.pretrain_backbone", "--data", str(data), "--steps", "400",
           "--batch", "4", "--scenes", "2", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(random.Random(0).uniform(4.0, 8.0))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert Backbone.load(out).fingerprint() == before  # 400 steps take far longer than the kill delay
    others = [x.name for x in tmp_path.iterdir() if x.name != "bb.safetensors"]
    assert all(n.startswith(".bb.safetensors.") and n.endswith(".tmp") for n in others), others  # only our temp
    r = subprocess.run(cmd[:6] + ["2"] + cmd[7:], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert Backbone.load(out).fingerprint() != before
