"""Pictures (issue 22, item 6): filmed episodes (sim.rollout render_episodes, sim.video, eval.py
success --video), the rollout strip, the per-angle success plot's Wilson bars, the loss curve."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import sim
from sim.rollout import run_episodes, wilson
from sim.video import BAND_PX, annotate, annotate_episode, outcome_text, write_video

from scripts import load_script  # noqa: E402
from test_rollout import ExpertPolicy  # noqa: E402

BK = dict(image_size=64, patch=8, vit_dim=16, vit_depth=1, heads=2)   # the env's 64 px images


# ----------------------------------------------------------------------------- rollout frames
def test_rendering_episodes_changes_no_count():
    """render_episodes films the first N episodes at render_size (reset frame + one per step)
    without changing any outcome, length or noise (the seeding rule is untouched)."""
    kw = dict(seed=7, workers=2, env_kwargs={"max_steps": 60})
    p0, p1 = ExpertPolicy(), ExpertPolicy()
    r0 = run_episodes(p0, "place", 3, **kw)
    r1 = run_episodes(p1, "place", 3, render_episodes=2, render_size=48, **kw)
    assert r1["per_episode"] == r0["per_episode"] and p1.noise.keys() == p0.noise.keys()
    assert "renders" not in r0 and sorted(r1["renders"]) == [sim.EVAL_SEED_BASE, sim.EVAL_SEED_BASE + 1]
    for e in r1["per_episode"][:2]:
        rec = r1["renders"][e["seed"]]
        assert len(rec["frames"]) == e["length"] + 1
        assert rec["frames"][0].shape == (48, 48, 3) and rec["frames"][0].dtype == np.uint8
        assert rec["instruction"].startswith("put the ")
    with pytest.raises(ValueError, match="render_episodes"):
        run_episodes(ExpertPolicy(), "place", 1, render_episodes=-1)
    with pytest.raises(ValueError, match="render_size"):
        run_episodes(ExpertPolicy(), "place", 1, render_episodes=1, render_size=8)
    with pytest.raises(ValueError, match="width"):
        run_episodes(ExpertPolicy(), "place", 1, render_episodes=1, env_kwargs={"width": 100})


# ----------------------------------------------------------------------------- sim.video
def test_annotate_and_write_video(tmp_path):
    fr = [np.full((40, 40, 3), 100 + t, np.uint8) for t in range(5)]
    out = annotate_episode(fr, "put the red block on the blue pad", True, 4)
    assert len(out) == 5 and all(o.shape == (40 + 2 * BAND_PX, 40, 3) for o in out)
    assert (out[-1][BAND_PX, 20] == (40, 170, 70)).all()           # the success border on the last frame
    assert (out[0][BAND_PX + 20, 20] == 100).all()                  # the image itself is kept
    assert out[0][:BAND_PX].std() > 0                                # text drawn in the band
    assert outcome_text(False, 120) == "failure after 120 steps"
    for fmt in ("mp4", "gif"):
        p = write_video(tmp_path / "ep", out, fmt=fmt)
        assert p == tmp_path / f"ep.{fmt}" and p.stat().st_size > 100
    assert sorted(x.name for x in tmp_path.iterdir()) == ["ep.gif", "ep.mp4"]   # no temporary left
    with pytest.raises(ValueError, match="uint8"):
        annotate(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="one size"):
        write_video(tmp_path / "bad", [fr[0], np.zeros((8, 8, 3), np.uint8)])


# ----------------------------------------------------------------------------- eval.py --video
@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    from models import build_policy
    torch.manual_seed(0)
    p = build_policy("baseline", 4, fields=2, depth=1, heads=1, horizon=4, n_action_steps=4, backbone_kwargs=BK,
                     control="absolute").eval()
    p.fit_normalizer(torch.randn(20, 6), torch.randn(20, p.action_dim))
    d = tmp_path_factory.mktemp("pol") / "policy"
    p.save_pretrained(d, extra={"run": {"tasks": "place", "start_radius": 0.1}})
    return d


@pytest.mark.parametrize("flags, msg", [(["--video-episodes", "-1"], "--video-episodes: must be >= 1"),
                                        (["--video-episodes", "2"], "--video-episodes needs --video"),
                                        (["--video-size", "64"], "--video-size needs --video"),
                                        (["--video", "FILE"], "is not a directory"),
                                        (["--video", "FILE/sub"], "is not a directory"),
                                        (["--video", "DIR", "--video-size", "8"], "--video-size: must be >= 16")])
def test_eval_video_flags_are_checked_before_work(tmp_path, capsys, flags, msg):
    ev = load_script("eval.py")
    (tmp_path / "FILE").write_text("x")
    flags = [str(tmp_path / f) if f.startswith(("FILE", "DIR")) else f for f in flags]
    with pytest.raises(SystemExit) as e:
        ev.main(["success", "--run", str(tmp_path / "no-such-run")] + flags)   # refused before the run is read
    assert e.value.code == 2 and msg in capsys.readouterr().err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["FILE"]


def test_eval_success_video_keeps_the_counts(tiny_policy, tmp_path, capsys):
    ev = load_script("eval.py")
    base = ["success", "--run", str(tiny_policy), "--tasks", "place", "--episodes", "2", "--workers", "2",
            "--n-action-steps", "4", "--json"]
    ev.main(base)
    plain = json.loads(capsys.readouterr().out)["results"][str(tiny_policy)]
    ev.main(base + ["--video", str(tmp_path / "v"), "--video-episodes", "1", "--video-size", "32"])
    filmed = json.loads(capsys.readouterr().out)["results"][str(tiny_policy)]
    videos = filmed["tasks"]["place"].pop("videos")
    assert filmed == plain                                     # the same counts, lengths and settings
    ext = sim.video.video_format()
    assert videos == [str(tmp_path / "v" / "place" / f"seed{sim.EVAL_SEED_BASE + i}.{ext}") for i in range(1)]
    assert all(Path(v).stat().st_size > 100 for v in videos)


# ----------------------------------------------------------------------------- the strip, plots, loss curve
def test_rollout_strip(tiny_policy, tmp_path):
    from PIL import Image
    rs = load_script("experiments/rollout_strip.py")
    out = tmp_path / "strip.png"
    rs.main(["--run", str(tiny_policy), "--scene-seed", "1000003", "--rotation", "90", "--frames", "4",
             "--size", "48", "--out", str(out)])
    im = np.asarray(Image.open(out))
    assert im.shape == (BAND_PX + 2 * (BAND_PX + 48 + BAND_PX), 4 * 48, 3)   # head, 2 x (label, tiles, steps)
    assert rs.pick(43, 6) == [0, 8, 17, 25, 34, 42] and rs.pick(3, 6) == [0, 1, 2]
    for flags, msg in ((["--frames", "1"], "--frames"), (["--out", str(tmp_path / "x.jpg")], ".png"),
                       (["--out", str(tmp_path)], "directory"), (["--rotation", "nan"], "finite")):
        with pytest.raises(SystemExit):
            rs.main(["--run", str(tiny_policy), "--out", str(out)] + flags)


def test_wilson_bars_are_the_wilson_interval(tmp_path):
    from sim.plots import success_vs_angle, wilson_bars
    rate, lo, hi = wilson_bars([(7, 10), (0, 10), (10, 10)])
    for (k, n), r, a, b in zip([(7, 10), (0, 10), (10, 10)], rate, lo, hi):
        w = wilson(k, n)
        assert r == pytest.approx(100 * k / n)
        assert (r - a, r + b) == pytest.approx((100 * w[0], 100 * w[1]))
    p = success_vs_angle({"a": {0.0: (7, 10), 90.0: (5, 10)}, "b": {0.0: (1, 10)}}, tmp_path / "r.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_loss_curve_from_the_whole_log(tmp_path):
    from models.loss_curve import write_loss_curve
    assert write_loss_curve(tmp_path)[0] is None                       # no metrics: skipped, said why
    rows = [{"step": s, "loss": 1.0 / s, "focus_loss": 0.1 / s, "lr": 1e-3} for s in (5, 10, 15)]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n{\"step\": 2")  # a cut line
    path, msg = write_loss_curve(tmp_path)
    assert path == tmp_path / "loss.png" and "loss.png" in msg
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_loss_curve_is_skipped_without_matplotlib(tmp_path, monkeypatch):
    from models.loss_curve import write_loss_curve
    (tmp_path / "metrics.jsonl").write_text(json.dumps({"step": 1, "loss": 0.5}) + "\n")
    monkeypatch.setitem(sys.modules, "matplotlib", None)          # import matplotlib -> ImportError
    path, msg = write_loss_curve(tmp_path)
    assert path is None and "matplotlib is not installed" in msg and not (tmp_path / "loss.png").exists()
