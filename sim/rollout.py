"""The project's one closed-loop rollout runner: seeded, vectorised policy evaluation.

    from sim.rollout import run_episodes, evaluate, summary_line, wilson
    res = run_episodes(policy, "pick_place", 20, seed=0, workers=2)
    print(summary_line(res))

``sim`` does not import ``models``: the policy only has to satisfy :class:`RolloutPolicy`.

Seeding rule (what makes a count reproducible)
-----------------------------------------------
* Episode ``i`` (``0 <= i < episodes``) is the scene ``env.reset(seed=seed_base + i,
  options={"rotation": rotation})`` (``seed_base`` defaults to ``sim.EVAL_SEED_BASE``, the
  first evaluation seed, disjoint from the demonstration seeds 0 .. 999,999).
* The ``c``-th prediction of episode ``i`` (``c = 0, 1, ...``, counted within the episode) gets
  the initial flow noise ``np.random.default_rng([seed, seed_base + i, c]).standard_normal(
  policy.chunk_shape, dtype=np.float32)``; the rollout passes it to
  ``policy.predict_action_chunk(batch, noise)`` so the policy never draws global random numbers.
* Hence an episode's trajectory depends only on ``(policy, task, env_kwargs, rotation, seed,
  seed_base + i, n_action_steps, instruction)``: the same call gives identical results, and
  ``workers`` (how many envs run side by side, and so how the policy's batches are composed)
  does not change any count -- provided the policy's per-row output does not depend on which
  other rows share its batch (true for a per-sample network up to floating-point summation
  order; see :func:`run_episodes`).

Scheduling: a vector env of ``workers`` envs (:func:`sim.env.make_vec_env`, autoreset
disabled) works through the episodes as a queue.  All running episodes predict a chunk at the
same time and execute its first ``n_action_steps`` actions open loop; an env whose episode ends
mid-chunk holds still until the chunk is over, is then reset (masked reset) with the next
episode's seed and joins the next prediction.  Envs with no episode left are stepped with a
"hold" action and ignored.  ``make_vec_env`` uses the ``spawn`` start method: scripts that call
this module must guard their entry point with ``if __name__ == "__main__":``.

Why one file of a little over 500 lines: the seeding rule, the argument checks and the
episode loop are the one rollout of the project; they are read together.
"""
from __future__ import annotations

import math
import sys
from numbers import Integral, Real
from typing import Any, Iterable, Protocol, Sequence

import numpy as np
import torch

from .env import ACTION_REPS, EVAL_SEED_BASE, MAX_RENDER_SIZE, VIDEO_SIZE, TabletopEnv, make_vec_env, task_spec

__all__ = ["RolloutPolicy", "wilson", "episode_noise", "run_episodes", "evaluate", "summary_line"]


# ----------------------------------------------------------------------------- statistics
def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval ``(lo, hi)`` of a success rate ``k / n`` (``z = 1.96``: 95%).

    ``n = 0`` gives the uninformative ``(0.0, 1.0)``.  E.g. ``wilson(0, 10) = (0.0, 0.278)``,
    ``wilson(5, 10) = (0.237, 0.763)``.
    """
    if isinstance(k, bool) or isinstance(n, bool) or not isinstance(k, Integral) or not isinstance(n, Integral):
        raise ValueError(f"wilson: k and n must be integers, got k={k!r}, n={n!r}")
    k, n = int(k), int(n)
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"wilson: need 0 <= k <= n, got k={k}, n={n}")
    if not (isinstance(z, Real) and math.isfinite(z) and z > 0):
        raise ValueError(f"wilson: z must be a positive finite number, got {z!r}")
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    z2 = z * z
    den = 1 + z2 / n
    c = (p + z2 / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / den
    return (max(0.0, c - h), min(1.0, c + h))


# ----------------------------------------------------------------------------- policy protocol
class RolloutPolicy(Protocol):
    """What :func:`run_episodes` needs from a policy (``models.Policy`` satisfies it).

    * ``chunk_shape -> (H, A)``: prediction horizon and action dimension (``A`` must match the
      env's action space for ``control``: 5 relative, 6 absolute).
    * ``n_action_steps -> int``: how many actions of each chunk are executed open loop
      (default of ``run_episodes(n_action_steps=None)``; 1 <= n_action_steps <= H).
    * ``predict_action_chunk(batch, noise) -> (B, H, A)`` raw env action units, a torch tensor
      or numpy array.  ``batch``:

      - ``"top"``, ``"wrist"``: uint8 torch tensors ``(B, S, S, 3)`` (the env's images);
      - ``"state"``: float32 torch tensor ``(B, 6)`` (``[x, y, z, cos yaw, sin yaw, width]``);
      - ``"instruction"``: ``list[str]`` of length B;
      - one entry per name in ``privileged_keys`` copied from the env's ``info``: floating
        arrays as float32 tensors (``"focus_xy"``: ``(B, 2, 2)``), integer/bool arrays as
        tensors of their dtype, anything else as a list.

      ``noise``: float32 torch tensor ``(B, H, A)`` on the rollout's ``device``, the initial
      flow sample in the policy's normalised action space (see the module's seeding rule).
      Rows are episodes; a row's output must depend on that row only.
    * optional ``privileged_keys -> tuple[str, ...]`` (default ``()``): info keys to pass in the
      batch, e.g. ``("focus_xy",)`` for a focus-oracle diagnostic.
    * optional ``control -> "relative" | "absolute"``: used when ``run_episodes(control=None)``
      (falls back to ``policy.config.control``, then ``"relative"``).
    """

    @property
    def chunk_shape(self) -> tuple[int, int]: ...

    @property
    def n_action_steps(self) -> int: ...

    def predict_action_chunk(self, batch: dict, noise: torch.Tensor) -> Any: ...


def episode_noise(seed: int, scene_seed: int, call_index: int, chunk_shape: Sequence[int]) -> np.ndarray:
    """The initial flow noise of prediction ``call_index`` of the episode on scene ``scene_seed``:
    ``np.random.default_rng([seed, scene_seed, call_index]).standard_normal(chunk_shape)``, float32."""
    return np.random.default_rng([int(seed), int(scene_seed), int(call_index)]).standard_normal(
        tuple(chunk_shape), dtype=np.float32)


# ----------------------------------------------------------------------------- validation
def _int_arg(name: str, v, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, Integral):
        raise ValueError(f"{name} must be an integer, got {v!r} ({type(v).__name__})")
    v = int(v)
    if lo is not None and v < lo:
        raise ValueError(f"{name} must be >= {lo}, got {v}")
    if hi is not None and v > hi:
        raise ValueError(f"{name} must be <= {hi}, got {v}")
    return v


def _policy_control(policy, control):
    if control is None:
        control = getattr(policy, "control", None)
    if control is None:
        control = getattr(getattr(policy, "config", None), "control", None)
    if control is None:
        control = "relative"
    if control not in ACTION_REPS:
        raise ValueError(f"control must be one of {sorted(ACTION_REPS)} (or None: the policy's), got {control!r}")
    return control


def _prepare(policy, task, episodes, *, seed, seed_base, workers, rotation, env_kwargs, control,
             n_action_steps, device, record_frames, instruction, progress, render_episodes=0,
             render_size=VIDEO_SIZE) -> dict:
    """Validate every argument of :func:`run_episodes` (raises ValueError naming the argument)."""
    if not callable(getattr(policy, "predict_action_chunk", None)):
        raise ValueError("policy must have a predict_action_chunk(batch, noise) method (see RolloutPolicy)")
    if not isinstance(task, str):
        raise ValueError(f"task must be a task name or gymnasium id (str), got {task!r}")
    name = task_spec(task).name  # ValueError: unknown task
    episodes = _int_arg("episodes", episodes, lo=1)
    workers = _int_arg("workers", workers, lo=1)
    seed = _int_arg("seed", seed, lo=0)
    seed_base = _int_arg("seed_base", seed_base, lo=0)
    if isinstance(rotation, bool) or not isinstance(rotation, Real) or not math.isfinite(float(rotation)):
        raise ValueError(f"rotation must be a finite number of radians, got {rotation!r}")
    if env_kwargs is None:
        env_kwargs = {}
    if not isinstance(env_kwargs, dict):
        raise ValueError(f"env_kwargs must be a dict or None, got {type(env_kwargs).__name__}")
    render_episodes = _int_arg("render_episodes", render_episodes, lo=0)
    render_size = _int_arg("render_size", render_size, lo=16, hi=MAX_RENDER_SIZE)
    for k in ("control", "task") + (("width", "height") if render_episodes else ()):
        if k in env_kwargs:
            raise ValueError(f"env_kwargs must not contain {k!r} (pass it as the {k} argument)")
    control = _policy_control(policy, control)
    cs = getattr(policy, "chunk_shape", None)
    if (not isinstance(cs, (tuple, list)) or len(cs) != 2
            or any(isinstance(x, bool) or not isinstance(x, Integral) or x < 1 for x in cs)):
        raise ValueError(f"policy.chunk_shape must be (horizon, action_dim) positive ints, got {cs!r}")
    H, A = int(cs[0]), int(cs[1])
    if n_action_steps is None:
        n_action_steps = getattr(policy, "n_action_steps", None)
        if n_action_steps is None:
            raise ValueError("n_action_steps is None and the policy has no n_action_steps attribute")
        n_action_steps = _int_arg("n_action_steps (policy.n_action_steps)", n_action_steps, lo=1, hi=H)
    else:
        n_action_steps = _int_arg("n_action_steps", n_action_steps, lo=1, hi=H)
    priv = getattr(policy, "privileged_keys", ()) or ()
    if isinstance(priv, str) or not all(isinstance(k, str) for k in priv):
        raise ValueError(f"policy.privileged_keys must be a tuple of info key names, got {priv!r}")
    if instruction is not None and not isinstance(instruction, str):
        raise ValueError(f"instruction must be a str or None, got {type(instruction).__name__}")
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device: {e}") from None
    # Build one env in this process: bad env_kwargs fail here, with their own message, rather
    # than inside a spawned worker; it also gives the action box and the time limit.
    probe = TabletopEnv(name, control=control, **env_kwargs)
    try:
        low, high = probe.action_space.low.copy(), probe.action_space.high.copy()
        max_steps = probe.max_steps
    finally:
        probe.close()
    if low.shape != (A,):
        raise ValueError(f"policy.chunk_shape action dim {A} does not match control={control!r} "
                         f"(actions of shape {low.shape})")
    return dict(policy=policy, task=name, episodes=episodes, seed=seed, seed_base=seed_base,
                workers=min(workers, episodes), rotation=float(rotation), env_kwargs=dict(env_kwargs),
                control=control, H=H, A=A, n_exec=n_action_steps, device=device,
                record_frames=bool(record_frames), instruction=instruction, progress=bool(progress),
                priv=tuple(priv), low=low, high=high, max_steps=max_steps,
                render_episodes=min(render_episodes, episodes), render_size=render_size)


# ----------------------------------------------------------------------------- rollout
def _to_batch_value(a: np.ndarray, device):
    if a.dtype.kind == "f":
        return torch.from_numpy(np.ascontiguousarray(a, np.float32)).to(device)
    if a.dtype.kind in "iub":
        return torch.from_numpy(np.ascontiguousarray(a)).to(device)
    return list(a)


def _as_numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().to(torch.float32).cpu().numpy()
    return np.asarray(x, np.float32)


def _hold_actions(state: np.ndarray, control: str) -> np.ndarray:
    """(N, A) actions that keep each gripper where it is, open (for envs without an episode)."""
    n = state.shape[0]
    if control == "relative":
        a = np.zeros((n, 5), np.float32)
        a[:, 4] = -1.0
        return a
    a = np.concatenate([state[:, :5], -np.ones((n, 1), np.float32)], axis=1)
    return a.astype(np.float32)


class _Rollout:
    """The mutable state of one :func:`_run` over a vector env of ``W`` envs.

    Per episode (``E``): ``success``, ``length`` (env steps) and ``calls`` (predictions made);
    ``frames`` maps scene seed -> recorded top images, ``renders`` scene seed -> render-camera
    images of the first ``render_episodes`` episodes.  Per env slot: ``slot_ep`` (W,) the
    episode running there (-1: none) and ``cur`` its latest observation -- ``top``/``wrist``
    (W, S, S, 3) uint8, ``state`` (W, 6) float32, ``instruction`` (W strings) and one
    ``"priv:" + key`` array (W, ...) per privileged info key."""

    def __init__(self, cfg: dict):
        self.cfg, E, W = cfg, cfg["episodes"], cfg["workers"]
        self.success = [False] * E
        self.length = [0] * E
        self.calls = [0] * E
        self.frames: dict[int, list] = {}
        self.renders: dict[int, list] = {}
        self.slot_ep = np.full(W, -1, np.int64)        # episode index running in each env (-1: none)
        self.cur: dict[str, Any] = {}                  # per-env latest observation / privileged info
        self.next_ep = W

    def _allocate(self, obs, info) -> None:
        """Create the ``cur`` buffers from the first observation; check the privileged keys."""
        W, cur = self.cfg["workers"], self.cur
        cur.update(top=np.empty((W,) + obs["top"].shape[1:], np.uint8),
                   wrist=np.empty((W,) + obs["wrist"].shape[1:], np.uint8),
                   state=np.empty((W,) + obs["state"].shape[1:], np.float32),
                   instruction=[""] * W)
        for k in self.cfg["priv"]:
            if k not in info:
                raise ValueError(f"policy.privileged_keys asks for info[{k!r}], which the env does not "
                                 f"provide (info keys: {sorted(x for x in info if not x.startswith('_'))})")
            v = np.asarray(info[k])
            cur["priv:" + k] = np.empty(v.shape, v.dtype)

    def store(self, obs, info, rows) -> None:
        """Copy env rows ``rows`` of a vector observation and info into ``cur``."""
        if not self.cur:
            self._allocate(obs, info)
        cur = self.cur
        for s in rows:
            cur["top"][s], cur["wrist"][s], cur["state"][s] = obs["top"][s], obs["wrist"][s], obs["state"][s]
            cur["instruction"][s] = str(obs["instruction"][s])
            for k in self.cfg["priv"]:
                cur["priv:" + k][s] = np.asarray(info[k])[s]

    def start(self, env) -> None:
        """Reset every env to the first ``W`` episodes."""
        W, base = self.cfg["workers"], self.cfg["seed_base"]
        self.slot_ep[:] = np.arange(W)
        obs, info = env.reset(seed=[base + i for i in range(W)], options={"rotation": self.cfg["rotation"]})
        self.store(obs, info, range(W))
        if self.cfg["record_frames"]:
            for s in range(W):
                self.frames[base + s] = [self.cur["top"][s].copy()]
        self.render(env, range(W), new=True)

    def render(self, env, rows, new: bool = False) -> None:
        """Append a render-camera frame to each rendered episode (episode index below
        ``render_episodes``) running in env rows ``rows`` (``new``: start its list).  Renders
        only when such an episode is there (``env.call("render_view")`` renders every env)."""
        n = self.cfg["render_episodes"]
        rows = [s for s in rows if 0 <= self.slot_ep[s] < n]
        if not rows:
            return
        views = env.call("render_view")
        for s in rows:
            key = self.cfg["seed_base"] + int(self.slot_ep[s])
            if new:
                self.renders[key] = {"instruction": self.cur["instruction"][s], "frames": []}
            self.renders[key]["frames"].append(np.asarray(views[s], np.uint8))

    def batch(self, rows) -> dict:
        """The policy batch of env rows ``rows`` (layout of :class:`RolloutPolicy`)."""
        cur, cfg, device = self.cur, self.cfg, self.cfg["device"]
        batch = {"top": torch.from_numpy(cur["top"][rows]).to(device),
                 "wrist": torch.from_numpy(cur["wrist"][rows]).to(device),
                 "state": torch.from_numpy(cur["state"][rows]).to(device),
                 "instruction": ([cur["instruction"][s] for s in rows] if cfg["instruction"] is None
                                 else [cfg["instruction"]] * len(rows))}
        for k in cfg["priv"]:
            batch[k] = _to_batch_value(cur["priv:" + k][rows], device)
        return batch

    def predict(self, rows) -> np.ndarray:
        """One chunk ``(len(rows), H, A)`` float32 for the episodes in env rows ``rows``, with
        each episode's seeded noise (counts the call); checks its shape and finiteness."""
        cfg, eps = self.cfg, self.slot_ep[rows]
        H, A, n_exec, base, device = cfg["H"], cfg["A"], cfg["n_exec"], cfg["seed_base"], cfg["device"]
        batch = self.batch(rows)
        noise = np.stack([episode_noise(cfg["seed"], base + e, self.calls[e], (H, A)) for e in eps])
        for e in eps:
            self.calls[e] += 1
        with torch.no_grad():
            chunk = _as_numpy(cfg["policy"].predict_action_chunk(batch, torch.from_numpy(noise).to(device)))
        if chunk.ndim != 3 or chunk.shape[0] != len(rows) or chunk.shape[2] != A or chunk.shape[1] < n_exec:
            raise ValueError(f"policy.predict_action_chunk returned shape {chunk.shape}; expected "
                             f"({len(rows)}, {H}, {A}) with at least n_action_steps={n_exec} steps")
        if not np.all(np.isfinite(chunk[:, :n_exec])):
            bad = sorted(int(base + e) for e, ok in zip(eps, np.isfinite(chunk[:, :n_exec]).all(axis=(1, 2)))
                         if not ok)
            raise ValueError(f"policy returned non-finite actions for scene seeds {bad}")
        return chunk

    def execute(self, env, rows, chunk: np.ndarray, bar) -> np.ndarray:
        """Step the first ``n_exec`` actions of ``chunk`` open loop in env rows ``rows`` (the
        other envs, and those whose episode ended, hold still); record lengths, outcomes and
        frames.  Returns ``live`` (W,) bool: the envs whose episode is still running."""
        cfg, W = self.cfg, self.cfg["workers"]
        live = np.zeros(W, bool)
        live[rows] = True
        for t in range(cfg["n_exec"]):
            act = _hold_actions(self.cur["state"], cfg["control"])   # ended / idle envs hold still
            lv = live[rows]
            act[rows[lv]] = np.clip(chunk[lv, t], cfg["low"], cfg["high"])
            obs, _, term, trunc, info = env.step(act.astype(np.float32))
            self.store(obs, info, range(W))
            ok = np.asarray(info["success"], bool)
            done = np.asarray(term, bool) | np.asarray(trunc, bool)
            self.render(env, np.nonzero(live)[0])
            self._record_step(live, ok, done, bar)
            if not live.any():
                break
        return live

    def _record_step(self, live: np.ndarray, ok: np.ndarray, done: np.ndarray, bar) -> None:
        """Count one env step of every ``live`` env; end (in ``live``) those that are ``done``."""
        for s in np.nonzero(live)[0]:
            e = int(self.slot_ep[s])
            self.length[e] += 1
            if self.cfg["record_frames"]:
                self.frames[self.cfg["seed_base"] + e].append(self.cur["top"][s].copy())
            if done[s]:
                self.success[e] = bool(ok[s])
                live[s] = False
                bar.set_postfix(success=f"{sum(self.success)}/{bar.n + 1}", refresh=False)
                bar.update(1)

    def refill(self, env, rows, live: np.ndarray) -> None:
        """Envs among ``rows`` whose episode ended take the next episodes (in slot order:
        deterministic) with a masked reset, or go idle when none is left."""
        W, E, base = self.cfg["workers"], self.cfg["episodes"], self.cfg["seed_base"]
        ended = [s for s in rows if not live[s]]
        reset = np.zeros(W, bool)
        seeds: list = [None] * W
        for s in ended:
            if self.next_ep < E:
                self.slot_ep[s] = self.next_ep
                seeds[s] = base + self.next_ep
                reset[s] = True
                self.next_ep += 1
            else:
                self.slot_ep[s] = -1
        if reset.any():
            opts = {"rotation": self.cfg["rotation"]}
            if not reset.all():
                opts["reset_mask"] = reset   # gymnasium pops it from this (fresh) dict
            obs, info = env.reset(seed=seeds, options=opts)
            # a masked reset returns {} info (zeros) for the other envs: keep only reset rows
            self.store(obs, info, np.nonzero(reset)[0])
            if self.cfg["record_frames"]:
                for s in np.nonzero(reset)[0]:
                    self.frames[int(seeds[s])] = [self.cur["top"][s].copy()]
            self.render(env, np.nonzero(reset)[0], new=True)

    def result(self) -> dict:
        """The :func:`run_episodes` result dict."""
        cfg, E, base, success, length = self.cfg, self.cfg["episodes"], self.cfg["seed_base"], self.success, self.length
        k = int(sum(success))
        out = {"task": cfg["task"], "episodes": E, "successes": k, "success_rate": k / E, "ci95": wilson(k, E),
               "per_episode": [{"seed": base + i, "success": success[i], "length": length[i]} for i in range(E)],
               "mean_length": float(np.mean(length)), "seed": cfg["seed"], "seed_base": base,
               "rotation_deg": math.degrees(cfg["rotation"]), "n_action_steps": cfg["n_exec"],
               "workers": cfg["workers"], "control": cfg["control"]}
        if cfg["instruction"] is not None:
            out["instruction_override"] = cfg["instruction"]
        if cfg["record_frames"]:
            out["frames"] = {s: self.frames[s] for s in sorted(self.frames)}
        if cfg["render_episodes"]:
            out["renders"] = {s: self.renders[s] for s in sorted(self.renders)}
        return out


def _run(cfg: dict) -> dict:
    """Run the episodes of a :func:`_prepare` config (the scheduling of the module docstring)."""
    from tqdm import tqdm

    st = _Rollout(cfg)
    view = {"width": cfg["render_size"], "height": cfg["render_size"]} if cfg["render_episodes"] else {}
    env = make_vec_env(cfg["task"], cfg["workers"], control=cfg["control"], **cfg["env_kwargs"], **view)
    bar = tqdm(total=cfg["episodes"], desc=cfg["task"], unit="ep", file=sys.stderr, disable=not cfg["progress"],
               dynamic_ncols=True)
    try:
        st.start(env)
        while (st.slot_ep >= 0).any():
            rows = np.nonzero(st.slot_ep >= 0)[0]
            chunk = st.predict(rows)
            live = st.execute(env, rows, chunk, bar)
            st.refill(env, rows, live)
    finally:
        bar.close()
        env.close()
    return st.result()


def run_episodes(policy: RolloutPolicy, task: str, episodes: int, *, seed: int = 0,
                 seed_base: int = EVAL_SEED_BASE, workers: int = 2, rotation: float = 0.0,
                 env_kwargs: dict | None = None, control: str | None = None,
                 n_action_steps: int | None = None, device="cpu", record_frames: bool = False,
                 instruction: str | None = None, progress: bool = False, render_episodes: int = 0,
                 render_size: int = VIDEO_SIZE) -> dict:
    """Run ``episodes`` seeded closed-loop episodes of ``task`` with ``policy``.

    Args:
        policy: a :class:`RolloutPolicy`.
        task: short name (``"pick_place"``) or gymnasium id.
        episodes: number of episodes (>= 1); episode ``i`` is scene seed ``seed_base + i``.
        seed: non-negative int seeding the policy's flow noise (module docstring's rule).
        seed_base: first scene seed (non-negative; default ``EVAL_SEED_BASE``; 0 replays the
            demonstration scenes, a diagnostic).
        workers: envs stepped side by side (>= 1; capped at ``episodes``); no count depends on it.
        rotation: whole-scene rotation in **radians** (finite), ``reset(options={"rotation": .})``.
        env_kwargs: extra :class:`sim.env.TabletopEnv` kwargs (``sector``, ``start_radius``,
            ``image_size``, ``max_steps`` ...; not ``control``).
        control: ``"relative"``/``"absolute"``; None = the policy's (``policy.control``, then
            ``policy.config.control``, then ``"relative"``).
        n_action_steps: actions of each chunk executed open loop (1 .. H); None = the policy's.
        device: torch device of the batch tensors and the noise.
        record_frames: also return every episode's top images.
        render_episodes: also return, for episodes ``0 .. render_episodes - 1``, frames of the env's
            render camera (``TabletopEnv(camera=...)``, default top; pass it in ``env_kwargs``) at
            ``render_size`` px (16 .. ``MAX_RENDER_SIZE``; the env's ``width``/``height``, so ``env_kwargs`` must
            not set them).  The policy still sees the ``image_size`` observations: no count changes.
        instruction: language ablation -- the policy sees this text instead of each env's own
            instruction (scenes and success checks are unchanged).
        progress: tqdm bar over episodes on stderr.

    Actions are clipped to the env's action box before stepping.  An episode ends on success,
    physics error (both ``terminated``) or the env's time limit (``truncated``); its ``length``
    counts the env steps taken, its ``success`` is the env's ``info["success"]`` at the end.

    Returns ``{"task", "episodes", "successes", "success_rate", "ci95": (lo, hi) Wilson 95%,
    "per_episode": [{"seed", "success", "length"}] in episode order, "mean_length", "seed",
    "seed_base", "rotation_deg", "n_action_steps", "workers" (envs used), "control"}`` plus
    ``"instruction_override"`` when ``instruction`` is given and ``"frames": {scene_seed:
    [top (S, S, 3) uint8, ...]}`` (reset frame + one per step: ``length + 1`` frames) with
    ``record_frames``, and ``"renders": {scene_seed: {"instruction": the env's instruction,
    "frames": [(render_size, render_size, 3) uint8, ...] (reset frame + one per step)}}`` for the
    first ``render_episodes`` episodes.

    Determinism: identical for any ``workers`` as long as the policy is row-independent; a
    real network's batched kernels may differ in the last float bits between batch sizes,
    which can in rare borderline cases change an outcome (``workers=1`` is the reference).
    """
    cfg = _prepare(policy, task, episodes, seed=seed, seed_base=seed_base, workers=workers, rotation=rotation,
                   env_kwargs=env_kwargs, control=control, n_action_steps=n_action_steps, device=device,
                   record_frames=record_frames, instruction=instruction, progress=progress,
                   render_episodes=render_episodes, render_size=render_size)
    return _run(cfg)


def evaluate(policy: RolloutPolicy, tasks: str | Iterable[str], episodes: int, **kw) -> dict:
    """:func:`run_episodes` on each task (same keyword arguments; all validated before any runs).

    Returns ``{"tasks": {name: run_episodes result}, "successes", "episodes", "success_rate",
    "ci95"}`` (pooled over tasks, Wilson 95%) plus the shared settings ``seed``, ``seed_base``,
    ``rotation_deg``, ``n_action_steps`` (and ``instruction_override`` when given).
    """
    if isinstance(tasks, str):
        tasks = [tasks]
    tasks = list(tasks)
    if not tasks:
        raise ValueError("tasks must name at least one task")
    names = []
    for t in tasks:
        if not isinstance(t, str):
            raise ValueError(f"tasks must be task names or gymnasium ids, got {t!r}")
        names.append(task_spec(t).name)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"tasks lists {dup} more than once")
    defaults = dict(seed=0, seed_base=EVAL_SEED_BASE, workers=2, rotation=0.0, env_kwargs=None, control=None,
                    n_action_steps=None, device="cpu", record_frames=False, instruction=None, progress=False,
                    render_episodes=0, render_size=VIDEO_SIZE)
    unknown = sorted(set(kw) - set(defaults))
    if unknown:
        raise ValueError(f"evaluate: unknown keyword argument(s) {unknown}; expected some of {sorted(defaults)}")
    args = {**defaults, **kw}
    cfgs = [_prepare(policy, n, episodes, **args) for n in names]
    res = {c["task"]: _run(c) for c in cfgs}
    k = sum(r["successes"] for r in res.values())
    n = sum(r["episodes"] for r in res.values())
    first = next(iter(res.values()))
    out = {"tasks": res, "successes": k, "episodes": n, "success_rate": k / n, "ci95": wilson(k, n),
           **{x: first[x] for x in ("seed", "seed_base", "rotation_deg", "n_action_steps")}}
    if args["instruction"] is not None:
        out["instruction_override"] = args["instruction"]
    return out


def summary_line(result: dict) -> str:
    """One line for a :func:`run_episodes` or :func:`evaluate` result, e.g.
    ``pick_place: 13/20 = 0.650 (95% CI 0.433-0.819), mean length 84.2, seeds 1000000..1000019,
    noise seed 0, rotation 0 deg, n_action_steps 8``."""
    lo, hi = result["ci95"]
    head = result["task"] if "task" in result else "overall (" + ", ".join(result["tasks"]) + ")"
    s = (f"{head}: {result['successes']}/{result['episodes']} = {result['success_rate']:.3f} "
         f"(95% CI {lo:.3f}-{hi:.3f})")
    if "mean_length" in result:
        s += f", mean length {result['mean_length']:.1f}"
    per_task = result["episodes"] // max(len(result.get("tasks", [None])), 1)
    s += (f", seeds {result['seed_base']}..{result['seed_base'] + per_task - 1}"
          f"{'' if 'task' in result else ' per task'}, "
          f"noise seed {result['seed']}, rotation {result['rotation_deg']:g} deg, "
          f"n_action_steps {result['n_action_steps']}")
    if "instruction_override" in result:
        s += f", instruction {result['instruction_override']!r}"
    return s
