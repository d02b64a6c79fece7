"""LeRobotDataset v3 out and in (sim/lerobot.py, train.py --lerobot).

Needs the ``lerobot`` extra (``ledataset`` + torchvision 0.16.2 beside CPU torch); skipped with the
reason when it is missing (CI installs it: .ci/setup)."""
import json
from pathlib import Path

import numpy as np
import pytest

from scripts import load_script

try:
    from sim.lerobot import require_ledataset
    require_ledataset()
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
except ImportError as e:  # pragma: no cover - CI installs the extra
    pytest.skip(f"ledataset is not installed (pip install -e '.[lerobot]' && pip install --no-deps "
                f"torchvision==0.16.2): {e}", allow_module_level=True)

import sim.data as D
import sim.lerobot as L

train = load_script("train.py")
SIZE = 64   # image side of the tiny backbone and of the demos train.py collects


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """A tiny random backbone (64 px) and a native run of train.py that collected 2 `place` demos."""
    from models.backbone import Backbone
    d = tmp_path_factory.mktemp("lerobot")
    import torch
    torch.manual_seed(0)
    Backbone(image_size=SIZE, patch=16, vit_dim=16, vit_depth=1, heads=2, fusion_depth=1).save(d / "bb.safetensors")
    s = {"root": d, "backbone": str(d / "bb.safetensors"), "data": str(d / "data")}
    train.main(tiny_args(s, d / "run-native", "--episodes", "2", "--data-dir", s["data"]))
    s["native"] = d / "data" / "place-absolute"
    return s


def tiny_args(s, out, *extra):
    return ["--tasks", "place", "--recovery-episodes", "0", "--backbone", s["backbone"], "--control", "absolute",
            "--cache-dir", str(s["root"] / f"cache-{Path(out).name}"), "--steps", "3", "--batch-size", "4",
            "--out", str(out), "--fields", "2", "--depth", "1", "--heads", "1", "--group-order", "4",
            "--log-every", "1", "--ckpt-every", "3", "--eval-episodes", "0", "--no-bf16", *extra]


def metrics(out):
    return [json.loads(x) for x in (Path(out) / "metrics.jsonl").read_text().splitlines()]


def test_export_is_read_by_ledataset_and_round_trips_to_the_same_losses(shared):
    """native demos -> our exporter (PNG images, lossless) -> ledataset's reader sees our keys,
    fps, episodes and instructions; training from it gives exactly the native run's losses."""
    lr_dir = shared["root"] / "lr-export"
    summary = L.export(shared["native"], lr_dir)
    native = D.DemoDataset(str(shared["native"]), control="absolute")
    lr = LeRobotDataset("local/x", root=lr_dir, video_backend="pyav")
    assert lr.fps == D.read_index(shared["native"])["fps"] and lr.num_episodes == native.num_episodes
    assert len(lr) == len(native) == summary["frames"]
    i = int(native.episode_start[1]) + 3   # a frame of the second episode
    item = lr[i]
    assert item["task"] == native.instructions[1] and int(item["episode_index"]) == 1
    np.testing.assert_array_equal(item["observation.state"].numpy(), native.state[i])
    np.testing.assert_array_equal(item["action"].numpy(), native.actions_absolute[i])
    np.testing.assert_array_equal(L._to_uint8_hwc(item["observation.images.wrist"], "wrist"), native.wrist[i])

    out = shared["root"] / "run-lerobot"
    train.main(tiny_args(shared, out, "--lerobot", str(lr_dir)))
    got, want = metrics(out), metrics(shared["root"] / "run-native")
    assert [m["step"] for m in got] == [1, 2, 3]
    for g, w in zip(got, want):   # bitwise: PNG is lossless and the conversion keeps frame order
        assert (g["loss"], g["grad_norm"], g["focus_loss"]) == (w["loss"], w["grad_norm"], w["focus_loss"])


def _foreign(root, native, names=("observation.images.front", "observation.images.hand", "observation.state",
                                  "action"), size=SIZE, width=None, state=6, action=6, frames=True):
    """A v3 dataset written by ledataset's own writer with another robot's key names and no focus
    feature; its frames are the native demos' (so its content is known)."""
    top, wrist, st, act = names
    img = {"dtype": "image", "shape": (size, width or size, 3), "names": ["height", "width", "channels"]}
    feats = {top: img, wrist: dict(img), st: {"dtype": "float32", "shape": (state,), "names": None},
             act: {"dtype": "float32", "shape": (action,), "names": None}}
    ds = LeRobotDataset.create("other/robot", fps=10, features=feats, root=root, use_videos=False)
    if frames:
        for e in range(native.num_episodes):
            for i in range(int(native.episode_start[e]), int(native.episode_start[e] + native.episode_length[e])):
                ds.add_frame({top: native.top[i], wrist: native.wrist[i], st: native.state[i],
                              act: native.actions_absolute[i], "task": native.instructions[e]})
            ds.save_episode(parallel_encoding=False)
    ds.finalize()
    return root


def test_train_from_a_dataset_written_by_ledataset(shared, capsys):
    """Keys mapped by --lerobot-keys; no focus feature -> the focus loss is off (logged, absent
    from the metrics); the cached conversion holds exactly what the writer was given."""
    native = D.DemoDataset(str(shared["native"]), control="absolute")
    src = _foreign(shared["root"] / "lr-foreign", native)
    out = shared["root"] / "run-foreign"
    keys = "top=observation.images.front,wrist=observation.images.hand"
    train.main(tiny_args(shared, out, "--lerobot", str(src), "--lerobot-keys", keys))
    assert "the auxiliary focus loss is off" in capsys.readouterr().out
    m = metrics(out)
    assert [x["step"] for x in m] == [1, 2, 3] and all(np.isfinite(x["loss"]) and "focus_loss" not in x for x in m)
    conv = D.DemoDataset(str(L.import_dataset(src, shared["root"] / "cache-run-foreign", keys, "absolute")),
                         control="absolute")
    assert not L.has_focus_targets(conv) and conv.instructions == native.instructions
    for k in ("top", "wrist", "state", "actions"):
        np.testing.assert_array_equal(getattr(conv, k), getattr(native, k))


@pytest.mark.parametrize("case, kw, extra, msg", [
    ("nocam", {}, [], r"camera 'top': feature 'observation.images.top' is missing"),
    ("state", {"state": 7}, ["--lerobot-keys", "top=observation.images.front,wrist=observation.images.hand"],
     r"state: .* has 7 entries"),
    ("square", {"width": SIZE * 2}, ["--lerobot-keys", "top=observation.images.front,wrist=observation.images.hand"],
     r"is 64x128 \(H x W\); the policy needs square images"),
    ("action", {"action": 5}, ["--lerobot-keys", "top=observation.images.front,wrist=observation.images.hand"],
     r"action: .* has 5 entries, control 'absolute' needs 6"),
    ("size", {"size": 32}, ["--lerobot-keys", "top=observation.images.front,wrist=observation.images.hand"],
     r"images are 32 px, the backbone takes 64 px"),
    ("empty", {}, ["--lerobot-keys", "top=observation.images.front,wrist=observation.images.hand"],
     r"no meta/tasks.parquet \(an incomplete or unfinalised dataset\)"),
])
def test_misfit_datasets_are_refused_before_any_work(shared, case, kw, extra, msg):
    """Refused from meta/info.json alone with a message naming the problem; the run directory is
    not even created."""
    src = _foreign(shared["root"] / f"bad-{case}", None, frames=False, **kw)
    out = shared["root"] / f"run-bad-{case}"
    with pytest.raises(SystemExit, match=msg):
        train.main(tiny_args(shared, out, "--lerobot", str(src), *extra))
    assert not out.exists()


def test_key_mapping_errors():
    assert L.parse_keys("top=a, state=b")["top"] == "a" and L.parse_keys(None) == L.DEFAULT_KEYS
    with pytest.raises(ValueError, match="ROLE=KEY"):
        L.parse_keys("camera=observation.images.top")
    with pytest.raises(ValueError, match="ROLE=KEY"):
        L.parse_keys("top=")


def test_video_export_round_trip_within_the_codec_error(shared, tmp_path):
    """--video (h264, lossy): ledataset decodes it (pyav); state, actions, focus targets and
    instructions come back exactly, images only close -- mean absolute error a few grey levels
    (measured 1.9 wrist / 3.2 top of 255 on 64 px renders; bounded here at 16)."""
    src = tmp_path / "lr-video"
    L.export(shared["native"], src, video=True, vcodec="h264")
    assert L.read_info(src)["features"]["observation.images.top"]["dtype"] == "video"
    conv = D.DemoDataset(str(L.import_dataset(src, tmp_path / "cache", control="absolute")), control="absolute")
    native = D.DemoDataset(str(shared["native"]), control="absolute")
    for k in ("state", "actions", "focus_xy"):
        np.testing.assert_array_equal(getattr(conv, k), getattr(native, k))
    assert conv.instructions == native.instructions and L.has_focus_targets(conv)
    for k in ("top", "wrist"):
        err = np.abs(getattr(conv, k).astype(np.int16) - getattr(native, k).astype(np.int16))
        assert 0 < err.mean() < 16, (k, float(err.mean()))


def test_command_line(shared, tmp_path, capsys):
    """export refuses an existing --out (exit 2, nothing written); import prints the cached
    dataset directory, the same one on a second call."""
    out = tmp_path / "exists"
    out.mkdir()
    with pytest.raises(SystemExit) as e:
        L.main(["export", "--data", str(shared["native"]), "--out", str(out)])
    assert e.value.code == 2 and "exists" in capsys.readouterr().err and not any(out.iterdir())
    src = tmp_path / "lr"
    L.main(["export", "--data", str(shared["native"]), "--out", str(src)])
    assert json.loads(capsys.readouterr().out)["frames"] == len(D.DemoDataset(str(shared["native"]), control="absolute"))
    L.main(["import", "--src", str(src), "--cache-dir", str(tmp_path / "c")])
    first = capsys.readouterr().out.strip()
    L.main(["import", "--src", str(src), "--cache-dir", str(tmp_path / "c")])
    assert capsys.readouterr().out.strip() == first and D.read_index(first)["source"]["lerobot"] == str(src.resolve())

