"""LeRobot policy conventions (issue 22 item 2): ``select_action(batch)``,
``predict_action_chunk(batch)`` and ``reset()`` accept LeRobot-style batches."""
import pytest
def test_policy_accepts_lerobot_batches_with_the_keys_our_exporter_writes():
    """``select_action`` / ``predict_action_chunk`` / ``reset`` take LeRobot-style batches (float
    ``(B, 3, H, W)`` images in [0, 1], ``observation.state``, ``task``) and give the same actions as
    our own observation dicts; the key names are the ones ``sim.lerobot`` writes."""
    import torch
    from models.policy import LEROBOT_KEYS, build_policy
    from sim.lerobot import DEFAULT_KEYS
    assert {DEFAULT_KEYS[r] for r in ("top", "wrist", "state")} == {k for k in LEROBOT_KEYS if k != "task"}
    assert {LEROBOT_KEYS[DEFAULT_KEYS[r]] for r in ("top", "wrist", "state")} == {"top", "wrist", "state"}
    torch.manual_seed(0)
    p = build_policy("equivla", 4, control="absolute", fields=4, depth=1, heads=2, horizon=4, n_action_steps=2,
                     keypoints=2, backbone_kwargs=dict(image_size=32, patch=4, vit_dim=16, vit_depth=1,
                                                       heads=2)).eval()
    p.fit_normalizer(torch.randn(100, 6) * 0.3, torch.randn(100, p.action_dim) * 0.1)
    g = torch.Generator().manual_seed(1)
    top = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8, generator=g)
    wrist = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8, generator=g)
    state = torch.randn(2, 6, generator=g)
    text = ["put the red block on the blue pad", "put the green block on the red pad"]
    ours = {"top": top, "wrist": wrist, "state": state, "instruction": text}
    theirs = {"observation.images.top": top.permute(0, 3, 1, 2).float() / 255,
              "observation.images.wrist": wrist.permute(0, 3, 1, 2).float() / 255,
              "observation.state": state, "task": text}
    noise = torch.randn(2, *p.chunk_shape, generator=g)
    torch.testing.assert_close(p.predict_action_chunk(theirs, noise=noise), p.predict_action_chunk(ours, noise=noise))
    p.reset()
    torch.manual_seed(3)
    a1 = [p.select_action(theirs) for _ in range(3)]
    p.reset()
    torch.manual_seed(3)
    a2 = [p.select_action(ours) for _ in range(3)]
    for x, y in zip(a1, a2):
        torch.testing.assert_close(x, y)
    one = {k: (v[0] if k != "task" else v[0]) for k, v in theirs.items()}   # one unbatched frame
    p.reset()
    assert p.select_action(one).shape == (p.action_dim,)
    with pytest.raises(ValueError, match="mixes LeRobot keys"):
        p.predict_action_chunk({**theirs, "state": state}, noise=noise)
    with pytest.raises(ValueError, match="lacks"):
        p.predict_action_chunk({k: v for k, v in theirs.items() if k != "task"}, noise=noise)
