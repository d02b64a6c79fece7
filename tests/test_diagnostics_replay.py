"""The failure diagnostics replay ``eval.py success``'s episodes exactly.

``experiments.diagnostics.trace_episode.episode_chunks`` (and so ``failure_modes``) runs each
seeded episode in its own single-env loop; it must give the per-episode success, length and
frames of :func:`sim.rollout.run_episodes` / ``eval.py success --workers 1``.  Until this test
it stepped each predicted action unclipped, where the rollout clips it to the env's action box,
so an episode whose policy predicted e.g. ``cos yaw > 1`` or a grip beyond +-1 diverged (the
four-task runs' align counts: 21 / 27 against eval.py's 19 / 22).  Tiny random-weight policies,
whose actions leave the box often; one saved with a run config naming several tasks.
"""
import json

import numpy as np
import pytest
import torch

from models.policy import build_policy, save_pretrained
from sim.env import run_scene_kwargs
from sim.rollout import run_episodes

from scripts import load_script

SEED_BASE = 900_000
BK = dict(image_size=64, patch=8, vit_dim=16, vit_depth=1, heads=2)


def _policy_dir(tmp_path, control, tasks, name="pol"):
    """A tiny random-weight EquiVLA saved as a run's policy (``run`` config naming ``tasks``)."""
    torch.manual_seed(0)
    p = build_policy("equivla", 4, control=control, fields=2, depth=1, heads=1, horizon=8, n_action_steps=5,
                     backbone_kwargs=BK)
    g = torch.Generator().manual_seed(1)
    p.fit_normalizer(torch.randn(200, 6, generator=g) * 0.3, torch.randn(200, p.action_dim, generator=g) * 0.5)
    with torch.no_grad():  # un-zero the zero-initialised output layers: actions depend on the frames
        for prm in p.actor.parameters():
            prm.add_(torch.randn(prm.shape, generator=g) * 0.1)
    save_pretrained(p.eval(), tmp_path / name, extra={"run": {"tasks": tasks, "start_radius": 0.1}})
    return tmp_path / name


def _replay(tr, policy, env, seed, noise_seed=0):
    """``episode_chunks`` of one scene: (success, length, top frames, executed actions outside the box)."""
    gen = tr.episode_chunks(policy, env, seed, noise_seed)
    frames, outside = [], 0
    lo, hi = env.action_space.low, env.action_space.high
    try:
        while True:
            rec = next(gen)
            if not frames:
                frames.append(rec["obs"]["top"])
            frames += [o["top"] for o, _ in rec["steps"]]
            c = rec["chunk"][:len(rec["steps"])]
            outside += int(((c < lo) | (c > hi)).any(axis=1).sum())
    except StopIteration as stop:
        length, success = stop.value
    return success, length, frames, outside


@pytest.mark.parametrize("control,tasks", [("absolute", "all"), ("relative", "place,align")])
def test_episode_chunks_replays_run_episodes_frame_by_frame(tmp_path, control, tasks):
    tr = load_script("experiments/diagnostics/trace_episode.py")
    policy, env, task = tr.policy_env(str(_policy_dir(tmp_path, control, tasks)), "align")
    assert task == "align" and env.control == control
    # the scenes eval.py success draws (full table, the run's start disk), short episodes
    kw = {**run_scene_kwargs(policy.run_config["run"], narrow=False), "max_steps": 23}
    env = tr.TabletopEnv("align", control=control, **kw)
    ref = run_episodes(policy, "align", 3, seed=4, seed_base=SEED_BASE, workers=1, env_kwargs=kw,
                       record_frames=True)
    outside = 0
    for e in ref["per_episode"]:
        success, length, frames, out = _replay(tr, policy, env, e["seed"], noise_seed=4)
        outside += out
        assert (success, length) == (e["success"], e["length"])
        ref_frames = ref["frames"][e["seed"]]
        assert len(frames) == len(ref_frames) == length + 1
        for t, (a, b) in enumerate(zip(frames, ref_frames)):
            assert np.array_equal(a, b), f"scene {e['seed']}: frame {t} differs"
    assert outside > 0, "no action left the box: the test would not see unclipped stepping"
    env.close()


def test_failure_modes_counts_the_episodes_eval_py_prints(tmp_path, capsys):
    """A policy whose run config names all four tasks: ``failure_modes --task align`` and
    ``eval.py success --tasks align --workers 1`` give the same per-episode success and length."""
    failure_modes = load_script("experiments/diagnostics/failure_modes.py")
    run = str(_policy_dir(tmp_path, "absolute", "all"))
    args = ["--episodes", "2", "--seed-base", str(SEED_BASE)]
    load_script("eval.py").main(["success", "--run", run, "--tasks", "align", "--workers", "1", "--json"] + args)
    res = json.loads(capsys.readouterr().out)["results"][run]["tasks"]["align"]["per_episode"]
    failure_modes.main(["--run", run, "--task", "align"] + args)
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    fm = [(r["scene_seed"], r["success"], r["length"]) for r in lines[:-1]]
    assert fm == [(e["seed"], e["success"], e["length"]) for e in res]
    assert lines[-1]["task"] == "align" and lines[-1]["summary"]["episodes"] == 2


def test_episode_chunks_refuses_an_env_of_another_control(tmp_path):
    tr = load_script("experiments/diagnostics/trace_episode.py")
    policy, env, _ = tr.policy_env(str(_policy_dir(tmp_path, "absolute", "all")), "place")
    other = tr.TabletopEnv("place", control="relative")
    with pytest.raises(ValueError, match="control"):
        next(tr.episode_chunks(policy, other, SEED_BASE))
    env.close()
    other.close()
