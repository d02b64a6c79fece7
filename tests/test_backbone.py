"""Backbone: tokenizer, save/load, fingerprint, freezing, pretraining (tiny)."""
import numpy as np
import pytest
import torch

from models.backbone import Backbone, Tokenizer, TinyViT
from models.pretrain import pretrain_backbone

BK = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)


def test_tokenizer():
    tok = Tokenizer(max_len=8)
    ids, mask = tok.encode(["Put the RED block, on the blue pad.", "", "qwerty uiop"])
    assert ids.shape == (3, 8) and mask.dtype == torch.bool
    assert mask[0].sum() == 8 and mask[1].sum() == 1 and mask[2].sum() == 2
    assert (ids[2, :2] == tok.unk_id).all() and ids[0, 0] == tok.index["put"]
    assert ids[0, 2] == tok.index["red"]


def test_shapes_and_grid():
    bb = Backbone(**BK)
    x = torch.rand(2, 3, 32, 32)
    assert bb.vit(x).shape == (2, 64, 16) and bb.grid == 8
    w = bb.wrist_tokens(x)
    assert w.shape == (2, 16, 16)
    ids, m = bb.encode_text(["put the red block on the blue pad"] * 2)
    assert bb.fuse(bb.vit(x), w, ids, m).shape == (2, 64 + 16 + 16, 16)
    with pytest.raises(ValueError, match="32"):
        bb.vit(torch.rand(2, 3, 40, 40))


def test_save_load_fingerprint(tmp_path):
    bb = Backbone(**BK)
    path = tmp_path / "bb.safetensors"
    bb.save(path)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bb.safetensors"]  # one file: config in its metadata
    bb2 = Backbone.load(path)
    assert bb2.fingerprint() == bb.fingerprint()
    x = torch.rand(1, 3, 32, 32)
    torch.testing.assert_close(bb2.vit(x), bb.vit(x))
    with pytest.raises(FileNotFoundError):
        Backbone.load(tmp_path / "missing.safetensors")
    (tmp_path / "bad.safetensors").write_bytes(b"not a safetensors file at all")
    with pytest.raises(OSError, match="bad.safetensors: truncated or corrupted"):
        Backbone.load(tmp_path / "bad.safetensors")
    bb3 = Backbone(**BK)
    assert bb3.fingerprint() != bb.fingerprint()


def test_freeze():
    bb = Backbone(**BK).freeze()
    assert all(not p.requires_grad for p in bb.parameters())
    bb.train()
    assert not bb.training


def test_custom_patch_encoder_plugs_in():
    class Enc(torch.nn.Module):  # any (B,3,H,W) -> (B, n*n, D) module with .grid/.dim/.image_size
        grid, dim, image_size = 4, 12, 16
        def __init__(self):
            super().__init__(); self.c = torch.nn.Conv2d(3, 12, 4, 4)
        def forward(self, x):
            return self.c(x).flatten(2).transpose(1, 2)
    from models.policy import build_policy
    p = build_policy("equivla", 4, backbone=Backbone(vit=Enc(), dim=16, heads=2), control="relative",
                     fields=2, depth=1, heads=1, horizon=4, n_action_steps=4)
    p.fit_normalizer(torch.randn(10, 6), torch.randn(10, 5))
    obs = dict(top=torch.rand(2, 3, 16, 16), wrist=torch.rand(2, 3, 16, 16), state=torch.randn(2, 6), instruction=["a", "b"])
    assert p.predict_action_chunk(obs).shape == (2, 4, 5)


def test_pretrain_tiny_decreases_loss(tmp_path):
    rng = np.random.default_rng(0)
    N = 40
    top = np.zeros((N, 32, 32, 3), np.uint8)
    focus = rng.uniform(-0.3, 0.3, (N, 2, 2)).astype(np.float32)
    for i in range(N):  # a bright square at the focus position -> learnable grounding
        c = ((focus[i, 0] / 0.3) * 10 + 16).astype(int)
        top[i, 32 - c[1] - 2: 32 - c[1] + 2, c[0] - 2:c[0] + 2] = 255
    frames = dict(top=top, wrist=top.copy(), focus_xy=focus, instruction=["put the red block on the blue pad"] * N)
    bb = pretrain_backbone(frames, steps=30, batch=8, log_every=10, log=None, **BK, half_width=0.22)
    log = bb.pretrain_log
    assert len(log) == 3 and log[-1]["rec"] < log[0]["rec"]
    bb.save(tmp_path / "bb.safetensors")
    assert Backbone.load(tmp_path / "bb.safetensors").fingerprint() == bb.fingerprint()
    with pytest.raises(ValueError, match="focus_xy"):
        pretrain_backbone(dict(frames, focus_xy=focus[:, :1]), steps=1, **BK, half_width=0.22)


def test_pretrain_progress_bar_and_summary(capsys):
    """``progress`` (default on) draws a tqdm bar on stderr and ends with a one-line summary;
    ``progress=False`` writes nothing there; the curve is the same either way."""
    rng = np.random.default_rng(2)
    top = rng.integers(0, 255, (8, 32, 32, 3), dtype=np.uint8)
    frames = dict(top=top, wrist=top.copy(), focus_xy=rng.uniform(-0.1, 0.1, (8, 2, 2)).astype(np.float32))
    quiet = pretrain_backbone(frames, steps=2, batch=4, log_every=1, log=None, progress=False, **BK,
                              half_width=0.22).pretrain_log
    assert capsys.readouterr().err == ""
    shown = pretrain_backbone(frames, steps=2, batch=4, log_every=1, log=None, **BK, half_width=0.22).pretrain_log
    err = capsys.readouterr().err
    assert "pretrain" in err and err.rstrip().splitlines()[-1].startswith("pretrained 2 steps in ")
    assert [(r["rec"], r["ground"]) for r in quiet] == [(r["rec"], r["ground"]) for r in shown]


def test_pretrain_grounding_weights_points_away_from_the_gripper():
    """With ``state`` in the frames, grounding points at the gripper get weight ~0: when every
    focus point sits on the gripper the grounding loss vanishes; far away it is the plain MSE."""
    rng = np.random.default_rng(1)
    N = 16
    top = rng.integers(0, 255, (N, 32, 32, 3), dtype=np.uint8)
    focus = rng.uniform(-0.15, 0.15, (N, 2, 2)).astype(np.float32)
    state = np.zeros((N, 6), np.float32)
    base = dict(top=top, wrist=top.copy(), focus_xy=focus, instruction=["a"] * N)
    at_grip = dict(base, focus_xy=np.repeat(state[:, None, :2], 2, 1), state=state)
    bb = pretrain_backbone(at_grip, steps=2, batch=4, log_every=1, log=None, **BK, half_width=0.22)
    assert all(r["ground"] == 0.0 for r in bb.pretrain_log)
    far = dict(base, state=np.full((N, 6), 5.0, np.float32))  # gripper far from every point: weight 1
    a = pretrain_backbone(far, steps=2, batch=4, log_every=1, log=None, seed=3, **BK, half_width=0.22).pretrain_log
    b = pretrain_backbone(base, steps=2, batch=4, log_every=1, log=None, seed=3, **BK, half_width=0.22).pretrain_log
    assert a[0]["ground"] == pytest.approx(b[0]["ground"], rel=1e-5)
    with pytest.raises(ValueError, match="state"):
        pretrain_backbone(dict(base, state=state[:3]), steps=1, **BK, half_width=0.22)


def _square_frames(N, seed=0, half_width=0.22, size=32):
    """Frames with a bright square at focus_xy[:, 0] on a dark image of half-width ``half_width``."""
    rng = np.random.default_rng(seed)
    top = np.zeros((N, size, size, 3), np.uint8)
    focus = rng.uniform(-0.6 * half_width, 0.6 * half_width, (N, 2, 2)).astype(np.float32)
    for i in range(N):
        c = (focus[i, 0] / half_width * size / 2 + size / 2).astype(int)
        top[i, size - c[1] - 2: size - c[1] + 2, c[0] - 2:c[0] + 2] = 255
    return dict(top=top, wrist=top.copy(), focus_xy=focus, instruction=["put the red block on the blue pad"] * N)


def test_pretrain_heatmap_grounding_learns_and_reports_heldout_error():
    """The heatmap objective (default) localises a bright square; ``eval_frames`` adds the
    held-out mean distance per point (cm) to every log row, and it falls during training."""
    torch.manual_seed(0)
    train, held = _square_frames(96, seed=0), _square_frames(24, seed=1)
    bb = pretrain_backbone(train, steps=120, batch=16, lr=3e-3, log_every=40, log=None, eval_frames=held, **BK, half_width=0.22)
    log = bb.pretrain_log
    assert {"eval_mover_cm", "eval_dest_cm"} <= set(log[-1])
    assert all(np.isfinite(r["eval_mover_cm"]) for r in log)
    assert log[-1]["eval_mover_cm"] < 0.6 * log[0]["eval_mover_cm"]
    with pytest.raises(ValueError, match="ground_loss"):
        pretrain_backbone(train, steps=1, ground_loss="l1", **BK, half_width=0.22)
    mse = pretrain_backbone(train, steps=2, batch=4, log_every=1, log=None, ground_loss="mse", **BK, half_width=0.22).pretrain_log
    assert np.isfinite(mse[-1]["ground"])


def test_pretrain_cli_adds_scenes_and_logs_heldout_error(tmp_path, capsys):
    """``python -m experiments.pretrain_backbone --scenes N --eval-data DIR``: the demo frames plus N scenes
    per task are pretrained on, the held-out step-0 grounding error is in the saved log, and the
    backbone loads back."""
    import json

    import sim
    from scripts import load_script
    main = load_script("experiments/pretrain_backbone.py").main
    from sim.collect import pretraining_frames as pretrain_frames
    from sim.data import DemoDataset
    d = tmp_path / "place"
    sim.collect.collect("place", 2, d, workers=1, progress=False)
    ds = DemoDataset([d])
    fr = pretrain_frames(ds, scenes=3)
    assert fr["top"].shape[0] == len(ds) + 3 == len(fr["instruction"]) == fr["state"].shape[0]
    assert fr["focus_axis"].shape == (len(ds) + 3, 2, 2) and np.isnan(fr["focus_axis"]).all()  # block, pad
    out = tmp_path / "bb.safetensors"
    assert main(["--data", str(d), "--steps", "2", "--batch", "4", "--scenes", "3", "--eval-data", str(d),
                 "--out", str(out)]) == 0
    assert f"{len(ds) + 3} frames" in capsys.readouterr().out
    log = json.loads((tmp_path / "bb.safetensors.log.json").read_text())["log"]
    assert np.isfinite(log[-1]["eval_mover_cm"]) and np.isfinite(log[-1]["eval_dest_cm"])
    assert Backbone.load(out).image_size == 64
    # the long-axis objective is refused, before any scene is rendered, for data without a long axis
    with pytest.raises(SystemExit):
        main(["--data", str(d), "--steps", "1", "--scenes", "3", "--axis-weight", "1", "--out", str(out)])
    assert "long-axis object" in capsys.readouterr().err


def _bar_frames(N, seed=0, half_width=0.22, size=32):
    """Frames with a bright 12 x 3 px bar at focus_xy[:, 0], its long axis at a random angle phi:
    ``focus_axis[:, 0] = (cos 2 phi, sin 2 phi)``, ``focus_axis[:, 1]`` undefined (NaN)."""
    rng = np.random.default_rng(seed)
    focus = rng.uniform(-0.4 * half_width, 0.4 * half_width, (N, 2, 2)).astype(np.float32)
    phi = rng.uniform(0, np.pi, N)
    yy, xx = np.mgrid[0:size, 0:size]
    px, py = xx + 0.5 - size / 2, size / 2 - (yy + 0.5)          # pixel centres, x right, y up
    top = np.zeros((N, size, size, 3), np.uint8)
    for i in range(N):
        c = focus[i, 0] / half_width * size / 2
        dx, dy = px - c[0], py - c[1]
        along = dx * np.cos(phi[i]) + dy * np.sin(phi[i])
        across = -dx * np.sin(phi[i]) + dy * np.cos(phi[i])
        top[i][(np.abs(along) < 6) & (np.abs(across) < 1.5)] = 255
    axis = np.full((N, 2, 2), np.nan, np.float32)
    axis[:, 0] = np.stack([np.cos(2 * phi), np.sin(2 * phi)], -1)
    return dict(top=top, wrist=np.zeros_like(top), focus_xy=focus, focus_axis=axis,
                instruction=["put the red bar on the blue marker"] * N)


def test_pretrain_axis_objective_learns_the_long_axis_under_rotation(monkeypatch):
    """``axis_weight`` > 0: the axis head, pooled at the named point, learns a bar's long axis from
    C_8-rotated frames -- which works only if the targets turn with the images (rho_2: twice the
    angle) -- and the held-out mean angle error (degrees; about 45 for a guess) falls; the log rows
    carry ``axis``; undefined rows (NaN) stay out; bad settings raise before any step."""
    from models.pretrain import PretrainHeads, axis_angle_error
    torch.manual_seed(0)
    train, held = _bar_frames(128, seed=0), _bar_frames(32, seed=1)
    run = dict(steps=120, batch=16, lr=3e-3, log_every=40, log=None, eval_frames=held, axis_weight=1.0,
               progress=False, **BK, half_width=0.22)
    log = pretrain_backbone(train, **run).pretrain_log
    assert {"axis", "eval_mover_axis_deg", "eval_dest_axis_deg"} <= set(log[-1])
    assert np.isnan(log[-1]["eval_dest_axis_deg"])            # no destination axis anywhere
    assert all(np.isfinite(r["axis"]) for r in log)
    assert log[-1]["eval_mover_axis_deg"] < 20.0, [r["eval_mover_axis_deg"] for r in log]
    # the control: targets that do not turn with the images cannot be learnt
    import models.pretrain as mp
    with monkeypatch.context() as m:
        m.setattr(mp, "_rotate_axes", lambda axes, th: axes)
        wrong = pretrain_backbone(train, **run).pretrain_log
    assert wrong[-1]["eval_mover_axis_deg"] > log[-1]["eval_mover_axis_deg"] + 10, wrong[-1]
    # the angle error: 0 for the same axis, also for the opposite direction (phi + pi); 90 across
    a = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    torch.testing.assert_close(axis_angle_error(a, a), torch.zeros(1, 2))
    torch.testing.assert_close(axis_angle_error(a, -a), torch.full((1, 2), 90.0))
    # without the option the heads and the log are as before (no axis head, no axis column)
    plain = pretrain_backbone(train, steps=2, batch=4, log_every=1, log=None, progress=False, **BK,
                              half_width=0.22).pretrain_log
    assert "axis" not in plain[-1]
    torch.manual_seed(5)
    h0 = PretrainHeads(Backbone(**BK), 4)
    torch.manual_seed(5)
    h1 = PretrainHeads(Backbone(**BK), 4, axis=True)
    assert h0.axis is None and all(torch.equal(p, h1.state_dict()[k]) for k, p in h0.state_dict().items())
    with pytest.raises(ValueError, match="focus_axis"):
        pretrain_backbone({k: v for k, v in train.items() if k != "focus_axis"}, steps=1, axis_weight=1.0,
                          **BK, half_width=0.22)
    with pytest.raises(ValueError, match="focus_axis"):
        pretrain_backbone(dict(train, focus_axis=train["focus_axis"][:, :1]), steps=1, axis_weight=1.0,
                          **BK, half_width=0.22)
    with pytest.raises(ValueError, match="heatmap"):
        pretrain_backbone(train, steps=1, axis_weight=1.0, ground_loss="mse", **BK, half_width=0.22)
    with pytest.raises(ValueError, match="axis_weight"):
        pretrain_backbone(train, steps=1, axis_weight=-1.0, **BK, half_width=0.22)


def test_pretraining_frames_carry_the_long_axes_of_scenes_and_demos(tmp_path):
    """``sim.collect.pretraining_frames``: ``focus_axis`` for the demo frames (the dataset's) and the
    scene frames (from the scene's object yaws): defined exactly on ``sim.data.long_axis_rows`` of
    the task (align: bar and marker), unit rho_2 vectors there; ``train.py`` refuses
    ``--pretrain-axis-weight`` for tasks without a long-axis object before any work."""
    import sim
    from scripts import load_script
    from sim.collect import pretraining_frames
    from sim.data import DemoDataset, long_axis_rows
    assert long_axis_rows("align") == [0, 1] and long_axis_rows("place") == []
    d = tmp_path / "align"
    sim.collect.collect("align", 1, d, workers=1, progress=False)
    ds = DemoDataset([d])
    fr = pretraining_frames(ds, scenes=2)
    a = fr["focus_axis"]
    assert a.shape == (len(ds) + 2, 2, 2) and np.isfinite(a).all()
    np.testing.assert_allclose(np.linalg.norm(a, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(a[:len(ds)], ds.focus_axis)
    train = load_script("train.py")
    with pytest.raises(ValueError, match="long-axis object"):
        train.Config(tasks="place", pretrain_axis_weight=1.0)
    assert train.Config(tasks="align", pretrain_axis_weight=1.0).pretrain_axis_weight == 1.0
