"""Policy interface of the three variants, frozen backbone, bad inputs (issue 4)."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from models.policy import VARIANTS, Policy, build_policy

BK = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)


def _policy(variant, u=4, **kw):
    """A tiny policy; relative control unless ``control`` is given (the batches below have
    5-dimensional relative actions)."""
    torch.manual_seed(0)
    kw.setdefault("control", "relative")
    p = build_policy(variant, u, fields=4, depth=1, heads=2, horizon=4, n_action_steps=2, backbone_kwargs=BK, **kw)
    p.fit_normalizer(torch.randn(100, 6), torch.randn(100, p.action_dim))
    return p


def _batch(B=3, A=5, size=32):
    return dict(top=torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8),
                wrist=torch.randint(0, 256, (B, size, size, 3), dtype=torch.uint8),
                state=torch.randn(B, 6), actions=torch.randn(B, 4, A),
                action_pad=torch.tensor([[False] * 4, [False, False, True, True], [False] * 4])[:B],
                instruction=["put the red block on the blue pad", "stack the green block", "zorp!"][:B])


@pytest.mark.parametrize("variant", VARIANTS)
def test_train_step_and_predict(variant):
    p = _policy(variant).train()
    b = _batch()
    opt = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=1e-3)
    losses = []
    for _ in range(3):  # a few steps on one tiny batch: loss finite, training runs
        loss, info = p(b)
        opt.zero_grad(); loss.backward(); opt.step()
        losses.append(info["loss"])
    assert all(np.isfinite(losses))
    # the frozen backbone gets no gradient; the projector before the frozen fusion does
    assert all(q.grad is None for q in p.backbone.parameters())
    proj = p.perceptor.psi_inv if variant == "equivla" else p.psi
    assert any(q.grad is not None and q.grad.abs().sum() > 0 for q in proj.parameters())
    assert not p.backbone.training  # stays in eval mode inside a training policy
    p.eval()
    a = p.predict_action_chunk(b)
    assert a.shape == (3, 4, 5) and torch.isfinite(a).all()
    # cached features give the same loss path and the same prediction
    f = p.encode_frames(b["top"], b["wrist"])
    keys = {"z_eq", "z_inv", "wrist"} if variant == "equivla" else {"tokens", "wrist"}
    assert set(f) == keys
    noise = torch.randn(3, 4, 5)
    torch.testing.assert_close(p.predict_action_chunk(b, noise=noise),
                               p.predict_action_chunk({k: v for k, v in b.items() if k not in ("top", "wrist")} | {"features": f},
                                                      noise=noise))
    loss, _ = p({k: v for k, v in b.items() if k not in ("top", "wrist")} | {"features": f})
    assert torch.isfinite(loss)


def test_select_action_queue_and_unbatched_obs():
    p = _policy("equiactor").eval()
    b = _batch(B=1)
    obs = {"top": b["top"][0].numpy(), "wrist": b["wrist"][0].numpy(), "state": b["state"][0].numpy(),
           "instruction": "put the red block on the blue pad"}
    a1 = p.select_action(obs)
    assert a1.shape == (5,) and len(p._queue) == 1
    p.select_action(obs)
    assert len(p._queue) == 0
    p.reset()
    assert p.select_action({k: b[k] for k in ("top", "wrist", "state", "instruction")}).shape == (1, 5)


def test_float_images_accepted():
    p = _policy("equivla").eval()
    b = _batch()
    f1 = p.encode_frames(b["top"], b["wrist"])
    f2 = p.encode_frames(b["top"].permute(0, 3, 1, 2).float() / 255, b["wrist"].permute(0, 3, 1, 2).float() / 255)
    torch.testing.assert_close(f1["z_eq"], f2["z_eq"])


def test_absolute_control_and_config_json(tmp_path):
    p = _policy("equivla", 8, control="absolute")
    assert p.action_dim == 6 and p.config.action_rep == "1xR1 + 1x0 + 1xR1 + 1x0"
    json.dumps(dataclasses.asdict(p.config))
    p.save_pretrained(tmp_path / "p")
    q = Policy.from_pretrained(tmp_path / "p")
    b = _batch(A=6)
    noise = torch.randn(3, 4, 6)
    torch.testing.assert_close(p.eval().predict_action_chunk(b, noise=noise), q.eval().predict_action_chunk(b, noise=noise))
    torch.testing.assert_close(q.action_norm.scale, p.action_norm.scale)


def test_bad_inputs():
    p = _policy("equivla")
    b = _batch()
    with pytest.raises(ValueError, match="image size"):
        p.encode_frames(torch.zeros(2, 48, 48, 3, dtype=torch.uint8), torch.zeros(2, 48, 48, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="batched"):
        p.encode_frames(torch.zeros(32, 32, 3, dtype=torch.uint8), torch.zeros(32, 32, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="state"):
        p(dict(b, state=torch.randn(3, 5)))
    with pytest.raises(ValueError, match="actions"):
        p(dict(b, actions=torch.randn(3, 4, 6)))
    with pytest.raises(ValueError, match="actions"):
        p(dict(b, actions=torch.randn(3, 7, 5)))
    with pytest.raises(ValueError, match="NaN"):
        p(dict(b, state=torch.full((3, 6), float("nan"))))
    with pytest.raises(ValueError, match="NaN"):
        p(dict(b, actions=torch.full((3, 4, 5), float("nan"))))
    with pytest.raises(ValueError, match="NaN"):
        p.encode_frames(torch.full((3, 3, 32, 32), float("nan")), b["wrist"])
    # features cached for C_4 fed to a C_8 policy
    p8 = _policy("equivla", 8)
    f4 = p.encode_frames(b["top"], b["wrist"])
    with pytest.raises(ValueError, match="group order mismatch"):
        p8({k: v for k, v in b.items() if k not in ("top", "wrist")} | {"features": f4})
    # baseline-type features to an equivla policy
    fb = _policy("baseline").encode_frames(b["top"], b["wrist"])
    with pytest.raises(ValueError, match="z_eq"):
        p({k: v for k, v in b.items() if k not in ("top", "wrist")} | {"features": fb})
    # wrong grid
    bad = dict(f4, z_eq=f4["z_eq"][:, :49])
    with pytest.raises(ValueError, match="tokens"):
        p({k: v for k, v in b.items() if k not in ("top", "wrist")} | {"features": bad})
    with pytest.raises(ValueError, match="variant"):
        build_policy("gr00t", 8)
    with pytest.raises(ValueError, match="control"):
        build_policy("equivla", 8, control="velocity", backbone_kwargs=BK)
    q = build_policy("baseline", 4, control="relative", fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     backbone_kwargs=BK)
    with pytest.raises(ValueError, match="normaliser not fitted"):
        q(b)


@pytest.mark.parametrize("variant", VARIANTS)
def test_noise_samples_and_focus_aux(variant):
    """Several noise samples per observation share one context (loss still finite, gradients
    reach the context); the auxiliary focus head adds its loss and learns on one batch; for
    EquiVLA C_4 the focus prediction is exactly equivariant (keypoints are exact for u | 4)."""
    from cyclic import Rep, rotate_image

    p = _policy(variant, keypoints=2, focus_aux=True, focus_relative=True).train()
    b = dict(_batch(), focus_xy=torch.randn(3, 2, 2) * 0.1)
    opt = torch.optim.AdamW([q for q in p.parameters() if q.requires_grad], lr=3e-3)
    aux = []
    for _ in range(25):
        loss, info = p(b, noise_samples=3)
        assert loss.item() > info["loss"]  # total = flow + focus
        opt.zero_grad(); loss.backward(); opt.step()
        aux.append(info["focus_loss"])
    assert aux[-1] < 0.9 * aux[0]
    with pytest.raises(ValueError, match="noise_samples"):
        p(b, noise_samples=0)
    with pytest.raises(ValueError, match="keypoints"):
        _policy(variant, keypoints=0, focus_aux=True, focus_relative=False)
    with pytest.raises(ValueError, match="focus_aux"):
        _policy(variant, keypoints=2, focus_aux=False, focus_relative=True)
    assert p.predict_action_chunk(b).shape == (3, 4, 5)
    if variant == "equivla":
        p.eval()
        top = b["top"].permute(0, 3, 1, 2).float() / 255
        rep = Rep("2xR1", 4)
        with torch.no_grad():
            def pred(img):
                f = p.encode_frames(img, b["wrist"])
                return p.focus_head(p.context(f, b["instruction"], 3)[4])
            y = pred(top)
            for g in range(4):
                torch.testing.assert_close(pred(rotate_image(top, g, 4)), rep.act(g, y), atol=1e-4, rtol=1e-4)


def test_focus_oracle_diagnostic():
    """focus_oracle feeds the true focus points (privileged) to the head: it needs them in the
    batch / observation, and it needs focus_relative."""
    p = _policy("baseline", keypoints=2, focus_aux=True, focus_relative=True, focus_oracle=True)
    b = dict(_batch(), focus_xy=torch.randn(3, 2, 2) * 0.1)
    loss, info = p(b)
    assert np.isfinite(info["loss"])
    out = p.predict_action_chunk(b)
    assert out.shape == (3, 4, 5)
    with pytest.raises(ValueError, match="focus_xy"):
        p.predict_action_chunk({k: v for k, v in b.items() if k != "focus_xy"})
    with pytest.raises(ValueError, match="focus_relative"):
        _policy("baseline", keypoints=2, focus_aux=True, focus_relative=False, focus_oracle=True)
