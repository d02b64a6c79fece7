"""Scripted, rotation-equivariant experts.

An expert reads the proprioceptive state and the privileged object poses in ``info`` and
outputs an action for the env's control mode. It is equivariant by construction: every
waypoint is built from object positions (rho_1), object yaws (shift by theta) and invariant
scalars; random waypoint noise is drawn as invariant scalars or as vectors in the frame of the
object being approached (so it rotates with the scene); the grasp yaw is the member of the
object's symmetry orbit (cube: yaw + k*pi/2; bar: yaw + k*pi) nearest the current gripper yaw.
Hence, for the same expert seed, the expert in a scene rotated by theta produces the rotated
actions: relative (dx, dy) rotate by R(theta), dz, dyaw, grip unchanged; absolute (x, y) and
(cos, sin) rotate, z and grip unchanged.
"""
from __future__ import annotations

import math

import numpy as np

from . import scene as S
from .env import MAX_DXY, MAX_DYAW, MAX_DZ, TabletopEnv, rot2, task_spec, wrap_angle


#: metres (lo, hi): how far beside a block a ``miss_first`` expert plans its first grasp,
#: along the jaws -- beyond a block's half-size plus a finger's half-length (2.5 + 1.2 cm), so
#: the fingers close beside it
MISS_OFFSET = (0.042, 0.055)


def miss_offset_range(kind: str) -> tuple:
    """``MISS_OFFSET`` for an object of ``kind``: longer by how much further than a block the
    object reaches along the jaws (a bar is grasped across its short axis, so the jaws lie along
    its 6 cm half-length; with a block's offset the fingers would still close on the bar)."""
    along = S.BAR_HALF[0] if kind == "bar" else S.BLOCK_HALF
    return tuple(m + along - S.BLOCK_HALF for m in MISS_OFFSET)


def check_yaw_rate(yaw_rate) -> float:
    """``yaw_rate`` as a float in (0, ``MAX_DYAW``] (radians per step), else ``ValueError``."""
    ok = isinstance(yaw_rate, (int, float, np.integer, np.floating)) and not isinstance(yaw_rate, bool)
    if not ok or not math.isfinite(float(yaw_rate)) or not 0 < float(yaw_rate) <= MAX_DYAW:
        raise ValueError(f"yaw_rate must be a number of radians per step in (0, {MAX_DYAW}], got {yaw_rate!r}")
    return float(yaw_rate)


def _nearest_yaw(base: float, period: float, current: float) -> float:
    """The angle in {base + k*period} nearest ``current`` (equivariant: shifts with both)."""
    k = round((current - base) / period)
    return base + k * period


class Expert:
    """State-machine expert for one task.

    Args:
        task: task short name or gymnasium id.
        control: ``"relative"`` or ``"absolute"`` - parameterisation of returned actions.
        seed: seeds the waypoint/timing noise (same seed -> same noise in any rotated scene).
        yaw_rate: the largest yaw turn per step (radians, in (0, ``MAX_DYAW``]); None = ``MAX_DYAW``,
            the env's own limit (the expert then turns to a grasp yaw within 1-4 steps of the
            episode's start and holds it: nearly every demonstration frame has the gripper on
            the object's axis).  A smaller rate spreads the turn over the approach.
    Use ``reset(obs, info)`` after ``env.reset`` and ``act(obs, info) -> action`` each step.
    """

    def __init__(self, task: str, control: str = "relative", seed: int | None = None, miss_first: bool = False,
                 yaw_rate: float | None = None):
        self.spec = task_spec(task)
        self.control = control
        self.seed = seed
        self.miss_first = bool(miss_first)
        self.max_dyaw = MAX_DYAW if yaw_rate is None else check_yaw_rate(yaw_rate)

    # ------------------------------------------------------------------
    def reset(self, obs, info):
        rng = np.random.default_rng(self.seed)
        self.vmax = float(rng.uniform(0.015, 0.025))
        self.vz = float(rng.uniform(0.015, 0.025))
        self.hover = float(rng.uniform(0.09, 0.14))
        self.carry = float(rng.uniform(0.12, 0.17))
        self.grasp_eps = rng.uniform(-0.004, 0.004, size=2)     # in the object's frame
        self.place_eps = rng.uniform(-0.003, 0.003, size=2)     # in the destination's frame
        self.n_close = int(rng.integers(3, 6))
        self.n_open = int(rng.integers(2, 4))
        self.phase = "approach"
        self.wait = 0
        self.retries = 0
        self.offset = None
        self.held_dyaw = 0.0
        # miss_first (recovery demonstrations): the first grasp is planned MISS_OFFSET beside the
        # object along the jaws (the gripper's x axis, across the closing direction), so the
        # fingers close on air; the regrasp logic of _lift then shows the recovery.  Drawn after
        # every other draw: the rest of the episode's noise is that of the same seed without it.
        self.miss_offset = None
        if self.miss_first:
            d = float(rng.uniform(*miss_offset_range(self.spec.kinds[self.spec.mover])))
            side = float(rng.choice([-1.0, 1.0]))
            self.miss_offset = np.array([side * d, 0.0])
        self._plan_grasp(obs, info)

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _cur(obs):
        s = np.asarray(obs["state"], dtype=np.float64)
        return np.array([s[0], s[1], s[2], math.atan2(s[4], s[3])])

    def _obj(self, info, i):
        return (np.asarray(info["object_pos"][i], np.float64), float(info["object_yaw"][i]))

    def _plan_grasp(self, obs, info):
        cur = self._cur(obs)
        p, yaw = self._obj(info, self.spec.mover)
        kind = self.spec.kinds[self.spec.mover]
        period = S.KINDS[kind]["yaw_period"]
        self.grasp_yaw = _nearest_yaw(yaw, period, cur[3])
        xy = p[:2] + rot2(yaw) @ self.grasp_eps
        if kind == "bar":  # noise only across the bar's short axis is harmful; keep it small
            xy = p[:2] + rot2(yaw) @ (self.grasp_eps * np.array([2.0, 0.5]))
        half = S.BLOCK_HALF if kind == "block" else S.BAR_HALF[2]
        self.grasp_z = max(p[2] + 0.005, S.Z_MIN) if kind == "block" else S.Z_MIN
        if self.miss_offset is not None and self.retries == 0:  # in the gripper's frame: rotates with the scene
            xy = xy + rot2(self.grasp_yaw) @ self.miss_offset
        self.grasp_xy = xy
        self.obj_half = half

    def _plan_place(self, obs, info):
        cur = self._cur(obs)
        p, yaw = self._obj(info, self.spec.mover)
        dp, dyaw = self._obj(info, self.spec.dest)
        off = p - cur[:3]                       # held object relative to the pinch point
        if self.spec.name == "align":
            # turn the held bar onto the marker's axis (the member of {dyaw + k*pi} nearest the
            # bar's current yaw); the gripper turns by the same angle
            want_bar = _nearest_yaw(dyaw, math.pi, yaw)
            place_yaw = cur[3] + float(wrap_angle(want_bar - yaw))
        else:
            place_yaw = cur[3]
        turn = float(wrap_angle(place_yaw - cur[3]))
        off_xy = rot2(turn) @ off[:2]
        dest_xy = dp[:2] + rot2(dyaw) @ self.place_eps
        self.place_xy = dest_xy - off_xy
        self.place_yaw = cur[3] + turn
        dest_kind = self.spec.kinds[self.spec.dest]
        if dest_kind == "pad":  # place, pick_place
            rest_z = 2 * S.PAD_HALF[1] + S.BLOCK_HALF
        elif dest_kind == "block":  # stack
            rest_z = dp[2] + 2 * S.BLOCK_HALF
        else:
            rest_z = S.BAR_HALF[2]
        self.place_z = float(np.clip(rest_z - off[2] + 0.004, S.Z_MIN, S.Z_MAX))

    def _toward(self, cur, wp, grip, vmax=None):
        """Relative action moving ``cur`` toward waypoint ``wp`` = (x, y, z, yaw)."""
        vmax = self.vmax if vmax is None else vmax
        dxy = wp[:2] - cur[:2]
        n = float(np.linalg.norm(dxy))
        if n > vmax:
            dxy = dxy * (vmax / n)
        dz = float(np.clip(wp[2] - cur[2], -self.vz, self.vz))
        dyaw = float(np.clip(wrap_angle(wp[3] - cur[3]), -self.max_dyaw, self.max_dyaw))
        reached = (np.linalg.norm(wp[:2] - cur[:2]) < 1e-4 and abs(wp[2] - cur[2]) < 1e-4
                   and abs(float(wrap_angle(wp[3] - cur[3]))) < 1e-3)
        return np.array([dxy[0], dxy[1], dz, dyaw, grip]), reached

    # ------------------------------------------------------------------ policy
    def act_relative(self, obs, info) -> np.ndarray:
        """(5,) relative action ``[dx, dy, dz, dyaw, grip]`` (float64)."""
        cur = self._cur(obs)
        for _ in range(8):  # phase transitions within one call
            ph = self.phase
            if ph == "approach":
                a = self._go(cur, np.array([*self.grasp_xy, self.hover, self.grasp_yaw]), -1.0, "descend")
            elif ph == "descend":
                a = self._go(cur, np.array([*self.grasp_xy, self.grasp_z, self.grasp_yaw]), -1.0, "close",
                             vmax=0.012, wait=self.n_close)
            elif ph == "close":
                a = self._hold(1.0, "lift")
            elif ph == "lift":
                a = self._lift(cur, obs, info)
            elif ph == "carry":
                a = self._go(cur, np.array([*self.place_xy, self.carry, self.place_yaw]), 1.0, "lower")
            elif ph == "lower":
                a = self._go(cur, np.array([*self.place_xy, self.place_z, self.place_yaw]), 1.0, "open",
                             vmax=0.012, wait=self.n_open)
            elif ph == "open":
                a = self._hold(-1.0, "retreat")
            else:  # retreat
                a, _ = self._toward(cur, np.array([*cur[:2], self.hover, cur[3]]), -1.0)
            if a is not None:
                return a
        return np.array([0, 0, 0, 0, -1.0])

    def _go(self, cur, wp, grip: float, nxt: str, vmax=None, wait=None):
        """Move toward waypoint ``wp`` (x, y, z, yaw) with ``grip``; once there, switch to phase
        ``nxt`` (and set the wait counter to ``wait`` when given) and return ``None``."""
        a, done = self._toward(cur, wp, grip, vmax=vmax)
        if not done:
            return a
        self.phase = nxt
        if wait is not None:
            self.wait = wait
        return None

    def _hold(self, grip: float, nxt: str):
        """Hold still with ``grip`` while the wait counter runs; then switch to ``nxt`` (``None``)."""
        if self.wait > 0:
            self.wait -= 1
            return np.array([0, 0, 0, 0, grip])
        self.phase = nxt
        return None

    def _lift(self, cur, obs, info):
        """Lift to the carry height; there, regrasp (at most 3 times) when the object was missed,
        else plan the placement and switch to ``carry`` (``None``)."""
        a, done = self._toward(cur, np.array([*cur[:2], self.carry, cur[3]]), 1.0)
        if not done:
            return a
        p, _ = self._obj(info, self.spec.mover)
        if p[2] < self.obj_half + 0.03 and self.retries < 3:   # missed: regrasp
            self.retries += 1
            self._plan_grasp(obs, info)
            self.phase = "approach"
            return np.array([0, 0, 0, 0, -1.0])
        self._plan_place(obs, info)
        self.phase = "carry"
        return None

    def act(self, obs, info) -> np.ndarray:
        """Action (float32) for ``self.control``: relative (5,) or absolute (6,)."""
        a = self.act_relative(obs, info)
        if self.control == "relative":
            return a.astype(np.float32)
        cur = self._cur(obs)
        r = np.clip(np.linalg.norm(cur[:2] + a[:2]), 1e-12, None)
        xy = cur[:2] + a[:2]
        if r > S.WORKSPACE_RADIUS:
            xy = xy * (S.WORKSPACE_RADIUS / r)
        yaw = cur[3] + a[3]
        return np.array([xy[0], xy[1], cur[2] + a[2], math.cos(yaw), math.sin(yaw), a[4]],
                        np.float32)


def make_expert(task: str, control: str = "relative", seed: int | None = None, miss_first: bool = False,
                yaw_rate: float | None = None) -> Expert:
    """Construct the scripted expert for ``task`` (see ``Expert``)."""
    return Expert(task, control=control, seed=seed, miss_first=miss_first, yaw_rate=yaw_rate)


def run_episode(env: TabletopEnv, seed: int, expert_seed: int | None = None, options=None,
                record: bool = True, recovery: bool = False, yaw_rate: float | None = None) -> dict:
    """Run the expert for one episode of ``env`` reset with ``seed``.

    Returns a dict with ``success`` (bool), ``physics_error`` (bool), ``length`` (T) and, if
    ``record``, per-step arrays of the observation *before* each action: ``top``/``wrist``
    (T, H, W, 3) uint8, ``state`` (T, 6), ``actions_relative`` (T, 5) and ``actions_absolute``
    (T, 6) (the executed commands), ``focus_xy`` (T, 2, 2), ``object_pos`` (T, K, 3),
    ``object_yaw`` (T, K), plus ``instruction`` (str).

    ``recovery=True`` makes a *recovery demonstration*: the expert misses its first grasp on
    purpose (``Expert(miss_first=True)``), lifts, finds the object still on the table, opens and
    regrasps.  Only the part from that moment on is returned (the recorded arrays start at the
    step where the regrasp begins: the gripper at carry height, closed on nothing), so a policy
    learns the recovery and never the deliberate miss; ``start`` is that step.  An episode in
    which the first grasp held anyway counts as not successful (no recovery to show).
    """
    env = env.unwrapped
    obs, info = env.reset(seed=seed, options=options)
    expert = make_expert(env.task, env.control, seed if expert_seed is None else expert_seed, miss_first=recovery,
                         yaw_rate=yaw_rate)
    expert.reset(obs, info)
    start = None
    keys = ("top", "wrist", "state", "actions_relative", "actions_absolute", "focus_xy",
            "object_pos", "object_yaw")
    buf = {k: [] for k in keys}
    success = err = False
    T = 0
    while True:
        a = expert.act(obs, info)
        if start is None and expert.retries > 0:
            start = T  # the regrasp begins with this step's action
        if record:
            buf["top"].append(obs["top"]); buf["wrist"].append(obs["wrist"])
            buf["state"].append(obs["state"]); buf["focus_xy"].append(info["focus_xy"])
            buf["object_pos"].append(info["object_pos"]); buf["object_yaw"].append(info["object_yaw"])
        obs, r, term, trunc, info = env.step(a)
        if record:
            buf["actions_relative"].append(info["executed_relative"])
            buf["actions_absolute"].append(info["executed_absolute"])
        T += 1
        if term or trunc:
            success, err = bool(info["success"]), bool(info["physics_error"])
            break
    t0 = 0
    if recovery:
        success = success and start is not None
        t0 = start if start is not None else 0
    out = {"success": success, "physics_error": err, "length": T - t0,
           "instruction": env.instruction, "seed": int(seed)}
    if recovery:
        out["start"] = int(t0)
    if record:
        for k in keys:
            out[k] = np.stack(buf[k][t0:])
    return out
