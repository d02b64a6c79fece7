"""Tests for sim.rollout: the seeded closed-loop rollout runner (fake policies, real env)."""
import math

import numpy as np
import pytest
import torch

import sim
from sim.rollout import episode_noise, evaluate, run_episodes, summary_line, wilson


class ExpertPolicy:
    """A RolloutPolicy built from the scripted expert (privileged object poses from ``info``).

    Each chunk is ``[expert action, hold, hold, ...]``.  The flow noise decides, per prediction,
    whether the gripper is opened for that step (``noise[0, 0] > drop``), so outcomes depend on
    the noise: a block dropped while carried makes the episode fail (or take longer).
    Every call's noise and the instructions it saw are recorded.
    """

    chunk_shape = (4, 5)
    privileged_keys = ("seed", "step", "object_pos", "object_yaw", "rotation", "task")
    control = "relative"

    def __init__(self, n_action_steps=2, drop=1.5):
        self.n_action_steps = n_action_steps
        self.drop = drop
        self.experts = {}
        self.noise = {}          # (scene seed, call index) -> noise (H, A)
        self.calls = {}
        self.instructions = []
        self.first = {}          # scene seed -> (state at step 0, info rotation)

    def predict_action_chunk(self, batch, noise):
        assert batch["top"].dtype == torch.uint8 and batch["top"].shape[1:] == (64, 64, 3)
        assert batch["wrist"].dtype == torch.uint8 and batch["state"].dtype == torch.float32
        assert noise.dtype == torch.float32 and noise.shape == (len(batch["state"]),) + self.chunk_shape
        B = batch["state"].shape[0]
        assert len(batch["instruction"]) == B
        self.instructions += list(batch["instruction"])
        out = np.zeros((B,) + self.chunk_shape, np.float32)
        for b in range(B):
            s, step = int(batch["seed"][b]), int(batch["step"][b])
            obs = {"state": batch["state"][b].numpy()}
            info = {"object_pos": batch["object_pos"][b].numpy(), "object_yaw": batch["object_yaw"][b].numpy()}
            if step == 0:
                self.experts[s] = sim.make_expert(batch["task"][b], seed=s)   # a str: passed as a list
                self.experts[s].reset(obs, info)
                self.calls[s] = 0
                self.first[s] = (obs["state"].copy(), float(batch["rotation"][b]))
            self.noise[(s, self.calls[s])] = noise[b].numpy().copy()
            self.calls[s] += 1
            a = self.experts[s].act(obs, info)
            if noise[b, 0, 0] > self.drop:
                a[4] = -1.0
            out[b, 0] = a
            out[b, 1:, 4] = a[4]        # hold: no motion, same grip
        return torch.from_numpy(out)


def _key(r):
    return [(e["seed"], e["success"], e["length"]) for e in r["per_episode"]]


# ----------------------------------------------------------------------------- statistics
def test_wilson_known_values():
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-3)
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-3)
    assert wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-3)
    assert wilson(13, 20) == pytest.approx((0.4329, 0.8188), abs=1e-3)
    assert wilson(0, 0) == (0.0, 1.0)
    for bad in ((3, 2), (-1, 5), (1.5, 3)):
        with pytest.raises(ValueError):
            wilson(*bad)


def test_episode_noise_rule():
    a = episode_noise(0, sim.EVAL_SEED_BASE, 3, (4, 5))
    assert a.dtype == np.float32 and a.shape == (4, 5)
    ref = np.random.default_rng([0, sim.EVAL_SEED_BASE, 3]).standard_normal((4, 5), dtype=np.float32)
    np.testing.assert_array_equal(a, ref)
    assert not np.array_equal(a, episode_noise(0, sim.EVAL_SEED_BASE, 4, (4, 5)))
    assert not np.array_equal(a, episode_noise(1, sim.EVAL_SEED_BASE, 3, (4, 5)))


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize("kw, word", [
    (dict(episodes=0), "episodes"), (dict(episodes=2.5), "episodes"), (dict(workers=0), "workers"),
    (dict(n_action_steps=0), "n_action_steps"), (dict(n_action_steps=5), "n_action_steps"),
    (dict(seed_base=-1), "seed_base"), (dict(seed=-3), "seed"), (dict(rotation=float("nan")), "rotation"),
    (dict(rotation="90"), "rotation"), (dict(task="juggle"), "unknown task"), (dict(control="joint"), "control"),
    (dict(env_kwargs={"control": "absolute"}), "env_kwargs"), (dict(env_kwargs=[1]), "env_kwargs"),
    (dict(control="absolute"), "action dim"), (dict(instruction=3), "instruction"),
])
def test_argument_validation(kw, word):
    args = dict(task="place", episodes=2)
    args.update(kw)
    task, episodes = args.pop("task"), args.pop("episodes")
    with pytest.raises(ValueError, match=word):
        run_episodes(ExpertPolicy(), task, episodes, **args)


def test_policy_validation():
    class NoShape:
        n_action_steps = 1

        def predict_action_chunk(self, batch, noise):
            return None

    with pytest.raises(ValueError, match="chunk_shape"):
        run_episodes(NoShape(), "place", 1)
    with pytest.raises(ValueError, match="predict_action_chunk"):
        run_episodes(object(), "place", 1)
    with pytest.raises(ValueError, match="tasks"):
        evaluate(ExpertPolicy(), ["place", "EquiVLA/Place-v0"], 1)
    with pytest.raises(ValueError, match="unknown task"):
        evaluate(ExpertPolicy(), ["place", "juggle"], 1)
    with pytest.raises(ValueError, match="keyword"):
        evaluate(ExpertPolicy(), ["place"], 1, worker=2)

    class Snoop(ExpertPolicy):
        privileged_keys = ("no_such_key",)

    with pytest.raises(ValueError, match="no_such_key"):
        run_episodes(Snoop(), "place", 1, workers=1)


# ----------------------------------------------------------------------------- determinism
def test_identical_for_any_workers_and_repeats():
    E, kw = 4, dict(seed=7, env_kwargs={"max_steps": 70})   # a shorter time limit: failures end sooner
    pols = {w: ExpertPolicy() for w in (1, 2, 3)}
    res = {w: run_episodes(p, "place", E, workers=w, **kw) for w, p in pols.items()}
    again = run_episodes(ExpertPolicy(), "place", E, workers=2, **kw)
    ref = _key(res[1])
    assert [s for s, _, _ in ref] == [sim.EVAL_SEED_BASE + i for i in range(E)]
    for w in (2, 3):
        assert _key(res[w]) == ref, f"workers={w}"
        assert res[w]["workers"] == w
    assert again == res[2]
    k = res[1]["successes"]
    assert 0 < k < E, "the fake policy should both succeed and fail (noise-dependent drops)"
    assert res[1]["success_rate"] == k / E and res[1]["ci95"] == wilson(k, E)
    assert res[1]["mean_length"] == pytest.approx(np.mean([e["length"] for e in res[1]["per_episode"]]))
    assert len({e["length"] for e in res[1]["per_episode"]}) > 1
    assert max(e["length"] for e in res[1]["per_episode"]) == 70   # env_kwargs reached the envs
    # the noise each prediction received follows the documented rule, whatever the batching
    for w, p in pols.items():
        assert p.noise.keys() == pols[1].noise.keys()
        for (s, c), n in p.noise.items():
            np.testing.assert_array_equal(n, episode_noise(7, s, c, (4, 5)))


# ----------------------------------------------------------------------------- options
def test_seeds_frames_and_instruction_override():
    pol = ExpertPolicy(n_action_steps=1, drop=math.inf)
    r = run_episodes(pol, "EquiVLA/Place-v0", 3, seed_base=4242, workers=2, record_frames=True,
                     instruction="do the thing")
    assert r["task"] == "place" and r["seed_base"] == 4242 and r["n_action_steps"] == 1
    assert [e["seed"] for e in r["per_episode"]] == [4242, 4243, 4244]
    assert r["instruction_override"] == "do the thing"
    assert set(pol.instructions) == {"do the thing"}
    assert sorted(r["frames"]) == [4242, 4243, 4244]
    for e in r["per_episode"]:
        fr = r["frames"][e["seed"]]
        assert len(fr) == e["length"] + 1
        assert fr[0].dtype == np.uint8 and fr[0].shape == (64, 64, 3)
    assert r["successes"] == 3   # the plain expert solves these scenes
    line = summary_line(r)
    assert line.startswith("place: 3/3 = 1.000") and "4242..4244" in line and "do the thing" in line


def test_rotation_passes_through():
    theta = math.pi / 2
    p0, p1 = ExpertPolicy(n_action_steps=1, drop=math.inf), ExpertPolicy(n_action_steps=1, drop=math.inf)
    r0 = run_episodes(p0, "place", 2, workers=2)
    r1 = run_episodes(p1, "place", 2, workers=2, rotation=theta)
    assert "frames" not in r0 and "instruction_override" not in r0
    assert r0["rotation_deg"] == 0.0 and r1["rotation_deg"] == pytest.approx(90.0)
    R = sim.rot2(theta)
    for s in p0.first:
        (st0, rot0), (st1, rot1) = p0.first[s], p1.first[s]
        assert rot0 == 0.0 and rot1 == pytest.approx(theta)
        np.testing.assert_allclose(st1[:2], R @ st0[:2], atol=1e-5)      # the scene was rotated
        np.testing.assert_allclose(st1[3:5], R @ st0[3:5], atol=1e-5)
    # the (equivariant, rotation-aware) expert solves the rotated scenes too
    assert [e["success"] for e in r1["per_episode"]] == [True, True]


def test_evaluate_pools_tasks():
    out = evaluate(ExpertPolicy(n_action_steps=1, drop=math.inf), ["place", "EquiVLA/Stack-v0"], 2, workers=2, seed=3)
    assert list(out["tasks"]) == ["place", "stack"] and out["episodes"] == 4
    assert out["successes"] == sum(r["successes"] for r in out["tasks"].values())
    assert out["success_rate"] == out["successes"] / 4 and out["ci95"] == wilson(out["successes"], 4)
    assert out["seed"] == 3 and out["tasks"]["stack"]["seed"] == 3
    assert out["tasks"]["stack"]["per_episode"][0]["seed"] == sim.EVAL_SEED_BASE
    assert summary_line(out).startswith("overall (place, stack): ")
