"""Pluggable frozen encoders from local weights (models/encoders.py, issue 22 item 4).

A tiny randomly initialised ``transformers`` ViT is saved to a temporary folder with
``save_pretrained`` and plugged into the backbone: its tokens are the model's patch tokens in
row-major order; an EquiVLA policy on it trains, saves, reloads to identical outputs and stays
exactly C_4-equivariant; a policy or backbone refuses a folder whose weights changed; bad
folders and a missing ``transformers`` get clear errors; ``train.py --encoder`` checks its input
before any work and runs end to end.  Nothing is downloaded.  Tests that need transformers skip
where it is absent (the ``hf`` extra; CI installs it).
"""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from models.backbone import Backbone
from models.encoders import HFVisionEncoder
from models.equivariance import epsilon_eq
from models.policy import build_policy, from_pretrained, save_pretrained

ROOT = Path(__file__).resolve().parents[1]


def _save_vit(folder, image_size=32, patch=8, hidden=16, layers=1, seed=0, **kw):
    """A random ``transformers.ViTModel`` saved to ``folder`` (safetensors); returns it (eval)."""
    transformers = pytest.importorskip("transformers")
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        cfg = transformers.ViTConfig(image_size=image_size, patch_size=patch, hidden_size=hidden,
                                     num_hidden_layers=layers, num_attention_heads=2, intermediate_size=2 * hidden, **kw)
        m = transformers.ViTModel(cfg)
    m.save_pretrained(folder)
    return m.eval()


def _policy(backbone, u=4):
    """A tiny grounded EquiVLA policy on ``backbone`` with random non-zero weights (test_grounding's)."""
    from test_grounding import _random_weights
    torch.manual_seed(0)
    p = build_policy("equivla", u, backbone=backbone, control="relative", fields=4, depth=1, heads=2, horizon=4,
                     n_action_steps=4, keypoints=2, grounding="fused")
    p.fit_normalizer(torch.randn(200, 6) * 0.3, torch.randn(200, p.action_dim) * 0.1)
    return _random_weights(p).eval()


# ----------------------------------------------------------------------------- the encoder
def test_tokens_are_the_models_patch_tokens_row_major(tmp_path):
    m = _save_vit(tmp_path / "vit")
    enc = HFVisionEncoder(tmp_path / "vit")
    assert (enc.grid, enc.dim, enc.image_size, enc.prefix_tokens) == (4, 16, 32, 1)
    assert not any(p.requires_grad for p in enc.parameters())
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        ref = m(pixel_values=(x - 0.5) / 0.5).last_hidden_state[:, 1:]  # transformers' default normalisation, CLS dropped
        torch.testing.assert_close(enc(x), ref, rtol=0, atol=1e-6)
    enc.train()
    assert enc.training and not enc.model.training  # frozen: never dropout
    with pytest.raises(ValueError, match=r"\(B, 3, 32, 32\)"):
        enc(torch.rand(2, 3, 64, 64))
    with pytest.raises(ValueError, match="frozen"):
        enc(x, patch_mask=torch.zeros(2, 16, dtype=torch.bool))

    # layout: with no transformer layer every token sees its own patch only; changing the pixels
    # of patch (row 1, col 2) -- rows 8..15 from the top, columns 16..23 -- changes token 1*4 + 2 alone
    _save_vit(tmp_path / "vit0", layers=0)
    enc0 = HFVisionEncoder(tmp_path / "vit0")
    y = x.clone()
    y[:, :, 8:16, 16:24] = torch.rand(2, 3, 8, 8)
    with torch.no_grad():
        changed = (enc0(y) - enc0(x)).abs().amax(-1) > 1e-6  # (B, N)
    assert changed.nonzero()[:, 1].tolist() == [6, 6]

    # the folder's preprocessor_config.json sets the normalisation (and enters the fingerprint)
    pp = dict(do_rescale=True, rescale_factor=1 / 255, do_normalize=True, image_mean=[0.1, 0.2, 0.3],
              image_std=[0.5, 0.25, 0.2])
    (tmp_path / "vit" / "preprocessor_config.json").write_text(json.dumps(pp))
    enc2 = HFVisionEncoder(tmp_path / "vit")
    mean, std = torch.tensor(pp["image_mean"]).reshape(1, 3, 1, 1), torch.tensor(pp["image_std"]).reshape(1, 3, 1, 1)
    with torch.no_grad():
        torch.testing.assert_close(enc2(x), m(pixel_values=(x - mean) / std).last_hidden_state[:, 1:], rtol=0, atol=1e-6)
    assert enc2.fingerprint != enc.fingerprint


def test_bad_folders_are_refused_clearly(tmp_path):
    transformers = pytest.importorskip("transformers")
    from safetensors.torch import load_file, save_file
    with pytest.raises(FileNotFoundError, match="encoder folder not found"):
        HFVisionEncoder(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no config.json"):
        HFVisionEncoder(tmp_path / "empty")
    pickled = tmp_path / "pickled"
    _save_vit(tmp_path / "tmp").save_pretrained(pickled, safe_serialization=False)
    with pytest.raises(ValueError, match="no \\*.safetensors"):
        HFVisionEncoder(pickled)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "config.json").write_text('{"hello": 1}')
    save_file({"w": torch.zeros(1)}, str(junk / "model.safetensors"))
    with pytest.raises(ValueError, match="not a transformers model folder"):
        HFVisionEncoder(junk)
    _save_vit(tmp_path / "wide", image_size=[32, 48])
    with pytest.raises(ValueError, match="not square"):
        HFVisionEncoder(tmp_path / "wide")
    bert = transformers.BertModel(transformers.BertConfig(vocab_size=20, hidden_size=16, num_hidden_layers=1,
                                                          num_attention_heads=2, intermediate_size=32))
    bert.save_pretrained(tmp_path / "bert")
    with pytest.raises(ValueError, match="no image_size"):
        HFVisionEncoder(tmp_path / "bert")
    # a folder whose weights do not cover the model (a weight would be random) is refused
    _save_vit(tmp_path / "partial")
    sd = load_file(str(tmp_path / "partial" / "model.safetensors"))
    del sd["layernorm.weight"]
    save_file(sd, str(tmp_path / "partial" / "model.safetensors"), metadata={"format": "pt"})
    with pytest.raises(ValueError, match="layernorm.weight"):
        HFVisionEncoder(tmp_path / "partial")


def test_missing_transformers_is_named(tmp_path, monkeypatch):
    """Runs without transformers too: the error names the package and how to install it, also
    when a saved backbone's config asks for such an encoder."""
    folder = tmp_path / "vit"
    folder.mkdir()
    (folder / "config.json").write_text('{"model_type": "vit"}')
    (folder / "model.safetensors").write_bytes(b"")
    monkeypatch.setitem(sys.modules, "transformers", None)  # `import transformers` raises ImportError
    with pytest.raises(ImportError, match=r"'transformers'.*pip install"):
        HFVisionEncoder(folder)
    cfg = dict(dim=16, fusion_depth=1, heads=2, max_len=16, wrist_grid=4, vit_class="HFVisionEncoder",
               vit=dict(kind="hf", folder=str(folder), fingerprint="0" * 64))
    with pytest.raises(ImportError, match="policy-dir/config.json was built on a Hugging Face encoder.*transformers"):
        Backbone.from_config(cfg, where="policy-dir/config.json")


def test_importing_models_does_not_import_transformers():
    code = ("import sys, models, models.encoders, models.policy, models.pretrain; "
            "assert 'transformers' not in sys.modules, 'transformers was imported'")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr


# ----------------------------------------------------------------------------- backbone and policy
def test_equivla_on_a_plugged_encoder_trains_reloads_identically_and_is_c4_exact(tmp_path):
    from test_grounding import _obs
    folder = tmp_path / "vit"
    _save_vit(folder)
    bb = Backbone(vit=HFVisionEncoder(folder), fusion_depth=1, heads=2)
    cfg = bb.config()
    assert cfg["vit_class"] == "HFVisionEncoder" and cfg["dim"] == 16
    assert cfg["vit"]["kind"] == "hf" and cfg["vit"]["folder"] == str(folder.resolve())
    assert cfg["vit"]["fingerprint"] == bb.vit.fingerprint and len(bb.vit.fingerprint) == 64

    p = _policy(bb)
    obs = _obs(B=2)
    p.train()
    batch = dict(obs, actions=torch.randn(2, 4, p.action_dim) * 0.1, focus_xy=torch.randn(2, 2, 2) * 0.1)
    loss, info = p(batch, noise_samples=2)
    loss.backward()
    assert torch.isfinite(loss) and "focus_loss" in info
    assert p.token_gate.W.weight.grad.abs().sum() > 0
    assert all(q.grad is None for q in p.backbone.vit.parameters())  # frozen: nothing flows into it
    p.eval()

    save_pretrained(p, tmp_path / "pol")
    saved = json.loads((tmp_path / "pol" / "config.json").read_text())["policy"]["backbone"]
    assert saved["vit"] == cfg["vit"]
    q = from_pretrained(tmp_path / "pol")
    assert isinstance(q.backbone.vit, HFVisionEncoder) and q.backbone.vit.fingerprint == bb.vit.fingerprint
    noise = torch.randn(2, *p.chunk_shape)
    a_p, a_q = p.predict_action_chunk(obs, noise=noise), q.predict_action_chunk(obs, noise=noise)
    assert torch.equal(a_p, a_q)

    # exact C_4 equivariance end to end (frame averaging over the plugged encoder), not vacuous:
    # a quarter turn of the scene changes the chunk, by rho_a(g) to float round-off
    r = epsilon_eq(q, _obs())
    assert r["max"] < 1e-4 * max(r["scale"], 1.0), r
    turned = q.predict_action_chunk(q.rotate_observation(obs, 1), noise=q.rotate_actions(noise, 1))
    assert (turned - a_q).abs().max() > 1e-3

    # the backbone file round trip re-creates the encoder from the recorded folder
    bb.save(tmp_path / "bb.safetensors")
    bb2 = Backbone.load(tmp_path / "bb.safetensors")
    assert isinstance(bb2.vit, HFVisionEncoder) and bb2.fingerprint() == bb.fingerprint()

    # other weights in the folder: both refuse, naming the fingerprint
    _save_vit(folder, seed=1)
    with pytest.raises(ValueError, match="fingerprint"):
        from_pretrained(tmp_path / "pol")
    with pytest.raises(ValueError, match="fingerprint"):
        Backbone.load(tmp_path / "bb.safetensors")
    # ... and an explicitly given encoder is checked the same way
    with pytest.raises(ValueError, match="fingerprint"):
        Backbone.load(tmp_path / "bb.safetensors", vit=HFVisionEncoder(folder))
    # a folder that is gone
    shutil.rmtree(folder)
    with pytest.raises(FileNotFoundError, match=r"config.json was built on the HFVisionEncoder in .*missing"):
        from_pretrained(tmp_path / "pol")


def test_pretraining_trains_the_fusion_over_a_frozen_encoder(tmp_path):
    from models.pretrain import pretrain_backbone
    _save_vit(tmp_path / "vit")
    g = torch.Generator().manual_seed(0)
    n = 8
    frames = dict(top=torch.randint(0, 256, (n, 32, 32, 3), dtype=torch.uint8, generator=g).numpy(),
                  wrist=torch.randint(0, 256, (n, 32, 32, 3), dtype=torch.uint8, generator=g).numpy(),
                  focus_xy=(torch.rand(n, 2, 2, generator=g) * 0.2 - 0.1).numpy(),
                  instruction=["put the red block on the blue pad"] * n)
    torch.manual_seed(0)
    bb = Backbone(vit=HFVisionEncoder(tmp_path / "vit"), fusion_depth=1, heads=2)
    before = {k: v.clone() for k, v in bb.state_dict().items()}
    out = pretrain_backbone(frames, steps=3, batch=4, group_order=4, backbone=bb, half_width=0.2, log=None,
                            log_every=3, progress=False)
    after = out.state_dict()
    enc_keys = [k for k in after if k.startswith("vit.")]
    assert enc_keys and all(torch.equal(before[k], after[k]) for k in enc_keys)
    assert any(not torch.equal(before[k], after[k]) for k in after if k.startswith("fusion."))
    assert not torch.equal(before["word_embed.weight"], after["word_embed.weight"])
    assert out.pretrain_log[-1]["rec"] == 0.0 and out.pretrain_log[-1]["ground"] > 0


# ----------------------------------------------------------------------------- train.py --encoder
def _train_args(tmp_path, encoder, backbone, steps=2):
    return ["--encoder", str(encoder), "--backbone", str(backbone), "--variant", "equivla", "--tasks", "pick_place",
            "--episodes", "2", "--recovery-episodes", "0", "--data-dir", str(tmp_path / "data"),
            "--pretrain-steps", "2", "--pretrain-scenes", "4", "--cache-dir", str(tmp_path / "cache"),
            "--steps", str(steps), "--batch-size", "4", "--out", str(tmp_path / "run"), "--fields", "2",
            "--depth", "1", "--heads", "1", "--ckpt-every", "2", "--log-every", "1", "--eval-episodes", "0",
            "--group-order", "4", "--no-bf16"]


def test_train_encoder_flag_checks_its_input_before_any_work(tmp_path):
    from scripts import load_script
    train = load_script("train.py")
    size = train.camera_size()
    bb_path = tmp_path / "bb.safetensors"

    def check(encoder, match):
        cfg = train.parse_args(_train_args(tmp_path, encoder, bb_path))
        with pytest.raises(SystemExit, match=match):
            train.check_paths(cfg)
        assert not (tmp_path / "data").exists()  # nothing collected

    check(tmp_path / "nowhere", "--encoder .*nowhere: encoder folder not found")
    _save_vit(tmp_path / "small", image_size=size // 2, patch=size // 8)
    check(tmp_path / "small", f"takes {size // 2}x{size // 2} images, the simulator's camera gives {size}x{size}")
    _save_vit(tmp_path / "vit", image_size=size, patch=size // 4)
    Backbone(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2).save(bb_path)  # a TinyViT backbone
    check(tmp_path / "vit", "was pretrained over a TinyViT, not over --encoder")
    bb_path.unlink()
    train.check_paths(train.parse_args(_train_args(tmp_path, tmp_path / "vit", bb_path)))  # a good one passes


def test_train_with_encoder_end_to_end(tmp_path):
    from scripts import load_script
    train = load_script("train.py")
    size = train.camera_size()
    folder = tmp_path / "vit"
    _save_vit(folder, image_size=size, patch=size // 4)
    bb_path = tmp_path / "bb.safetensors"
    train.main(_train_args(tmp_path, folder, bb_path))  # pretrains the fusion over the encoder, trains 2 steps
    bb = Backbone.load(bb_path)
    assert isinstance(bb.vit, HFVisionEncoder) and bb.vit.fingerprint == HFVisionEncoder(folder).fingerprint
    pol = from_pretrained(tmp_path / "run" / "policy")
    assert pol.config.backbone["vit"]["folder"] == str(folder.resolve())
    assert pol.backbone.fingerprint() == bb.fingerprint()  # the frozen backbone is the pretrained one
    train.main(_train_args(tmp_path, folder, bb_path, steps=3))  # the same command resumes on that backbone
